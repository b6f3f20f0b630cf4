"""Forward kinematics: one tree FK for any skeleton (numpy or differentiable torch), and the
SMPL-22 wrappers built on it."""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from .skeleton import PARENTS


def tree_fk(local_rot, local_trans, parents: Sequence[int]):
    """Global rotations and positions of any joint tree from local rotations and translations.

    ``G_j = G_p L_j`` and ``p_j = p_p + G_p t_j`` (``t_j`` in the parent's frame); a root
    (parent -1) has ``G_j = L_j``, ``p_j = t_j``. Parents must precede their children.
    Works on numpy arrays and on torch tensors (differentiable), any batch shape.

    Args:
        local_rot: (...,J,3,3) rotations local to the parent.
        local_trans: (...,J,3) translations in the parent's frame (any length unit).
        parents: (J,) parent index per joint, -1 for a root.

    Returns:
        global rotations (...,J,3,3) and positions (...,J,3), same type and unit as the inputs.
    """
    if not isinstance(local_rot, torch.Tensor):  # numpy: filled in place (a stream's one frame: no np.stack)
        rots = np.empty(local_rot.shape, local_rot.dtype)
        pos = np.empty(np.broadcast_shapes(local_rot.shape[:-1], local_trans.shape),
                       np.result_type(local_rot, local_trans))
        for j, p in enumerate(parents):
            if p < 0:
                rots[..., j, :, :], pos[..., j, :] = local_rot[..., j, :, :], local_trans[..., j, :]
            else:
                np.matmul(rots[..., p, :, :], local_rot[..., j, :, :], out=rots[..., j, :, :])
                pos[..., j, :] = pos[..., p, :] + (rots[..., p, :, :] @ local_trans[..., j, :, None])[..., 0]
        return rots, pos
    rots, pos = [], []
    for j, p in enumerate(parents):
        if p < 0:
            rots.append(local_rot[..., j, :, :])
            pos.append(local_trans[..., j, :])
        else:
            rots.append(rots[p] @ local_rot[..., j, :, :])
            pos.append(pos[p] + (rots[p] @ local_trans[..., j, :, None])[..., 0])
    return torch.stack(rots, -3), torch.stack(pos, -2)


def forward_kinematics(local_rotmats: torch.Tensor, trans: torch.Tensor, rest_joints: torch.Tensor
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """Global joint positions and rotations from local rotations.

    Args:
        local_rotmats: (...,22,3,3) rotations local to the parent; joint 0 is the
            global orientation (body frame -> world).
        trans: (...,3) AMASS ``trans`` [m]: pelvis world position minus rest pelvis.
        rest_joints: (22,3) or (...,22,3) rest joints [m] in the SMPL body frame.

    Returns:
        positions (...,22,3) [m] world, and global rotations (...,22,3,3).
    """
    rest = rest_joints.to(local_rotmats.dtype)
    offsets = torch.cat([rest[..., :1, :], rest[..., 1:, :] - rest[..., list(PARENTS[1:]), :]], -2)
    offsets = offsets.expand(*local_rotmats.shape[:-2], 3).clone()
    offsets[..., 0, :] = offsets[..., 0, :] + trans
    rots, pos = tree_fk(local_rotmats, offsets, PARENTS)
    return pos, rots


def forward_kinematics_np(local_rotmats: np.ndarray, trans: np.ndarray, rest_joints: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
    """numpy float64 version of :func:`forward_kinematics`, same shapes and units."""
    local = np.asarray(local_rotmats, np.float64)
    rest = np.asarray(rest_joints, np.float64)
    offsets = np.concatenate([rest[..., :1, :], rest[..., 1:, :] - rest[..., list(PARENTS[1:]), :]], -2)
    offsets = np.broadcast_to(offsets, (*local.shape[:-2], 3)).copy()
    offsets[..., 0, :] += np.asarray(trans, np.float64)
    rots, pos = tree_fk(local, offsets, PARENTS)
    return pos, rots
