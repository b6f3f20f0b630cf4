"""Motion <-> MuJoCo ``qpos`` for the SMPL-22 humanoid of :mod:`mjcf`, and kinematic replay.

``qpos`` layout (ball model, ``nq = 7 + 21 * 4 = 91``): ``qpos[0:3]`` the pelvis
world position (``trans + rest_joints[0]``), ``qpos[3:7]`` the root global
orientation (wxyz, body frame -> world), then one wxyz quaternion per ball
joint, the joint's local rotation, in MuJoCo body order: ``qpos[7 + 4 i: 11 + 4 i]``
is SMPL joint ``mjcf.BODY_JOINTS[i + 1]``. Hinge models (``nq = 7 + 21 * 3``)
hold intrinsic x-y-z Euler angles [rad] per joint instead.

Every motion enters MuJoCo through :func:`motion_to_qpos`, which refuses, with
a :class:`~avatarposer.data.motion.MotionFileError`, motions that
:meth:`Motion.validate <avatarposer.data.motion.Motion.validate>` refuses (NaN,
rotation vectors beyond ``avatarposer.geometry.skeleton.MAX_ROTVEC_NORM`` rad, positions
beyond ``MAX_POSITION`` m) and motions of fewer than ``MIN_FRAMES`` frames.
Commands load files with :func:`load_motion`, whose errors name the file.

Long motions are replayed in chunks of ``CHUNK_FRAMES`` frames (:func:`chunks`):
the metrics, the renderer and the tracker hold MuJoCo state for one chunk (plus
a few frames of overlap) at a time, so their memory does not grow with the clip.
"""
from __future__ import annotations

import copy
import dataclasses
from collections.abc import Iterator

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from avatarposer.errors import AvatarPoserError
from avatarposer.data.motion import Motion, MotionFileError
from avatarposer.geometry.skeleton import NUM_JOINTS
from mjcf.humanoid import BODY_JOINTS, FLOOR_GEOM, JOINT_BODIES

NQ_BALL = 7 + 4 * (NUM_JOINTS - 1)
NQ_HINGE = 7 + 3 * (NUM_JOINTS - 1)
_CHILD_JOINTS = list(BODY_JOINTS[1:])  # SMPL joints of the non-root bodies, in qpos order
MIN_FRAMES = 2  # velocities, contacts, skating and video need at least one frame pair
CHUNK_FRAMES = 10_000  # frames of MuJoCo state held at once by the metrics, renderer and tracker


@dataclasses.dataclass(frozen=True)
class Chunk:
    """Frames ``start:stop`` of a clip, computed from frames ``ext_start:ext_stop`` (the chunk and its halo)."""

    start: int
    stop: int
    ext_start: int
    ext_stop: int

    @property
    def core(self) -> slice:
        """The chunk's own frames within arrays over ``ext_start:ext_stop``."""
        return slice(self.start - self.ext_start, self.stop - self.ext_start)


def chunks(num_frames: int, size: int = CHUNK_FRAMES, halo: int = 0) -> Iterator[Chunk]:
    """Consecutive :class:`Chunk` s of ``size`` frames covering ``0:num_frames``, each widened by ``halo``
    frames on either side (clipped to the clip), so a computation whose frame t depends on frames
    t - halo .. t + halo is exact on each chunk's core."""
    if size < 1 or halo < 0:
        raise AvatarPoserError(f"chunk size must be >= 1 and halo >= 0, got {size} and {halo}")
    for start in range(0, num_frames, size):
        stop = min(start + size, num_frames)
        yield Chunk(start, stop, max(0, start - halo), min(num_frames, stop + halo))


def check_motion(motion: Motion, where: str | None = None, chunk_frames: int = CHUNK_FRAMES) -> Motion:
    """``motion`` if MuJoCo can replay it; else :class:`MotionFileError` naming ``where`` (default its source).

    Re-runs :meth:`Motion.validate` (the fields may have been assigned since
    construction) and requires at least ``MIN_FRAMES`` frames. A motion longer than
    ``chunk_frames`` is validated in chunks overlapping by one frame (so checks of frame
    pairs see every pair), whose messages name the chunk as a slice, e.g. ``where frames [10000:20001]``
    (indices in the message count from its start): validating a long motion at once takes about
    1 KB of temporaries per frame.
    """
    where = where or motion.source or "motion"
    poses, trans = motion.poses, motion.trans
    if (isinstance(poses, np.ndarray) and isinstance(trans, np.ndarray) and poses.ndim == 3
            and len(poses) > chunk_frames and trans.shape[:1] == poses.shape[:1]):
        for chunk in chunks(len(poses), chunk_frames):
            part = copy.copy(motion)  # no __init__: the fields are views, nothing is copied or converted
            part.poses, part.trans = poses[chunk.start:chunk.stop + 1], trans[chunk.start:chunk.stop + 1]
            part.validate(f"{where} frames [{chunk.start}:{min(chunk.stop + 1, len(poses))}]")
    else:
        motion.validate(where)
    if motion.num_frames < MIN_FRAMES:
        raise MotionFileError(f"{where}: {motion.num_frames} frame(s); MuJoCo replay and its metrics need at least "
                              f"{MIN_FRAMES}")
    return motion


def load_motion(path) -> Motion:
    """:meth:`Motion.load` ``path`` and :func:`check_motion` it; errors are :class:`MotionFileError` naming ``path``."""
    return check_motion(Motion.load(path), str(path))


def motion_to_qpos(motion: Motion, joint_type: str = "ball") -> np.ndarray:
    """(T, nq) ``qpos`` of ``motion`` for a humanoid with ``joint_type`` joints (layout in the module docstring).

    Raises :class:`MotionFileError` for motions MuJoCo cannot replay (see :func:`check_motion`).
    """
    if joint_type not in ("ball", "hinge"):
        raise AvatarPoserError(f"joint_type must be 'ball' or 'hinge', got {joint_type!r}")
    check_motion(motion)
    return poses_to_qpos(motion.poses, motion.trans, motion.rest_joints, joint_type)


def poses_to_qpos(poses: np.ndarray, trans: np.ndarray, rest_joints: np.ndarray,
                  joint_type: str = "ball") -> np.ndarray:
    """(T, nq) ``qpos`` of (T, 22, 3) ``poses`` [rad], (T, 3) ``trans`` [m] and (22, 3) ``rest_joints`` [m].

    Row t depends on frame t only, so frames of a motion that :func:`check_motion` accepted (a chunk,
    any selection) convert without checking again: :func:`motion_to_qpos` is this after the check.
    """
    if joint_type not in ("ball", "hinge"):
        raise AvatarPoserError(f"joint_type must be 'ball' or 'hinge', got {joint_type!r}")
    t = len(poses)
    root = np.concatenate([trans + rest_joints[0], Rotation.from_rotvec(poses[:, 0]).as_quat(scalar_first=True)], 1)
    rots = Rotation.from_rotvec(poses[:, _CHILD_JOINTS].reshape(-1, 3))
    local = rots.as_quat(scalar_first=True) if joint_type == "ball" else rots.as_euler("XYZ")
    return np.concatenate([root, local.reshape(t, -1)], 1)


def qpos_to_motion(qpos: np.ndarray, rest_joints: np.ndarray, fps: float, source: str = "") -> Motion:
    """Inverse of :func:`motion_to_qpos`; the joint type is read from ``qpos.shape[1]`` (91 ball, 70 hinge)."""
    qpos = np.asarray(qpos, dtype=np.float64)
    if qpos.ndim != 2 or qpos.shape[1] not in (NQ_BALL, NQ_HINGE):
        raise AvatarPoserError(f"qpos must have shape (T, {NQ_BALL}) (ball) or (T, {NQ_HINGE}) (hinge), got "
                               f"{qpos.shape}")
    t = qpos.shape[0]
    rest_joints = np.asarray(rest_joints, dtype=np.float64)
    poses = np.empty((t, NUM_JOINTS, 3))
    poses[:, 0] = Rotation.from_quat(qpos[:, 3:7], scalar_first=True).as_rotvec()
    if qpos.shape[1] == NQ_BALL:
        local = Rotation.from_quat(qpos[:, 7:].reshape(-1, 4), scalar_first=True)
    else:
        local = Rotation.from_euler("XYZ", qpos[:, 7:].reshape(-1, 3))
    poses[:, _CHILD_JOINTS] = local.as_rotvec().reshape(t, NUM_JOINTS - 1, 3)
    return Motion(poses, qpos[:, :3] - rest_joints[0], rest_joints, fps, source)


@dataclasses.dataclass(frozen=True)
class Trajectory:
    """World poses of a replayed ``qpos`` sequence (MuJoCo body/geom/site order).

    Attributes:
        xpos: (T, nbody, 3) body origins [m]; body 0 is the world.
        xquat: (T, nbody, 4) body orientations, wxyz.
        geom_xpos: (T, ngeom, 3) geom centres [m].
        geom_xmat: (T, ngeom, 3, 3) geom orientations (columns = geom axes in the world).
        site_xpos: (T, nsite, 3) site positions [m].
        self_contacts: (T,) number of body-body contacts deeper than the replay's
            ``min_depth`` per frame (None unless requested).
        self_depth: (T,) summed penetration depth of those contacts per frame [m] (None unless requested).
    """

    xpos: np.ndarray
    xquat: np.ndarray
    geom_xpos: np.ndarray
    geom_xmat: np.ndarray
    site_xpos: np.ndarray
    self_contacts: np.ndarray | None = None
    self_depth: np.ndarray | None = None

    def joint_positions(self) -> np.ndarray:
        """(T, 22, 3) world joint positions [m] in SMPL order."""
        return self.xpos[:, list(JOINT_BODIES)]

    def joint_quaternions(self) -> np.ndarray:
        """(T, 22, 4) global joint rotations (wxyz) in SMPL order."""
        return self.xquat[:, list(JOINT_BODIES)]


class KinematicReplay:
    """Runs ``mj_kinematics`` (and optionally body-body ``mj_collision``) frame by frame on one ``MjData``.

    With ``self_contacts=True`` the replay uses a copy of the model whose floor
    does not collide, so every contact it counts is between two body geoms
    (parent-child pairs and pairs excluded in the model never collide); only
    contacts deeper than ``min_depth`` [m] count.
    """

    def __init__(self, model: mujoco.MjModel, self_contacts: bool = False, min_depth: float = 0.0):
        self.self_contacts = self_contacts
        self.min_depth = float(min_depth)
        if self_contacts:
            model = copy.deepcopy(model)
            floor = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, FLOOR_GEOM)
            if floor >= 0:
                model.geom_contype[floor] = 0
                model.geom_conaffinity[floor] = 0
        self.model = model
        self.data = mujoco.MjData(model)

    def __call__(self, qpos: np.ndarray) -> Trajectory:
        """Replay (T, nq) ``qpos``; returns the :class:`Trajectory`."""
        m, d = self.model, self.data
        qpos = np.asarray(qpos, dtype=np.float64)
        if qpos.ndim != 2 or qpos.shape[1] != m.nq:
            raise AvatarPoserError(f"qpos must have shape (T, {m.nq}) for this model, got {qpos.shape}")
        t = qpos.shape[0]
        xpos = np.empty((t, m.nbody, 3))
        xquat = np.empty((t, m.nbody, 4))
        gpos = np.empty((t, m.ngeom, 3))
        gmat = np.empty((t, m.ngeom, 9))
        spos = np.empty((t, m.nsite, 3))
        count = np.zeros(t, dtype=np.int64) if self.self_contacts else None
        depth = np.zeros(t) if self.self_contacts else None
        q, dx, dq, dg, dm, ds = d.qpos, d.xpos, d.xquat, d.geom_xpos, d.geom_xmat, d.site_xpos
        kinematics, collision = mujoco.mj_kinematics, mujoco.mj_collision
        limit = -self.min_depth
        for i in range(t):
            q[:] = qpos[i]
            kinematics(m, d)
            xpos[i] = dx
            xquat[i] = dq
            gpos[i] = dg
            gmat[i] = dm
            spos[i] = ds
            if count is not None:
                collision(m, d)
                if d.ncon:
                    dist = d.contact.dist[:d.ncon]
                    deep = dist[dist < limit]
                    count[i] = len(deep)
                    depth[i] = -deep.sum()
        return Trajectory(xpos, xquat, gpos, gmat.reshape(t, m.ngeom, 3, 3), spos, count, depth)


def replay_kinematics(model: mujoco.MjModel, qpos: np.ndarray, self_contacts: bool = False,
                      min_depth: float = 0.0) -> Trajectory:
    """World poses of bodies, geoms and sites for (T, nq) ``qpos`` (see :class:`KinematicReplay`)."""
    return KinematicReplay(model, self_contacts, min_depth)(qpos)
