"""C2 interpolation of sampled positions and rotations: the one place motions and tracker signals are resampled.

Positions use scipy ``CubicSpline`` (not-a-knot); rotations use scipy
``RotationSpline`` (continuous angular rate and acceleration). Runs of fewer
than ``MIN_SPLINE_SAMPLES`` samples fall back to linear interpolation and slerp.
"""
from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, RotationSpline

MIN_SPLINE_SAMPLES = 4  # fewer samples than this: linear / slerp


def locate(src_t: np.ndarray, out_t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Source interval index i (N,) in [0, T-2] and weight w (N,) in [0, 1] of each output time."""
    i = np.clip(np.searchsorted(src_t, out_t, side="right") - 1, 0, len(src_t) - 2)
    w = np.clip((out_t - src_t[i]) / (src_t[i + 1] - src_t[i]), 0.0, 1.0)
    return i, w


def true_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[(start, stop)] frame ranges of the runs of True in a (T,) bool ``mask`` (a contact, a still window)."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], np.asarray(mask).astype(np.int8), [0]])))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist()))


def slerp(r0: Rotation, r1: Rotation, w: np.ndarray) -> Rotation:
    """Shortest-arc interpolation ``r0 * exp(w * log(r0^-1 r1))``, element-wise over (N,) rotations, w (N,) in [0, 1]."""
    return r0 * Rotation.from_rotvec(w[:, None] * (r0.inv() * r1).as_rotvec())


def interpolate_linear(src_t: np.ndarray, values: np.ndarray, out_t: np.ndarray, axis: int = 0) -> np.ndarray:
    """``values`` with (T,) samples along ``axis`` at (N,) times [s], linearly; held beyond the ends."""
    i, w = locate(src_t, out_t)
    axis = axis % values.ndim
    shape = [1] * values.ndim
    shape[axis] = len(w)
    a, b = np.take(values, i, axis), np.take(values, i + 1, axis)
    return a + w.reshape(shape) * (b - a)


def interpolate_positions(src_t: np.ndarray, values: np.ndarray, out_t: np.ndarray) -> np.ndarray:
    """(T,...) values at (N,) times [s]: CubicSpline for T >= 4, else linear. out_t within [src_t[0], src_t[-1]]."""
    if len(src_t) >= MIN_SPLINE_SAMPLES:
        return CubicSpline(src_t, values, axis=0)(out_t)
    return interpolate_linear(src_t, values, out_t)


def interpolate_rotations(src_t: np.ndarray, rotations: Rotation, out_t: np.ndarray) -> Rotation:
    """(T,) rotations at (N,) times [s]: RotationSpline for T >= 4, else (or where it fails) slerp."""
    if len(src_t) >= MIN_SPLINE_SAMPLES:
        out = RotationSpline(src_t, rotations)(out_t)
        if np.isfinite(out.as_quat()).all():
            return out
    i, w = locate(src_t, out_t)
    return slerp(rotations[i], rotations[i + 1], w)
