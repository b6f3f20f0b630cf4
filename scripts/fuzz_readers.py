"""Fuzz campaign over every file reader: mutated files, each read in a child process with time and memory limits.

For each reader a valid seed file is written with the library's own writers (or a tiny inline fixture),
then ``--n`` mutated copies are made (byte flips, truncation, npy headers that declare huge arrays, zip
bombs, object arrays, wrong dtypes, NaN and inf, non-UTF-8 bytes, deep nesting, huge numbers, token
replacement, wrong types, physically absurd values) and read, each in a forked child with a time limit
(CPU seconds, ``RLIMIT_CPU``, so that a busy machine does not count as a hang; a wall-clock backstop of
``WALL_FACTOR`` times it catches reads that block) and an address-space limit (``RLIMIT_AS``). Every read
is classified:

* typed error: a project ``ValueError`` subclass (or ``FileNotFoundError``) whose message names the
  file and is short (the CLI prints these as one line);
* accepted: the reader returned something physically plausible;
* untyped crash: any other exception (or a typed one with a bad message), or a crashed child;
* silent garbage: accepted, but absurd (:func:`physical_problem`, the one place that judges this);
* hang or memory: over the time limit, ``MemoryError`` or an allocation failure, or killed.

It prints the table (reader | typed error | accepted | untyped crash | silent garbage | hang or memory)
and keeps, under ``--out``, examples of every non-typed outcome with the traceback and a one-line
reproduction (``examples/<reader>/<outcome>/<case>/``), plus ``results.jsonl`` and ``table.md``.
Cases are deterministic in ``--seed``: case ``i`` of a reader draws from ``(seed, reader, i)`` only.

    MUJOCO_GL=osmesa .venv/bin/python scripts/fuzz_readers.py --n 1000 --jobs 2 --out /tmp/fuzz
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import io
import json
import math
import os
import pickle
import resource
import select
import shutil
import signal
import sys
import tempfile
import time
import traceback
import warnings
import zipfile
import zlib
from pathlib import Path
from typing import Callable

os.environ.setdefault("MUJOCO_GL", "osmesa")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from avatarposer.geometry import skeleton as skel  # noqa: E402
from avatarposer.data.amass import AmassFileError  # noqa: E402,F401  (typed errors are imported for the children)
from avatarposer.data.bvh import BvhFile, parse_bvh  # noqa: E402
from avatarposer.headset.calibration import (HEAD_JOINT_FRACTION, HEAD_HEIGHT_RANGE, Calibration, rest_head_height)  # noqa: E402
from avatarposer.data.dataset import build_dataset, load_motion_file, read_dataset_list  # noqa: E402
from avatarposer.headset.devices import DEFAULT_OFFSETS  # noqa: E402
from avatarposer.headset.features import TrackerSignals, is_rotation, load_tracker_log, save_tracker_log  # noqa: E402
from avatarposer.learn.networks import AvatarPoser, build_model
from avatarposer.learn.predictor import Predictor
from avatarposer.learn.checkpoint import load_checkpoint, load_official_state_dict, save_weights
from avatarposer.data.motion import Motion  # noqa: E402
from avatarposer.data.retarget import export_bvh, load_joint_map, retarget_bvh  # noqa: E402
from avatarposer.geometry.skeleton import (FPS_RANGE, JOINT_NAMES, MAX_POSITION, NEUTRAL_REST_JOINTS, Skeleton)  # noqa: E402
from avatarposer.data.synthetic import synthetic_motion  # noqa: E402
from sim_eval.export import export_phc, load_phc, phc_entry  # noqa: E402

OUTCOMES = ("typed error", "accepted", "untyped crash", "silent garbage", "hang or memory")
WALL_FACTOR = 10.0  # the wall-clock backstop over the CPU-time limit: other work shares the cores
MAKE_TIMEOUT = 300.0  # [s] for making one mutated input (a zip bomb takes seconds, once)
# characters of a typed error's message, not counting the file's name: skeleton.py's cap (InputError clips to it)
MAX_MESSAGE = getattr(skel, "MAX_MESSAGE_CHARS", 400)
SEED_FRAMES_SECONDS = 0.5  # the seed motion: 30 frames of a synthetic walk at 60 fps

# ------------------------------------------------------------------ plausibility ---
# The one judge of "silent garbage": skeleton.py's physical-range table and plausibility check
# (check_rest_plausible, STANDING_HEIGHT_RANGE, BONE_LENGTH_RANGE, MAX_ROOT_SPEED). The fallbacks (the
# issue's figures) apply only to a checkout whose skeleton.py predates them.
_HEIGHT_RANGE = getattr(skel, "STANDING_HEIGHT_RANGE", (0.5, 2.6))  # [m]
_BONE_RANGE = getattr(skel, "BONE_LENGTH_RANGE", (1e-3, 1.0))  # [m]
MAX_ROOT_SPEED = getattr(skel, "MAX_ROOT_SPEED", 30.0)  # [m/s]


def skeleton_problem(rest_joints) -> str | None:
    """Why (22,3) rest joints [m] (SMPL body frame, y up) are not a human body, or None.

    ``skeleton.check_rest_plausible`` where it exists; else the same rules here: finite and in range
    (``Skeleton``), upright (head above pelvis above feet), height and every bone within range.
    """
    check = getattr(skel, "check_rest_plausible", None)
    if check is not None:
        try:
            check(np.asarray(rest_joints, dtype=np.float64), "rest skeleton")
        except ValueError as exc:
            return str(exc)[:200]
        return None
    try:
        sk = Skeleton(np.asarray(rest_joints, dtype=np.float64), "fuzz")
    except ValueError as exc:
        return f"not a skeleton: {exc}"
    y = sk.rest_joints[:, 1]
    if not y[skel.HEAD] > y[0] > y[list(skel.FOOT_JOINTS)].max():
        feet = y[list(skel.FOOT_JOINTS)].max()
        return f"not upright: head y {y[skel.HEAD]:.3g}, pelvis y {y[0]:.3g}, feet y {feet:.3g}"
    if not _HEIGHT_RANGE[0] <= sk.height <= _HEIGHT_RANGE[1]:
        return f"height {sk.height:.3g} m outside {_HEIGHT_RANGE} m"
    bones = sk.bone_lengths[1:]
    bad = np.flatnonzero((bones < _BONE_RANGE[0]) | (bones > _BONE_RANGE[1]))
    if bad.size:
        j = int(bad[0]) + 1
        return f"bone to {JOINT_NAMES[j]} is {bones[j - 1]:.3g} m, outside {_BONE_RANGE} m"
    return None


def _speed_problem(positions: np.ndarray, times: np.ndarray, what: str) -> str | None:
    """(T,3) positions [m] at (T,) times [s]: faster than the root-speed limit anywhere?"""
    limit = MAX_ROOT_SPEED
    ok = np.isfinite(positions).all(-1)
    p, t = positions[ok], times[ok]
    if len(p) < 2:
        return None
    with np.errstate(all="ignore"):
        speed = np.linalg.norm(np.diff(p, axis=0), axis=-1) / np.diff(t)
    if not (speed <= limit).all():
        f = int(np.argmax(~(speed <= limit)))
        return f"{what} moves at {speed[f]:.3g} m/s at frame {f + 1} (> {limit} m/s)"
    return None


def physical_problem(value) -> str | None:
    """Why a reader's output is physically absurd (silent garbage), or None. The campaign's only judge."""
    if isinstance(value, tuple):
        for v in value:
            problem = physical_problem(v)
            if problem:
                return problem
        return None
    if isinstance(value, Motion):
        problem = skeleton_problem(value.rest_joints)
        if problem:
            return f"motion skeleton {problem}"
        if not FPS_RANGE[0] <= value.fps <= FPS_RANGE[1]:
            return f"motion fps {value.fps}"
        if not (np.isfinite(value.poses).all() and np.isfinite(value.trans).all()):
            return "motion has NaN or inf"
        pos, _ = value.forward_kinematics()
        if not np.isfinite(pos).all() or np.abs(pos).max() > MAX_POSITION:
            return "motion forward kinematics not finite or beyond MAX_POSITION"
        check_speed = getattr(skel, "check_root_speed", None)
        if check_speed is None:
            return _speed_problem(value.trans, np.arange(value.num_frames) / value.fps, "motion root")
        try:
            check_speed(value.trans, value.fps, "motion")
        except ValueError as exc:
            return str(exc)[:200]
        return None
    if isinstance(value, BvhFile):
        if not FPS_RANGE[0] <= value.fps <= FPS_RANGE[1]:
            return f"BVH fps {value.fps}"
        _, pos = value.global_transforms(0.01)
        if not (np.isfinite(value.offsets).all() and np.isfinite(pos).all()):
            return "BVH forward kinematics not finite"
        return None
    if isinstance(value, TrackerSignals):
        present = np.ones(value.positions.shape[:2], bool) if value.missing is None else ~value.missing
        if not FPS_RANGE[0] <= value.fps <= FPS_RANGE[1]:
            return f"tracker fps {value.fps}"
        if not (np.isfinite(value.positions[present]).all() and np.isfinite(value.rotations[present]).all()):
            return "tracker NaN or inf where no tracker is missing"
        if present.any() and np.abs(value.positions[present]).max() > MAX_POSITION:
            return "tracker position beyond MAX_POSITION"
        if not is_rotation(value.rotations[present]).all():
            return "tracker rotation not a rotation"
        head = list(value.joints).index(skel.HEAD) if skel.HEAD in value.joints else None
        if head is not None:
            return _speed_problem(np.where(present[:, head, None], value.positions[:, head], np.nan),
                                  value.frame_times(), "tracked head")
        return None
    if isinstance(value, Calibration):
        problem = skeleton_problem(value.rest_joints)
        if problem:
            return f"calibration skeleton {problem}"
        rest_head = rest_head_height(value.rest_joints)
        if abs(rest_head / value.head_height - 1) > 0.2:
            return f"calibration head_height {value.head_height:.3g} m but its rest joints stand {rest_head:.3g} m"
        if abs(value.height * HEAD_JOINT_FRACTION / value.head_height - 1) > 0.2:
            return f"calibration height {value.height:.3g} m disagrees with head_height {value.head_height:.3g} m"
        return None
    if isinstance(value, Predictor):
        problem = physical_problem(value.model)
        if problem:
            return problem
        problem = skeleton_problem(value.training_rest_joints)
        if problem:
            return f"checkpoint training_rest_joints {problem}"
        head = value.training_head_height
        if head is not None and not HEAD_HEIGHT_RANGE[0] <= head <= HEAD_HEIGHT_RANGE[1]:
            return f"checkpoint training_head_height {head}"
        s = value.smoothing
        if s is not None and not (s.shape == (len(JOINT_NAMES),) and np.isfinite(s).all()
                                  and (s > 0).all() and (s <= 1).all()):
            return f"checkpoint smoothing {np.asarray(s).shape} not 22 weights in (0, 1]"
        return None
    if isinstance(value, torch.nn.Module):
        for name, t in list(value.named_parameters()) + list(value.named_buffers()):
            if t.is_floating_point() and not torch.isfinite(t).all():
                return f"network {name} has NaN or inf weights"
        return None
    if isinstance(value, dict) and "joints" in value:  # a joint map
        joints = value["joints"]
        if not isinstance(joints, dict) or not all(isinstance(k, str) and isinstance(v, str) and v
                                                   for k, v in joints.items()):
            return "joint map joints is not {smpl name: source name}"
        unknown = [k for k in joints if k not in JOINT_NAMES]
        if unknown:
            return f"joint map names unknown SMPL joints {unknown[:3]}"
        tpose = value.get("tpose")
        if not (tpose in (None, "smpl_rest") or isinstance(tpose, dict) and all(
                isinstance(k, str) and isinstance(v, (list, tuple)) and len(v) == 3
                and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)
                for k, v in tpose.items())):
            return f"joint map tpose is malformed: {str(tpose)[:80]}"
        return None
    if isinstance(value, DatasetRead):
        return value.problem()
    return None


# ----------------------------------------------------------------- file helpers ---
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)  # fixed member timestamps: the mutated bytes depend on the seed only


def _zip(members: list[tuple[str, bytes]], deflate: bool = False) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for name, data in members:
            info = zipfile.ZipInfo(name, _ZIP_TIME)
            info.compress_type = zipfile.ZIP_DEFLATED if deflate else zipfile.ZIP_STORED
            z.writestr(info, data)
    return buf.getvalue()


def _npy(array: np.ndarray) -> bytes:
    """``.npy`` bytes of ``array``. An object array is written as numpy pickles it, on purpose: the readers
    under test must refuse it (they load with ``allow_pickle=False``); nothing here reads it back."""
    array = np.asanyarray(array)
    buf = io.BytesIO()
    np.lib.format.write_array(buf, array, allow_pickle=array.dtype.hasobject)
    return buf.getvalue()


def _npy_with_header(header: str, payload: bytes, version: int = 1) -> bytes:
    """A .npy member with a hand-written header dict text (padded as numpy does) before ``payload``."""
    raw = header.encode("latin1", "replace")
    fmt = "<H" if version == 1 else "<I"
    prefix = 10 if version == 1 else 12
    pad = (-(prefix + len(raw) + 1)) % 64
    raw += b" " * pad + b"\n"
    if version == 1 and len(raw) > 65535:
        version, fmt = 2, "<I"
        pad = (-(12 + len(header) + 1)) % 64
        raw = header.encode("latin1", "replace") + b" " * pad + b"\n"
    import struct

    return b"\x93NUMPY" + bytes([version, 0]) + struct.pack(fmt, len(raw)) + raw + payload


def _npy_parts(data: bytes) -> tuple[dict, bytes]:
    """(header dict, payload) of a .npy member."""
    f = io.BytesIO(data)
    version = np.lib.format.read_magic(f)
    read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
    shape, fortran, dtype = read(f)
    return {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": fortran, "shape": shape}, data[f.tell():]


def _read_npz_members(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as f:
        return {k: f[k] for k in f.files}


def _write_npz(path: Path, arrays: dict[str, object], raw: dict[str, bytes] | None = None, deflate=False) -> None:
    """``arrays`` (numpy values) and ``raw`` (ready .npy bytes) as an .npz at ``path``."""
    members = [(f"{k}.npy", v if isinstance(v, bytes) else _npy(v)) for k, v in arrays.items()]
    members += [(f"{k}.npy", v) for k, v in (raw or {}).items()]
    path.write_bytes(_zip(members, deflate))


# -------------------------------------------------------------------- mutations ---
POISON_FLOATS = (math.nan, math.inf, -math.inf, 1e308, -1e300, 5e-324, -0.0, 0.0, 1e30, -1e9)
DTYPES = ("f2", "f4", ">f8", "i1", "i8", "u8", "?", "c16", "U8", "S8", "M8[s]", "V8", "O",
          [("a", "<f8")], "m8[ns]")
SCALES = (0.0, -1.0, 1e-3, 0.1, 6.0, 100.0, 1e6, 1e30)
TOKENS = ("nan", "NaN", "inf", "-inf", "Infinity", "1e400", "-1e400", "1e308", "-1e300", "1e9", "-1e9", "0", "-0",
          "1e-320", "abc", "", "{", "}", "[", "]", ",", ":", '"', "null", "true", "\u00b2", "\u0661", "1_0", "0x10",
          "\uff11", "9" * 5000, "1" + "0" * 400, "-", ".", "e5", "1e", "\x00", "\t", "ROOT", "JOINT", "End",
          "CHANNELS", "MOTION", "Frames:", "OFFSET", "time", "head_px")
NON_UTF8 = (b"\xff", b"\xfe\xff", b"\xc3\x28", b"\xa0\xa1", b"\xe2\x28\xa1", b"\xf0\x28\x8c\xbc", b"\xed\xa0\x80",
            b"\x80", b"\xc0\xaf")


def _choice(rng, options):
    return options[int(rng.integers(len(options)))]


def mutate_bytes(rng, data: bytes) -> tuple[bytes, str]:
    """A byte-level mutation: flips, truncation, insertion, deletion, duplication or emptying."""
    how = _choice(rng, ("flip", "flip", "truncate", "truncate", "insert", "delete", "duplicate", "empty", "zero"))
    n = len(data)
    if n == 0 or how == "empty":
        return b"", "empty file"
    if how == "flip":
        out = bytearray(data)
        k = int(rng.integers(1, 9))
        for _ in range(k):
            out[int(rng.integers(n))] = int(rng.integers(256))
        return bytes(out), f"{k} random bytes overwritten"
    if how == "truncate":
        cut = int(rng.integers(n))
        return data[:cut], f"truncated to {cut} of {n} bytes"
    i = int(rng.integers(n))
    if how == "insert":
        junk = rng.integers(0, 256, int(rng.integers(1, 64))).astype(np.uint8).tobytes()
        return data[:i] + junk + data[i:], f"{len(junk)} random bytes inserted at {i}"
    j = min(n, i + int(rng.integers(1, 256)))
    if how == "delete":
        return data[:i] + data[j:], f"bytes {i}:{j} deleted"
    if how == "duplicate":
        return data[:j] + data[i:j] + data[j:], f"bytes {i}:{j} duplicated"
    return data[:i] + bytes(j - i) + data[j:], f"bytes {i}:{j} zeroed"


def mutate_text(rng, text: str, sep: str | None = None) -> tuple[bytes, str]:
    """A text-level mutation: a token replaced, lines deleted, duplicated or swapped, non-UTF-8 bytes, CRLF."""
    lines = text.split("\n")
    how = _choice(rng, ("token", "token", "token", "token", "delete", "duplicate", "swap", "non_utf8", "non_utf8",
                        "crlf", "long_line", "bom"))
    k = int(rng.integers(len(lines)))
    if how == "token":
        cells = lines[k].split(sep) if sep else lines[k].split(" ")
        c = int(rng.integers(len(cells)))
        token = _choice(rng, TOKENS)
        cells[c] = token
        lines[k] = (sep or " ").join(cells)
        return "\n".join(lines).encode("utf-8", "surrogatepass"), f"line {k + 1} token {c} -> {token[:20]!r}"
    if how == "delete":
        del lines[k]
        return "\n".join(lines).encode(), f"line {k + 1} deleted"
    if how == "duplicate":
        lines.insert(k, lines[k])
        return "\n".join(lines).encode(), f"line {k + 1} duplicated"
    if how == "swap":
        j = int(rng.integers(len(lines)))
        lines[k], lines[j] = lines[j], lines[k]
        return "\n".join(lines).encode(), f"lines {k + 1} and {j + 1} swapped"
    if how == "non_utf8":
        data = text.encode()
        i = int(rng.integers(len(data) + 1))
        junk = _choice(rng, NON_UTF8)
        return data[:i] + junk + data[i:], f"non-UTF-8 bytes {junk!r} at byte {i}"
    if how == "crlf":
        return text.replace("\n", "\r\n").encode(), "CRLF line ends"
    if how == "bom":
        return b"\xef\xbb\xbf" + text.encode(), "UTF-8 byte order mark"
    width = _choice(rng, (10_000, 1_000_000))
    lines.insert(k, (sep or " ").join(["1"] * width))
    return "\n".join(lines).encode(), f"a line of {width} values inserted at line {k + 1}"


def _poison_array(rng, a: np.ndarray) -> tuple[object, str]:
    """An array mutation: wrong dtype, object array, NaN/inf, scale, shape."""
    how = _choice(rng, ("dtype", "object", "nan", "nan", "scale", "shape", "shape", "scalar", "empty"))
    if how == "dtype":
        dt = _choice(rng, DTYPES)
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                if dt == "O":
                    return np.array(a.tolist() if a.ndim else [a.item()], dtype=object), "object array"
                if dt == "V8":
                    return np.zeros(a.shape, "V8"), "void dtype V8"
                if isinstance(dt, list):
                    return np.zeros(a.shape, dt), "structured dtype"
                if dt.startswith(("M8", "m8")):
                    return a.astype("i8").astype(dt), f"dtype {dt}"
                return a.astype(dt), f"dtype {dt}"
            except (TypeError, ValueError):
                return a.astype("U8"), "dtype U8"
    if how == "object":
        payload = _choice(rng, ({"a": 1}, [1.0, "x"], None))
        return np.array([payload, 1], dtype=object), f"object array of {type(payload).__name__}"
    if how == "nan" and a.size and a.dtype.kind in "iuf":
        b = a.astype(np.float64).copy()
        value = _choice(rng, POISON_FLOATS)
        if rng.random() < 0.3:
            b[...] = value
            return b, f"all values {value}"
        b.flat[int(rng.integers(b.size))] = value
        return b, f"one value {value}"
    if how == "scale" and a.dtype.kind in "iuf":
        s = _choice(rng, SCALES)
        with np.errstate(all="ignore"):
            return a.astype(np.float64) * s, f"values x{s:g}"
    if how == "scalar":
        return np.float64(_choice(rng, POISON_FLOATS)), "a scalar"
    if how == "empty":
        return np.zeros((0,) + a.shape[1:]), f"shape (0,{a.shape[1:]})"
    shape = list(a.shape)
    op = _choice(rng, ("resize", "drop", "add", "transpose", "one"))
    if op == "resize" and shape:
        shape[int(rng.integers(len(shape)))] = int(rng.integers(0, 6))
    elif op == "drop" and shape:
        shape.pop(int(rng.integers(len(shape))))
    elif op == "add":
        shape.insert(int(rng.integers(len(shape) + 1)), int(rng.integers(1, 4)))
    elif op == "transpose" and a.ndim >= 2:
        return np.ascontiguousarray(np.swapaxes(a, 0, -1)), f"transposed to {np.swapaxes(a, 0, -1).shape}"
    elif op == "one" and shape:
        shape[0] = 1
    b = np.resize(a, shape) if a.dtype.kind != "U" else np.resize(a, shape)
    return b, f"shape {a.shape} -> {tuple(shape)}"


def _huge_header(rng, data: bytes) -> tuple[bytes, str]:
    """The member's npy header rewritten to declare a huge (or nonsensical) shape; the data stays short."""
    header, payload = _npy_parts(data)
    shape = list(header["shape"]) or [1]
    how = _choice(rng, ("frames", "frames", "frames", "all", "negative", "overflow", "bigint", "garbage", "v2"))
    if how == "frames":
        shape[0] = int(_choice(rng, (10**6, 10**7, 10**8, 10**9, 2**31, 10**12)))
    elif how == "all":
        shape = [int(_choice(rng, (10**4, 10**5, 2**20)))] * max(len(shape), 2)
    elif how == "negative":
        shape[0] = -int(rng.integers(1, 10**6))
    elif how == "overflow":
        shape = [2**40, 2**40] + shape[1:]
    elif how == "bigint":
        text = f"{{'descr': '{header['descr']}', 'fortran_order': False, 'shape': ({'9' * 400},), }}"
        return _npy_with_header(text, payload), "header shape of a 400-digit number"
    elif how == "garbage":
        text = _choice(rng, ("{'descr': '<f8', 'fortran_order': False, 'shape': " + "(" * 5000 + ")" * 5000 + ", }",
                             "{'descr': '<f8', 'fortran_order': 'yes', 'shape': (3,), }",
                             "{'descr': 5, 'fortran_order': False, 'shape': (3,), }",
                             "{'descr': '<f8', 'fortran_order': False, 'shape': (3.5,), }",
                             "{'descr': '|O', 'fortran_order': False, 'shape': (3,), }",
                             "{'descr': '<f8', 'shape': (3,), }", "[1, 2, 3]", "\xff\xfe garbage"))
        return _npy_with_header(text, payload), f"npy header {text[:40]!r}"
    else:
        rest = ", ".join(map(str, shape[1:]))
        text = f"{{'descr': '{header['descr']}', 'fortran_order': False, 'shape': ({10**9}, {rest}), }}"
        return _npy_with_header(text, payload, version=2), "npy v2 header declaring 1e9 frames"
    text = f"{{'descr': '{header['descr']}', 'fortran_order': {header['fortran_order']}, 'shape': {tuple(shape)}, }}"
    return _npy_with_header(text, payload), f"npy header declares shape {tuple(shape)} (data unchanged)"


@dataclasses.dataclass(frozen=True)
class Bomb:
    """A real, compressible, big member: ``shape`` of repeated ``row`` values (a zip bomb)."""

    key: str
    dtype: str
    shape: tuple
    row: tuple  # values of one row, repeated


def _write_bomb_npz(path: Path, small: dict[str, np.ndarray], bombs: list[Bomb]) -> None:
    """``small`` members plus deflate-compressed ``bombs``, streamed (never held in memory)."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as z:
        for k, v in small.items():
            z.writestr(zipfile.ZipInfo(f"{k}.npy", _ZIP_TIME), _npy(v))
        for b in bombs:
            info = zipfile.ZipInfo(f"{b.key}.npy", _ZIP_TIME)
            info.compress_type = zipfile.ZIP_DEFLATED
            with z.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array_header_1_0(f, {"descr": np.dtype(b.dtype).str, "fortran_order": False,
                                                         "shape": b.shape})
                rows = int(np.prod(b.shape[:1]))
                block = np.tile(np.asarray(b.row, b.dtype), (min(rows, 1 << 16), 1)).tobytes()
                per = 1 << 16
                for start in range(0, rows, per):
                    n = min(per, rows - start)
                    f.write(block if n == per else block[: n * len(block) // per])


_BOMB_CACHE: list[Path | None] = [None]  # where zip bombs are kept once made (set by campaign())


def _cached_bomb(path: Path, small: dict[str, np.ndarray], bombs: list[Bomb]) -> None:
    """:func:`_write_bomb_npz` through a cache: making a bomb takes seconds, copying it milliseconds."""
    import hashlib

    digest = hashlib.sha1(repr(bombs).encode())
    for k in sorted(small):
        digest.update(k.encode() + _npy(small[k]))
    if _BOMB_CACHE[0] is None:
        _write_bomb_npz(path, small, bombs)
        return
    cached = _BOMB_CACHE[0] / f"{digest.hexdigest()}.npz"
    if not cached.is_file():
        cached.parent.mkdir(parents=True, exist_ok=True)
        tmp = cached.with_name(f"{cached.stem}.{os.getpid()}.tmp")
        _write_bomb_npz(tmp, small, bombs)
        os.replace(tmp, cached)
    shutil.copyfile(cached, path)


def mutate_npz(rng, path: Path, physical: Callable | None, bombs: Callable | None) -> str:
    """Mutate the .npz at ``path`` in place; returns what was done."""
    arrays = _read_npz_members(path)
    keys = sorted(arrays)
    how = _choice(rng, ("array", "array", "array", "array", "huge_header", "huge_header", "keys", "bytes", "bytes",
                        "physical", "physical", "bomb", "member_bytes", "duplicate_member", "pickle"))
    if how == "physical" and physical is not None:
        what = physical(rng, arrays)
        _write_npz(path, arrays)
        return f"physical: {what}"
    if how == "bomb" and bombs is not None:
        small, big, what = bombs(rng, arrays)
        _cached_bomb(path, small, big)
        return f"zip bomb: {what}"
    if how == "huge_header":
        k = _choice(rng, keys)
        raw, what = _huge_header(rng, _npy(arrays.pop(k)))
        _write_npz(path, arrays, {k: raw})
        return f"{k}: {what}"
    if how == "keys":
        op = _choice(rng, ("drop", "rename", "extra", "only_one"))
        k = _choice(rng, keys)
        if op == "drop":
            del arrays[k]
        elif op == "rename":
            arrays[k.upper() + "_"] = arrays.pop(k)
        elif op == "extra":
            arrays[_choice(rng, ("extra", "x" * 200, "poses_", "time", "fps", "\u00e9"))] = np.zeros(3)
        else:
            arrays = {k: arrays[k]}
        _write_npz(path, arrays)
        return f"keys: {op} {k!r}"
    if how == "member_bytes":  # a member's data bytes corrupted, the zip itself intact
        k = _choice(rng, keys)
        header_and_data = bytearray(_npy(arrays.pop(k)))
        for _ in range(int(rng.integers(1, 9))):
            header_and_data[int(rng.integers(len(header_and_data)))] = int(rng.integers(256))
        _write_npz(path, arrays, {k: bytes(header_and_data)})
        return f"{k}: bytes of the member overwritten (zip CRC valid)"
    if how == "duplicate_member":
        k = _choice(rng, keys)
        members = [(f"{n}.npy", _npy(v)) for n, v in arrays.items()] + [(f"{k}.npy", _npy(np.zeros(2)))]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            path.write_bytes(_zip(members))
        return f"{k}: a second member of the same name"
    if how == "pickle":
        path.write_bytes(pickle.dumps({k: v for k, v in arrays.items()}))
        return "a pickle, not a zip"
    if how == "bytes":
        data, what = mutate_bytes(rng, path.read_bytes())
        path.write_bytes(data)
        return what
    k = _choice(rng, keys)
    arrays[k], what = _poison_array(rng, arrays[k])
    _write_npz(path, arrays, deflate=bool(rng.random() < 0.3))
    return f"{k}: {what}"


def _rest_physical(rng, rest: np.ndarray) -> tuple[np.ndarray, str]:
    """Physically absurd rest joints: upside down, lying down, all zero, scaled, one joint displaced."""
    how = _choice(rng, ("upside_down", "lying", "zero", "x6", "x0.2", "x3", "one_joint", "collapsed_leg"))
    r = np.array(rest, dtype=np.float64)
    if how == "upside_down":
        r[:, 1] *= -1
    elif how == "lying":
        r = r[:, [0, 2, 1]]
    elif how == "zero":
        r[:] = 0
    elif how == "one_joint":
        r[int(rng.integers(1, 22)), 1] += _choice(rng, (1.5, -2.0, 4.0))
    elif how == "collapsed_leg":
        r[[4, 7, 10]] = r[1]
    else:
        r *= float(how[1:])
    return r, f"rest joints {how}"


def _trans_physical(rng, trans: np.ndarray) -> tuple[np.ndarray, str]:
    t = np.array(trans, dtype=np.float64)
    how = _choice(rng, ("teleport", "x100", "x30"))
    if how == "teleport":
        f = int(rng.integers(1, len(t))) if len(t) > 1 else 0
        t[f:] += [5.0, 0.0, 0.0]
        return t, f"root teleports 5 m at frame {f}"
    return t * float(how[1:]), f"trans {how}"


# ------------------------------------------------------------------- readers ---
@dataclasses.dataclass
class Reader:
    """One row of the table: how to write its seed, mutate a copy and read it."""

    name: str
    filename: str                               # the mutated file's name in a case folder
    seed: Callable[[Path], None]                # writes the seed file(s) into a folder
    mutate: Callable[[np.random.Generator, Path, Path], str]  # (rng, case file, seed folder) -> what was done
    read: Callable[[Path], object]              # the read; returns what to judge
    repro: str                                  # python statement reading {path!r}
    names: Callable[[Path], tuple[str, ...]] = staticmethod(lambda p: (str(p),))  # a typed error names one of these
    prepare: Callable[[Path, Path], None] | None = None  # (case folder, seed folder): set up before mutating


def _seed_motion() -> Motion:
    m = synthetic_motion("walk", seconds=SEED_FRAMES_SECONDS, fps=60.0, seed=0)
    return Motion(m.poses, m.trans, m.rest_joints, m.fps, "fuzz seed")


# motion .npz ---------------------------------------------------------------
def _motion_physical(rng, a: dict) -> str:
    how = _choice(rng, ("rest", "rest", "trans", "fps", "frames"))
    if how == "rest":
        a["rest_joints"], what = _rest_physical(rng, a["rest_joints"])
    elif how == "trans":
        a["trans"], what = _trans_physical(rng, a["trans"])
    elif how == "fps":
        a["fps"] = np.float64(_choice(rng, (1.0, 0.5, 1000.0, 1e4, 1e-9)))
        what = f"fps {float(a['fps']):g}"
    else:
        n = int(_choice(rng, (1, 2, 0)))
        a["poses"], a["trans"] = a["poses"][:n], a["trans"][:n]
        what = f"{n} frames"
    return what


def _motion_bombs(rng, a: dict):
    t = int(_choice(rng, (200_000, skel.MAX_FRAMES + 1, 3_000_000)))  # under, just over and over the frame cap
    small = {k: v for k, v in a.items() if k not in ("poses", "trans")}
    big = [Bomb("poses", "<f4", (t, 22, 3), (0.0,) * 66), Bomb("trans", "<f4", (t, 3), (0.0, 0.0, 0.0))]
    if rng.random() < 0.3:  # the frames disagree: only poses is huge
        big, small["trans"] = big[:1], a["trans"]
    return small, big, f"{t} zero frames ({t * 66 * 4 / 1e9:.2g} GB of poses)"


def _mutate_npz_file(rng, path, seed_file, physical, bombs) -> str:
    """Copy ``seed_file`` to ``path`` and mutate its arrays (:func:`mutate_npz`), one time in ten its bytes too."""
    shutil.copyfile(seed_file, path)
    what = mutate_npz(rng, path, physical, bombs)
    if rng.random() < 0.1:
        data, more = mutate_bytes(rng, path.read_bytes())
        path.write_bytes(data)
        what += f"; then {more}"
    return what


def _npz_reader(name, filename, seed, read, repro, physical, bombs) -> Reader:
    def mutate(rng, path, seed_dir):
        return _mutate_npz_file(rng, path, seed_dir / filename, physical, bombs)
    return Reader(name, filename, seed, mutate, read, repro)


def _seed_motion_file(folder: Path) -> None:
    _seed_motion().save(folder / "m.npz")
    _normalise_zip(folder / "m.npz")


def _normalise_zip(path: Path) -> None:
    """Rewrite an .npz with fixed member timestamps, so mutations of it are the same from run to run."""
    with zipfile.ZipFile(path) as z:
        members = [(n, z.read(n)) for n in z.namelist()]
    path.write_bytes(_zip(members))


# tracker logs ----------------------------------------------------------------
def _seed_signals() -> TrackerSignals:
    return TrackerSignals.from_motion(_seed_motion())


def _seed_tracker_npz(folder: Path) -> None:
    sig = _seed_signals()
    save_tracker_log(sig, folder / "log.npz")
    timed = dataclasses.replace(sig, times=np.arange(len(sig.positions)) / sig.fps + 3.25)
    save_tracker_log(timed, folder / "timed.npz")
    for name in ("log.npz", "timed.npz"):
        _normalise_zip(folder / name)


def _tracker_physical(rng, a: dict) -> str:
    how = _choice(rng, ("teleport", "cm", "ms", "ns", "fps", "zero_quat", "frames", "dup_time"))
    if how == "teleport":
        f = int(rng.integers(1, len(a["positions"])))
        a["positions"] = a["positions"].copy()
        a["positions"][f:, 0] += 5.0
        return f"head teleports 5 m at frame {f}"
    if how == "cm":
        a["positions"] = a["positions"] * 100.0
        return "positions in cm"
    if how in ("ms", "ns") and "time" in a:
        a["time"] = a["time"] * (1e3 if how == "ms" else 1e9)
        return f"time in {how}"
    if how == "fps":
        a["fps"] = np.float64(_choice(rng, (1.0, 1e3, 1e-3, 1e6)))
        return f"fps {float(a['fps']):g}"
    if how == "zero_quat":
        a["quaternions"] = a["quaternions"].copy()
        a["quaternions"][int(rng.integers(len(a["quaternions"]))), 0] = 0.0
        return "one quaternion zeroed"
    if how == "dup_time" and "time" in a:
        a["time"] = a["time"].copy()
        a["time"][2] = a["time"][1]
        return "a repeated timestamp"
    n = int(_choice(rng, (0, 1, 2)))
    for k in ("positions", "quaternions", "time"):
        if k in a:
            a[k] = a[k][:n]
    return f"{n} frames"


def _tracker_bombs(rng, a: dict):
    t = int(_choice(rng, (200_000, skel.MAX_FRAMES + 1, 3_000_000)))
    k = len(a["joints"])
    small = {n: v for n, v in a.items() if n not in ("positions", "quaternions", "time")}
    small["fps"] = np.float64(60.0)
    big = [Bomb("positions", "<f8", (t, k, 3), (0.0,) * (3 * k)),
           Bomb("quaternions", "<f8", (t, k, 4), (1.0, 0, 0, 0) * k)]
    return small, big, f"{t} frames ({t * k * 7 * 8 / 1e9:.2g} GB)"


def _tracker_npz_mutate(rng, path, seed_dir):
    seed_file = seed_dir / _choice(rng, ("log.npz", "timed.npz"))
    return _mutate_npz_file(rng, path, seed_file, _tracker_physical, _tracker_bombs)


def _seed_tracker_csv(folder: Path) -> None:
    save_tracker_log(_seed_signals(), folder / "log.csv")


def _tracker_csv_mutate(rng, path, seed_dir):
    text = (seed_dir / "log.csv").read_text()
    how = _choice(rng, ("text", "text", "text", "text", "bytes", "physical", "physical", "huge"))
    if how == "bytes":
        data, what = mutate_bytes(rng, text.encode())
    elif how == "huge":
        lines = text.splitlines()
        n = int(_choice(rng, (100_000, 1_000_000)))
        body = "\n".join(lines[1:3])
        data = (lines[0] + "\n" + "\n".join([body] * (n // 2)) + "\n").encode()
        what = f"{n} rows, times repeating"
    elif how == "physical":
        rows = [r.split(",") for r in text.splitlines()]
        header = rows[0]
        op = _choice(rng, ("teleport", "cm", "ms", "zero_quat", "time_back", "huge_time"))
        col = {"teleport": "head_px", "cm": None, "ms": "time", "zero_quat": "head_qw", "time_back": "time",
               "huge_time": "time"}[op]
        f = int(rng.integers(2, len(rows)))
        for r in rows[1:] if op in ("cm", "ms") else rows[f:f + 1] if op != "teleport" else rows[f:]:
            if op == "cm":
                for c, h in enumerate(header):
                    if h.endswith(("_px", "_py", "_pz")):
                        r[c] = repr(float(r[c]) * 100)
            else:
                c = header.index(col)
                r[c] = {"teleport": lambda v: repr(float(v) + 5.0), "ms": lambda v: repr(float(v) * 1000),
                        "zero_quat": lambda v: "0", "time_back": lambda v: "-1",
                        "huge_time": lambda v: "3e14"}[op](r[c])
        data, what = ("\n".join(",".join(r) for r in rows) + "\n").encode(), f"physical: {op} (row {f})"
    else:
        data, what = mutate_text(rng, text, sep=",")
    path.write_bytes(data)
    return what


# calibration JSON ----------------------------------------------------------------
def _seed_calibration(folder: Path) -> None:
    rest = NEUTRAL_REST_JOINTS.copy()
    head = rest_head_height(rest)
    Calibration(0.0, head, head / HEAD_JOINT_FRACTION, float(np.linalg.norm(rest[20] - rest[21])), 1.0, rest,
                offsets=next(iter(DEFAULT_OFFSETS.values())), residuals={"head_speed_m_s": 0.01},
                source="fuzz seed").save(folder / "calib.json")


POISON_JSON = (10**400, -10**30, 2**63, 1e308, -1e308, math.nan, math.inf, -math.inf, 5e-324, -0.0, 0, 1, -1, True,
               False, None, "", "x" * 500, "\udcff", "1.6", [], {}, [1, 2, 3], {"a": 1}, [[0.0] * 3] * 22,
               [[[[[[[[[[[]]]]]]]]]]], "\u00e9\u4e2d")


def _json_nodes(node, path=()):
    yield path, node
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _json_nodes(v, path + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _json_nodes(v, path + (i,))


def _json_set(doc, path, value):
    if not path:
        return value
    node = doc
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    return doc


def mutate_json(rng, doc, physical: Callable | None = None) -> tuple[bytes, str]:
    """A JSON mutation: a value replaced, a key deleted or added, deep nesting, huge numbers, text tokens."""
    doc = json.loads(json.dumps(doc))
    how = _choice(rng, ("value", "value", "value", "value", "delete", "add", "wrap", "deep", "text", "text",
                        "bytes", "physical", "physical", "duplicate_key"))
    if how == "physical" and physical is not None:
        doc, what = physical(rng, doc)
        return json.dumps(doc).encode(), f"physical: {what}"
    if how == "deep":
        text = _choice(rng, ("[" * 100_000, '{"a": ' * 50_000 + "1" + "}" * 50_000, "1" * 5000, "-" + "9" * 100_000,
                             "[" * 1000 + "]" * 1000, '"' + "\\u0000" * 1000 + '"', "1e999999", ""))
        return text.encode(), f"document {text[:20]!r}... ({len(text)} characters)"
    if how == "wrap":
        doc = _choice(rng, ([doc], {"calibration": doc}, json.dumps(doc), None, 5))
        return json.dumps(doc).encode(), f"document wrapped as {type(doc).__name__}"
    nodes = list(_json_nodes(doc))
    path, node = nodes[int(rng.integers(len(nodes)))]
    if how == "value":
        value = _choice(rng, POISON_JSON)
        doc = _json_set(doc, path, value)
        return json.dumps(doc).encode("utf-8", "surrogatepass"), f"{'/'.join(map(str, path))} -> {repr(value)[:30]}"
    if how == "delete":
        dicts = [(p, n) for p, n in nodes if isinstance(n, dict) and n]
        if dicts:
            p, n = dicts[int(rng.integers(len(dicts)))]
            k = _choice(rng, sorted(n))
            del n[k]
            return json.dumps(doc).encode(), f"key {'/'.join(map(str, p + (k,)))} deleted"
    if how == "add":
        dicts = [(p, n) for p, n in nodes if isinstance(n, dict)]
        if dicts:
            p, n = dicts[int(rng.integers(len(dicts)))]
            k = _choice(rng, ("extra", "", "\u00e9", "joints", "tpose", "x" * 300))
            n[k] = _choice(rng, POISON_JSON)
            return json.dumps(doc).encode("utf-8", "surrogatepass"), f"key {k[:20]!r} added at {'/'.join(map(str, p))}"
    if how == "duplicate_key":
        text = json.dumps(doc)
        i = text.find("{") + 1
        return (text[:i] + '"' + _choice(rng, sorted(doc) if isinstance(doc, dict) and doc else ["a"]) + '": null, '
                + text[i:]).encode(), "a duplicate key"
    if how == "bytes":
        return mutate_bytes(rng, json.dumps(doc, indent=1).encode())
    return mutate_text(rng, json.dumps(doc, indent=1))


def _calibration_physical(rng, doc):
    how = _choice(rng, ("rest", "rest", "rest", "height", "head_height", "arm_span", "body_scale"))
    if how == "rest":
        rest, what = _rest_physical(rng, np.array(doc["rest_joints"]))
        doc["rest_joints"] = rest.tolist()
        return doc, what
    factor = _choice(rng, (2.0, 0.4, 3.0))
    doc[how] = doc[how] * factor
    return doc, f"{how} x{factor}"


def _calibration_mutate(rng, path, seed_dir):
    data, what = mutate_json(rng, json.loads((seed_dir / "calib.json").read_text()), _calibration_physical)
    path.write_bytes(data)
    return what


# joint map JSON -------------------------------------------------------------------
def _seed_joint_map(folder: Path) -> None:
    motion = _seed_motion()
    export_bvh(motion, folder / "seed.bvh")
    joints = {n: n for n in JOINT_NAMES}
    (folder / "map.json").write_text(json.dumps({"name": "fuzz", "joints": joints, "tpose": "smpl_rest"}, indent=1))
    (folder / "map_tpose.json").write_text(json.dumps(
        {"name": "fuzz", "joints": joints, "tpose": {"left_shoulder": [0, 0, 0], "right_shoulder": [0, 0, 0]}},
        indent=1))
    (folder / "bare.json").write_text(json.dumps(joints, indent=1))


def _joint_map_physical(rng, doc):
    joints = doc.get("joints", doc)
    how = _choice(rng, ("swap", "unknown_smpl", "unknown_source", "non_str", "tpose", "all_one"))
    if how == "swap":
        a, b = _choice(rng, JOINT_NAMES), _choice(rng, JOINT_NAMES)
        joints[a], joints[b] = joints[b], joints[a]
        return doc, f"joints {a} and {b} swapped"
    if how == "unknown_smpl":
        joints["left_toe_tip"] = "left_foot"
        return doc, "an unknown SMPL joint name"
    if how == "unknown_source":
        joints[_choice(rng, JOINT_NAMES)] = "no_such_joint"
        return doc, "an unknown source joint"
    if how == "non_str":
        joints[_choice(rng, JOINT_NAMES)] = _choice(rng, (1, None, [1], {"a": 1}, 1.5, ""))
        return doc, "a non-string source joint"
    if how == "all_one":
        for k in joints:
            joints[k] = "pelvis"
        return doc, "every joint mapped to pelvis"
    doc["tpose"] = _choice(rng, ({"left_shoulder": [1e308, 0, 0]}, {"left_shoulder": [math.nan, 0, 0]},
                                 {"left_shoulder": [0, 0]}, {"nope": [0, 0, 0]}, "upside", 5,
                                 {"left_shoulder": "x"}, {"pelvis": [180, 0, 0]}))
    return doc, f"tpose {str(doc['tpose'])[:40]}"


def _joint_map_mutate(rng, path, seed_dir):
    base = _choice(rng, ("map.json", "map_tpose.json", "bare.json"))
    data, what = mutate_json(rng, json.loads((seed_dir / base).read_text()), _joint_map_physical)
    path.write_bytes(data)
    return f"{base}: {what}"


# checkpoints ------------------------------------------------------------------------
_TINY_MODEL = dict(embed_dim=16, num_layers=1, num_heads=2, ff_dim=32, window=8)


def _seed_checkpoint(folder: Path) -> None:
    torch.manual_seed(0)
    model = build_model("default", 3, **_TINY_MODEL)
    save_weights(model, folder / "model.pt", training_rest_joints=NEUTRAL_REST_JOINTS.tolist(),
                 training_head_height=1.5, smoothing=[0.5] * 22)


HUGE_INTS = (10**6, 1_500_000, 10**9, 10**12, 2**63 - 1, 2**64, 10**400, -1, 0, -10**6)
WRONG_VALUES = (None, "256", 1.5, math.nan, math.inf, True, [16], {"a": 1}, b"16", torch.tensor(16))


def _mutate_state(rng, state: dict) -> str:
    keys = sorted(state)
    k = _choice(rng, keys)
    how = _choice(rng, ("drop", "extra", "shape", "dtype", "nan", "scale", "non_tensor", "expanded"))
    t = state[k]
    if how == "drop":
        del state[k]
    elif how == "extra":
        state["extra.weight"] = torch.zeros(3)
    elif how == "shape":
        state[k] = torch.zeros(tuple(int(rng.integers(1, 5)) for _ in range(int(rng.integers(0, 4)))))
    elif how == "dtype":
        dt = _choice(rng, (torch.int64, torch.bool, torch.float16, torch.complex64, torch.uint8, torch.bfloat16))
        state[k] = t.to(dt)
        return f"state {k} dtype {dt}"
    elif how == "nan":
        t = t.clone().float()
        t.view(-1)[int(rng.integers(max(t.numel(), 1)))] = _choice(rng, (math.nan, math.inf, -math.inf))
        state[k] = t
    elif how == "scale":
        state[k] = t.float() * _choice(rng, (1e30, 1e38, 0.0))
    elif how == "non_tensor":
        state[k] = _choice(rng, (5, "x", None, [1.0, 2.0], np.zeros(3)))
    else:
        state[k] = torch.zeros(1).expand(10**9)
    return f"state {k}: {how}"


def _checkpoint_mutate(rng, path, seed_dir):
    ckpt = torch.load(seed_dir / "model.pt", weights_only=True)
    how = _choice(rng, ("args", "args", "args", "state", "state", "name", "extras", "extras", "whole", "bytes",
                        "bytes", "drop"))
    what = how
    if how == "args":
        key = _choice(rng, sorted(ckpt["model_args"]) + ["unknown_arg"])
        value = _choice(rng, HUGE_INTS + WRONG_VALUES)
        if key == "unknown_arg" or rng.random() < 0.8:
            ckpt["model_args"][key] = value
        else:
            del ckpt["model_args"][key]
            value = "(deleted)"
        what = f"model_args[{key!r}] = {repr(value)[:30]}"
    elif how == "state":
        what = _mutate_state(rng, ckpt["model"])
    elif how == "name":
        ckpt["model_name"] = _choice(rng, ("nope", 5, None, "avatarposer", ["default"]))
        what = f"model_name {ckpt['model_name']!r}"
    elif how == "extras":
        key = _choice(rng, ("training_rest_joints", "training_head_height", "smoothing"))
        value = _choice(rng, {"training_rest_joints": (
            (-NEUTRAL_REST_JOINTS).tolist(), (NEUTRAL_REST_JOINTS * 6).tolist(), np.zeros((22, 3)).tolist(), [1.0],
            "x", [[math.nan] * 3] * 22, (NEUTRAL_REST_JOINTS * 1e30).tolist()),
            "training_head_height": (math.nan, -1.0, 1e9, "x", [1.5], 0.0, 10**400),
            "smoothing": (np.full(22, math.nan), np.zeros(3), "x", np.full(22, -1.0), np.full(22, 5.0), 5)}[key])
        ckpt[key] = value
        what = f"{key} = {repr(value)[:40]}"
    elif how == "drop":
        key = _choice(rng, sorted(ckpt))
        del ckpt[key]
        what = f"key {key} deleted"
    elif how == "whole":
        ckpt = _choice(rng, (5, [], "x", torch.zeros(3), None, {"model": 5}, {"model_name": "default", "model_args": 5,
                                                                               "model": {}}))
        what = f"the checkpoint is {repr(ckpt)[:40]}"
    buf = io.BytesIO()
    torch.save(ckpt, buf)
    data = buf.getvalue()
    if how == "bytes" or rng.random() < 0.05:
        data, more = mutate_bytes(rng, data)
        what = more if how == "bytes" else f"{what}; then {more}"
    path.write_bytes(data)
    return what


def _seed_official(folder: Path) -> None:
    torch.manual_seed(0)
    torch.save({"params": {f"module.{k}": v for k, v in AvatarPoser(3).state_dict().items()}}, folder / "official.pth")


def _official_mutate(rng, path, seed_dir):
    obj = torch.load(seed_dir / "official.pth", weights_only=True)
    state = obj["params"]
    how = _choice(rng, ("state", "state", "state", "layout", "embedding", "whole", "bytes", "bytes"))
    what = how
    if how == "state":
        what = _mutate_state(rng, state)
    elif how == "layout":
        op = _choice(rng, ("bare", "no_prefix", "list"))
        obj = state if op == "bare" else {"params": {k.removeprefix("module."): v for k, v in state.items()}} \
            if op == "no_prefix" else {"params": list(state.items())}
        what = f"layout {op}"
    elif how == "embedding":
        width = int(_choice(rng, (72, 10**6, 0, 55)))
        state["module.linear_embedding.weight"] = torch.zeros(1).expand(256, width) if width > 1000 else \
            torch.zeros(256, width)
        what = f"linear_embedding takes {width}"
    elif how == "whole":
        obj = _choice(rng, (5, torch.zeros(3), None, {"params": 5}, {"params": None}, [1, 2]))
        what = f"the file holds {repr(obj)[:30]}"
    buf = io.BytesIO()
    torch.save(obj, buf)
    data = buf.getvalue()
    if how == "bytes":
        data, what = mutate_bytes(rng, data)
    path.write_bytes(data)
    return what


# PHC pickle -------------------------------------------------------------------------
def _seed_phc(folder: Path) -> None:
    export_phc(_seed_motion(), folder / "clip.pkl", clip_name="walk")


class _HugeArray:
    """Pickles as a numpy array whose state declares ``shape`` but carries a few bytes."""

    def __init__(self, shape):
        self.shape = shape

    def __reduce__(self):
        return (np.ndarray.__reduce__(np.zeros(1))[0], (np.ndarray, (0,), b"b"),  # numpy's _reconstruct
                (1, self.shape, np.dtype("f8"), False, b"\0" * 16))


def _phc_mutate(rng, path, seed_dir):
    clips = {"walk": phc_entry(_seed_motion())}  # the seed file's contents, built again: no file is unpickled
    entry = clips["walk"]
    how = _choice(rng, ("value", "value", "value", "value", "drop", "physical", "physical", "entry", "clips", "huge",
                        "bytes", "bytes"))
    what = how
    if how == "value":
        key = _choice(rng, sorted(entry))
        v = entry[key]
        op = _choice(rng, ("poison", "array"))
        if op == "poison" or not isinstance(v, np.ndarray):
            entry[key] = _choice(rng, (None, "x", math.nan, math.inf, 0, -1, 1e9, [1, 2], {"a": 1}, 10**400,
                                       np.array(["a"]), torch.zeros(3)))
            what = f"{key} = {repr(entry[key])[:30]}"
        else:
            entry[key], w = _poison_array(rng, v)
            what = f"{key}: {w}"
    elif how == "drop":
        key = _choice(rng, sorted(entry))
        del entry[key]
        what = f"{key} deleted"
    elif how == "physical":
        op = _choice(rng, ("rest", "trans", "fps"))
        if op == "rest" and "smpl_rest_joints" in entry:
            entry["smpl_rest_joints"], what = _rest_physical(rng, entry["smpl_rest_joints"])
        elif op == "trans" and "trans_orig" in entry:
            entry["trans_orig"], what = _trans_physical(rng, entry["trans_orig"])
        else:
            entry["fps"] = _choice(rng, (1, 0.5, 1e4, -30, 1e-9))
            what = f"fps {entry['fps']}"
    elif how == "entry":
        clips["walk"] = _choice(rng, (None, [], 5, "x", np.zeros(3)))
        what = f"entry is {repr(clips['walk'])[:30]}"
    elif how == "clips":
        clips = _choice(rng, ([entry], None, {"walk": entry, 5: entry}, {(1, 2): entry}, {}, np.zeros(3)))
        what = f"clips are {type(clips).__name__}"
    elif how == "huge":
        key = _choice(rng, ("pose_aa", "trans_orig", "smpl_rest_joints", "root_trans_offset"))
        entry[key] = _HugeArray(_choice(rng, ((10**9, 24, 3), (10**12,), (2**40, 2**40))))
        what = f"{key} declares a huge array"
    data = pickle.dumps(clips, protocol=int(rng.integers(2, 6)))
    if how == "bytes":
        data, what = mutate_bytes(rng, data)
    path.write_bytes(data)
    return what


# AMASS .npz ---------------------------------------------------------------------------
def _seed_amass(folder: Path) -> None:
    m = _seed_motion()
    poses = np.zeros((m.num_frames, 156))
    poses[:, :66] = m.poses.reshape(m.num_frames, 66)
    rng = np.random.default_rng(0)
    _write_npz(folder / "a_poses.npz", {"poses": poses, "trans": m.trans, "mocap_framerate": np.float64(60.0),
                                        "betas": rng.normal(0, 0.5, 16), "gender": np.array("neutral")})


def _amass_physical(rng, a: dict) -> str:
    how = _choice(rng, ("fps", "fps", "trans", "frames", "betas"))
    if how == "fps":
        a["mocap_framerate"] = np.float64(_choice(rng, (1.0, 0.5, 2.0, 1000.0, 1e4)))
        return f"mocap_framerate {float(a['mocap_framerate']):g}"
    if how == "trans":
        a["trans"], what = _trans_physical(rng, a["trans"])
        return what
    if how == "betas":
        a["betas"] = a["betas"] * 100
        return "betas x100"
    n = int(_choice(rng, (0, 1, 2)))
    a["poses"], a["trans"] = a["poses"][:n], a["trans"][:n]
    return f"{n} frames"


def _amass_bombs(rng, a: dict):
    t = int(_choice(rng, (100_000, skel.MAX_FRAMES + 1, 1_200_000)))
    small = {k: v for k, v in a.items() if k not in ("poses", "trans")}
    if rng.random() < 0.3:
        small["mocap_framerate"] = np.float64(_choice(rng, (1.0, 10.0)))
    big = [Bomb("poses", "<f8", (t, 156), (0.0,) * 156), Bomb("trans", "<f8", (t, 3), (0.0,) * 3)]
    return small, big, f"{t} zero frames ({t * 159 * 8 / 1e9:.2g} GB) at {float(small['mocap_framerate']):g} fps"


# BVH ----------------------------------------------------------------------------------
def _seed_bvh(folder: Path) -> None:
    export_bvh(_seed_motion(), folder / "clip.bvh")


def _bvh_mutate(rng, path, seed_dir):
    text = (seed_dir / "clip.bvh").read_text()
    how = _choice(rng, ("text", "text", "text", "text", "bytes", "physical", "physical", "channels", "deep"))
    if how == "bytes":
        data, what = mutate_bytes(rng, text.encode())
    elif how == "channels":
        n = int(_choice(rng, (10**6, 7, 0, -1, 2**31)))
        data = text.replace("CHANNELS 3", f"CHANNELS {n}", 1).encode()
        if n == 10**6:
            data = text.replace("CHANNELS 3 Zrotation Yrotation Xrotation",
                                "CHANNELS 1000000 " + " ".join(["Zrotation"] * 10**6), 1).encode()
        what = f"CHANNELS {n}"
    elif how == "deep":
        n = int(_choice(rng, (999, 1000, 1001, 5000, 100_000)))
        lines = ["HIERARCHY", "ROOT j0", "{", "OFFSET 0 0 0", "CHANNELS 1 Zrotation"]
        for i in range(1, n):
            lines += [f"JOINT j{i}", "{", "OFFSET 0 1 0", "CHANNELS 1 Zrotation"]
        lines += ["End Site", "{", "OFFSET 0 1 0", "}"] + ["}"] * n + ["MOTION", "Frames: 1", "Frame Time: 0.01",
                                                                    " ".join(["0"] * n)]
        data, what = ("\n".join(lines) + "\n").encode(), f"a chain of {n} joints"
    elif how == "physical":
        lines = text.splitlines()
        start = lines.index("MOTION") + 3
        op = _choice(rng, ("teleport", "offsets_x100", "upside_down", "frame_time", "frames"))
        if op == "teleport":
            f = int(rng.integers(start + 1, len(lines)))
            for k in range(f, len(lines)):
                v = lines[k].split()
                v[0] = repr(float(v[0]) + 500.0)
                lines[k] = " ".join(v)
            what = f"root teleports 5 m at frame {f - start}"
        elif op in ("offsets_x100", "upside_down"):
            for k, line in enumerate(lines[:start]):
                s = line.strip()
                if s.startswith("OFFSET"):
                    x, y, z = map(float, s.split()[1:])
                    x, y, z = (x * 100, y * 100, z * 100) if op == "offsets_x100" else (x, -y, z)
                    lines[k] = line[: len(line) - len(s)] + f"OFFSET {x!r} {y!r} {z!r}"
            what = op
        elif op == "frame_time":
            value = _choice(rng, ("1", "0.5", "1e-4", "0", "-0.01", "nan", "1e300"))
            lines[start - 1] = f"Frame Time: {value}"
            what = f"Frame Time {value}"
        else:
            value = _choice(rng, ("0", "1", "99", "-1", "1000000000", "1e3"))
            lines[start - 2] = f"Frames: {value}"
            what = f"Frames: {value}"
        data, what = ("\n".join(lines) + "\n").encode(), f"physical: {what}"
    else:
        data, what = mutate_text(rng, text)
    path.write_bytes(data)
    return what


def _read_bvh(path: Path):
    return parse_bvh(path), retarget_bvh(path)


# dataset folder -----------------------------------------------------------------------
@dataclasses.dataclass
class DatasetRead:
    """What reading a dataset folder gave: the split lists, and the files outside ``--out`` that changed."""

    folder: Path
    lists: dict[str, list[Path]]
    touched: list[str]

    def problem(self) -> str | None:
        if self.touched:
            return f"files outside the data set or not written by it were deleted or changed: {self.touched[:3]}"
        root = self.folder.resolve()
        for split, paths in self.lists.items():
            for p in paths:
                if not Path(p).resolve().is_relative_to(root):
                    return f"{split}.txt lists {p}, outside the data set folder"
        return None


_CANARY = b"canary: not the project's file\n"


def _canaries(case: Path) -> dict[Path, bytes]:
    """Files beside and inside the data set that the project did not write (the sources included), with the
    contents they are given."""
    files = {case / "canary.txt": _CANARY, case / "elsewhere" / "canary2.txt": _CANARY,
             case / "ds" / "user_notes.txt": _CANARY}
    for f in sorted((case / "src").glob("*.npz")):
        files[f] = f.read_bytes()
    return files


def _dataset_prepare(case: Path, seed_dir: Path) -> None:
    """A fresh source folder and a data set built from it by ``build_dataset``, plus canary files."""
    shutil.copytree(seed_dir / "src", case / "src")
    build_dataset([case / "src"], case / "ds", workers=1, progress=False, test_fraction=0.34)
    (case / "elsewhere").mkdir()
    for f, data in _canaries(case).items():
        f.write_bytes(data)


def _seed_dataset(folder: Path) -> None:
    (folder / "src").mkdir()
    for i, name in enumerate(("walk_a", "walk_b", "walk_c")):
        m = synthetic_motion("walk", seconds=SEED_FRAMES_SECONDS, fps=60.0, seed=i)
        m.save(folder / "src" / f"{name}.npz")
        _normalise_zip(folder / "src" / f"{name}.npz")


def _dataset_mutate(rng, ds: Path, seed_dir: Path) -> str:
    case = ds.parent
    target = _choice(rng, ("manifest", "manifest", "manifest", "stale", "stale", "list", "list", "symlink"))
    manifest = ds / "manifest.json"
    if target == "stale":  # a clip of an "earlier build" that the rebuild will clean up
        doc = json.loads(manifest.read_text())
        file = _choice(rng, (str(case / "canary.txt"), "../canary.txt", "../src/walk_a.npz", "user_notes.txt",
                             "motions/../../canary.txt", "link/canary2.txt", "", ".", "..", "motions",
                             "x" * 300 + ".npz", "\u00e9.npz"))
        if file.startswith("link/"):
            (ds / "link").symlink_to(case / "elsewhere", target_is_directory=True)
        doc["clips"]["old_clip"] = {**doc["clips"]["walk_a"], "name": "old_clip", "file": file}
        manifest.write_text(json.dumps(doc, indent=1))
        return f"manifest: a stale clip with file {file[:60]!r}"
    if target == "symlink":  # a clip file replaced by a link out of the folder
        clip = ds / "motions" / "walk_a.npz"
        clip.unlink()
        clip.symlink_to(case / "canary.txt")
        return "motions/walk_a.npz is a symlink to a file outside"
    if target == "list":
        split = _choice(rng, ("train", "test"))
        path = ds / f"{split}.txt"
        text = path.read_text()
        op = _choice(rng, ("outside", "text", "text", "bytes"))
        if op == "outside":
            line = _choice(rng, ("../canary.txt", str(case / "canary.txt"), "../src/walk_a.npz", "motions/../../x.npz",
                                 "x" * 300 + ".npz", "manifest.json", "", "motions", "/dev/zero"))
            path.write_text(text + line + "\n")
            return f"{split}.txt lists {line[:60]!r}"
        data, what = mutate_text(rng, text) if op == "text" else mutate_bytes(rng, text.encode())
        path.write_bytes(data)
        return f"{split}.txt: {what}"
    doc = json.loads(manifest.read_text())
    if rng.random() < 0.3:
        clip = _choice(rng, sorted(doc["clips"]))
        key = _choice(rng, ("file", "status", "split", "frames", "converter", "size", "mtime", "source"))
        value = _choice(rng, POISON_JSON + (str(case / "canary.txt"), "../canary.txt", "../ds"))
        doc["clips"][clip][key] = value
        manifest.write_text(json.dumps(doc).replace("\udcff", "?"))
        return f"manifest: clips/{clip}/{key} -> {repr(value)[:30]}"
    data, what = mutate_json(rng, doc)
    manifest.write_bytes(data)
    return f"manifest: {what}"


def _read_dataset(ds: Path):
    """What ``train``/``eval`` and ``data build`` read of a data set folder: the split lists, the manifest, and
    a rebuild over it (which cleans up an earlier build's clips). Each runs even when another raised; files
    outside the folder, or not written by the project, that changed make the result garbage whatever
    was raised, else the first error is raised."""
    from avatarposer.data import dataset

    case = ds.parent
    before = _canaries_state(case)
    lists, errors = {}, []
    reads = [(f"{split}.txt", lambda split=split: lists.__setitem__(split, read_dataset_list(ds, split)))
             for split in ("train", "test")]
    reads.append(("manifest", lambda: (getattr(dataset, "read_manifest", None) or dataset._read_manifest)(ds)))
    reads.append(("rebuild", lambda: build_dataset([case / "src"], ds, workers=1, progress=False, test_fraction=0.34)))
    for _, read in reads:
        try:
            read()
        except Exception as exc:  # noqa: BLE001: MemoryError and the like still end the read
            errors.append(exc)
    touched = [str(p) for p, data in before.items() if _file_bytes(p) != data]
    if errors and not touched:
        raise errors[0]
    return DatasetRead(ds, lists, touched)


def _file_bytes(path: Path) -> bytes | None:
    try:
        return path.read_bytes() if path.is_file() else None
    except OSError:
        return None


def _canaries_state(case: Path) -> dict[Path, bytes | None]:
    """The bytes of every file the project must not touch (see :func:`_canaries`)."""
    return {p: _file_bytes(p) for p in _canaries(case)}


# the table ------------------------------------------------------------------------------
def _readers() -> list[Reader]:
    motion_npz = _npz_reader("motion .npz", "m.npz", _seed_motion_file, Motion.load,
                             "from avatarposer.data.motion import Motion; Motion.load({path!r})", _motion_physical,
                             _motion_bombs)
    amass = _npz_reader("AMASS .npz", "a_poses.npz", _seed_amass, load_motion_file,
                        "from avatarposer.data.dataset import load_motion_file; load_motion_file({path!r})",
                        _amass_physical, _amass_bombs)
    return [
        motion_npz,
        Reader("tracker CSV", "log.csv", _seed_tracker_csv, _tracker_csv_mutate,
               _read_tracker_csv,
               "from avatarposer.headset.features import load_tracker_log; load_tracker_log({path!r})"),
        Reader("tracker .npz", "log.npz", _seed_tracker_npz, _tracker_npz_mutate,
               lambda p: load_tracker_log(p, allow_missing=True),
               "from avatarposer.headset.features import load_tracker_log; load_tracker_log({path!r}, allow_missing=True)"),
        Reader("calibration JSON", "calib.json", _seed_calibration, _calibration_mutate, Calibration.load,
               "from avatarposer.headset.calibration import Calibration; Calibration.load({path!r})"),
        Reader("joint map JSON", "map.json", _seed_joint_map, _joint_map_mutate, _read_joint_map,
               "from avatarposer.data.retarget import load_joint_map, retarget_bvh; load_joint_map({path!r}); "
               "retarget_bvh({bvh!r}, joint_map={path!r})",
               names=lambda p: (str(p), str(_JOINT_MAP_BVH[0]))),  # the map, or the BVH it was used on
        Reader("checkpoint", "model.pt", _seed_checkpoint, _checkpoint_mutate, load_checkpoint,
               "from avatarposer.learn.checkpoint import load_checkpoint; load_checkpoint({path!r})"),
        Reader("official .pth", "official.pth", _seed_official, _official_mutate, load_official_state_dict,
               "from avatarposer.learn.checkpoint import load_official_state_dict; load_official_state_dict({path!r})"),
        Reader("PHC .pkl", "clip.pkl", _seed_phc, _phc_mutate, lambda p: load_phc(p, trust=True),
               "from sim_eval.export import load_phc; load_phc({path!r}, trust=True)"),
        amass,
        Reader("BVH", "clip.bvh", _seed_bvh, _bvh_mutate, _read_bvh,
               "from avatarposer.data.bvh import parse_bvh; from avatarposer.data.retarget import retarget_bvh; "
               "parse_bvh({path!r}); retarget_bvh({path!r})"),
        Reader("dataset folder", "ds", _seed_dataset, _dataset_mutate, _read_dataset,
               "import sys; sys.path.insert(0, 'scripts'); import fuzz_readers; fuzz_readers._read_dataset("
               "__import__('pathlib').Path({path!r}))", prepare=_dataset_prepare),
    ]


_JOINT_MAP_BVH: list[Path] = [Path()]  # the seed BVH the joint map reader retargets (set by campaign())


def _read_joint_map(path: Path):
    """The joint map, and the seed BVH retargeted with it (where a bad map's entries are used)."""
    return load_joint_map(path), retarget_bvh(_JOINT_MAP_BVH[0], joint_map=str(path))


def _read_tracker_csv(path: Path):
    """Odd cases read with ``allow_missing`` (a live replay), even ones without (an offline log)."""
    return load_tracker_log(path, allow_missing=bool(int(path.parent.name) % 2))


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name).strip("_")


# ---------------------------------------------------------------------- children ---
def _is_typed(exc: BaseException) -> bool:
    if isinstance(exc, FileNotFoundError):
        return True
    return isinstance(exc, ValueError) and any(
        c is not ValueError and issubclass(c, ValueError)
        and c.__module__.split(".")[0] in ("avatarposer", "sim_eval", "mjcf")
        for c in type(exc).__mro__)


_MEMORY_WORDS = ("can't allocate memory", "cannot allocate memory", "not enough memory", "bad_alloc",
                 "out of memory", "unable to allocate")


def run_case(reader: Reader, index: int, seed: int, case: Path, seed_dir: Path, memory_bytes: int,
             cpu_seconds: float | None = None, ready: Callable[[str], None] | None = None) -> dict:
    """In the child: make case ``index``, read it under the memory (and CPU-time) limit, classify.

    Returns the record. ``ready(mutation)`` is called once the input is written, just before the read.
    """
    rng = np.random.default_rng([seed, zlib.crc32(reader.name.encode()), index])
    case.mkdir(parents=True)
    path = case / reader.filename
    if reader.prepare is not None:
        reader.prepare(case, seed_dir)
    record = {"reader": reader.name, "case": index}
    try:
        record["mutation"] = reader.mutate(rng, path, seed_dir)
    except Exception as exc:  # a bug of this script, not of the reader
        record.update(outcome="campaign error", exception=type(exc).__name__, message=str(exc)[:300],
                      traceback=traceback.format_exc()[-3000:])
        return record
    if ready is not None:
        ready(record["mutation"])
    if cpu_seconds is not None:  # SIGXCPU ends the child past this much CPU time for the read
        used = resource.getrusage(resource.RUSAGE_SELF)
        resource.setrlimit(resource.RLIMIT_CPU, (math.ceil(used.ru_utime + used.ru_stime + cpu_seconds),
                                                 resource.getrlimit(resource.RLIMIT_CPU)[1]))
    resource.setrlimit(resource.RLIMIT_AS, (memory_bytes, resource.getrlimit(resource.RLIMIT_AS)[1]))  # soft limit
    start = time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            result = reader.read(path)
            problem = physical_problem(result)
    except MemoryError:
        record.update(outcome="hang or memory", exception="MemoryError", message="",
                      traceback=traceback.format_exc()[-3000:])
    except BaseException as exc:  # noqa: BLE001: classify everything
        message = str(exc)
        record.update(exception=f"{type(exc).__module__}.{type(exc).__name__}", message=message[:600],
                      traceback=traceback.format_exc()[-4000:])
        if any(w in message.lower() for w in _MEMORY_WORDS):
            record["outcome"] = "hang or memory"
        elif not _is_typed(exc):
            record["outcome"] = "untyped crash"
        elif not any(name in message for name in reader.names(path)):
            record.update(outcome="untyped crash", why="typed error does not name the file")
        elif len(functools.reduce(lambda m, n: m.replace(n, "<file>"), reader.names(path), message)) > MAX_MESSAGE:
            record.update(outcome="untyped crash", why=f"typed error of {len(message)} characters")
        else:
            record["outcome"] = "typed error"
    else:
        record["outcome"] = "silent garbage" if problem else "accepted"
        if problem:
            record["problem"] = problem
    record["seconds"] = round(time.perf_counter() - start, 3)
    record["maxrss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // 1024
    return record


def _child(reader, index, seed, case, seed_dir, memory_bytes, cpu_seconds, fd) -> None:
    """Forked child: run the case, write its record as JSON to ``fd``, exit without cleanup."""
    code = 0
    try:
        os.setpgid(0, 0)
        out = os.open(os.devnull, os.O_WRONLY)
        log = os.open(case.parent / f"{case.name}.log", os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(out, 0)
        os.dup2(log, 1)
        os.dup2(log, 2)
        def ready(mutation: str) -> None:  # the parent's clock starts here, not while the input is made
            line = json.dumps({"mutation": mutation}, default=str).encode() + b"\n"
            while line:
                line = line[os.write(fd, line):]

        record = run_case(reader, index, seed, case, seed_dir, memory_bytes, cpu_seconds, ready)
        data = json.dumps(record, default=str).encode()
        resource.setrlimit(resource.RLIMIT_AS, (resource.getrlimit(resource.RLIMIT_AS)[1],) * 2)
        while data:
            data = data[os.write(fd, data):]
    except BaseException:  # noqa: BLE001
        traceback.print_exc()
        code = 3
    finally:
        os._exit(code)


# ------------------------------------------------------------------------ parent ---
@dataclasses.dataclass
class _Running:
    reader: Reader
    index: int
    case: Path
    fd: int
    start: float
    chunks: list
    mutation: str | None = None  # set when the child says its input is ready; the time limit starts then


def _finish(run: _Running, status: int, rusage, timed_out: bool, timeout: float) -> dict:
    data = b"".join(run.chunks)
    if run.mutation is not None:  # past the "input ready" line
        data = data.partition(b"\n")[2]
    base = {"reader": run.reader.name, "case": run.index, "seconds": round(time.monotonic() - run.start, 2),
            "maxrss_mb": rusage.ru_maxrss // 1024, "mutation": run.mutation}
    if timed_out and run.mutation is None:
        return {**base, "outcome": "campaign error", "exception": f"making the input took over {MAKE_TIMEOUT:g} s"}
    if timed_out:
        return {**base, "outcome": "hang or memory", "exception": f"over {WALL_FACTOR * timeout:g} s wall clock"}
    try:
        record = json.loads(data)
    except ValueError:
        sig = os.WTERMSIG(status) if os.WIFSIGNALED(status) else None
        if sig == signal.SIGXCPU:
            return {**base, "outcome": "hang or memory", "exception": f"over {timeout:g} s of CPU time"}
        killed = sig == signal.SIGKILL
        name = signal.Signals(sig).name if sig else f"exit {os.WEXITSTATUS(status)}"
        return {**base, "outcome": "hang or memory" if killed else "untyped crash",
                "exception": f"child died ({name})", "traceback": _tail(run.case.parent / f"{run.case.name}.log")}
    record["maxrss_mb"] = max(record.get("maxrss_mb", 0), base["maxrss_mb"])
    return record


def _tail(path: Path, n: int = 3000) -> str:
    try:
        return path.read_bytes()[-n:].decode("utf-8", "replace")
    except OSError:
        return ""


def campaign(readers: list[Reader], n: int, seed: int, jobs: int, timeout: float, memory_gb: float, out: Path,
             keep: int, progress: bool, resume: bool = False) -> list[dict]:
    """Run ``n`` cases of each reader; returns the records (also written to ``out/results.jsonl``).

    ``resume``: keep the records already in ``out/results.jsonl`` (of a run with the same seed that was
    stopped) and run only the cases it lacks.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the children are forked: one thread each, and no OpenMP pool to inherit
    try:
        return _campaign(readers, n, seed, jobs, timeout, memory_gb, out, keep, progress, resume)
    finally:
        torch.set_num_threads(threads)


def _campaign(readers, n, seed, jobs, timeout, memory_gb, out, keep, progress, resume) -> list[dict]:
    seeds = out / "seeds"
    work = out / "work"
    for r in readers:
        folder = seeds / _slug(r.name)
        if not folder.is_dir():
            tmp = folder.with_name(folder.name + ".tmp")
            shutil.rmtree(tmp, ignore_errors=True)
            tmp.mkdir(parents=True)
            r.seed(tmp)
            tmp.rename(folder)
    _JOINT_MAP_BVH[0] = seeds / _slug("joint map JSON") / "seed.bvh"
    _BOMB_CACHE[0] = seeds / "bombs"
    names = {r.name for r in readers}
    old = [json.loads(line) for line in open(out / "results.jsonl")] if resume and (out / "results.jsonl").is_file() \
        else []
    old = [x for x in old if x["reader"] in names and x["case"] < n]
    done = {(x["reader"], x["case"]) for x in old}
    todo = [(r, i) for i in range(n) for r in readers if (r.name, i) not in done]  # interleaved: rows fill at once
    memory = int(memory_gb * 2**30)
    records, running, kept = list(old), {}, {}
    results = open(out / "results.jsonl", "w")
    for x in old:
        results.write(json.dumps(x, default=str) + "\n")
    t0 = time.monotonic()
    try:
        while todo or running:
            while todo and len(running) < jobs:
                reader, index = todo.pop(0)
                case = work / _slug(reader.name) / f"{index:05d}"
                shutil.rmtree(case, ignore_errors=True)
                case.parent.mkdir(parents=True, exist_ok=True)
                rfd, wfd = os.pipe()
                pid = os.fork()
                if pid == 0:
                    os.close(rfd)
                    _child(reader, index, seed, case, seeds / _slug(reader.name), memory, timeout, wfd)
                os.close(wfd)
                running[pid] = _Running(reader, index, case, rfd, time.monotonic(), [])
            now = time.monotonic()
            wait = max(0.0, min(r.start + (WALL_FACTOR * timeout if r.mutation is not None else MAKE_TIMEOUT) - now
                                for r in running.values()))
            ready, _, _ = select.select([r.fd for r in running.values()], [], [], min(wait, 1.0))
            for pid, run in list(running.items()):
                done = timed_out = False
                if run.fd in ready:
                    chunk = os.read(run.fd, 1 << 16)
                    if chunk:
                        run.chunks.append(chunk)
                        if run.mutation is None and b"\n" in chunk:
                            run.mutation = json.loads(b"".join(run.chunks).partition(b"\n")[0])["mutation"]
                            run.start = time.monotonic()
                    else:
                        done = True
                limit = WALL_FACTOR * timeout if run.mutation is not None else MAKE_TIMEOUT
                if not done and time.monotonic() - run.start > limit:
                    with _suppress():
                        os.killpg(pid, signal.SIGKILL)
                    done = timed_out = True
                if not done:
                    continue
                _, status, rusage = os.wait4(pid, 0)
                if timed_out:
                    with _suppress():
                        os.killpg(pid, signal.SIGKILL)
                os.close(run.fd)
                del running[pid]
                record = _finish(run, status, rusage, timed_out, timeout)
                _keep_example(record, run, out, kept, keep)
                shutil.rmtree(run.case, ignore_errors=True)
                with _suppress():
                    (run.case.parent / f"{run.case.name}.log").unlink()
                records.append(record)
                results.write(json.dumps({k: v for k, v in record.items() if k != "traceback"}, default=str) + "\n")
                results.flush()  # a stopped run keeps what it did (--resume)
                if progress and len(records) % 50 == 0:
                    print(f"  {len(records)}/{n * len(readers)} cases, {time.monotonic() - t0:.0f} s", file=sys.stderr,
                          flush=True)
    finally:
        results.close()
        for pid in running:
            with _suppress():
                os.killpg(pid, signal.SIGKILL)
    shutil.rmtree(work, ignore_errors=True)
    return records


class _suppress:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return exc[0] is not None and issubclass(exc[0], OSError)


def _keep_example(record: dict, run: _Running, out: Path, kept: dict, keep: int) -> None:
    """Copy a non-typed, non-accepted case's input with its traceback and a one-line reproduction."""
    outcome = record.get("outcome")
    if outcome in ("typed error", "accepted"):
        return
    key = (run.reader.name, outcome)
    kept[key] = kept.get(key, 0) + 1
    if kept[key] > keep:
        return
    dest = out / "examples" / _slug(run.reader.name) / _slug(outcome) / f"{run.index:05d}"
    shutil.rmtree(dest, ignore_errors=True)
    dest.mkdir(parents=True)
    src = run.case / run.reader.filename
    for item in run.case.iterdir() if run.case.is_dir() else []:
        if item.is_file() and not item.is_symlink() and item.stat().st_size > 200 * 2**20:
            continue
        target = dest / item.name
        if item.is_dir() and not item.is_symlink():
            shutil.copytree(item, target, symlinks=True)
        else:
            shutil.copy2(item, target, follow_symlinks=False)
    path = dest / src.name
    record["example"] = str(dest)
    record["repro"] = run.reader.repro.format(path=str(path), bvh=str(_JOINT_MAP_BVH[0]))
    (dest / "record.json").write_text(json.dumps({k: v for k, v in record.items() if k != "traceback"}, indent=1,
                                                 default=str))
    (dest / "traceback.txt").write_text(record.get("traceback", "") or record.get("exception", ""))
    (dest / "repro.txt").write_text(f"cd {Path(__file__).resolve().parents[1]} && MUJOCO_GL=osmesa .venv/bin/python "
                                    f"-c \"{record['repro']}\"\n")


def table(records: list[dict], readers: list[Reader]) -> str:
    """The markdown table of outcomes per reader."""
    lines = ["| reader | cases | " + " | ".join(OUTCOMES) + " | max RSS MB | s per case |",
             "|---|---|" + "---|" * (len(OUTCOMES) + 2)]
    for r in readers:
        rows = [x for x in records if x["reader"] == r.name]
        if not rows:
            continue
        counts = [sum(x.get("outcome") == o for x in rows) for o in OUTCOMES]
        other = len(rows) - sum(counts)
        rss = max(x.get("maxrss_mb", 0) for x in rows)
        sec = np.mean([x.get("seconds", 0) for x in rows])
        cells = [str(c) if o in ("typed error", "accepted") or not c else f"**{c}**" for o, c in zip(OUTCOMES, counts)]
        lines.append(f"| {r.name} | {len(rows)}{f' ({other} campaign errors)' if other else ''} | "
                     + " | ".join(cells) + f" | {rss} | {sec:.2f} |")
    return "\n".join(lines)


def findings(records: list[dict]) -> str:
    """One line per distinct failure (reader, outcome, exception): count, a mutation, the reproduction."""
    groups: dict[tuple, list[dict]] = {}
    for x in records:
        if x.get("outcome") in ("typed error", "accepted"):
            continue
        what = x.get("problem") or x.get("why") or ""
        key = (x["reader"], x.get("outcome"), x.get("exception", ""), _kind(what))
        groups.setdefault(key, []).append(x)
    lines = []
    for (reader, outcome, exc, what), xs in sorted(groups.items(), key=lambda kv: (kv[0][0], -len(kv[1]))):
        first = next((x for x in xs if x.get("repro")), xs[0])
        msg = (first.get("problem") or first.get("why") or first.get("message") or "").replace("\n", " ")[:160]
        lines.append(f"- {reader} | {outcome} | {exc or '-'} x{len(xs)} | e.g. case {first['case']}: "
                     f"{(first.get('mutation') or '?')[:100]} | {msg}"
                     + (f"\n  `{first['repro']}`" if first.get("repro") else ""))
    return "\n".join(lines)


def _kind(text: str) -> str:
    return " ".join(w for w in text.split()[:4] if not any(c.isdigit() for c in w))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n", type=int, default=1000, help="mutated inputs per reader (default 1000)")
    parser.add_argument("--seed", type=int, default=0, help="campaign seed (default 0)")
    parser.add_argument("--jobs", type=int, default=len(os.sched_getaffinity(0)), help="children at once (cores)")
    parser.add_argument("--timeout", type=float, default=20.0,
                        help=f"CPU seconds per read (default 20; the wall clock may run {WALL_FACTOR:g} times that)")
    parser.add_argument("--memory-gb", type=float, default=4.0, help="address-space limit per read (default 4)")
    parser.add_argument("--out", type=Path, help="output folder (default: a new temporary folder)")
    parser.add_argument("--readers", help="comma-separated reader names (default all), e.g. 'BVH,tracker CSV'")
    parser.add_argument("--keep", type=int, default=20, help="examples kept per reader and outcome (default 20)")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    parser.add_argument("--resume", action="store_true",
                        help="keep the results already in --out (a stopped run, same seed) and run the missing cases")
    args = parser.parse_args(argv)
    if args.n < 1 or args.jobs < 1 or not args.timeout > 0 or not args.memory_gb > 0:
        parser.error("--n, --jobs, --timeout and --memory-gb must be positive")
    readers = _readers()
    if args.readers:
        wanted = [w.strip() for w in args.readers.split(",")]
        unknown = [w for w in wanted if w not in {r.name for r in readers}]
        if unknown:
            parser.error(f"unknown readers {unknown}; readers: {', '.join(r.name for r in readers)}")
        readers = [r for r in readers if r.name in wanted]
    out = args.out or Path(tempfile.mkdtemp(prefix="fuzz_readers_"))
    out.mkdir(parents=True, exist_ok=True)
    start = time.monotonic()
    if args.resume and args.out is None:
        parser.error("--resume needs the --out folder of the stopped run")
    records = campaign(readers, args.n, args.seed, args.jobs, args.timeout, args.memory_gb, out, args.keep,
                       not args.quiet, args.resume)
    wall = time.monotonic() - start
    text = (f"{args.n} inputs per reader, seed {args.seed}, {args.jobs} jobs, {args.timeout:g} s and "
            f"{args.memory_gb:g} GB per read, {wall:.0f} s wall\n\n{table(records, readers)}\n")
    (out / "table.md").write_text(text + "\n## findings\n" + findings(records) + "\n")
    print(text)
    print(f"examples, findings and results.jsonl in {out}")
    bad = sum(x.get("outcome") not in ("typed error", "accepted") for x in records)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
