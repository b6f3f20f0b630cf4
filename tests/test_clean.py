"""Tests of sim_eval.clean: contact detection, pin blending, and the whole-body IK clean-up."""
import dataclasses
import functools

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from avatarposer.headset.features import TrackerSignals
from avatarposer.data.floor import sole_points
from avatarposer.geometry.skeleton import TRACKED_JOINTS
from avatarposer.data.synthetic import synthetic_motion
from sim_eval import clean
from sim_eval.metrics import plausibility_metrics

FPS = 60.0


@functools.lru_cache(maxsize=1)
def _sliding_walk():
    """A synthetic walk whose body sways +-3 cm horizontally, so every stance foot slides, and its clean-up."""
    walk = synthetic_motion("walk", seconds=3.0, fps=FPS, seed=0)
    t = np.arange(walk.num_frames) / FPS
    sway = 0.03 * np.stack([np.sin(2 * np.pi * 1.3 * t), np.cos(2 * np.pi * 1.1 * t), 0 * t], 1)
    slid = dataclasses.replace(walk, trans=walk.trans + sway)
    return slid, clean.clean_motion(slid)


def _rotation_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(Rotation.from_matrix(np.swapaxes(a, -1, -2) @ b).magnitude())


def test_contacts_need_low_and_slow_with_hysteresis_and_a_minimum_stance():
    t = np.arange(40) / FPS
    points = np.zeros((40, 1, 3))
    points[:, 0, 2] = 0.1  # in the air ...
    points[5:25, 0, 2] = 0.035  # ... then between the on and off heights: no stance yet
    points[10:25, 0, 2] = 0.01  # low and still: stance
    points[15:20, 0, 2] = 0.035  # back between the thresholds: the stance holds (hysteresis)
    points[30:33, 0, 2] = 0.0  # 3 frames (50 ms) low: shorter than CONTACT_RULE.min_seconds
    contact = clean.foot_contacts(points, t)[:, 0]
    assert np.flatnonzero(contact).tolist() == list(range(10, 25))
    moving = points.copy()
    moving[:, 0, 0] = 2.0 * t  # 2 m/s: faster than CONTACT_RULE.plant_speed, never a stance
    assert not clean.foot_contacts(moving, t).any()


def test_pins_are_the_mean_position_on_the_floor_and_blend_without_a_jump():
    t = np.arange(60) / FPS
    points = np.zeros((60, 1, 3))
    points[:, 0, 0] = 0.2 * t  # slides at 0.2 m/s
    points[:, 0, 2] = 0.02
    points[:15, 0, 2] = points[45:, 0, 2] = 0.1
    found = clean.stances(points, clean.foot_contacts(points, t), t)
    assert [(s.start, s.stop) for s in found] == [(15, 45)]
    np.testing.assert_allclose(found[0].pin, [points[15:45, 0, 0].mean(), 0.0, 0.0])
    targets, weight = clean.pin_targets(points, found, t)
    np.testing.assert_allclose(targets[15:45, 0], np.broadcast_to(found[0].pin, (30, 3)))
    assert np.all(weight[15:45] == 1) and weight[0, 0] == 0 and weight[-1, 0] == 0
    assert 0 < weight[12, 0] < 1 and 0 < weight[47, 0] < 1
    shift = np.diff(targets[:, 0] - points[:, 0], axis=0)
    offset = found[0].pin - points[[15, 44], 0]  # the pin's offset at the ends
    steepest = 1.5  # a smoothstep's steepest slope: no pop
    horizontal = np.linalg.norm(offset[:, :2], axis=-1).max()
    assert np.linalg.norm(shift[:, :2], axis=-1).max() <= steepest * horizontal / (clean.BLEND_S * FPS) + 1e-9
    assert np.abs(shift[:, 2]).max() <= steepest * np.abs(offset[:, 2]).max() / (clean.LAND_S * FPS) + 1e-9
    land = round(clean.LAND_S * FPS)  # the foot moves over its pin in the air, then comes down onto it
    np.testing.assert_array_equal(targets[:15 - land, 0, 2], points[:15 - land, 0, 2])
    np.testing.assert_array_equal(targets[45 + land:, 0, 2], points[45 + land:, 0, 2])
    assert np.all(targets[15 - land:15, 0, 2] < points[15 - land:15, 0, 2] + 1e-12)


def test_clean_walk_stops_the_sliding_feet():
    slid, cleaned = _sliding_walk()
    before = plausibility_metrics(slid, dynamics=False)
    after = plausibility_metrics(cleaned, dynamics=False)
    assert before["foot_skate_speed_cm_s"] > 15.0  # the sway makes the stance feet slide
    assert after["foot_skate_speed_cm_s"] < 0.3 * before["foot_skate_speed_cm_s"]
    assert after["penetration_mean_cm"] == 0.0
    pos, rot = cleaned.forward_kinematics()
    assert sole_points(pos, rot, cleaned.rest_joints)[..., 2].min() > -1e-3
    assert cleaned.num_frames == slid.num_frames and cleaned.source.endswith("+clean")


def test_swing_feet_keep_their_clearance():
    """Out of stance no foot geom skims the floor: each stays SWING_CLEARANCE up (the IK to 2 mm)."""
    import mujoco

    from mjcf.humanoid import FOOT_GEOMS
    from sim_eval.metrics import geom_lowest_heights, humanoid_for
    from sim_eval.replay import motion_to_qpos, replay_kinematics

    slid, _ = _sliding_walk()
    slid = dataclasses.replace(slid, trans=slid.trans - [0.0, 0.0, 0.015])  # swing feet 3 mm up, stances under
    cleaned = clean.clean_motion(slid)
    pos, rot = slid.forward_kinematics()
    points = sole_points(pos, rot, slid.rest_joints)
    t = np.arange(slid.num_frames) / FPS
    _, weight = clean.pin_targets(points, clean.stances(points, clean.foot_contacts(points, t), t), t)
    model = humanoid_for(cleaned)
    feet = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in FOOT_GEOMS]  # sole_points' order
    for motion, low_ok in ((slid, False), (cleaned, True)):
        traj = replay_kinematics(model, motion_to_qpos(motion))
        low = geom_lowest_heights(model, traj.geom_xpos, traj.geom_xmat)[:, feet]
        swing = weight == 0
        assert swing.any()
        assert (low[swing].min() > clean.SWING_CLEARANCE - 0.002) == low_ok, low[swing].min()


def test_clean_walk_keeps_the_tracked_head_and_wrists():
    slid, cleaned = _sliding_walk()
    want = TrackerSignals.from_motion(slid)
    got = TrackerSignals.from_motion(cleaned)
    assert np.linalg.norm(got.positions - want.positions, axis=-1).max() < 0.005  # [m]
    assert _rotation_deg(got.rotations, want.rotations).max() < 2.0


def test_motion_without_contacts_is_unchanged():
    walk = synthetic_motion("walk", seconds=0.5, fps=FPS, seed=1)
    apex = dataclasses.replace(walk, trans=walk.trans + [0.0, 0.0, 0.5])  # half a metre up: a jump's apex
    out = clean.clean_motion(apex)
    np.testing.assert_array_equal(out.poses, apex.poses)
    np.testing.assert_array_equal(out.trans, apex.trans)


def test_signals_must_match_the_motion():
    walk = synthetic_motion("walk", seconds=0.5, fps=FPS, seed=1)
    signals = TrackerSignals.from_motion(walk.slice(0, 10))
    with pytest.raises(ValueError, match="10 frames for a 30-frame motion"):
        clean.clean_motion(walk, signals)
    hips = TrackerSignals.from_motion(walk)
    hips = dataclasses.replace(hips, joints=(1, *TRACKED_JOINTS[1:]))
    with pytest.raises(ValueError, match=r"track joints \[1\]"):
        clean.clean_motion(walk, hips)


def test_eval_clean_adds_a_cleaned_row_per_checkpoint(tmp_path):
    import json

    import torch

    from avatarposer.cli import main
    from avatarposer.learn.networks import build_model
    from avatarposer.learn.checkpoint import save_weights

    torch.manual_seed(0)
    ckpt = save_weights(build_model("default", embed_dim=16, num_layers=1, num_heads=2), tmp_path / "tiny.pt")
    synthetic_motion("walk", seconds=0.5, fps=FPS, seed=2).save(tmp_path / "walk.npz")
    rc = main(["eval", "--checkpoint", str(ckpt), "--data", str(tmp_path / "walk.npz"), "--physics", "--clean",
               "--json", str(tmp_path / "r.json")])
    assert rc == 0
    summary = json.loads((tmp_path / "r.json").read_text())["summary"]
    assert {"tiny", "tiny +clean"} <= set(summary)
    assert summary["tiny +clean"]["penetration_mean_cm"] == 0.0


def test_a_long_slide_is_split_into_stances_planted_again():
    t = np.arange(90) / FPS
    points = np.zeros((90, 1, 3))
    points[:, 0, 0] = 0.4 * t  # 0.6 m in 1.5 s: too far for one pin
    points[:, 0, 2] = 0.01
    found = clean.stances(points, clean.foot_contacts(points, t), t)
    assert len(found) >= 3
    for s in found:
        assert np.abs(points[s.start:s.stop, 0, 0] - s.pin[0]).max() <= clean.MAX_SLIDE
    for a, b in zip(found, found[1:]):
        assert t[b.start] - t[a.stop - 1] >= clean.REPLANT_S - 1e-9
