"""The ``Motion`` dataclass: an SMPL-22 motion with AMASS semantics, and its ``.npz`` file.

File keys: ``poses`` (T,22,3) local axis-angle [rad], root first; ``trans`` (T,3)
[m] pelvis world position minus rest pelvis (z-up world); ``rest_joints`` (22,3)
[m] body frame; ``fps``; ``source`` (a string saying where it came from).
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..atomic import atomic_path
from ..geometry.fk import forward_kinematics_np
from ..geometry.rotations import axis_angle_to_matrix_np
from ..geometry.skeleton import (FPS_RANGE, MAX_FRAMES, MAX_POSITION, MAX_RESAMPLE_RATIO, MAX_REST_COORD,
                                 MAX_ROTVEC_NORM, NUM_JOINTS, InputError, Skeleton, check_rest_plausible,
                                 check_root_speed)
from ..geometry.splines import interpolate_positions, interpolate_rotations
from .npz import read_npz_headers

DEFAULT_FPS = 60.0
_KEYS = ("poses", "trans", "rest_joints", "fps", "source")


class MotionFileError(InputError):
    """A motion file or array that is malformed or not a plausible body; the message names the file and the
    problem (at most ``errors.MAX_MESSAGE_CHARS`` characters)."""


def _real_array(value, name: str, where: str) -> np.ndarray:
    """``value`` as a float64 array; raises :class:`MotionFileError` unless it holds real numbers.

    Bools, strings, Python objects and complex numbers are refused, not cast.
    """
    try:
        raw = np.asarray(value)
    except (ValueError, TypeError) as exc:  # ragged nesting
        raise MotionFileError(f"{where}: {name} must be an array of numbers ({exc})") from None
    if raw.dtype.kind not in "iuf":
        raise MotionFileError(f"{where}: {name} must hold real numbers, got dtype {raw.dtype}")
    return raw.astype(np.float64)


@dataclasses.dataclass
class Motion:
    """An SMPL-22 motion.

    Attributes:
        poses: (T,22,3) local axis-angle [rad]; joint 0 is the global orientation.
        trans: (T,3) [m] pelvis world position minus ``rest_joints[0]``.
        rest_joints: (22,3) [m] rest joints in the SMPL body frame.
        fps: frames per second.
        source: provenance, e.g. the BVH path it was retargeted from.
    """

    poses: np.ndarray
    trans: np.ndarray
    rest_joints: np.ndarray
    fps: float
    source: str = ""

    def __post_init__(self):
        self.source = str(self.source)
        self._coerce(self.source or "motion")

    def _coerce(self, where: str) -> None:
        """Convert the fields to float64 arrays and a float fps, then :meth:`validate` naming ``where``."""
        for name in ("poses", "trans", "rest_joints"):
            setattr(self, name, _real_array(getattr(self, name), name, where))
        fps = _real_array(self.fps, "fps", where)
        if fps.size != 1:
            raise MotionFileError(f"{where}: fps must be a single number, got shape {fps.shape}")
        self.fps = float(fps.reshape(()))
        self.validate(where)

    def validate(self, where: str | None = None) -> None:
        """Check shapes, finiteness, physical ranges and fps; raise :class:`MotionFileError` naming ``where``.

        Ranges (``skeleton``): rotation vectors up to ``MAX_ROTVEC_NORM`` rad, trans up to
        ``MAX_POSITION`` m, rest joints up to ``MAX_REST_COORD`` m, fps in ``FPS_RANGE``.
        """
        where = where or self.source or "motion"
        if self.poses.ndim != 3 or self.poses.shape[1:] != (NUM_JOINTS, 3):
            raise MotionFileError(f"{where}: poses must have shape (T, 22, 3), got {self.poses.shape}")
        t = self.poses.shape[0]
        if t < 1:
            raise MotionFileError(f"{where}: motion has no frames")
        if self.trans.shape != (t, 3):
            raise MotionFileError(f"{where}: trans must have shape ({t}, 3) to match poses, got {self.trans.shape}")
        if self.rest_joints.shape != (NUM_JOINTS, 3):
            raise MotionFileError(f"{where}: rest_joints must have shape (22, 3), got {self.rest_joints.shape}")
        for name in ("poses", "trans", "rest_joints"):
            bad = ~np.isfinite(getattr(self, name))
            if bad.any():
                frame = int(np.argwhere(bad)[0][0])
                raise MotionFileError(f"{where}: {name} contains NaN or inf (first at index {frame})")
        with np.errstate(over="ignore"):
            angle = np.sqrt(np.einsum("...i,...i", self.poses, self.poses))  # no (T, 22, 3) temporary (0.5 GB at 1e6)
        for name, bad, limit, unit in (("poses", angle > MAX_ROTVEC_NORM, MAX_ROTVEC_NORM, "rad rotation vectors"),
                                       ("trans", np.abs(self.trans) > MAX_POSITION, MAX_POSITION, "m"),
                                       ("rest_joints", np.abs(self.rest_joints) > MAX_REST_COORD, MAX_REST_COORD, "m")):
            if bad.any():
                index = int(np.argwhere(bad)[0][0])
                raise MotionFileError(f"{where}: {name} beyond {limit:g} {unit} (first at index {index}); "
                                      "a unit or parse error")
        low, high = FPS_RANGE
        if not (np.isfinite(self.fps) and low <= self.fps <= high):
            raise MotionFileError(f"{where}: fps must be in [{low:g}, {high:g}], got {self.fps}")

    def check_plausible(self, where: str | None = None, scale: float = 1.0) -> "Motion":
        """Refuse a physically absurd motion with :class:`MotionFileError` naming ``where``; returns ``self``.

        The rest skeleton must be a plausible standing body (``skeleton.check_rest_plausible``: upright,
        bones and height in range) and the root must stay under ``skeleton.MAX_ROOT_SPEED`` m/s (the
        frames beyond it are named). ``scale``: the body's size over a person's, as the user states it.
        Readers (:meth:`load`, BVH import) call it; constructing a ``Motion`` checks only :meth:`validate`.
        """
        where = where or self.source or "motion"
        check_rest_plausible(self.rest_joints, where, scale, MotionFileError)
        check_root_speed(self.trans, self.fps, where, scale, MotionFileError)
        return self

    # ------------------------------------------------------------ views ---
    @property
    def num_frames(self) -> int:
        return self.poses.shape[0]

    @property
    def duration(self) -> float:
        """Length [s] = num_frames / fps."""
        return self.num_frames / self.fps

    @property
    def skeleton(self) -> Skeleton:
        return Skeleton(self.rest_joints, self.source or "motion")

    def local_rotmats(self) -> np.ndarray:
        """(T,22,3,3) local rotation matrices."""
        return axis_angle_to_matrix_np(self.poses)

    def forward_kinematics(self) -> tuple[np.ndarray, np.ndarray]:
        """World joint positions (T,22,3) [m] and global rotations (T,22,3,3)."""
        return forward_kinematics_np(self.local_rotmats(), self.trans, self.rest_joints)

    def slice(self, start: int, stop: int) -> "Motion":
        """Frames ``start:stop`` as a new Motion."""
        return dataclasses.replace(self, poses=self.poses[start:stop].copy(), trans=self.trans[start:stop].copy())

    def resample(self, fps: float = DEFAULT_FPS) -> "Motion":
        """Resample to ``fps``, C2: ``CubicSpline`` for ``trans``, ``RotationSpline`` for every joint rotation.

        The first frame is kept; the last output frame is the last one at or
        before the source's final time. Motions of fewer than 4 frames use
        linear interpolation and slerp (:mod:`avatarposer.geometry.splines`). More than ``MAX_RESAMPLE_RATIO``
        times the frame rate, or over ``MAX_FRAMES`` output frames, raises :class:`MotionFileError`.
        """
        if abs(fps - self.fps) < 1e-9:
            return dataclasses.replace(self)
        n_out = self.resampled_frames(fps)  # sizes checked before the splines run
        if self.num_frames < 2:
            return dataclasses.replace(self, fps=fps)
        t_src = np.arange(self.num_frames) / self.fps
        return self.at_times(np.minimum(np.arange(n_out) / fps, t_src[-1]), fps)

    def resampled_frames(self, fps: float) -> int:
        """Frames :meth:`resample` to ``fps`` gives; raises :class:`MotionFileError` (naming the source) for a rate
        that is not positive and finite, over ``MAX_RESAMPLE_RATIO`` times this one, or over ``MAX_FRAMES`` frames."""
        where = self.source or "motion"
        if not (np.isfinite(fps) and fps > 0):
            raise MotionFileError(f"{where}: cannot resample to {fps!r} fps")
        n_out = int(np.floor((self.num_frames - 1) / self.fps * fps + 1e-6)) + 1
        if abs(fps - self.fps) >= 1e-9 and (fps > MAX_RESAMPLE_RATIO * self.fps or n_out > MAX_FRAMES):
            raise MotionFileError(f"{where}: resampling {self.num_frames} frames at {self.fps:g} fps to {fps:g} fps "
                                  f"gives {n_out} frames; at most {MAX_RESAMPLE_RATIO:g}x the frame rate and "
                                  f"{MAX_FRAMES} frames")
        return n_out

    def at_times(self, times: np.ndarray, fps: float) -> "Motion":
        """The motion sampled at (M,) ``times`` [s] within [0, duration of frames], C2; labelled ``fps``."""
        t_src = np.arange(self.num_frames) / self.fps
        trans = interpolate_positions(t_src, self.trans, times)
        poses = np.stack([interpolate_rotations(t_src, Rotation.from_rotvec(self.poses[:, j]), times).as_rotvec()
                          for j in range(NUM_JOINTS)], 1)
        return Motion(poses, trans, self.rest_joints.copy(), fps, self.source)

    # ------------------------------------------------------------- file ---
    def save(self, path: str | os.PathLike) -> Path:
        """Write the motion to ``path`` (.npz) atomically; returns the path."""
        path = Path(path)
        if path.suffix != ".npz":
            raise MotionFileError(f"{path}: motion files must end in .npz")
        with atomic_path(path) as tmp:
            np.savez(tmp, poses=self.poses.astype(np.float32), trans=self.trans.astype(np.float32),
                     rest_joints=self.rest_joints, fps=np.float64(self.fps), source=np.str_(self.source))
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, scale: float = 1.0) -> "Motion":
        """Read a motion ``.npz``; raises :class:`MotionFileError` naming the file and problem.

        The motion must be plausible (:meth:`check_plausible`) for a body ``scale`` times a person's size
        (1: a person; another value is the user's statement, e.g. for a giant).
        """
        path = Path(path)
        if not path.is_file():
            raise MotionFileError(f"{path}: no such motion file")
        read_npz_headers(path, MotionFileError)  # shapes, dtypes and sizes from the headers, before any loading
        try:
            archive = np.load(path, allow_pickle=False)
        except Exception as exc:  # zip errors, truncated files, pickles (never loaded)
            raise MotionFileError(f"{path}: cannot read as .npz ({type(exc).__name__}: {exc})") from None
        if not isinstance(archive, np.lib.npyio.NpzFile):
            raise MotionFileError(f"{path}: a single .npy array, not an .npz archive of {', '.join(_KEYS)}")
        try:
            with archive as f:
                missing = [k for k in _KEYS if k not in f.files]
                if missing:
                    raise MotionFileError(f"{path}: not a motion file, missing keys {missing} (has {sorted(f.files)})")
                data = {k: f[k] for k in _KEYS}
        except MotionFileError:
            raise
        except Exception as exc:  # damaged members (CRC, truncated), object arrays (never unpickled)
            raise MotionFileError(f"{path}: cannot read as .npz ({type(exc).__name__}: {exc})") from None
        source = data["source"]
        if source.dtype.kind not in "US" or source.size != 1:
            raise MotionFileError(f"{path}: source must be a single string, got dtype {source.dtype} "
                                  f"shape {source.shape}")
        source = source.reshape(()).item()
        motion = cls.__new__(cls)  # checked by _coerce, whose messages then name the file, not the stored source
        for key in ("poses", "trans", "rest_joints", "fps"):
            setattr(motion, key, data[key])
        motion.source = source.decode("utf-8", "replace") if isinstance(source, bytes) else source
        motion._coerce(str(path))
        return motion.check_plausible(str(path), scale)
