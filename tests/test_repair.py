"""The importers' repair (``avatarposer.data.repair``): capture flips, glitches and over-twists made into
rotations a body can make, with every joint position kept where the repair says so."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from avatarposer.data.motion import Motion
from avatarposer.data.repair import repair_impossible_rotations, twist_angle
from avatarposer.geometry.rotations import geodesic_angle_np, matrix_to_axis_angle_np
from avatarposer.geometry.skeleton import joint_range_excess_deg


def test_twist_angle_is_the_twist_of_swing_then_twist_within_half_a_turn():
    axis = np.array([0.0, -1.0, 0.0])
    for twist_deg in (-170.0, -30.0, 0.0, 45.0, 179.0):
        swing = Rotation.from_rotvec([0.7, 0.0, 0.2]).as_matrix()  # perpendicular to the axis
        rot = swing @ Rotation.from_rotvec(np.radians(twist_deg) * axis).as_matrix()
        assert np.degrees(twist_angle(rot, axis)) == pytest.approx(twist_deg, abs=1e-9)


def _walk_local():
    from avatarposer.data.synthetic import synthetic_motion

    walk = synthetic_motion("walk", seconds=2.0, fps=60.0)
    return walk.local_rotmats(), walk.rest_joints


def test_clean_motion_is_not_repaired():
    local, rest = _walk_local()
    out, counts = repair_impossible_rotations(local, rest, 60.0)
    np.testing.assert_array_equal(out, local)
    assert counts == {"forearm_twist": 0, "shin_twist": 0, "upper_arm_twist": 0, "flipped": 0, "bridged": 0,
                      "wrist_projected": 0}


def test_a_wrist_twisted_past_its_range_hands_the_excess_to_its_elbow():
    """A straight left arm, its hand pronated 120 deg on the wrist (range 80): the elbow takes the 40 deg beyond,
    about the forearm's bone; every joint position and the hand's frame stay, and the arm stays in range.
    Bent 90 deg, the elbow cannot take it (its twist hinge turns the upper arm), and the wrist keeps it."""
    local, rest = _walk_local()
    bone = (rest[20] - rest[18]) / np.linalg.norm(rest[20] - rest[18])
    local[:, 18] = np.eye(3)
    twisted = local.copy()
    twisted[:, 20] = Rotation.from_rotvec(np.radians(120) * bone).as_matrix() @ twisted[:, 20]
    assert (joint_range_excess_deg(twisted)[:, 20] > 30).all()
    out, counts = repair_impossible_rotations(twisted, rest, 60.0)
    assert counts["forearm_twist"] == len(local) and counts["flipped"] == counts["bridged"] == 0
    excess = joint_range_excess_deg(out)
    assert excess[:, [18, 20]].max() < 5.0, excess[:, [18, 20]].max(0)
    pose = lambda m: Motion(matrix_to_axis_angle_np(m), np.zeros((len(m), 3)), rest, 60.0).forward_kinematics()
    (p0, r0), (p1, r1) = pose(twisted), pose(out)
    np.testing.assert_allclose(p1, p0, atol=1e-9)
    np.testing.assert_allclose(r1[:, 20], r0[:, 20], atol=1e-9)  # the hand's frame
    np.testing.assert_array_equal(out[:, 21], local[:, 21])  # the other arm, in range, untouched

    bent = twisted.copy()
    bent[:, 18] = Rotation.from_rotvec([0.0, -np.pi / 2, 0.0]).as_matrix()  # flexion: -y for the left elbow
    out, counts = repair_impossible_rotations(bent, rest, 60.0)
    assert counts["forearm_twist"] == 0 and joint_range_excess_deg(out)[:, 18].max() < 1e-6
    # ... and the wrist then takes the nearest rotation its range allows: the hand turns back by the 40 deg.
    assert counts["wrist_projected"] == len(local) and joint_range_excess_deg(out)[:, 20].max() < 1e-6
    np.testing.assert_array_equal(out[:, 18], bent[:, 18])
    turned = Rotation.from_matrix(np.swapaxes(out[:, 20], -1, -2) @ bent[:, 20]).magnitude()
    np.testing.assert_allclose(np.degrees(turned), 40.0, atol=0.5)


def test_a_hand_deviated_past_the_wrist_takes_the_nearest_rotation_with_joints_kept():
    """The Bandai waves' rig gives the hand 36-39 deg of radial deviation (range 30): the hand's frame turns
    by the excess alone, no joint moves, and a wrist within its range is left as it was."""
    local, rest = _walk_local()
    deviated = local.copy()
    deviated[:, 21] = Rotation.from_rotvec([0.0, np.radians(39.0), 0.0]).as_matrix()  # y: deviation
    deviated[:, 20] = Rotation.from_rotvec([0.0, np.radians(25.0), 0.0]).as_matrix()  # within its range
    out, counts = repair_impossible_rotations(deviated, rest, 60.0)
    assert counts["wrist_projected"] == len(local)
    np.testing.assert_allclose(joint_range_excess_deg(out)[:, 21], 0.0, atol=1e-6)
    turned = Rotation.from_matrix(np.swapaxes(out[:, 21], -1, -2) @ deviated[:, 21]).magnitude()
    np.testing.assert_allclose(np.degrees(turned), 9.0, atol=1e-6)
    np.testing.assert_array_equal(out[:, 20], deviated[:, 20])
    pose = lambda m: Motion(matrix_to_axis_angle_np(m), np.zeros((len(m), 3)), rest, 60.0).forward_kinematics()[0]
    np.testing.assert_allclose(pose(out), pose(deviated), atol=1e-12)


def test_a_foot_turned_out_past_its_range_hands_the_excess_to_the_knee_at_any_bend():
    """A right foot turned out 45 deg on the ankle (range 30), as a rig that gives the shin no twist imports a
    turned-out stance: the knee takes the 15 deg beyond as tibial rotation (its y hinge, range 20), about the
    shin's bone, straight or bent 60 deg; every joint position and the foot's frame stay."""
    local, rest = _walk_local()
    shin = (rest[8] - rest[5]) / np.linalg.norm(rest[8] - rest[5])
    pose = lambda m: Motion(matrix_to_axis_angle_np(m), np.zeros((len(m), 3)), rest, 60.0).forward_kinematics()
    for bend_deg in (0.0, 60.0):
        turned = local.copy()
        turned[:, 5] = Rotation.from_rotvec([np.radians(bend_deg), 0.0, 0.0]).as_matrix()
        turned[:, 8] = Rotation.from_rotvec(np.radians(-45) * shin).as_matrix()  # toe out: about -shin (~ +y)
        assert (joint_range_excess_deg(turned)[:, 8] > 10).all()
        out, counts = repair_impossible_rotations(turned, rest, 60.0)
        assert counts["shin_twist"] == len(local) and counts["forearm_twist"] == counts["flipped"] == 0
        excess = joint_range_excess_deg(out)
        assert excess[:, [5, 8]].max() < 1e-6, excess[:, [5, 8]].max(0)
        (p0, r0), (p1, r1) = pose(turned), pose(out)
        np.testing.assert_allclose(p1, p0, atol=1e-9)
        np.testing.assert_allclose(r1[:, 8], r0[:, 8], atol=1e-9)  # the foot's frame
        np.testing.assert_array_equal(out[:, [4, 7]], turned[:, [4, 7]])  # the other leg, in range, untouched


def test_a_shoulder_beyond_its_range_hands_the_upper_arms_twist_to_the_elbow():
    """The upper arm's twist may sit in the shoulder or in the elbow's x hinge: a left arm with its humerus
    turned 100 deg in the shoulder (range 90) and back 100 in a 60-deg-bent elbow is the same pose as 90 / -90
    (the smallest turn that fits both): positions and the hand's frame stay, both joints are in range."""
    local, rest = _walk_local()
    rest = rest.copy()  # the left arm along +x, so that the elbow's twist hinge is the bone's axis
    rest[18] = rest[16] + [np.linalg.norm(rest[18] - rest[16]), 0.0, 0.0]
    rest[20] = rest[18] + [np.linalg.norm(rest[20] - rest[18]), 0.0, 0.0]
    turn = Rotation.from_rotvec([np.radians(100.0), 0.0, 0.0]).as_matrix()
    twisted = local.copy()
    twisted[:, 16] = turn
    twisted[:, 18] = turn.T @ Rotation.from_rotvec([0.0, -np.pi / 3, 0.0]).as_matrix()
    assert (joint_range_excess_deg(twisted)[:, 16] > 5).all()
    out, counts = repair_impossible_rotations(twisted, rest, 60.0)
    assert counts["upper_arm_twist"] == len(local)
    assert joint_range_excess_deg(out)[:, [16, 18]].max() < 1e-6
    moved = Rotation.from_matrix(np.swapaxes(twisted[:, 16], -1, -2) @ out[:, 16]).magnitude()
    np.testing.assert_allclose(np.degrees(moved), 10.0, atol=1e-6)  # the smallest turn, not the whole 100
    pose = lambda m: Motion(matrix_to_axis_angle_np(m), np.zeros((len(m), 3)), rest, 60.0).forward_kinematics()
    (p0, r0), (p1, r1) = pose(twisted), pose(out)
    np.testing.assert_allclose(p1, p0, atol=1e-9)
    np.testing.assert_allclose(r1[:, 20], r0[:, 20], atol=1e-9)
    np.testing.assert_array_equal(out[:, [17, 19]], twisted[:, [17, 19]])  # the other arm


def test_a_head_turned_half_round_on_the_neck_is_turned_back_with_positions_kept():
    # salsa/06 of the acRNN set: the capture's head faces backwards on every frame.
    local, rest = _walk_local()
    bone = (rest[15] - rest[12]) / np.linalg.norm(rest[15] - rest[12])
    flipped = local.copy()
    flipped[:, 15] = flipped[:, 15] @ Rotation.from_rotvec(np.pi * bone).as_matrix()
    assert (joint_range_excess_deg(flipped)[:, 15] > 45).all()
    out, counts = repair_impossible_rotations(flipped, rest, 60.0)
    assert counts["flipped"] == len(local) and (joint_range_excess_deg(out)[:, [12, 15]] <= 45).all()
    head_up = lambda m: Motion(matrix_to_axis_angle_np(m), np.zeros((len(m), 3)), rest, 60.0).forward_kinematics()
    np.testing.assert_allclose(head_up(out)[0], head_up(flipped)[0], atol=1e-9)  # no joint moved


def test_a_flip_that_comes_and_goes_is_taken_out_and_a_short_glitch_is_bridged():
    local, rest = _walk_local()
    broken = local.copy()
    half = Rotation.from_rotvec([np.pi, 0.0, 0.0]).as_matrix()
    broken[40:70, 7] = broken[40:70, 7] @ half  # the left ankle flips for 0.5 s, then back
    broken[90:95, 18] = Rotation.from_rotvec([0.0, 2.5, 0.0]).as_matrix()  # 5 frames of a lost elbow: bent backwards
    out, counts = repair_impossible_rotations(broken, rest, 60.0)
    assert np.degrees(geodesic_angle_np(out[40:70, 7], local[40:70, 7])).max() < 1.0  # the flip, not the motion
    assert counts["flipped"] + counts["bridged"] == 35  # a constant 5-frame glitch also reads as a flip
    assert np.degrees(geodesic_angle_np(out[90:95, 18], local[90:95, 18])).max() < 5.0

    broken = local.copy()
    broken[90:95, 18] = Rotation.random(5, random_state=1).as_matrix() @ Rotation.from_rotvec([0, 2.5, 0]).as_matrix()
    out, counts = repair_impossible_rotations(broken, rest, 60.0)
    assert counts["bridged"] >= 1 and (joint_range_excess_deg(out[88:97])[:, 18] <= 45).all()
