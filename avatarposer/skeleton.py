"""SMPL-22 skeleton: joint names, kinematic tree, joint sets and rest joints.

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

import numpy as np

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
HEAD = 15
LEFT_WRIST, RIGHT_WRIST = 20, 21
TRACKED_JOINTS: tuple[int, ...] = (HEAD, LEFT_WRIST, RIGHT_WRIST)  # AvatarPoser's 3 inputs
TRACKED_JOINTS_WITH_PELVIS: tuple[int, ...] = (HEAD, LEFT_WRIST, RIGHT_WRIST, 0)  # 4 inputs
HAND_JOINTS: tuple[int, ...] = (20, 21)
UPPER_BODY_JOINTS: tuple[int, ...] = (3, 6, 9, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21)
LOWER_BODY_JOINTS: tuple[int, ...] = (0, 1, 2, 4, 5, 7, 8, 10, 11)
FOOT_JOINTS: tuple[int, ...] = (7, 8, 10, 11)  # ankles and toes ("foot" in SMPL)
# The joint each joint becomes under a left-right mirror (across the body's x = 0 plane).
MIRRORED_JOINTS: tuple[int, ...] = (0, 2, 1, 3, 5, 4, 6, 8, 7, 9, 11, 10, 12, 14, 13, 15, 17, 16, 19, 18, 21, 20)
LEFT_ARM: tuple[int, ...] = (16, 18, 20)  # shoulder, elbow, wrist
RIGHT_ARM: tuple[int, ...] = (17, 19, 21)

# [m] the sole of the foot below the lowest foot joint (SMPL's toe joint sits inside the foot), for the
# neutral skeleton; scaled with body size. Shared by the MuJoCo humanoid's feet and calibration's floor.
SOLE_BELOW_TOE = 0.03

# Body frame (y up, +z forward) -> world (z up): +90 deg about x.
BODY_TO_WORLD = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])

# Physical ranges every reader checks (motion, BVH, AMASS, body model, tracker log, calibration). A value
# beyond them is a unit or parse error, not a body, and would overflow forward kinematics into NaN.
MAX_REST_COORD = 10.0  # [m] |coordinate| of a rest joint, bone offset or model vertex; a body is ~2 m
MAX_POSITION = 1e3  # [m] |coordinate| of a world position (motion trans, trackers): no capture room is bigger
MAX_ROTVEC_NORM = 1e3  # [rad] axis-angle magnitude; SMPL poses are <= pi, unwrapped ones a few turns
FPS_RANGE = (1.0, 1000.0)  # [Hz] frame rates of motions
MAX_BVH_JOINTS = 1000  # joints in a BVH hierarchy; mocap skeletons have 20-150 (with fingers)


class SkeletonError(ValueError):
    """Rest joints of the wrong shape or outside the physical range; the message names the skeleton."""


def joint_index(name: str) -> int:
    """Index of an SMPL joint by name; raises ValueError listing valid names."""
    try:
        return JOINT_NAMES.index(name)
    except ValueError:
        raise ValueError(f"unknown SMPL joint name {name!r}; valid names: {', '.join(JOINT_NAMES)}") from None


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
        y = self.rest_joints[:, 1]
        return float(y[HEAD] - y[list(FOOT_JOINTS)].min() + 0.1)

    @classmethod
    def neutral(cls) -> "Skeleton":
        """The neutral mean-shape SMPL skeleton."""
        return cls(NEUTRAL_REST_JOINTS.copy(), "neutral")
