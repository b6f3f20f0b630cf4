"""Tracker signals: head and wrist poses, and the AvatarPoser input features.

Layout per frame, as the original AvatarPoser ``prepare_data.py`` builds it
(3 trackers in the order head 15, left wrist 20, right wrist 21; a 4th, the
pelvis 0, for the 4-input variant):

=========  =====================================================  ====  ====
slice      what                                                   3 in  4 in
=========  =====================================================  ====  ====
rot        6D global rotation, per tracker                        18    24
rot vel    6D of R(t-1)^T R(t), per tracker                       18    24
pos        world position [m], per tracker                        9     12
pos delta  p(t) - p(t-1) [m], per tracker, not scaled by fps      9     12
=========  =====================================================  ====  ====

Frame 0 has no previous frame, so features of a T-frame motion cover frames
1..T-1 (T-1 rows), exactly as the original code drops the first frame.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from ..atomic import atomic_path, write_text
from ..data.motion import Motion
from ..data.npz import read_npz_headers
from ..errors import AvatarPoserError
from ..geometry.rotations import matrix_to_quaternion_np, matrix_to_rot6d, quaternion_to_matrix_np
from ..geometry.skeleton import (FPS_RANGE, JOINT_NAMES, MAX_FRAMES, MAX_POSITION, MAX_ROOT_SPEED, TRACKED_JOINTS,
                                 TRACKED_JOINTS_WITH_PELVIS, InputError, clip_text)

FEATURE_DIM = {3: 54, 4: 72}


@dataclasses.dataclass(frozen=True)
class FeatureSlices:
    """Where each part of a (...,18K) feature row lies (the layout table above), for K trackers.

    Attributes:
        num_inputs: K, the trackers (3 or 4), ordered as ``tracked_joints(K)`` (head first).
        rotation: the 6K entries of 6D global rotations, tracker after tracker.
        rotation_velocity: the 6K entries of 6D ``R(t-1)^T R(t)``.
        position: the 3K entries of world positions [m].
        position_delta: the 3K entries of ``p(t) - p(t-1)`` [m].
    """

    num_inputs: int
    rotation: slice
    rotation_velocity: slice
    position: slice
    position_delta: slice

    def tracker_rotation(self, tracker: int) -> slice:
        """The 6D global rotation of tracker ``tracker`` (0 = head)."""
        return _sub(self.rotation, 6, tracker, self.num_inputs)

    def tracker_position(self, tracker: int) -> slice:
        """The world position [m] (3) of tracker ``tracker`` (0 = head)."""
        return _sub(self.position, 3, tracker, self.num_inputs)


def _sub(part: slice, width: int, tracker: int, num_inputs: int) -> slice:
    if not 0 <= tracker < num_inputs:
        raise AvatarPoserError(f"tracker must be in 0..{num_inputs - 1}, got {tracker}")
    return slice(part.start + width * tracker, part.start + width * (tracker + 1))


def feature_slices(num_inputs: int) -> FeatureSlices:
    """The :class:`FeatureSlices` of a ``num_inputs``-tracker feature row (3 or 4)."""
    if num_inputs not in FEATURE_DIM:
        raise AvatarPoserError(f"num_inputs must be 3 or 4, got {num_inputs}")
    k = num_inputs
    return FeatureSlices(k, slice(0, 6 * k), slice(6 * k, 12 * k), slice(12 * k, 15 * k), slice(15 * k, 18 * k))


def num_inputs_of(feature_dim: int) -> int:
    """The tracker count K of features of width ``feature_dim`` (54 -> 3, 72 -> 4)."""
    for k, dim in FEATURE_DIM.items():
        if dim == feature_dim:
            return k
    raise AvatarPoserError(f"features have {feature_dim} entries per frame; expected one of "
                           + ", ".join(f"{d} ({k} trackers)" for k, d in FEATURE_DIM.items()))


def tracked_joints(num_inputs: int) -> tuple[int, ...]:
    """SMPL joint indices of the trackers for 3 (head, wrists) or 4 (+pelvis) inputs."""
    if num_inputs == 3:
        return TRACKED_JOINTS
    if num_inputs == 4:
        return TRACKED_JOINTS_WITH_PELVIS
    raise AvatarPoserError(f"num_inputs must be 3 or 4, got {num_inputs}")


@dataclasses.dataclass
class TrackerSignals:
    """Global tracker poses over time.

    Attributes:
        rotations: (T,K,3,3) global rotation of each tracked joint (body frame -> world).
        positions: (T,K,3) [m] world positions.
        joints: the K SMPL joint indices tracked.
        fps: frames per second: the nominal rate when ``times`` is given.
        times: (T,) [s] timestamps, finite and strictly increasing, or None for
            uniform frames ``arange(T) / fps``.
        missing: (T,K) bool, True where a tracker was lost (its rotation and
            position are NaN there), or None when every value is present. Only
            ``load_tracker_log(..., allow_missing=True)`` makes such signals; the
            network needs them resampled first (``resample.resample_tracker_signals``
            fills and flags them).
    """

    rotations: np.ndarray
    positions: np.ndarray
    joints: tuple[int, ...]
    fps: float
    times: np.ndarray | None = None
    missing: np.ndarray | None = None

    def __post_init__(self):
        t, k = self.positions.shape[:2]
        if self.rotations.shape != (t, k, 3, 3) or self.positions.shape != (t, k, 3) or len(self.joints) != k:
            raise AvatarPoserError(f"TrackerSignals: inconsistent shapes rotations {self.rotations.shape}, "
                                   f"positions {self.positions.shape}, joints {self.joints}")
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise AvatarPoserError(f"TrackerSignals: fps must be a finite rate > 0, got {self.fps}")
        if self.times is not None:
            self.times = np.asarray(self.times, dtype=np.float64)
            _check_times(self.times, t, "TrackerSignals")
        if self.missing is not None:
            self.missing = np.asarray(self.missing)
            if self.missing.shape != (t, k) or self.missing.dtype != bool:
                raise AvatarPoserError(f"TrackerSignals: missing must be a ({t}, {k}) bool array, "
                                       f"got {self.missing.dtype} {self.missing.shape}")
        bad = ~(np.isfinite(self.rotations).all((-1, -2)) & np.isfinite(self.positions).all(-1))  # (T,K)
        if self.missing is not None:
            bad &= ~self.missing
        bad = bad.any(-1)
        if bad.any():
            raise AvatarPoserError(f"TrackerSignals: NaN or inf tracker values at frames "
                                   f"{np.flatnonzero(bad)[:10].tolist()}")
        present = self.rotations if self.missing is None else np.where(self.missing[..., None, None], np.eye(3),
                                                                         self.rotations)
        skewed = np.flatnonzero(~is_rotation(present).all(-1))
        if skewed.size:
            raise AvatarPoserError(f"TrackerSignals: tracker rotations are not rotation matrices (orthonormal, det +1; "
                                   f"scaled or mirrored?) at frames {skewed[:10].tolist()}")

    @classmethod
    def from_motion(cls, motion: Motion, num_inputs: int = 3) -> "TrackerSignals":
        """Head and wrist (and pelvis) global poses of ``motion`` through FK."""
        joints = tracked_joints(num_inputs)
        pos, rot = motion.forward_kinematics()
        return cls(rot[:, list(joints)], pos[:, list(joints)], joints, motion.fps)

    def index(self, *joints: int) -> int | list[int]:
        """Where SMPL ``joints`` are among the tracked ones: an int for one joint, a list for several.
        ValueError naming the joint and what is tracked if one is not."""
        where = []
        for joint in joints:
            if joint not in self.joints:
                name = JOINT_NAMES[joint] if 0 <= joint < len(JOINT_NAMES) else "not an SMPL-22 joint"
                raise AvatarPoserError(f"tracker signals lack SMPL joint {joint} ({name}); they track joints "
                                       f"{tuple(self.joints)}")
            where.append(list(self.joints).index(joint))
        return where[0] if len(joints) == 1 else where

    def frame_times(self) -> np.ndarray:
        """(T,) [s] the timestamp of each frame: ``times``, else ``arange(T) / fps``."""
        if self.times is not None:
            return self.times.copy()
        return np.arange(len(self.positions)) / self.fps


ROTATION_TOLERANCE = 1e-4  # |R^T R - I| and |det R - 1| beyond this: not a rotation


def is_rotation(matrices: np.ndarray) -> np.ndarray:
    """(...,3,3) -> (...) bool: orthonormal with determinant +1, to ``ROTATION_TOLERANCE``."""
    m = np.asarray(matrices, dtype=np.float64)
    gram = np.swapaxes(m, -1, -2) @ m
    return (np.abs(gram - np.eye(3)).max((-1, -2)) <= ROTATION_TOLERANCE) & \
        (np.abs(np.linalg.det(m) - 1.0) <= ROTATION_TOLERANCE)


def nominal_fps(times: np.ndarray) -> float:
    """Nominal rate [Hz] of (T,) increasing timestamps [s], T >= 2, to 0.001 Hz.

    1 / the median frame interval, refined by averaging the intervals within
    +-50 % of that median: jitter averages out, while gaps and dropped frames do
    not count. Where no interval is that close (two intervals, one over 3 times the
    other: their median lies between them), the median alone.
    """
    dt = np.diff(np.asarray(times, dtype=np.float64))
    median = np.median(dt)
    near = dt[np.abs(dt - median) <= 0.5 * median]
    return float(np.round(1.0 / (near.mean() if near.size else median), 3))


def _check_times(times: np.ndarray, num_frames: int, where: str, error=ValueError) -> None:
    """Raise ``error`` unless ``times`` is (num_frames,) finite and strictly increasing."""
    if times.shape != (num_frames,):
        raise error(f"{where}: time must have shape ({num_frames},) to match the frames, got {times.shape}")
    bad = np.flatnonzero(~np.isfinite(times))
    if bad.size:
        raise error(f"{where}: time is NaN or inf at frames {bad[:10].tolist()}")
    back = np.flatnonzero(np.diff(times) <= 0)
    if back.size:
        f = int(back[0]) + 1
        raise error(f"{where}: time must strictly increase; frame {f} has {times[f]:.9g} s after {times[f - 1]:.9g} s")


def tracker_features(rotations: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
    """AvatarPoser input features from tracker poses.

    Args:
        rotations: (...,T,K,3,3) global tracker rotations.
        positions: (...,T,K,3) [m] world tracker positions.

    Returns:
        (...,T-1,18K) features for frames 1..T-1 in the layout of the module docstring.
    """
    rot_vel = rotations[..., :-1, :, :, :].transpose(-1, -2) @ rotations[..., 1:, :, :, :]
    lead = rotations.shape[:-4]
    n = rotations.shape[-4] - 1
    return torch.cat([
        matrix_to_rot6d(rotations[..., 1:, :, :, :]).reshape(*lead, n, -1),
        matrix_to_rot6d(rot_vel).reshape(*lead, n, -1),
        positions[..., 1:, :, :].reshape(*lead, n, -1),
        (positions[..., 1:, :, :] - positions[..., :-1, :, :]).reshape(*lead, n, -1),
    ], -1)


def motion_features(motion: Motion, num_inputs: int = 3) -> np.ndarray:
    """(T-1, 54 or 72) float32 AvatarPoser input of ``motion`` (frames 1..T-1)."""
    sig = TrackerSignals.from_motion(motion, num_inputs)
    return tracker_features(torch.as_tensor(sig.rotations), torch.as_tensor(sig.positions)).float().numpy()


# ------------------------------------------------------------ tracker logs ---
# A headset log gives, per frame, the world pose (z-up, metres) of the SMPL head
# joint and both wrist joints (device-to-joint offsets applied by the user), as
# position xyz and quaternion wxyz, at any rate (docs/tracker_logs.md). Two layouts:
#   .npz: positions (T,K,3), quaternions (T,K,4) wxyz, joints (K,) SMPL indices, and
#         time (T,) [s] (any rate) or fps (uniform frames from t = 0), or both.
#   .csv: a header "time,head_px,head_py,head_pz,head_qw,head_qx,head_qy,head_qz,
#         left_wrist_px,...,right_wrist_qz" (SMPL joint names), time in seconds.

_POSE_FIELDS = ("px", "py", "pz", "qw", "qx", "qy", "qz")
_MIN_QUAT_NORM, _MAX_QUAT_NORM = 1e-6, 1e3  # quaternions are normalised; norms outside this are garbage
MAX_CSV_BYTES = 1 << 29  # [bytes] 512 MiB: a MAX_FRAMES-row log of 4 trackers is about 330 MB as written here
_CSV_CHUNK_ROWS = 1 << 16  # CSV rows parsed at a time
_SPEED_CHECKED = (TRACKED_JOINTS[0], 0)  # head and pelvis: their speed is the body's (MAX_ROOT_SPEED); wrists swing


class TrackerLogError(InputError):
    """A tracker log that cannot be read; the message names the file and the problem (capped in length)."""


def save_tracker_log(signals: TrackerSignals, path) -> None:
    """Write ``signals`` as a tracker log (.npz or .csv by suffix), atomically.

    The CSV time column is ``signals.frame_times()``; the .npz gets ``fps`` and,
    when ``signals.times`` is set, ``time``. Missing trackers are written as NaN.
    """
    path = Path(path)
    missing = signals.missing if signals.missing is not None else np.zeros(signals.positions.shape[:2], bool)
    quat = matrix_to_quaternion_np(np.where(missing[..., None, None], np.eye(3), signals.rotations))
    quat[missing] = np.nan
    if path.suffix == ".npz":
        extra = {} if signals.times is None else {"time": signals.times}
        with atomic_path(path) as tmp:
            np.savez(tmp, positions=signals.positions, quaternions=quat, joints=np.array(signals.joints),
                     fps=np.float64(signals.fps), **extra)
    elif path.suffix == ".csv":
        header = ["time"] + [f"{JOINT_NAMES[j]}_{f}" for j in signals.joints for f in _POSE_FIELDS]
        values = np.concatenate([signals.positions, quat], -1).reshape(len(quat), -1)
        lines = [",".join([f"{t:.12g}"] + [f"{v:.7g}" for v in row]) for t, row in zip(signals.frame_times(), values)]
        write_text(path, ",".join(header) + "\n" + "\n".join(lines) + "\n")
    else:
        raise TrackerLogError(f"{path}: tracker logs must end in .npz or .csv")


def load_tracker_log(path, num_inputs: int = 3, *, allow_missing: bool = False) -> TrackerSignals:
    """Read a tracker log (.npz or .csv, see above) at any rate into :class:`TrackerSignals`.

    The trackers of a ``num_inputs`` model (head, left wrist, right wrist[, pelvis])
    are picked by SMPL joint. The log's timestamps become ``times`` (CSV ``time``
    column, .npz ``time`` key; a .npz with ``fps`` only has ``times=None``) and
    ``fps`` their nominal rate (:func:`nominal_fps`). Quaternions are normalised.

    Args:
        path: the .npz or .csv log.
        num_inputs: 3 or 4 trackers.
        allow_missing: keep frames where a tracker is NaN (a lost tracker, e.g. for
            the stream replayer) and mark them in ``missing``; by default they are
            an error, as an offline log should be complete. inf is always an error.

    Raises:
        TrackerLogError naming the file and the problem: not UTF-8 (line and byte
        given), not a readable .npz (truncated, not a zip, pickled or object data,
        which is never unpickled), empty, duplicate CSV columns, missing keys or
        columns, bad shapes or dtypes, joints not 1-d SMPL indices, time NaN/inf or
        not strictly increasing, fps <= 0 or not finite, fewer than 2 or more than
        ``MAX_FRAMES`` frames (a .npz's sizes are checked from its headers before loading;
        a CSV over ``MAX_CSV_BYTES`` is not read), NaN or inf values, positions beyond
        ``MAX_POSITION`` m, zero or huge quaternions, a head (or pelvis) tracker moving
        faster than ``MAX_ROOT_SPEED`` m/s between frames (the frames are named).
    """
    path = Path(path)
    if not path.is_file():
        raise TrackerLogError(f"{path}: no such tracker log")
    want = tracked_joints(num_inputs)
    suffix = path.suffix.lower()
    if suffix == ".npz":
        pos, quat, joints, fps, times = _read_npz(path)
    elif suffix == ".csv":
        pos, quat, times = _read_csv(path, want)
        joints, fps = list(want), None
    else:
        raise TrackerLogError(f"{path}: tracker logs must end in .npz or .csv")
    return _log_signals(path, pos, quat, joints, fps, times, want, allow_missing)


def _read_csv(path: Path, want: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """positions (T,K,3), quaternions (T,K,4) of the ``want`` trackers and time (T,) of a CSV log."""
    size = path.stat().st_size
    if size > MAX_CSV_BYTES:
        raise TrackerLogError(f"{path}: {size / 2**20:.3g} MiB, over the {MAX_CSV_BYTES / 2**20:.3g} MiB cap on a "
                              f"CSV tracker log ({MAX_FRAMES} frames at most)")
    data = path.read_bytes()
    if not data.strip():
        raise TrackerLogError(f"{path}: empty file")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise TrackerLogError(f"{path}: not UTF-8 text: byte 0x{data[exc.start]:02x} on line {line} "
                              f"(byte offset {exc.start})") from None
    lines = text.splitlines()
    header = [h.strip() for h in lines[0].split(",")]
    dupes = sorted({h for h in header if header.count(h) > 1})
    if dupes:
        raise TrackerLogError(f"{path}: duplicate columns {dupes} in the header")
    if "time" not in header:
        raise TrackerLogError(f"{path}: the first line must be a header with a 'time' column, "
                              f"got {clip_text(repr(lines[0]), 80)}")
    cols = []
    for j in want:
        names = [f"{JOINT_NAMES[j]}_{f}" for f in _POSE_FIELDS]
        absent = [n for n in names if n not in header]
        if absent:
            raise TrackerLogError(f"{path}: missing columns {absent}")
        cols.append([header.index(n) for n in names])
    line_numbers = [number for number, line in enumerate(lines[1:], 2) if line.strip()]
    if len(line_numbers) > MAX_FRAMES:
        raise TrackerLogError(f"{path}: {len(line_numbers)} rows, over the {MAX_FRAMES} frame cap")
    if len(line_numbers) < 2:
        raise TrackerLogError(f"{path}: need at least 2 frames, got {len(line_numbers)}")
    table, column = np.empty((len(line_numbers), len(header))), header.index("time")
    for start in range(0, len(line_numbers), _CSV_CHUNK_ROWS):  # in chunks: time running backwards stops it early
        numbers = line_numbers[start:start + _CSV_CHUNK_ROWS]
        table[start:start + len(numbers)] = _parse_rows(path, [lines[n - 1] for n in numbers], numbers, header)
        done = table[max(start - 1, 0):start + len(numbers), column]
        finite = np.isfinite(done)
        back = np.flatnonzero((np.diff(done) <= 0) & finite[1:] & finite[:-1])  # NaN and inf: named below
        if back.size:
            i = max(start - 1, 0) + int(back[0]) + 1
            raise TrackerLogError(f"{path}: line {line_numbers[i]}: time {table[i, column]:.9g} s does not increase "
                                  f"(previous row {table[i - 1, column]:.9g} s); time must strictly increase")
    times = table[:, column]
    bad = np.flatnonzero(~np.isfinite(times))
    if bad.size:
        raise TrackerLogError(f"{path}: line {line_numbers[bad[0]]}: time is {times[bad[0]]} "
                              f"({bad.size} rows with NaN or inf time)")
    values = table[:, np.array(cols)]  # (T,K,7)
    return values[..., :3], values[..., 3:], times


def _parse_rows(path: Path, rows: list[str], line_numbers: list[int], header: list[str]) -> np.ndarray:
    """(T, columns) float64 values of the CSV ``rows`` (``line_numbers`` in the file), as ``float()`` reads them.

    numpy's C parser reads the common case fast; any row it cannot read (and the few spellings it
    reads differently from Python's ``float``: underscores, non-ASCII digits) goes through the
    row-by-row reader, which names the line and column of the problem.
    """
    if all(r.isascii() and "_" not in r for r in rows):
        try:
            table = np.loadtxt(rows, delimiter=",", comments=None, ndmin=2, dtype=np.float64)
        except ValueError:
            table = None
        if table is not None and table.shape == (len(rows), len(header)):
            return table
    values_of = []
    for number, line in zip(line_numbers, rows):
        values = line.split(",")
        if len(values) != len(header):
            raise TrackerLogError(f"{path}: line {number} has {len(values)} values, "
                                  f"the header has {len(header)} columns")
        try:
            values_of.append([float(v) for v in values])
        except ValueError:
            col = next(i for i, v in enumerate(values) if not _is_float(v))
            value, column = clip_text(repr(values[col].strip()), 60), clip_text(repr(header[col]), 60)
            raise TrackerLogError(f"{path}: line {number}: non-numeric value {value} in column {column}") from None
    return np.array(values_of, dtype=np.float64)


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _read_npz(path: Path) -> tuple[np.ndarray, np.ndarray, list[int], float | None, np.ndarray | None]:
    """positions, quaternions, joints, fps (or None) and time (or None) of a .npz log."""
    if path.stat().st_size == 0:
        raise TrackerLogError(f"{path}: empty file")
    read_npz_headers(path, TrackerLogError, allow_object=True)  # sizes from the headers, before any loading
    try:
        archive = np.load(path, allow_pickle=False)
    except Exception as exc:  # zip errors, truncated files, pickles (never loaded)
        raise TrackerLogError(f"{path}: cannot read as .npz (not a zip archive, truncated, or pickled data): "
                              f"{type(exc).__name__}: {exc}") from None
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise TrackerLogError(f"{path}: a single .npy array, not an .npz archive of positions, quaternions, joints")
    arrays = {}
    with archive as f:
        required = ["positions", "quaternions", "joints"] + ([] if "time" in f.files else ["fps"])
        missing = [k for k in required if k not in f.files]
        if missing:
            raise TrackerLogError(f"{path}: missing keys {missing} (has {sorted(f.files)}); "
                                  "a log needs positions, quaternions, joints and time or fps")
        for key in ("positions", "quaternions", "joints", "fps", "time"):
            if key not in f.files:
                continue
            try:
                arrays[key] = f[key]
            except ValueError as exc:
                if "allow_pickle" in str(exc):
                    raise TrackerLogError(f"{path}: {key!r} is an object array; logs hold numbers "
                                          "(pickled data is never loaded)") from None
                raise TrackerLogError(f"{path}: cannot read {key!r}: {exc}") from None
            except Exception as exc:  # a damaged member: CRC error, truncated data
                raise TrackerLogError(f"{path}: cannot read {key!r}: {type(exc).__name__}: {exc}") from None
    for key, a in arrays.items():
        if a.dtype.kind not in "iuf":
            raise TrackerLogError(f"{path}: {key!r} must hold real numbers, got dtype {a.dtype}")
    raw = arrays["joints"]
    if raw.ndim != 1:
        raise TrackerLogError(f"{path}: joints must be a 1-d array of K SMPL joint indices, got shape {raw.shape}")
    if raw.dtype.kind == "f" and not (np.isfinite(raw).all() and (raw == np.round(raw)).all()):
        raise TrackerLogError(f"{path}: joints must be integer SMPL indices, got {raw.tolist()}")
    joints = [int(j) for j in raw]
    if any(not 0 <= j < len(JOINT_NAMES) for j in joints) or len(set(joints)) != len(joints):
        raise TrackerLogError(f"{path}: joints must be distinct SMPL indices 0-{len(JOINT_NAMES) - 1}, got {joints}")
    fps = None
    if "fps" in arrays:
        if arrays["fps"].size != 1:
            raise TrackerLogError(f"{path}: fps must be a single number, got shape {arrays['fps'].shape}")
        fps = float(arrays["fps"].reshape(()))
        if not (np.isfinite(fps) and fps > 0):
            raise TrackerLogError(f"{path}: fps must be a finite rate > 0, got {fps}")
    pos, quat = arrays["positions"], arrays["quaternions"]
    if pos.ndim != 3 or pos.shape[1:] != (len(joints), 3) or quat.shape != (*pos.shape[:2], 4):
        raise TrackerLogError(f"{path}: positions must be (T,K,3) and quaternions (T,K,4) for K={len(joints)} joints, "
                              f"got {pos.shape}, {quat.shape}")
    times = arrays.get("time")
    if times is not None and times.ndim != 1:
        raise TrackerLogError(f"{path}: time must be a 1-d array of seconds, got shape {times.shape}")
    return pos, quat, joints, fps, times


def _check_speed(path: Path, pos: np.ndarray, present: np.ndarray, times: np.ndarray, want: tuple[int, ...]) -> None:
    """Raise TrackerLogError naming the frames where the head (or pelvis) tracker moves faster than
    ``MAX_ROOT_SPEED`` between consecutive frames where it is present (a lost stretch counts as its time)."""
    for k, joint in enumerate(want):
        if joint not in _SPEED_CHECKED:
            continue
        frames = np.flatnonzero(present[:, k])
        if frames.size < 2:
            continue
        with np.errstate(over="ignore", invalid="ignore"):
            speed = np.linalg.norm(np.diff(pos[frames, k], axis=0), axis=-1) / np.diff(times[frames])
        fast = frames[1:][~(speed <= MAX_ROOT_SPEED)]
        if fast.size:
            named = ", ".join(str(int(f)) for f in fast[:8]) + (f" and {fast.size - 8} more" if fast.size > 8 else "")
            raise TrackerLogError(f"{path}: the {JOINT_NAMES[joint]} tracker moves faster than {MAX_ROOT_SPEED:g} m/s: "
                                  f"up to {np.nanmax(speed):.4g} m/s, into frame(s) {named}; a teleport, a glitch "
                                  "or a unit error (positions are metres, time seconds)")


def _log_signals(path: Path, pos: np.ndarray, quat: np.ndarray, joints: list[int], fps: float | None,
                 times: np.ndarray | None, want: tuple[int, ...], allow_missing: bool) -> TrackerSignals:
    """Check the values read from a log and build its :class:`TrackerSignals` (``want`` trackers)."""
    if len(pos) < 2:
        raise TrackerLogError(f"{path}: need at least 2 frames, got {len(pos)}")
    if times is not None:
        times = times.astype(np.float64)
        _check_times(times, len(pos), str(path), TrackerLogError)
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            fps = nominal_fps(times)
    low, high = FPS_RANGE
    if not low <= fps <= high:
        raise TrackerLogError(f"{path}: frame rate {fps:g} Hz is outside [{low:g}, {high:g}] Hz; "
                              "time must be in seconds")
    absent = [JOINT_NAMES[j] for j in want if j not in joints]
    if absent:
        raise TrackerLogError(f"{path}: no tracker for {absent} (has {[JOINT_NAMES[j] for j in joints]})")
    pick = [joints.index(j) for j in want]
    pos, quat = pos[:, pick].astype(np.float64), quat[:, pick].astype(np.float64)
    finite = np.isfinite(pos).all(-1) & np.isfinite(quat).all(-1)  # (T,K)
    missing = np.isnan(pos).any(-1) | np.isnan(quat).any(-1)
    if not allow_missing and not finite.all():
        frames = np.flatnonzero(~finite.all(-1))
        raise TrackerLogError(f"{path}: NaN or inf tracker values at frames {frames[:10].tolist()} "
                              f"({frames.size} frames; allow_missing=True keeps NaN as lost trackers)")
    if allow_missing and (~finite & ~missing).any():
        frames = np.flatnonzero((~finite & ~missing).any(-1))
        raise TrackerLogError(f"{path}: inf tracker values at frames {frames[:10].tolist()} (NaN marks a lost tracker)")
    present = ~missing
    far = present & (np.abs(np.where(present[..., None], pos, 0.0)) > MAX_POSITION).any(-1)
    if far.any():
        f, k = np.argwhere(far)[0]
        raise TrackerLogError(f"{path}: {JOINT_NAMES[want[k]]} position {pos[f, k].tolist()} at frame {f} is beyond "
                              f"{MAX_POSITION:g} m; positions are metres in the world frame")
    with np.errstate(over="ignore", invalid="ignore"):
        norms = np.linalg.norm(np.where(present[..., None], quat, 1.0), axis=-1)
    for bad, what in ((present & (norms < _MIN_QUAT_NORM), "zero-length quaternion"),
                      (present & ~(norms <= _MAX_QUAT_NORM), "quaternion of norm > 1e3")):
        if bad.any():
            f, k = np.argwhere(bad)[0]
            raise TrackerLogError(f"{path}: {what} at frame {f} ({JOINT_NAMES[want[k]]}); "
                                  "expected unit quaternions wxyz")
    _check_speed(path, pos, present, times if times is not None else np.arange(len(pos)) / fps, want)
    unit = np.where(present[..., None], quat / np.where(present, norms, 1.0)[..., None], [1.0, 0.0, 0.0, 0.0])
    rot = quaternion_to_matrix_np(unit)
    rot[missing], pos[missing] = np.nan, np.nan
    try:
        return TrackerSignals(rot, pos, want, fps, times=times, missing=missing if missing.any() else None)
    except ValueError as exc:
        raise TrackerLogError(f"{path}: {exc}") from None
