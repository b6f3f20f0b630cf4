"""Rotation conversions, one name per conversion.

Two families with the same vocabulary:

* torch functions (``axis_angle_to_matrix``, ...): batched over any leading
  shape, differentiable, float32 or float64, with small-angle guards.
* numpy functions (``axis_angle_to_matrix_np``, ...): backed by scipy's
  ``Rotation``, for data processing.

Formats: axis-angle (...,3) in radians; matrix (...,3,3) acting on column
vectors; quaternion (...,4) **wxyz** (MuJoCo order; scipy uses xyzw, converted
here only); 6D (...,6) = the first two matrix columns, column after column
``[R[:,0], R[:,1]]``, as the original AvatarPoser code stores it (the paper's
text says rows). ``rot6d_to_matrix`` maps back by Gram-Schmidt.
"""
from __future__ import annotations

import numpy as np
import torch
from scipy.spatial.transform import Rotation

_EPS = 1e-8


# ----------------------------------------------------------------- torch ---

def axis_angle_to_matrix(axis_angle: torch.Tensor) -> torch.Tensor:
    """(...,3) axis-angle [rad] -> (...,3,3) rotation matrix (Rodrigues)."""
    theta2 = (axis_angle * axis_angle).sum(-1, keepdim=True)[..., None]  # (...,1,1)
    small = theta2 < 1e-8
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = theta2_safe.sqrt()
    # sin(t)/t and (1-cos t)/t^2 with Taylor branches near zero.
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2_safe)
    x, y, z = axis_angle.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(*axis_angle.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device).expand_as(k)
    return eye + a * k + b * (k @ k)


def matrix_to_quaternion(matrix: torch.Tensor) -> torch.Tensor:
    """(...,3,3) rotation matrix -> (...,4) unit quaternion wxyz with w >= 0."""
    m = matrix
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    # Four candidate denominators; pick the best-conditioned per element.
    q_abs = torch.sqrt(torch.clamp(torch.stack([
        1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1), min=_EPS))
    candidates = torch.stack([
        torch.stack([q_abs[..., 0] ** 2, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
        torch.stack([m[..., 2, 1] - m[..., 1, 2], q_abs[..., 1] ** 2, m[..., 1, 0] + m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0]], -1),
        torch.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] + m[..., 0, 1], q_abs[..., 2] ** 2, m[..., 2, 1] + m[..., 1, 2]], -1),
        torch.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 2, 0] + m[..., 0, 2], m[..., 2, 1] + m[..., 1, 2], q_abs[..., 3] ** 2], -1),
    ], -2) / (2 * q_abs[..., None])
    best = q_abs.argmax(-1)
    quat = torch.gather(candidates, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    quat = quat / quat.norm(dim=-1, keepdim=True)
    return torch.where(quat[..., :1] < 0, -quat, quat)


def quaternion_to_matrix(quat: torch.Tensor) -> torch.Tensor:
    """(...,4) quaternion wxyz (need not be unit) -> (...,3,3) rotation matrix."""
    w, x, y, z = (quat / quat.norm(dim=-1, keepdim=True)).unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], -1).reshape(*quat.shape[:-1], 3, 3)


def quaternion_to_axis_angle(quat: torch.Tensor) -> torch.Tensor:
    """(...,4) unit quaternion wxyz -> (...,3) axis-angle [rad], angle in [0, pi]."""
    quat = torch.where(quat[..., :1] < 0, -quat, quat)
    xyz = quat[..., 1:]
    sin_half = xyz.norm(dim=-1, keepdim=True)
    half = torch.atan2(sin_half, quat[..., :1])
    small = sin_half < 1e-6
    # angle/sin(half) -> 2 (1 + half^2/6) near zero.
    scale = torch.where(small, 2.0 / quat[..., :1].clamp(min=_EPS), 2 * half / torch.where(small, torch.ones_like(sin_half), sin_half))
    return xyz * scale


def axis_angle_to_quaternion(axis_angle: torch.Tensor) -> torch.Tensor:
    """(...,3) axis-angle [rad] -> (...,4) unit quaternion wxyz."""
    theta2 = (axis_angle * axis_angle).sum(-1, keepdim=True)
    small = theta2 < 1e-8
    theta = torch.where(small, torch.ones_like(theta2), theta2).sqrt()
    s = torch.where(small, 0.5 - theta2 / 48, torch.sin(theta / 2) / theta)
    c = torch.where(small, 1 - theta2 / 8, torch.cos(theta / 2))
    return torch.cat([c, axis_angle * s], -1)


def matrix_to_axis_angle(matrix: torch.Tensor) -> torch.Tensor:
    """(...,3,3) rotation matrix -> (...,3) axis-angle [rad]."""
    return quaternion_to_axis_angle(matrix_to_quaternion(matrix))


def matrix_to_rot6d(matrix: torch.Tensor) -> torch.Tensor:
    """(...,3,3) rotation matrix -> (...,6) first two columns ``[R[:,0], R[:,1]]``."""
    return torch.cat([matrix[..., :, 0], matrix[..., :, 1]], -1)


def rot6d_to_matrix(rot6d: torch.Tensor) -> torch.Tensor:
    """(...,6) 6D rotation -> (...,3,3) rotation matrix by Gram-Schmidt."""
    a1, a2 = rot6d[..., :3], rot6d[..., 3:]
    b1 = torch.nn.functional.normalize(a1, dim=-1, eps=_EPS)
    b2 = torch.nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1, eps=_EPS)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], -1)


def axis_angle_to_rot6d(axis_angle: torch.Tensor) -> torch.Tensor:
    """(...,3) axis-angle [rad] -> (...,6) 6D rotation."""
    return matrix_to_rot6d(axis_angle_to_matrix(axis_angle))


def rot6d_to_axis_angle(rot6d: torch.Tensor) -> torch.Tensor:
    """(...,6) 6D rotation -> (...,3) axis-angle [rad]."""
    return matrix_to_axis_angle(rot6d_to_matrix(rot6d))


def geodesic_angle(r1: torch.Tensor, r2: torch.Tensor) -> torch.Tensor:
    """(...,3,3) x2 -> (...) rotation angle [rad] of ``r1^T r2``, in [0, pi]."""
    trace = (r1 * r2).sum((-1, -2))
    return torch.acos(((trace - 1) / 2).clamp(-1 + 1e-7, 1 - 1e-7))


# ----------------------------------------------------------------- numpy ---

def _flat(x: np.ndarray, tail: int) -> tuple[np.ndarray, tuple[int, ...]]:
    x = np.asarray(x, dtype=np.float64)
    return x.reshape(-1, *x.shape[x.ndim - tail:]), x.shape[: x.ndim - tail]


def axis_angle_to_matrix_np(axis_angle: np.ndarray) -> np.ndarray:
    """(...,3) axis-angle [rad] -> (...,3,3) matrix."""
    flat, lead = _flat(axis_angle, 1)
    return Rotation.from_rotvec(flat).as_matrix().reshape(*lead, 3, 3)


def matrix_to_axis_angle_np(matrix: np.ndarray) -> np.ndarray:
    """(...,3,3) matrix -> (...,3) axis-angle [rad], angle in [0, pi]."""
    flat, lead = _flat(matrix, 2)
    return Rotation.from_matrix(flat).as_rotvec().reshape(*lead, 3)


def quat_wxyz_to_xyzw(quat: np.ndarray) -> np.ndarray:
    """(...,4) wxyz (MuJoCo) -> (...,4) xyzw (scipy)."""
    return np.roll(np.asarray(quat), -1, axis=-1)


def quat_xyzw_to_wxyz(quat: np.ndarray) -> np.ndarray:
    """(...,4) xyzw (scipy) -> (...,4) wxyz (MuJoCo)."""
    return np.roll(np.asarray(quat), 1, axis=-1)


def matrix_to_quaternion_np(matrix: np.ndarray) -> np.ndarray:
    """(...,3,3) matrix -> (...,4) unit quaternion wxyz with w >= 0."""
    flat, lead = _flat(matrix, 2)
    q = quat_xyzw_to_wxyz(Rotation.from_matrix(flat).as_quat())
    q = np.where(q[:, :1] < 0, -q, q)
    return q.reshape(*lead, 4)


def quaternion_multiply_np(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a b`` of (...,4) wxyz quaternions (unnormalised: ``|a b| = |a| |b|``)."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], -1)


def quaternion_conjugate_np(quat: np.ndarray) -> np.ndarray:
    """(...,4) wxyz conjugate (the inverse rotation of a unit quaternion)."""
    return quat * np.array([1.0, -1.0, -1.0, -1.0])


def quaternion_to_matrix_np(quat: np.ndarray) -> np.ndarray:
    """(...,4) quaternion wxyz -> (...,3,3) matrix."""
    flat, lead = _flat(quat, 1)
    return Rotation.from_quat(quat_wxyz_to_xyzw(flat)).as_matrix().reshape(*lead, 3, 3)


def axis_angle_to_quaternion_np(axis_angle: np.ndarray) -> np.ndarray:
    """(...,3) axis-angle [rad] -> (...,4) unit quaternion wxyz with w >= 0."""
    return matrix_to_quaternion_np(axis_angle_to_matrix_np(axis_angle))


def quaternion_to_axis_angle_np(quat: np.ndarray) -> np.ndarray:
    """(...,4) quaternion wxyz -> (...,3) axis-angle [rad]."""
    flat, lead = _flat(quat, 1)
    return Rotation.from_quat(quat_wxyz_to_xyzw(flat)).as_rotvec().reshape(*lead, 3)


def matrix_to_rot6d_np(matrix: np.ndarray) -> np.ndarray:
    """(...,3,3) matrix -> (...,6) ``[R[:,0], R[:,1]]``."""
    m = np.asarray(matrix)
    return np.concatenate([m[..., :, 0], m[..., :, 1]], -1)


_NEXT, _PREV = np.array([1, 2, 0]), np.array([2, 0, 1])  # cyclic index shifts for the cross product


def cross_np(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(...,3) x2 -> (...,3) cross product ``a x b`` (``np.cross`` without its per-call overhead)."""
    return a[..., _NEXT] * b[..., _PREV] - a[..., _PREV] * b[..., _NEXT]


def rot6d_to_matrix_np(rot6d: np.ndarray) -> np.ndarray:
    """(...,6) 6D rotation -> (...,3,3) matrix by Gram-Schmidt (keeps float32 input float32)."""
    a1, a2 = rot6d[..., :3], rot6d[..., 3:]
    b1 = a1 / np.maximum(np.sqrt((a1 * a1).sum(-1, keepdims=True)), _EPS)
    b2 = a2 - (b1 * a2).sum(-1, keepdims=True) * b1
    b2 = b2 / np.maximum(np.sqrt((b2 * b2).sum(-1, keepdims=True)), _EPS)
    return np.stack([b1, b2, cross_np(b1, b2)], -1)


def matrix_to_euler_np(matrix: np.ndarray, order: str) -> np.ndarray:
    """(...,3,3) matrix -> (...,3) intrinsic Euler angles [deg] in ``order`` (e.g. "ZYX")."""
    flat, lead = _flat(matrix, 2)
    return Rotation.from_matrix(flat).as_euler(order.upper(), degrees=True).reshape(*lead, 3)


def geodesic_angle_np(r1: np.ndarray, r2: np.ndarray) -> np.ndarray:
    """(...,3,3) x2 -> (...) angle [rad] of ``r1^T r2``."""
    trace = np.einsum("...ij,...ij->...", r1, r2)
    return np.arccos(np.clip((trace - 1) / 2, -1.0, 1.0))
