"""Local rotations a body can make: the importers' repair of a capture's flips, glitches and over-twists.

Every imported rig but an SMPL BVH (``retarget.retarget_bvh``) and every DeepMimic clip
(``deepmimic.load_deepmimic``) goes through :func:`repair_impossible_rotations`, against the humanoid's
joint ranges (``skeleton.JOINT_RANGES_DEG``, ``skeleton.joint_range_excess_deg``). Figures on the three
sets: ``docs/retargeting.md`` (Joint ranges).

Conventions: (T,22,3,3) local rotations in SMPL order (``Motion.local_rotmats``), rest joints (22,3) [m]
in the body frame (y up), angles [rad] unless a name ends in ``_DEG``.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from ..geometry.skeleton import (HAND_JOINTS, HEAD, JOINT_NAMES, NUM_JOINTS, PARENTS, joint_range_excess_deg,
                                 joint_ranges_deg, nearest_in_range)
from ..geometry.splines import slerp, true_runs

MIN_BONE_M = 1e-5  # [m] shorter bone vectors carry no direction (zero End Sites)


def twist_angle(rot: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """(...,3,3) -> (...,) twist [rad] in [-pi, pi] about unit ``axis`` of the swing-twist decomposition
    ``R = S T_axis(angle)`` (``S`` with its axis perpendicular to ``axis``)."""
    q = Rotation.from_matrix(rot.reshape(-1, 3, 3)).as_quat()  # xyzw
    sign = np.where(q[:, 3] < 0, -1.0, 1.0)  # the quaternion with w >= 0: half the angle within [-pi/2, pi/2]
    return 2.0 * np.arctan2(sign * (q[:, :3] @ axis), sign * q[:, 3]).reshape(rot.shape[:-2])


# A local rotation this far beyond the humanoid's (anatomical) range is no pose a person makes: a capture's
# solver flipped the joint (a head turned 180 deg on the neck) or lost it for a few frames.
IMPOSSIBLE_EXCESS_DEG = 45.0
# [deg] a twist flip of a joint with a child is kept only where it puts both within this of their ranges (a leaf's,
# which turns only the leaf: where it is no longer impossible)
FLIPPED_EXCESS_DEG = 5.0
MAX_GLITCH_SECONDS = 0.5  # [s] longer impossible stretches are kept (and the range check reports them)
# A stretch entered by a jump of more than FLIP_JUMP_DEG in one frame and left by the opposite jump (the two
# within FLIP_CLOSE_DEG of each other) is a flip of the capture: the jump is taken out of the whole stretch.
FLIP_JUMP_DEG, FLIP_CLOSE_DEG = 90.0, 30.0


def _jump(rotations: np.ndarray, t: int) -> np.ndarray:
    """(3,3) the jump into frame ``t`` of (T,3,3) rotations, in the joint's frame: frame ``t`` against its
    prediction at the angular velocity of frames t-2, t-1 (the motion's own step is not part of the jump)."""
    predicted = rotations[t - 1] @ (rotations[t - 2].T @ rotations[t - 1]) if t >= 2 else rotations[t - 1]
    return predicted.T @ rotations[t]


def _angle(rotation: np.ndarray) -> float:
    """[rad] the angle of a (3,3) rotation matrix."""
    return float(np.arccos(np.clip((np.trace(rotation) - 1) / 2, -1.0, 1.0)))


def _children_of(j: int) -> list[int]:
    return [c for c in range(1, NUM_JOINTS) if PARENTS[c] == j]


def _share_twist_with_neck(local: np.ndarray, rest: np.ndarray) -> np.ndarray:
    """(N,22,3,3) local rotations with the neck turned about its bone so that its twist and the head's are
    equal (their sum and every position kept): ``retarget._share_neck_twist`` on local rotations."""
    b = rest[HEAD] - rest[12]
    if np.linalg.norm(b) < MIN_BONE_M:
        return local
    b = b / np.linalg.norm(b)
    tau_neck = twist_angle(local[:, 12], b)
    tau_head = -twist_angle(np.swapaxes(local[:, HEAD], -1, -2), b)
    turn = Rotation.from_rotvec((np.angle(np.exp(1j * (tau_head - tau_neck))) / 2)[:, None] * b).as_matrix()
    local = local.copy()
    local[:, 12] = local[:, 12] @ turn
    local[:, HEAD] = np.swapaxes(turn, -1, -2) @ local[:, HEAD]
    return local


# (kind, parent, child, hinge, most excess): the limbs whose child may hand twist beyond its range to its
# parent. The child's ``hinge`` (an index of ``JOINT_RANGES_DEG``) turns about the bone from parent to child;
# so does the parent's. A child further beyond its range than ``most excess`` [deg] is not shared from: a foot
# turned over 45 deg past the ankle's range is the capture's flip (``repair_impossible_rotations`` takes it
# out), while a rig's hand joint may carry the forearm's whole pronation (up to 170 deg with the elbow's twist).
TWIST_SHARING_LIMBS: tuple[tuple[str, int, int, int, float], ...] = (
    ("forearm_twist", 18, 20, 0, 180.0), ("forearm_twist", 19, 21, 0, 180.0),  # elbow <- wrist: pronation (x)
    ("shin_twist", 4, 7, 1, IMPOSSIBLE_EXCESS_DEG), ("shin_twist", 5, 8, 1, IMPOSSIBLE_EXCESS_DEG),  # knee <- ankle (y)
)


def _share_limb_twist(local: np.ndarray, rest: np.ndarray) -> tuple[np.ndarray, dict[str, int]]:
    """(T,22,3,3) local rotations with each wrist's and ankle's twist beyond its range handed to its elbow
    or knee (``TWIST_SHARING_LIMBS``); frames changed per kind (``forearm_twist``, ``shin_twist``).

    A forearm pronates along its length, and a shin turns under the knee, but a rig's hand or foot joint
    often carries the whole turn, past the wrist's or ankle's twist range. The excess twist about the rest
    bone ``b`` (elbow -> wrist, knee -> ankle) moves to the parent, as far as the parent's own twist range
    allows: the parent turns by ``phi`` about ``b`` and the child by ``-phi`` (the parent's twist from its
    rotation ``S T_b``, the child's from ``T_b S``, as ``retarget._share_neck_twist``). Every joint position and
    the hand's or foot's frame are unchanged; a child within its range is untouched.

    The knee's y hinge comes after its flexion, so it turns the shin about its own length at any bend. The
    elbow's twist hinge (x, before its flexion) turns the upper arm, which is the forearm's axis only while
    the elbow is nearly straight: where the whole ``phi`` would put the parent more than
    ``FLIPPED_EXCESS_DEG`` beyond its range, the largest of 3/4, 1/2 and 1/4 of it that does not is taken,
    or none, and the child keeps the rest. Figures: ``docs/retargeting.md`` (Joint ranges).
    """
    local = local.copy()
    changed = {kind: np.zeros(len(local), bool) for kind, *_ in TWIST_SHARING_LIMBS}
    for kind, parent, child, hinge, most_excess in TWIST_SHARING_LIMBS:
        b = rest[child] - rest[parent]
        if not np.isfinite(b).all() or np.linalg.norm(b) < MIN_BONE_M:
            continue
        b = b / np.linalg.norm(b)
        sign = 1.0 if b[hinge] >= 0 else -1.0  # b runs along +-(the hinge's axis): twist = sign * hinge angle
        (clo, chi), (plo, phi_) = (np.radians(joint_ranges_deg(JOINT_NAMES[j])[hinge]) for j in (child, parent))
        tau_child = sign * -twist_angle(np.swapaxes(local[:, child], -1, -2), b)  # in the hinge's sense
        tau_parent = sign * twist_angle(local[:, parent], b)
        phi = tau_child - np.clip(tau_child, clo, chi)  # the child's excess ...
        # ... as far as the parent takes it
        phi = np.clip(phi, np.minimum(plo - tau_parent, 0.0), np.maximum(phi_ - tau_parent, 0.0))
        rows = np.flatnonzero(np.abs(phi) > 1e-9)
        if not rows.size:
            continue
        pair = (parent, child)
        before = joint_range_excess_deg(local[rows], joints=pair)
        keep = before[:, child] <= most_excess
        rows, before = rows[keep], before[keep]
        if not rows.size:
            continue
        best = local[rows].copy()
        taken = np.zeros(len(rows), bool)
        for scale in (1.0, 0.75, 0.5, 0.25):
            turn = Rotation.from_rotvec((scale * sign * phi[rows])[:, None] * b).as_matrix()
            trial = local[rows].copy()
            trial[:, parent] = trial[:, parent] @ turn
            trial[:, child] = np.swapaxes(turn, -1, -2) @ trial[:, child]
            excess = joint_range_excess_deg(trial, joints=pair)
            ok = ~taken & (excess[:, parent] <= np.maximum(before[:, parent], FLIPPED_EXCESS_DEG)) \
                & (excess[:, child] < before[:, child])
            best[ok], taken = trial[ok], taken | ok
        local[rows] = best
        changed[kind][rows[taken]] = True
    return local, {kind: int(rows.sum()) for kind, rows in changed.items()}


# (shoulder, elbow): the upper arm's twist lies in the shoulder's ball and in the elbow's x hinge (before its
# flexion: a turn about the upper arm's bone) alike; ``_share_upper_arm_twist`` splits it.
UPPER_ARMS: tuple[tuple[int, int], ...] = ((16, 18), (17, 19))
UPPER_ARM_TWISTS_DEG = np.concatenate([[0.0], np.repeat(np.arange(2.5, 90.1, 2.5), 2) * np.tile([1.0, -1.0], 36)])


def _share_upper_arm_twist(local: np.ndarray, rest: np.ndarray) -> tuple[np.ndarray, int]:
    """(T,22,3,3) local rotations with each shoulder beyond its range turned about the upper arm's bone ``b``
    and its elbow turned back (``S T_b(phi)``, ``T_b(-phi) E``); frames changed.

    The split of the upper arm's twist between the shoulder and the elbow's twist hinge is the rig's
    choice: every joint position and the hand's frame are the same for any ``phi``. A shoulder beyond its
    range (a Bandai arm raised overhead with the humerus turned out, which the humanoid's XYZ hinges reach
    only with the twist in the elbow) takes the smallest ``phi`` of ``UPPER_ARM_TWISTS_DEG`` (steps of 2.5
    deg up to 90) that brings the pair within 0.5 deg of the least excess any of them gives; a frame no
    ``phi`` improves is left as it was.
    """
    local = local.copy()
    changed = np.zeros(len(local), bool)
    # Once for both arms: turning one arm leaves the other shoulder as it was.
    shoulder_excess = joint_range_excess_deg(local, joints=[s for s, _ in UPPER_ARMS])
    for shoulder, elbow in UPPER_ARMS:
        b = rest[elbow] - rest[shoulder]
        if not np.isfinite(b).all() or np.linalg.norm(b) < MIN_BONE_M:
            continue
        b = b / np.linalg.norm(b)
        rows = np.flatnonzero(shoulder_excess[:, shoulder] > 0.0)
        if not rows.size:
            continue
        trials, worst = [], []
        for phi in np.radians(UPPER_ARM_TWISTS_DEG):  # the smallest turns first
            turn = Rotation.from_rotvec(phi * b).as_matrix()
            trial = local[rows].copy()
            trial[:, shoulder] = trial[:, shoulder] @ turn
            trial[:, elbow] = turn.T @ trial[:, elbow]
            trials.append(trial[:, [shoulder, elbow]])
            worst.append(joint_range_excess_deg(trial, joints=(shoulder, elbow))[:, [shoulder, elbow]].max(1))
        worst = np.stack(worst)  # (phis, rows)
        pick = np.argmax(worst <= worst.min(0) + 0.5, axis=0)  # the first (smallest |phi|) near the least
        pick = np.where(worst[pick, np.arange(len(rows))] < worst[0] - 1e-9, pick, 0)
        for k in np.unique(pick[pick > 0]):
            at = np.flatnonzero(pick == k)
            local[rows[at], shoulder], local[rows[at], elbow] = trials[k][at, 0], trials[k][at, 1]
            changed[rows[at]] = True
    return local, int(changed.sum())


def repair_impossible_rotations(local: np.ndarray, rest: np.ndarray, fps: float) -> tuple[np.ndarray, dict[str, int]]:
    """Undo a capture's twist flips and bridge its short glitches: local rotations a body can make.

    First each wrist's and ankle's twist beyond its range goes to its elbow or knee (:func:`_share_limb_twist`:
    the forearm and shin turn along their length; positions and the hand's and foot's frames unchanged), and
    a shoulder beyond its range hands the upper arm's twist to its elbow (:func:`_share_upper_arm_twist`).
    Then, per joint, frames whose local rotation lies more than ``IMPOSSIBLE_EXCESS_DEG`` beyond the range
    (``skeleton.joint_range_excess_deg``) are repaired in two ways, in this order:

    1. **twist flip**: a half turn about the bone to the joint's only child (a leaf: the bone from its
       parent), given back by the child, so that every joint position is unchanged. Kept on the frames
       where it brings the joint and its child within ``FLIPPED_EXCESS_DEG`` of their ranges (a leaf,
       which has none: below ``IMPOSSIBLE_EXCESS_DEG``; the head's turn is then shared with the neck again).
    2. **glitch**: a remaining stretch of at most ``MAX_GLITCH_SECONDS`` between good frames is replaced
       by the slerp of the joint's rotation between them (its descendants move with it).

    Last, a wrist still beyond its range takes the nearest rotation the range allows
    (``skeleton.nearest_in_range``). The wrists are leaves of SMPL-22, so no joint moves: only the hand's
    frame turns, by what the rig's hand joint had beyond a wrist (radial deviation past 30 deg in the
    Bandai waves, where the rig's hand has no bone to fix its frame).

    Args:
        local: (T,22,3,3) local rotations; rest: (22,3) [m] rest joints; fps: [Hz] frame rate.

    Returns:
        the repaired (T,22,3,3) rotations and counts of frames ``{"forearm_twist", "shin_twist", "upper_arm_twist",
        "flipped", "bridged", "wrist_projected"}`` (flipped and bridged over joints).
    """
    local, shared = _share_limb_twist(np.array(local, dtype=np.float64), rest)
    local, shared["upper_arm_twist"] = _share_upper_arm_twist(local, rest)
    counts = {**shared, "flipped": 0, "bridged": 0}
    excess = joint_range_excess_deg(local)
    for j in range(1, NUM_JOINTS) if (excess > IMPOSSIBLE_EXCESS_DEG).any() else ():
        bad = excess[:, j] > IMPOSSIBLE_EXCESS_DEG
        if not bad.any():
            continue
        children = _children_of(j)
        bone = rest[children[0]] - rest[j] if len(children) == 1 else rest[j] - rest[PARENTS[j]]
        if np.linalg.norm(bone) > MIN_BONE_M:
            half = Rotation.from_rotvec(np.pi * bone / np.linalg.norm(bone)).as_matrix()
            trial = local[bad].copy()
            trial[:, j] = trial[:, j] @ half
            if len(children) == 1:
                trial[:, children[0]] = half.T @ trial[:, children[0]]
            if j == HEAD:  # the turn then shared by the neck and head again (``_share_neck_twist``)
                trial = _share_twist_with_neck(trial, rest)
            trial_excess = joint_range_excess_deg(trial)
            keep = trial_excess[:, j] <= (FLIPPED_EXCESS_DEG if children else IMPOSSIBLE_EXCESS_DEG)
            if len(children) == 1:
                keep &= trial_excess[:, children[0]] <= np.maximum(FLIPPED_EXCESS_DEG, excess[bad, children[0]])
            rows = np.flatnonzero(bad)[keep]
            local[rows] = trial[keep]
            counts["flipped"] += int(keep.sum())
            excess[rows] = trial_excess[keep]
            bad = excess[:, j] > IMPOSSIBLE_EXCESS_DEG
        longest = int(round(MAX_GLITCH_SECONDS * fps))
        for start, stop in true_runs(bad):  # bad frames start..stop-1
            if start == 0 and stop == len(local):
                continue
            # A flip: the rotation jumps by F into the stretch and by about F^-1 out of it (or the clip ends).
            jump_in = _jump(local[:, j], start) if start else None
            jump_out = _jump(local[::-1, j], len(local) - stop) if stop < len(local) else None
            flip = jump_in if jump_out is None else jump_out if jump_in is None else \
                Rotation.from_matrix(np.stack([jump_in, jump_out])).mean().as_matrix()  # their errors average out
            closes = (jump_in is None or jump_out is None) or _angle(jump_in.T @ jump_out) < np.radians(FLIP_CLOSE_DEG)
            if _angle(flip) > np.radians(FLIP_JUMP_DEG) and closes:
                fixed = local[start:stop].copy()
                fixed[:, j] = fixed[:, j] @ flip.T
                if (joint_range_excess_deg(fixed)[:, j] <= IMPOSSIBLE_EXCESS_DEG).mean() > 0.5:
                    local[start:stop] = fixed
                    counts["flipped"] += int(stop - start)
                    continue
            if start == 0 or stop == len(local) or stop - start > longest:
                continue
            w = (np.arange(start, stop) - (start - 1)) / (stop - start + 1)
            ends = Rotation.from_matrix(local[[start - 1, stop], j])
            local[start:stop, j] = slerp(ends[[0] * len(w)], ends[[1] * len(w)], w).as_matrix()
            counts["bridged"] += int(stop - start)
        # (Column j of ``excess`` is stale now; no later joint reads it: each reads its own and its child's.)
    nearest, excess = nearest_in_range(local, joints=HAND_JOINTS)
    beyond = excess[:, HAND_JOINTS] > 0.0  # (T,2)
    for k, wrist in enumerate(HAND_JOINTS):  # leaves of SMPL-22: the hand's frame alone turns
        local[beyond[:, k], wrist] = nearest[beyond[:, k], wrist]
    counts["wrist_projected"] = int(beyond.any(1).sum())
    return local, counts
