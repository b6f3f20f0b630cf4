"""AMASS motion files and the AvatarPoser evaluation protocols.

An AMASS ``.npz`` holds ``poses`` (T,156) SMPL-H, (T,165) SMPL-X or (T,72) SMPL
axis-angle [rad] with the global orientation first, ``trans`` (T,3) [m],
``betas``, ``gender`` and ``mocap_framerate`` (``mocap_frame_rate`` in the
SMPL-X release). The world is z-up, and SMPL's root rotates about the rest
pelvis, so the pelvis is at ``rest_pelvis + trans``: exactly :class:`Motion`'s
semantics. Joints 0-21 (the first 66 pose values) are kept.

Protocols (Jiang et al., AvatarPoser, ECCV 2022):

* protocol 1: CMU, BMLrub (``BioMotionLab_NTroje``) and HDM05 (``MPI_HDM05``),
  each split at random 90 % / 10 % into train / test; the paper's lists are
  ``data_split/<subset>/{train,test}_split.txt`` in the official code, one AMASS
  path per line (:func:`read_split_list`; build with ``data build
  train_split.txt --test-sources test_split.txt --amass-root DIR``);
* cross-dataset: train on some subsets, test on a held-out one
  (:func:`cross_dataset_split`).
"""
from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np

from ..errors import AvatarPoserError
from ..geometry.skeleton import MAX_JOINT_FRAMES, NUM_JOINTS, Skeleton
from .body_model import BodyModelError, body_model_path, load_body_model
from .motion import Motion, MotionFileError
from .npz import NpyHeader, _short, read_npz_headers

POSE_WIDTHS = {72: "SMPL", 156: "SMPL-H", 165: "SMPL-X"}
_FPS_KEYS = ("mocap_framerate", "mocap_frame_rate")
MAX_SMALL_ARRAY_BYTES = 1 << 16  # [bytes] frame rate, betas (SMPL-X has 300 at most) and gender: 64 KiB each


class AmassFileError(MotionFileError):
    """An AMASS file that is missing, unreadable or has no motion (e.g. a ``shape.npz``)."""


def _gender(value) -> str:
    value = value.item() if isinstance(value, np.ndarray) else value
    if isinstance(value, bytes):
        value = value.decode("utf-8", "replace")
    return str(value).strip().lower()


def load_amass(path: str | Path, body_model_dir: str | Path | None = None) -> Motion:
    """Read an AMASS ``.npz`` as a :class:`Motion` at its capture frame rate.

    Args:
        path: the AMASS file.
        body_model_dir: SMPL-H models as ``DIR/{male,female,neutral}/model.npz``.
            With it the skeleton is the subject's own (``betas``, ``gender``);
            without it the neutral mean-shape skeleton is used, with a warning.

    Raises:
        AmassFileError naming the file and the problem. Sizes are checked from the arrays' headers
        before anything is loaded: at most ``MAX_JOINT_FRAMES`` frames x joints in ``poses``
        (:mod:`avatarposer.data.npz` for the caps on every array).
    """
    path = Path(path)
    if not path.is_file():
        raise AmassFileError(f"{path}: no such AMASS file")
    headers = read_npz_headers(path, AmassFileError)
    try:
        with np.load(path, allow_pickle=False) as f:
            keys = set(f.files)
            if "poses" not in keys and "betas" in keys:
                raise AmassFileError(f"{path}: a body shape file (betas only), not a motion")
            fps_key = next((k for k in _FPS_KEYS if k in keys), None)
            missing = [k for k in ("poses", "trans") if k not in keys] + ([] if fps_key else [" or ".join(_FPS_KEYS)])
            if missing:
                raise AmassFileError(f"{path}: not an AMASS motion file, missing keys {missing} (has {sorted(keys)})")
            _check_sizes(path, headers, fps_key)
            raw = {k: f[k] for k in ("poses", "trans", fps_key, "betas", "gender") if k in keys}
    except AmassFileError:
        raise
    except Exception as exc:  # zip errors, truncated files, object arrays (never unpickled)
        raise AmassFileError(f"{path}: cannot read as an AMASS .npz ({type(exc).__name__}: {exc})") from None
    bad = {k: str(v.dtype) for k, v in raw.items() if k != "gender" and v.dtype.kind not in "iuf"}
    if bad:
        raise AmassFileError(f"{path}: {', '.join(bad)} must hold real numbers, got dtypes {bad}")
    if raw[fps_key].size != 1:
        raise AmassFileError(f"{path}: {fps_key} must be a single number, got shape {raw[fps_key].shape}")
    if "gender" in raw and (raw["gender"].dtype.kind not in "US" or raw["gender"].size != 1):
        raise AmassFileError(f"{path}: gender must be a single string, got dtype {raw['gender'].dtype} "
                             f"shape {raw['gender'].shape}")
    poses, trans = raw["poses"], raw["trans"]
    if poses.ndim != 2 or poses.shape[1] not in POSE_WIDTHS:
        raise AmassFileError(f"{path}: poses must have shape (T, 72|156|165) (SMPL, SMPL-H, SMPL-X), got {poses.shape}")
    if trans.shape != (poses.shape[0], 3):
        raise AmassFileError(f"{path}: trans must have shape ({poses.shape[0]}, 3) to match poses, got {trans.shape}")
    poses, trans = poses[:, : NUM_JOINTS * 3].astype(np.float64), trans.astype(np.float64)  # the body joints only
    fps = float(raw[fps_key].reshape(()))
    betas = raw["betas"].astype(np.float64).reshape(-1) if "betas" in raw else None
    gender = _gender(raw["gender"].reshape(())) if "gender" in raw else "neutral"
    skeleton = subject_skeleton(betas, gender, body_model_dir, where=path)
    try:
        return Motion(poses.reshape(-1, NUM_JOINTS, 3), trans, skeleton.rest_joints, fps, str(path)).check_plausible()
    except MotionFileError as exc:  # shapes, NaN, ranges; a root over 30 m/s (Motion.check_plausible)
        raise AmassFileError(str(exc)) from None


def _check_sizes(path: Path, headers: dict[str, NpyHeader], fps_key: str) -> None:
    """Refuse, from the headers, poses over ``MAX_JOINT_FRAMES`` frames x joints and oversized small arrays."""
    poses = headers.get("poses")
    if poses is not None and math.prod(poses.shape) // 3 > MAX_JOINT_FRAMES:
        raise AmassFileError(f"{path}: poses of shape {_short(poses.shape)} hold {math.prod(poses.shape) // 3} "
                             f"frames x joints, over the {MAX_JOINT_FRAMES} cap (split the capture)")
    for key in (fps_key, "betas", "gender"):
        if key in headers and headers[key].nbytes > MAX_SMALL_ARRAY_BYTES:
            raise AmassFileError(f"{path}: {key} declares {headers[key].nbytes} bytes "
                                 f"(shape {_short(headers[key].shape)}); at most {MAX_SMALL_ARRAY_BYTES}")


def subject_skeleton(betas, gender: str, body_model_dir: str | Path | None, where: str | Path = "") -> Skeleton:
    """The subject's SMPL-22 skeleton from ``body_model_dir`` (betas, gender), else neutral with a warning."""
    if body_model_dir is None:
        warnings.warn(f"{where}: no body model folder given; using the neutral mean-shape skeleton, "
                      "not the subject's own (pass the SMPL-H model folder for per-subject bones)", stacklevel=3)
        return Skeleton.neutral()
    gender = gender if gender in ("male", "female", "neutral") else "neutral"
    try:
        return load_body_model(body_model_path(body_model_dir, gender)).skeleton(betas)
    except BodyModelError as exc:  # a bad model file, or betas giving no body
        raise AmassFileError(f"{where}: {exc}") from None


def read_split_list(path: str | Path, amass_root: str | Path | None = None) -> list[Path]:
    """AMASS files listed in a split file, one per line; ``#`` comments and blank lines ignored.

    Relative lines are resolved against ``amass_root`` (else the list's folder).
    Absolute lines that do not exist (lists written on another machine, such as
    the official ``data_split`` files) are re-rooted: the shortest tail of the
    line that exists under ``amass_root`` is used, else the line is kept as is
    so the caller reports the missing file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such split list")
    root = Path(amass_root) if amass_root is not None else path.parent
    out = []
    for line in path.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        entry = Path(line)
        if not entry.is_absolute():
            out.append(root / entry)
        elif entry.exists() or amass_root is None:
            out.append(entry)
        else:
            parts = entry.parts[1:]
            tails = (root.joinpath(*parts[k:]) for k in range(len(parts) - 1, -1, -1))
            out.append(next((t for t in tails if t.exists()), entry))
    return out


def subset_files(amass_root: str | Path, subset: str) -> list[Path]:
    """Sorted motion ``.npz`` files of one AMASS subset folder (``shape.npz`` excluded)."""
    folder = Path(amass_root) / subset
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such AMASS subset folder")
    return sorted(p for p in folder.rglob("*.npz") if p.name != "shape.npz")


def cross_dataset_split(amass_root: str | Path, train_subsets, test_subsets) -> tuple[list[Path], list[Path]]:
    """Cross-dataset protocol: all files of ``train_subsets`` for training, of ``test_subsets`` for testing."""
    train_subsets, test_subsets = list(train_subsets), list(test_subsets)
    overlap = set(train_subsets) & set(test_subsets)
    if overlap:
        raise AvatarPoserError(f"subsets {sorted(overlap)} are both train and test subsets")
    train = [p for s in train_subsets for p in subset_files(amass_root, s)]
    test = [p for s in test_subsets for p in subset_files(amass_root, s)]
    return train, test


def is_amass_file(path: str | Path) -> bool:
    """Whether ``path`` is an ``.npz`` with AMASS motion keys (``poses``, ``trans``, a frame rate)."""
    try:
        with np.load(path, allow_pickle=False) as f:
            keys = set(f.files)
    except Exception:
        return False
    return {"poses", "trans"} <= keys and any(k in keys for k in _FPS_KEYS)
