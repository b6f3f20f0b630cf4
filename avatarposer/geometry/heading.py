"""Heading: the horizontal direction a tracked head (or a body) faces.

One definition, used by the network's heading frame (``model.head_heading``),
the baselines, calibration, the renderer's camera and the browser view's: the joint's forward axis
(SMPL joint frame +z, column 2 of the body -> world rotation) levelled about its
left-right axis, ``up_z * forward - forward_z * up`` (``up`` = body +y, column 1),
projected onto the floor. Unlike the bare horizontal part of ``forward`` it stays
defined when the user looks straight up or down, and rolling the head does not
swing it. Where it is undefined (the head lying on its side, up and forward both
horizontal) the heading is world +x.

Angles are radians from world +x about world +z (z-up, right-handed). The numpy
and torch variants share :func:`levelled_forward`; the torch one is part of the
exported ONNX step graph. :func:`yaw_matrix` / :func:`yaw_matrix_np` are the one
rotation about world z (heading changes, augmentation).
"""
from __future__ import annotations

import numpy as np
import torch

from .skeleton import BODY_TO_WORLD

_MIN_NORM = 1e-6  # a levelled forward shorter than this has no heading: world +x
_REST_FACING = float(np.arctan2(BODY_TO_WORLD[1, 2], BODY_TO_WORLD[0, 2]))  # the rest pose faces world -y: -pi/2


def levelled_forward(rotations):
    """(...,3,3) rotations (numpy or torch, body -> world) -> (...,2) unnormalised heading vector (world xy)."""
    forward, up = rotations[..., :, 2], rotations[..., :, 1]
    return (up[..., 2:3] * forward - forward[..., 2:3] * up)[..., :2]


def heading_cos_sin(rotations: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(...,3,3) rotations -> cos and sin (...) of the heading angle (torch, ONNX-exportable)."""
    level = levelled_forward(rotations)
    norm = level.norm(dim=-1, keepdim=True)
    fallback = torch.tensor([1.0, 0.0], dtype=rotations.dtype, device=rotations.device)
    cos, sin = torch.where(norm > _MIN_NORM, level / norm.clamp(min=_MIN_NORM), fallback).unbind(-1)
    return cos, sin


def heading_angle_np(rotations: np.ndarray) -> np.ndarray:
    """(...,3,3) rotations -> (...) heading angle [rad] in (-pi, pi] (numpy)."""
    level = levelled_forward(np.asarray(rotations, dtype=np.float64))
    defined = np.linalg.norm(level, axis=-1) > _MIN_NORM
    return np.where(defined, np.arctan2(level[..., 1], level[..., 0]), 0.0)


def facing_rotations_np(rotations: np.ndarray) -> np.ndarray:
    """(...,3,3) yaw rotations about world z that turn the rest pose's facing (world -y) to the heading.

    ``facing_rotations_np(head) @ BODY_TO_WORLD`` is the upright body frame facing the head's heading.
    """
    return yaw_matrix_np(heading_angle_np(rotations) - _REST_FACING)


def yaw_matrix_np(angle: np.ndarray) -> np.ndarray:
    """(...,3,3) rotations by (...) ``angle`` [rad] about world z (numpy)."""
    angle = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(angle), np.sin(angle)
    out = np.zeros((*angle.shape, 3, 3))
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1], out[..., 2, 2] = c, -s, s, c, 1.0
    return out


def yaw_matrix(angle: torch.Tensor) -> torch.Tensor:
    """(...,3,3) rotations by (...) ``angle`` [rad] about world z (torch)."""
    c, s = angle.cos(), angle.sin()
    z, o = torch.zeros_like(c), torch.ones_like(c)
    return torch.stack([c, -s, z, s, c, z, z, z, o], -1).view(*angle.shape, 3, 3)
