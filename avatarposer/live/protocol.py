"""Live protocol v1: pure parsing, validation and encoding of the JSON text messages.

Nothing here touches a socket: :func:`parse_message` turns one received message
into a typed client message (or raises :class:`ProtocolError` naming the
problem), and the ``*_message`` functions build the server's replies as plain
dicts that :func:`encode` serialises (``allow_nan=False``: a NaN can never go
out). ``docs/live.md`` spells the protocol out with examples.

Client -> server (``CLIENT_MESSAGES``)::

    {"type":"hello","convention":"openxr","rate":90}            # first; optional "device", "version"
    {"type":"frame","seq":17,"time":0.1889,
     "head":{"position":{"x":0,"y":1.6,"z":0},"rotation":{"x":0,"y":0,"z":0,"w":1}},
     "left_wrist":{...},"right_wrist":{"lost":true}}
    {"type":"calibrate"}
    {"type":"reset"}

Server -> client (``SERVER_MESSAGES``)::

    {"type":"ready","version":1,"rest_joints":[[x,y,z],...22],"fps":60,...}
    {"type":"pose","seq":17,"time":0.1889,"status":"ok","dropped":false,
     "poses":[66 numbers],"trans":[x,y,z],"bone_rotations":[[x,y,z,w],...22],"root_position":[x,y,z]}
    {"type":"error","message":"...","seq":17}

Units and frames: metres, seconds, radians. ``rest_joints`` are in the SMPL body
frame (y up, facing +z, +x the body's left), as motion files store them.
``poses`` are SMPL local axis-angle rotations (root = global orientation) and
``trans`` is AMASS ``trans`` (pelvis minus rest pelvis), both in the project
world (z up) expressed from the client's tracking space. For device
conventions ``bone_rotations`` (xyzw, ``devices.bone_rotations``) and
``root_position`` (the pelvis) are in the client's own axes.
"""
from __future__ import annotations

import dataclasses
import json
import math

import numpy as np

from ..errors import AvatarPoserError
from ..geometry.fk import forward_kinematics_np
from ..geometry.rotations import matrix_to_axis_angle_np
from ..geometry.skeleton import NUM_JOINTS
from ..headset import devices
from ..runtime.streaming import MAX_TIMESTAMP, STATUSES  # the statuses of a pose reply; the accepted |time| [s]

PROTOCOL_VERSION = 1
MAX_MESSAGE_BYTES = 64 * 1024  # larger messages are answered with an error
# websockets' max_size: messages up to this size are let in so that they can be answered
# with an error; a larger one closes the connection (code 1009). The issue asks for >= 1 MiB.
MAX_ACCEPTED_BYTES = 4 * 1024 * 1024
MAX_RATE = 1000.0  # [Hz] accepted hello rates: (0, MAX_RATE]
# A quaternion component of larger magnitude (or inf) is read as NaN, a fault that the stream flags
# ("degraded"/"lost"); positions pass as sent, and the stream reports a far one by its distance.
MAX_QUATERNION_COMPONENT = 1.0e4
DECIMALS = 7  # numbers in replies are rounded to 1e-7 (m, rad): shorter messages, far below tracker noise

# Wire names of the trackers: those of ``devices.device_to_joint_poses`` (head, left, right).
TRACKERS: tuple[str, ...] = devices.TRACKERS
POSITION_KEYS: tuple[str, ...] = ("x", "y", "z")
ROTATION_KEYS: tuple[str, ...] = ("x", "y", "z", "w")  # quaternion xyzw, as OpenXR/WebXR/Unity write it
TRACKER_KEYS: tuple[str, ...] = ("position", "rotation", "lost")

# message type -> (required keys, optional keys)
CLIENT_MESSAGES: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "hello": (("type", "convention", "rate"), ("device", "version", "vmc")),
    "frame": (("type", "seq", "time", *TRACKERS), ()),
    "calibrate": (("type",), ()),
    "reset": (("type",), ()),
}
SERVER_MESSAGES: tuple[str, ...] = ("ready", "pose", "error")


class ProtocolError(AvatarPoserError):
    """A client message that breaks protocol v1; ``seq`` is the frame's seq when it could be read."""

    def __init__(self, message: str, seq: int | None = None):
        super().__init__(message)
        self.seq = seq


@dataclasses.dataclass(frozen=True)
class Hello:
    """Start of a stream: the client's axes (``devices.CONVENTIONS``), nominal rate [Hz], device family,
    and whether it asks to drive the server's VMC output (None: not said)."""

    convention: str
    rate: float
    device: str = "generic"
    vmc: bool | None = None


@dataclasses.dataclass(frozen=True)
class Frame:
    """One tracker frame.

    Attributes:
        seq: the client's frame number, echoed in the reply.
        time: [s] the client's timestamp.
        positions: (3,3) [m] head, left, right in the client's axes; NaN where unreadable.
        quaternions_xyzw: (3,4) rotations xyzw, as sent (not normalised); NaN where unreadable.
        lost: (3,) bool, trackers the client marked lost.
    """

    seq: int
    time: float
    positions: np.ndarray
    quaternions_xyzw: np.ndarray
    lost: np.ndarray


@dataclasses.dataclass(frozen=True)
class Calibrate:
    """Recalibrate from the recent frames."""


@dataclasses.dataclass(frozen=True)
class Reset:
    """Forget the stream's past frames (a recentre or a new session)."""


ClientMessage = Hello | Frame | Calibrate | Reset


# ------------------------------------------------------------- parsing ---

def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _quote(value) -> str:
    """A client value for an error message, at most about 40 characters (no 300-digit numbers)."""
    if _is_number(value):
        return f"{float(value):.6g}" if isinstance(value, float) or abs(value) > 1e15 else str(value)
    try:
        return json.dumps(value)[:40]
    except (TypeError, ValueError):
        return type(value).__name__


def _check_keys(obj: dict, required: tuple[str, ...], optional: tuple[str, ...], where: str, seq=None) -> None:
    missing = [k for k in required if k not in obj]
    if missing:
        raise ProtocolError(f"{where}: missing {', '.join(map(repr, missing))} (needs {', '.join(required)})", seq)
    extra = [k for k in obj if k not in required and k not in optional]
    if extra:
        allowed = ", ".join((*required, *optional))
        raise ProtocolError(f"{where}: unknown key(s) {', '.join(map(repr, extra))}; allowed: {allowed}", seq)


def _vector(obj, keys: tuple[str, ...], where: str, seq: int, limit: float = math.inf) -> np.ndarray:
    """{x:..,y:..,..} -> (len(keys),) float64; null and |v| > ``limit`` read as NaN, other numbers as
    themselves (huge or inf included: the stream reports them as far away or non-finite)."""
    if not isinstance(obj, dict):
        raise ProtocolError(f"{where} must be an object with keys {', '.join(keys)}, got {type(obj).__name__}", seq)
    _check_keys(obj, keys, (), where, seq)
    out = np.empty(len(keys))
    for i, key in enumerate(keys):
        value = obj[key]
        if value is None:
            out[i] = math.nan
        elif _is_number(value):
            try:
                v = float(value)
            except OverflowError:  # an integer beyond float range
                v = math.inf if value > 0 else -math.inf
            out[i] = v if not abs(v) > limit else math.nan
        else:
            raise ProtocolError(f"{where}.{key} must be a number or null, got {_quote(value)}", seq)
    return out


def _parse_frame(obj: dict) -> Frame:
    if "seq" not in obj:
        raise ProtocolError("frame: missing 'seq' (needs " + ", ".join(CLIENT_MESSAGES["frame"][0]) + ")")
    seq = obj["seq"]
    if not (isinstance(seq, int) and not isinstance(seq, bool) and seq >= 0):
        raise ProtocolError(f"frame: 'seq' must be a non-negative integer, got {_quote(seq)}")
    _check_keys(obj, *CLIENT_MESSAGES["frame"], f"frame {seq}", seq)
    time = obj["time"]
    if not (_is_number(time) and abs(time) <= MAX_TIMESTAMP):  # NaN and inf fail too
        raise ProtocolError(f"frame {seq}: 'time' must be a number of seconds within +-{MAX_TIMESTAMP:.0e}, got "
                            f"{_quote(time)} (nanoseconds sent as seconds?)", seq)
    positions = np.full((len(TRACKERS), 3), math.nan)
    quaternions = np.full((len(TRACKERS), 4), math.nan)
    lost = np.zeros(len(TRACKERS), bool)
    for k, name in enumerate(TRACKERS):
        where = f"frame {seq}: {name}"
        tracker = obj[name]
        if tracker is None:
            lost[k] = True
            continue
        if not isinstance(tracker, dict):
            raise ProtocolError(f"{where} must be an object (position, rotation[, lost]) or null, "
                                f"got {type(tracker).__name__}", seq)
        flag = tracker.get("lost", False)
        if not isinstance(flag, bool):
            raise ProtocolError(f"{where}.lost must be true or false, got {_quote(flag)}", seq)
        if flag:
            _check_keys(tracker, (), TRACKER_KEYS, where, seq)
            lost[k] = True
            continue
        _check_keys(tracker, ("position", "rotation"), ("lost",), where, seq)
        positions[k] = _vector(tracker["position"], POSITION_KEYS, f"{where}.position", seq)
        quaternions[k] = _vector(tracker["rotation"], ROTATION_KEYS, f"{where}.rotation", seq,
                                 MAX_QUATERNION_COMPONENT)
    return Frame(seq, float(time), positions, quaternions, lost)


def _parse_hello(obj: dict) -> Hello:
    _check_keys(obj, *CLIENT_MESSAGES["hello"], "hello")
    version = obj.get("version", PROTOCOL_VERSION)
    if version != PROTOCOL_VERSION or isinstance(version, bool):
        raise ProtocolError(f"hello: this server speaks protocol version {PROTOCOL_VERSION}, got {_quote(version)}")
    convention = obj["convention"]
    if convention not in devices.CONVENTIONS:
        raise ProtocolError(f"hello: unknown convention {_quote(convention)}; "
                            f"choose one of {', '.join(devices.CONVENTIONS)}")
    rate = obj["rate"]
    if not (_is_number(rate) and 0 < rate <= MAX_RATE):
        raise ProtocolError(f"hello: 'rate' must be a number of frames per second in (0, {MAX_RATE:g}], "
                            f"got {_quote(rate)}")
    device = obj.get("device", "generic")
    if device not in devices.DEFAULT_OFFSETS:
        raise ProtocolError(f"hello: unknown device family {_quote(device)}; "
                            f"choose one of {', '.join(devices.DEFAULT_OFFSETS)}")
    vmc = obj.get("vmc")
    if vmc is not None and not isinstance(vmc, bool):
        raise ProtocolError(f"hello: 'vmc' must be true or false, got {_quote(vmc)}")
    return Hello(convention, float(rate), device, vmc)


def message_size_error(num_bytes: int) -> str | None:
    """The error text for a message of ``num_bytes`` bytes, or None when it is small enough."""
    if num_bytes > MAX_MESSAGE_BYTES:
        return f"message of {num_bytes} bytes is over the {MAX_MESSAGE_BYTES}-byte limit of protocol v1"
    return None


def parse_message(raw: str | bytes) -> ClientMessage:
    """One received websocket message -> :class:`Hello`, :class:`Frame`, :class:`Calibrate` or :class:`Reset`.

    Raises:
        ProtocolError: binary data, over ``MAX_MESSAGE_BYTES``, not JSON, not an
            object, an unknown type, missing or unknown keys, values of the wrong
            type. NaN, null, inf and out-of-range pose values are *not* errors:
            they come back as NaN for the stream to flag.
    """
    if isinstance(raw, (bytes, bytearray, memoryview)):
        raise ProtocolError(f"binary message ({len(raw)} bytes): protocol v1 is JSON text messages")
    too_big = message_size_error(len(raw) if len(raw) * 4 <= MAX_MESSAGE_BYTES else len(raw.encode("utf-8", "replace")))
    if too_big:
        raise ProtocolError(too_big)
    try:
        obj = json.loads(raw)
    except (ValueError, RecursionError) as exc:  # RecursionError: deeply nested arrays
        raise ProtocolError(f"malformed JSON ({str(exc)[:80]})") from None
    if not isinstance(obj, dict):
        raise ProtocolError(f"a message must be a JSON object with a 'type', got {type(obj).__name__}")
    kind = obj.get("type")
    if kind not in CLIENT_MESSAGES:
        raise ProtocolError(f"unknown message type {_quote(kind)}; "
                            f"choose one of {', '.join(CLIENT_MESSAGES)}")
    if kind == "frame":
        return _parse_frame(obj)
    if kind == "hello":
        return _parse_hello(obj)
    _check_keys(obj, *CLIENT_MESSAGES[kind], kind)
    return Calibrate() if kind == "calibrate" else Reset()


# ------------------------------------------------------------ encoding ---

def encode(message: dict) -> str:
    """A reply dict -> compact JSON text; raises ValueError rather than write NaN or inf."""
    return json.dumps(message, allow_nan=False, separators=(",", ":"))


def _rounded(array: np.ndarray, what: str) -> list:
    a = np.asarray(array, dtype=np.float64)
    if not np.isfinite(a).all():
        raise AvatarPoserError(f"refusing to send non-finite {what}")
    return np.round(a, DECIMALS).tolist()


def ready_message(rest_joints: np.ndarray, *, fps: float, convention: str, calibration: dict | None) -> dict:
    """The ``ready`` reply.

    Args:
        rest_joints: (22,3) [m] the avatar's rest joints, SMPL body frame.
        fps: the model's frame rate [Hz].
        convention: the client's convention (echoed).
        calibration: JSON-safe summary (``source``, ``height``, ``body_scale``,
            ``floor_z``...) or None while the avatar is the template body.
    """
    rest = np.asarray(rest_joints, dtype=np.float64)
    if rest.shape != (NUM_JOINTS, 3):
        raise AvatarPoserError(f"rest_joints must have shape (22, 3), got {rest.shape}")
    return {"type": "ready", "version": PROTOCOL_VERSION, "convention": convention,
            "rest_joints": _rounded(rest, "rest_joints"), "fps": float(fps), "calibration": calibration}


def pose_fields(local_rotmats: np.ndarray, trans: np.ndarray, rest_joints: np.ndarray, convention: str, *,
                global_rotmats: np.ndarray | None = None) -> dict:
    """The pose part of a ``pose`` reply.

    Args:
        local_rotmats: (22,3,3) local rotations, root = global orientation (body -> project world).
        trans: (3,) [m] AMASS trans in the project world.
        rest_joints: (22,3) [m] the avatar's rest joints (body frame).
        convention: the client's convention; other than ``'world'`` adds
            ``bone_rotations`` (22 xyzw, ``devices.bone_rotations``) and
            ``root_position`` (the pelvis [m]) in the client's axes.
        global_rotmats: (22,3,3) the pose's FK global rotations when already
            computed (``fk.forward_kinematics_np``); computed here when needed otherwise.

    Returns:
        ``poses`` (66 axis-angle numbers [rad], SMPL order), ``trans`` (3), and
        for device conventions ``bone_rotations`` and ``root_position``.
        Raises ValueError on non-finite input (never sends NaN).
    """
    local = np.asarray(local_rotmats, dtype=np.float64)
    trans = np.asarray(trans, dtype=np.float64)
    if not (np.isfinite(local).all() and np.isfinite(trans).all()):
        raise AvatarPoserError("refusing to send a non-finite pose")
    out = {"poses": _rounded(matrix_to_axis_angle_np(local).ravel(), "poses"), "trans": _rounded(trans, "trans")}
    if convention != "world":
        if global_rotmats is None:
            _, global_rotmats = forward_kinematics_np(local, trans, rest_joints)
        out["bone_rotations"] = _rounded(devices.bone_rotations(convention, global_rotmats), "bone_rotations")
        pelvis = trans + np.asarray(rest_joints, dtype=np.float64)[0]
        out["root_position"] = _rounded(devices.position_to_convention(convention, pelvis), "root_position")
    return out


def pose_message(seq: int, time: float, status: str, fields: dict, *, dropped: bool = False,
                 message: str | None = None) -> dict:
    """The ``pose`` reply to frame ``seq`` (time [s] echoed); ``fields`` from :func:`pose_fields`.

    ``dropped`` marks a frame overtaken by a newer one before the model ran: it
    carries the newer frame's pose.
    """
    if status not in STATUSES:
        raise AvatarPoserError(f"unknown pose status {status!r}; one of {', '.join(STATUSES)}")
    out = {"type": "pose", "seq": int(seq), "time": float(time), "status": status, "dropped": bool(dropped), **fields}
    if message:
        out["message"] = str(message)
    return out


def encode_poses(frames: list[tuple[int, float]], status: str, fields: dict, *, message: str | None = None) -> list[str]:
    """JSON texts of the ``pose`` replies to ``frames`` [(seq, time [s])] that share one pose, in order.

    All but the last are marked ``dropped`` (overtaken by the last one, whose pose they carry).
    The same text as ``encode(pose_message(...))`` for each, with the pose fields encoded once.
    """
    if not frames:
        return []
    seq, time = frames[-1]
    last = encode(pose_message(seq, time, status, fields, message=message))
    head, marker = '{"type":"pose","seq":', f',"status":{json.dumps(status)},"dropped":false,'
    tail = last[last.index(marker) + len(marker):]
    out = []
    for seq, time in frames[:-1]:
        if not math.isfinite(time):
            raise AvatarPoserError(f"refusing to send a non-finite time for frame {seq}")
        out.append(f'{head}{int(seq)},"time":{float(time)!r},"status":{json.dumps(status)},"dropped":true,{tail}')
    out.append(last)
    return out


def error_message(text: str, seq: int | None = None) -> dict:
    """The ``error`` reply; ``seq`` names the frame it answers when known."""
    out = {"type": "error", "message": str(text)}
    if seq is not None:
        out["seq"] = int(seq)
    return out


# ------------------------------------------------------- client side ---

def hello_message(convention: str, rate: float, device: str | None = None, vmc: bool | None = None) -> dict:
    """A client's ``hello`` (convention from ``devices.CONVENTIONS``, nominal rate [Hz]; ``vmc``: ask to
    drive the server's VMC output, or not)."""
    out = {"type": "hello", "convention": convention, "rate": float(rate)}
    if device is not None:
        out["device"] = device
    if vmc is not None:
        out["vmc"] = bool(vmc)
    return out


def frame_message(seq: int, time: float, positions: np.ndarray, quaternions_xyzw: np.ndarray) -> dict:
    """A client's ``frame``: (3,3) [m] positions and (3,4) xyzw rotations, trackers head, left, right.

    A tracker with any non-finite value is sent as ``{"lost": true}``.
    """
    positions = np.asarray(positions, dtype=np.float64)
    quaternions_xyzw = np.asarray(quaternions_xyzw, dtype=np.float64)
    if positions.shape != (len(TRACKERS), 3) or quaternions_xyzw.shape != (len(TRACKERS), 4):
        raise AvatarPoserError(f"frame needs positions (3, 3) and quaternions (3, 4), got {positions.shape}, "
                               f"{quaternions_xyzw.shape}")
    out: dict = {"type": "frame", "seq": int(seq), "time": float(time)}
    for name, p, q in zip(TRACKERS, positions, quaternions_xyzw):
        if np.isfinite(p).all() and np.isfinite(q).all():
            out[name] = {"position": dict(zip(POSITION_KEYS, p.tolist())), "rotation": dict(zip(ROTATION_KEYS, q.tolist()))}
        else:
            out[name] = {"lost": True}
    return out


def parse_server_message(raw: str | bytes) -> dict:
    """A server reply -> dict with a known ``type``; raises ProtocolError otherwise."""
    if not isinstance(raw, str):
        raise ProtocolError("the server sent a binary message")
    try:
        obj = json.loads(raw)
    except ValueError as exc:
        raise ProtocolError(f"the server sent malformed JSON ({exc})") from None
    if not isinstance(obj, dict) or obj.get("type") not in SERVER_MESSAGES:
        raise ProtocolError(f"the server sent an unknown message {raw[:80]!r}")
    return obj
