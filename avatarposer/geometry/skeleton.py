"""SMPL-22 skeleton: joint names, kinematic tree, joint sets, rest joints, joint ranges and body measures.

The body measures (:func:`rest_head_height`, :func:`scale_skeleton`, :func:`scale_arms`) turn a user's
measured head height and arm span (``headset.calibration``) into a skeleton.

Conventions, written once for the whole project:

* Joint order is SMPL's 0-21 (``JOINT_NAMES``); hands and face are not modelled.
* Rest joints are in the SMPL body frame: metres, +y up, the body faces +z,
  +x points to the body's left.
* The world is z-up, metres, right-handed (AMASS, MuJoCo). A motion's root
  rotation maps the body frame into the world, so the T-pose standing upright
  in the world has root rotation ``BODY_TO_WORLD`` (+90 deg about x).
* Motion ``trans`` follows AMASS: pelvis world position minus rest pelvis.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..errors import MAX_MESSAGE_CHARS, AvatarPoserError, InputError, clip_text  # noqa: F401 (re-exported)

JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee",
    "spine2", "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot",
    "neck", "left_collar", "right_collar", "head", "left_shoulder",
    "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
)
PARENTS: tuple[int, ...] = (
    -1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19,
)
NUM_JOINTS = 22

# Neutral mean-shape SMPL-H rest joints [m], SMPL body frame (y up, facing +z).
# Figures from shared/skeleton/smpl22_neutral.json, embedded so the package
# works on its own.
NEUTRAL_REST_JOINTS = np.array([
    (-0.001795, -0.223333,  0.028219),  #  0 pelvis,
    ( 0.067725, -0.314740,  0.021404),  #  1 left_hip,
    (-0.069466, -0.313855,  0.023899),  #  2 right_hip,
    (-0.004328, -0.114370,  0.001523),  #  3 spine1,
    ( 0.102001, -0.689938,  0.016908),  #  4 left_knee,
    (-0.107756, -0.696424,  0.015049),  #  5 right_knee,
    ( 0.001159,  0.020810,  0.002615),  #  6 spine2,
    ( 0.088406, -1.087899, -0.026785),  #  7 left_ankle,
    (-0.091982, -1.094839, -0.027263),  #  8 right_ankle,
    ( 0.002616,  0.073732,  0.028040),  #  9 spine3,
    ( 0.114764, -1.143690,  0.092503),  # 10 left_foot,
    (-0.117354, -1.142983,  0.096085),  # 11 right_foot,
    (-0.000162,  0.287603, -0.014817),  # 12 neck,
    ( 0.081461,  0.195482, -0.006050),  # 13 left_collar,
    (-0.079143,  0.192565, -0.010575),  # 14 right_collar,
    ( 0.004990,  0.352572,  0.036532),  # 15 head,
    ( 0.172438,  0.225951, -0.014918),  # 16 left_shoulder,
    (-0.175155,  0.225116, -0.019719),  # 17 right_shoulder,
    ( 0.432050,  0.213179, -0.042374),  # 18 left_elbow,
    (-0.428897,  0.211787, -0.041119),  # 19 right_elbow,
    ( 0.681284,  0.222165, -0.043545),  # 20 left_wrist,
    (-0.684196,  0.219560, -0.046679),  # 21 right_wrist
])

# Joint sets used by metrics and trackers (indices into JOINT_NAMES).
PELVIS, NECK, HEAD = 0, 12, 15
SPINE_JOINTS: tuple[int, ...] = (3, 6, 9)  # spine1-3, pelvis up
LEFT_WRIST, RIGHT_WRIST = 20, 21
TRACKED_JOINTS: tuple[int, ...] = (HEAD, LEFT_WRIST, RIGHT_WRIST)  # AvatarPoser's 3 inputs
TRACKED_JOINTS_WITH_PELVIS: tuple[int, ...] = (HEAD, LEFT_WRIST, RIGHT_WRIST, 0)  # 4 inputs
HAND_JOINTS: tuple[int, ...] = (20, 21)
UPPER_BODY_JOINTS: tuple[int, ...] = (3, 6, 9, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21)
LOWER_BODY_JOINTS: tuple[int, ...] = (0, 1, 2, 4, 5, 7, 8, 10, 11)
FOOT_JOINTS: tuple[int, ...] = (7, 8, 10, 11)  # ankles and toes ("foot" in SMPL)
KNEE_JOINTS: tuple[int, ...] = (4, 5)
# The joint each joint becomes under a left-right mirror (across the body's x = 0 plane).
MIRRORED_JOINTS: tuple[int, ...] = (0, 2, 1, 3, 5, 4, 6, 8, 7, 9, 11, 10, 12, 14, 13, 15, 17, 16, 19, 18, 21, 20)
LEFT_ARM: tuple[int, ...] = (16, 18, 20)  # shoulder, elbow, wrist
RIGHT_ARM: tuple[int, ...] = (17, 19, 21)

# [m] the sole of the foot below the lowest foot joint (SMPL's toe joint sits inside the foot), for the
# neutral skeleton; scaled with body size. Shared by the MuJoCo humanoid's feet and calibration's floor.
SOLE_BELOW_TOE = 0.03
# The feet of the neutral skeleton [m], scaled with the head-to-toe span (``foot_shape``): half width (x);
# heel: how far the heel reaches behind the ankle (-z); toe length in front of the toe joint (+z); toe half
# height; the edge radii of the heel and toe (rounded boxes). The MuJoCo humanoid's foot geoms and the
# floor contact's heel and toe-tip points (``floor.foot_end_points``) are this one foot.
FOOT_SHAPE = {"half_width": 0.048, "heel": 0.03, "toe_length": 0.06, "toe_half_height": 0.025,
              "heel_radius": 0.025, "toe_radius": 0.015}

# Body frame (y up, +z forward) -> world (z up): +90 deg about x.
BODY_TO_WORLD = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])

# Physical ranges every reader checks (motion, BVH, AMASS, body model, tracker log, calibration). A value
# beyond them is a unit or parse error, not a body, and would overflow forward kinematics into NaN.
MAX_REST_COORD = 10.0  # [m] |coordinate| of a rest joint, bone offset or model vertex; a body is ~2 m
MAX_POSITION = 1e3  # [m] |coordinate| of a world position (motion trans, trackers): no capture room is bigger
MAX_ROTVEC_NORM = 1e3  # [rad] axis-angle magnitude; SMPL poses are <= pi, unwrapped ones a few turns
FPS_RANGE = (1.0, 1000.0)  # [Hz] frame rates of motions
MAX_BVH_JOINTS = 1000  # joints in a BVH hierarchy; mocap skeletons have 20-150 (with fingers)
# Size caps, checked from a file's headers before anything is allocated (avatarposer/data/npz.py, amass.py).
MAX_FRAMES = 1_000_000  # frames of a motion or tracker log: 4.6 h at 60 Hz; its poses are 0.5 GB as float64
MAX_JOINT_FRAMES = 10_000_000  # frames x joints of a capture (AMASS poses): 27 min of SMPL-H at 120 Hz, 0.24 GB
MAX_RESAMPLE_RATIO = 16.0  # output frames per source frame when resampling (e.g. 4 Hz keyframes to 60 fps)

# A plausible body (``check_rest_plausible``, ``check_root_speed``): what a reader refuses as absurd, though
# finite and within the ranges above. A user-stated ``scale`` (a giant, a doll) multiplies the lengths and speed.
BONE_LENGTH_RANGE = (0.001, 1.0)  # [m] every rest bone; neutral SMPL: 0.06 m (spine) to 0.40 m (shin)
STANDING_HEIGHT_RANGE = (0.5, 2.6)  # [m] ``Skeleton.height`` of a rest skeleton (a toddler to the tallest adult)
MAX_ROOT_SPEED = 30.0  # [m/s] pelvis speed between frames; sprinters reach 12 m/s, a 45 m fall 30 m/s
class SkeletonError(InputError):
    """Rest joints of the wrong shape, outside the physical range or not a plausible body; the message names
    the skeleton."""


def joint_index(name: str) -> int:
    """Index of an SMPL joint by name; raises ValueError listing valid names."""
    try:
        return JOINT_NAMES.index(name)
    except ValueError:
        raise AvatarPoserError(f"unknown SMPL joint name {name!r}; valid names: {', '.join(JOINT_NAMES)}") from None


@dataclasses.dataclass(frozen=True)
class Skeleton:
    """An SMPL-22 skeleton: the tree is fixed, the rest joints vary by subject.

    Attributes:
        rest_joints: (22, 3) rest (T-pose) joint positions [m] in the SMPL body frame.
        name: where the skeleton came from, e.g. "neutral" or a BVH path.
    """

    rest_joints: np.ndarray
    name: str = "neutral"

    def __post_init__(self):
        raw = np.asarray(self.rest_joints)
        if raw.dtype.kind not in "iuf":
            raise SkeletonError(f"Skeleton {self.name!r}: rest_joints must hold real numbers [m], got dtype {raw.dtype}")
        rest = raw.astype(np.float64)
        if rest.shape != (NUM_JOINTS, 3):
            raise SkeletonError(f"Skeleton {self.name!r}: rest_joints must have shape (22, 3), got {rest.shape}")
        if not np.isfinite(rest).all():
            raise SkeletonError(f"Skeleton {self.name!r}: rest_joints contain NaN or inf")
        if np.abs(rest).max() > MAX_REST_COORD:
            j = int(np.argwhere(np.abs(rest) > MAX_REST_COORD)[0][0])
            raise SkeletonError(f"Skeleton {self.name!r}: rest joint {j} ({JOINT_NAMES[j]}) at {rest[j].tolist()} is "
                                f"beyond {MAX_REST_COORD:g} m; rest joints are metres in the body frame")
        object.__setattr__(self, "rest_joints", rest)

    @property
    def parents(self) -> tuple[int, ...]:
        return PARENTS

    @property
    def offsets(self) -> np.ndarray:
        """(22, 3) rest offset of each joint from its parent [m]; row 0 is the rest pelvis."""
        off = self.rest_joints.copy()
        off[1:] -= self.rest_joints[list(PARENTS[1:])]
        return off

    @property
    def bone_lengths(self) -> np.ndarray:
        """(22,) length of the bone from each joint's parent to it [m]; 0 for the root."""
        lengths = np.linalg.norm(self.offsets, axis=1)
        lengths[0] = 0.0
        return lengths

    @property
    def height(self) -> float:
        """Approximate standing height [m]: head joint to lowest foot joint plus a head top of 0.1 m."""
        return head_to_toe_span(self.rest_joints) + 0.1

    @classmethod
    def neutral(cls) -> "Skeleton":
        """The neutral mean-shape SMPL skeleton."""
        return cls(NEUTRAL_REST_JOINTS.copy(), "neutral")


def _stated(scale: float) -> str:
    return "" if scale == 1 else f" (at the stated scale x{scale:g})"


def _check_scale(scale, where: str, error: type[ValueError]) -> float:
    if isinstance(scale, bool) or not isinstance(scale, (int, float, np.integer, np.floating)) \
            or not (math.isfinite(scale) and scale > 0):
        raise error(f"{where}: scale must be a positive number (the body's size over a person's), "
                    f"got {clip_text(repr(scale), 40)}")
    return float(scale)


def check_rest_plausible(rest_joints, where: str = "rest skeleton", scale: float = 1.0,
                         error: type[ValueError] = SkeletonError) -> np.ndarray:
    """(22,3) ``rest_joints`` [m, SMPL body frame] as float64 if they are a plausible standing body, else ``error``.

    Plausible: upright in the body frame (y up: the head joint above the pelvis, the pelvis above every
    foot joint), a height (:attr:`Skeleton.height`) in ``STANDING_HEIGHT_RANGE`` and every bone in
    ``BONE_LENGTH_RANGE``; lengths times ``scale`` when the user states that the body is ``scale`` times a
    person's size (the message then says so). All-zero, upside-down and x6 skeletons are refused.

    Args:
        rest_joints: (22,3) rest joints [m].
        where: the file or source, named first in the message.
        scale: the stated size over a person's (1: a person).
        error: the caller's error class (a ``ValueError``), raised with the message.
    """
    where = clip_text(where, 200)
    scale = _check_scale(scale, where, error)
    try:
        skeleton = Skeleton(rest_joints, where)
    except SkeletonError as exc:
        raise error(str(exc)) from None
    rest, stated = skeleton.rest_joints, _stated(scale)
    spread = float(np.ptp(rest, axis=0).max())
    if spread < BONE_LENGTH_RANGE[0] * scale:
        raise error(f"{where}: rest skeleton is degenerate: all 22 rest joints lie within {spread * 1e3:.3g} mm "
                    f"of one point{stated}; not a body")
    y, feet = rest[:, 1], list(FOOT_JOINTS)
    if not y[HEAD] > y[0] > y[feet].max():
        raise error(f"{where}: rest skeleton is not upright: in the SMPL body frame (y up) the head joint (y = "
                    f"{y[HEAD]:.3f} m) must be above the pelvis ({y[0]:.3f} m) and the pelvis above every foot "
                    f"joint (highest {y[feet].max():.3f} m); upside down, or another axis up?")
    low, high = (v * scale for v in STANDING_HEIGHT_RANGE)
    if not low <= skeleton.height <= high:
        raise error(f"{where}: rest skeleton is {skeleton.height:.3g} m tall, outside {low:g}-{high:g} m{stated}; "
                    "a unit error or a scaled skeleton? (a body of another size needs its scale stated)")
    bones = skeleton.bone_lengths[1:]
    low, high = (v * scale for v in BONE_LENGTH_RANGE)
    bad = 1 + np.flatnonzero(~((bones >= low) & (bones <= high)))
    if bad.size:
        j = int(bad[0])
        raise error(f"{where}: rest bone {JOINT_NAMES[PARENTS[j]]} -> {JOINT_NAMES[j]} is {bones[j - 1]:.4g} m "
                    f"long, outside {low:g}-{high:g} m{stated} ({bad.size} bone(s) out of range); not a body")
    return rest


def check_root_speed(trans, fps: float, where: str = "motion", scale: float = 1.0,
                     error: type[ValueError] = SkeletonError) -> None:
    """Raise ``error`` naming the frames where (T,3) root positions ``trans`` [m] at ``fps`` [Hz] move faster
    than ``MAX_ROOT_SPEED`` m/s (times a stated ``scale``) between consecutive frames.

    A frame is named by its index, the frame the root jumps into (a 5 m teleport at 90 fps is 450 m/s).
    """
    where = clip_text(where, 200)
    scale = _check_scale(scale, where, error)
    trans = np.asarray(trans, dtype=np.float64)
    if len(trans) < 2:
        return
    with np.errstate(over="ignore", invalid="ignore"):
        speed = np.linalg.norm(np.diff(trans, axis=0), axis=-1) * float(fps)
    limit = MAX_ROOT_SPEED * scale
    fast = 1 + np.flatnonzero(~(speed <= limit))
    if fast.size:
        frames = ", ".join(str(int(f)) for f in fast[:8]) + (f" and {fast.size - 8} more" if fast.size > 8 else "")
        raise error(f"{where}: the root moves faster than {limit:g} m/s{_stated(scale)}: up to "
                    f"{np.nanmax(speed):.4g} m/s, into frame(s) {frames} (at {float(fps):g} fps); a teleport, a "
                    "glitch or a unit error")


# Anatomical joint ranges [deg] per hinge axis (x, y, z) of the left and middle joints, in the SMPL body
# frame (x left, y up, z forward; the local rotation is intrinsic XYZ Euler angles). Right joints mirror
# them (y and z negated). Signs: x > 0 bends the spine, neck and head forward, the hip backward
# (extension), the knee into flexion and the ankle and toes down (plantarflexion); z > 0 raises the left
# arm and collar and abducts the left hip; y < 0 flexes the left elbow and swings the left arm forward.
# Values after the AAOS normal ranges (Greene & Heckman 1994), the spine split over three segments; the
# elbow's x range is forearm pronation/supination, which SMPL puts into the elbow and wrist rotations.
# The ankle's dorsiflexion is the loaded one, 40 deg (the weight-bearing lunge test's norm, about 10 deg past
# AAOS's unloaded 20-30): runs, landings and deep knee bends reach it (Bandai runs, DeepMimic jumps at 35-39).
# The MuJoCo humanoid's hinge limits (mjcf) and the importers' range checks both read this one table.
JOINT_RANGES_DEG: dict[str, tuple[tuple[float, float], ...]] = {
    "left_hip": ((-125, 30), (-45, 45), (-30, 50)),
    "spine1": ((-30, 45), (-30, 30), (-30, 30)),
    "left_knee": ((-5, 150), (-20, 20), (-10, 10)),
    "spine2": ((-20, 30), (-20, 20), (-20, 20)),
    "left_ankle": ((-40, 50), (-30, 30), (-35, 35)),
    "spine3": ((-20, 30), (-20, 20), (-20, 20)),
    "left_foot": ((-60, 30), (-10, 10), (-10, 10)),
    "neck": ((-40, 50), (-50, 50), (-35, 35)),
    "left_collar": ((-20, 20), (-25, 25), (-15, 35)),
    "head": ((-40, 40), (-40, 40), (-30, 30)),
    "left_shoulder": ((-90, 90), (-140, 70), (-100, 120)),
    "left_elbow": ((-90, 90), (-150, 10), (-10, 10)),
    "left_wrist": ((-80, 80), (-30, 30), (-80, 70)),
}


# Flexion axes of the hinge-like joints in the SMPL body frame (the rest pose): flexion is a positive rotation
# about them (the knee's x, the left elbow's -y: the signs of ``JOINT_RANGES_DEG``). The importers turn the
# thighs, shins, upper arms and forearms about their bones so that each knee and elbow bends about its axis.
HINGE_FLEXION_AXES: dict[str, tuple[float, float, float]] = {
    "left_knee": (1.0, 0.0, 0.0), "right_knee": (1.0, 0.0, 0.0),
    "left_elbow": (0.0, -1.0, 0.0), "right_elbow": (0.0, 1.0, 0.0),
}


def joint_ranges_deg(name: str) -> np.ndarray:
    """(3,2) [deg] range of the x, y, z hinges of joint ``name`` (``JOINT_RANGES_DEG``, mirrored for right joints)."""
    ranges = np.array(JOINT_RANGES_DEG[name.replace("right_", "left_")], dtype=float)
    if name.startswith("right_"):
        ranges[1:] = -ranges[1:, ::-1]
    return ranges


def axis_rotations(axis: int, angle: np.ndarray) -> np.ndarray:
    """(...,3,3) rotations by (...) ``angle`` [rad] about axis ``axis`` (0 x, 1 y, 2 z): the hinges of
    ``JOINT_RANGES_DEG`` and the channels of a BVH (``bvh.euler_to_matrix``). numpy only, like this module."""
    c, s = np.cos(angle), np.sin(angle)
    i, j = ((1, 2), (2, 0), (0, 1))[axis]
    out = np.zeros(angle.shape + (3, 3))
    out[..., axis, axis] = 1.0
    out[..., i, i] = out[..., j, j] = c
    out[..., i, j], out[..., j, i] = -s, s
    return out


def _best_angle(m: np.ndarray, axis: int, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(N,) the angle in [lo, hi] [rad] about ``axis`` that maximises ``trace(R_axis(angle)^T m)`` for (N,3,3) m."""
    i, j = ((1, 2), (2, 0), (0, 1))[axis]
    a, b = m[:, i, i] + m[:, j, j], m[:, j, i] - m[:, i, j]  # trace = m_kk + a cos + b sin
    best = np.arctan2(b, a)
    best = lo + np.mod(best - lo, 2 * np.pi)  # into [lo, lo + 2 pi)
    ends = np.where(a * np.cos(lo) + b * np.sin(lo) >= a * np.cos(hi) + b * np.sin(hi), lo, hi)
    return np.where(best <= hi, best, ends)


def joint_range_excess_deg(local_rotmats: np.ndarray, sweeps: int = 40, joints=None) -> np.ndarray:
    """(T,22) [deg] how far each joint's local rotation lies beyond its range: the angle to the nearest rotation
    the range allows (:func:`nearest_in_range`; 0 inside; the root's column is 0).

    Args:
        local_rotmats: (T,22,3,3) local joint rotations (``Motion.local_rotmats``).
        sweeps: coordinate-ascent sweeps for the rotations whose Euler angles lie outside the range.
        joints: the joints to measure (default: all but the root); the other columns are 0.
    """
    return nearest_in_range(local_rotmats, sweeps, joints)[1]


def nearest_in_range(local_rotmats: np.ndarray, sweeps: int = 40, joints=None) -> tuple[np.ndarray, np.ndarray]:
    """The nearest rotation each joint's range allows: (T,22,3,3) rotations (the input where it is inside; the
    root's, and that of a joint not in ``joints``, unchanged) and (T,22) [deg] the angle from each input
    rotation to it (0 for those). ``joints``: the joints to bring into range (default: all but the root).

    The range is the box ``joint_ranges_deg`` of intrinsic XYZ Euler angles ``R = Rx(a) Ry(b) Rz(c)``, the
    humanoid's hinge order. A rotation with either of its Euler solutions in the box is inside. Otherwise
    the nearest allowed rotation maximises ``trace(R_allowed^T R)``, found by exact coordinate ascent (each
    angle in turn, in closed form within its range, ``sweeps`` times) from both solutions, from their y angles
    alone and from zero, clipped to the box.
    So a rotation near gimbal lock (an elbow bent 90 deg about y), whose Euler x and z are arbitrary, counts
    by its distance, not by its angles.
    """
    import warnings

    from scipy.spatial.transform import Rotation  # deferred: the rest of this module needs numpy only

    local = np.asarray(local_rotmats, dtype=np.float64)
    t = local.shape[0]
    cols = list(range(1, NUM_JOINTS)) if joints is None else [int(j) for j in joints]
    if not all(0 < j < NUM_JOINTS for j in cols):
        raise SkeletonError(f"joints must be SMPL-22 joints 1-21 (the root has no range), got {cols}")
    excess = np.zeros((t, NUM_JOINTS))
    nearest = local.copy()
    goal = local[:, cols].reshape(-1, 3, 3)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Gimbal lock detected")
        euler = Rotation.from_matrix(goal).as_euler("XYZ")
    other = euler + np.array([np.pi, 0.0, np.pi])
    other[:, 1] = np.pi - euler[:, 1]
    other = (other + np.pi) % (2 * np.pi) - np.pi
    ranges = np.radians(np.stack([joint_ranges_deg(JOINT_NAMES[j]) for j in cols]))  # (J,3,2)
    lo = np.broadcast_to(ranges[None, :, :, 0], (t, len(cols), 3)).reshape(-1, 3)
    hi = np.broadcast_to(ranges[None, :, :, 1], (t, len(cols), 3)).reshape(-1, 3)
    inside = ((euler >= lo) & (euler <= hi)).all(1) | ((other >= lo) & (other <= hi)).all(1)
    cos_best = np.ones(len(goal))
    best = goal.copy()
    todo = np.flatnonzero(~inside)
    if todo.size:
        g, lo, hi = goal[todo], lo[todo], hi[todo]
        g_t = np.swapaxes(g, -1, -2)
        cos_todo = np.full(len(todo), -2.0)
        best_todo = np.empty_like(g)
        starts = [euler[todo], other[todo], np.zeros_like(lo)]
        starts += [start * [0.0, 1.0, 0.0] for start in starts[:2]]  # near gimbal lock: x and z from zero
        for start in starts:
            e = np.clip(start, lo, hi)
            rx, ry, rz = (axis_rotations(k, e[:, k]) for k in range(3))
            for _ in range(sweeps):
                tr = lambda m: np.swapaxes(m, -1, -2)  # noqa: E731
                e[:, 0] = _best_angle(g @ tr(rz) @ tr(ry), 0, lo[:, 0], hi[:, 0])
                rx = axis_rotations(0, e[:, 0])
                e[:, 1] = _best_angle(tr(rx) @ g @ tr(rz), 1, lo[:, 1], hi[:, 1])
                ry = axis_rotations(1, e[:, 1])
                e[:, 2] = _best_angle(tr(ry) @ tr(rx) @ g, 2, lo[:, 2], hi[:, 2])
                rz = axis_rotations(2, e[:, 2])
            allowed = rx @ ry @ rz
            cos = np.clip((np.einsum("nij,nji->n", allowed, g_t) - 1.0) / 2.0, -1.0, 1.0)
            better = cos > cos_todo
            cos_todo[better], best_todo[better] = cos[better], allowed[better]
        cos_best[todo], best[todo] = cos_todo, best_todo
    excess[:, cols] = np.degrees(np.arccos(cos_best)).reshape(t, len(cols))
    nearest[:, cols] = best.reshape(t, len(cols), 3, 3)
    return nearest, excess


def head_to_toe_span(rest_joints: np.ndarray) -> float:
    """[m] the head joint above the lowest foot joint (ankles, toes) of (22,3) rest joints (body frame,
    y up): the body's size measure (heights, the humanoid's radii and mass, the sole)."""
    y = np.asarray(rest_joints, dtype=np.float64)[:, 1]
    return float(y[HEAD] - y[list(FOOT_JOINTS)].min())


def foot_shape(rest_joints: np.ndarray) -> dict[str, float]:
    """[m] ``FOOT_SHAPE`` scaled to (22,3) rest joints by their head-to-toe span over the neutral body's."""
    s = head_to_toe_span(rest_joints) / head_to_toe_span(NEUTRAL_REST_JOINTS)
    return {k: v * s for k, v in FOOT_SHAPE.items()}


def sole_clearance(rest_joints: np.ndarray) -> float:
    """[m] the sole of the foot below the lowest foot joint of (22,3) rest joints (body frame, y up):
    ``SOLE_BELOW_TOE`` scaled by the head-to-toe span over the neutral body's."""
    rest = np.asarray(rest_joints, dtype=np.float64)
    if rest.shape != (NUM_JOINTS, 3) or not np.isfinite(rest).all():
        raise SkeletonError(f"rest_joints must be a finite (22, 3) array [m], got shape {rest.shape}")
    return SOLE_BELOW_TOE * head_to_toe_span(rest) / head_to_toe_span(NEUTRAL_REST_JOINTS)


# ------------------------------------------------------------ body measures ---
# The body's size from its rest joints, and the template scaled to a user (``headset.calibration`` measures
# the user; these turn the measures into a skeleton).

# Standing head joint height / T-pose rest head joint height, both above the sole.
# Measured with ``evaluate.ground_truth.measure_head_ratios`` on all 2612 training clips of the built
# 60 fps Bandai Namco set (/tmp/data60/train.txt; one skeleton; 12 s of CPU): per clip,
# the floor is its lowest foot joint over the clip minus ``sole_clearance`` (the clips
# hover ~1.2 cm), and the median ratio is taken over the frames where the body stands
# still and upright (head < 5 cm/s, wrists < 15 cm/s, pelvis-to-neck within 10 deg of
# vertical, every foot joint within 3 cm of its standing-flat height, pelvis above 85 %
# of its rest height); 1270 clips had >= 10 such frames. Median over those clips 0.9820
# (10th-90th percentile 0.961-0.992; by style: "normal" 0.991, "elderly" 0.961):
# neck flexion, a slight knee bend and a slouch.
STANDING_HEAD_RATIO = 0.982
ARM_SCALE_RANGE = (0.6, 1.6)  # arm chains scaled by a factor in this range, else the span is implausible
ARM_CHAINS = ((13, *LEFT_ARM), (14, *RIGHT_ARM))  # collar, shoulder, elbow, wrist per side


def rest_joints_array(rest_joints, what: str = "template_rest") -> np.ndarray:
    """(22,3) float64 copy of ``rest_joints`` [m], or a :class:`SkeletonError` naming ``what``."""
    rest = np.asarray(rest_joints, dtype=np.float64)
    if rest.shape != (NUM_JOINTS, 3) or not np.isfinite(rest).all():
        raise SkeletonError(f"{what} must be a finite (22, 3) array of rest joints [m], got shape {rest.shape}")
    return rest


def rest_head_height(rest_joints: np.ndarray) -> float:
    """[m] head joint above the sole in the rest (T-)pose of (22,3) rest joints (body frame, y up)."""
    rest = rest_joints_array(rest_joints, "rest_joints")
    return head_to_toe_span(rest) + sole_clearance(rest)


def _arm_scale(rest: np.ndarray, arm_span: float) -> float:
    """Factor for both collar->wrist chains that makes the rest wrist-to-wrist distance ``arm_span``."""
    (cl, *_, wl), (cr, *_, wr) = ARM_CHAINS
    c = rest[cl] - rest[cr]
    d = (rest[wl] - rest[cl]) - (rest[wr] - rest[cr])
    # |c + a d| = arm_span, the positive root of a quadratic in a.
    qa, qb, qc = d @ d, 2 * c @ d, c @ c - arm_span ** 2
    disc = qb * qb - 4 * qa * qc
    return (-qb + math.sqrt(disc)) / (2 * qa) if disc >= 0 else -1.0


def scale_skeleton(template_rest: np.ndarray, head_height: float, arm_span: float | None = None,
                   template_head_height: float | None = None) -> np.ndarray:
    """The template skeleton scaled to a user.

    Args:
        template_rest: (22,3) [m] template rest joints, SMPL body frame (y up).
        head_height: [m] the user's *standing* head joint height above the floor
            (``Calibration.head_height``). The skeleton is scaled uniformly (about
            the body-frame origin) so its rest head height above the sole
            (:func:`rest_head_height`) is ``head_height / STANDING_HEAD_RATIO``.
        arm_span: [m] wrist-to-wrist distance in a T-pose, or None. When given, the
            collar->shoulder->elbow->wrist bones of both arms are scaled by one
            factor so the rest wrists are ``arm_span`` apart; the rest keeps the
            template's proportions.
        template_head_height: [m] the template body's standing head height measured the
            same way (``Predictor.training_head_height``); when given, the uniform scale is
            ``head_height / template_head_height`` and ``STANDING_HEAD_RATIO`` is not used.

    Returns:
        (22,3) [m] the user's rest joints.
    """
    rest = rest_joints_array(template_rest)
    if not (np.isfinite(head_height) and head_height > 0):
        raise SkeletonError(f"head_height must be a positive number of metres, got {head_height}")
    scaled = rest * uniform_scale(rest, head_height, template_head_height)
    if arm_span is None:
        return scaled
    if not (np.isfinite(arm_span) and arm_span > 0):
        raise SkeletonError(f"arm_span must be a positive number of metres or None, got {arm_span}")
    a = _arm_scale(scaled, arm_span)
    if not ARM_SCALE_RANGE[0] <= a <= ARM_SCALE_RANGE[1]:
        uniform = np.linalg.norm(scaled[LEFT_WRIST] - scaled[RIGHT_WRIST])
        raise SkeletonError(
            f"arm span {arm_span:.3f} m is implausible for a head height of {head_height:.3f} m (the scaled skeleton's "
            f"span is {uniform:.3f} m; arms would be scaled by {a:.2f}, allowed {ARM_SCALE_RANGE[0]}-{ARM_SCALE_RANGE[1]})")
    return scale_arms(scaled, a)


def uniform_scale(rest: np.ndarray, head_height: float, template_head_height: float | None) -> float:
    """The factor :func:`scale_skeleton` scales the (22,3) ``rest`` joints by for a standing ``head_height`` [m]
    (over ``template_head_height`` [m] when given, else over the rest head height times ``STANDING_HEAD_RATIO``)."""
    if template_head_height is None:
        return head_height / STANDING_HEAD_RATIO / rest_head_height(rest)
    if not (np.isfinite(template_head_height) and template_head_height > 0):
        raise SkeletonError(f"template_head_height must be a positive number of metres, got {template_head_height}")
    return head_height / template_head_height


def scale_arms(rest_joints: np.ndarray, factor: float) -> np.ndarray:
    """(22,3) rest joints with both collar->shoulder->elbow->wrist chains scaled by ``factor``."""
    rest = rest_joints_array(rest_joints, "rest_joints")
    out = rest.copy()
    for collar, *chain in ARM_CHAINS:
        for parent, joint in zip((collar, *chain[:-1]), chain):
            out[joint] = out[parent] + factor * (rest[joint] - rest[parent])
    return out
