"""Tests of avatarposer.live.replay: frames a client sends, metrics, and real replays through a real server."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from avatarposer.headset import devices
from avatarposer.cli import main as cli_main
from avatarposer.headset.features import TrackerSignals, load_tracker_log, save_tracker_log
from avatarposer.live.replay import _lost_after_resampling, prepare_frames, reference_metrics, replay_log
from avatarposer.live.server import BackgroundServer, LiveServer
from avatarposer.evaluate.metrics import sequence_metrics
from avatarposer.learn.predictor import Predictor
from avatarposer.learn.networks import build_model
from avatarposer.learn.checkpoint import load_checkpoint
from avatarposer.geometry.rotations import quat_xyzw_to_wxyz, quaternion_to_matrix_np
from avatarposer.data.synthetic import synthetic_motion


@pytest.fixture(scope="module")
def tiny() -> Predictor:
    torch.manual_seed(0)
    return Predictor(build_model("default", 3, embed_dim=32, num_heads=4, ff_dim=64))


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    """A 2 s synthetic walk: its tracker log (60 Hz CSV) and the ground-truth motion file."""
    folder = tmp_path_factory.mktemp("replay")
    motion = synthetic_motion("walk", seconds=2.0, fps=60.0, seed=1)
    motion.save(folder / "gt.npz")
    save_tracker_log(TrackerSignals.from_motion(motion), folder / "log.csv")
    return folder / "log.csv", folder / "gt.npz", motion


def test_prepare_frames_resamples_to_the_rate(walk):
    log, _, motion = walk
    signals = load_tracker_log(log, allow_missing=True)
    frames = prepare_frames(signals, rate=90)
    span = (motion.num_frames - 1) / 60
    assert len(frames) == int(np.floor(span * 90 + 1e-6)) + 1 and frames.rate == 90
    np.testing.assert_allclose(np.diff(frames.times), 1 / 90, atol=1e-9)
    assert np.isfinite(frames.positions).all() and np.isfinite(frames.quaternions_xyzw).all()
    same = prepare_frames(signals)  # no rate: the log's own frames, quaternions xyzw
    assert len(same) == motion.num_frames
    np.testing.assert_allclose(quaternion_to_matrix_np(quat_xyzw_to_wxyz(same.quaternions_xyzw)), signals.rotations,
                               atol=1e-9)


@pytest.mark.parametrize("convention", ["openxr", "unity"])
def test_prepare_frames_sends_device_poses_that_map_back(walk, convention):
    signals = load_tracker_log(walk[0])
    frames = prepare_frames(signals, convention=convention, device="quest")
    p, q = devices.device_to_joint_poses(convention, frames.positions, frames.quaternions_xyzw,
                                         devices.DEFAULT_OFFSETS["quest"])
    np.testing.assert_allclose(p, signals.positions, atol=1e-9)
    np.testing.assert_allclose(quaternion_to_matrix_np(q), signals.rotations, atol=1e-9)


def test_nan_trackers_are_sent_lost_and_stay_lost_after_resampling(walk):
    signals = load_tracker_log(walk[0])
    positions = signals.positions.copy()
    rotations = signals.rotations.copy()
    positions[30:33, 1] = np.nan  # the left wrist lost for 3 frames (50 ms)
    rotations[30:33, 1] = np.nan
    missing = np.zeros(positions.shape[:2], bool)
    missing[30:33, 1] = True
    lossy = TrackerSignals(rotations, positions, signals.joints, 60.0, missing=missing)
    frames = prepare_frames(lossy)
    assert np.isnan(frames.positions[30:33, 1]).all() and np.isfinite(frames.positions[:30]).all()
    assert np.isfinite(frames.positions[30:33, [0, 2]]).all()
    resampled = prepare_frames(lossy, rate=90)
    lost = np.isnan(resampled.positions).any(-1)
    t = resampled.times
    assert lost[:, 1].any() and not lost[:, [0, 2]].any()
    # every 90 Hz frame whose neighbouring 60 Hz samples include a missing one is lost; no other is
    expected = (t > 29 / 60 + 1e-9) & (t < 33 / 60 - 1e-9)
    np.testing.assert_array_equal(lost[:, 1], expected)


def test_lost_after_resampling_brackets():
    src = np.array([0.0, 1.0, 2.0, 3.0])
    missing = np.array([[False], [True], [False], [False]])
    out = _lost_after_resampling(src, missing, np.array([0.0, 0.5, 1.0, 1.5, 2.0, 2.5]))
    assert out[:, 0].tolist() == [False, True, True, True, False, False]


def test_reference_metrics_measure_the_right_thing(walk):
    _, _, motion = walk
    times = np.arange(motion.num_frames) / motion.fps
    rest = np.broadcast_to(motion.rest_joints, (motion.num_frames, 22, 3))
    exact = reference_metrics(motion.poses, motion.trans, rest, times, motion, 0.0)
    assert exact["mpjpe"] < 1e-6
    shifted = reference_metrics(motion.poses, motion.trans + [0.0, 0.1, 0.0], rest, times, motion, 0.0)
    assert shifted["mpjpe"] == pytest.approx(10.0, abs=1e-6)  # 10 cm everywhere
    # a clock offset: the same poses compared 0.1 s late give the walk's displacement in 0.1 s
    late = reference_metrics(motion.poses, motion.trans, rest, times + 5.0, motion, 5.1)
    assert late["mpjpe"] > 5.0


def test_replay_end_to_end_with_a_tiny_model(walk, tiny):
    log, gt, motion = walk
    with BackgroundServer(LiveServer(tiny, port=0)) as server:
        report = replay_log(log, url=server.url, rate=90, reference=gt)
    expected = int(np.floor((motion.num_frames - 1) / 60 * 90 + 1e-6)) + 1
    assert report.frames == expected and report.replies == expected
    assert report.missing == 0 and report.duplicates == 0 and not report.errors
    assert sum(report.statuses.values()) == expected and report.statuses.get("reset") == 1
    assert np.isfinite(report.latency_ms).all() and (report.latency_ms > 0).all()
    assert report.p50_ms <= report.p99_ms <= report.max_ms
    assert report.mpjpe_cm is not None and np.isfinite(report.mpjpe_cm)
    assert "round trip: p50" in report.summary() and "MPJPE" in report.summary()


def test_replay_of_a_log_with_lost_trackers(walk, tiny, tmp_path):
    log, gt, motion = walk
    text = log.read_text().splitlines()
    header = text[0].split(",")
    cols = [header.index(f"right_wrist_{f}") for f in ("px", "py", "pz")]
    for row in range(20, 50):  # right wrist lost for half a second
        values = text[row + 1].split(",")
        for c in cols:
            values[c] = "nan"
        text[row + 1] = ",".join(values)
    lossy = tmp_path / "lossy.csv"
    lossy.write_text("\n".join(text) + "\n")
    with BackgroundServer(LiveServer(tiny, port=0)) as server:
        report = replay_log(lossy, url=server.url, reference=gt, convention="openxr")
    assert report.frames == motion.num_frames and report.missing == 0
    assert report.statuses.get("degraded", 0) + report.statuses.get("lost", 0) >= 30


def test_replay_with_the_shipped_model_matches_offline_prediction(walk, tmp_path, capsys):
    """The CLI with an in-process server at 90 Hz: live accuracy = offline accuracy on the same log."""
    log, gt, motion = walk
    out = tmp_path / "report.json"
    code = cli_main(["live", "replay", str(log), "--rate", "90", "--reference", str(gt), "--json", str(out)])
    printed = capsys.readouterr().out
    assert code == 0 and "round trip: p50" in printed and "MPJPE against the reference" in printed
    report = json.loads(out.read_text())
    assert report["missing"] == 0 and report["frames"] == report["replies"]
    predictor = load_checkpoint("default")
    offline = sequence_metrics(predictor.predict_motion(load_tracker_log(log), predictor.training_rest_joints), motion)
    assert report["mpjpe_cm"] == pytest.approx(offline["mpjpe"], abs=1.0)
    assert report["metrics"]["hand_pe"] == pytest.approx(offline["hand_pe"], abs=1.0)


def test_replay_reports_an_unreachable_server(walk):
    with pytest.raises(OSError):
        replay_log(walk[0], url="ws://127.0.0.1:9")


def test_cli_reports_an_unreachable_server_in_one_line(walk, capsys):
    assert cli_main(["live", "replay", str(walk[0]), "--url", "ws://127.0.0.1:9"]) == 2
    err = capsys.readouterr().err
    assert "cannot stream to ws://127.0.0.1:9" in err and "Traceback" not in err
