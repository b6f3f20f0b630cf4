"""Property-based fuzzing of every file reader: garbage in gives the reader's typed error, naming the file.

Each test writes one small file per example (random keys, shapes, dtypes and values, or a valid file
then mutated: truncated, bytes flipped or inserted, non-UTF-8 bytes, tokens replaced, npy headers that
declare huge arrays, object arrays, wrong dtypes, NaN and inf) and reads it. Reading may succeed; the
only exception allowed is the reader's own error type, and its message must name the file and stay short.
What is accepted must be physically plausible (``skeleton``'s ranges and checks). Warnings of numpy
(overflow, invalid values) are errors here: they mean a NaN slipped past the checks.

``scripts/fuzz_readers.py`` is the long campaign (1,000 inputs per reader in child processes with time
and memory limits, real zip bombs included); these tests are its fast, in-process sample.
"""
from __future__ import annotations

import functools
import io
import json
import math
import os
import shutil
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse
import torch
from hypothesis import HealthCheck, given, settings, strategies as st

from avatarposer.data.amass import AmassFileError, load_amass
from avatarposer.data.body_model import BodyModelError, load_body_model
from avatarposer.data.bvh import MAX_OFFSET, BvhError, parse_bvh
from avatarposer.headset.calibration import Calibration, CalibrationError
from avatarposer.data.dataset import DatasetError, build_dataset, read_dataset_list, read_manifest
from avatarposer.headset.devices import DEFAULT_OFFSETS
from avatarposer.headset.features import TrackerLogError, TrackerSignals, load_tracker_log, save_tracker_log
from avatarposer.learn.networks import AvatarPoser, build_model
from avatarposer.learn.checkpoint import CheckpointError, checkpoint_state, load_checkpoint, load_official_state_dict
from avatarposer.data.motion import Motion, MotionFileError
from avatarposer.data.retarget import RetargetError, export_bvh, load_joint_map, retarget_bvh
from avatarposer.geometry.skeleton import (FPS_RANGE, HEAD, JOINT_NAMES, MAX_BVH_JOINTS, MAX_FRAMES, MAX_MESSAGE_CHARS,
                                           MAX_POSITION, MAX_REST_COORD, MAX_ROOT_SPEED, MAX_ROTVEC_NORM,
                                           NEUTRAL_REST_JOINTS, PARENTS, check_rest_plausible, check_root_speed)
from avatarposer.data.synthetic import synthetic_motion
from sim_eval.export import ExportFileError, export_phc, load_phc

# One file per example, overwritten: the fixture's folder serves all examples. No example database: it
# would write each example to disk, doubling the run time.
# AVATARPOSER_FUZZ_SCALE: the share of the examples drawn (scripts/test.sh: 0.2; --all and CI: 1).
SCALE = float(os.environ.get("AVATARPOSER_FUZZ_SCALE", "1"))


def examples(n: int) -> int:
    """``n`` examples scaled by ``SCALE``, at least 10."""
    return max(10, round(n * SCALE))


FUZZ = settings(max_examples=examples(1000), deadline=None, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture])
# The readers added later draw fewer examples, so the file's run time stays about what it was (60-70 s of
# CPU); each of their examples costs more (a torch file, a retarget, a data set rebuild).
FUZZ_FEW = settings(FUZZ, max_examples=examples(300))
FUZZ_SLOW = settings(FUZZ, max_examples=examples(100))

SCALES = (0.0, 1e-3, 0.3, 1.0, 30.0, 1e3, 1e30, 1e300)
POISON = (math.nan, math.inf, -math.inf, 1e308, -1e300, 0.0)
DTYPES = ("f8", "f4", "f2", "i8", "u1", "?", "c16", "U4", "S4", "O", ">f8", "M8[s]")
BOOLS = st.booleans()


@functools.lru_cache(maxsize=None)
def _ints(low: int, high: int):
    return st.integers(low, high)


def _pick(draw, options):
    """One of ``options`` (shrinking towards the first)."""
    return options[draw(_ints(0, len(options) - 1))]


def _read(reader, error, path: Path, names=None):
    """``reader(path)``; passes if it returns or raises ``error`` naming ``path`` (or one of ``names``) in a
    message of at most a few hundred characters; anything else fails."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # numpy overflow / invalid value
        try:
            return reader(path)
        except error as exc:
            message = str(exc)
            assert any(str(n) in message for n in (names or [path])), \
                f"{type(exc).__name__} does not name the file: {message[:300]}"
            assert len(message) <= MAX_MESSAGE_CHARS + 2 * len(str(path)), \
                f"{type(exc).__name__} message of {len(message)} characters: {message[:300]}..."
    return None


def _shape(draw, shape: tuple[int, ...]):
    """``shape``, or it with a dimension changed, dropped or added."""
    how = _pick(draw, ("same", "same", "same", "resize", "drop", "add", "scalar"))
    shape = list(shape)
    if how == "resize" and shape:
        shape[draw(_ints(0, len(shape) - 1))] = draw(_ints(0, 5))
    elif how == "drop" and shape:
        shape.pop(draw(_ints(0, len(shape) - 1)))
    elif how == "add":
        shape.insert(draw(_ints(0, len(shape))), draw(_ints(1, 3)))
    elif how == "scalar":
        shape = []
    return tuple(shape)


@functools.lru_cache(maxsize=None)  # one strategy object per signature: hypothesis validates each once
@st.composite
def arrays(draw, shape: tuple[int, ...], dtype: str = "f8", scale: float = 1.0):
    """Mostly a plausible ``shape`` ``dtype`` array of about ``scale``; sometimes a wrong shape, dtype,
    magnitude, or a NaN/inf/huge value in one place."""
    shape = _shape(draw, shape)
    dtype = _pick(draw, (dtype,) * 6 + DTYPES)
    scale = _pick(draw, (scale,) * 4 + SCALES)
    rng = np.random.default_rng(draw(_ints(0, 2**16)))
    a = np.array(rng.normal(0.0, 1.0, shape) * scale)  # an array even for shape (), so poison can be set
    if a.size and draw(BOOLS):
        a.flat[draw(_ints(0, a.size - 1))] = _pick(draw, POISON)
    if a.size and draw(_ints(0, 19)) == 0:
        a[...] = _pick(draw, POISON)  # all NaN, all inf, ...
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if dtype in ("U4", "S4", "O"):
            return a.astype(dtype) if dtype != "O" else np.array(a.tolist() if a.ndim else [a.item()], dtype=object)
        if dtype == "M8[s]":
            return np.nan_to_num(a).astype("i8").astype(dtype)
        return a.astype(dtype)


NON_UTF8 = (b"\xff", b"\xc3\x28", b"\xed\xa0\x80", b"\xf0\x28\x8c\xbc", b"\x80", b"\xc0\xaf", b"\xfe\xff")


def _mutate(draw, data: bytes, text: bool = False) -> bytes:
    """``data``, or it truncated, with bytes overwritten or inserted, emptied, or (``text``) with bytes that
    are not UTF-8."""
    how = _pick(draw, ("keep", "keep", "keep", "truncate", "flip", "empty", "insert")
                + (("non_utf8",) * 2 if text else ()))
    if how == "truncate":
        return data[:draw(_ints(0, max(len(data) - 1, 0)))]
    if how == "flip" and data:
        out = bytearray(data)
        for _ in range(draw(_ints(1, 8))):
            out[draw(_ints(0, len(out) - 1))] = draw(_ints(0, 255))
        return bytes(out)
    if how == "empty":
        return b""
    if how in ("insert", "non_utf8"):
        at = draw(_ints(0, len(data)))
        junk = _pick(draw, NON_UTF8) if how == "non_utf8" else \
            bytes(draw(_ints(0, 255)) for _ in range(draw(_ints(1, 8))))
        return data[:at] + junk + data[at:]
    return data


EXTRA_KEYS = st.dictionaries(st.sampled_from(("extra", "x", "poses_", "time")), arrays((2,)), max_size=2)
# Leading dimensions an npy header may declare over a payload of a few bytes: np.load would allocate them.
HUGE_FRAMES = (MAX_FRAMES + 1, 10**9, 2**40, 10**15)


def _npy(draw, value) -> bytes:
    """``value`` as .npy bytes; 1 time in 15 its header declares a huge array over the same short data."""
    buffer = io.BytesIO()
    value = np.asanyarray(value)
    np.lib.format.write_array(buffer, value, allow_pickle=True)
    data = buffer.getvalue()
    if value.dtype.hasobject or draw(_ints(0, 14)):
        return data
    shape = (_pick(draw, HUGE_FRAMES), *value.shape[1:])
    header = repr({"descr": np.lib.format.dtype_to_descr(value.dtype), "fortran_order": False, "shape": shape})
    payload = data[10 + int.from_bytes(data[8:10], "little"):]  # after the v1 magic, length and header
    raw = header.encode("latin1") + b" " * (-(len(header) + 11) % 64) + b"\n"
    return b"\x93NUMPY\x01\x00" + len(raw).to_bytes(2, "little") + raw + payload


def _write_npz(draw, path: Path, arrays_by_key: dict) -> Path:
    """``arrays_by_key`` (each key dropped 1 time in 10, plus stray keys) saved to ``path`` (stored or deflated,
    sometimes with a header declaring a huge array), then maybe mutated."""
    keys = [k for k in arrays_by_key if draw(_ints(0, 9))]  # each key dropped 1 time in 10
    extra = {k: v for k, v in draw(EXTRA_KEYS).items() if k not in keys}
    buffer = io.BytesIO()
    compression = _pick(draw, (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED))
    with warnings.catch_warnings(), zipfile.ZipFile(buffer, "w", compression) as z:
        warnings.simplefilter("ignore")
        for k, v in [(k, arrays_by_key[k]) for k in keys] + list(extra.items()):
            z.writestr(f"{k}.npy", _npy(draw, v))
    path.write_bytes(_mutate(draw, buffer.getvalue()))
    return path


# -------------------------------------------------------------------- Motion ---
@FUZZ
@given(st.data())
def test_motion_load_never_crashes(tmp_path, data):
    t = data.draw(_ints(1, 3))
    fields = {"poses": data.draw(arrays((t, 22, 3))), "trans": data.draw(arrays((t, 3))),
              "rest_joints": data.draw(arrays((22, 3), scale=0.5)), "fps": data.draw(arrays((), scale=60.0)),
              "source": _pick(data.draw, (np.str_("x"), np.bytes_(b"bvh"), np.arange(3), np.array(["a", "b"])))}
    path = _write_npz(data.draw, tmp_path / "m.npz", fields)
    _check_motion(_read(Motion.load, MotionFileError, path))


def _check_motion(motion: Motion | None) -> None:
    """An accepted motion is in range and plausible (an upright body, the root under MAX_ROOT_SPEED), and its
    forward kinematics finite."""
    if motion is not None:
        assert np.linalg.norm(motion.poses, axis=-1).max() <= MAX_ROTVEC_NORM and motion.num_frames <= MAX_FRAMES
        assert np.abs(motion.trans).max() <= MAX_POSITION and FPS_RANGE[0] <= motion.fps <= FPS_RANGE[1]
        check_rest_plausible(motion.rest_joints, "accepted motion")
        check_root_speed(motion.trans, motion.fps, "accepted motion")
        pos, _ = motion.forward_kinematics()
        assert np.isfinite(pos).all()


@pytest.mark.parametrize("field,value", [("poses", 1e300), ("poses", 2e3), ("trans", 1e30), ("rest_joints", 1e30),
                                         ("rest_joints", 11.0)])
def test_motion_in_memory_rejects_huge_values(field, value):
    args = {"poses": np.zeros((2, 22, 3)), "trans": np.zeros((2, 3)), "rest_joints": NEUTRAL_REST_JOINTS.copy(),
            "fps": 30.0, "source": "mem"}
    args[field] = np.full_like(args[field], value)
    with pytest.raises(MotionFileError, match=f"mem: {field} beyond"):
        Motion(**args)


# ----------------------------------------------------------------------- BVH ---
CHANNEL_SETS = (("Zrotation", "Xrotation", "Yrotation"),
                ("Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation"), ("Yrotation",), ())
GARBAGE = ("nan", "inf", "-1e400", "1e30", "abc", "{", "}", "CHANNELS", "7", "-1", "JOINT", "End", "ROOT", "1_0",
           "\u00b2", "0x10", "MOTION", "Frames:", "")


@st.composite
def bvh_texts(draw) -> str:
    """A small valid BVH (random tree, channels, values), then maybe mutated; or a deep chain."""
    if draw(_ints(0, 19)) == 0:  # a deep chain, over or under the joint limit
        n = _pick(draw, (3, 999, 1000, 1001, 1500))
        lines = ["HIERARCHY", "ROOT j0", "{", "OFFSET 0 0 0", "CHANNELS 1 Zrotation"]
        for i in range(1, n):
            lines += [f"JOINT j{i}", "{", "OFFSET 0 1 0", "CHANNELS 1 Zrotation"]
        lines += ["End Site", "{", "OFFSET 0 1 0", "}"] + ["}"] * n + ["MOTION", "Frames: 1", "Frame Time: 0.01",
                                                                        " ".join(["0"] * n)]
        return "\n".join(lines) + "\n"
    n = draw(_ints(1, 5))
    parents = [-1] + [draw(_ints(0, j - 1)) for j in range(1, n)]
    channels = [_pick(draw, CHANNEL_SETS) for _ in range(n)]
    offset_scale = _pick(draw, (10.0,) * 5 + SCALES)
    rng = np.random.default_rng(draw(_ints(0, 2**16)))
    lines = ["HIERARCHY"]

    def emit(j: int, depth: int) -> None:
        pad = "  " * depth
        lines.append(f"{pad}{'ROOT' if j == 0 else 'JOINT'} j{j}")
        lines.append(pad + "{")
        lines.append(pad + "  OFFSET " + " ".join(f"{v:g}" for v in rng.normal(0, offset_scale, 3)))
        lines.append(f"{pad}  CHANNELS {len(channels[j])} {' '.join(channels[j])}")
        kids = [c for c in range(n) if parents[c] == j]
        for c in kids:
            emit(c, depth + 1)
        if not kids:
            lines.extend([pad + "  End Site", pad + "  {", pad + "    OFFSET 0 1 0", pad + "  }"])
        lines.append(pad + "}")

    emit(0, 0)
    frames = draw(_ints(1, 3))
    frame_time = _pick(draw, (1 / 30, 1 / 120, 0.0, -1.0, 1e-300, 1e300, 5.0))
    value_scale = _pick(draw, (30.0,) * 5 + SCALES)
    width = sum(len(c) for c in channels)
    lines += ["MOTION", f"Frames: {frames}", f"Frame Time: {frame_time!r}"]
    lines += [" ".join(f"{v:g}" for v in rng.normal(0, value_scale, width)) for _ in range(frames)]
    for _ in range(draw(_ints(0, 3))):  # token and line mutations
        k = draw(_ints(0, len(lines) - 1))
        how = _pick(draw, ("token", "delete", "duplicate"))
        if how == "token":
            words = lines[k].split() or [""]
            words[draw(_ints(0, len(words) - 1))] = _pick(draw, GARBAGE)
            lines[k] = " ".join(words)
        elif how == "delete":
            del lines[k]
        else:
            lines.insert(k, lines[k])
    return "\n".join(lines) + "\n"


@FUZZ
@given(text=bvh_texts(), data=st.data())
def test_parse_bvh_never_crashes(tmp_path, text, data):
    path = tmp_path / "f.bvh"
    path.write_bytes(_mutate(data.draw, text.encode(), text=True))
    bvh = _read(parse_bvh, BvhError, path)
    if bvh is not None:  # what is accepted is in range, so forward kinematics stays finite
        assert bvh.num_joints <= MAX_BVH_JOINTS and np.abs(bvh.offsets).max() <= MAX_OFFSET
        assert FPS_RANGE[0] <= bvh.fps <= FPS_RANGE[1]
        _, pos = bvh.global_transforms(0.01)
        assert np.isfinite(pos).all()


# ---------------------------------------------------------------- tracker logs ---
def _log_signals(seed: int, frames: int = 4) -> TrackerSignals:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(frames, 3, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    from avatarposer.geometry.rotations import quaternion_to_matrix_np

    return TrackerSignals(quaternion_to_matrix_np(q), rng.normal(0, 1, (frames, 3, 3)), (15, 20, 21), 60.0)


@FUZZ
@given(st.data())
def test_tracker_csv_never_crashes(tmp_path, data):
    path = tmp_path / "log.csv"
    save_tracker_log(_log_signals(data.draw(_ints(0, 2**16))), path)
    lines = path.read_text().splitlines()
    for _ in range(data.draw(_ints(0, 3))):
        k = data.draw(_ints(0, len(lines) - 1))
        cells = lines[k].split(",")
        cells[data.draw(_ints(0, len(cells) - 1))] = _pick(data.draw, 
            GARBAGE + ("1e300", "-1500", "0", "1e-300", "time", "head_px", "1e9"))
        lines[k] = ",".join(cells)
    path.write_bytes(_mutate(data.draw, ("\n".join(lines) + "\n").encode(), text=True))
    allow_missing = data.draw(BOOLS)
    _check_signals(_read(lambda p: load_tracker_log(p, allow_missing=allow_missing), TrackerLogError, path))


def _check_signals(signals: TrackerSignals | None) -> None:
    """Accepted tracker signals are in range: positions, rate, rotations (NaN only where a tracker is lost),
    frames, and the head's speed between the frames where it is present."""
    if signals is not None:
        present = np.ones(signals.positions.shape[:2], bool) if signals.missing is None else ~signals.missing
        assert np.abs(signals.positions[present]).max() <= MAX_POSITION and len(present) <= MAX_FRAMES
        assert np.isfinite(signals.rotations[present]).all() and FPS_RANGE[0] <= signals.fps <= FPS_RANGE[1]
        head = list(signals.joints).index(HEAD)
        frames = np.flatnonzero(present[:, head])
        speed = np.linalg.norm(np.diff(signals.positions[frames, head], axis=0), axis=-1) \
            / np.diff(signals.frame_times()[frames])
        assert (speed <= MAX_ROOT_SPEED).all()


@FUZZ
@given(st.data())
def test_tracker_npz_never_crashes(tmp_path, data):
    t = data.draw(_ints(1, 4))
    fields = {"positions": data.draw(arrays((t, 3, 3))), "quaternions": data.draw(arrays((t, 3, 4))),
              "joints": _pick(data.draw, (np.array([15, 20, 21]), np.array([15, 20, 21, 0]), np.array([15, 15, 21]),
                                                   np.array([15.0, 20.5, 21.0]), np.array([99, 20, 21]),
                                                   np.array(["a", "b", "c"]), np.array([[15, 20, 21]]))),
              "fps": data.draw(arrays((), scale=60.0)), "time": data.draw(arrays((t,), scale=1e-3))}
    if fields["time"].dtype.kind in "iuf" and data.draw(BOOLS):
        with np.errstate(all="ignore"):
            fields["time"] = np.abs(fields["time"]).cumsum()  # increasing, mostly
    path = _write_npz(data.draw, tmp_path / "log.npz", fields)
    _check_signals(_read(lambda p: load_tracker_log(p, allow_missing=True), TrackerLogError, path))


# --------------------------------------------------------------- calibration ---
KEYS_TEXT = st.text(max_size=4)
JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-10**400, 10**400) | st.text(max_size=5)
    | st.sampled_from((0, 1, -1, 1.6, 1e300, -1e300, math.nan, math.inf, 1e-300)),
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(KEYS_TEXT, kids, max_size=3), max_leaves=8)


VALID_CALIBRATION = Calibration(0.0, 1.6, 1.8, 1.7, 1.0, NEUTRAL_REST_JOINTS.copy(),
                                offsets=next(iter(DEFAULT_OFFSETS.values())), residuals={"head_speed_m_s": 0.01})


def _set_random(data, node, value):
    """Replace one randomly chosen value somewhere in the nested dict/list ``node`` by ``value``."""
    while True:
        keys = list(node.keys()) if isinstance(node, dict) else list(range(len(node)))
        if not keys:
            return
        k = _pick(data.draw, keys)
        if isinstance(node[k], (dict, list)) and node[k] and data.draw(BOOLS):
            node = node[k]
            continue
        node[k] = value
        return


def _mutate_json(data, d: dict) -> None:
    """Up to 3 edits of the JSON object ``d`` in place: a value replaced, a key deleted or a key added."""
    for _ in range(data.draw(_ints(0, 3))):
        how = _pick(data.draw, ("value", "value", "delete", "add"))
        if how == "value":
            _set_random(data, d, data.draw(JSON_VALUES))
        elif how == "delete" and d:
            del d[_pick(data.draw, sorted(d))]
        else:
            d[data.draw(KEYS_TEXT)] = data.draw(JSON_VALUES)


@FUZZ
@given(st.data())
def test_calibration_load_never_crashes(tmp_path, data):
    d = json.loads(json.dumps(VALID_CALIBRATION.to_dict()))
    _mutate_json(data, d)
    if data.draw(_ints(0, 19)) == 0:
        text = _pick(data.draw, ("[" * 100_000, '{"a": ' * 50_000, "1" * 5000, "\ufeff{}", ""))
    else:
        text = json.dumps(d)
    path = tmp_path / "calib.json"
    path.write_bytes(_mutate(data.draw, text.encode("utf-8", "surrogatepass"), text=True))
    calibration = _read(Calibration.load, CalibrationError, path)
    if calibration is not None:
        assert np.abs(calibration.skeleton.rest_joints).max() <= MAX_REST_COORD
        check_rest_plausible(calibration.rest_joints, "accepted calibration")


# ---------------------------------------------------------------- body model ---
def _model_arrays() -> dict:
    joints = np.concatenate([NEUTRAL_REST_JOINTS, NEUTRAL_REST_JOINTS[[20, 21]]])
    v = np.repeat(joints, 2, axis=0) + np.tile([[0.01, 0, 0], [-0.01, 0, 0]], (24, 1))
    reg = np.kron(np.eye(24), [[0.5, 0.5]])
    kin = np.array([[4294967295, *PARENTS[1:], 20, 21], range(24)], dtype=np.uint32)
    return {"v_template": v, "shapedirs": np.stack([0.1 * v, np.zeros_like(v)], -1), "J_regressor": reg,
            "kintree_table": kin, "weights": np.kron(np.eye(24), np.ones((2, 1))), "f": np.array([[0, 1, 2]])}


MODEL = _model_arrays()


def _model_file(draw, path: Path) -> Path:
    fields = {}
    for key, value in MODEL.items():
        if draw(_ints(0, 3)):
            fields[key] = value
        elif key == "kintree_table":
            kin = value.astype(np.int64)
            kin[0, draw(_ints(0, 23))] = _pick(draw, (-1, 5, 23, 24, 10**6, 2**40))
            fields[key] = kin.astype(_pick(draw, ("i8", "u4", "f8", "U8", "?")))
        else:
            scale = float(np.abs(value).max()) or 1.0
            fields[key] = draw(arrays(value.shape, value.dtype.str[1:], scale))
    if draw(_ints(0, 9)) == 0 and np.asarray(fields["J_regressor"]).ndim == 2 \
            and np.asarray(fields["J_regressor"]).dtype in (np.float32, np.float64):
        fields["J_regressor"] = scipy.sparse.csc_matrix(fields["J_regressor"])
    return _write_npz(draw, path, fields)


@FUZZ
@given(st.data())
def test_body_model_load_never_crashes(tmp_path, data):
    path = _model_file(data.draw, tmp_path / "model.npz")
    model = _read(load_body_model, BodyModelError, path)
    if model is not None:
        betas = _pick(data.draw, (None, [1.0], [1e300], [math.nan], np.zeros(16)))
        try:
            skeleton = model.skeleton(betas)
        except BodyModelError as exc:
            assert str(path) in str(exc)
        else:
            assert np.isfinite(skeleton.rest_joints).all()
        if model.weights is not None:
            assert model.skin_weights_22().shape == (model.v_template.shape[0], 22)


# --------------------------------------------------------------------- AMASS ---
@FUZZ
@given(st.data())
def test_load_amass_never_crashes(tmp_path, data):
    model_dir = tmp_path / "smplh"
    if not model_dir.exists():
        (model_dir / "neutral").mkdir(parents=True)
        np.savez(model_dir / "neutral" / "model.npz", **MODEL)
    t = data.draw(_ints(1, 3))
    fields = {"poses": data.draw(arrays((t, _pick(data.draw, (156, 165, 72, 66))), scale=0.3)),
              "trans": data.draw(arrays((t, 3))),
              _pick(data.draw, ("mocap_framerate", "mocap_frame_rate")): data.draw(arrays((), scale=120.0)),
              "betas": data.draw(arrays((16,))),
              "gender": _pick(data.draw, (np.array("neutral"), np.array(b"male"), np.array(["female"]),
                                                   np.array(3), np.array(["a", "b"])))}
    path = _write_npz(data.draw, tmp_path / "a_poses.npz", fields)
    body_model_dir = model_dir if data.draw(BOOLS) else None
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", ".*no body model folder given", UserWarning)
        motion = _read(lambda p: load_amass(p, body_model_dir), AmassFileError, path)
    _check_motion(motion)


# ----------------------------------------------------------------- joint maps ---
@functools.lru_cache(maxsize=None)
def _smpl_bvh(folder: str) -> Path:
    """A 3-frame SMPL-named BVH (``retarget.export_bvh`` of a synthetic walk) to retarget with a fuzzed map."""
    path = Path(folder) / "smpl.bvh"
    export_bvh(synthetic_motion("walk", seconds=0.1, fps=30.0), path)
    return path


JOINT_MAPS = ({"name": "fuzz", "joints": {n: n for n in JOINT_NAMES}, "tpose": "smpl_rest"},
              {"joints": {n: n for n in JOINT_NAMES}, "tpose": {"left_shoulder": [0, 0, 0], "right_elbow": [0, 90, 0]}},
              {n: n for n in JOINT_NAMES})


@FUZZ_FEW
@given(st.data())
def test_joint_map_never_crashes(tmp_path, data):
    d = json.loads(json.dumps(_pick(data.draw, JOINT_MAPS)))
    _mutate_json(data, d)
    if data.draw(_ints(0, 19)) == 0:
        text = _pick(data.draw, ("[" * 100_000, '{"a": ' * 50_000, "1" * 5000, "\ufeff{}", "", "{" + '"x": 1, ' * 5))
    else:
        text = json.dumps(d)
    path = tmp_path / "map.json"
    path.write_bytes(_mutate(data.draw, text.encode(), text=True))
    joint_map = _read(load_joint_map, RetargetError, path)
    if joint_map is None:
        return
    joints, tpose = joint_map["joints"], joint_map["tpose"]
    assert isinstance(joints, dict) and all(k in JOINT_NAMES and isinstance(v, str) and v for k, v in joints.items())
    assert tpose is None or tpose == "smpl_rest" or all(
        isinstance(v, list) and len(v) == 3 and np.isfinite(np.asarray(v, dtype=np.float64)).all()
        for v in tpose.values())
    if data.draw(_ints(0, 9)) == 0:  # the map in use (slower: a retarget)
        bvh = _smpl_bvh(str(tmp_path))
        _check_motion(_read(lambda p: retarget_bvh(bvh, joint_map=str(p)), RetargetError, path, names=[path, bvh]))


# ---------------------------------------------------------------- checkpoints ---
TINY_MODEL = dict(embed_dim=8, num_layers=1, num_heads=2, ff_dim=8, window=4)
# Hyper-parameters a checkpoint may claim: a network of these would not fit in memory, or is no network.
MODEL_ARG_VALUES = (0, -1, 10**12, 2**62, 10**400, 1.5, math.nan, math.inf, "8", None, True, [8], {"a": 1})


@functools.lru_cache(maxsize=None)
def _tiny_checkpoint() -> dict:
    torch.manual_seed(0)
    return {**checkpoint_state(build_model("default", 3, **TINY_MODEL)),
            "training_rest_joints": torch.as_tensor(NEUTRAL_REST_JOINTS), "training_head_height": 1.5,
            "smoothing": [0.5] * 22}


def _torch_bytes(draw, obj) -> bytes:
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    return _mutate(draw, buffer.getvalue())


def _fuzz_state(data, state: dict) -> dict:
    """``state`` with one entry dropped, added, or replaced by a wrong shape, dtype, NaN, or no tensor."""
    state = dict(state)
    key = _pick(data.draw, sorted(state))
    how = _pick(data.draw, ("keep", "drop", "add", "shape", "dtype", "nan", "object"))
    if how == "drop":
        del state[key]
    elif how == "add":
        state["extra.weight"] = torch.zeros(2)
    elif how == "shape":
        state[key] = torch.zeros(tuple(data.draw(_ints(1, 4)) for _ in range(data.draw(_ints(0, 3)))))
    elif how == "dtype":
        state[key] = state[key].to(_pick(data.draw, (torch.int64, torch.bool, torch.float16, torch.complex64)))
    elif how == "nan":
        state[key] = torch.full_like(state[key].float(), _pick(data.draw, (math.nan, math.inf, -math.inf, 3e38)))
    elif how == "object":
        state[key] = _pick(data.draw, (5, "x", None, [1.0], np.zeros(2)))
    return state


@FUZZ_SLOW
@given(st.data())
def test_load_checkpoint_never_crashes(tmp_path, data):
    ckpt = dict(_tiny_checkpoint())
    how = _pick(data.draw, ("args", "args", "state", "extras", "name", "drop", "whole"))
    if how == "args":
        ckpt["model_args"] = dict(ckpt["model_args"])
        key = _pick(data.draw, sorted(ckpt["model_args"]) + ["unknown_arg"])
        ckpt["model_args"][key] = _pick(data.draw, MODEL_ARG_VALUES)
    elif how == "state":
        ckpt["model"] = _fuzz_state(data, ckpt["model"])
    elif how == "extras":
        key = _pick(data.draw, ("training_rest_joints", "training_head_height", "smoothing"))
        ckpt[key] = _pick(data.draw, (math.nan, -1.0, 10**400, "x", [1.0], None, (-NEUTRAL_REST_JOINTS).tolist(),
                                      np.zeros((22, 3)).tolist(), [[math.inf] * 3] * 22))
    elif how == "name":
        ckpt["model_name"] = _pick(data.draw, ("nope", 5, None, ["default"], "avatarposer"))
    elif how == "drop":
        del ckpt[_pick(data.draw, sorted(ckpt))]
    else:
        ckpt = _pick(data.draw, (5, [], "x", torch.zeros(3), None, {"model": 5}))
    path = tmp_path / "model.pt"
    path.write_bytes(_torch_bytes(data.draw, ckpt))
    predictor = _read(load_checkpoint, CheckpointError, path)
    if predictor is not None:
        assert predictor.num_inputs in (3, 4)
        assert sum(p.numel() for p in predictor.model.parameters()) < 10**8
        check_rest_plausible(predictor.training_rest_joints, "accepted checkpoint")


@functools.lru_cache(maxsize=None)
def _official_state() -> dict:
    """An official-layout state dict whose tensors are zero-stride views: tiny to save, full-sized to load."""
    return {f"module.{k}": torch.zeros(()).expand(v.shape) for k, v in AvatarPoser(3).state_dict().items()}


@settings(FUZZ, max_examples=examples(30))  # each accepted example builds the full AvatarPoser
@given(st.data())
def test_load_official_state_dict_never_crashes(tmp_path, data):
    state = _fuzz_state(data, _official_state())
    if data.draw(BOOLS):
        state["module.linear_embedding.weight"] = torch.zeros(()).expand(256, _pick(data.draw, (54, 72, 0, 55, 10**6)))
    obj = _pick(data.draw, ({"params": state}, state, {"params": list(state.items())}, {"params": 5}, 5, None))
    path = tmp_path / "official.pth"
    path.write_bytes(_torch_bytes(data.draw, obj))
    model = _read(load_official_state_dict, CheckpointError, path)
    if model is not None:
        assert model.num_inputs in (3, 4)


# ------------------------------------------------------------------------ PHC ---
@functools.lru_cache(maxsize=None)
def _phc_entry(folder: str) -> dict:
    path = Path(folder) / "seed.pkl"
    export_phc(synthetic_motion("walk", seconds=0.1, fps=30.0), path, clip_name="walk")
    import pickle

    with open(path, "rb") as f:
        return pickle.load(f)["walk"]  # our own file


@FUZZ_FEW
@given(st.data())
def test_load_phc_never_crashes(tmp_path, data):
    import pickle

    entry = dict(_phc_entry(str(tmp_path)))
    for _ in range(data.draw(_ints(0, 2))):
        key = _pick(data.draw, sorted(entry))
        how = _pick(data.draw, ("array", "array", "value", "drop"))
        if how == "drop":
            del entry[key]
        elif how == "value" or not isinstance(entry[key], np.ndarray):
            entry[key] = _pick(data.draw, (None, "x", math.nan, math.inf, 0, -1, 1e9, 10**400, [1, 2], {"a": 1},
                                           torch.zeros(3), np.array(["a"])))
        else:
            value = entry[key]
            scale = float(np.abs(value).max()) if value.size and value.dtype.kind in "iuf" else 1.0
            entry[key] = data.draw(arrays(value.shape, value.dtype.str[1:], scale or 1.0))
    clips = _pick(data.draw, ({"walk": entry},) * 6 + ({"walk": entry, 5: entry}, [entry], {"walk": None}, {}, None))
    path = tmp_path / "clip.pkl"
    path.write_bytes(_mutate(data.draw, pickle.dumps(clips, protocol=_pick(data.draw, (4, 2, 5)))))
    _check_motion(_read(lambda p: load_phc(p, trust=True), ExportFileError, path))


# ------------------------------------------------------------- data set folder ---
def _dataset_base(root: Path) -> Path:
    """``root/base``: a data set built by ``build_dataset`` from ``root/src`` (3 synthetic clips), made once."""
    base = root / "base"
    if not base.is_dir():
        (root / "src").mkdir()
        for i in range(3):
            synthetic_motion("walk", seconds=0.2, fps=60.0, seed=i).save(root / "src" / f"walk_{i}.npz")
        build_dataset([root / "src"], base, workers=1, progress=False, test_fraction=0.34)
    return base


MANIFEST_VALUES = JSON_VALUES | st.sampled_from(("../canary.txt", "/etc/hostname", "..", ".", "motions/../../x",
                                                 "x" * 300, "user_notes.txt"))


@settings(FUZZ, max_examples=examples(60))
@given(st.data())
def test_dataset_folder_never_crashes(tmp_path, data):
    """A data set folder with a fuzzed manifest or split list: the lists read give paths inside it, and a
    rebuild (``data build`` over it again) touches no file outside it or not written by it."""
    base = _dataset_base(tmp_path)
    ds, canary, notes = tmp_path / "ds", tmp_path / "canary.txt", tmp_path / "ds" / "user_notes.txt"
    shutil.rmtree(ds, ignore_errors=True)
    shutil.copytree(base, ds)
    canary.write_text("not the project's")
    notes.write_text("the user's")
    target = _pick(data.draw, ("manifest", "manifest", "stale", "train", "test"))
    if target in ("train", "test"):
        lines = (ds / f"{target}.txt").read_text().splitlines()
        lines.insert(data.draw(_ints(0, len(lines))), data.draw(MANIFEST_VALUES.filter(lambda v: isinstance(v, str))))
        text = "\n".join(lines).encode("utf-8", "surrogatepass")
        (ds / f"{target}.txt").write_bytes(_mutate(data.draw, text, text=True))
    else:
        d = json.loads((ds / "manifest.json").read_text())
        if target == "stale":  # a clip of an earlier build, which the rebuild cleans up
            d["clips"]["old"] = {**d["clips"]["walk_0"], "file": data.draw(MANIFEST_VALUES)}
        else:
            for _ in range(data.draw(_ints(1, 3))):
                _set_random(data, d, data.draw(MANIFEST_VALUES))
        text = json.dumps(d).encode("utf-8", "surrogatepass")
        (ds / "manifest.json").write_bytes(_mutate(data.draw, text, text=True))
    for split in ("train", "test"):
        files = _read(lambda p: read_dataset_list(p, split), (DatasetError, FileNotFoundError), ds)
        for f in files or []:
            assert f.resolve().is_relative_to(ds.resolve()), f
    _read(read_manifest, (DatasetError, FileNotFoundError), ds)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # an unreadable old manifest: "every clip is converted again"
        _read(lambda p: build_dataset([tmp_path / "src"], p, workers=1, progress=False, test_fraction=0.34),
              DatasetError, ds)
    assert canary.read_text() == "not the project's" and notes.read_text() == "the user's"
    assert len(list((tmp_path / "src").glob("*.npz"))) == 3


# ------------------------------------------------- the campaign's own classifier ---
def test_campaign_classifies_every_outcome(tmp_path):
    """``scripts/fuzz_readers.py`` reads in forked children under CPU-time and address-space limits: each
    outcome of its table comes out as such, and a crash keeps its input, traceback and reproduction."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
    import fuzz_readers as campaign

    walk = synthetic_motion("walk", seconds=0.2)

    def raise_(exc):
        raise exc

    def spin(path):
        while True:
            pass

    reads = {"typed": lambda p: raise_(MotionFileError(f"{p}: bad")), "accepted": lambda p: walk,
             "unnamed": lambda p: raise_(MotionFileError("bad, no file named")), "crash": lambda p: {}["key"],
             "garbage": lambda p: Motion(walk.poses, walk.trans, -walk.rest_joints, walk.fps),  # upside down
             "spin": spin, "hog": lambda p: np.ones(2**34, np.uint8)}
    readers = [campaign.Reader(name, "in.txt", lambda folder: None,
                               lambda rng, path, seeds: path.write_text("x") and "written", read, "read({path!r})")
               for name, read in reads.items()]
    vm = next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmSize:")) * 1024
    records = campaign.campaign(readers, 1, 0, 2, timeout=1.0, memory_gb=vm / 2**30 + 1.0, out=tmp_path, keep=1,
                                progress=False)
    outcome = {r["reader"]: r["outcome"] for r in records}
    assert outcome == {"typed": "typed error", "accepted": "accepted", "unnamed": "untyped crash",
                       "crash": "untyped crash", "garbage": "silent garbage", "spin": "hang or memory",
                       "hog": "hang or memory"}
    example = tmp_path / "examples" / "crash" / "untyped_crash" / "00000"
    assert "KeyError: 'key'" in (example / "traceback.txt").read_text() and (example / "in.txt").read_text() == "x"
    assert str(example / "in.txt") in (example / "repro.txt").read_text()
    assert "upright" in next(r for r in records if r["reader"] == "garbage")["problem"]
