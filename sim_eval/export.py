"""Targets for humanoid tracking controllers: dm_control reference trajectories, PHC pickles, MJCF.

``avatarposer export MOTION --format npz|h5|phc|mjcf --out PATH [--track [--residual-force]]``

Formats:

``h5`` -- the HDF5 layout of dm_control's reference-pose tracking data
(``dm_control/locomotion/mocap``: ``cmu_mocap_data`` files, read by
``HDF5TrajectoryLoader``). One group per clip with attributes ``dt`` and
``num_steps`` and groups ``walkers/walker_0`` and ``props`` (empty). The walker
group holds one dataset per ``WalkerPose`` field, shaped **(dim, T)** (time is
the last axis, as in dm_control): ``position`` (3), ``quaternion`` (4, wxyz),
``joints`` (84: the 21 ball-joint quaternions, wxyz, MuJoCo body order),
``joints_velocity`` (63), ``velocity`` (3), ``angular_velocity`` (3),
``center_of_mass`` (3), ``end_effectors`` (4 x 3), ``appendages`` (5 x 3),
``body_positions`` (22 x 3), ``body_quaternions`` (22 x 4); attributes ``name``,
``model`` (0, unspecified), ``mass`` [kg], ``end_effector_names``,
``appendage_names``; empty ``scaling`` and ``markers`` groups. Added for a
lossless round trip (ignored by dm_control): dataset ``smpl_rest_joints``
(22, 3) and attributes ``body_names``, ``fps`` and ``source``.

``npz`` -- the same fields as arrays with time first, the shapes of
dm_control's ``Trajectory.as_dict()`` (``end_effectors`` (T, 4, 3), ...) plus
``qpos`` (T, 91), ``qvel`` (T, 69), ``dt``, ``fps``, ``rest_joints`` (22, 3),
``source`` and the name lists.

Meaning of the fields (the humanoid of :mod:`mjcf` built for the motion's
skeleton): ``qpos`` is :func:`sim_eval.replay.motion_to_qpos`; ``qvel`` its
finite difference by ``mj_differentiatePos`` between frames ``t`` and ``t+1``
(the last frame repeats the one before; one frame: zeros), so the free joint's
``velocity`` is in the world frame and ``angular_velocity`` and the joint
velocities in each body's local frame, as MuJoCo defines them. ``position`` and
``quaternion`` are the pelvis (root) pose in the world. ``body_*`` are the world
poses of bodies 1..22 in MuJoCo body order (``body_names``). ``center_of_mass``
is the humanoid's centre of mass [m] (world). ``end_effectors`` (left/right
wrist, left/right sole) and ``appendages`` (the end effectors and the head) are
sites relative to the pelvis, in the pelvis frame (dm_control's egocentric
end-effector observation). Units: metres, seconds, radians.

``phc`` -- a plain pickle (PHC opens its motion files with ``joblib.load``,
which reads plain pickles) of a dict ``{clip_name: entry}`` in the layout of PHC's ``convert_amass_data.py``
(Luo et al., ICCV 2023) with ``upright_start``; ``docs/exports.md`` says how PHC reads each key:

* ``pose_aa`` (N, 72) float64 array: SMPL axis-angle [rad], SMPL joint order, the hand joints
  22 and 23 zero;
* ``trans_orig`` (N, 3) float64 array: AMASS ``trans`` [m];
* ``root_trans_offset`` (N, 3) **torch.float64 tensor** (PHC calls ``.clone()`` on it and multiplies
  it by a float64 matrix): the pelvis world position, ``trans + rest_joints[0]`` [m];
* ``pose_quat_global`` (N, 24, 4): global joint rotations as **xyzw** quaternions
  (scipy order, *not* MuJoCo's wxyz), in PHC's MuJoCo joint order
  (``PHC_JOINT_NAMES``), right-multiplied by the inverse of the upright
  rotation ``UPRIGHT_XYZW`` = (0.5, 0.5, 0.5, 0.5), i.e. relative to PHC's
  z-up humanoid rest frame; ``pose_quat`` (N, 24, 4) the matching local rotations;
* ``beta`` (16,): betas fitted to the motion's skeleton when a body model is given
  (:func:`fit_betas`; a 10-beta SMPL model's are padded with zeros), else zeros (PHC's neutral body);
  ``gender`` "neutral", "male" or "female" (the body model's); ``fps`` (float);
* ``gender_beta`` (17,): ``[PHC_GENDERS[gender], *beta]``, the row PHC's humanoid builder reads per
  environment (``robot.has_shape_variation``);
* the subject's skeleton, for building the body without a body model: ``smpl_rest_joints`` (22, 3)
  [m] the rest joints in the SMPL body frame (y up, facing +z), SMPL joint order;
  ``skeleton_offsets`` (22, 3) [m] each joint's rest offset from its parent (row 0 the rest pelvis);
  ``skeleton_height`` [m] (:attr:`Skeleton.height <avatarposer.geometry.skeleton.Skeleton.height>`);
* with a body model only: ``beta_fit_residual`` [m] the RMS and ``beta_fit_max_error`` [m] the
  largest distance between the model's fitted rest joints and the skeleton's (both relative to the
  pelvis), ``beta_body_model`` the model file.

``mjcf`` -- the subject's humanoid as MJCF XML (:func:`mjcf.humanoid_xml`).
"""
from __future__ import annotations

import dataclasses
import os
import pickle
from pathlib import Path

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

import mjcf
from avatarposer.atomic import atomic_path, write_text
from avatarposer.data.body_model import BodyModel, load_body_model
from avatarposer.errors import AvatarPoserError
from avatarposer.data.motion import Motion
from avatarposer.data.npz import read_npz_headers
from avatarposer.data.safe_pickle import TensorUnpickler, UnsafePickleError
from avatarposer.geometry.skeleton import HAND_JOINTS, NEUTRAL_REST_JOINTS, NUM_JOINTS, PARENTS, InputError, Skeleton
from sim_eval.replay import check_motion, motion_to_qpos, qpos_to_motion

FORMATS = ("npz", "h5", "phc", "mjcf")
SUFFIX_FORMATS = {".npz": "npz", ".h5": "h5", ".hdf5": "h5", ".pkl": "phc", ".xml": "mjcf"}
END_EFFECTOR_SITES: tuple[str, ...] = ("left_wrist_site", "right_wrist_site", "left_foot_site", "right_foot_site")
APPENDAGE_SITES: tuple[str, ...] = END_EFFECTOR_SITES + ("head_site",)
# dm_control WalkerPose fields, in mocap_pb2 order.
WALKER_FIELDS: tuple[str, ...] = ("position", "quaternion", "joints", "center_of_mass", "end_effectors", "velocity",
                                  "angular_velocity", "joints_velocity", "appendages", "body_positions",
                                  "body_quaternions")
# PHC's joint order (SMPL_MUJOCO_NAMES in smpl_sim / uhc) and the SMPL joint of each; hands are SMPL 22, 23.
PHC_JOINT_NAMES: tuple[str, ...] = (
    "Pelvis", "L_Hip", "L_Knee", "L_Ankle", "L_Toe", "R_Hip", "R_Knee", "R_Ankle", "R_Toe", "Torso", "Spine",
    "Chest", "Neck", "Head", "L_Thorax", "L_Shoulder", "L_Elbow", "L_Wrist", "L_Hand", "R_Thorax", "R_Shoulder",
    "R_Elbow", "R_Wrist", "R_Hand")
PHC_TO_SMPL: tuple[int, ...] = (0, 1, 4, 7, 10, 2, 5, 8, 11, 3, 6, 9, 12, 15, 13, 16, 18, 20, 22, 14, 17, 19, 21, 23)
_SMPL24_PARENTS = PARENTS + (20, 21)
PHC_PARENTS: tuple[int, ...] = tuple(-1 if j == 0 else PHC_TO_SMPL.index(_SMPL24_PARENTS[j]) for j in PHC_TO_SMPL)
UPRIGHT_XYZW = np.array([0.5, 0.5, 0.5, 0.5])  # PHC's upright_start rotation, scipy xyzw
PHC_NUM_BETAS = 16  # PHC's ``beta`` length (AMASS SMPL-H); SMPL's 10 are padded with zeros
PHC_GENDERS: dict[str, int] = {"neutral": 0, "male": 1, "female": 2}  # PHC's gender numbers (its mesh_parsers keys)
# [m^2] ridge of the beta fit: small against a beta's effect (~1e-2 m^2 summed over the joints), it only
# pins the directions the 22 joints do not see (face, fat) at zero instead of letting them run off.
BETA_RIDGE = 1e-4


class ExportFileError(InputError):
    """An exported file that cannot be read back; the message names the file and the problem."""


@dataclasses.dataclass(frozen=True)
class ReferenceTrajectory:
    """dm_control reference-trajectory features of a motion on its humanoid (time first; see module docstring).

    Attributes:
        qpos: (T, 91) humanoid ``qpos``. qvel: (T, 69) ``qvel``.
        position, quaternion: (T, 3) pelvis world position [m], (T, 4) orientation (wxyz).
        joints: (T, 84) ball-joint quaternions (wxyz). joints_velocity: (T, 63) [rad/s].
        velocity: (T, 3) pelvis linear velocity, world [m/s]. angular_velocity: (T, 3) local [rad/s].
        center_of_mass: (T, 3) [m]. end_effectors: (T, 4, 3), appendages: (T, 5, 3) [m], pelvis frame.
        body_positions: (T, 22, 3) [m], body_quaternions: (T, 22, 4) wxyz, MuJoCo body order.
        dt: seconds per frame. mass: humanoid mass [kg].
        rest_joints: (22, 3) the motion's skeleton. source: where the motion came from.
    """

    qpos: np.ndarray
    qvel: np.ndarray
    position: np.ndarray
    quaternion: np.ndarray
    joints: np.ndarray
    joints_velocity: np.ndarray
    velocity: np.ndarray
    angular_velocity: np.ndarray
    center_of_mass: np.ndarray
    end_effectors: np.ndarray
    appendages: np.ndarray
    body_positions: np.ndarray
    body_quaternions: np.ndarray
    dt: float
    mass: float
    rest_joints: np.ndarray
    source: str = ""

    @property
    def fps(self) -> float:
        return 1.0 / self.dt

    def to_motion(self) -> Motion:
        """The SMPL-22 motion these targets were made from."""
        return qpos_to_motion(self.qpos, self.rest_joints, self.fps, self.source)


def qpos_velocity(model: mujoco.MjModel, qpos: np.ndarray, dt: float) -> np.ndarray:
    """(T, nv) forward-difference velocities of (T, nq) ``qpos`` by ``mj_differentiatePos``; last row repeats."""
    qvel = np.zeros((len(qpos), model.nv))
    for t in range(len(qpos) - 1):
        mujoco.mj_differentiatePos(model, qvel[t], dt, qpos[t], qpos[t + 1])
    if len(qpos) > 1:
        qvel[-1] = qvel[-2]
    return qvel


def reference_trajectory(motion: Motion, model: mujoco.MjModel | None = None) -> ReferenceTrajectory:
    """dm_control-style tracking targets of ``motion`` on ``model`` (default: its own skeleton's humanoid)."""
    model = model if model is not None else mjcf.compile_humanoid(motion.skeleton)
    data = mujoco.MjData(model)
    qpos = motion_to_qpos(motion)
    dt = 1.0 / motion.fps
    qvel = qpos_velocity(model, qpos, dt)
    t = motion.num_frames
    pelvis = model.body(mjcf.BODY_NAMES[0]).id
    sites = [model.site(name).id for name in APPENDAGE_SITES]
    bodies = np.arange(1, 1 + len(mjcf.BODY_NAMES))
    com = np.empty((t, 3))
    appendages = np.empty((t, len(sites), 3))
    body_pos = np.empty((t, len(bodies), 3))
    body_quat = np.empty((t, len(bodies), 4))
    for i in range(t):
        data.qpos[:] = qpos[i]
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        com[i] = data.subtree_com[pelvis]
        root_mat = data.xmat[pelvis].reshape(3, 3)
        appendages[i] = (data.site_xpos[sites] - data.xpos[pelvis]) @ root_mat
        body_pos[i] = data.xpos[bodies]
        body_quat[i] = data.xquat[bodies]
    return ReferenceTrajectory(
        qpos=qpos, qvel=qvel, position=qpos[:, :3].copy(), quaternion=qpos[:, 3:7].copy(), joints=qpos[:, 7:].copy(),
        joints_velocity=qvel[:, 6:].copy(), velocity=qvel[:, :3].copy(), angular_velocity=qvel[:, 3:6].copy(),
        center_of_mass=com, end_effectors=appendages[:, :len(END_EFFECTOR_SITES)].copy(), appendages=appendages,
        body_positions=body_pos, body_quaternions=body_quat, dt=dt, mass=float(model.body_subtreemass[pelvis]),
        rest_joints=motion.rest_joints.copy(), source=motion.source)


def _names() -> dict[str, np.ndarray]:
    return {"body_names": np.array(mjcf.BODY_NAMES), "end_effector_names": np.array(END_EFFECTOR_SITES),
            "appendage_names": np.array(APPENDAGE_SITES)}


# ------------------------------------------------------------------ npz ---

def export_npz(motion: Motion, path: str | os.PathLike) -> Path:
    """Write the reference trajectory of ``motion`` as ``.npz`` (keys in the module docstring)."""
    path = Path(path)
    if path.suffix != ".npz":
        raise AvatarPoserError(f"{path}: npz exports must end in .npz")
    ref = reference_trajectory(motion)
    arrays = {f: getattr(ref, f) for f in ("qpos", "qvel", *WALKER_FIELDS)}
    with atomic_path(path) as tmp:
        np.savez(tmp, **arrays, dt=np.float64(ref.dt), fps=np.float64(motion.fps), mass=np.float64(ref.mass),
                 rest_joints=ref.rest_joints, source=np.str_(motion.source), **_names())
    return path


def load_npz(path: str | os.PathLike) -> ReferenceTrajectory:
    """Read a reference trajectory written by :func:`export_npz`."""
    path = Path(path)
    fields = [f.name for f in dataclasses.fields(ReferenceTrajectory)]
    if path.is_file():
        read_npz_headers(path, ExportFileError)  # sizes from the headers, before any loading
    try:
        with np.load(path, allow_pickle=False) as f:
            missing = [k for k in fields if k not in f.files]
            values = {k: f[k] for k in fields if k in f.files}
    except (OSError, ValueError) as exc:
        raise ExportFileError(f"{path}: cannot read as .npz ({exc})") from exc
    if missing:
        raise ExportFileError(f"{path}: not a reference-trajectory .npz, missing keys {missing}")
    values["dt"], values["mass"], values["source"] = float(values["dt"]), float(values["mass"]), str(values["source"])
    return ReferenceTrajectory(**values)


# ------------------------------------------------------------------- h5 ---

def export_h5(motion: Motion, path: str | os.PathLike, clip_name: str | None = None) -> Path:
    """Write ``motion`` as a dm_control reference-trajectory HDF5 file with one clip ``clip_name``."""
    import h5py

    path = Path(path)
    clip_name = clip_name or _clip_name(motion)
    ref = reference_trajectory(motion)
    t = motion.num_frames
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            clip = f.create_group(clip_name)
            clip.attrs["dt"] = ref.dt
            clip.attrs["num_steps"] = t
            clip.attrs["fps"] = motion.fps
            clip.attrs["source"] = motion.source
            clip.create_group("props")
            walker = clip.create_group("walkers").create_group("walker_0")
            walker.attrs["name"] = "smpl22_humanoid"
            walker.attrs["model"] = 0  # mocap_pb2.Walker.UNSPECIFIED
            walker.attrs["mass"] = ref.mass
            for key, names in _names().items():
                walker.attrs[key] = names.astype("S")
            walker.create_group("scaling")
            walker.create_group("markers")
            for field in WALKER_FIELDS:
                walker.create_dataset(field, data=getattr(ref, field).reshape(t, -1).T)
            walker.create_dataset("smpl_rest_joints", data=ref.rest_joints)
    return path


def load_h5(path: str | os.PathLike, clip_name: str | None = None) -> ReferenceTrajectory:
    """Read one clip (the only one if ``clip_name`` is None) of a file written by :func:`export_h5`."""
    import h5py

    path = Path(path)
    if not path.is_file():
        raise ExportFileError(f"{path}: no such file")
    with h5py.File(path, "r") as f:
        clip_name = _pick_clip(path, list(f.keys()), clip_name)
        clip = f[clip_name]
        try:
            walker = clip["walkers/walker_0"]
            t = int(clip.attrs["num_steps"])
            v = {field: np.asarray(walker[field]).T for field in WALKER_FIELDS}
            rest = np.asarray(walker["smpl_rest_joints"])
            dt, mass = float(clip.attrs["dt"]), float(walker.attrs["mass"])
            source = str(clip.attrs.get("source", ""))
        except KeyError as exc:
            raise ExportFileError(f"{path}: clip {clip_name!r} is not a reference trajectory of this humanoid "
                                  f"({exc})") from None
    qpos = np.concatenate([v["position"], v["quaternion"], v["joints"]], 1)
    qvel = np.concatenate([v["velocity"], v["angular_velocity"], v["joints_velocity"]], 1)
    shapes = {"end_effectors": 3, "appendages": 3, "body_positions": 3, "body_quaternions": 4}
    for field, width in shapes.items():
        v[field] = v[field].reshape(t, -1, width)
    return ReferenceTrajectory(qpos=qpos, qvel=qvel, dt=dt, mass=mass, rest_joints=rest, source=source, **v)


# ------------------------------------------------------------------ phc ---

@dataclasses.dataclass(frozen=True)
class BetaFit:
    """Betas of a body model fitted to a skeleton by :func:`fit_betas`.

    Attributes:
        betas: (B,) the model's betas (B = its number of shape directions).
        residual: RMS distance [m] between the model's rest joints for ``betas`` and the skeleton's,
            both relative to the pelvis, over joints 1-21.
        max_error: the largest of those distances [m].
        model: the body model file.
    """

    betas: np.ndarray
    residual: float
    max_error: float
    model: str


def fit_betas(body_model: BodyModel, rest_joints, ridge: float = BETA_RIDGE) -> BetaFit:
    """Betas whose rest joints best match (22, 3) ``rest_joints`` [m, SMPL body frame], by ridge least squares.

    The model's rest joints ``J_regressor @ (v_template + shapedirs @ betas)`` are linear in the betas;
    joints 1-21 relative to the pelvis (so a skeleton placed anywhere in the body frame fits alike) give
    63 equations, solved with ``ridge`` [m^2] times ``|betas|^2`` added (``BETA_RIDGE``).
    """
    rest = Skeleton(rest_joints, "fit_betas target").rest_joints
    regressor = body_model.J_regressor[:NUM_JOINTS]
    mean = regressor @ body_model.v_template  # (22, 3)
    dirs = np.einsum("jv,vcb->jcb", regressor, body_model.shapedirs)  # (22, 3, B)
    a = (dirs[1:] - dirs[:1]).reshape(-1, body_model.num_betas)
    target = ((rest[1:] - rest[:1]) - (mean[1:] - mean[:1])).reshape(-1)
    n = body_model.num_betas
    betas = np.linalg.lstsq(np.vstack([a, np.sqrt(ridge) * np.eye(n)]), np.r_[target, np.zeros(n)], rcond=None)[0]
    error = np.linalg.norm((a @ betas - target).reshape(-1, 3), axis=1)
    return BetaFit(betas, float(np.sqrt(np.mean(error ** 2))), float(error.max()), body_model.name)


def phc_entry(motion: Motion, body_model: BodyModel | str | os.PathLike | None = None,
              gender: str = "neutral") -> dict:
    """PHC's per-clip dict of ``motion`` (keys and conventions in the module docstring).

    ``body_model`` (a :class:`BodyModel` or its ``.npz``, of ``gender``): fit ``beta`` to the motion's
    skeleton with :func:`fit_betas`; without one ``beta`` is zeros and only the skeleton keys carry the
    subject's body. Raises :class:`~avatarposer.data.motion.MotionFileError` for motions
    :func:`sim_eval.replay.check_motion` refuses.
    """
    import torch

    check_motion(motion)
    if gender not in PHC_GENDERS:
        raise AvatarPoserError(f"gender must be one of {', '.join(PHC_GENDERS)}, got {gender!r}")
    n = motion.num_frames
    pose_aa = np.zeros((n, 24, 3))
    pose_aa[:, :22] = motion.poses
    _, global_rot = motion.forward_kinematics()
    global24 = np.concatenate([global_rot, global_rot[:, list(HAND_JOINTS)]], 1)  # hands: zero rotation from the wrists
    upright_inv = Rotation.from_quat(UPRIGHT_XYZW).inv()
    glob = Rotation.from_matrix(global24[:, list(PHC_TO_SMPL)].reshape(-1, 3, 3)) * upright_inv
    glob_mat = glob.as_matrix().reshape(n, 24, 3, 3)
    local = glob_mat.copy()
    parents = list(PHC_PARENTS[1:])
    local[:, 1:] = np.swapaxes(glob_mat[:, parents], -1, -2) @ glob_mat[:, 1:]
    skeleton = motion.skeleton
    beta = np.zeros(PHC_NUM_BETAS)
    fit_keys = {}
    if body_model is not None:
        if not isinstance(body_model, BodyModel):
            body_model = load_body_model(body_model)
        fit = fit_betas(body_model, skeleton.rest_joints)
        if fit.betas.size > PHC_NUM_BETAS:
            raise AvatarPoserError(f"{fit.model}: {fit.betas.size} shape directions; PHC reads {PHC_NUM_BETAS} betas")
        beta[:fit.betas.size] = fit.betas
        fit_keys = {"beta_fit_residual": fit.residual, "beta_fit_max_error": fit.max_error,
                    "beta_body_model": fit.model}
    return {
        "pose_aa": pose_aa.reshape(n, 72),
        "trans_orig": motion.trans.copy(),
        "root_trans_offset": torch.from_numpy(motion.trans + motion.rest_joints[0]),
        "pose_quat_global": glob.as_quat().reshape(n, 24, 4),
        "pose_quat": Rotation.from_matrix(local.reshape(-1, 3, 3)).as_quat().reshape(n, 24, 4),
        "beta": beta,
        "gender": gender,
        "fps": float(motion.fps),
        "gender_beta": np.r_[float(PHC_GENDERS[gender]), beta],
        "smpl_rest_joints": skeleton.rest_joints.copy(),
        "skeleton_offsets": skeleton.offsets,
        "skeleton_height": skeleton.height,
        **fit_keys,
    }


def export_phc(motion: Motion, path: str | os.PathLike, clip_name: str | None = None,
               body_model: BodyModel | str | os.PathLike | None = None, gender: str = "neutral") -> Path:
    """Write ``{clip_name: phc_entry(motion, body_model, gender)}`` as a plain pickle (protocol 4)."""
    path = Path(path)
    entry = phc_entry(motion, body_model, gender)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            pickle.dump({clip_name or _clip_name(motion): entry}, f, protocol=4)
    return path


def load_phc(path: str | os.PathLike, clip_name: str | None = None, *, trust: bool = False) -> Motion:
    """The motion of one clip (the only one if ``clip_name`` is None) of a PHC pickle.

    Uses ``pose_aa`` (first 22 joints), ``trans_orig`` (else ``root_trans_offset``
    minus the rest pelvis) and ``smpl_rest_joints`` (else the neutral skeleton).
    A PHC file is a pickle: pass ``trust=True`` only for a file from a source you trust
    (it is read with a restricted unpickler even then).
    """
    path = Path(path)
    if not path.is_file():
        raise ExportFileError(f"{path}: no such file")
    if not trust:
        raise ExportFileError(f"{path}: a PHC motion file is a pickle; read it only from a source you trust: "
                              "load_phc(path, trust=True)")
    try:
        with open(path, "rb") as f:
            clips = TensorUnpickler(f).load()  # numpy arrays, tensors and containers only: a crafted pickle runs nothing
    except UnsafePickleError as exc:
        raise ExportFileError(f"{path}: {exc} (a joblib-compressed file: load it and re-save it as a plain pickle)") from None
    except Exception as exc:  # truncated or not a pickle
        raise ExportFileError(f"{path}: cannot read as a pickle ({exc})") from exc
    if not isinstance(clips, dict):
        raise ExportFileError(f"{path}: a PHC motion file holds a dict of clips, got {type(clips).__name__}")
    name = _pick_clip(path, list(clips), clip_name)
    entry = clips[name]
    where = f"{path}: clip {str(name)[:60]!r}"
    if not isinstance(entry, dict):
        raise ExportFileError(f"{where}: a PHC motion entry is a dict, got {type(entry).__name__}")
    missing = [k for k in ("pose_aa", "fps") if k not in entry] + (
        [] if "trans_orig" in entry or "root_trans_offset" in entry else ["trans_orig or root_trans_offset"])
    if missing:
        raise ExportFileError(f"{where}: not a PHC motion entry, missing keys {missing}")
    pose_aa = _phc_array(entry["pose_aa"], "pose_aa", where)
    if pose_aa.ndim != 2 or pose_aa.shape[1] % 3 or pose_aa.shape[1] < 3 * NUM_JOINTS:
        raise ExportFileError(f"{where}: pose_aa must have shape (N, 3J) with J >= 22 joints, got {pose_aa.shape}")
    rest = _phc_array(entry.get("smpl_rest_joints", NEUTRAL_REST_JOINTS), "smpl_rest_joints", where)
    if rest.shape != (NUM_JOINTS, 3):
        raise ExportFileError(f"{where}: smpl_rest_joints must have shape (22, 3), got {rest.shape}")
    key = "trans_orig" if "trans_orig" in entry else "root_trans_offset"
    trans = _phc_array(entry[key], key, where)
    if trans.shape != (len(pose_aa), 3):
        raise ExportFileError(f"{where}: {key} must have shape ({len(pose_aa)}, 3) to match pose_aa, got {trans.shape}")
    trans = trans - (0.0 if key == "trans_orig" else rest[0])
    fps = _phc_array(entry["fps"], "fps", where)
    if fps.size != 1:
        raise ExportFileError(f"{where}: fps must be a single number, got shape {fps.shape}")
    try:
        return Motion(pose_aa.reshape(len(pose_aa), -1, 3)[:, :NUM_JOINTS], trans, rest, float(fps.reshape(())),
                      str(path)).check_plausible()  # a standing body, no teleports
    except ValueError as exc:  # MotionFileError: shapes, NaN, physical ranges, an absurd body
        raise ExportFileError(f"{path}: not a PHC motion entry ({exc})") from None


def _phc_array(value, key: str, where: str) -> np.ndarray:
    """``value`` (an array, tensor, list or number of a PHC entry) as float64; ExportFileError unless real numbers."""
    try:
        if hasattr(value, "detach") and hasattr(value, "numpy"):  # a torch tensor (root_trans_offset)
            value = value.detach().cpu()
            if value.is_complex() or not (value.is_floating_point() or str(value.dtype).startswith("torch.int")):
                raise TypeError(f"a tensor of dtype {value.dtype}")
            value = value.double().numpy()
        raw = np.asarray(value)
    except (TypeError, ValueError, RuntimeError) as exc:  # ragged nesting; a tensor of no real dtype
        raise ExportFileError(f"{where}: {key} must be an array of numbers ({str(exc)[:100]})") from None
    if raw.dtype.kind not in "iuf":
        raise ExportFileError(f"{where}: {key} must hold real numbers, got {type(value).__name__} of dtype {raw.dtype}")
    return raw.astype(np.float64)


# ----------------------------------------------------------------- mjcf ---

def export_mjcf(motion: Motion, path: str | os.PathLike) -> Path:
    """Write the MJCF of the humanoid for ``motion``'s skeleton."""
    path = Path(path)
    write_text(path, mjcf.humanoid_xml(motion.skeleton))
    return path


# --------------------------------------------------------------- common ---

def _clip_name(motion: Motion) -> str:
    return Path(motion.source).stem if motion.source else "clip"


def _pick_clip(path: Path, names: list[str], clip_name: str | None) -> str:
    if clip_name is None:
        if len(names) != 1:
            raise ExportFileError(f"{path}: holds {len(names)} clips ({', '.join(map(str, names[:5]))}); name one")
        return names[0]
    if clip_name not in names:
        raise ExportFileError(f"{path}: no clip {clip_name!r}; clips: {', '.join(map(str, names[:10]))}")
    return clip_name


def export_motion(motion: Motion, path: str | os.PathLike, fmt: str | None = None,
                  clip_name: str | None = None, body_model: BodyModel | str | os.PathLike | None = None,
                  gender: str = "neutral") -> Path:
    """Export ``motion`` to ``path`` in format ``fmt`` (one of ``FORMATS``; default from the suffix).

    ``body_model`` and ``gender`` are for ``phc`` only (:func:`phc_entry`). Motions that
    :func:`sim_eval.replay.check_motion` refuses (non-finite or non-physical values, fewer than
    ``MIN_FRAMES`` frames) raise :class:`~avatarposer.data.motion.MotionFileError` before anything is
    written; ``mjcf``, which uses only the skeleton, needs :meth:`Motion.validate` alone.
    """
    path = Path(path)
    fmt = fmt or SUFFIX_FORMATS.get(path.suffix.lower())
    if fmt not in FORMATS:
        raise AvatarPoserError(f"{path}: cannot tell the export format from the suffix; pass one of "
                               f"{', '.join(FORMATS)}")
    if fmt != "phc" and (body_model is not None or gender != "neutral"):
        raise AvatarPoserError(f"{path}: a body model and gender are used by the phc format only, not {fmt}")
    if fmt == "mjcf":
        motion.validate()
    else:
        check_motion(motion)
    if fmt == "npz":
        return export_npz(motion, path)
    if fmt == "h5":
        return export_h5(motion, path, clip_name)
    if fmt == "phc":
        return export_phc(motion, path, clip_name, body_model, gender)
    return export_mjcf(motion, path)
