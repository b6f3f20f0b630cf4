"""Tests of avatarposer.demo: the main job end to end with the shipped model."""
from __future__ import annotations

import json

import numpy as np

from avatarposer.cli import main
from avatarposer.headset.features import load_tracker_log
from avatarposer.data.motion import Motion


def test_demo_on_a_synthetic_clip_writes_every_output(tmp_path):
    out = tmp_path / "demo"
    assert main(["demo", "--synthetic", "walk", "--seconds", "2", "--no-video", "--out", str(out)]) == 0
    for name in ("trackers.csv", "calibration.json", "prediction.npz", "prediction.bvh", "targets.npz",
                 "humanoid.xml", "summary.json"):
        assert (out / name).is_file(), name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["model"]["name"] == "default"
    accuracy = summary["accuracy"]["tracker log alone (calibrated)"]
    assert accuracy["hand_pe"] < 0.5  # fast IK puts the hands on the controllers
    assert 0 < accuracy["mpjpe"] < 20
    assert summary["input"]["rate_hz"] == 90
    pred = Motion.load(out / "prediction.npz")
    trackers = load_tracker_log(out / "trackers.csv")
    assert pred.num_frames == len(trackers.positions) == 179  # back at the 90 Hz log's timestamps
    head = pred.forward_kinematics()[0][:, 15]
    np.testing.assert_allclose(head, trackers.positions[:, 0], atol=1e-4)  # the root follows the headset
    # Calibrated from the log alone: the neutral walker's size, not the training body's. The synthetic
    # walker's soles hover GROUND_CLEARANCE - SOLE_BELOW_TOE (2 cm) above the floor; the calibrated body
    # stands on it (calibration.fit_body), its head as high.
    from avatarposer.headset.calibration import SOLE_BELOW_TOE, Calibration
    from avatarposer.geometry.skeleton import NEUTRAL_REST_JOINTS
    from avatarposer.data.synthetic import GROUND_CLEARANCE

    cal = Calibration.load(out / "calibration.json")
    neutral_span = NEUTRAL_REST_JOINTS[15, 1] - NEUTRAL_REST_JOINTS[[10, 11], 1].min()
    calibrated_span = cal.rest_joints[15, 1] - cal.rest_joints[[10, 11], 1].min()
    assert abs(calibrated_span - (neutral_span + GROUND_CLEARANCE - SOLE_BELOW_TOE)) < 0.04


def test_demo_reports_a_missing_tracker_log(tmp_path, capsys):
    assert main(["demo", "--input", str(tmp_path / "log.csv"), "--out", str(tmp_path / "o")]) == 2
    assert "log.csv: no such tracker log" in capsys.readouterr().err
