"""Tests of sim_eval.replay: qpos layout, round trips and MuJoCo kinematics against the torch FK."""
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

import mjcf
from avatarposer.geometry.fk import forward_kinematics
from avatarposer.data.motion import Motion, MotionFileError
from avatarposer.geometry.rotations import axis_angle_to_matrix
from avatarposer.geometry.skeleton import NEUTRAL_REST_JOINTS
from sim_eval.replay import (KinematicReplay, check_motion, chunks, load_motion, motion_to_qpos, poses_to_qpos,
                             qpos_to_motion, replay_kinematics)


def _random_motion(n: int, seed: int = 0, rest=NEUTRAL_REST_JOINTS) -> Motion:
    rng = np.random.default_rng(seed)
    poses = Rotation.random(n * 22, random_state=seed).as_rotvec().reshape(n, 22, 3)
    return Motion(poses, rng.normal(0, 1.0, (n, 3)), rest, 60.0, "random")


def test_body_positions_match_torch_fk_on_10k_random_poses():
    rest = NEUTRAL_REST_JOINTS * np.array([1.05, 0.97, 1.0])  # not the neutral skeleton
    motion = _random_motion(10_000, rest=rest)
    model = mjcf.compile_humanoid(motion.skeleton)
    traj = replay_kinematics(model, motion_to_qpos(motion))
    pos, rot = forward_kinematics(axis_angle_to_matrix(torch.as_tensor(motion.poses)), torch.as_tensor(motion.trans),
                                  torch.as_tensor(rest))
    assert np.abs(traj.joint_positions() - pos.numpy()).max() < 1e-5
    mats = Rotation.from_quat(traj.joint_quaternions().reshape(-1, 4), scalar_first=True).as_matrix()
    assert np.abs(mats.reshape(rot.shape) - rot.numpy()).max() < 1e-6
    assert np.abs(traj.xpos[:, 0]).max() == 0.0  # world body


def test_qpos_layout():
    motion = _random_motion(3)
    qpos = motion_to_qpos(motion)
    assert qpos.shape == (3, 91)
    np.testing.assert_allclose(qpos[:, :3], motion.trans + NEUTRAL_REST_JOINTS[0])
    model = mjcf.compile_humanoid()
    knee = model.jnt_qposadr[model.joint("right_knee").id]
    expected = Rotation.from_rotvec(motion.poses[:, 5]).as_quat(scalar_first=True)
    np.testing.assert_allclose(qpos[:, knee:knee + 4], expected)


@pytest.mark.parametrize("joint_type", ["ball", "hinge"])
def test_round_trip_and_hinge_model(joint_type):
    motion = _random_motion(200, seed=1)
    qpos = motion_to_qpos(motion, joint_type)
    back = qpos_to_motion(qpos, motion.rest_joints, motion.fps)
    np.testing.assert_allclose(back.forward_kinematics()[0], motion.forward_kinematics()[0], atol=1e-9)
    model = mjcf.compile_humanoid(joint_type=joint_type)
    traj = KinematicReplay(model)(qpos)
    np.testing.assert_allclose(traj.joint_positions(), motion.forward_kinematics()[0], atol=1e-9)
    assert traj.geom_xmat.shape == (200, model.ngeom, 3, 3) and traj.site_xpos.shape == (200, model.nsite, 3)
    assert traj.self_contacts is None


def test_self_contacts_ignore_the_floor():
    motion = Motion(np.zeros((2, 22, 3)), np.array([[0, 0, -5.0], [0, 0, 0]]), NEUTRAL_REST_JOINTS, 60.0)
    traj = replay_kinematics(mjcf.compile_humanoid(), motion_to_qpos(motion), self_contacts=True)
    np.testing.assert_array_equal(traj.self_contacts, [0, 0])  # lying T-pose, deep under the floor in frame 0


def test_bad_shapes():
    model = mjcf.compile_humanoid()
    with pytest.raises(ValueError, match=r"qpos must have shape \(T, 91\) for this model"):
        replay_kinematics(model, np.zeros((4, 70)))
    with pytest.raises(ValueError, match="qpos must have shape"):
        qpos_to_motion(np.zeros((4, 12)), NEUTRAL_REST_JOINTS, 60.0)
    with pytest.raises(ValueError, match="joint_type must be"):
        motion_to_qpos(_random_motion(1), "slide")


@pytest.mark.parametrize("field, value, message", [
    ("poses", 1e30, r"poses beyond 1000 rad"), ("trans", 1e6, r"trans beyond 1000 m"),
    ("frames", 1, r"1 frame\(s\); MuJoCo replay and its metrics need at least 2")])
def test_unreplayable_motion_files_are_refused_naming_the_file(tmp_path, field, value, message):
    motion = _random_motion(1 if field == "frames" else 5)
    arrays = {"poses": motion.poses, "trans": motion.trans, "rest_joints": motion.rest_joints, "fps": 60.0,
              "source": "test"}
    if field != "frames":
        arrays[field] = np.full_like(arrays[field], value)
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    with pytest.raises(MotionFileError, match=f"{path}: {message}"):
        load_motion(path)


def test_motion_to_qpos_refuses_a_single_frame_and_values_set_after_construction():
    with pytest.raises(MotionFileError, match=r"random: 1 frame\(s\)"):
        motion_to_qpos(_random_motion(1))
    motion = _random_motion(3)
    motion.trans = np.full((3, 3), 1e6)
    with pytest.raises(MotionFileError, match="random: trans beyond"):
        motion_to_qpos(motion)


def test_chunks_cover_the_clip_with_clipped_halos():
    got = list(chunks(10, 4, halo=2))
    assert [(c.start, c.stop, c.ext_start, c.ext_stop) for c in got] == [(0, 4, 0, 6), (4, 8, 2, 10), (8, 10, 6, 10)]
    frames = np.arange(10)
    assert np.concatenate([frames[c.ext_start:c.ext_stop][c.core] for c in got]).tolist() == frames.tolist()
    assert [(c.start, c.stop) for c in chunks(3, 10)] == [(0, 3)] and list(chunks(0, 5)) == []
    with pytest.raises(ValueError, match="chunk size must be >= 1"):
        list(chunks(10, 0))


def test_poses_to_qpos_of_any_frames_is_motion_to_qpos():
    motion = _random_motion(20, seed=2)
    for joint_type in ("ball", "hinge"):
        whole = motion_to_qpos(motion, joint_type)
        rows = [3, 3, 17, 0]
        np.testing.assert_array_equal(poses_to_qpos(motion.poses[rows], motion.trans[rows], motion.rest_joints,
                                                    joint_type), whole[rows])


def test_a_long_motion_is_checked_in_chunks_that_name_their_frames():
    """Chunks of 4 frames overlapping by one: a NaN at frame 9 is found, named by the chunk's frames."""
    motion = _random_motion(12)
    assert check_motion(motion, chunk_frames=4) is motion
    motion.poses[9, 5, 0] = np.nan
    with pytest.raises(MotionFileError, match=r"random frames \[8:12\]: poses contains NaN or inf \(first at index 1\)"):
        check_motion(motion, chunk_frames=4)
    motion.poses[9, 5, 0] = 0.0
    motion.trans[4] = 1e6  # first frame of a chunk, last of the one before
    with pytest.raises(MotionFileError, match=r"random frames \[0:5\]: trans beyond 1000 m \(first at index 4\)"):
        check_motion(motion, chunk_frames=4)
    with pytest.raises(MotionFileError, match=r"^random: trans beyond"):  # one chunk: the message is the whole motion's
        check_motion(motion)
