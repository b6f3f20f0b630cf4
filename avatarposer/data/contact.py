"""Floor contact, causally, frame by frame: no foot under the floor, and a planted foot stays planted.

Part of every prediction (``Predictor.predict_motion``, ``pipeline.predict_from_trackers``,
``StreamingPoser``, so ``live serve`` too), after the root is placed on the tracked head and before
the arms are solved onto the controllers (so a lifted body keeps its hands on them). Per frame, with
the floor at z = 0:

1. Each foot's lowest sole point (:func:`lowest_soles`: under the ankle, under the toe joint, at the
   back of the heel and at the toe tip, the humanoid's foot) is followed. A foot is **planted** when
   that point is within ``ContactRule.plant_height`` of the floor and moves horizontally slower than
   ``plant_speed``; it stays planted until the network's foot rises above ``release_height`` or moves
   faster than ``release_speed`` (hysteresis). A released foot is planted again once it is free.
2. A planted foot's ankle is held where it was planted (x, y), with its sole on the floor. A foot
   in the air follows the network, raised where its sole would be under the floor. A hold ramps in,
   and out when the foot is released, by a smoothstep over ``blend_seconds``, so the shown foot's
   velocity never jumps.
3. The legs reach those ankle targets by two-bone IK (``ik.two_bone_ik(limb=ik.LEGS)``): hips
   and knees turn, each foot keeps its global orientation. Joints are never clamped one by one.
4. If a sole is still under the floor (the target was out of the leg's reach, e.g. the head so
   low that the pelvis is at the floor), the whole body is lifted by the rest.

Only the legs and ``trans`` change; the spine and the arms' rotations are the network's. A lift
(step 4) moves the head above its tracker by the lift.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..config import check_numbers
from ..errors import AvatarPoserError
from ..geometry.ik import LEGS, _frame_fk, _frame_ik, _limb_skeleton
from ..geometry.skeleton import PARENTS
from ..geometry.splines import true_runs
from .floor import _FOOT_POINT_JOINTS, _foot_points, foot_end_points, sole_points

# A foot is raised by bending the leg only while its ankle stays this far (times the leg's length)
# below its hip: about 115 deg of knee flexion for a level thigh. Beyond, the body is lifted.
MIN_HIP_TO_ANKLE_DROP = 0.35


SPEED_AXES = ("horizontal", "vertical")


@dataclasses.dataclass(frozen=True)
class ContactRule:
    """When a foot (a sole point, a foot geom) counts as planted: its height above the floor and its speed.

    The one contact rule of the toolkit: the pipeline's causal floor contact (:class:`FloorContact`,
    :data:`DEFAULT_RULE`), the clean-up's stances (``sim_eval.clean.CONTACT_RULE``), the
    plausibility metrics' contact windows (``sim_eval.thresholds.Thresholds.contact_rule``) and the
    stitcher's planted feet (``sim_eval.tracking.SEAM_CONTACT_RULE``) all test their feet with
    :meth:`plants` / :meth:`holds` / :meth:`step` (or :func:`contact_mask`). They differ in the values,
    each documented where it is defined (table in ``docs/tracking.md``), and in what the caller
    measures: its height reference (the floor, or a joint's own lowest height) and its speed's
    finite difference (causal, central, frame pair).

    The defaults are the pipeline's, chosen on 29 Bandai clips (walks, runs, raised hands) with the
    shipped model: MPJPE 2.13 -> 2.08 cm, jitter x1.14, no sole under the floor; ``blend_seconds`` 0.2 s (from
    0.12) on the 29 log-alone clips of ``benchmarks/bench_floor_contact.py``, three sets: jitter x1.21 -> x1.12 on
    Bandai's held-out contents, x0.98 / x1.01 on CMU / DeepMimic, MPJPE unchanged (``docs/physics.md``).

    Attributes:
        plant_height, plant_speed: [m], [m/s] a foot lower than this and slower than this is planted.
        release_height, release_speed: [m], [m/s] a planted foot stays planted until it rises above
            this, or moves faster (hysteresis against chatter); equal to the plant values: no hysteresis.
        speed_axis: which part of the foot's velocity the speeds are: ``"horizontal"`` (the norm of
            x, y: a planted foot does not slide) or ``"vertical"`` (|z|: a landing or lifting foot is
            not standing). :meth:`speed` takes it from a velocity.
        min_seconds: [s] a contact shorter than this is no contact (:func:`contact_mask`); 0: any.
        release_distance: [m] (:class:`FloorContact` only) a planted foot is also released once the
            network's foot is this far (horizontally) from where it is held: the network has stepped,
            however slowly.
        blend_seconds: [s] (:class:`FloorContact` only) a hold ramps in, and out when released, by a
            smoothstep over this time (no pop, no jerk when the lock takes or lets go).
        tolerance: [m] (:class:`FloorContact` only) a sole this far under the floor is not corrected
            (float noise).
    """

    plant_height: float = 0.03
    plant_speed: float = 0.15
    release_height: float = 0.05
    release_speed: float = 0.3
    release_distance: float = 0.02
    blend_seconds: float = 0.2
    tolerance: float = 1e-4
    speed_axis: str = "horizontal"
    min_seconds: float = 0.0

    def __post_init__(self):
        if self.speed_axis not in SPEED_AXES:
            raise AvatarPoserError(f"ContactRule.speed_axis must be one of {SPEED_AXES}, got {self.speed_axis!r}")
        check_numbers(self, strict=False, skip=("speed_axis",))
        if self.release_height < self.plant_height or self.release_speed < self.plant_speed:
            raise AvatarPoserError("ContactRule: the release thresholds must not be below the plant thresholds")

    @property
    def hysteresis(self) -> bool:
        """Whether releasing takes more than planting (release thresholds above the plant ones)."""
        return self.release_height > self.plant_height or self.release_speed > self.plant_speed

    def speed(self, velocity: np.ndarray) -> np.ndarray:
        """(...) [m/s] the speed this rule compares, from (..., 3) [m/s] velocities (z up): see ``speed_axis``."""
        velocity = np.asarray(velocity, dtype=np.float64)
        if velocity.shape[-1:] != (3,):
            raise AvatarPoserError(f"ContactRule.speed needs (..., 3) velocities, got {velocity.shape}")
        if self.speed_axis == "vertical":
            return np.abs(velocity[..., 2])
        return np.linalg.norm(velocity[..., :2], axis=-1)

    def plants(self, height: np.ndarray, speed: np.ndarray) -> np.ndarray:
        """Bool (...): a foot at ``height`` [m] moving at ``speed`` [m/s] (same shapes) is planted now:
        lower than ``plant_height`` and slower than ``plant_speed``."""
        return (np.asarray(height) < self.plant_height) & (np.asarray(speed) < self.plant_speed)

    def holds(self, height: np.ndarray, speed: np.ndarray) -> np.ndarray:
        """Bool (...): a planted foot at ``height`` [m] moving at ``speed`` [m/s] stays planted: no higher than
        ``release_height`` and no faster than ``release_speed``."""
        return (np.asarray(height) <= self.release_height) & (np.asarray(speed) <= self.release_speed)

    def step(self, planted: np.ndarray, height: np.ndarray, speed: np.ndarray) -> np.ndarray:
        """Bool (...): the feet planted after this frame, from those planted before (``planted``) and this
        frame's ``height`` [m] and ``speed`` [m/s]: planted ones that :meth:`holds`, and any that :meth:`plants`."""
        return (np.asarray(planted, bool) & self.holds(height, speed)) | self.plants(height, speed)


DEFAULT_RULE = ContactRule()  # the pipeline's causal floor contact (FloorContact): see the class docstring


def contact_mask(height: np.ndarray, speed: np.ndarray, rule: ContactRule, times: np.ndarray | None = None
                 ) -> np.ndarray:
    """(T, ...) bool: which feet are planted in each frame, by ``rule`` (its hysteresis and ``min_seconds``).

    Args:
        height: (T, ...) [m] each foot's height above the caller's reference (e.g. the floor).
        speed: (T, ...) [m/s] its speed, the part ``rule.speed_axis`` names (see :meth:`ContactRule.speed`).
        rule: the thresholds. Without hysteresis a frame is planted when :meth:`ContactRule.plants`;
            with it, frame by frame through :meth:`ContactRule.step`, nothing planted before frame 0.
        times: (T,) [s] frame times, needed when ``rule.min_seconds > 0``: a run of planted frames
            from ``t0`` to ``t1`` with ``times[t1] - times[t0] < min_seconds`` is dropped.
    """
    height, speed = np.asarray(height, dtype=np.float64), np.asarray(speed, dtype=np.float64)
    if height.shape != speed.shape or height.ndim < 1:
        raise AvatarPoserError(f"contact_mask needs height and speed of one shape (T, ...), got {height.shape}, "
                               f"{speed.shape}")
    if not rule.hysteresis:
        planted = rule.plants(height, speed)
    else:
        planted = np.zeros(height.shape, bool)
        state = np.zeros(height.shape[1:], bool)
        for i in range(len(height)):
            state = rule.step(state, height[i], speed[i])
            planted[i] = state
    if rule.min_seconds > 0 and len(planted):
        if times is None or np.shape(times) != (len(height),):
            raise AvatarPoserError(f"contact_mask with min_seconds needs (T,) times, got "
                                   f"{None if times is None else np.shape(times)}")
        times = np.asarray(times, dtype=np.float64)
        flat = planted.reshape(len(planted), -1)
        for j in range(flat.shape[1]):
            for start, stop in true_runs(flat[:, j]):
                if times[stop - 1] - times[start] < rule.min_seconds:
                    flat[start:stop, j] = False
        planted = flat.reshape(planted.shape)
    return planted


def lowest_soles(positions: np.ndarray, rotations: np.ndarray, rest: np.ndarray) -> np.ndarray:
    """(T,2,3) [m] each foot's lowest sole point (left, right) from (T,22,3) positions and (T,22,3,3) rotations:
    the lowest of the points under its ankle and toe joint (``floor.sole_points``) and of the ends of its
    heel and toe (``floor.foot_end_points``: a foot pitched toe-down reaches the floor at its tip)."""
    points = np.concatenate([sole_points(positions, rotations, rest), foot_end_points(positions, rotations, rest)],
                            1).reshape(len(positions), 4, 2, 3)  # (T, ankle|toe|heel end|toe end, L|R, 3)
    lowest = points[..., 2].argmin(1)  # (T,2)
    t = np.arange(len(points))[:, None]
    return points[t, lowest, np.arange(2)[None]]


def _sole_matrices(rest: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One frame's lowest sole points (:func:`FloorContact._feet`) as one matmul: (4,4,2) homogeneous offsets of
    the sole point and the end point (columns) hanging from the left and right ankle and toe joint (the
    ``LEGS.order`` of those joints), and the (4,3,2) world drops subtracted from them (``floor._foot_points``)."""
    offsets, drops = _foot_points(rest)
    if _FOOT_POINT_JOINTS != (*_FOOT_ORDER, *_FOOT_ORDER):
        raise AssertionError(f"floor's foot points hang from {_FOOT_POINT_JOINTS}, not twice {_FOOT_ORDER}")
    matrices = np.ones((4, 4, 2))
    matrices[:, :3, 0], matrices[:, :3, 1] = offsets[:4], offsets[4:]
    subtract = np.zeros((4, 3, 2))
    subtract[:, 2, 1] = drops[4:]
    return matrices, subtract


_FOOT_ORDER = LEGS.order[LEGS.o_end.start:]  # ankles, toes: the last two levels of the legs' tree
if _FOOT_ORDER != (*LEGS.end, *LEGS.tips):
    raise AssertionError(f"the legs' FK order ends with {_FOOT_ORDER}, not the ankles and toes")


class FloorContact:
    """The causal floor-contact filter of one stream (see the module docstring); :meth:`reset` between streams.

    Args:
        rest_joints: (22,3) [m] the avatar's rest joints (body frame).
        rule: the contact thresholds.
    """

    def __init__(self, rest_joints: np.ndarray, rule: ContactRule = DEFAULT_RULE):
        self.rest_joints = np.asarray(rest_joints, dtype=np.float64)
        self.rule = rule
        bones = np.linalg.norm(self.rest_joints - self.rest_joints[[0, *PARENTS[1:]]], axis=-1)
        self._leg_length = bones[list(LEGS.middle)] + bones[list(LEGS.end)]  # (2,) hip -> knee -> ankle [m]
        self._min_drop = (MIN_HIP_TO_ANKLE_DROP * self._leg_length).tolist()  # (2,) [m] of an ankle below its hip
        self._legs = _limb_skeleton(self.rest_joints, LEGS)
        self._soles = _sole_matrices(self.rest_joints)
        self.reset()

    def reset(self) -> None:
        """Forget the feet (a new stream): nothing planted, no corrections."""
        self.planted = np.zeros(2, bool)  # (left, right)
        self._lock = [[0.0, 0.0], [0.0, 0.0]]  # planted ankles' (x, y) [m]
        self._phase = [0.0, 0.0]  # how far each foot's hold has ramped in, 0 (free) .. 1 (held)
        self._previous: np.ndarray | None = None  # the network's lowest sole points of the last frame (2,3)

    def _feet(self, local: np.ndarray, trans: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One frame's FK of the legs alone (``ik._frame_fk``: (9,4,4) transforms, ``LEGS.order``) and its feet's
        lowest sole points (2,3) [m] (left, right), as :func:`lowest_soles`."""
        g = _frame_fk(local, trans, LEGS, self._legs)
        matrices, subtract = self._soles
        points = (g[LEGS.o_end.start:, :3] @ matrices - subtract).tolist()  # (ankle L, R, toe L, R; xyz; sole, end)
        soles: list[float] = []
        for side in range(2):  # lowest of: under the ankle, under the toe, the heel's end, the toe's end
            best, best_z = None, math.inf
            for joint, column in ((side, 0), (2 + side, 0), (side, 1), (2 + side, 1)):
                z = points[joint][2][column]
                if z < best_z or best is None:
                    best, best_z = (joint, column), z
            joint, column = best
            soles += (points[joint][0][column], points[joint][1][column], best_z)
        return g, np.array(soles).reshape(2, 3)

    def __call__(self, local: np.ndarray, trans: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """One frame: (22,3,3) local rotations and (3,) [m] trans -> the same with the feet on the floor.

        ``dt`` [s]: time since the previous frame (its sole speed and blend); not positive or not
        finite (the first frame, a gap) counts as no motion and no blending.
        """
        rule = self.rule
        legs, soles = self._feet(local, trans)  # the network's legs
        positions = legs[:, :3, 3]
        hips, ankles = positions[LEGS.o_upper].tolist(), positions[LEGS.o_end].tolist()  # (2,3) each
        moving = self._previous is not None and math.isfinite(dt) and dt > 0
        speed = rule.speed(soles - self._previous) / dt if moving else np.zeros(2)  # backward difference: causal
        self._previous = soles
        height = soles[:, 2]
        holds, plants = rule.holds(height, speed).tolist(), rule.plants(height, speed).tolist()
        heights = height.tolist()
        planted = self.planted.tolist()
        # The hold ramps in while planted and out when released, by a smoothstep over blend_seconds, so the
        # shown foot's velocity never jumps: it is the network's at the start of a ramp and zero (held) at
        # its end. Held: at its lock (x, y), its sole on the floor. Either way never under the floor.
        step = (dt / rule.blend_seconds if rule.blend_seconds > 0 else 1.0) if moving else 1.0
        targets, moved = [], 0.0
        for side, (ax, ay, az) in enumerate(ankles):
            lock = self._lock[side]
            dx, dy = lock[0] - ax, lock[1] - ay
            held = planted[side] and holds[side] and math.sqrt(dx * dx + dy * dy) <= rule.release_distance
            # A released foot is planted again only once its hold has ramped out (it is the network's again),
            # where the network has it.
            if not held and self._phase[side] <= 0 and plants[side]:
                lock = self._lock[side] = [ax, ay]
                held = True
            planted[side] = held
            phase = self._phase[side] = min(max(self._phase[side] + (step if held else -step), 0.0), 1.0)
            weight = phase * phase * (3.0 - 2.0 * phase)  # smoothstep
            down = -heights[side]  # the vertical correction that puts the sole on the floor
            tx, ty, tz = ax + weight * (lock[0] - ax), ay + weight * (lock[1] - ay), az + max(weight * down, down)
            highest = max(hips[side][2] - self._min_drop[side], min(az, tz))
            tz = min(tz, highest)  # raised no higher (a kick's own foot stays up)
            targets.append([tx, ty, tz])
            moved = max(moved, abs(tx - ax), abs(ty - ay), abs(tz - az))
        self.planted = np.array(planted)
        if moved > rule.tolerance:
            local = _frame_ik(local, trans, targets, None, LEGS, self._legs, True, legs)
            height = self._feet(local, trans)[1][:, 2]
        below = -height.min()
        if below > rule.tolerance:  # out of the legs' reach: lift the body
            trans = trans + [0.0, 0.0, below]
        return local, trans


def apply_floor_contact(local: np.ndarray, trans: np.ndarray, rest_joints: np.ndarray, times: np.ndarray,
                        rule: ContactRule = DEFAULT_RULE) -> tuple[np.ndarray, np.ndarray]:
    """A whole motion through one :class:`FloorContact`, frame after frame (what streaming does).

    Args:
        local: (T,22,3,3) local rotations; trans: (T,3) [m] AMASS trans, floor at z = 0.
        rest_joints: (22,3) [m]; times: (T,) [s] frame times (any rate).

    Returns:
        (local, trans) of the same shapes: legs and trans changed, everything else as given.
    """
    local, trans = np.array(local, dtype=np.float64), np.array(trans, dtype=np.float64)
    times = np.asarray(times, dtype=np.float64)
    if local.shape[1:] != (22, 3, 3) or trans.shape != (len(local), 3) or times.shape != (len(local),):
        raise AvatarPoserError(f"apply_floor_contact needs local (T,22,3,3), trans (T,3), times (T,), got "
                               f"{local.shape}, {trans.shape}, {times.shape}")
    contact = FloorContact(rest_joints, rule)
    dt = np.diff(times, prepend=np.nan)
    for t in range(len(local)):
        local[t], trans[t] = contact(local[t], trans[t], float(dt[t]))
    return local, trans
