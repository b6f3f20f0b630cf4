"""Every torch computation runs on its input's device: training step, FK, IK, streaming step, prediction.

torch's ``meta`` device (shapes only, no data) catches any tensor created without ``device=``:
an op mixing it with a CPU tensor raises. CUDA and MPS run too where this machine has them.
(``tests/test_devices.py`` is about VR devices, not torch's.)
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from avatarposer.headset.features import TrackerSignals
from avatarposer.geometry.fk import forward_kinematics
from avatarposer.geometry.ik import refine_arms
from avatarposer.learn.networks import MODEL_NAMES, build_model
from avatarposer.learn.predictor import Predictor
from avatarposer.geometry.rotations import axis_angle_to_matrix
from avatarposer.geometry.skeleton import NEUTRAL_REST_JOINTS
from avatarposer.data.synthetic import synthetic_motion
from avatarposer.learn.train import TrainConfig, pose_loss, train

SMALL = dict(embed_dim=32, num_heads=4, ff_dim=64)
ACCELERATORS = [pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA")),
                pytest.param("mps", marks=pytest.mark.skipif(not torch.backends.mps.is_available(), reason="no MPS"))]
DEVICES = ["meta", *ACCELERATORS]  # where every tensor must be created on the input's device
DATA_DEVICES = ["cpu", *ACCELERATORS]  # where values can be read back


def _batch(device, batch=2, frames=8):
    g = torch.Generator().manual_seed(0)
    features, rot6d, rest = torch.randn(batch, frames, 54, generator=g), torch.randn(batch, frames, 22, 6, generator=g), \
        torch.as_tensor(NEUTRAL_REST_JOINTS, dtype=torch.float32).expand(batch, 22, 3)
    return features.to(device), rot6d.to(device), rest.to(device)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("name, ablation", [("avatarposer", {}), ("default", {}), ("default", {"stabilizer": False}),
                                            ("default", {"regress_pelvis": True})])
def test_training_step_runs_on_the_device(device, name, ablation):
    torch.manual_seed(0)
    model = build_model(name, 3, **SMALL, **ablation).to(device)
    loss, terms = pose_loss(model, *_batch(device), orientation_weight=0.05, bf16=True)
    loss.backward()
    assert loss.device.type == device and {t.device.type for t in terms.values()} == {device}
    assert all(p.grad is not None and p.grad.device.type == device for p in model.parameters())
    torch.optim.Adam(model.parameters()).step()


@pytest.mark.parametrize("device", DEVICES)
def test_streaming_step_and_cached_chunks_run_on_the_device(device):
    torch.manual_seed(0)
    model = build_model("default", 3, **SMALL).to(device).eval()
    cache = model.new_cache()
    for chunk in (5, 3):  # the attention bias of a cache that holds earlier frames
        root, body = model(_batch(device, batch=1, frames=chunk)[0], cache)
    assert root.device.type == body.device.type == device
    shape = (1, 4, model.window - 1, 8)
    keys = [torch.zeros(shape, device=device) for _ in model.blocks]
    local, length, _, _ = model.step(torch.eye(3, device=device).expand(2, 3, 3, 3), torch.zeros(2, 3, 3, device=device),
                                     torch.zeros(1, dtype=torch.int64, device=device), keys, keys)
    assert local.shape == (22, 3, 3) and local.device.type == length.device.type == device


@pytest.mark.parametrize("device", DEVICES)
def test_fk_and_adam_ik_run_on_the_device(device):
    g = torch.Generator().manual_seed(0)
    local = axis_angle_to_matrix(0.3 * torch.randn(4, 22, 3, generator=g)).to(device)
    trans, targets = torch.zeros(4, 3, device=device), torch.randn(4, 2, 3, device=device)
    rest = torch.as_tensor(NEUTRAL_REST_JOINTS, dtype=torch.float32, device=device)
    pos, rot = forward_kinematics(local, trans, rest)
    assert pos.device.type == rot.device.type == device
    assert refine_arms(local, trans, rest, targets, "adam").device.type == device
    assert refine_arms(local, trans, NEUTRAL_REST_JOINTS, targets, "adam").device.type == device  # numpy rest


@pytest.mark.parametrize("device", DATA_DEVICES)
def test_fast_ik_returns_on_the_input_device(device):
    g = torch.Generator().manual_seed(0)
    local = axis_angle_to_matrix(0.3 * torch.randn(4, 22, 3, generator=g))
    trans, targets = torch.zeros(4, 3), 0.3 * torch.randn(4, 2, 3, generator=g) + torch.tensor([0.0, 0.0, 1.2])
    rest = torch.as_tensor(NEUTRAL_REST_JOINTS, dtype=torch.float32)
    expected = refine_arms(local, trans, rest, targets, "fast")
    out = refine_arms(*(x.to(device) for x in (local, trans, rest, targets)), "fast")
    assert out.device.type == device
    torch.testing.assert_close(out.cpu(), expected)


@pytest.mark.parametrize("device", ACCELERATORS)
@pytest.mark.parametrize("name", MODEL_NAMES)
def test_prediction_on_the_device_matches_the_cpu(device, name):
    torch.manual_seed(0)
    model = build_model(name, 3, **SMALL)
    motion = synthetic_motion("walk", seconds=1.0)
    signals = TrackerSignals.from_motion(motion)
    on_cpu = Predictor(model).predict_motion(signals, motion.rest_joints)
    predictor = Predictor(model, device=device)  # moves the network; inputs and outputs stay on the CPU
    assert predictor.device.type == device
    on_device = predictor.predict_motion(signals, motion.rest_joints)
    np.testing.assert_allclose(on_device.poses, on_cpu.poses, atol=1e-3)
    np.testing.assert_allclose(on_device.trans, on_cpu.trans, atol=1e-4)


@pytest.mark.parametrize("device", ACCELERATORS)
def test_faithful_streaming_runs_on_the_device(device):
    from avatarposer.runtime.streaming import StreamingPoser

    torch.manual_seed(0)
    predictor = Predictor(build_model("avatarposer", 3, **SMALL))
    motion = synthetic_motion("walk", seconds=0.5)
    signals = TrackerSignals.from_motion(motion)
    cpu, accelerated = (StreamingPoser(predictor, motion.rest_joints, device=d) for d in ("cpu", device))
    assert accelerated.device.type == device and next(predictor.model.parameters()).device.type == "cpu"
    for rot, pos in zip(signals.rotations[:5], signals.positions[:5]):
        a, b = cpu.step(rot, pos), accelerated.step(rot, pos)
    np.testing.assert_allclose(b[0], a[0], atol=1e-4)


@pytest.mark.parametrize("device", ACCELERATORS)
def test_training_runs_on_the_device(tmp_path, device):
    synthetic_motion("walk", seconds=1.0).save(tmp_path / "walk.npz")
    for split in ("train", "test"):
        (tmp_path / f"{split}.txt").write_text("walk.npz\n")
    for name in MODEL_NAMES:
        ckpt = train(TrainConfig.for_model(name, data=str(tmp_path), out=str(tmp_path / name), iters=2,
                                           batch_size=2, window=30, log_every=1, val_windows=2, device=device))
        assert torch.load(ckpt, map_location="cpu", weights_only=True)["step"] == 2


def test_autocast_uses_bf16_on_the_cpu_only_where_it_is_native():
    from avatarposer.learn.train import autocast, cpu_has_fast_bf16
    with autocast(torch.device("cpu"), bf16=True):
        dtype = (torch.ones(2, 2) @ torch.ones(2, 2)).dtype
    assert dtype == (torch.bfloat16 if cpu_has_fast_bf16() else torch.float32)
    with autocast(torch.device("cpu"), bf16=False):
        assert (torch.ones(2, 2) @ torch.ones(2, 2)).dtype == torch.float32
