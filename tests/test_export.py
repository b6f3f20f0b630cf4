"""Exports for tracking controllers: round trips of npz / h5 / PHC / MJCF, dm_control layout, CLI."""
from __future__ import annotations

import os
import pickle
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "osmesa")

import h5py  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

import mjcf  # noqa: E402
from avatarposer.cli import main  # noqa: E402
from avatarposer.motion import Motion  # noqa: E402
from avatarposer.skeleton import BODY_TO_WORLD, NEUTRAL_REST_JOINTS  # noqa: E402
from sim_eval import export  # noqa: E402
from sim_eval.replay import motion_to_qpos  # noqa: E402


def _motion(num_frames=6, fps=30.0) -> Motion:
    """Random local rotations (< 1 rad), an upright root turning about z, a moving pelvis, a stretched skeleton."""
    rng = np.random.default_rng(0)
    poses = rng.normal(0.0, 0.3, (num_frames, 22, 3))
    yaw = Rotation.from_euler("z", np.linspace(0.0, 1.0, num_frames)[:, None])
    poses[:, 0] = (yaw * Rotation.from_matrix(BODY_TO_WORLD)).as_rotvec()
    trans = np.stack([np.linspace(0, 0.3, num_frames), np.zeros(num_frames), np.full(num_frames, 0.95)], 1)
    return Motion(poses, trans, NEUTRAL_REST_JOINTS * 1.05, fps, "tests/clip_a.npz")


def _assert_same_motion(a: Motion, b: Motion, tol=1e-5):
    angle = (Rotation.from_rotvec(a.poses.reshape(-1, 3)).inv() * Rotation.from_rotvec(b.poses.reshape(-1, 3))).magnitude()
    assert angle.max() < tol
    np.testing.assert_allclose(a.trans, b.trans, atol=tol)
    np.testing.assert_allclose(a.rest_joints, b.rest_joints, atol=tol)
    np.testing.assert_allclose(a.forward_kinematics()[0], b.forward_kinematics()[0], atol=tol)
    assert a.fps == pytest.approx(b.fps)


def test_reference_trajectory_features_match_the_motion():
    motion = _motion()
    ref = export.reference_trajectory(motion)
    pos, _ = motion.forward_kinematics()
    # body_positions are the joints in MuJoCo body order.
    np.testing.assert_allclose(ref.body_positions, pos[:, list(mjcf.BODY_JOINTS)], atol=1e-9)
    np.testing.assert_allclose(ref.position, pos[:, 0], atol=1e-9)
    # qvel integrates frame t into frame t+1.
    model = mjcf.compile_humanoid(motion.skeleton)
    q = ref.qpos[2].copy()
    mujoco.mj_integratePos(model, q, ref.qvel[2], ref.dt)
    np.testing.assert_allclose(q, ref.qpos[3], atol=1e-9)
    np.testing.assert_allclose(ref.velocity[0], (pos[1, 0] - pos[0, 0]) * motion.fps, atol=1e-9)
    # Appendages: the head site relative to the pelvis, in the pelvis frame; end effectors are the first four.
    root = Rotation.from_quat(ref.quaternion[:, [1, 2, 3, 0]]).as_matrix()
    head = np.einsum("tji,tj->ti", root, pos[:, 15] - pos[:, 0])
    np.testing.assert_allclose(ref.appendages[:, 4], head, atol=1e-9)
    np.testing.assert_array_equal(ref.end_effectors, ref.appendages[:, :4])
    assert 40 < ref.mass < 120
    assert np.linalg.norm(ref.center_of_mass - pos[:, 0], axis=1).max() < 0.3


def test_npz_round_trip(tmp_path):
    motion = _motion()
    path = export.export_motion(motion, tmp_path / "a.npz")
    ref = export.load_npz(path)
    assert ref.qpos.shape == (6, 91) and ref.qvel.shape == (6, 69) and ref.body_quaternions.shape == (6, 22, 4)
    _assert_same_motion(ref.to_motion(), motion)
    with np.load(path) as f:
        assert list(f["end_effector_names"]) == list(export.END_EFFECTOR_SITES)


def test_h5_round_trip_and_dm_control_layout(tmp_path):
    motion = _motion()
    path = export.export_motion(motion, tmp_path / "a.h5", clip_name="clip_a")
    _assert_same_motion(export.load_h5(path).to_motion(), motion)
    import dm_control.locomotion.mocap as mocap

    # Same groups, datasets and attributes as dm_control's own reference trajectories; time on the last axis.
    with h5py.File(Path(mocap.__file__).parent / "test_trajectories.h5", "r") as theirs, h5py.File(path, "r") as ours:
        their_clip, our_clip = theirs[next(iter(theirs))], ours["clip_a"]
        assert {"dt", "num_steps"} <= set(our_clip.attrs) and set(our_clip) == set(their_clip)
        tw, ow = their_clip["walkers/walker_0"], our_clip["walkers/walker_0"]
        assert set(tw) <= set(ow) and set(tw.attrs) <= set(ow.attrs)
        for name in export.WALKER_FIELDS:
            assert ow[name].shape[1] == 6
        assert ow["body_positions"].shape == (66, 6) and ow["joints"].shape == (84, 6)


def test_phc_round_trip_and_conventions(tmp_path):
    motion = _motion()
    path = export.export_motion(motion, tmp_path / "a.pkl", fmt="phc", clip_name="clip_a")
    with open(path, "rb") as f:
        entry = pickle.load(f)["clip_a"]
    assert entry["pose_aa"].shape == (6, 72) and not entry["pose_aa"][:, 66:].any()
    assert entry["pose_quat_global"].shape == (6, 24, 4) and entry["beta"].shape == (16,)
    np.testing.assert_allclose(entry["root_trans_offset"], motion.forward_kinematics()[0][:, 0], atol=1e-9)
    # xyzw, PHC joint order, upright: undo the upright rotation to get the SMPL global rotations back.
    _, rot = motion.forward_kinematics()
    head = export.PHC_JOINT_NAMES.index("Head")
    glob = Rotation.from_quat(entry["pose_quat_global"][:, head]) * Rotation.from_quat(export.UPRIGHT_XYZW)
    np.testing.assert_allclose(glob.as_matrix(), rot[:, 15], atol=1e-9)
    # Local pose_quat composes back into the global ones along PHC's tree.
    local = Rotation.from_quat(entry["pose_quat"].reshape(-1, 4)).as_matrix().reshape(6, 24, 3, 3)
    g = Rotation.from_quat(entry["pose_quat_global"].reshape(-1, 4)).as_matrix().reshape(6, 24, 3, 3)
    elbow = export.PHC_JOINT_NAMES.index("L_Elbow")
    np.testing.assert_allclose(g[:, export.PHC_PARENTS[elbow]] @ local[:, elbow], g[:, elbow], atol=1e-9)
    _assert_same_motion(export.load_phc(path), motion)


def test_mjcf_export_compiles_and_matches_the_skeleton(tmp_path):
    motion = _motion()
    path = export.export_motion(motion, tmp_path / "subject.xml")
    model = mujoco.MjModel.from_xml_path(str(path))
    data = mujoco.MjData(model)
    data.qpos[:] = motion_to_qpos(motion)[3]
    mujoco.mj_kinematics(model, data)
    np.testing.assert_allclose(data.xpos[list(mjcf.JOINT_BODIES)], motion.forward_kinematics()[0][3], atol=1e-5)


def test_bad_files_and_formats_raise_clear_errors(tmp_path):
    motion = _motion()
    with pytest.raises(ValueError, match="export format"):
        export.export_motion(motion, tmp_path / "a.txt")
    (tmp_path / "bad.pkl").write_bytes(b"not a pickle")
    with pytest.raises(export.ExportFileError, match="bad.pkl"):
        export.load_phc(tmp_path / "bad.pkl")
    path = export.export_h5(motion, tmp_path / "a.h5", "clip_a")
    with pytest.raises(export.ExportFileError, match="no clip 'other'"):
        export.load_h5(path, "other")
    np.savez(tmp_path / "x.npz", a=1)
    with pytest.raises(export.ExportFileError, match="missing keys"):
        export.load_npz(tmp_path / "x.npz")


def test_cli_exports_by_suffix_and_names_the_clip_after_the_file(tmp_path, capsys):
    motion_path = _motion().save(tmp_path / "walk01.npz")
    assert main(["export", str(motion_path), "--out", str(tmp_path / "t.h5")]) == 0
    assert "wrote" in capsys.readouterr().out
    with h5py.File(tmp_path / "t.h5", "r") as f:
        assert list(f) == ["walk01"]
    assert main(["export", str(motion_path)]) == 2  # neither --out nor --track
    assert "--out" in capsys.readouterr().err


def test_load_phc_never_runs_code_from_a_crafted_pickle(tmp_path):
    import os

    class Trap:
        def __reduce__(self):
            return (os.system, ("touch " + str(tmp_path / "pwned"),))

    with open(tmp_path / "trap.pkl", "wb") as f:
        pickle.dump({"clip": {"pose_aa": Trap()}}, f)
    with pytest.raises(export.ExportFileError, match="refusing to load"):
        export.load_phc(tmp_path / "trap.pkl")
    assert not (tmp_path / "pwned").exists()
