"""Tests of avatarposer.learn.train: config, data windows, loss, checkpoints and resume."""
from __future__ import annotations

import argparse
import csv
import math

import numpy as np
import pytest
import torch

from avatarposer.learn import train as train_module
from avatarposer.cli import train as train_cli
from conftest import write_motion_dataset
from avatarposer.learn.checkpoint import CheckpointError, load_checkpoint
from avatarposer.learn.networks import build_model
from avatarposer.headset.features import motion_features
from avatarposer.data.motion import Motion
from avatarposer.geometry.rotations import matrix_to_rot6d
from avatarposer.learn.train import ABLATIONS, MotionWindows, TrainConfig, pose_loss, train


def _dataset(tmp_path, frames=(60, 50, 20), test_frames=45):
    """Motion files and train/test lists; the 20-frame clip is too short for a window of 30."""
    return write_motion_dataset(tmp_path, frames, test_frames)


def test_config_rejects_unknown_keys_and_needs_a_budget():
    with pytest.raises(ValueError, match=r"unknown TrainConfig keys \[.learning_rate.\]"):
        TrainConfig.from_dict({"learning_rate": 1e-3, "iters": 1})
    with pytest.raises(ValueError, match="give a training budget"):
        TrainConfig()
    with pytest.raises(ValueError, match="unknown model 'gpt'"):
        TrainConfig(model="gpt", iters=1)
    with pytest.raises(ValueError, match="unknown device 'gpu'; choose one of auto, cpu, cuda, mps"):
        TrainConfig(iters=1, device="gpu")
    faithful, default = TrainConfig.for_model("avatarposer", iters=1), TrainConfig.for_model("default", iters=1)
    assert (faithful.lr, faithful.batch_size, faithful.window, faithful.orientation_weight) == (1e-4, 256, 40, 0.05)
    assert default.schedule == "cosine" and default.window == 80


def test_learning_rate_schedules():
    step = TrainConfig(iters=100, lr_step_iters=10)
    assert train_module.learning_rate(step, 25, 0.0) == pytest.approx(0.25e-4)
    cosine = TrainConfig(iters=100, schedule="cosine", warmup_iters=10, lr=1.0)
    assert train_module.learning_rate(cosine, 4, 0.0) == pytest.approx(0.5)
    assert train_module.learning_rate(cosine, 100, 0.0) == pytest.approx(0.1)
    timed = TrainConfig(minutes=1.0, schedule="cosine", lr=1.0)
    assert train_module.learning_rate(timed, 5, 30.0) == pytest.approx(0.55)


def test_windows_stay_inside_clips(tmp_path):
    root = _dataset(tmp_path)
    data = MotionWindows(root, "train", 3, 30)
    assert data.num_clips == 2 and data.num_listed == 3  # the 20-frame clip is skipped
    assert data.num_frames == 60 + 50
    assert len(data.starts) == (60 - 32 + 1) + (50 - 32 + 1)  # a window reads one row past its last frame
    assert (data.clip[data.starts] == data.clip[data.starts + 29]).all()
    features, rot6d, rest = data.sample(5, torch.Generator().manual_seed(0))
    assert features.shape == (5, 30, 54) and rot6d.shape == (5, 30, 22, 6) and rest.shape == (5, 22, 3)
    # Without augmentation a window is the clip's own features and targets.
    first = int(data.starts[torch.randint(len(data.starts), (5,), generator=torch.Generator().manual_seed(0))][0])
    clip = int(data.clip[first])
    motion = Motion.load(root / data.names[clip])  # clips 0 and 1 are the first two listed
    row = first - (0, 60)[clip]
    np.testing.assert_allclose(features[0].numpy(), motion_features(motion)[row:row + 30], atol=2e-4)
    np.testing.assert_allclose(rot6d[0].numpy(), matrix_to_rot6d(torch.as_tensor(motion.local_rotmats()))[row + 1:row + 31],
                               atol=2e-4)


def test_data_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="train.txt: no train split"):
        MotionWindows(tmp_path, "train", 3, 40)
    root = _dataset(tmp_path)
    Motion.load(root / "motions" / "c0.npz").resample(30).save(root / "motions" / "c0.npz")
    with pytest.raises(ValueError, match="c0.npz: training needs 60 fps motions, got 30"):
        MotionWindows(root, "train", 3, 30)


@pytest.mark.parametrize("name", ["avatarposer", "default"])
def test_loss_decreases_on_a_tiny_set(tmp_path, name):
    data = MotionWindows(_dataset(tmp_path), "train", 3, 30)
    batch = data.sample(8, torch.Generator().manual_seed(0))
    torch.manual_seed(0)
    model = build_model(name, 3, embed_dim=32, num_heads=4, ff_dim=64)
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(25):
        loss, terms = pose_loss(model, *batch, 0.02)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert set(terms) == {"rotation", "orientation", "position", "distill", "mpjpe"}
    assert losses[-1] < 0.6 * losses[0]


@pytest.mark.parametrize("name", ["avatarposer", "default"])
def test_checkpoint_resume_equals_an_uninterrupted_run(tmp_path, name, monkeypatch):
    """N steps straight and N/2 + resume N/2 give the same weights, bit for bit (dropout and augmentation included)."""
    monkeypatch.setattr(train_module, "NORMALIZATION_BATCHES", (4, 8))  # the default model's feature statistics
    root = _dataset(tmp_path, frames=(100, 90), test_frames=85)
    common = dict(data=str(root), batch_size=4, window=30, log_every=2, val_windows=4, device="cpu", augment=True)
    whole = train(TrainConfig.for_model(name, out=str(tmp_path / "whole"), iters=6, **common))
    part = TrainConfig.for_model(name, out=str(tmp_path / "part"), iters=3, **common)
    train(part)
    resumed = train(TrainConfig.from_dict({**part.__dict__, "iters": 6}), resume=True)
    a, b = (torch.load(p, weights_only=True) for p in (whole, resumed))
    assert a["step"] == b["step"] == 6
    for key in a["model"]:
        assert torch.equal(a["model"][key], b["model"][key]), key
    with (tmp_path / "part" / "log.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [2, 3, 4, 6]  # every 2 steps and at each checkpoint
    assert not math.isnan(float(rows[-1]["val_loss"])) and 0 < float(rows[-1]["val_mpjpe_cm"]) < 100
    assert load_checkpoint(resumed).name == name


def test_tensorboard_scalars_beside_the_csv_log(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    root = _dataset(tmp_path)
    train(TrainConfig.for_model("avatarposer", data=str(root), out=str(tmp_path / "run"), iters=4, batch_size=2,
                                window=30, log_every=2, val_windows=2, device="cpu"))
    events = EventAccumulator(str(tmp_path / "run")).Reload()
    tags = set(events.Tags()["scalars"])
    assert {"train/loss", "train/rotation", "train/lr", "val/loss", "val/mpjpe_cm"} <= tags
    assert [e.step for e in events.Scalars("train/loss")] == [2, 4]
    assert [e.step for e in events.Scalars("val/mpjpe_cm")] == [4]  # validation at checkpoints (the end)


def test_step_randomness_depends_on_seed_step_and_rank_only(tmp_path):
    data = MotionWindows(_dataset(tmp_path), "train", 3, 30)
    config = TrainConfig(iters=1, batch_size=5)
    starts = train_module.window_starts(data, config, step=7)
    assert torch.equal(starts, train_module.window_starts(data, config, step=7))
    assert not torch.equal(starts, train_module.window_starts(data, config, step=8))
    assert not torch.equal(starts, train_module.window_starts(data, TrainConfig(iters=1, batch_size=5, seed=1), step=7))
    # Ranks share one global draw: two ranks' slices are that of one process with twice the batch.
    both = train_module.window_starts(data, TrainConfig(iters=1, batch_size=10), step=7)
    ranks = [train_module.window_starts(data, config, step=7, rank=r, world=2) for r in (0, 1)]
    assert torch.equal(torch.cat(ranks), both) and torch.equal(ranks[0], both[:5])
    # Streams and ranks get unrelated seeds; SeedSequence keys have a fixed length (no [s, t] == [s, t, 0]).
    seeds = {train_module.step_seed(0, 7, stream, rank) for stream in range(3) for rank in range(4)}
    assert len(seeds) == 12


@pytest.mark.slow
def test_command_refuses_to_overwrite_a_run(tmp_path, monkeypatch):
    monkeypatch.setattr(train_module, "NORMALIZATION_BATCHES", (4, 8))
    root = _dataset(tmp_path, frames=(90,), test_frames=85)  # the default model trains on 80-frame windows
    args = argparse.Namespace(data=str(root), out=str(tmp_path / "run"), model="default", inputs=3, minutes=None,
                              iters=1, threads=1, seed=0, resume=False, ablation=None, augment=None, device="cpu",
                              batch_size=2, checkpoint_every=None, log_every=None, train_split="train",
                              val_split="test", init="", lr=None, layers=None, teacher="", distill_weight=None)
    with pytest.raises(FileNotFoundError, match="nothing to resume"):
        train_cli.run_command(argparse.Namespace(**{**vars(args), "resume": True}))
    assert train_cli.run_command(args) == 0
    with pytest.raises(ValueError, match="ckpt.pt exists: pass --resume"):
        train_cli.run_command(args)
    with pytest.raises(ValueError, match="--batch-size: a resumed run keeps the batch size"):
        train_cli.run_command(argparse.Namespace(**{**vars(args), "resume": True}))
    with pytest.raises(ValueError, match=r"\['batch_size'\]: a resumed run keeps these settings"):
        train_module.resume_config(tmp_path / "run", iters=2, batch_size=4)
    assert train_module.resume_config(tmp_path / "run", iters=3, threads=2).batch_size == 2
    resumed = argparse.Namespace(**{**vars(args), "resume": True, "iters": 2, "batch_size": None, "checkpoint_every": 0.5})
    assert train_cli.run_command(resumed) == 0
    ckpt = torch.load(tmp_path / "run" / "ckpt.pt", weights_only=True)
    assert ckpt["step"] == 2 and ckpt["config"]["batch_size"] == 2 and ckpt["config"]["checkpoint_minutes"] == 0.5


def test_ablations_change_what_is_trained():
    assert TrainConfig.for_model("default", iters=1, **ABLATIONS["no-fk-loss"]).position_weight == 0.0
    assert not TrainConfig.for_model("default", iters=1, **ABLATIONS["no-stabilizer"]).stabilizer
    torch.manual_seed(0)
    model = build_model("default", 3, stabilizer=False)
    assert model.stabilizer is None
    features, rot6d, rest = torch.randn(2, 8, 54), torch.randn(2, 8, 22, 6), torch.randn(2, 22, 3)
    with_fk, terms = pose_loss(model, features, rot6d, rest, orientation_weight=0.05)
    without_fk, _ = pose_loss(model, features, rot6d, rest, orientation_weight=0.05, position_weight=0.0)
    terms = {k: v.item() for k, v in terms.items()}
    assert terms["position"] > 0
    assert without_fk.item() == pytest.approx(terms["rotation"] + 0.05 * terms["orientation"], rel=1e-5)
    assert with_fk.item() == pytest.approx(without_fk.item() + terms["position"], rel=1e-5)


def test_pelvis_regression_ablation_places_the_root_from_its_own_head():
    from avatarposer.headset.features import TrackerSignals
    from avatarposer.learn.predictor import Predictor
    from avatarposer.data.synthetic import synthetic_motion

    torch.manual_seed(0)
    model = build_model("default", 3, regress_pelvis=True, embed_dim=32, num_heads=4, ff_dim=64)
    features, rot6d, rest = torch.randn(2, 8, 54), torch.randn(2, 8, 22, 6), torch.randn(2, 22, 3)
    with_pelvis, terms = pose_loss(model, features, rot6d, rest, orientation_weight=0.05)
    expected = (terms["rotation"] + 0.05 * terms["orientation"] + terms["position"]).item()
    assert with_pelvis.item() > expected + 1e-4  # the pelvis term is part of the loss
    motion = synthetic_motion("walk", seconds=1.0)
    predictor = Predictor(model.eval())
    pred = predictor.predict_motion(TrackerSignals.from_motion(motion), motion.rest_joints, ik="none")
    offsets = predictor.pelvis_offsets.numpy()
    pelvis = pred.trans[1:] + motion.rest_joints[0]
    head = TrackerSignals.from_motion(motion).positions[1:, 0]
    np.testing.assert_allclose(pelvis - head, offsets, atol=1e-5)


def test_resume_of_a_refused_checkpoint_is_a_checkpoint_error(tmp_path):
    from avatarposer.learn.checkpoint import CheckpointError
    from avatarposer.learn.train import CHECKPOINT_FILE, resume_config

    torch.save(5, tmp_path / CHECKPOINT_FILE)
    with pytest.raises(CheckpointError, match=r"ckpt\.pt: holds a int, not a checkpoint dict"):
        resume_config(tmp_path, iters=1)
    torch.save({"model": {}}, tmp_path / CHECKPOINT_FILE)
    with pytest.raises(CheckpointError, match=r"ckpt\.pt: not a training checkpoint \(no config dict\)"):
        resume_config(tmp_path, iters=1)
    torch.save({"config": argparse.Namespace(a=1)}, tmp_path / CHECKPOINT_FILE)  # a class: refused, never run
    with pytest.raises(CheckpointError, match=r"ckpt\.pt: cannot read as a torch checkpoint"):
        resume_config(tmp_path, iters=1)


@pytest.mark.slow
def test_init_warm_starts_from_another_run_of_the_same_network(tmp_path, monkeypatch):
    """``--init CKPT``: the weights are the other run's (no warm-up); another network is refused by name."""
    monkeypatch.setattr(train_module, "NORMALIZATION_BATCHES", (4, 8))
    root = _dataset(tmp_path, frames=(90,), test_frames=85)
    first = train_module.train(train_module.TrainConfig.for_model("default", data=str(root), out=str(tmp_path / "a"),
                                                                    iters=1, batch_size=2, device="cpu"))
    config = train_module.TrainConfig.for_model("default", data=str(root), out=str(tmp_path / "b"), iters=1,
                                                batch_size=2, device="cpu", init=str(first), lr=1e-9, warmup_iters=0)
    second = train_module.train(config)
    a, b = (torch.load(p, weights_only=True)["model"] for p in (first, second))
    assert all(torch.allclose(a[k], b[k], atol=1e-6) for k in a)  # lr 1e-9: one step moves nothing
    bad = train_module.TrainConfig.for_model("avatarposer", data=str(root), out=str(tmp_path / "c"), iters=1,
                                             batch_size=2, device="cpu", init=str(first))
    with pytest.raises(CheckpointError, match="--init"):
        train_module.train(bad)


def test_a_distilled_student_starts_from_the_teachers_first_blocks(tmp_path, monkeypatch):
    """``--layers 1 --init T --teacher T``: the student takes T's embedding, first block and heads, and its
    loss adds the terms against T's poses (zero when it predicts what T predicts)."""
    monkeypatch.setattr(train_module, "NORMALIZATION_BATCHES", (4, 8))
    root = _dataset(tmp_path, frames=(90,), test_frames=85)
    teacher = train(TrainConfig.for_model("default", data=str(root), out=str(tmp_path / "t"), iters=1, batch_size=2,
                                          device="cpu", layers=2))
    student = train(TrainConfig.for_model("default", data=str(root), out=str(tmp_path / "s"), iters=1, batch_size=2,
                                          device="cpu", layers=1, init=str(teacher), teacher=str(teacher), lr=1e-9,
                                          warmup_iters=0))
    a, b = (torch.load(p, weights_only=True)["model"] for p in (teacher, student))
    assert set(b) == {k for k in a if not k.startswith("blocks.1.")}
    assert all(torch.allclose(a[k], b[k], atol=1e-6) for k in b)
    with (tmp_path / "s" / "log.csv").open() as f:
        assert float(list(csv.DictReader(f))[-1]["distill"]) > 0  # one block less: not the teacher's poses
    data = MotionWindows(root, "train", 3, 30)
    batch = data.sample(2, torch.Generator().manual_seed(0))
    net = load_checkpoint(teacher).model
    plain, _ = pose_loss(net, *batch, 0.05)
    distilled, terms = pose_loss(net, *batch, 0.05, teacher=net, distill_weight=3.0)
    assert terms["distill"] == 0 and torch.allclose(plain, distilled)
    with pytest.raises(ValueError, match="--layers and --teacher need --model default"):
        TrainConfig.for_model("avatarposer", iters=1, teacher="default")
