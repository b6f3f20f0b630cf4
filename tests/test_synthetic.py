import numpy as np
import pytest

from avatarposer.geometry.skeleton import BODY_TO_WORLD, FOOT_JOINTS, HEAD, Skeleton
from avatarposer.data.synthetic import GROUND_CLEARANCE, KINDS, synthetic_motion


@pytest.fixture(scope="module")
def clips():
    return {kind: synthetic_motion(kind, seed=3) for kind in KINDS}


def _fk(motion):
    pos, rot = motion.forward_kinematics()
    return pos, rot


@pytest.mark.parametrize("kind", KINDS)
def test_clip_is_upright_on_the_floor_and_does_not_skate(clips, kind):
    motion = clips[kind]
    assert motion.num_frames == 240 and motion.fps == 60.0 and motion.source == f"synthetic:{kind}:seed=3"
    pos, rot = _fk(motion)
    feet = pos[:, list(FOOT_JOINTS)]
    np.testing.assert_allclose(feet[..., 2].min(1), GROUND_CLEARANCE, atol=1e-9)  # lowest foot joint on the floor
    assert (pos[:, HEAD, 2] > pos[:, 0, 2] + 0.3).all()
    assert (rot[:, HEAD, 2, 1] > 0.9).all()  # the head's body-up axis (y) points up in the world
    lowest = feet[..., 2].argmin(1)
    speed = np.linalg.norm(np.diff(feet[..., :2], axis=0), axis=-1)[np.arange(len(lowest) - 1), lowest[1:]] * motion.fps
    assert np.percentile(speed, 95) < 0.05  # [m/s] the supporting foot stays put


def test_walk_goes_forward_at_walking_speed(clips):
    pos, _ = _fk(clips["walk"])
    forward = BODY_TO_WORLD @ [0.0, 0.0, 1.0]  # the body's +z in the world, yaw 0
    speed = (pos[-1, 0] - pos[0, 0]) @ forward / clips["walk"].duration
    assert 0.9 < speed < 1.5
    velocity = np.diff(pos[:, 0], axis=0) @ forward * clips["walk"].fps
    assert velocity.min() > -0.3  # [m/s] no backward jerks at the foot changes
    bob = np.ptp(pos[:, 0, 2])
    assert 0.02 < bob < 0.1  # pelvis rises and falls with the gait
    swing = np.ptp(pos[:, [10, 11], 2], axis=0)
    assert (swing > 0.1).all()  # both feet leave the floor


def test_turn_rotates_the_heading(clips):
    _, rot = _fk(clips["turn"])
    fwd = rot[:, 0, :, 2]  # pelvis forward (+z body) in the world
    yaw = np.unwrap(np.arctan2(fwd[:, 1], fwd[:, 0]))
    assert np.pi / 2 - 0.1 < abs(yaw[-1] - yaw[0]) < np.pi + 0.1


def test_reach_extends_one_arm_forward(clips):
    motion = clips["reach"]
    pos, rot = _fk(motion)
    forward = rot[:, 0, :, 2]
    reach = np.einsum("tjk,tk->tj", pos[:, [20, 21]] - pos[:, [0]], forward)  # wrists ahead of the pelvis [m]
    assert np.ptp(reach, axis=0).max() > 0.35


def test_crouch_lowers_the_pelvis_with_feet_planted(clips):
    pos, _ = _fk(clips["crouch"])
    assert np.ptp(pos[:, 0, 2]) > 0.2
    ankles = pos[:, [7, 8], :2]
    assert np.abs(ankles - ankles[0]).max() < 0.01


def test_seed_fps_and_skeleton(clips):
    a = synthetic_motion("walk", seed=3)
    np.testing.assert_array_equal(a.poses, clips["walk"].poses)
    assert not np.allclose(synthetic_motion("walk", seed=4).poses, a.poses)
    short = synthetic_motion("crouch", seconds=1.0, fps=30)
    assert short.num_frames == 30 and short.fps == 30
    tall = Skeleton(1.1 * Skeleton.neutral().rest_joints, "tall")
    np.testing.assert_array_equal(synthetic_motion("reach", skeleton=tall).rest_joints, tall.rest_joints)


def test_bad_arguments():
    with pytest.raises(ValueError, match="unknown synthetic motion kind 'jump'; choose one of walk, turn"):
        synthetic_motion("jump")
    with pytest.raises(ValueError, match="at least 2 frames"):
        synthetic_motion("walk", seconds=0.01)
