"""Two-bone inverse kinematics: the predicted wrists onto the tracked controllers, and the legs'
floor contact (:data:`LEGS`, used by ``contact``).

Only the shoulders and elbows (SMPL joints 16-19) change, and the collars (13, 14) where a
controller is beyond the straight arm's reach; every other joint, the root and ``trans`` are
kept. Two methods:

* ``'fast'`` (default): analytic two-bone IK per arm, batched over frames. The
  elbow stays in the plane through the shoulder, the target and the network's
  elbow (the network's swivel angle is kept), and each bone turns by the
  smallest rotation that aligns it, so the upper-arm and forearm twists are the
  network's. A target beyond the straight arm's reach first turns the collar toward it, by
  at most ``MAX_BASE_SWING``. Exact (to float precision) wherever the target is then within
  reach; otherwise the arm points straight at it.
* ``'adam'``: the official AvatarPoser refinement (``ik_module`` in
  ``models/network.py``): 5 Adam steps, learning rate 0.1, on the
  axis-angle of the shoulders and elbows, minimising the mean wrist distance.
"""
from __future__ import annotations

import functools
import math

import numpy as np
import torch

from ..errors import AvatarPoserError
from .fk import forward_kinematics, tree_fk
from .rotations import axis_angle_to_matrix, axis_angle_to_matrix_np, cross_np, matrix_to_axis_angle
from .skeleton import NUM_JOINTS, PARENTS

IK_METHODS = ("none", "fast", "adam")  # no refinement, analytic two-bone (default), the paper's 5 Adam steps
STREAMING_IK_METHODS = ("none", "fast")  # per frame in real time: the iterative 'adam' is offline only

SHOULDERS, ELBOWS, WRISTS, COLLARS = (16, 17), (18, 19), (20, 21), (13, 14)  # (left, right)
SPINE = (3, 6, 9)  # pelvis -> spine3, the collars' common ancestors
ARM_JOINTS: tuple[int, ...] = SHOULDERS + ELBOWS  # the joints IK may change
ADAM_STEPS, ADAM_LR = 5, 0.1  # the official ik_module's n_iter and learning_rate
_EPS = 1e-6
# The most a collar turns to bring a controller beyond the straight arm's reach within it [rad]: the
# clavicle's range of elevation and protraction is about 30-40 deg (Kapandji, The Physiology of the Joints).
MAX_BASE_SWING = np.radians(30.0)
_FALLBACK_POLES = (np.array([0.0, 0.0, -1.0]), np.array([1.0, 0.0, 0.0]))  # world down, then +x


def refine_arms(local_rotmats: torch.Tensor, trans: torch.Tensor, rest_joints: torch.Tensor,
                hand_targets: torch.Tensor, method: str = "fast") -> torch.Tensor:
    """Shoulder and elbow rotations that put the FK wrists at the hand targets.

    Args:
        local_rotmats: (T,22,3,3) local rotations; joint 0 is the global orientation.
        trans: (T,3) [m] AMASS translation.
        rest_joints: (22,3) [m] rest joints in the body frame.
        hand_targets: (T,2,3) [m] world targets for the left (20) and right (21) wrists.
        method: ``'fast'``, ``'adam'`` or ``'none'`` (returns the input unchanged).

    Returns:
        (T,22,3,3) local rotations, equal to the input except joints 16-19.
    """
    if method == "none":
        return local_rotmats
    if method == "fast":  # numpy on the CPU; the result goes back to the input's device
        arrays = (np.asarray(x.detach().cpu() if isinstance(x, torch.Tensor) else x, dtype=np.float64)
                  for x in (local_rotmats, trans, rest_joints, hand_targets))
        return torch.as_tensor(two_bone_ik(*arrays), dtype=local_rotmats.dtype).to(local_rotmats.device)
    if method == "adam":
        dtype, device = local_rotmats.dtype, local_rotmats.device
        rest, trans, hand_targets = (torch.as_tensor(x, dtype=dtype).to(device)  # float64 numpy: cast on the CPU
                                     for x in (rest_joints, trans, hand_targets))
        return _adam(local_rotmats.clone(), trans, rest, hand_targets)
    raise AvatarPoserError(f"unknown IK method {method!r}; choose one of {', '.join(IK_METHODS)}")


def _norm(v: np.ndarray) -> np.ndarray:
    return np.sqrt((v * v).sum(-1, keepdims=True))


# 3x3 matrices flattened row-major: the identity, and the skew matrix [v]x = v[_SKEW_INDEX] * _SKEW_SIGN.
_EYE_FLAT = np.eye(3).ravel()
_SKEW_INDEX = np.array([0, 2, 1, 2, 0, 0, 1, 0, 0])
_SKEW_SIGN = np.array([0.0, -1.0, 1.0, 1.0, 0.0, -1.0, -1.0, 1.0, 0.0])


def rotation_between(v1: np.ndarray, v2: np.ndarray) -> np.ndarray:
    """(...,3) x2 -> (...,3,3) smallest rotation taking the direction of ``v1`` to that of ``v2``.

    Rodrigues' formula ``R = c I + [v]x + v v^T / (1 + c)`` with ``v = a x b``,
    ``c = a . b`` for the unit vectors; undefined for opposite directions.
    """
    a = v1 / np.maximum(_norm(v1), _EPS)
    b = v2 / np.maximum(_norm(v2), _EPS)
    v = cross_np(a, b)
    c = (a * b).sum(-1, keepdims=True)
    outer = (v[..., :, None] * v[..., None, :]).reshape(*c.shape[:-1], 9)
    flat = c * _EYE_FLAT + v[..., _SKEW_INDEX] * _SKEW_SIGN + outer / np.maximum(1 + c, _EPS)
    return flat.reshape(*v.shape, 3)


def _perpendicular(v: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Component of (...,3) ``v`` orthogonal to unit (...,3) ``u``."""
    return v - (v * u).sum(-1, keepdims=True) * u


def _pair(joints: tuple[int, int]) -> slice:
    """The (left, right) joint pair as a slice (basic indexing is cheaper than a fancy index)."""
    if joints[1] != joints[0] + 1:
        raise AssertionError(f"joints {joints} are not consecutive")
    return slice(joints[0], joints[1] + 1)


class Limb:
    """A left/right pair of two-bone chains: the joints that turn (``upper``, ``middle``), the chain's
    end (``end``), and the sub-tree from the pelvis that FK needs to place them.

    ``upper``, ``middle`` and ``end`` are (left, right) SMPL joints with consecutive indices;
    ``base`` are the upper joints' parents (the collars for the arms, the pelvis for both legs);
    ``tips``: joints below the ends that :func:`limb_fk` also places (the toes, for the soles);
    ``bend_axis``: the direction, in the upper joint's frame, toward which a straight limb bends
    (the knees: forward); None falls back to world down, then +x.
    ``reach_from_base``: a target beyond the straight limb's reach turns the base joints too (the
    collars, by at most :data:`MAX_BASE_SWING`), as a shoulder shrugs toward a far controller.
    """

    def __init__(self, name: str, upper: tuple[int, int], middle: tuple[int, int], end: tuple[int, int],
                 tips: tuple[int, ...] = (), bend_axis: tuple[float, float, float] | None = None,
                 reach_from_base: bool = False):
        self.reach_from_base = reach_from_base
        self.bend_axis = None if bend_axis is None else np.asarray(bend_axis, dtype=np.float64)
        self.name = name
        self.upper, self.middle, self.end, self.tips = upper, middle, end, tuple(tips)
        self.base = (PARENTS[upper[0]], PARENTS[upper[1]])
        chain = [0]
        for j in (*upper, *middle, *end, *tips):  # every ancestor, parents first
            path = []
            while j not in chain and j not in path:
                path.append(j)
                j = PARENTS[j]
            chain += path[::-1]
        self.tree = tuple(chain)
        self.tree_parents = tuple(-1 if j == 0 else self.tree.index(PARENTS[j]) for j in self.tree)
        at = self.tree.index
        self.t_base = [at(j) for j in self.base]  # positions within ``tree``
        self.t_upper, self.t_middle, self.t_end = ([at(j) for j in pair] for pair in (upper, middle, end))
        self.upper_slice, self.middle_slice, self.end_slice = _pair(upper), _pair(middle), _pair(end)
        self.joints: tuple[int, ...] = (*upper, *middle)  # the joints IK changes
        # One frame's FK (:func:`_frame_fk`) goes level by level, the joints of a depth in one matmul:
        # ``order`` is the tree by depth, then joint index; ``levels`` are (slice of a depth in ``order``,
        # its parents: one position, or the previous depth's slice).
        depth = {0: 0}
        for j in self.tree[1:]:
            depth[j] = depth[PARENTS[j]] + 1
        self.order = tuple(sorted(self.tree, key=lambda j: (depth[j], j)))
        self.order_index = np.array(self.order, dtype=np.intp)
        self.levels: list[tuple[slice, int | slice]] = []
        start = 1
        while start < len(self.order):
            stop = start + sum(1 for j in self.order if depth[j] == depth[self.order[start]])
            parents = [self.order.index(PARENTS[j]) for j in self.order[start:stop]]
            previous = self.levels[-1][0] if self.levels else slice(0, 1)
            if len(set(parents)) == 1:
                self.levels.append((slice(start, stop), parents[0]))
            elif parents == list(range(previous.start, previous.stop)):
                self.levels.append((slice(start, stop), previous))
            else:
                raise AssertionError(f"limb {name}: the joints {self.order[start:stop]} are not one level")
            start = stop
        self.from_tree = np.array([self.tree.index(j) for j in self.order], dtype=np.intp)  # ``limb_fk`` -> order
        pos = self.order.index
        self.o_base = pos(self.base[0]) if self.base[0] == self.base[1] else _pair((pos(self.base[0]), pos(self.base[1])))
        self.o_upper, self.o_middle, self.o_end = (_pair((pos(a), pos(b))) for a, b in (upper, middle, end))
        self.base_level = next(i for i, (level, _) in enumerate(self.levels) if level.start <= pos(self.base[0]) < level.stop
                               ) if self.base[0] else 0  # the first level :func:`_reach_with_base` changes
        self.o_base_parent = None if self.base[0] == 0 else pos(PARENTS[self.base[0]])  # the collars' parent
        if self.o_base_parent is not None and PARENTS[self.base[0]] != PARENTS[self.base[1]]:
            raise AssertionError(f"limb {name}: the base joints have different parents")


ARMS = Limb("arms", SHOULDERS, ELBOWS, WRISTS, reach_from_base=True)
LEGS = Limb("legs", (1, 2), (4, 5), (7, 8), tips=(10, 11), bend_axis=(0.0, 0.0, 1.0))  # knees bend forward (+z)


class _LimbSkeleton:
    """Per-skeleton constants of one :class:`Limb`'s IK, computed once per rest pose (see :func:`_limb_skeleton`)."""

    def __init__(self, rest: np.ndarray, limb: Limb):
        offsets = rest - rest[[0, *PARENTS[1:]]]  # (22,3) joint minus parent, body frame
        self.tree_offsets = offsets[list(limb.tree)]  # for tree_fk, root = rest pelvis
        self.tree_offsets[0] = rest[0]
        self.upper = _norm(offsets[limb.middle_slice])  # (2,1) upper bone [m]: shoulder -> elbow, hip -> knee
        self.fore = _norm(offsets[limb.end_slice])  # (2,1) lower bone [m]: elbow -> wrist, knee -> ankle
        self.min_reach = np.abs(self.upper - self.fore) + _EPS
        self.max_reach = self.upper + self.fore - _EPS
        self.law = self.upper ** 2 - self.fore ** 2  # law of cosines: cos = (law + reach^2) / (2 upper reach)
        self.twice_upper = 2 * self.upper
        self.poles = [np.broadcast_to(p, (2, 3)) for p in _FALLBACK_POLES]
        # One frame (:func:`_frame_fk`): each joint's rest offset as a 4x4 transform, rotations filled per frame.
        self.homogeneous = np.zeros((len(limb.order), 4, 4))
        self.homogeneous[:, :3, 3] = offsets[list(limb.order)]
        self.homogeneous[0, :3, 3] = rest[0]
        self.homogeneous[:, 3, 3] = 1.0
        self.homogeneous.flags.writeable = False
        self.scalars = [tuple(float(x[side, 0]) for x in (self.upper, self.min_reach, self.max_reach, self.law,
                                                           self.twice_upper)) for side in range(2)]


@functools.lru_cache(maxsize=32)
def _cached_skeleton(rest_bytes: bytes, limb_name: str) -> _LimbSkeleton:
    return _LimbSkeleton(np.frombuffer(rest_bytes).reshape(NUM_JOINTS, 3), _LIMBS[limb_name])


_LIMBS = {limb.name: limb for limb in (ARMS, LEGS)}


def _limb_skeleton(rest: np.ndarray, limb: Limb) -> _LimbSkeleton:
    """The :class:`_LimbSkeleton` of (22,3) ``rest``, cached by value (a stream reuses one skeleton)."""
    return _cached_skeleton(np.ascontiguousarray(rest, dtype=np.float64).tobytes(), limb.name)


def limb_fk(local: np.ndarray, trans: np.ndarray, rest: np.ndarray, limb: Limb = ARMS
            ) -> tuple[np.ndarray, np.ndarray]:
    """FK (``fk.tree_fk``) of a limb's sub-tree only: global rotations (T,N,3,3) and world positions
    (T,N,3) [m] of the joints ``limb.tree``, in that order, from (T,22,3,3) ``local`` and (T,3) ``trans``."""
    sk = _limb_skeleton(rest, limb)
    offsets = np.broadcast_to(sk.tree_offsets, (len(local), *sk.tree_offsets.shape)).copy()
    offsets[:, 0] += trans
    return tree_fk(local[:, list(limb.tree)], offsets, limb.tree_parents)


def limb_chain(local: np.ndarray, trans: np.ndarray, rest: np.ndarray, limb: Limb = ARMS):
    """FK of a limb's chains only, (left, right): global rotations of the base, upper and middle
    joints (T,2,3,3), positions of the upper, middle and end joints (T,2,3)."""
    return _chain(*limb_fk(local, trans, rest, limb), limb)


def _chain(rot: np.ndarray, pos: np.ndarray, limb: Limb):
    """:func:`limb_chain` from the limb's FK (``limb_fk``'s rotations and positions)."""
    return (rot[:, limb.t_base], rot[:, limb.t_upper], rot[:, limb.t_middle],
            pos[:, limb.t_upper], pos[:, limb.t_middle], pos[:, limb.t_end])


def two_bone_ik(local: np.ndarray, trans: np.ndarray, rest: np.ndarray, targets: np.ndarray,
                poles: np.ndarray | None = None, limb: Limb = ARMS, keep_end_rotation: bool = False,
                fk: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """numpy core of ``refine_arms(..., method='fast')``, and of the legs' floor contact.

    A single frame (T = 1, streaming) takes its own path (``_frame_ik``: 3x3 matrices, the vector
    algebra on Python floats), equal to the batch's row to float rounding (~1e-15); per-skeleton
    constants are cached either way.

    Args:
        local: (T,22,3,3) local rotations; trans: (T,3) [m]; rest: (22,3) [m].
        targets: (T,2,3) [m] world targets of the limb's ends (left, right): wrists for ``ARMS``,
            ankles for ``LEGS``.
        poles: (T,2,3) world directions toward which the middle joints (elbows, knees) bend; None
            keeps the bend plane of ``local`` (the network's swivel angle).
        limb: :data:`ARMS` (joints 16-19 change) or :data:`LEGS` (hips and knees 1, 2, 4, 5).
        keep_end_rotation: also turn the end joints (wrists, ankles) so their global rotation is
            that of ``local`` (a planted foot keeps its orientation).
        fk: ``limb_fk(local, trans, rest, limb)`` where the caller has it already (not computed again).

    Returns (T,22,3,3) local rotations with the limb's joints replaced.
    """
    sk = _limb_skeleton(rest, limb)
    if local.shape[0] == 1 and local.ndim == 4 and np.shape(targets) == (1, 2, 3):  # a stream's frame
        frame = None if fk is None else _fk_as_frame(fk, limb)
        out = _frame_ik(local[0], trans[0], targets[0], None if poles is None else poles[0], limb, sk,
                        keep_end_rotation, frame)
        return out[None]
    if limb.reach_from_base:
        local, fk = _reach_with_base(local, trans, rest, targets, limb, sk, fk)
    r_base, r_upper, r_middle, s, middle, end = _chain(*(limb_fk(local, trans, rest, limb) if fk is None else fk), limb)
    upper_bone, lower_bone = middle - s, end - middle
    to_target = targets - s
    dist = _norm(to_target)
    u = to_target / np.maximum(dist, _EPS)
    reach = np.minimum(np.maximum(dist, sk.min_reach), sk.max_reach)
    # Swivel plane: through the network's elbow (knee); for a straight limb along u, fall back to down, then +x.
    n = _perpendicular(upper_bone if poles is None else poles, u)
    length = _norm(n)
    fallbacks = sk.poles if limb.bend_axis is None else [r_upper @ limb.bend_axis, *sk.poles]
    for pole in fallbacks:
        straight = length <= 1e-4
        if not straight.any():  # the usual case: no limb is straight along u
            break
        n = np.where(straight, _perpendicular(pole, u), n)
        length = _norm(n)
    n = n / length
    cos_a = (sk.law + reach * reach) / (sk.twice_upper * reach)
    sin_a = np.sqrt(np.maximum(1 - cos_a * cos_a, 0))
    new_upper_bone = sk.upper * (cos_a * u + sin_a * n)
    swing_upper = rotation_between(upper_bone, new_upper_bone)
    swing_lower = rotation_between((swing_upper @ lower_bone[..., None])[..., 0], reach * u - new_upper_bone)
    new_upper = swing_upper @ r_upper
    out = local.copy()
    out[:, limb.upper_slice] = np.swapaxes(r_base, -1, -2) @ new_upper
    out[:, limb.middle_slice] = np.swapaxes(new_upper, -1, -2) @ swing_lower @ new_upper @ local[:, limb.middle_slice]
    if keep_end_rotation:  # new global middle = swing_lower @ swing_upper @ old global middle
        new_middle = swing_lower @ swing_upper @ r_middle
        out[:, limb.end_slice] = np.swapaxes(new_middle, -1, -2) @ r_middle @ local[:, limb.end_slice]
    return out


def _reach_with_base(local: np.ndarray, trans: np.ndarray, rest: np.ndarray, targets: np.ndarray, limb: Limb,
                     sk: "_LimbSkeleton", fk: tuple[np.ndarray, np.ndarray] | None = None
                     ) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray] | None]:
    """Turn the limb's base joints (the collars) just enough to bring a target beyond the straight
    limb's reach back within it, by at most :data:`MAX_BASE_SWING`: (T,22,3,3) local rotations, and the
    limb's FK (``limb_fk``) of them when they are the input's (no target out of reach), else None.
    ``fk``: the input's FK, where the caller has it."""
    rot, pos = limb_fk(local, trans, rest, limb) if fk is None else fk
    base, upper = pos[:, limb.t_base], pos[:, limb.t_upper]  # (T,2,3) collar and shoulder joints
    to_upper, to_target = upper - base, targets - base
    excess = _norm(targets - upper) - sk.max_reach  # (T,2,1) [m] beyond the straight limb
    if not (excess > 0).any():
        return local, (rot, pos)
    bone, far = _norm(to_upper), _norm(to_target)
    # Turning the base by theta toward the target leaves the target at distance D(theta), with
    # D^2 = far^2 + bone^2 - 2 bone far cos(phi - theta): solve D = reach for the smallest theta.
    cos_phi = (to_upper * to_target).sum(-1, keepdims=True) / np.maximum(bone * far, _EPS)
    phi = np.arccos(np.clip(cos_phi, -1.0, 1.0))
    wanted = (far ** 2 + bone ** 2 - sk.max_reach ** 2) / np.maximum(2 * bone * far, _EPS)
    theta = phi - np.arccos(np.clip(wanted, -1.0, 1.0))
    theta = np.where(excess > 0, np.clip(theta, 0.0, np.minimum(phi, MAX_BASE_SWING)), 0.0)[..., 0]  # (T,2)
    axis = cross_np(to_upper, to_target)
    axis = axis / np.maximum(_norm(axis), _EPS)
    swing = axis_angle_to_matrix_np(axis * theta[..., None])
    parent = rot[:, [limb.tree.index(PARENTS[j]) for j in limb.base]]  # (T,2,3,3) the bases' parents
    out = local.copy()
    turned = np.swapaxes(parent, -1, -2) @ swing @ rot[:, limb.t_base]
    out[:, list(limb.base)] = np.where((theta > 0)[..., None, None], turned, local[:, list(limb.base)])
    return out, None


# ------------------------------------------------------------------------------------- one frame ---
# A stream's frame (T = 1): the same solution as the batch above, with (3,3) matrices, batched only over the
# left and right limb, and the vector algebra on Python floats (a numpy call on a (2,3) array costs more than
# its arithmetic). Equal to the batch to float rounding (~1e-15).

def _frame_fk(local: np.ndarray, trans: np.ndarray, limb: Limb, sk: "_LimbSkeleton", above: np.ndarray | None = None,
              first: int = 0) -> np.ndarray:
    """(N,4,4) global transforms (rotation, world position [m]) of the joints ``limb.order`` from one
    frame's (22,3,3) ``local`` and (3,) ``trans``: one matmul per depth of the limb's tree.
    ``above``: these transforms of a pose that differs only from level ``first`` (of ``limb.levels``) on."""
    h = sk.homogeneous.copy()
    h[:, :3, :3] = local[limb.order_index]
    if above is None:
        h[0, :3, 3] += trans
        g = np.empty_like(h)
        g[0] = h[0]
    else:
        g = above.copy()
    for level, parent in limb.levels[first:]:
        np.matmul(g[parent], h[level], out=g[level])
    return g


def _fk_as_frame(fk: tuple[np.ndarray, np.ndarray], limb: Limb) -> np.ndarray:
    """``limb_fk``'s (1,N,3,3) rotations and (1,N,3) positions as :func:`_frame_fk`'s (N,4,4) transforms."""
    rot, pos = fk
    g = np.zeros((len(limb.order), 4, 4))
    g[:, :3, :3], g[:, :3, 3], g[:, 3, 3] = rot[0, limb.from_tree], pos[0, limb.from_tree], 1.0
    return g


def _rotation_between3(x: list[float], y: list[float]) -> list[float]:
    """:func:`rotation_between` of two 3-vectors (Python floats), as the 9 entries of the matrix, row-major."""
    x0, x1, x2 = x
    y0, y1, y2 = y
    nx = max(math.sqrt(x0 * x0 + x1 * x1 + x2 * x2), _EPS)
    ny = max(math.sqrt(y0 * y0 + y1 * y1 + y2 * y2), _EPS)
    a0, a1, a2 = x0 / nx, x1 / nx, x2 / nx
    b0, b1, b2 = y0 / ny, y1 / ny, y2 / ny
    v0, v1, v2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
    c = a0 * b0 + a1 * b1 + a2 * b2
    k = max(1 + c, _EPS)
    return [c + v0 * v0 / k, -v2 + v0 * v1 / k, v1 + v0 * v2 / k,
            v2 + v1 * v0 / k, c + v1 * v1 / k, -v0 + v1 * v2 / k,
            -v1 + v2 * v0 / k, v0 + v2 * v1 / k, c + v2 * v2 / k]


def _frame_ik(local: np.ndarray, trans: np.ndarray, targets: np.ndarray | list, poles: np.ndarray | None, limb: Limb,
              sk: "_LimbSkeleton", keep_end_rotation: bool, g: np.ndarray | None = None) -> np.ndarray:
    """:func:`two_bone_ik` of one frame: (22,3,3) ``local``, (3,) ``trans``, (2,3) ``targets`` (and ``poles``);
    ``g``: :func:`_frame_fk` of the input where the caller has it. Returns the (22,3,3) local rotations."""
    if g is None:
        g = _frame_fk(local, trans, limb, sk)
    targets_list = targets if isinstance(targets, list) else targets.tolist()
    if limb.reach_from_base:
        local, g = _frame_reach_with_base(local, trans, g, targets_list, limb, sk)
    rot, pos = g[:, :3, :3], g[:, :3, 3]
    r_upper = rot[limb.o_upper]
    uppers, middles, ends = pos[limb.o_upper].tolist(), pos[limb.o_middle].tolist(), pos[limb.o_end].tolist()
    bends = None if limb.bend_axis is None else (r_upper @ limb.bend_axis).tolist()
    pole_list = None if poles is None else np.asarray(poles, dtype=np.float64).tolist()
    swings_upper, swings_lower = [], []
    for side in range(2):
        upper, min_reach, max_reach, law, twice_upper = sk.scalars[side]
        (s0, s1, s2), (m0, m1, m2), (e0, e1, e2), (t0, t1, t2) = uppers[side], middles[side], ends[side], targets_list[side]
        ub0, ub1, ub2 = m0 - s0, m1 - s1, m2 - s2
        lb0, lb1, lb2 = e0 - m0, e1 - m1, e2 - m2
        d0, d1, d2 = t0 - s0, t1 - s1, t2 - s2
        dist = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        scale = max(dist, _EPS)
        u0, u1, u2 = d0 / scale, d1 / scale, d2 / scale
        reach = min(max(dist, min_reach), max_reach)
        # Swivel plane: through the network's middle joint (or the pole); a straight limb falls back.
        candidates = [(ub0, ub1, ub2) if pole_list is None else pole_list[side]]
        candidates += ([] if bends is None else [bends[side]]) + [tuple(p) for p in _FALLBACK_POLE_LISTS]
        for p0, p1, p2 in candidates:
            along = p0 * u0 + p1 * u1 + p2 * u2
            n0, n1, n2 = p0 - along * u0, p1 - along * u1, p2 - along * u2
            length = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
            if length > 1e-4:
                break
        n0, n1, n2 = n0 / length, n1 / length, n2 / length
        cos_a = (law + reach * reach) / (twice_upper * reach)
        sin_a = math.sqrt(max(1 - cos_a * cos_a, 0))
        nu0, nu1, nu2 = upper * (cos_a * u0 + sin_a * n0), upper * (cos_a * u1 + sin_a * n1), upper * (cos_a * u2 + sin_a * n2)
        swing = _rotation_between3([ub0, ub1, ub2], [nu0, nu1, nu2])
        w00, w01, w02, w10, w11, w12, w20, w21, w22 = swing
        turned = [w00 * lb0 + w01 * lb1 + w02 * lb2, w10 * lb0 + w11 * lb1 + w12 * lb2, w20 * lb0 + w21 * lb1 + w22 * lb2]
        swings_upper += swing
        swings_lower += _rotation_between3(turned, [reach * u0 - nu0, reach * u1 - nu1, reach * u2 - nu2])
    swing_upper, swing_lower = np.array(swings_upper).reshape(2, 3, 3), np.array(swings_lower).reshape(2, 3, 3)
    new_upper = swing_upper @ r_upper
    out = local.copy()
    out[limb.upper_slice] = rot[limb.o_base].swapaxes(-1, -2) @ new_upper
    out[limb.middle_slice] = new_upper.swapaxes(-1, -2) @ swing_lower @ new_upper @ local[limb.middle_slice]
    if keep_end_rotation:  # new global middle = swing_lower @ swing_upper @ old global middle
        r_middle = rot[limb.o_middle]
        new_middle = swing_lower @ swing_upper @ r_middle
        out[limb.end_slice] = new_middle.swapaxes(-1, -2) @ r_middle @ local[limb.end_slice]
    return out


_FALLBACK_POLE_LISTS = tuple(tuple(p.tolist()) for p in _FALLBACK_POLES)


def _frame_reach_with_base(local: np.ndarray, trans: np.ndarray, g: np.ndarray, targets: list, limb: Limb,
                           sk: "_LimbSkeleton") -> tuple[np.ndarray, np.ndarray]:
    """:func:`_reach_with_base` of one frame: (22,3,3) local rotations and their :func:`_frame_fk` ``g``
    (the input's where no target is beyond reach)."""
    pos = g[:, :3, 3]
    uppers = pos[limb.o_upper].tolist()
    far_sides = []
    for side in range(2):
        (s0, s1, s2), (t0, t1, t2) = uppers[side], targets[side]
        max_reach = sk.scalars[side][2]
        d0, d1, d2 = t0 - s0, t1 - s1, t2 - s2
        if math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) - max_reach > 0:
            far_sides.append(side)
    if not far_sides:
        return local, g
    bases = pos[limb.o_base].tolist()
    out, turned_any = None, False
    for side in far_sides:
        (b0, b1, b2), (s0, s1, s2), (t0, t1, t2) = bases[side], uppers[side], targets[side]
        max_reach = sk.scalars[side][2]
        a0, a1, a2 = s0 - b0, s1 - b1, s2 - b2  # base -> upper joint
        c0, c1, c2 = t0 - b0, t1 - b1, t2 - b2  # base -> target
        bone, far = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2), math.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
        # Turning the base by theta toward the target leaves the target at distance D(theta), with
        # D^2 = far^2 + bone^2 - 2 bone far cos(phi - theta): solve D = reach for the smallest theta.
        cos_phi = (a0 * c0 + a1 * c1 + a2 * c2) / max(bone * far, _EPS)
        phi = math.acos(min(max(cos_phi, -1.0), 1.0))
        wanted = (far * far + bone * bone - max_reach * max_reach) / max(2 * bone * far, _EPS)
        theta = min(max(phi - math.acos(min(max(wanted, -1.0), 1.0)), 0.0), min(phi, MAX_BASE_SWING))
        if not theta > 0:
            continue
        x0, x1, x2 = a1 * c2 - a2 * c1, a2 * c0 - a0 * c2, a0 * c1 - a1 * c0
        norm = max(math.sqrt(x0 * x0 + x1 * x1 + x2 * x2), _EPS)
        x0, x1, x2 = x0 / norm, x1 / norm, x2 / norm
        # Rodrigues: R = I + sin K + (1 - cos) K^2 for the unit axis (x0, x1, x2), K its skew matrix.
        sin, cos = math.sin(theta), math.cos(theta)
        k = 1 - cos
        swing = np.array([cos + k * x0 * x0, k * x0 * x1 - sin * x2, k * x0 * x2 + sin * x1,
                          k * x1 * x0 + sin * x2, cos + k * x1 * x1, k * x1 * x2 - sin * x0,
                          k * x2 * x0 - sin * x1, k * x2 * x1 + sin * x0, cos + k * x2 * x2]).reshape(3, 3)
        if out is None:
            out = local.copy()
        base = limb.base[side]
        out[base] = g[limb.o_base_parent, :3, :3].T @ swing @ g[limb.o_base, :3, :3][side]
        turned_any = True
    if not turned_any:
        return local, g
    return out, _frame_fk(out, trans, limb, sk, g, limb.base_level)


def _adam(local: torch.Tensor, trans: torch.Tensor, rest: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    arm = list(ARM_JOINTS)
    with torch.enable_grad():
        angles = matrix_to_axis_angle(local[:, arm]).detach().requires_grad_(True)
        optimizer = torch.optim.Adam([angles], lr=ADAM_LR)
        for _ in range(ADAM_STEPS):
            pose = local.clone()
            pose[:, arm] = axis_angle_to_matrix(angles)
            pos, _ = forward_kinematics(pose, trans, rest)
            # Sum over frames of each frame's mean wrist distance: frames stay independent.
            loss = (pos[:, WRISTS] - targets).norm(dim=-1).mean(-1).sum()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    local[:, arm] = axis_angle_to_matrix(angles.detach())
    return local
