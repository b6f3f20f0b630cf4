"""Exports for tracking controllers: round trips of npz / h5 / PHC / MJCF, dm_control layout, CLI."""
from __future__ import annotations

import pickle
from pathlib import Path

import h5py
import joblib
import mujoco
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

import mjcf
from avatarposer.cli import main
from avatarposer.data.body_model import load_body_model
from avatarposer.data.motion import Motion, MotionFileError
from avatarposer.geometry.skeleton import BODY_TO_WORLD, NEUTRAL_REST_JOINTS, PARENTS, Skeleton
from sim_eval import export
from sim_eval.replay import motion_to_qpos


def _motion(num_frames=6, fps=30.0, rest_joints=NEUTRAL_REST_JOINTS * 1.05) -> Motion:
    """Random local rotations (< 1 rad), an upright root turning about z, a moving pelvis, a stretched skeleton."""
    rng = np.random.default_rng(0)
    poses = rng.normal(0.0, 0.3, (num_frames, 22, 3))
    yaw = Rotation.from_euler("z", np.linspace(0.0, 1.0, num_frames)[:, None])
    poses[:, 0] = (yaw * Rotation.from_matrix(BODY_TO_WORLD)).as_rotvec()
    trans = np.stack([np.linspace(0, 0.3, num_frames), np.zeros(num_frames), np.full(num_frames, 0.95)], 1)
    return Motion(poses, trans, rest_joints, fps, "tests/clip_a.npz")


def _smpl_model(path, num_betas=10):
    """A small body model in SMPL's ``.npz`` layout: 24 joints of 4 vertices each, 10 random shape directions.

    ``J_regressor`` averages each joint's vertices, so the mean shape's joints are the neutral ones.
    """
    rng = np.random.default_rng(1)
    joints = np.concatenate([NEUTRAL_REST_JOINTS, NEUTRAL_REST_JOINTS[[20, 21]] + [[0.08, 0, 0], [-0.08, 0, 0]]])
    offsets = rng.normal(0.0, 0.02, (24, 4, 3))
    v_template = (joints[:, None] + offsets - offsets.mean(1, keepdims=True)).reshape(96, 3)
    kintree = np.array([[2**32 - 1, *PARENTS[1:], 20, 21], range(24)], dtype=np.uint32)
    np.savez(path, v_template=v_template, shapedirs=rng.normal(0.0, 0.02, (96, 3, num_betas)),
             posedirs=np.zeros((96, 3, 207)), J_regressor=np.kron(np.eye(24), np.full((1, 4), 0.25)),
             kintree_table=kintree, weights=np.kron(np.eye(24), np.ones((4, 1))), f=np.array([[0, 1, 2]]))
    return path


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
    entry = joblib.load(path)["clip_a"]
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
    _assert_same_motion(export.load_phc(path, trust=True), motion)
    with pytest.raises(export.ExportFileError, match="is a pickle; read it only from a source you trust"):
        export.load_phc(path)


def test_phc_export_is_the_dict_phc_reads_with_joblib(tmp_path):
    motion = _motion()
    entry = joblib.load(export.export_phc(motion, tmp_path / "a.pkl", "clip_a"))["clip_a"]
    arrays = {"pose_aa": (6, 72), "trans_orig": (6, 3), "pose_quat_global": (6, 24, 4), "pose_quat": (6, 24, 4),
              "beta": (16,), "gender_beta": (17,), "smpl_rest_joints": (22, 3), "skeleton_offsets": (22, 3)}
    for key, shape in arrays.items():
        assert isinstance(entry[key], np.ndarray) and entry[key].shape == shape and entry[key].dtype == np.float64, key
    assert isinstance(entry["gender"], str) and isinstance(entry["fps"], float) and entry["fps"] == 30.0
    # What PHC's MotionLibSMPL.load_motion_with_skeleton does with root_trans_offset: clone, slice, rotate.
    offset = entry["root_trans_offset"]
    assert isinstance(offset, torch.Tensor) and offset.dtype == torch.float64 and offset.shape == (6, 3)
    heading = torch.from_numpy(Rotation.from_euler("z", 0.3).as_matrix().T)
    np.testing.assert_allclose(torch.matmul(offset.clone()[1:4], heading).numpy(),
                               motion.forward_kinematics()[0][1:4, 0] @ heading.numpy(), atol=1e-12)
    # Without a body model: neutral betas, and the subject's skeleton written out.
    assert not entry["beta"].any() and entry["gender"] == "neutral" and not entry["gender_beta"].any()
    assert "beta_fit_residual" not in entry
    np.testing.assert_allclose(entry["smpl_rest_joints"], motion.rest_joints)
    np.testing.assert_allclose(entry["skeleton_offsets"], motion.skeleton.offsets)
    assert entry["skeleton_height"] == pytest.approx(motion.skeleton.height)


def test_phc_betas_fit_the_skeleton_on_a_body_model(tmp_path):
    model_path = _smpl_model(tmp_path / "model.npz")
    model = load_body_model(model_path)
    true_betas = np.linspace(-1.5, 1.0, 10)
    subject = model.skeleton(true_betas)
    motion = _motion(rest_joints=subject.rest_joints)
    path = export.export_motion(motion, tmp_path / "a.pkl", clip_name="clip_a", body_model=model_path, gender="male")
    entry = joblib.load(path)["clip_a"]
    np.testing.assert_allclose(entry["beta"][:10], true_betas, atol=0.05)
    assert not entry["beta"][10:].any() and entry["gender"] == "male"
    np.testing.assert_array_equal(entry["gender_beta"], np.r_[1.0, entry["beta"]])
    assert entry["beta_fit_residual"] < 1e-3 and entry["beta_fit_max_error"] < 2e-3
    assert entry["beta_body_model"] == str(model_path)
    np.testing.assert_allclose(model.skeleton(entry["beta"]).rest_joints, subject.rest_joints, atol=2e-3)
    # A skeleton outside the model's shape space: the residual is the distance that is left, relative to the pelvis.
    child = Skeleton(NEUTRAL_REST_JOINTS * (1.37 / Skeleton.neutral().height))
    fit = export.fit_betas(model, child.rest_joints + [0.0, 0.3, 0.0])
    fitted = model.skeleton(fit.betas).rest_joints
    error = np.linalg.norm((fitted - fitted[0]) - (child.rest_joints - child.rest_joints[0]), axis=1)[1:]
    assert fit.residual == pytest.approx(np.sqrt(np.mean(error ** 2))) and fit.max_error == pytest.approx(error.max())
    assert fit.residual == pytest.approx(export.fit_betas(model, child.rest_joints).residual)


def test_h5_loads_with_dm_control_mocap_loader(tmp_path):
    import warnings

    from dm_control.locomotion.mocap import loader

    motion = _motion()
    path = export.export_h5(motion, tmp_path / "a.h5", "clip_a")
    trajectories = loader.HDF5TrajectoryLoader(str(path))
    assert trajectories.keys() == ("clip_a",)
    with warnings.catch_warnings():  # dm_control reads FieldDescriptor.label, deprecated in protobuf 6
        warnings.simplefilter("ignore", DeprecationWarning)
        trajectory = trajectories.get_trajectory("clip_a", zero_out_velocities=False)
    assert trajectory.dt == pytest.approx(1 / 30) and trajectory.num_steps == 6
    walker = {k.split("/")[1]: v for k, v in trajectory.as_dict().items()}
    pos, rot = motion.forward_kinematics()
    np.testing.assert_allclose(walker["position"], pos[:, 0], atol=1e-9)
    np.testing.assert_allclose(walker["quaternion"], Rotation.from_matrix(rot[:, 0]).as_quat(scalar_first=True),
                               atol=1e-9)
    np.testing.assert_allclose(walker["body_positions"], pos[:, list(mjcf.BODY_JOINTS)], atol=1e-9)
    body_rot = Rotation.from_quat(walker["body_quaternions"].reshape(-1, 4), scalar_first=True).as_matrix()
    np.testing.assert_allclose(body_rot.reshape(6, 22, 3, 3), rot[:, list(mjcf.BODY_JOINTS)], atol=1e-9)
    np.testing.assert_allclose(walker["joints"], motion_to_qpos(motion)[:, 7:], atol=1e-9)
    assert walker["end_effectors"].shape == (6, 4, 3) and walker["appendages"].shape == (6, 5, 3)


@pytest.mark.parametrize("fmt", ["npz", "h5", "phc"])
@pytest.mark.parametrize("field, index, value, message", [
    ("poses", (2, 5, 0), 1e30, r"poses beyond 1000 rad"),
    ("trans", (3, 2), 1e6, r"trans beyond 1000 m"),
    (None, None, None, r"1 frame\(s\).*at least 2"),
])
def test_export_refuses_non_physical_motions(tmp_path, fmt, field, index, value, message):
    motion = _motion()
    if field is None:
        motion = motion.slice(0, 1)
    else:
        getattr(motion, field)[index] = value  # assigned after construction, as a caller's bug would
    out = tmp_path / f"a.{ {'phc': 'pkl'}.get(fmt, fmt) }"
    with pytest.raises(MotionFileError, match=message):
        export.export_motion(motion, out, fmt)
    assert not out.exists()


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
    with pytest.raises(ValueError, match="phc format only, not h5"):
        export.export_motion(motion, tmp_path / "a.h5", body_model=tmp_path / "model.npz")
    with pytest.raises(ValueError, match="gender must be one of neutral, male, female"):
        export.export_motion(motion, tmp_path / "a.pkl", gender="other")
    (tmp_path / "bad.pkl").write_bytes(b"not a pickle")
    with pytest.raises(export.ExportFileError, match="bad.pkl"):
        export.load_phc(tmp_path / "bad.pkl", trust=True)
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


@pytest.mark.filterwarnings("ignore:Detected pickle protocol:UserWarning")  # torch.load on the crafted storage
def test_load_phc_never_runs_code_from_a_crafted_pickle(tmp_path):
    import os

    class Trap:
        def __reduce__(self):
            return (os.system, ("touch " + str(tmp_path / "pwned"),))

    with open(tmp_path / "trap.pkl", "wb") as f:
        pickle.dump({"clip": {"pose_aa": Trap()}}, f)
    with pytest.raises(export.ExportFileError, match="refusing to load"):
        export.load_phc(tmp_path / "trap.pkl", trust=True)
    # A tensor's storage bytes are read by torch.load(weights_only=True), never by a full unpickler.
    import torch.storage

    class TrapStorage:
        def __reduce__(self):
            return (torch.storage._load_from_bytes, (pickle.dumps(Trap()),))

    with open(tmp_path / "trap_tensor.pkl", "wb") as f:
        pickle.dump({"clip": {"root_trans_offset": TrapStorage()}}, f)
    with pytest.raises(export.ExportFileError, match=r"trap_tensor.pkl: cannot read"):
        export.load_phc(tmp_path / "trap_tensor.pkl", trust=True)
    assert not (tmp_path / "pwned").exists()


def test_phc_entries_of_the_wrong_types_raise_export_file_errors(tmp_path):
    motion = _motion()
    good = export.phc_entry(motion)
    cases = {
        "fps_none": ({**good, "fps": None}, r"clip 'c': fps must hold real numbers, got NoneType"),
        "fps_str": ({**good, "fps": "30"}, "fps must hold real numbers, got str"),
        "fps_list": ({**good, "fps": [30.0, 60.0]}, r"fps must be a single number, got shape \(2,\)"),
        "entry_list": ([1, 2], "clip 'c': a PHC motion entry is a dict, got list"),
        "no_pose": ({k: v for k, v in good.items() if k != "pose_aa"}, r"missing keys \['pose_aa'\]"),
        "pose_str": ({**good, "pose_aa": "walk"}, "pose_aa must hold real numbers"),
        "pose_0d": ({**good, "pose_aa": 5.0}, r"pose_aa must have shape \(N, 3J\) with J >= 22 joints, got \(\)"),
        "pose_ragged": ({**good, "pose_aa": [[0.0] * 72, [0.0]]}, "pose_aa must be an array of numbers"),
        "rest_shape": ({**good, "smpl_rest_joints": np.zeros(3)}, r"smpl_rest_joints must have shape \(22, 3\)"),
        "trans_none": ({k: v for k, v in good.items() if k != "trans_orig"} | {"root_trans_offset": None},
                       "root_trans_offset must hold real numbers"),
        "trans_nan": ({**good, "trans_orig": np.full((6, 3), np.nan)}, "not a PHC motion entry .*trans contains NaN"),
        "trans_2d": ({**good, "trans_orig": np.zeros((6, 2))}, r"trans_orig must have shape \(6, 3\) to match pose_aa"),
        "complex": ({k: v for k, v in good.items() if k != "trans_orig"}
                    | {"root_trans_offset": torch.zeros((6, 3), dtype=torch.complex64)},
                    "root_trans_offset must be an array of numbers"),
        "giant": ({**good, "smpl_rest_joints": NEUTRAL_REST_JOINTS * 3}, "not a PHC motion entry .*tall, outside"),
    }
    for name, (entry, message) in cases.items():
        with open(tmp_path / f"{name}.pkl", "wb") as f:
            pickle.dump({"c": entry}, f)
        with pytest.raises(export.ExportFileError, match=rf"{name}\.pkl: .*{message}") as info:
            export.load_phc(tmp_path / f"{name}.pkl", trust=True)
        assert len(str(info.value)) < 400
