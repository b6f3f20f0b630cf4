import dataclasses

import numpy as np
import pytest

from avatarposer.data.floor import MIN_STANCE_FRAMES, STANCE_SPEED, floor_height, place_on_floor, sole_points
from avatarposer.data.motion import Motion
from avatarposer.data.synthetic import synthetic_motion


def _lowest_sole(motion: Motion) -> tuple[np.ndarray, np.ndarray]:
    """(T,) [m] height of the lowest sole point per frame and (T,) bool: that point moves slower than STANCE_SPEED."""
    pos, rot = motion.forward_kinematics()
    points = sole_points(pos, rot, motion.rest_joints)
    frames, lowest = np.arange(len(points)), points[..., 2].argmin(1)
    if len(points) < 2:
        return points[frames, lowest, 2], np.ones(1, bool)
    speed = np.linalg.norm(np.gradient(points[..., :2], 1 / motion.fps, axis=0)[frames, lowest], axis=-1)
    return points[frames, lowest, 2], speed < STANCE_SPEED


def _lifted(motion: Motion, dz: np.ndarray | float) -> Motion:
    trans = motion.trans.copy()
    trans[:, 2] += dz
    return dataclasses.replace(motion, trans=trans)


@pytest.fixture(scope="module")
def standing():
    """3 s of reaching with flat feet, lifted 7 cm: every frame is a stance frame."""
    return _lifted(synthetic_motion("reach", seconds=3.0, seed=1), 0.07)


def test_sole_points_of_the_rest_pose_lie_on_one_plane():
    m = synthetic_motion("reach", seconds=0.1, seed=0).slice(0, 1)
    m = dataclasses.replace(m, poses=np.zeros_like(m.poses))  # the rest pose, y up
    pos, rot = m.forward_kinematics()
    points = sole_points(pos, rot, m.rest_joints)
    assert points.shape == (1, 4, 3)
    np.testing.assert_allclose(points[0, 2:, 1], points[0, :2, 1], atol=1e-12)  # each foot's sole is flat
    assert (points[0, :, 1] < pos[0, [10, 11], 1].min()).all()  # below the toe joints


@pytest.mark.parametrize("kind,lift", [("reach", 0.07), ("walk", -0.03), ("walk", 0.12), ("turn", 0.0)])
def test_stance_soles_end_on_the_floor(kind, lift):
    placed = place_on_floor(_lifted(synthetic_motion(kind, seconds=3.0, seed=2), lift))
    height, stance = _lowest_sole(placed)
    assert stance.sum() > 0.5 * len(stance)
    assert abs(height[stance].min()) < 0.002, height[stance].min()  # the lowest stance sole within 2 mm of z = 0
    assert floor_height(placed) == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(placed.trans[:, :2], synthetic_motion(kind, seconds=3.0, seed=2).trans[:, :2])


def test_place_on_floor_is_idempotent_and_only_moves_trans_z(standing):
    once = place_on_floor(standing)
    twice = place_on_floor(once)
    np.testing.assert_allclose(twice.trans, once.trans, rtol=0, atol=1e-12)
    shift = standing.trans - once.trans
    np.testing.assert_allclose(shift[:, :2], 0.0, atol=0)
    np.testing.assert_allclose(shift[:, 2], floor_height(standing), atol=1e-12)
    np.testing.assert_array_equal(once.poses, standing.poses)
    height, _ = _lowest_sole(once)
    np.testing.assert_allclose(height, 0.0, atol=1e-9)  # flat feet: every frame on the floor


def test_one_frame_dip_does_not_lift_the_clip(standing):
    dip = np.zeros(standing.num_frames)
    dip[90] = -0.10  # a single bad frame 10 cm below the rest
    placed = place_on_floor(_lifted(standing, dip))
    assert floor_height(_lifted(standing, dip)) == pytest.approx(floor_height(standing), abs=1e-9)
    height, _ = _lowest_sole(placed)
    np.testing.assert_allclose(np.delete(height, 90), 0.0, atol=1e-9)
    assert height[90] == pytest.approx(-0.10)


def test_a_jump_keeps_the_take_off_and_landing_on_the_floor(standing):
    t = np.arange(standing.num_frames) / standing.fps
    air = (t > 1.0) & (t < 1.6)  # 0.6 s in the air: 44 cm apex, g = 9.81
    hop = np.where(air, 0.5 * 9.81 * (t - 1.0) * (1.6 - t), 0.0)
    placed = place_on_floor(_lifted(standing, hop))
    height, _ = _lowest_sole(placed)
    np.testing.assert_allclose(height[~air], 0.0, atol=1e-9)
    assert height.max() == pytest.approx(0.44, abs=0.01)


def test_a_clip_without_stance_frames_puts_its_low_frames_on_the_floor(standing):
    t = np.arange(standing.num_frames) / standing.fps
    gliding = dataclasses.replace(standing, trans=standing.trans + np.outer(t, [1.0, 0.0, 0.0]))  # 1 m/s, no stance
    bob = 0.02 * np.sin(2 * np.pi * t)  # and its height varies
    moving = _lifted(gliding, bob)
    height, stance = _lowest_sole(moving)
    assert stance.sum() < MIN_STANCE_FRAMES
    placed = place_on_floor(moving)
    low, _ = _lowest_sole(placed)
    assert np.percentile(low, 5) == pytest.approx(0.0, abs=1e-9)  # over all frames
    assert -0.002 < low.min() < 0.0


def test_single_frame_and_two_frame_motions(standing):
    one = place_on_floor(standing.slice(10, 11))
    assert _lowest_sole(one)[0][0] == pytest.approx(0.0, abs=1e-9)
    two = place_on_floor(standing.slice(10, 12))
    assert np.percentile(_lowest_sole(two)[0], 5) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.shared
def test_real_clip_is_put_on_the_floor_unless_keep_height(bandai_bvh_dir):
    from avatarposer.data.retarget import retarget_bvh

    path = next(bandai_bvh_dir.glob("*_walk_normal_001.bvh"))
    kept = retarget_bvh(path, fps=30.0, keep_height=True)
    placed = retarget_bvh(path, fps=30.0)
    height, stance = _lowest_sole(placed)
    assert stance.mean() > 0.9  # the lowest sole point is the planted foot almost always
    assert abs(height[stance].min()) < 0.002 and np.median(height[stance]) < 0.003  # measured -0.0 and 0.9 mm
    kept_height, _ = _lowest_sole(kept)
    assert 0.005 < floor_height(kept) < 0.03 and np.median(kept_height[stance]) > 0.01  # the file hovers 15 mm
    np.testing.assert_allclose(kept.trans - placed.trans - [0.0, 0.0, floor_height(kept)], 0.0, atol=1e-9)
    np.testing.assert_array_equal(kept.poses, placed.poses)


def test_planted_feet_lie_flat_and_a_tilted_sole_reads_as_its_height_difference():
    """``planted_heel_toe_difference``: ~0 for flat feet; turning both ankles toe-up by 4 deg lifts the toe's sole
    point above the heel's by about the foot's length times sin(4 deg), and those frames still read as planted."""
    from avatarposer.data.floor import planted_heel_toe_difference, planted_mask
    from scipy.spatial.transform import Rotation

    flat = synthetic_motion("reach", seconds=3.0, seed=1)
    assert np.abs(planted_heel_toe_difference(flat)).max() < 1e-3
    tilted = dataclasses.replace(flat, poses=flat.poses.copy())
    for ankle in (7, 8):  # x > 0 is plantarflexion: -4 deg lifts the toes
        tilted.poses[:, ankle] = (Rotation.from_rotvec(flat.poses[:, ankle])
                                  * Rotation.from_euler("x", -4, degrees=True)).as_rotvec()
    rest = flat.rest_joints
    length = np.linalg.norm((rest[10] - rest[7])[[0, 2]])  # heel point to toe point, horizontally
    diff = planted_heel_toe_difference(tilted) - planted_heel_toe_difference(flat)
    np.testing.assert_allclose(diff, length * np.sin(np.radians(4)), rtol=0.15)
    pos, rot = tilted.forward_kinematics()
    points = sole_points(pos, rot, rest)
    assert planted_mask(points[:, 0], points[:, 2], tilted.fps).mean() > 0.5
    assert not planted_mask(points[:, 0] + [0, 0, 1.0] * np.arange(len(points))[:, None] * 0.01, points[:, 2],
                            tilted.fps).any()  # a heel rising 0.6 m/s is not planted


def test_level_planted_feet_levels_a_tilted_sole_and_keeps_every_joint():
    from avatarposer.data.floor import level_planted_feet, planted_heel_toe_difference
    from scipy.spatial.transform import Rotation

    flat = synthetic_motion("reach", seconds=3.0, seed=1)
    tilted = dataclasses.replace(flat, poses=flat.poses.copy())
    for ankle in (7, 8):  # a reader whose foot frame is 6 deg toe-up of the rig's
        tilted.poses[:, ankle] = (Rotation.from_rotvec(flat.poses[:, ankle])
                                  * Rotation.from_euler("x", -6, degrees=True)).as_rotvec()
    rest = tilted.rest_joints.copy()
    for ankle, toe in ((7, 10), (8, 11)):  # the toe joint where it was: the rest foot turned with the frame
        rest[toe] = rest[ankle] + Rotation.from_euler("x", 6, degrees=True).apply(rest[toe] - rest[ankle])
    tilted = dataclasses.replace(tilted, rest_joints=rest)
    assert np.abs(planted_heel_toe_difference(tilted)).min() > 0.005
    leveled = level_planted_feet(tilted)
    assert np.abs(planted_heel_toe_difference(leveled)).max() < 0.001
    np.testing.assert_allclose(leveled.forward_kinematics()[0], tilted.forward_kinematics()[0], atol=1e-9)
