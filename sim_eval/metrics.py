"""Physical plausibility of an SMPL-22 motion on the MuJoCo humanoid of :mod:`mjcf`.

Kinematic metrics (from one replay with ``mj_kinematics`` and body-body ``mj_collision``):

* foot skating: horizontal slip speed of the foot geoms (heel and toe)
  while in contact (:func:`contact_windows`). A frame pair is in contact by
  ``Thresholds.contact_rule`` (the toolkit's :class:`avatarposer.data.contact.ContactRule`) when
  the geom's lowest point is under ``contact_height`` in both frames AND moves
  vertically slower than ``contact_speed`` between them (a landing or lifting
  foot is not standing); a contact window is ``contact_window`` seconds of
  such pairs in a row (a foot brushing past the floor is not standing either).
  The slip of a window is the horizontal displacement of the material point
  that is lowest in its first frame, carried with the geom to its last frame,
  over the window's duration: rolling over a heel or toe edge is not skating,
  and a sustained slide is, while capture noise averages out.
  ``foot_skate_speed_cm_s`` is the mean and ``foot_skate_median_cm_s`` the
  median over contact windows (geom, start frame), ``foot_skate_ratio`` the
  share of window starts at which a contacting foot geom slips faster than
  ``skate_speed``, and ``foot_contact_ratio`` the share of frame pairs inside
  some contact window.
* ground penetration: depth of the lowest body point under the floor (z = 0),
  counted where deeper than ``penetration_tolerance``: mean over all frames, max, share of frames.
* floating: height of the lowest body point above the floor, counted where
  higher than ``penetration_tolerance`` (then no body part is near the floor)
  and the body is not in flight: mean over all frames and share of frames.
  Flight (``flight_ratio``) is a frame above the tolerance whose centre of
  mass falls with more than ``free_fall`` g, e.g. a running stride's ballistic
  phase, which is physical; a body hovering at any height is floating.
* jitter: mean norm of the joints' third time derivative [m/s^3] (``jitter_m_s3``): ``avatarposer.evaluate.metrics.jitter``
  of the replayed joints, the definition and aggregation of ``avatarposer eval``'s ``jitter``, which
  reports it in 10^2 m/s^3.
* self-penetration: contacts deeper than ``penetration_tolerance`` between body
  geoms that are neither parent and child nor excluded in the model: count per
  frame, ``self_penetration_mean_cm`` the mean depth per such contact (at least
  the tolerance whenever there is one), ``self_penetration_frame_cm`` the summed
  depth per frame averaged over all frames (0 without contacts, like
  ``penetration_mean_cm``), share of frames with any.
  ``self_penetration_floor_cm`` is the capture floor: the same per-frame depth
  measured on a second humanoid with every capsule and foot at its thinnest
  plausible size (``mjcf.build_humanoid(..., thin=True)``, same excluded pairs).
  What remains there is the capture's own doing (limbs passing closer than any
  body's could); ``self_penetration_excess_cm`` (the first less the floor) is
  the humanoid's share, the one the 0.2 cm bar applies to.

Dynamic plausibility: ``mj_inverse`` (constraints off, ``invdiscrete``) gives
the root wrench the motion needs, ``qfrc_inverse[0:6]`` (force [N] in the world
frame, torque [N m] about the pelvis in the pelvis frame), with velocities from
``mj_differentiatePos`` and accelerations by finite differences, averaged over
``residual_window`` (0.1 s: the momentum change over that window, not per-frame
capture noise). The ground may supply reaction forces inside a friction pyramid
at body points (box and mesh corners, lowest points of other geoms) lower than
``support_height`` somewhere in that window. What it cannot supply is the
residual, solved in two stages so newtons and newton-metres never share one fit
(:func:`ground_support`):

1. force: every contact point has the same pyramid, so the best total ground
   force is the needed force projected onto the pyramid (NNLS on its 4 edges);
   the rest is the residual force (``residual_force_n`` [N],
   ``residual_force_bw`` [body weights], ``residual_force_max_bw``);
2. torque: the per-point forces that sum to that total and best explain the
   needed torque (NNLS); the rest is the residual torque (``residual_torque_nm``
   [N m], ``residual_torque_m`` [N m per body weight, i.e. m]).

``contact_force_bw`` is the normal force the ground carries [body weights]. A
free fall has residual 0; a body held still in the air has residual force 1 bw.

Long clips: :func:`evaluate_plausibility` replays ``chunk_frames`` frames at a time
(each chunk with the frames of overlap its windows need: contact window, jerk,
residual window) and sums the scalars over the chunks, so memory stays flat in
the clip's length; every chunk size gives the same numbers (to rounding).
"""
from __future__ import annotations

import collections
import copy
import dataclasses
import functools
import math

import mujoco
import numpy as np
from scipy.optimize import nnls

from avatarposer.data.contact import contact_mask
from avatarposer.errors import AvatarPoserError
from avatarposer.evaluate.metrics import MIN_FRAMES as JITTER_MIN_FRAMES, jerk_per_frame
from avatarposer.data.motion import Motion
from avatarposer.geometry.rotations import quaternion_to_matrix_np
from avatarposer.geometry.skeleton import Skeleton
from mjcf.humanoid import FOOT_GEOMS, body_weight, compile_humanoid

from .replay import CHUNK_FRAMES, NQ_HINGE, Chunk, KinematicReplay, Trajectory, check_motion, chunks, poses_to_qpos
from .thresholds import Thresholds

KINEMATIC_KEYS: tuple[str, ...] = (
    "foot_skate_speed_cm_s", "foot_skate_ratio", "penetration_mean_cm", "penetration_max_cm", "penetration_ratio",
    "floating_mean_cm", "floating_ratio", "jitter_m_s3", "self_contacts_per_frame", "self_penetration_mean_cm",
    "self_contact_ratio", "foot_skate_median_cm_s", "foot_contact_ratio", "flight_ratio", "self_penetration_frame_cm",
    "self_penetration_floor_cm", "self_penetration_excess_cm",
)
DYNAMIC_KEYS: tuple[str, ...] = ("residual_force_bw", "residual_force_max_bw", "residual_torque_m", "contact_force_bw",
                                 "residual_force_n", "residual_torque_nm")


@dataclasses.dataclass(frozen=True)
class PlausibilityReport:
    """Scalars (``KINEMATIC_KEYS`` and, if computed, ``DYNAMIC_KEYS``) and per-frame curves.

    Curves: ``ground_height`` (T,) lowest body point [m]; ``flight`` (T,) 1 in flight, else 0; ``foot_slide`` (T-w,)
    fastest contacting foot geom per contact window starting at frame t [m/s] (0 without contact; w frame pairs);
    ``jerk`` (T-3,) mean joint jerk [m/s^3]; ``self_contacts`` (T,);
    ``self_depth`` (T,) summed depth [m]; with dynamics ``residual_force``,
    ``residual_torque``, ``contact_force`` (T,) (NaN at the first and last frame).
    """

    scalars: dict[str, float]
    curves: dict[str, np.ndarray]
    fps: float


@functools.lru_cache(maxsize=16)
def _cached_model(rest_bytes: bytes, joint_type: str = "ball", thin: bool = False) -> mujoco.MjModel:
    rest = np.frombuffer(rest_bytes, dtype=np.float64).reshape(22, 3)
    return compile_humanoid(Skeleton(rest.copy(), "motion"), joint_type=joint_type, thin=thin)


def humanoid_for(motion: Motion, joint_type: str = "ball", thin: bool = False) -> mujoco.MjModel:
    """The (cached) humanoid for ``motion``'s rest joints; ``thin``: the capture floor's (thinnest plausible)."""
    return _cached_model(np.ascontiguousarray(motion.rest_joints, dtype=np.float64).tobytes(), joint_type, thin)


# --------------------------------------------------------------- geometry ---
def geom_lowest_points(model: mujoco.MjModel, geom_xpos: np.ndarray, geom_xmat: np.ndarray,
                       geom_ids=None) -> np.ndarray:
    """(..., n, 3) lowest world point [m] of geoms ``geom_ids`` (default all); planes get z = +inf.

    Args:
        geom_xpos: (..., ngeom, 3) geom centres [m] of all geoms.
        geom_xmat: (..., ngeom, 3, 3) geom orientations (columns = geom axes).
        geom_ids: indices of the geoms wanted, or None for all.
    Handles spheres, capsules, cylinders, ellipsoids, boxes and meshes exactly.
    """
    geom_ids = np.arange(model.ngeom) if geom_ids is None else np.asarray(geom_ids)
    out = np.full((*geom_xpos.shape[:-2], len(geom_ids), 3), np.inf)
    ez = np.array([0.0, 0.0, 1.0])
    gt = model.geom_type[geom_ids]
    for kind in map(mujoco.mjtGeom, np.unique(gt).tolist()):
        sel = np.flatnonzero(gt == int(kind))
        ids = geom_ids[sel]
        c, r, s = geom_xpos[..., ids, :], geom_xmat[..., ids, :, :], model.geom_size[ids]
        rz = r[..., 2, :]  # (..., n, 3): z component of each geom axis
        if kind == mujoco.mjtGeom.mjGEOM_SPHERE:
            p = c - s[:, :1] * ez
        elif kind in (mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_CYLINDER):
            axis = r[..., :, 2]
            end = c - (np.sign(rz[..., 2]) * s[:, 1])[..., None] * axis
            if kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
                p = end - s[:, :1] * ez
            else:  # bottom of the rim: -ez with the axis component removed
                d = ez - rz[..., 2:3] * axis
                norm = np.linalg.norm(d, axis=-1, keepdims=True)
                p = end - s[:, :1] * np.where(norm > 1e-12, d / np.maximum(norm, 1e-12), 0.0)
        elif kind == mujoco.mjtGeom.mjGEOM_BOX:
            p = c - (r * (np.sign(rz) * s)[..., None, :]).sum(-1)
        elif kind == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
            a = rz * s  # (..., n, 3): S R^T ez
            p = c - (r * (a * s)[..., None, :]).sum(-1) / np.linalg.norm(a, axis=-1, keepdims=True)
        elif kind == mujoco.mjtGeom.mjGEOM_MESH:
            p = np.empty(c.shape)
            for k, g in enumerate(ids):
                v = _mesh_vertices(model, g)
                world = c[..., k, None, :] + np.einsum("...ij,vj->...vi", r[..., k, :, :], v)
                low = world[..., 2].argmin(-1)
                p[..., k, :] = np.take_along_axis(world, low[..., None, None], -2)[..., 0, :]
        elif kind == mujoco.mjtGeom.mjGEOM_PLANE:
            continue
        else:
            raise AvatarPoserError(f"geom type {kind.name} is not supported by the ground metrics")
        out[..., sel, :] = p
    return out


def geom_lowest_heights(model: mujoco.MjModel, geom_xpos: np.ndarray, geom_xmat: np.ndarray) -> np.ndarray:
    """(..., ngeom) height [m] of every geom's lowest point (z of :func:`geom_lowest_points`, computed faster)."""
    out = np.full(geom_xpos.shape[:-1], np.inf)
    gt, size = model.geom_type, model.geom_size
    for kind in map(mujoco.mjtGeom, np.unique(gt).tolist()):
        ids = np.flatnonzero(gt == int(kind))
        cz, rz, s = geom_xpos[..., ids, 2], geom_xmat[..., ids, 2, :], size[ids]
        if kind == mujoco.mjtGeom.mjGEOM_SPHERE:
            z = cz - s[:, 0]
        elif kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
            z = cz - np.abs(rz[..., 2]) * s[:, 1] - s[:, 0]
        elif kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
            z = cz - np.abs(rz[..., 2]) * s[:, 1] - s[:, 0] * np.sqrt(np.clip(1 - rz[..., 2] ** 2, 0, None))
        elif kind == mujoco.mjtGeom.mjGEOM_BOX:
            z = cz - (np.abs(rz) * s).sum(-1)
        elif kind == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
            z = cz - np.linalg.norm(rz * s, axis=-1)
        elif kind == mujoco.mjtGeom.mjGEOM_MESH:
            z = np.stack([cz[..., k] + (rz[..., k, :] @ _mesh_vertices(model, g).T).min(-1)
                          for k, g in enumerate(ids)], -1)
        elif kind == mujoco.mjtGeom.mjGEOM_PLANE:
            continue
        else:
            raise AvatarPoserError(f"geom type {kind.name} is not supported by the ground metrics")
        out[..., ids] = z
    return out


def _mesh_vertices(model: mujoco.MjModel, geom: int) -> np.ndarray:
    mesh = model.geom_dataid[geom]
    return model.mesh_vert[model.mesh_vertadr[mesh]:model.mesh_vertadr[mesh] + model.mesh_vertnum[mesh]]


def _support_points(model: mujoco.MjModel, geom_xpos: np.ndarray, geom_xmat: np.ndarray) -> np.ndarray:
    """(T, P, 3) candidate ground-contact points: 8 corners of every box and mesh, the lowest point of other geoms.

    A mesh's corners are its vertices farthest along the 8 diagonals (+-x +-y +-z) of the geom frame, so a
    rounded-box foot can carry a centre of pressure anywhere under its sole, as a box foot does.
    """
    body = np.flatnonzero(model.geom_bodyid > 0)
    signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, 8).T  # (8, 3)
    kind = model.geom_type[body]
    boxes = body[kind == int(mujoco.mjtGeom.mjGEOM_BOX)]
    meshes = body[kind == int(mujoco.mjtGeom.mjGEOM_MESH)]
    others = body[(kind != int(mujoco.mjtGeom.mjGEOM_BOX)) & (kind != int(mujoco.mjtGeom.mjGEOM_MESH))]
    local = [signs * model.geom_size[g] for g in boxes]
    for g in meshes:
        v = _mesh_vertices(model, g)
        local.append(v[(v @ signs.T).argmax(0)])
    ids = np.concatenate([boxes, meshes]).astype(int)
    parts = [geom_lowest_points(model, geom_xpos, geom_xmat, others)]
    if len(ids):
        corners = geom_xpos[:, ids, None, :] + np.einsum("tbij,bkj->tbki", geom_xmat[:, ids], np.stack(local))
        parts.insert(0, corners.reshape(len(geom_xpos), -1, 3))
    return np.concatenate(parts, 1)


# -------------------------------------------------------------- kinematic ---
def _slip_speed(points: np.ndarray, geom_xpos: np.ndarray, geom_xmat: np.ndarray, lag: int = 1) -> np.ndarray:
    """(T-lag, n) horizontal displacement [m] from frame t to t+lag of the material point at ``points[t]``.

    The point (e.g. a geom's lowest point) is carried with its geom, so a foot
    rolling over its toe edge does not slip while a sliding one does.
    """
    local = np.einsum("tgji,tgj->tgi", geom_xmat[:-lag], points[:-lag] - geom_xpos[:-lag])
    moved = geom_xpos[lag:] + np.einsum("tgij,tgj->tgi", geom_xmat[lag:], local)
    return np.linalg.norm(moved[..., :2] - points[:-lag, :, :2], axis=-1)


def _windows(mask: np.ndarray, n: int) -> np.ndarray:
    """(T-n+1, ...) bool: ``mask`` (T, ...) holds at all of t..t+n-1 (empty when T < n)."""
    done = np.cumsum(np.concatenate([np.zeros((1,) + mask.shape[1:]), mask]), 0)
    return (done[n:] - done[:-n]) == n


def contact_window_frames(num_frames: int, fps: float, th: Thresholds) -> int:
    """Frame pairs in a contact window of a ``num_frames``-frame clip: ``round(th.contact_window * fps)``,
    at least 1 and at most ``num_frames - 1``."""
    return int(min(max(1, round(th.contact_window * fps)), max(1, num_frames - 1)))


def contact_windows(z: np.ndarray, fps: float, th: Thresholds, w: int | None = None) -> tuple[np.ndarray, int]:
    """Contact windows of foot geoms from their (T, n) lowest-point heights ``z`` [m].

    A frame pair (t, t+1) is in contact when both heights are under
    ``th.contact_height`` and the vertical speed is under ``th.contact_speed``;
    a window is ``w`` consecutive such pairs (default :func:`contact_window_frames`
    of ``len(z)``; a chunk of a longer clip passes the clip's). Returns
    ``((T-w, n) bool: the window starting at frame t, w)``.
    """
    # th.contact_rule on frame pairs: the higher of the two heights, the vertical speed between them.
    pair = contact_mask(np.maximum(z[:-1], z[1:]), np.abs(np.diff(z, axis=0)) * fps, th.contact_rule)
    w = contact_window_frames(len(z), fps, th) if w is None else int(w)
    return _windows(pair, w), w


def _com_heights(model: mujoco.MjModel, traj: Trajectory) -> np.ndarray:
    """(T,) height [m] of the humanoid's centre of mass."""
    rot = quaternion_to_matrix_np(traj.xquat[:, 1:])  # (T, nbody-1, 3, 3)
    xipos = traj.xpos[:, 1:] + np.einsum("tbij,bj->tbi", rot, model.body_ipos[1:])
    mass = model.body_mass[1:]
    return xipos[..., 2] @ mass / mass.sum()


def _in_flight(model: mujoco.MjModel, traj: Trajectory, fps: float, th: Thresholds) -> np.ndarray:
    """(T,) bool: the centre of mass falls with more than ``th.free_fall`` g (ends copy their neighbour)."""
    z = _com_heights(model, traj)
    if len(z) < 3:
        return np.zeros(len(z), dtype=bool)
    acc = np.diff(z, n=2) * fps ** 2
    acc = np.concatenate([acc[:1], acc, acc[-1:]])
    return acc < th.free_fall * model.opt.gravity[2]


def _rows(chunk: Chunk, last: int) -> slice:
    """The chunk's rows of an array over its extended frames whose row t belongs to frame t and exists for t < last."""
    core = chunk.core
    return slice(core.start, max(core.start, min(core.stop, last - chunk.ext_start)))


def _kinematic_frames(model: mujoco.MjModel, traj: Trajectory, fps: float, th: Thresholds, w: int, chunk: Chunk,
                      num_frames: int) -> dict[str, np.ndarray]:
    """Per-frame kinematic quantities of ``chunk``'s frames from ``traj``, the replay of its extended frames.

    Frames (``chunk.stop - chunk.start``): ``ground_height``, ``penetration``, ``floating`` [m], ``flight``,
    ``floating_on`` (bool), ``self_contacts``, ``self_depth``; contact windows starting there (``w`` frame pairs):
    ``foot_slide`` [m/s] and ``skating`` (the slip speeds of contacting foot geoms [m/s], any number); frame
    pairs: ``in_window`` (inside some contact window); ``jerk`` [m/s^3] of frames t..t+3.
    """
    core = chunk.core
    body_geoms = np.flatnonzero(model.geom_bodyid > 0)
    ground = geom_lowest_heights(model, traj.geom_xpos[core], traj.geom_xmat[core])[:, body_geoms].min(1)
    pen, flo = np.clip(-ground, 0, None), np.clip(ground, 0, None)
    above = flo > th.penetration_tolerance
    flight = above & _in_flight(model, traj, fps, th)[core]
    out = {"ground_height": ground, "penetration": pen * (pen > th.penetration_tolerance),
           "penetration_depth": pen, "penetration_on": pen > th.penetration_tolerance,
           "flight": flight, "floating_on": above & ~flight}
    out["floating"] = flo * out["floating_on"]

    feet = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in FOOT_GEOMS]
    if min(feet) < 0:
        raise AvatarPoserError(f"model has no foot geoms {FOOT_GEOMS}; build it with mjcf.build_humanoid")
    low = geom_lowest_points(model, traj.geom_xpos, traj.geom_xmat, feet)  # (T, 4, 3)
    contact, w = contact_windows(low[..., 2], fps, th, w)  # (T-w, 4) windows of w frame pairs
    speed = _slip_speed(low, traj.geom_xpos[:, feet], traj.geom_xmat[:, feet], w) * fps / w  # (T-w, 4) [m/s]
    pairs = np.zeros((max(len(low) - 1, 0), len(feet)), bool)  # frame pairs inside some contact window
    for k in range(w):
        pairs[k:k + len(contact)] |= contact
    windows = _rows(chunk, num_frames - w)
    contact, speed = contact[windows], speed[windows]
    out["foot_slide"] = np.where(contact, speed, 0.0).max(1) if len(speed) else np.zeros(0)
    out["skating"] = speed[contact]
    out["in_window"] = pairs[_rows(chunk, num_frames - 1)].any(1)

    if num_frames >= JITTER_MIN_FRAMES:  # the jitter of ``avatarposer eval``, here in m/s^3 (eval: 10^2 m/s^3)
        out["jerk"] = jerk_per_frame(traj.joint_positions(), fps)[_rows(chunk, num_frames - 3)]
    else:
        out["jerk"] = np.zeros(0)
    out["self_contacts"], out["self_depth"] = traj.self_contacts[core], traj.self_depth[core]
    return out


def _kinematic_scalars(totals: "_Totals") -> dict[str, float]:
    """The ``KINEMATIC_KEYS`` of a clip from the totals of its :func:`_kinematic_frames`."""
    skating = totals.count["skating"]
    contacts = totals.sum["self_contacts"]
    s = {"penetration_mean_cm": 100 * totals.mean("penetration"),
         "penetration_max_cm": 100 * totals.peak["penetration_depth"],
         "penetration_ratio": totals.mean("penetration_on"), "floating_mean_cm": 100 * totals.mean("floating"),
         "floating_ratio": totals.mean("floating_on"), "flight_ratio": totals.mean("flight"),
         "foot_skate_speed_cm_s": 100 * totals.mean("skating") if skating else 0.0,
         "foot_skate_median_cm_s": 100 * float(np.median(totals.kept("skating"))) if skating else 0.0,
         "foot_skate_ratio": totals.mean("skating_fast"), "foot_contact_ratio": totals.mean("in_window"),
         "jitter_m_s3": totals.mean("jerk"), "self_contacts_per_frame": totals.mean("self_contacts"),
         "self_penetration_mean_cm": 100 * totals.sum["self_depth"] / contacts if contacts else 0.0,
         "self_contact_ratio": totals.mean("self_contact"),
         "self_penetration_frame_cm": 100 * totals.mean("self_depth"),
         "self_penetration_floor_cm": 100 * totals.mean("self_depth_floor")}
    s["self_penetration_excess_cm"] = s["self_penetration_frame_cm"] - s["self_penetration_floor_cm"]
    return {k: s[k] for k in KINEMATIC_KEYS}


class _Totals:
    """Running sums, counts and maxima of per-frame values over the chunks of a clip (the clip's scalars)."""

    def __init__(self):
        self.sum: dict[str, float] = collections.defaultdict(float)
        self.count: dict[str, int] = collections.defaultdict(int)
        self.peak: dict[str, float] = collections.defaultdict(lambda: math.nan)
        self._kept: dict[str, list[np.ndarray]] = collections.defaultdict(list)

    def add(self, key: str, values: np.ndarray, keep: bool = False) -> None:
        """Count (n,) ``values`` under ``key``; ``keep`` also stores them (for a median)."""
        values = np.asarray(values, dtype=np.float64)
        if not values.size:
            return
        self.sum[key] += float(values.sum())
        self.count[key] += values.size
        self.peak[key] = float(values.max()) if math.isnan(self.peak[key]) else max(self.peak[key], float(values.max()))
        if keep:
            self._kept[key].append(values)

    def mean(self, key: str) -> float:
        """Mean of the values counted under ``key``; NaN if none."""
        return self.sum[key] / self.count[key] if self.count[key] else math.nan

    def kept(self, key: str) -> np.ndarray:
        """All values added under ``key`` with ``keep``."""
        return np.concatenate(self._kept[key]) if self._kept[key] else np.zeros(0)


# ---------------------------------------------------------------- dynamic ---
_SUM_WEIGHT = 1e4  # [m] weight of the force-sum rows in the torque stage of ground_support


def inverse_dynamics(model: mujoco.MjModel, qpos: np.ndarray, fps: float) -> np.ndarray:
    """(T, nv) generalised forces ``qfrc_inverse`` that (T, nq) ``qpos`` at ``fps`` needs, without any contact.

    ``mj_inverse`` with constraints off and ``invdiscrete`` on ``model`` (ball or hinge humanoid),
    velocities from ``mj_differentiatePos`` and accelerations by finite differences
    (semi-implicit Euler: ``v_i = (q_i - q_{i-1}) / h``, ``a_i = (v_{i+1} - v_i) / h``). The free
    joint's rows are the root wrench (force [N] in the world frame, torque [N m] in the pelvis
    frame); the rest are joint torques [N m]. Rows 0 and T-1 (no acceleration) are NaN.
    """
    t = len(qpos)
    out = np.full((t, model.nv), np.nan)
    if t < 3:
        return out
    m = copy.deepcopy(model)
    m.opt.timestep = 1.0 / fps
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    m.opt.enableflags |= mujoco.mjtEnableBit.mjENBL_INVDISCRETE
    d = mujoco.MjData(m)
    vel = np.empty((t - 1, m.nv))
    for i in range(t - 1):
        mujoco.mj_differentiatePos(m, vel[i], 1.0 / fps, qpos[i], qpos[i + 1])
    acc = np.diff(vel, axis=0) * fps
    for i in range(1, t - 1):
        d.qpos[:] = qpos[i]
        d.qvel[:] = vel[i - 1]
        d.qacc[:] = acc[i - 1]
        mujoco.mj_inverse(m, d)
        out[i] = d.qfrc_inverse
    return out


def root_wrench(model: mujoco.MjModel, qpos: np.ndarray, fps: float) -> np.ndarray:
    """(T, 6) root generalised force the motion needs without any contact: :func:`inverse_dynamics` rows 0-5.

    Force [N] in the world frame, torque [N m] about the pelvis in the pelvis
    frame (MuJoCo's free-joint dofs). Rows 0 and T-1 (no acceleration) are NaN.
    """
    return inverse_dynamics(model, qpos, fps)[:, :6]


def ground_support(wrench: np.ndarray, root_pos: np.ndarray, root_mat: np.ndarray, points: np.ndarray,
                   support_height: float, friction: float, heights: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Best ground reaction forces for a root wrench and what they leave unexplained, force first, then torque.

    Stage 1 (force): each contact force lies in the same 4-sided friction
    pyramid, so their sum does too, and the best total is the needed force
    ``wrench[:3]`` projected onto that cone (NNLS on its edges). Stage 2
    (torque): among per-point forces with that sum, the ones whose torque about
    the pelvis best matches ``wrench[3:]`` (NNLS, the sum held by force rows
    weighted ``_SUM_WEIGHT`` [m] so it is kept to ~1e-8 relative). Newtons and
    newton-metres are thus never traded against each other.

    Args:
        wrench: (T, 6) root generalised force (see :func:`root_wrench`).
        root_pos: (T, 3) pelvis position [m]; root_mat: (T, 3, 3) pelvis orientation.
        points: (T, P, 3) candidate contact points [m].
        support_height: points whose ``heights`` are under this [m] may carry force.
        friction: friction coefficient of the 4-sided friction pyramid.
        heights: (T, P) height [m] used for that test; default ``points[..., 2]``.

    Returns:
        residual (T, 6) wrench the ground cannot supply (force [N] world frame,
        torque [N m] pelvis frame), and normal force (T,) [N]; NaN rows stay NaN.
    """
    edges = np.array([[friction, 0, 1], [-friction, 0, 1], [0, friction, 1], [0, -friction, 1]], dtype=np.float64)
    heights = points[..., 2] if heights is None else heights
    residual = np.full(wrench.shape, np.nan)
    normal = np.full(len(wrench), np.nan)
    for i in np.flatnonzero(np.isfinite(wrench).all(1)):
        p = points[i][heights[i] < support_height]
        if not len(p):
            residual[i], normal[i] = wrench[i], 0.0
            continue
        coef, _ = nnls(edges.T, wrench[i, :3])
        total = edges.T @ coef
        residual[i, :3] = wrench[i, :3] - total
        normal[i] = total[2]
        arm = p - root_pos[i]  # (n, 3)
        torque = np.cross(arm[:, None, :], edges[None]) @ root_mat[i]  # (n, 4, 3): R^T (arm x e) as rows
        force = np.broadcast_to(edges, torque.shape)
        basis = np.concatenate([_SUM_WEIGHT * force, torque], -1).reshape(-1, 6).T  # (6, 4n)
        coef, _ = nnls(basis, np.concatenate([_SUM_WEIGHT * total, wrench[i, 3:]]), maxiter=50 * basis.shape[1])
        residual[i, 3:] = wrench[i, 3:] - (torque.reshape(-1, 3).T @ coef)
    return residual, normal


def _window_mean(x: np.ndarray, half: int) -> np.ndarray:
    """(T, ...) mean of the finite rows of ``x`` over frames t-half .. t+half; rows NaN in ``x`` stay NaN."""
    ok = np.isfinite(x).all(tuple(range(1, x.ndim)))
    total, count = np.zeros_like(x), np.zeros(len(x))
    for k in range(-half, half + 1):
        src = slice(max(k, 0), len(x) + min(k, 0))
        dst = slice(max(-k, 0), len(x) + min(-k, 0))
        total[dst] += np.where(ok[src, None], np.nan_to_num(x[src]).reshape(len(ok[src]), -1), 0).reshape(x[src].shape)
        count[dst] += ok[src]
    out = total / np.maximum(count, 1).reshape(-1, *([1] * (x.ndim - 1)))
    out[~ok] = np.nan
    return out


def _window_min(x: np.ndarray, half: int) -> np.ndarray:
    """(T, ...) minimum of ``x`` over frames t-half .. t+half."""
    out = x.copy()
    for k in range(1, half + 1):
        out[k:] = np.minimum(out[k:], x[:-k])
        out[:-k] = np.minimum(out[:-k], x[k:])
    return out


def _residual_half_window(fps: float, th: Thresholds) -> int:
    """Frames each side of a frame in the ``th.residual_window`` over which its root wrench is averaged."""
    return int(th.residual_window * fps / 2)


def _dynamic_frames(model: mujoco.MjModel, qpos: np.ndarray, traj: Trajectory, fps: float, th: Thresholds,
                    chunk: Chunk) -> dict[str, np.ndarray]:
    """Per-frame residuals of ``chunk``'s frames from the (E, nq) ``qpos`` of its extended frames and their replay.

    ``residual_force``, ``residual_torque``, ``contact_force`` [body weights] and ``residual_force_n`` [N],
    ``residual_torque_nm`` [N m]; NaN at the clip's first and last frame.
    """
    core = chunk.core
    weight = body_weight(model)
    half = _residual_half_window(fps, th)
    wrench = _window_mean(root_wrench(model, qpos, fps), half)[core]
    points = _support_points(model, traj.geom_xpos, traj.geom_xmat)
    heights = _window_min(points[..., 2], half + 1)[core]  # +1: each frame's acceleration spans t-1 .. t+1
    residual, normal = ground_support(wrench, traj.xpos[core, 1], quaternion_to_matrix_np(traj.xquat[core, 1]),
                                      points[core], th.support_height, th.friction, heights)
    force_n = np.linalg.norm(residual[:, :3], axis=1)
    torque_nm = np.linalg.norm(residual[:, 3:], axis=1)
    return {"residual_force": force_n / weight, "residual_torque": torque_nm / weight, "contact_force": normal / weight,
            "residual_force_n": force_n, "residual_torque_nm": torque_nm}


def _dynamic_scalars(totals: _Totals) -> dict[str, float]:
    """The ``DYNAMIC_KEYS`` of a clip from the totals of its :func:`_dynamic_frames` (finite frames only)."""
    return {"residual_force_bw": totals.mean("residual_force"), "residual_force_max_bw": totals.peak["residual_force"],
            "residual_torque_m": totals.mean("residual_torque"), "contact_force_bw": totals.mean("contact_force"),
            "residual_force_n": totals.mean("residual_force_n"),
            "residual_torque_nm": totals.mean("residual_torque_nm")}


# ------------------------------------------------------------------- API ---
# Per-frame values of _kinematic_frames summed as they are into the totals of the scalars
_COUNTED_KINEMATIC = ("penetration", "penetration_depth", "penetration_on", "floating", "floating_on", "flight",
                      "in_window", "jerk", "self_contacts", "self_depth")
_CURVE_KEYS = ("ground_height", "flight", "foot_slide", "jerk", "self_contacts", "self_depth",
               "residual_force", "residual_torque", "contact_force")


def evaluate_plausibility(motion: Motion, model: mujoco.MjModel | None = None,
                          thresholds: Thresholds = Thresholds(), dynamics: bool = True, curves: bool = True,
                          chunk_frames: int = CHUNK_FRAMES) -> PlausibilityReport:
    """All plausibility metrics and per-frame curves of ``motion`` (see the module docstring).

    The motion is replayed in chunks of ``chunk_frames`` frames (each with the few frames of
    overlap its windows need), and the scalars are running sums over the chunks, so memory stays
    flat in the clip's length (the curves hold 9 numbers per frame; the contact windows' slip
    speeds are kept for the median); any chunk size gives the same numbers.

    Args:
        motion: the motion; its rest joints size the humanoid unless ``model`` is given.
        model: a humanoid from :func:`mjcf.compile_humanoid` (ball or hinge joints). The capture floor
            is measured on the thin humanoid of the motion's rest joints either way.
        thresholds: contact, skating and ground thresholds.
        dynamics: also run the inverse-dynamics check (slower).
        curves: also return the per-frame curves (else ``curves`` is empty).
        chunk_frames: frames replayed at once.
    """
    model = model if model is not None else humanoid_for(motion)
    check_motion(motion, chunk_frames=chunk_frames)
    th, fps, t = thresholds, motion.fps, motion.num_frames
    joint_type = "hinge" if model.nq == NQ_HINGE else "ball"
    w = contact_window_frames(t, fps, th)
    halo = max(w, 3, _residual_half_window(fps, th) + 1 if dynamics else 0)  # contact windows, jerk, wrench window
    replay = KinematicReplay(model, self_contacts=True, min_depth=th.penetration_tolerance)
    floor_replay = KinematicReplay(humanoid_for(motion, joint_type, thin=True), self_contacts=True,
                                   min_depth=th.penetration_tolerance)  # the capture floor of self-penetration
    totals = _Totals()
    lengths = {"foot_slide": max(t - w, 0), "jerk": max(t - 3, 0) if t >= JITTER_MIN_FRAMES else 0}
    keys = _CURVE_KEYS if dynamics else _CURVE_KEYS[:6]
    out = {k: np.empty(lengths.get(k, t)) for k in keys} if curves else {}
    for chunk in chunks(t, chunk_frames, halo):
        ext = slice(chunk.ext_start, chunk.ext_stop)
        qpos = poses_to_qpos(motion.poses[ext], motion.trans[ext], motion.rest_joints, joint_type)
        traj = replay(qpos)
        frames = _kinematic_frames(model, traj, fps, th, w, chunk, t)
        for key in _COUNTED_KINEMATIC:
            totals.add(key, frames[key])
        totals.add("skating", frames["skating"], keep=True)
        totals.add("skating_fast", frames["foot_slide"] > th.skate_speed)
        totals.add("self_contact", frames["self_contacts"] > 0)
        totals.add("self_depth_floor", floor_replay(qpos[chunk.core]).self_depth)  # the chunk's own frames only
        if dynamics:
            dyn = _dynamic_frames(model, qpos, traj, fps, th, chunk)
            valid = np.isfinite(dyn["residual_force"])
            for key, values in dyn.items():
                totals.add(key, values[valid])
            frames.update(dyn)
        for key, curve in out.items():
            values = frames[key]
            curve[chunk.start:chunk.start + len(values)] = values
    scalars = _kinematic_scalars(totals)
    if dynamics:
        scalars.update(_dynamic_scalars(totals))
    return PlausibilityReport(scalars, out, fps)


def plausibility_metrics(motion: Motion, model: mujoco.MjModel | None = None, thresholds: Thresholds = Thresholds(),
                         dynamics: bool = True) -> dict[str, float]:
    """Scalar plausibility metrics of ``motion`` (``KINEMATIC_KEYS`` + ``DYNAMIC_KEYS``); NaN where undefined."""
    return evaluate_plausibility(motion, model, thresholds, dynamics, curves=False).scalars
