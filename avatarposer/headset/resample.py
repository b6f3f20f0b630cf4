"""Any rate in, the model's rate out: tracker signals onto a uniform grid, motions back at given timestamps.

Headsets log at 72, 90, 120 or 144 Hz, with jitter and dropped frames; the
network runs at 60 Hz. :func:`resample_tracker_signals` puts tracker poses from
any timestamps onto a uniform grid, and :func:`motion_at_times` samples the
60 Hz prediction back at the input's own timestamps.

Interpolation is C2 where the samples allow it: scipy ``CubicSpline``
(not-a-knot) for positions and ``RotationSpline`` (continuous angular rate and
acceleration) for rotations; runs of fewer than 4 samples use linear
interpolation and slerp. A source interval longer than ``GAP_SECONDS`` is a
gap: no spline crosses it, output frames inside it are interpolated linearly
(positions) and by slerp (rotations) between the samples on either side, and
flagged in ``ResampledSignals.gap``.

``Motion.resample`` uses the same splines (:mod:`avatarposer.geometry.splines`).
"""
from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial.transform import Rotation

from ..data.motion import DEFAULT_FPS, Motion
from ..errors import AvatarPoserError
from ..geometry.splines import (MIN_SPLINE_SAMPLES, interpolate_linear, interpolate_positions, interpolate_rotations,
                                locate, slerp)
from .features import TrackerSignals, nominal_fps

GAP_SECONDS = 0.1  # [s] a longer interval between samples is a gap (issue 7: "gaps over 100 ms are flagged")


@dataclasses.dataclass
class ResampledSignals:
    """Tracker signals on a uniform grid.

    Attributes:
        signals: (N frames) uniform at ``signals.fps`` from the first source
            timestamp, ``signals.times`` set, every value finite.
        gap: (N,) bool, True for output frames inside a source gap (an interval
            over ``GAP_SECONDS``, or beyond a lost tracker's first/last sample).
        source_times: (T,) [s] the timestamps of the source frames.
    """

    signals: TrackerSignals
    gap: np.ndarray
    source_times: np.ndarray

    @property
    def times(self) -> np.ndarray:
        """(N,) [s] the output timestamps (``signals.times``)."""
        return self.signals.times


def resample_tracker_signals(signals: TrackerSignals, fps: float = DEFAULT_FPS) -> ResampledSignals:
    """Resample tracker poses from any timestamps onto a uniform ``fps`` grid.

    Args:
        signals: T >= 2 frames; ``signals.frame_times()`` gives their timestamps
            (uniform, irregular, jittered, with gaps). Trackers marked in
            ``signals.missing`` are interpolated from their own valid samples.
        fps: output rate [Hz].

    Returns:
        :class:`ResampledSignals` with N = floor((t_last - t_first) * fps) + 1
        frames at ``t_first + arange(N) / fps``; a 60 Hz uniform input comes back
        unchanged at ``fps=60``.

    Raises:
        ValueError for fps <= 0, fewer than 2 frames, or a tracker with fewer
        than 2 valid samples.
    """
    fps = float(fps)
    if not (np.isfinite(fps) and fps > 0):
        raise AvatarPoserError(f"resample: fps must be a finite rate > 0, got {fps}")
    src_t = signals.frame_times()
    if len(src_t) < 2:
        raise AvatarPoserError(f"resample: need at least 2 frames, got {len(src_t)}")
    n = int(np.floor((src_t[-1] - src_t[0]) * fps + 1e-6)) + 1
    out_t = np.minimum(src_t[0] + np.arange(n) / fps, src_t[-1])
    num_trackers = len(signals.joints)
    positions = np.empty((n, num_trackers, 3))
    rotations = np.empty((n, num_trackers, 3, 3))
    gap = np.zeros(n, bool)
    for k in range(num_trackers):
        valid = np.ones(len(src_t), bool) if signals.missing is None else ~signals.missing[:, k]
        if valid.sum() < 2:
            raise AvatarPoserError(f"resample: tracker {k} (SMPL joint {signals.joints[k]}) has {valid.sum()} valid "
                                   "samples; need at least 2")
        pos, rot, gap_k = _resample_track(src_t[valid], signals.positions[valid, k],
                                          Rotation.from_matrix(signals.rotations[valid, k]), out_t)
        positions[:, k], rotations[:, k] = pos, rot.as_matrix()
        gap |= gap_k
    out = TrackerSignals(rotations, positions, tuple(signals.joints), fps, times=out_t)
    return ResampledSignals(out, gap, src_t)


def motion_at_times(motion: Motion, times: np.ndarray, *, start: float = 0.0) -> Motion:
    """Sample a uniform-rate motion at arbitrary timestamps, C2 (e.g. a 60 Hz prediction at a log's timestamps).

    ``trans`` by ``CubicSpline``, every joint rotation by ``RotationSpline``
    (linear / slerp for motions of fewer than 4 frames). Frame k of ``motion``
    is at ``start + k / motion.fps`` [s]; times outside the motion are clamped
    to its first / last frame.

    Args:
        motion: the uniform motion (T frames).
        times: (M,) [s] finite, strictly increasing timestamps, M >= 1.
        start: [s] the timestamp of the motion's frame 0.

    Returns:
        a Motion of M frames whose fps is the nominal rate of ``times``
        (:func:`features.nominal_fps`; ``motion.fps`` when M == 1).
    """
    times = np.asarray(times, dtype=np.float64)
    if times.ndim != 1 or len(times) < 1:
        raise AvatarPoserError(f"motion_at_times: times must be a non-empty (M,) array, got shape {times.shape}")
    if not np.isfinite(times).all() or (np.diff(times) <= 0).any():
        raise AvatarPoserError("motion_at_times: times must be finite and strictly increasing")
    src_t = np.arange(motion.num_frames) / motion.fps
    u = np.clip(times - float(start), 0.0, src_t[-1])
    fps = nominal_fps(times) if len(times) > 1 else motion.fps
    if motion.num_frames == 1:
        return Motion(np.repeat(motion.poses, len(u), 0), np.repeat(motion.trans, len(u), 0),
                      motion.rest_joints.copy(), fps, motion.source)
    return motion.at_times(u, fps)


# ------------------------------------------------------------ internals ---

def _resample_track(src_t: np.ndarray, positions: np.ndarray, rotations: Rotation, out_t: np.ndarray
                    ) -> tuple[np.ndarray, Rotation, np.ndarray]:
    """One tracker's (T,3) positions and (T,) rotations at (N,) times; returns them and the (N,) gap flags.

    Splines run over each stretch of samples without a gap; gap intervals and
    times beyond the samples (a lost tracker's ends, held) use linear / slerp.
    """
    i, w = locate(src_t, out_t)
    pos = interpolate_linear(src_t, positions, out_t)
    quat = slerp(rotations[i], rotations[i + 1], w).as_quat()
    big = np.diff(src_t) > GAP_SECONDS  # (T-1,) gap intervals
    outside = (out_t < src_t[0]) | (out_t > src_t[-1])
    gap = outside | (big[i] & (out_t > src_t[i]) & (out_t < src_t[i + 1]))
    bounds = np.concatenate([[-1], np.flatnonzero(big), [len(src_t) - 1]])
    for before, after in zip(bounds[:-1], bounds[1:]):
        first, last = before + 1, after  # samples first..last, joined by intervals first..last-1
        if last - first + 1 < MIN_SPLINE_SAMPLES:
            continue
        sel = ~outside & (i >= first) & (i < last)
        if sel.any():
            knots = src_t[first:last + 1]
            pos[sel] = interpolate_positions(knots, positions[first:last + 1], out_t[sel])
            quat[sel] = interpolate_rotations(knots, rotations[first:last + 1], out_t[sel]).as_quat()
    return pos, Rotation.from_quat(quat), gap
