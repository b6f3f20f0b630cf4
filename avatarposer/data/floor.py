"""The floor rule: every imported motion stands on the floor (z = 0).

Rule (after PHC's "lowest point of the feet on the ground"): the feet's sole
points (:func:`sole_points`: under each ankle and under each toe joint, at the
sole of the rest pose, ``skeleton.sole_clearance`` below the toe joint) are
followed through the motion. A frame is a stance frame when its lowest sole
point moves horizontally slower than ``STANCE_SPEED``. The floor is the
``FLOOR_PERCENTILE``-th percentile of the lowest sole point's height over the
stance frames (over all frames when fewer than ``MIN_STANCE_FRAMES`` are
stance), and ``trans`` is shifted vertically so that the floor is at z = 0.
A low percentile rather than the minimum keeps one noisy frame from lifting
the whole clip. Importers apply it unless asked to keep the file's height
(``keep_height=True``, ``--keep-height``).
"""
from __future__ import annotations

import dataclasses
import functools

import numpy as np

from ..geometry.skeleton import foot_shape, sole_clearance
from .motion import Motion

STANCE_SPEED = 0.2  # [m/s] horizontal speed of the lowest sole point below which a frame is stance
FLOOR_PERCENTILE = 5.0  # [%] of the stance frames' lowest sole heights that is put at z = 0
MIN_STANCE_FRAMES = 5
# A foot is planted (flat on the floor, :func:`planted_mask`) where both its heel and its toe point move slower
# than PLANTED_SPEED and each lies within PLANTED_RISE of its own FLOOR_PERCENTILE-th percentile height.
PLANTED_SPEED = 0.15  # [m/s], 3-D
PLANTED_RISE = 0.02  # [m]
_ANKLES, _TOES = (7, 8), (10, 11)


def _foot_points(rest_joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The feet's 8 points of (22,3) ``rest_joints``, in the joints' frames, cached per rest pose: (8,3) [m]
    offsets from their joints (under the left and right ankle, under the left and right toe joint, then the
    ends of the left and right heel and toe), and (8,) [m] world drops (the end points lie ``radius`` below
    their geom's edge axis; 0 for the sole points). The joints are ``_FOOT_POINT_JOINTS``."""
    rest = np.ascontiguousarray(rest_joints, dtype=np.float64)
    return _cached_foot_points(rest.tobytes(), rest.shape)


_FOOT_POINT_JOINTS = (*_ANKLES, *_TOES, *_ANKLES, *_TOES)  # the joints :func:`_foot_points` hang from


@functools.lru_cache(maxsize=32)
def _cached_foot_points(rest_bytes: bytes, shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    rest_joints = np.frombuffer(rest_bytes).reshape(shape)
    sole = sole_clearance(rest_joints)  # checks the shape
    geom = foot_shape(rest_joints)
    offsets = []
    for ankle, toe in zip(_ANKLES, _TOES):  # under the ankles: the same height as under the toes (a flat rest foot)
        offsets.append([0.0, rest_joints[toe, 1] - sole - rest_joints[ankle, 1], 0.0])
    for toe in _TOES:
        offsets.append([0.0, -sole, 0.0])
    for ankle, toe in zip(_ANKLES, _TOES):  # the back-bottom edge of the heel geom
        r = geom["heel_radius"]
        below = rest_joints[toe, 1] - sole - rest_joints[ankle, 1]
        offsets.append([rest_joints[toe, 0] - rest_joints[ankle, 0], below + r, r - geom["heel"]])
    for toe in _TOES:  # the front-bottom edge of the toe geom
        r = geom["toe_radius"]
        offsets.append([0.0, r - sole, geom["toe_length"] - r])
    drops = [0.0] * 4 + [geom["heel_radius"]] * 2 + [geom["toe_radius"]] * 2
    offsets, drops = np.array(offsets), np.array(drops)
    offsets.flags.writeable = drops.flags.writeable = False  # shared by every caller of the cache
    return offsets, drops


def _world_points(positions: np.ndarray, rotations: np.ndarray, rest_joints: np.ndarray, which: slice) -> np.ndarray:
    """(T,4,3) [m] world points ``which`` of :func:`_foot_points` (one matmul over the 4 points)."""
    offsets, drops = _foot_points(rest_joints)
    joints = list(_FOOT_POINT_JOINTS[which])
    points = positions[:, joints] + (rotations[:, joints] @ offsets[which, :, None])[..., 0]
    if which.start:  # the end points: below their edge axis
        points[..., 2] -= drops[which]
    return points


def sole_points(positions: np.ndarray, rotations: np.ndarray, rest_joints: np.ndarray) -> np.ndarray:
    """(T,4,3) [m] world sole points: under the left and right ankle, then under the left and right toe joint.

    Args:
        positions: (T,22,3) [m] world joint positions; rotations: (T,22,3,3) global joint rotations.
        rest_joints: (22,3) [m] rest joints (body frame, y up); the sole is ``sole_clearance`` below the
            rest toe joints, and the same height under the ankles (a flat foot in the rest pose).
    """
    return _world_points(positions, rotations, rest_joints, slice(0, 4))


def foot_end_points(positions: np.ndarray, rotations: np.ndarray, rest_joints: np.ndarray) -> np.ndarray:
    """(T,4,3) [m] world ends of the soles: the lowest points of the rounded back-bottom edge of the left and
    right heel, then of the front-bottom edge of the left and right toe, of the humanoid's foot geoms
    (``skeleton.foot_shape``). A foot pitched toe-down reaches lower at its toe tip than under its toe
    joint (:func:`sole_points`), one pitched heel-down lower at the back of its heel; level, they lie on
    the sole.

    Args: as :func:`sole_points`.
    """
    return _world_points(positions, rotations, rest_joints, slice(4, 8))


def floor_height(motion: Motion) -> float:
    """[m] the height of the floor the motion stands on, by the rule in the module docstring."""
    pos, rot = motion.forward_kinematics()
    points = sole_points(pos, rot, motion.rest_joints)  # (T,4,3)
    lowest = points[..., 2].argmin(1)
    height = points[np.arange(len(points)), lowest, 2]
    if motion.num_frames < 2:
        return float(height[0])
    velocity = np.gradient(points[..., :2], 1.0 / motion.fps, axis=0)  # (T,4,2)
    speed = np.linalg.norm(velocity[np.arange(len(points)), lowest], axis=-1)
    stance = speed < STANCE_SPEED
    chosen = height[stance] if stance.sum() >= MIN_STANCE_FRAMES else height
    return float(np.percentile(chosen, FLOOR_PERCENTILE))


def place_on_floor(motion: Motion) -> Motion:
    """The motion shifted vertically so that its floor (:func:`floor_height`) is at z = 0."""
    trans = motion.trans.copy()
    trans[:, 2] -= floor_height(motion)
    return dataclasses.replace(motion, trans=trans)


def planted_mask(heel: np.ndarray, toe: np.ndarray, fps: float) -> np.ndarray:
    """(T,) bool: the frames where a foot is planted, from (T,3) [m] world points at its back and front (z up).

    Planted: both points move slower than ``PLANTED_SPEED`` and each is within ``PLANTED_RISE`` of its own
    ``FLOOR_PERCENTILE``-th percentile height over the clip. Each point is compared with its own low
    height, so a foot whose sole is tilted (heel under the floor, toe above it) still reads as planted:
    the importer levels the foot from these frames (the rig's ankle and toe joints), and
    :func:`planted_heel_toe_difference` measures the tilt that is left (the sole points).
    """
    heel, toe = np.asarray(heel, dtype=np.float64), np.asarray(toe, dtype=np.float64)
    if len(heel) < 2:
        return np.zeros(len(heel), bool)
    mask = np.ones(len(heel), bool)
    for p in (heel, toe):
        speed = np.linalg.norm(np.gradient(p, 1.0 / fps, axis=0), axis=-1)
        low = p[:, 2] <= np.percentile(p[:, 2], FLOOR_PERCENTILE) + PLANTED_RISE
        mask &= low & (speed < PLANTED_SPEED)
    return mask


def planted_heel_toe_difference(motion: Motion) -> np.ndarray:
    """(2,) [m] per foot (left, right): the median over its planted frames (:func:`planted_mask` of the sole
    points under the ankle and the toe joint) of the toe's sole height minus the heel's; NaN for a foot
    that is never planted. 0 is a foot that lies flat; > 0 is heel down, toe up."""
    pos, rot = motion.forward_kinematics()
    points = sole_points(pos, rot, motion.rest_joints)  # (T,4,3): left/right heel, left/right toe
    out = np.full(2, np.nan)
    for side in range(2):
        heel, toe = points[:, side], points[:, 2 + side]
        planted = planted_mask(heel, toe, motion.fps)
        if planted.any():
            out[side] = float(np.median(toe[planted, 2] - heel[planted, 2]))
    return out


def level_planted_feet(motion: Motion) -> Motion:
    """The motion with each ankle re-framed by the constant turn that levels its planted sole; every joint
    position is kept.

    For readers whose foot frame is fixed by the format rather than by the rig's foot (the retargeter levels
    the source's feet itself). Per foot, ``R`` is the smallest turn taking the world's up, averaged over the
    planted frames (:func:`planted_mask` of the sole points) in the ankle's frame, onto the rest's up; the
    ankle's global rotation becomes ``Q R^T`` (so ``R`` is undone in the toe's local rotation and the toe's
    rest offset turns with it). A foot that is never planted is kept. Returns a new :class:`Motion`.
    """
    from scipy.spatial.transform import Rotation

    pos, rot = motion.forward_kinematics()
    points = sole_points(pos, rot, motion.rest_joints)
    local = motion.local_rotmats()
    rest = motion.rest_joints.copy()
    for side, (ankle, toe) in enumerate(zip(_ANKLES, _TOES)):
        planted = planted_mask(points[:, side], points[:, 2 + side], motion.fps)
        if planted.sum() < MIN_STANCE_FRAMES:
            continue
        up = (np.swapaxes(rot[planted, ankle], -1, -2) @ np.array([0.0, 0.0, 1.0])).mean(0)
        turn = Rotation.align_vectors([[0.0, 1.0, 0.0]], [up / np.linalg.norm(up)])[0].as_matrix()
        local[:, ankle] = local[:, ankle] @ turn.T
        local[:, toe] = turn @ local[:, toe]
        rest[toe] = rest[ankle] + turn @ (rest[toe] - rest[ankle])
    poses = Rotation.from_matrix(local.reshape(-1, 3, 3)).as_rotvec().reshape(motion.poses.shape)
    return dataclasses.replace(motion, poses=poses, rest_joints=rest)
