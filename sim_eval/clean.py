"""Foot-contact clean-up of a predicted motion: stance feet pinned by whole-body IK under the tracker constraints.

:func:`clean_motion` works in four steps (world z-up, metres, floor z = 0):

1. Contacts (:func:`foot_contacts`), from the motion itself, per sole point of
   :func:`avatarposer.data.floor.sole_points` (left heel, right heel, left toe, right
   toe), by the toolkit's contact rule (:class:`avatarposer.data.contact.ContactRule`)
   with this module's values, ``CONTACT_RULE``: a point enters stance when it is
   lower than ``plant_height`` and moves horizontally slower than ``plant_speed``,
   and leaves it when it rises above ``release_height`` or moves faster than
   ``release_speed`` (hysteresis); stances shorter than ``min_seconds`` are dropped.
2. Pins (:func:`stances`, :func:`pin_targets`): during a stance the point's
   target is one planted position, its mean horizontal position over the
   stance, on the floor (a contact that slides farther than ``MAX_SLIDE`` is
   split into stances ``REPLANT_S`` apart).
   Over ``BLEND_S`` before and after it the target blends (smoothstep) from the
   motion's own point to the pin and back, so the foot does not pop.
3. Whole-body IK with mink on the ball-joint humanoid of :mod:`mjcf` (plus a
   sole site under each ankle): per frame, warm-started from the previous
   frame's correction, ``iterations`` Gauss-Newton steps of high-weight frame
   tasks on the head and both wrists (the tracked poses), position tasks on the
   pinned sole points (cost times the blend weight), a weak pelvis pose task and
   a posture task, both toward the motion's own frame, and a posture task
   toward the warm start that keeps the correction smooth in time. A pin the IK
   misses by more than ``PIN_REACH`` (the leg cannot reach it) ends its stance
   at that frame.
4. Floor: a foot geom whose lowest point is under the floor (out of stance: under
   ``SWING_CLEARANCE``, a swing foot does not skim the floor) gets its sole
   point lifted by the depth and ``FLOOR_ITERATIONS`` more IK steps (up to
   ``FLOOR_ROUNDS`` times); whatever body point is still under the floor then
   lifts the whole body.

Frames far from any stance keep the motion's pose except where it misses the
trackers; a motion without stances and under-floor points is returned unchanged.
"""
from __future__ import annotations

import dataclasses
import functools

import mink
import mujoco
import numpy as np

from avatarposer.data.contact import ContactRule, contact_mask
from avatarposer.errors import AvatarPoserError
from avatarposer.headset.features import TrackerSignals
from avatarposer.data.floor import sole_points
from avatarposer.data.motion import Motion
from avatarposer.geometry.skeleton import JOINT_NAMES, NUM_JOINTS, Skeleton
from avatarposer.geometry.splines import true_runs
from mjcf.humanoid import FOOT_GEOMS, SITE_NAMES, build_humanoid

from .metrics import geom_lowest_heights
from .replay import motion_to_qpos, qpos_to_motion

# Contact detection (step 1). Looser than the pipeline's rule (contact.DEFAULT_RULE: 3 cm / 0.15 m/s in,
# 5 cm / 0.3 m/s out) in speed: this finds the stances of a *prediction* in order to pin them, and
# predicted stance feet hover 1-2.5 cm over the floor and slide at up to ~0.4 m/s in the Bandai walks,
# while swing feet pass the floor at 1-2 cm but at 3-5 m/s. Stances shorter than 0.1 s are dropped
# (a swing foot brushing the floor is not pinned). Speeds: central differences (np.gradient), offline.
CONTACT_RULE = ContactRule(plant_height=0.03, plant_speed=1.0, release_height=0.04, release_speed=1.5,
                           min_seconds=0.1)
BLEND_S = 0.1  # [s] blend from the motion's point to the pin and back, each side of a stance
LAND_S = 0.05  # [s] the last (first) part of the blend in which the sole comes down to (lifts off) the floor
SWING_CLEARANCE = 0.01  # [m] a sole point out of stance stays this high (Winter 1992: 1.29 cm minimum toe clearance)
MAX_SLIDE = 0.15  # [m] a contact whose point slides farther than this from its start is split ...
REPLANT_S = 0.2  # [s] ... and the foot is released for this long before it is planted again

# IK (step 3): task costs, position [1/m], orientation [1/rad] and posture [1/rad].
TRACKER_COST = (30.0, 10.0)  # head and wrists, position and orientation
PIN_COST = 10.0  # pinned sole points, position only
PELVIS_COST = (1.0, 10.0)
POSTURE_COST = 0.3
STEADY_COST = 0.3  # posture toward the warm start (the previous frame's correction): keeps corrections smooth in time
IK_DAMPING = 1e-4  # Levenberg-Marquardt damping of every step
PIN_DAMPING = 1.0  # error-scaled damping of the pins: an out-of-reach pin leaves a straight knee still
PIN_REACH = 0.02  # [m] a pinned point the IK leaves farther than this from its pin ends its stance there
ITERATIONS = 3  # IK steps per frame
FLOOR_ITERATIONS = 2  # extra steps per frame when a foot is under the floor ...
FLOOR_ROUNDS = 3  # ... up to this many times
FLOOR_TOLERANCE = 1e-4  # [m] depth under the floor that is left alone
QP_SOLVER = "daqp"

# The sole points' sites, in the order of floor.sole_points and of mjcf's FOOT_GEOMS (heel geoms, then toe geoms):
# sites added under the ankles here, and mjcf's sites under the toe joints.
SOLE_SITES: tuple[str, ...] = ("left_heel_sole_site", "right_heel_sole_site", *SITE_NAMES[3:5])
_TRACKER_FRAMES = {15: ("head_site", "site"), 20: ("left_wrist_site", "site"), 21: ("right_wrist_site", "site"),
                   0: (JOINT_NAMES[0], "body")}  # SMPL joint -> the frame its tracker constrains
_ANKLES = (7, 8)


@dataclasses.dataclass(frozen=True)
class Stance:
    """One stance of a sole point: frames ``start`` to ``stop - 1``, planted at ``pin`` (3,) [m] (z = 0)."""

    point: int
    start: int
    stop: int
    pin: np.ndarray


# ------------------------------------------------------------- contacts ---
def _frame_times(motion: Motion, signals: TrackerSignals | None) -> np.ndarray:
    if signals is not None and signals.times is not None:
        return signals.frame_times()
    return np.arange(motion.num_frames) / motion.fps


def foot_contacts(points: np.ndarray, times: np.ndarray) -> np.ndarray:
    """(T, P) bool stance of each sole point, by ``CONTACT_RULE`` (:func:`avatarposer.data.contact.contact_mask`).

    Args:
        points: (T, P, 3) [m] world sole points (z up, floor z = 0), e.g. :func:`avatarposer.data.floor.sole_points`.
        times: (T,) [s] frame times, strictly increasing.
    """
    t, p = points.shape[:2]
    if t < 2:
        return np.zeros((t, p), dtype=bool)
    speed = CONTACT_RULE.speed(np.gradient(points, times, axis=0))  # (T, P) horizontal, central differences
    return contact_mask(points[..., 2], speed, CONTACT_RULE, times)


def stances(points: np.ndarray, contact: np.ndarray, times: np.ndarray) -> list[Stance]:
    """The stances of (T, P) ``contact``, each pinned at its point's mean horizontal position, on the floor.

    A contact run whose point slides farther than ``MAX_SLIDE`` from where it started is split: the
    stance ends there, the foot is released for ``REPLANT_S`` and planted again, so no pin is far
    from the motion's own foot. Pieces shorter than ``CONTACT_RULE.min_seconds`` are dropped.
    """
    out = []
    for j in range(contact.shape[1]):
        for first, stop in true_runs(contact[:, j]):
            while first < stop:
                slid = np.linalg.norm(points[first:stop, j, :2] - points[first, j, :2], axis=-1) > MAX_SLIDE
                end = first + int(np.argmax(slid)) if slid.any() else stop
                if times[end - 1] - times[first] >= CONTACT_RULE.min_seconds:
                    pin = np.zeros(3)
                    pin[:2] = points[first:end, j, :2].mean(0)
                    out.append(Stance(j, first, end, pin))
                first = max(int(np.searchsorted(times, times[end - 1] + REPLANT_S)), end + 1)
    return out


def pin_targets(points: np.ndarray, found: list[Stance], times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame targets (T, P, 3) [m] and weights (T, P) in [0, 1] of the sole points.

    In a stance the target is the pin. Over ``BLEND_S`` before it (after it) the target is the
    motion's own point moved by the offset from that point to the pin at the stance's first (last)
    frame, the offset fading in (out) with the weight, a smoothstep from 0 to 1 (1 to 0); each ramp is
    cut to half the gap to the point's neighbouring stance. The vertical part of the offset fades in
    over the ramp's last ``LAND_S`` only (out over its first): the foot moves over its pin in the air
    and comes down onto it, rather than touching the floor early and sliding there. The weight is 1
    in a stance, 0 far from one.
    """
    t, p = points.shape[:2]
    weight = np.zeros((t, p))
    targets = points.copy()
    by_point: dict[int, list[Stance]] = {}
    for s in sorted(found, key=lambda s: s.start):
        by_point.setdefault(s.point, []).append(s)
    for j, group in by_point.items():
        for k, s in enumerate(group):
            first, last = s.start, s.stop - 1
            lo, hi = times[first] - BLEND_S, times[last] + BLEND_S
            if k > 0:
                lo = max(lo, 0.5 * (times[group[k - 1].stop - 1] + times[first]))
            if k + 1 < len(group):
                hi = min(hi, 0.5 * (times[last] + times[group[k + 1].start]))
            before = np.flatnonzero((times >= lo) & (times < times[first]))
            after = np.flatnonzero((times > times[last]) & (times <= hi))
            land = min(LAND_S, times[first] - lo), min(LAND_S, hi - times[last])
            for frames, anchor, w, wz in (
                    (before, first, _smoothstep((times[before] - lo) / max(times[first] - lo, 1e-9)),
                     _smoothstep((times[before] - times[first] + land[0]) / max(land[0], 1e-9))),
                    (after, last, _smoothstep((hi - times[after]) / max(hi - times[last], 1e-9)),
                     _smoothstep((times[last] + land[1] - times[after]) / max(land[1], 1e-9)))):
                take = w > weight[frames, j]
                frames, w, wz = frames[take], w[take], wz[take]
                weight[frames, j] = w
                offset = s.pin - points[anchor, j]
                targets[frames, j, :2] = points[frames, j, :2] + w[:, None] * offset[:2]
                targets[frames, j, 2] = points[frames, j, 2] + wz * offset[2]
            weight[first:last + 1, j] = 1.0
            targets[first:last + 1, j] = s.pin
    return targets, weight


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


# ------------------------------------------------------------------- IK ---
@functools.lru_cache(maxsize=8)
def _ik_model(rest_bytes: bytes) -> mujoco.MjModel:
    """The ball-joint humanoid of the rest joints with a sole site under each ankle (``SOLE_SITES``)."""
    rest = np.frombuffer(rest_bytes, dtype=np.float64).reshape(NUM_JOINTS, 3).copy()
    spec = build_humanoid(Skeleton(rest, "motion"))
    sole = sole_points(rest[None], np.broadcast_to(np.eye(3), (1, NUM_JOINTS, 3, 3)), rest)[0]  # rest frame
    for k, ankle in enumerate(_ANKLES):
        spec.body(JOINT_NAMES[ankle]).add_site(name=SOLE_SITES[k], pos=sole[k] - rest[ankle], size=[0.01, 0, 0])
    return spec.compile()


def _se3(rotation: np.ndarray, position: np.ndarray) -> mink.SE3:
    return mink.SE3.from_rotation_and_translation(mink.SO3.from_matrix(rotation), position)


def clean_motion(motion: Motion, signals: TrackerSignals | None = None, *, iterations: int = ITERATIONS) -> Motion:
    """``motion`` with its stance feet pinned to the floor under the tracker constraints (module docstring).

    Args:
        motion: an SMPL-22 motion (e.g. a prediction), world z-up, floor z = 0.
        signals: the tracked head and wrist (and pelvis) poses (rotations body frame -> world, positions
            [m]) the result keeps, one frame per motion frame; frames or trackers flagged ``missing`` are not
            constrained; ``times`` [s], if set, are the frame times for the contact speeds. Default:
            the motion's own head and wrist poses.
        iterations: IK steps per frame (each a QP solve with mink).

    Returns:
        The cleaned Motion (same rest joints, fps and frame count; ``source`` gets " +clean").
    """
    if signals is None:
        signals = TrackerSignals.from_motion(motion)
    if len(signals.positions) != motion.num_frames:
        raise AvatarPoserError(f"signals have {len(signals.positions)} frames for a {motion.num_frames}-frame motion; "
                               "give one tracker frame per motion frame")
    unknown = sorted(set(signals.joints) - set(_TRACKER_FRAMES))
    if unknown:
        raise AvatarPoserError(f"signals track joints {unknown}; clean_motion constrains the head, the wrists and the "
                               f"pelvis, SMPL joints {sorted(_TRACKER_FRAMES)}")
    times = _frame_times(motion, signals)
    pos, rot = motion.forward_kinematics()
    points = sole_points(pos, rot, motion.rest_joints)
    found = stances(points, foot_contacts(points, times), times)
    model = _ik_model(np.ascontiguousarray(motion.rest_joints, dtype=np.float64).tobytes())
    q_pred = motion_to_qpos(motion, "ball")
    if not found and not _under_floor(model, q_pred).any():
        return dataclasses.replace(motion, source=f"{motion.source} +clean")
    targets, weight = pin_targets(points, found, times)
    solver = _Solver(model, signals)
    out = np.empty_like(q_pred)
    correction = np.zeros(model.nv)
    for i in range(motion.num_frames):
        q0 = q_pred[i].copy()
        mujoco.mj_integratePos(model, q0, correction, 1.0)
        out[i] = solver.solve(i, q0, q_pred[i], targets[i], weight[i], iterations)
        out_of_reach = np.flatnonzero((weight[i] == 1) & (solver.pin_error > PIN_REACH))
        if len(out_of_reach):  # end those stances here, blending out from the last frame that reached
            found = [dataclasses.replace(s, stop=i) if s.point in out_of_reach and s.start <= i < s.stop else s
                     for s in found]
            found = [s for s in found if s.stop > s.start]
            targets, weight = pin_targets(points, found, times)
            out[i] = solver.solve(i, q0, q_pred[i], targets[i], weight[i], iterations)
        mujoco.mj_differentiatePos(model, correction, 1.0, q_pred[i], out[i])
    return qpos_to_motion(out, motion.rest_joints, motion.fps, f"{motion.source} +clean")


def _under_floor(model: mujoco.MjModel, qpos: np.ndarray) -> np.ndarray:
    """(T,) bool: some body geom reaches deeper than ``FLOOR_TOLERANCE`` under the floor."""
    data = mujoco.MjData(model)
    body = np.flatnonzero(model.geom_bodyid > 0)
    low = np.empty(len(qpos))
    for i, q in enumerate(qpos):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        low[i] = _lowest(model, data, body).min()
    return low < -FLOOR_TOLERANCE


def _lowest(model: mujoco.MjModel, data: mujoco.MjData, geoms: np.ndarray) -> np.ndarray:
    """Lowest point height [m] of ``geoms`` at ``data``'s kinematics."""
    return geom_lowest_heights(model, data.geom_xpos, data.geom_xmat.reshape(-1, 3, 3))[geoms]


class _Solver:
    """The per-frame IK problem of :func:`clean_motion` on one mink Configuration."""

    def __init__(self, model: mujoco.MjModel, signals: TrackerSignals):
        self.model = model
        self.config = mink.Configuration(model)
        self.signals = signals
        self.trackers = [mink.FrameTask(*_TRACKER_FRAMES[j], position_cost=TRACKER_COST[0],
                                        orientation_cost=TRACKER_COST[1], lm_damping=1e-3) for j in signals.joints]
        self.pins = [mink.FrameTask(name, "site", position_cost=PIN_COST, orientation_cost=0.0, lm_damping=PIN_DAMPING)
                     for name in SOLE_SITES]
        self.pelvis = mink.FrameTask(JOINT_NAMES[0], "body", position_cost=PELVIS_COST[0],
                                     orientation_cost=PELVIS_COST[1])
        self.posture = mink.PostureTask(model, cost=POSTURE_COST)
        self.steady = mink.PostureTask(model, cost=STEADY_COST)
        self.body_geoms = np.flatnonzero(model.geom_bodyid > 0)
        self.foot_geoms = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in FOOT_GEOMS])
        self.sole_sites = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, n) for n in SOLE_SITES])

    def solve(self, frame: int, q0: np.ndarray, q_ref: np.ndarray, targets: np.ndarray, weight: np.ndarray,
              iterations: int) -> np.ndarray:
        """(nq,) qpos of frame ``frame`` from ``q0``; ``q_ref`` the motion's own, ``targets`` (P,3) sole targets."""
        cfg, sig, data = self.config, self.signals, self.config.data
        tasks: list = [self.posture, self.steady, self.pelvis]
        missing = sig.missing[frame] if sig.missing is not None else np.zeros(len(sig.joints), bool)
        for k, task in enumerate(self.trackers):
            if not missing[k]:
                task.set_target(_se3(sig.rotations[frame, k], sig.positions[frame, k]))
                tasks.append(task)
        self.posture.set_target(q_ref)
        self.steady.set_target(q0)
        cfg.update(q_ref)
        self.pelvis.set_target(cfg.get_transform_frame_to_world(JOINT_NAMES[0], "body"))
        active = weight > 0
        targets = targets.copy()
        for k in np.flatnonzero(active):  # a blending pin pulls in proportion to its weight: no jolt when it starts
            self.pins[k].set_target(mink.SE3.from_translation(targets[k]))
            self.pins[k].set_position_cost(PIN_COST * weight[k])
        cfg.update(q0)
        self._steps(tasks + [self.pins[k] for k in np.flatnonzero(active)], iterations)
        # Out of stance a foot geom keeps SWING_CLEARANCE (less while its pin blends in or out), in stance 0.
        floor = SWING_CLEARANCE * (1.0 - weight)
        for _ in range(FLOOR_ROUNDS):  # lift the sole point of every foot geom under its floor by the depth
            depth = floor - _lowest(self.model, data, self.foot_geoms)
            low = depth > FLOOR_TOLERANCE
            if not low.any():
                break
            for k in np.flatnonzero(low):
                if not active[k]:
                    targets[k] = data.site_xpos[self.sole_sites[k]]
                targets[k, 2] += depth[k]
                self.pins[k].set_target(mink.SE3.from_translation(targets[k]))
                self.pins[k].set_position_cost(PIN_COST)
            active |= low
            self._steps(tasks + [self.pins[k] for k in np.flatnonzero(active)], FLOOR_ITERATIONS)
        self.pin_error = np.linalg.norm(data.site_xpos[self.sole_sites] - targets, axis=-1)
        q = cfg.q.copy()
        under = -_lowest(self.model, data, self.body_geoms).min()
        if under > FLOOR_TOLERANCE:
            q[2] += under
        return q

    def _steps(self, tasks: list, count: int) -> None:
        for _ in range(count):
            v = mink.solve_ik(self.config, tasks, 1.0, QP_SOLVER, damping=IK_DAMPING, limits=[])
            self.config.integrate_inplace(v, 1.0)
