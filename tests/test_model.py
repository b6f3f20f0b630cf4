"""Tests of avatarposer.learn (networks, checkpoint, predictor): networks, official weights, checkpoints, causal prediction."""
from __future__ import annotations

import argparse
import math

import numpy as np
import pytest
import torch
from torch import nn

from avatarposer.learn import checkpoint as checkpoint_module, networks, predictor as predictor_module
from avatarposer.cli import convert_official
from avatarposer.headset.features import TrackerSignals, tracker_features
from avatarposer.learn.networks import AvatarPoser, CausalAvatarPoser, build_model
from avatarposer.learn.checkpoint import CheckpointError, load_checkpoint, load_official_state_dict, save_weights
from avatarposer.learn.predictor import Predictor
from avatarposer.data.motion import Motion
from avatarposer.geometry.rotations import matrix_to_axis_angle
from avatarposer.geometry.skeleton import NEUTRAL_REST_JOINTS


SMALL = dict(embed_dim=32, num_heads=4, ff_dim=64)


def _motion(frames=90, seed=0, fps=60.0) -> Motion:
    """A smooth random motion walking along x, upright root."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames)[:, None, None] / fps
    poses = 0.3 * np.sin(2 * np.pi * (0.5 + rng.random((1, 22, 3))) * t + 6 * rng.random((1, 22, 3)))
    poses[:, 0] = (math.pi / 2, 0, 0)
    trans = np.concatenate([0.8 * t[:, 0], 0.1 * np.sin(t[:, 0]), 0.9 + 0 * t[:, 0]], -1)
    return Motion(poses, trans, NEUTRAL_REST_JOINTS, fps, f"test motion {seed}")


def _features(frames=90, seed=0) -> torch.Tensor:
    sig = TrackerSignals.from_motion(_motion(frames, seed))
    return tracker_features(torch.as_tensor(sig.rotations), torch.as_tensor(sig.positions)).float()


def _small(name: str) -> nn.Module:
    torch.manual_seed(0)
    return build_model(name, 3, **SMALL)


def test_output_shapes_and_parameter_counts():
    x = torch.randn(2, 40, 54)
    root, body = AvatarPoser()(x)
    assert root.shape == (2, 6) and body.shape == (2, 126)
    root, body = CausalAvatarPoser()(x)
    assert root.shape == (2, 40, 6) and body.shape == (2, 40, 126)
    assert AvatarPoser(4).linear_embedding.in_features == 72
    faithful = sum(p.numel() for p in AvatarPoser().parameters())
    default = sum(p.numel() for p in CausalAvatarPoser().parameters())
    assert 0.5 < default / faithful < 1.0  # comparable size, the default a bit smaller
    with pytest.raises(ValueError, match="unknown model 'gpt'"):
        build_model("gpt")


@pytest.mark.parametrize("ablation", [{"stabilizer": False}, {"regress_pelvis": True}])
def test_ablations_are_the_default_models_only(ablation):
    (key, value), = ablation.items()
    with pytest.raises(ValueError, match=f"the 'avatarposer' model has no ablation {key}={value}; .* need the "
                                         "'default' model"):
        build_model("avatarposer", 3, **ablation)
    assert isinstance(build_model("avatarposer", 3, stabilizer=True, regress_pelvis=False), AvatarPoser)
    ablated = build_model("default", 3, **ablation, **SMALL)
    assert (ablated.stabilizer is None) == (key == "stabilizer") and (ablated.pelvis_decoder is not None) == (key == "regress_pelvis")


class _OfficialAvatarPoser(nn.Module):
    """The layout of the official models/network.py (eth-siplab/AvatarPoser), randomly initialised."""

    def __init__(self, input_dim=54, num_layer=3, embed_dim=256, nhead=8):
        super().__init__()
        self.linear_embedding = nn.Linear(input_dim, embed_dim)
        encoder_layer = nn.TransformerEncoderLayer(embed_dim, nhead=nhead)
        self.transformer_encoder = nn.TransformerEncoder(encoder_layer, num_layers=num_layer, enable_nested_tensor=False)
        self.stabilizer = nn.Sequential(nn.Linear(embed_dim, 256), nn.ReLU(), nn.Linear(256, 6))
        self.joint_rotation_decoder = nn.Sequential(nn.Linear(embed_dim, 256), nn.ReLU(), nn.Linear(256, 126))
        self.body_model = nn.Module()  # the official net holds its SMPL body model; its buffers are saved too
        self.body_model.register_buffer("v_template", torch.randn(10, 3))

    def forward(self, input_tensor):
        x = self.linear_embedding(input_tensor)
        x = x.permute(1, 0, 2)
        x = self.transformer_encoder(x)
        x = x.permute(1, 0, 2)[:, -1]
        return self.stabilizer(x), self.joint_rotation_decoder(x)


@pytest.mark.parametrize("wrap", ["bare", "module", "params"])
def test_official_state_dict_loads_and_matches(tmp_path, wrap):
    torch.manual_seed(1)
    official = _OfficialAvatarPoser().eval()
    state = official.state_dict()
    if wrap != "bare":
        state = {f"module.{k}": v for k, v in state.items()}  # saved from DataParallel
    if wrap == "params":
        state = {"params": state}
    torch.save(state, tmp_path / "avatarposer.pth")
    ours = load_official_state_dict(tmp_path / "avatarposer.pth").eval()
    x = torch.randn(3, 40, 54)
    with torch.no_grad():
        for a, b in zip(official(x), ours(x)):
            torch.testing.assert_close(a, b)


def test_convert_official_command_writes_a_loadable_checkpoint(tmp_path, capsys):
    torch.manual_seed(2)
    torch.save(_OfficialAvatarPoser(input_dim=72).state_dict(), tmp_path / "official.pth")
    args = argparse.Namespace(official=tmp_path / "official.pth", out=tmp_path / "converted.pt")
    assert convert_official.run_command(args) == 0
    assert "4 inputs" in capsys.readouterr().out
    predictor = load_checkpoint(tmp_path / "converted.pt")
    assert predictor.name == "avatarposer" and predictor.num_inputs == 4


def test_official_state_dict_errors_name_the_file(tmp_path):
    torch.save({"conv.weight": torch.zeros(1)}, tmp_path / "other.pth")
    with pytest.raises(CheckpointError, match="other.pth: not an AvatarPoser state dict"):
        load_official_state_dict(tmp_path / "other.pth")
    state = _OfficialAvatarPoser().state_dict()
    del state["stabilizer.2.bias"]
    torch.save(state, tmp_path / "partial.pth")
    with pytest.raises(CheckpointError, match="partial.pth: does not match.*stabilizer.2.bias"):
        load_official_state_dict(tmp_path / "partial.pth")


def test_checkpoint_round_trip(tmp_path):
    net = _small("default")
    net.set_normalization(torch.arange(54.0), torch.full((54,), 2.0))
    save_weights(net, tmp_path / "w.pt")
    loaded = load_checkpoint(tmp_path / "w.pt")
    assert isinstance(loaded.model, CausalAvatarPoser) and loaded.model.model_args == net.model_args
    f = _features(50)
    torch.testing.assert_close(loaded.predict(f), Predictor(net).predict(f))
    (tmp_path / "junk.pt").write_text("not a checkpoint")
    with pytest.raises(CheckpointError, match="junk.pt: cannot read"):
        load_checkpoint(tmp_path / "junk.pt")
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load_checkpoint(tmp_path / "missing.pt")


@pytest.mark.parametrize("name", ["avatarposer", "default"])
def test_prediction_is_causal(name):
    """Changing frames from 60 on leaves every earlier output unchanged, and later ones change."""
    predictor = Predictor(_small(name), chunk=16)
    f = _features(120)
    g = f.clone()
    g[60:] += torch.randn_like(g[60:])
    a, b = predictor.predict(f), predictor.predict(g)
    torch.testing.assert_close(a[:60], b[:60], rtol=0, atol=1e-6)
    assert (a[60:] - b[60:]).abs().max() > 1e-3


def test_faithful_prediction_follows_the_original_test_protocol():
    net = _small("avatarposer").eval()
    f = _features(70)
    out = Predictor(net, chunk=8).predict(f)
    with torch.no_grad():
        for t in (0, 10, 38, 39, 40, 68):
            root, body = net(f[None, max(0, t - 39):t + 1])  # growing prefix, then the last 40 frames
            expected = networks.pose_from_6d(root, body)[0]
            torch.testing.assert_close(out[t], expected, rtol=0, atol=1e-5)


def test_causal_chunks_agree_with_one_pass():
    predictor = Predictor(_small("default"))
    f = _features(100)
    whole = predictor.predict(f)
    predictor.chunk = 7
    torch.testing.assert_close(predictor.predict(f), whole, rtol=0, atol=2e-4)


def test_default_model_is_yaw_and_translation_invariant():
    """Turning and moving the user turns/moves the root only; body joint rotations stay."""
    predictor = Predictor(_small("default"))
    motion = _motion(60)
    yaw = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)  # +90 deg about z
    moved = Motion(motion.poses.copy(), motion.trans @ yaw.numpy().T + [3.0, -2.0, 0.0], motion.rest_joints, 60)
    moved.poses[:, 0] = matrix_to_axis_angle(yaw @ torch.as_tensor(motion.local_rotmats()[:, 0])).numpy()
    a = predictor.predict_motion(TrackerSignals.from_motion(motion), NEUTRAL_REST_JOINTS, ik="none")
    b = predictor.predict_motion(TrackerSignals.from_motion(moved), NEUTRAL_REST_JOINTS, ik="none")
    np.testing.assert_allclose(b.local_rotmats()[:, 1:], a.local_rotmats()[:, 1:], atol=2e-4)  # floor contact too
    np.testing.assert_allclose(b.local_rotmats()[:, 0], yaw.numpy() @ a.local_rotmats()[:, 0], atol=2e-4)


def test_predict_motion_puts_the_head_on_the_tracker_and_checks_input():
    predictor = Predictor(_small("default"))
    motion = _motion(50)
    signals = TrackerSignals.from_motion(motion)
    out = predictor.predict_motion(signals, NEUTRAL_REST_JOINTS, ik="none")
    assert out.num_frames == 50 and out.fps == 60
    np.testing.assert_allclose(out.poses[0], out.poses[1], atol=1e-6)  # frame 0 repeats frame 1
    pos, _ = out.forward_kinematics()
    np.testing.assert_allclose(pos[:, 15], signals.positions[:, 0], atol=1e-5)
    with pytest.raises(ValueError, match="4-input|joints"):
        predictor.predict_motion(TrackerSignals.from_motion(motion, 4), NEUTRAL_REST_JOINTS)
    with pytest.raises(ValueError, match="30 fps"):
        predictor.predict_motion(TrackerSignals.from_motion(motion.resample(30)), NEUTRAL_REST_JOINTS)
    with pytest.raises(ValueError, match="unknown ik method 'ccd'"):
        predictor.predict_motion(signals, NEUTRAL_REST_JOINTS, ik="ccd")
    with pytest.raises(ValueError, match=r"features must have shape \(N, 54\)"):
        predictor.predict(torch.zeros(5, 72))


@pytest.mark.parametrize("name", ["avatarposer", "default"])
def test_four_input_models_track_the_pelvis_too(name):
    torch.manual_seed(0)
    predictor = Predictor(build_model(name, 4, **SMALL))
    signals = TrackerSignals.from_motion(_motion(45), 4)
    out = predictor.predict_motion(signals, NEUTRAL_REST_JOINTS, ik="fast")
    pos, _ = out.forward_kinematics()
    np.testing.assert_allclose(pos[:, 15], signals.positions[:, 0], atol=1e-5)
    assert np.isfinite(out.poses).all() and out.num_frames == 45


def test_root_from_head_recovers_the_global_orientation():
    from avatarposer.headset.features import motion_features
    from avatarposer.learn.networks import root_from_head
    from avatarposer.geometry.rotations import matrix_to_rot6d
    from avatarposer.data.synthetic import synthetic_motion

    motion = synthetic_motion("turn", seconds=1.0)
    local = torch.as_tensor(motion.local_rotmats()[1:])
    head6d = torch.as_tensor(motion_features(motion), dtype=torch.float64)[:, 0:6]
    root = root_from_head(head6d, matrix_to_rot6d(local[:, 1:]).reshape(len(local), -1))
    assert torch.allclose(root, matrix_to_rot6d(local[:, 0]), atol=1e-6)
    wrong = root_from_head(head6d, matrix_to_rot6d(local[:, 1:].flip(0)).reshape(len(local), -1))
    assert not torch.allclose(wrong, matrix_to_rot6d(local[:, 0]), atol=1e-3)


def test_rotation_smoother_is_a_causal_low_pass():
    from avatarposer.learn.predictor import RotationSmoother, smoothing_alpha
    from avatarposer.geometry.rotations import axis_angle_to_matrix_np

    alpha = smoothing_alpha(0.25, 1.0)
    still = np.broadcast_to(axis_angle_to_matrix_np(np.full((22, 3), 0.3)), (5, 22, 3, 3))
    assert np.allclose(RotationSmoother(alpha)(still), still)  # a constant pose passes unchanged
    step = np.concatenate([np.broadcast_to(np.eye(3), (3, 22, 3, 3)), still[:3]])
    out = RotationSmoother(alpha)(step)
    assert np.allclose(out[:3], np.eye(3))  # nothing before the step changes (causal)
    assert np.allclose(out[3:, 15], still[0, 15])  # alpha 1: the head follows at once
    lag = np.degrees(np.arccos((np.trace(out[3, 4] @ still[0, 4].T) - 1) / 2))
    assert 10 < lag < 30  # the knee moves only part of the way (0.3 rad * 3 axes ~ 30 deg step)
    streamed = RotationSmoother(alpha)
    assert np.allclose(np.concatenate([streamed(step[:2]), streamed(step[2:])]), out)
    with pytest.raises(ValueError, match="alpha"):
        RotationSmoother(np.zeros(22))


def test_shipped_default_model_loads_and_is_trained():
    """The packaged weights: the causal 3-input model, small enough to ship, a plausible walk from head and hands."""
    from importlib.resources import files

    from avatarposer.evaluate.metrics import sequence_metrics
    from avatarposer.data.synthetic import synthetic_motion

    asset = files("avatarposer") / "assets" / checkpoint_module.DEFAULT_CHECKPOINT
    assert asset.is_file() and asset.stat().st_size < 25e6
    predictor = load_checkpoint("default")
    assert isinstance(predictor.model, CausalAvatarPoser) and predictor.num_inputs == 3
    walk = synthetic_motion("walk", seconds=2.0)
    out = predictor.predict_motion(TrackerSignals.from_motion(walk), walk.rest_joints)
    metrics = sequence_metrics(out.slice(1, out.num_frames), walk.slice(1, walk.num_frames))
    assert metrics["mpjpe"] < 15.0  # cm; the shipped model gets ~7.5 on this hand-made walk, random weights ~60
    assert metrics["hand_pe"] < 0.1  # fast IK puts the wrists on the controllers


def test_resolve_device_and_a_predictor_on_it(tmp_path):
    expected = "cuda" if torch.cuda.is_available() else "mps" if torch.backends.mps.is_available() else "cpu"
    assert predictor_module.resolve_device("auto").type == expected
    assert predictor_module.resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match="unknown device 'tpu'; choose one of auto, cpu, cuda, mps"):
        predictor_module.resolve_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="device 'cuda': CUDA is not available"):
            predictor_module.resolve_device("cuda")
    path = save_weights(_small("default"), tmp_path / "m.pt")
    predictor = load_checkpoint(path, device="auto")
    assert predictor.device.type == expected and next(predictor.model.parameters()).device.type == expected
    local = predictor.predict(_features(20))  # features and poses on the CPU, wherever the network runs
    assert local.device.type == "cpu" and local.shape == (19, 22, 3, 3)


def _save_ckpt(path, model_args=None, **change):
    net = _small("default")
    ckpt = {"model_name": "default", "model_args": {**net.model_args, **(model_args or {})},
            "model": net.state_dict(), **change}
    torch.save(ckpt, path)
    return path


def test_checkpoint_sizes_are_checked_before_the_network_is_built(tmp_path):
    cases = [  # the cheap ones first (on code without the checks these build the network)
        ({"ff_dim": 20_000}, r"ff_dim must be an integer in \[1, 16384\], got 20000"),
        ({"num_heads": 3}, "embed_dim 32 must be a multiple of num_heads 3"),
        ({"window": "40"}, r"window must be an integer in \[1, 2048\], got '40'"),
        ({"num_layers": True}, "num_layers must be an integer"),
        ({"num_inputs": 5}, r"num_inputs must be one of \[3, 4\], got 5"),
        ({"wings": 2}, r"the 'default' model has no argument\(s\) \['wings'\]"),
        ({"stabilizer": "no"}, "stabilizer must be true or false"),
        ({"ff_dim": 1_500_000}, r"ff_dim must be an integer in \[1, 16384\], got 1500000"),
        ({"embed_dim": 2048, "num_layers": 32, "ff_dim": 16384, "num_heads": 8},
         r"a network of width 2048, 32 layers .* parameters, over the 5e\+07 cap"),
    ]
    for args, message in cases:
        path = _save_ckpt(tmp_path / "c.pt", args)
        assert path.stat().st_size < 1_000_000
        with pytest.raises(CheckpointError, match=r"c\.pt: " + message):
            load_checkpoint(path)
    with pytest.raises(ValueError, match="ff_dim must be an integer"):
        build_model("default", 3, ff_dim=10**9)


def test_checkpoints_of_the_wrong_types_raise_checkpoint_errors(tmp_path):
    net = _small("default")
    good = {"model_name": "default", "model_args": net.model_args, "model": net.state_dict()}
    cases = {
        "int.pt": (5, "int.pt: holds a int, not a checkpoint dict"),
        "tensor.pt": (torch.zeros(3), "tensor.pt: holds a Tensor"),
        "args.pt": ({**good, "model_args": [1, 2]}, "args.pt: model_args must be a dict"),
        "name.pt": ({**good, "model_name": 7}, "name.pt: unknown model 7; choose one of avatarposer, default"),
        "state.pt": ({**good, "model": [1, 2]}, "state.pt: weights do not fit .*the state dict is a list"),
        "keys.pt": ({**good, "model": {1: torch.zeros(1)}}, r"keys.pt: weights do not fit .*\['1'\] are not named"),
        "smooth.pt": ({**good, "smoothing": "x"}, r"smooth.pt: smoothing must be finite numbers of shape \(22,\)"),
        "alpha.pt": ({**good, "smoothing": torch.zeros(22)}, r"alpha.pt: smoothing weights must lie in \(0, 1\]"),
        "rest.pt": ({**good, "training_rest_joints": torch.zeros(5)}, "rest.pt: training_rest_joints must be finite"),
        "head.pt": ({**good, "training_head_height": float("nan")}, "head.pt: training_head_height must be finite"),
        "upside.pt": ({**good, "training_rest_joints": torch.as_tensor(-NEUTRAL_REST_JOINTS)},
                      "upside.pt: training_rest_joints.* not upright"),
        "digits.pt": ({**good, "training_head_height": 10**400}, "digits.pt: training_head_height must be finite"),
        "nan.pt": ({**good, "model": {**good["model"], "final_norm.weight": torch.full((32,), float("nan"))}},
                   r"nan.pt: weights do not fit .*: final_norm.weight holds NaN or inf"),
        "expanded.pt": ({**good, "model": {**good["model"], "final_norm.bias": torch.zeros(1).expand(10**9)}},
                        r"expanded.pt: .*final_norm.bias has shape \(1000000000,\) in the file, \(32,\) in the"),
        "complex.pt": ({**good, "model": {**good["model"], "final_norm.bias": torch.zeros(32, dtype=torch.complex64)}},
                       "complex.pt: .*final_norm.bias must hold real numbers, got torch.complex64"),
    }
    for name, (content, message) in cases.items():
        torch.save(content, tmp_path / name)
        with pytest.raises(CheckpointError, match=message) as info:
            load_checkpoint(tmp_path / name)
        assert len(str(info.value)) < 400


def test_official_state_dicts_of_the_wrong_types_raise_checkpoint_errors(tmp_path):
    cases = {
        "tensor.pth": (torch.zeros(3), "tensor.pth: holds a Tensor, not a checkpoint dict"),
        "intkeys.pth": ({1: torch.zeros(1)}, r"intkeys.pth: not an AvatarPoser state dict .* with keys \['1'\]"),
        "params.pth": ({"params": 5}, "params.pth: not an AvatarPoser state dict .*got a int"),
        "flat.pth": ({"linear_embedding.weight": torch.zeros(54)}, "flat.pth: linear_embedding.weight must be a 2-d"),
        "number.pth": ({"linear_embedding.weight": 3}, "number.pth: linear_embedding.weight must be a 2-d tensor"),
    }
    for name, (content, message) in cases.items():
        torch.save(content, tmp_path / name)
        with pytest.raises(CheckpointError, match=message):
            load_official_state_dict(tmp_path / name)
