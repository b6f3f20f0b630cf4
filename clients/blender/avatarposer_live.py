"""AvatarPoser Live for Blender: drive an armature or empties from an AvatarPoser live server.

A single-file add-on (Edit > Preferences > Add-ons > Install..., pick this file). It speaks
protocol v1 of ``avatarposer live serve`` over a minimal RFC 6455 WebSocket client written
here on ``socket`` (Blender's Python has no ``websockets``), so nothing needs installing.

* Source of the tracker frames, sent at the chosen rate from the main thread:
  - ``VR``: Blender's own VR session (the VR Scene Inspection add-on, OpenXR): the viewer
    pose (between the eyes) and both controllers' GRIP poses, sent as convention "openxr"
    so the server applies its device-to-joint offsets;
  - ``OBJECTS``: three scene objects whose world transforms are the SMPL head and wrist
    joint poses (convention "world", as in the project's tracker CSV): animate or move
    them by hand to puppeteer the avatar.
* Target, posed on the main thread by a ``bpy.app.timers`` callback with the newest pose
  from the network thread (older ones are dropped):
  - ``ARMATURE``: an armature whose bones are named as the SMPL joints, e.g. the one the
    "Import AvatarPoser BVH" operator makes from ``avatarposer data export motion.npz --out x.bvh``.
    While it is driven, its action is unlinked (kept, with a fake user), so that a frame change or
    playback cannot put the action's keys back; Disconnect links it again;
  - ``EMPTIES``: 22 empties parented as the SMPL tree under one "AvatarPoser" empty.

Conventions: Blender is z-up, right-handed, metres, like the project world, so the
server's world ``poses`` (SMPL local axis-angle, root = global orientation) and ``trans``
(AMASS: pelvis minus rest pelvis) apply as they are. The SMPL body frame is y-up, facing
+z, +x the body's left; the upright T-pose faces Blender's -y (front view). Blender's
quaternions are wxyz, the wire's xyzw.

Everything that needs no ``bpy`` (math, protocol, the WebSocket client, the network
thread) is plain Python + numpy (Blender bundles numpy) at the top of this file, so the
project's tests import it without Blender. (No ``from __future__ import annotations``: Blender
reads the property annotations of its classes as objects. Python 3.10+, i.e. Blender 3.6+.)
"""
import base64
import hashlib
import json
import math
import os
import select
import socket
import ssl
import struct
import threading
import time
import urllib.parse

import numpy as np

try:
    import bpy
except ImportError:  # imported by the tests, outside Blender
    bpy = None

bl_info = {
    "name": "AvatarPoser Live",
    "author": "avatarposer",
    "version": (1, 0, 0),
    "blender": (3, 6, 0),
    "location": "View3D > Sidebar > AvatarPoser",
    "description": "Full-body avatar from a headset and two controllers, live from `avatarposer live serve`; "
                   "imports the project's BVH",
    "category": "Animation",
}

# --------------------------------------------------------------- tables ---

# SMPL-22 joint order and tree (avatarposer/geometry/skeleton.py JOINT_NAMES, PARENTS).
JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee",
    "spine2", "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot",
    "neck", "left_collar", "right_collar", "head", "left_shoulder",
    "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
)
PARENTS: tuple[int, ...] = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19)
NUM_JOINTS = 22
TRACKERS: tuple[str, ...] = ("head", "left_wrist", "right_wrist")  # protocol v1 order
# The upright SMPL T-pose in the z-up world: body frame -> world, +90 deg about x (skeleton.BODY_TO_WORLD).
BODY_TO_WORLD = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
# Blender/project world (z up) -> OpenXR reference axes (y up, -z forward): xr = (x, z, -y).
WORLD_TO_OPENXR = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

DEFAULT_URL = "ws://127.0.0.1:8765"
PROTOCOL_VERSION = 1
MAX_MESSAGE_BYTES = 16 * 1024 * 1024  # a larger server message closes the connection (1009)
EMPTY_PREFIX = "AP_"
EMPTY_ROOT = "AvatarPoser"

# bpy.ops.import_anim.bvh settings for `avatarposer data export` files: y-up BVH whose body faces +z
# (file -Z is forward, Y up: Blender maps the file's (x, y, z) to (x, -z, y), the project's
# Y_UP_TO_Z_UP), centimetres by default (global_scale 0.01 -> metres), Euler channels as written.
BVH_UNIT_SCALES: dict[str, float] = {"cm": 0.01, "m": 1.0}
BVH_IMPORT_SETTINGS: dict = {"axis_forward": "-Z", "axis_up": "Y", "rotate_mode": "NATIVE",
                             "use_fps_scale": False, "update_scene_fps": True, "update_scene_duration": True}


class ProtocolError(ValueError):
    """A server message that breaks protocol v1 (the message says what is wrong)."""


class WebSocketError(ConnectionError):
    """The WebSocket handshake or framing failed, or the connection is closed."""


# ------------------------------------------------------------ rotations ---

def axis_angle_to_quaternion(axis_angle: np.ndarray) -> np.ndarray:
    """(...,3) axis-angle [rad] -> (...,4) unit quaternions **wxyz** (Blender's order)."""
    aa = np.asarray(axis_angle, dtype=np.float64)
    angle = np.linalg.norm(aa, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(a/2)/a, with its series near 0 (no division by zero)
    k = np.where(angle > 1e-8, np.sin(half) / np.maximum(angle, 1e-300), 0.5 - angle ** 2 / 48.0)
    return np.concatenate([np.cos(half), aa * k], -1)


def quaternion_to_matrix(quaternion: np.ndarray) -> np.ndarray:
    """(...,4) quaternions wxyz (normalised here) -> (...,3,3) rotation matrices."""
    q = np.asarray(quaternion, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def matrix_to_quaternion(matrix: np.ndarray) -> np.ndarray:
    """(...,3,3) rotation matrices -> (...,4) unit quaternions wxyz with w >= 0 (Shepperd's method)."""
    m = np.asarray(matrix, dtype=np.float64)
    lead = m.shape[:-2]
    m = m.reshape(-1, 3, 3)
    tr = np.trace(m, axis1=1, axis2=2)
    diag = np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], -1)
    choice = np.argmax(np.concatenate([tr[:, None], diag], -1), -1)
    q = np.empty((len(m), 4))
    for n, (c, r) in enumerate(zip(choice, m)):
        if c == 0:
            s = 2.0 * math.sqrt(max(1.0 + tr[n], 1e-300))
            q[n] = (0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s)
        else:
            i = c - 1
            j, k = (i + 1) % 3, (i + 2) % 3
            s = 2.0 * math.sqrt(max(1.0 + r[i, i] - r[j, j] - r[k, k], 1e-300))
            v = np.empty(3)
            v[i] = 0.25 * s
            v[j] = (r[j, i] + r[i, j]) / s
            v[k] = (r[k, i] + r[i, k]) / s
            q[n] = ((r[k, j] - r[j, k]) / s, *v)
    q = np.where(q[:, :1] < 0, -q, q)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return q.reshape(*lead, 4)


# ------------------------------------------------------------ pose math ---

def rest_offsets(rest_joints: np.ndarray) -> np.ndarray:
    """(22,3) rest joints [m] (SMPL body frame) -> (22,3) offsets from the parent; row 0 is the rest pelvis."""
    rest = np.asarray(rest_joints, dtype=np.float64)
    off = rest.copy()
    off[1:] -= rest[list(PARENTS[1:])]
    return off


def empty_transforms(poses: np.ndarray, trans: np.ndarray, rest_joints: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Local transforms of the 22 SMPL empties (each parented to its SMPL parent, the pelvis to the root empty).

    Args:
        poses: (22,3) or (66,) axis-angle [rad], local to the parent; joint 0 = global orientation.
        trans: (3,) [m] AMASS trans, world (z up).
        rest_joints: (22,3) [m] rest joints, SMPL body frame (the ``ready`` message's).

    Returns:
        locations (22,3) [m] (row 0: the pelvis in the root empty's space, trans + rest pelvis;
        others: the rest offset in the parent's frame) and rotations (22,4) wxyz (the local
        rotations). With identity parent-inverse matrices Blender's parenting then computes
        exactly the SMPL forward kinematics: ``world_j = world_parent @ T(loc_j) @ R(rot_j)``.
    """
    aa = np.asarray(poses, dtype=np.float64).reshape(NUM_JOINTS, 3)
    locations = rest_offsets(rest_joints)
    locations[0] = np.asarray(trans, dtype=np.float64) + np.asarray(rest_joints, dtype=np.float64)[0]
    return locations, axis_angle_to_quaternion(aa)


def armature_basis(poses: np.ndarray, trans: np.ndarray, rest_joints: np.ndarray, bone_rest: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Pose-bone ``location`` / ``rotation_quaternion`` that put an armature in an SMPL pose.

    The armature's rest pose, in armature space, must be the SMPL T-pose standing upright (z up,
    facing -y), as the BVH import of this project makes it; bone rolls may be anything. Armature
    space then plays the project world, and the armature object's transform places the avatar in
    the scene, as the root empty does for the empties. Bone ``j`` gets the armature-space
    rotation ``G_j @ BODY_TO_WORLD.T @ R_j`` (``G_j`` the SMPL joint's global rotation, ``R_j`` the
    bone's rest rotation) and the root bone's head goes to the pelvis; the other bones keep the
    armature's own lengths (equal to the server's skeleton for a BVH of the same body).

    Args:
        poses: (22,3) or (66,) axis-angle [rad], SMPL local rotations, root = global orientation.
        trans: (3,) [m] AMASS trans, world.
        rest_joints: (22,3) [m] the server's rest joints (body frame); only the pelvis is used.
        bone_rest: (22,4,4) each bone's ``bone.matrix_local`` (armature space, metres), SMPL order.

    Returns:
        locations (22,3) [m] (the root bone's; zeros for the others) and rotations (22,4) wxyz,
        in each bone's rest space (Blender's ``matrix_basis``): for bone ``j`` with parent ``p``,
        ``basis_j = R_j^T A L_j A^T R_j`` with ``A = BODY_TO_WORLD`` and ``L_j`` the local rotation
        (the root's: ``R_0^T L_0 A^T R_0``), since Blender poses ``pose_j = pose_p rest_p^-1 rest_j basis_j``.
    """
    local = quaternion_to_matrix(axis_angle_to_quaternion(np.asarray(poses, dtype=np.float64).reshape(NUM_JOINTS, 3)))
    rest = np.asarray(bone_rest, dtype=np.float64)
    if rest.shape != (NUM_JOINTS, 4, 4):
        raise ValueError(f"bone_rest must have shape (22, 4, 4), got {rest.shape}")
    rot = rest[:, :3, :3] / np.linalg.norm(rest[:, :3, :3], axis=1, keepdims=True)
    A = BODY_TO_WORLD
    delta = A @ local @ A.T  # each joint's rotation relative to its parent, in T-pose axes
    delta[0] = local[0] @ A.T
    basis = np.swapaxes(rot, -1, -2) @ delta @ rot
    locations = np.zeros((NUM_JOINTS, 3))
    pelvis = np.asarray(trans, dtype=np.float64) + np.asarray(rest_joints, dtype=np.float64)[0]
    locations[0] = rot[0].T @ (pelvis - rest[0, :3, 3])
    return locations, matrix_to_quaternion(basis)


def world_to_openxr_pose(position: np.ndarray, quaternion_wxyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A device pose in Blender's world (z up) -> OpenXR reference axes: position (3,) [m], quaternion xyzw.

    The device's own axes stay those of OpenXR's view/grip poses (+x right, +y up, -z forward),
    as Blender's XR session reports them; only the reference space turns (-90 deg about x).
    """
    rot = WORLD_TO_OPENXR @ quaternion_to_matrix(quaternion_wxyz)
    q = matrix_to_quaternion(rot)
    q *= np.linalg.norm(np.asarray(quaternion_wxyz, dtype=np.float64))  # keep a non-unit input non-unit
    return WORLD_TO_OPENXR @ np.asarray(position, dtype=np.float64), np.roll(q, -1)


# ------------------------------------------------------------- protocol ---

def hello_message(convention: str, rate: float) -> dict:
    """The client's first message: convention "world" or "openxr", nominal rate [Hz]."""
    return {"type": "hello", "convention": convention, "rate": float(rate)}


def frame_message(seq: int, time_s: float, positions: np.ndarray, quaternions_xyzw: np.ndarray,
                  lost=(False, False, False)) -> dict:
    """A ``frame``: (3,3) [m] positions and (3,4) xyzw rotations, trackers head, left, right.

    A tracker marked lost, or with a non-finite value, is sent as ``{"lost": true}``.
    """
    positions = np.asarray(positions, dtype=np.float64)
    quaternions_xyzw = np.asarray(quaternions_xyzw, dtype=np.float64)
    if positions.shape != (3, 3) or quaternions_xyzw.shape != (3, 4):
        raise ValueError(f"frame needs positions (3, 3) and quaternions (3, 4), got {positions.shape}, "
                         f"{quaternions_xyzw.shape}")
    out = {"type": "frame", "seq": int(seq), "time": float(time_s)}
    for name, p, q, gone in zip(TRACKERS, positions, quaternions_xyzw, lost):
        if gone or not (np.isfinite(p).all() and np.isfinite(q).all()):
            out[name] = {"lost": True}
        else:
            out[name] = {"position": dict(zip("xyz", p.tolist())), "rotation": dict(zip("xyzw", q.tolist()))}
    return out


def _numbers(value, shape: tuple[int, ...], what: str) -> np.ndarray:
    try:
        array = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ProtocolError(f"{what} must be numbers of shape {shape}") from None
    if array.shape != shape or not np.isfinite(array).all():
        raise ProtocolError(f"{what} must be finite numbers of shape {shape}, got shape {array.shape}")
    return array


def parse_server_message(text: str) -> dict:
    """A server message (JSON text) -> dict; ``pose`` gets ``poses`` (22,3) and ``trans`` (3,) arrays,
    ``ready`` gets ``rest_joints`` (22,3). Raises :class:`ProtocolError` naming the problem."""
    try:
        msg = json.loads(text)
    except ValueError as exc:
        raise ProtocolError(f"the server sent malformed JSON ({exc})") from None
    if not isinstance(msg, dict) or msg.get("type") not in ("ready", "pose", "error"):
        raise ProtocolError(f"the server sent an unknown message: {text[:80]!r}")
    if msg["type"] == "pose":
        msg["poses"] = _numbers(msg.get("poses"), (66,), "pose.poses").reshape(NUM_JOINTS, 3)
        msg["trans"] = _numbers(msg.get("trans"), (3,), "pose.trans")
    elif msg["type"] == "ready":
        msg["rest_joints"] = _numbers(msg.get("rest_joints"), (NUM_JOINTS, 3), "ready.rest_joints")
    return msg


# ----------------------------------------------------- RFC 6455 client ---

_GUID = "258EAFA5-E914-47DA-95CA-C5AB0DC85B11"  # RFC 6455 section 1.3
OP_CONTINUATION, OP_TEXT, OP_BINARY, OP_CLOSE, OP_PING, OP_PONG = 0x0, 0x1, 0x2, 0x8, 0x9, 0xA


def parse_ws_url(url: str) -> tuple[str, int, str, bool]:
    """``ws://host[:port][/path]`` (or ``wss://``) -> (host, port, path, secure); raises WebSocketError."""
    parts = urllib.parse.urlsplit(url.strip())
    if parts.scheme not in ("ws", "wss") or not parts.hostname:
        raise WebSocketError(f"server URL must look like ws://HOST:PORT, got {url!r}")
    secure = parts.scheme == "wss"
    try:
        port = parts.port or (443 if secure else 80)
    except ValueError:
        raise WebSocketError(f"server URL {url!r} has a bad port") from None
    path = (parts.path or "/") + (f"?{parts.query}" if parts.query else "")
    return parts.hostname, port, path, secure


def accept_key(key: str) -> str:
    """The ``Sec-WebSocket-Accept`` a server must answer to ``Sec-WebSocket-Key`` ``key``."""
    return base64.b64encode(hashlib.sha1((key + _GUID).encode("ascii")).digest()).decode("ascii")


def mask_payload(payload: bytes, mask: bytes) -> bytes:
    """XOR ``payload`` with the 4-byte ``mask`` repeated (RFC 6455 section 5.3); its own inverse."""
    n = len(payload)
    if n == 0:
        return b""
    key = (mask * (n // 4 + 1))[:n]
    return (int.from_bytes(payload, "big") ^ int.from_bytes(key, "big")).to_bytes(n, "big")


def encode_frame(opcode: int, payload: bytes, mask: bytes | None = None, fin: bool = True) -> bytes:
    """One client frame: FIN, opcode, MASK bit, 7/16/64-bit length, masking key, masked payload."""
    n = len(payload)
    head = bytes([(0x80 if fin else 0) | opcode])
    if n < 126:
        head += bytes([0x80 | n])
    elif n < 1 << 16:
        head += bytes([0x80 | 126]) + struct.pack("!H", n)
    else:
        head += bytes([0x80 | 127]) + struct.pack("!Q", n)
    mask = os.urandom(4) if mask is None else mask
    return head + mask + mask_payload(payload, mask)


class WebSocket:
    """A blocking RFC 6455 client: text messages, masking, fragmentation, ping/pong and close.

    ``ws = WebSocket.connect("ws://127.0.0.1:8765")``; ``ws.send_text(s)``; ``ws.recv()`` returns the
    next text message, or None once the server closed (the close is answered); ``ws.close()``.
    Not thread-safe: one thread owns it (:class:`LiveClient`'s).
    """

    def __init__(self, sock: socket.socket, buffered: bytes = b"", max_size: int = MAX_MESSAGE_BYTES):
        self.sock = sock
        self._buffer = bytearray(buffered)
        self.max_size = max_size
        self.closed = False
        self.close_code: int | None = None
        self.close_reason = ""

    @classmethod
    def connect(cls, url: str, timeout: float = 5.0, max_size: int = MAX_MESSAGE_BYTES) -> "WebSocket":
        """Open a TCP (or TLS) connection and do the opening handshake; raises WebSocketError or OSError."""
        host, port, path, secure = parse_ws_url(url)
        sock = socket.create_connection((host, port), timeout=timeout)
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            if secure:
                sock = ssl.create_default_context().wrap_socket(sock, server_hostname=host)
            key = base64.b64encode(os.urandom(16)).decode("ascii")
            host_header = f"[{host}]" if ":" in host else host
            request = (f"GET {path} HTTP/1.1\r\nHost: {host_header}:{port}\r\nUpgrade: websocket\r\n"
                       f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                       f"User-Agent: avatarposer-blender/{PROTOCOL_VERSION}\r\n\r\n")
            sock.sendall(request.encode("ascii"))
            response = b""
            while b"\r\n\r\n" not in response:
                chunk = sock.recv(4096)
                if not chunk:
                    raise WebSocketError(f"{url}: the server closed the connection during the handshake")
                response += chunk
                if len(response) > 65536:
                    raise WebSocketError(f"{url}: handshake response over 64 KiB")
            head, rest = response.split(b"\r\n\r\n", 1)
            lines = head.decode("iso-8859-1").split("\r\n")
            status = lines[0].split(" ", 2)
            if len(status) < 2 or status[1] != "101":
                raise WebSocketError(f"{url}: not a WebSocket server (it answered {lines[0]!r})")
            headers = {}
            for line in lines[1:]:
                name, _, value = line.partition(":")
                headers[name.strip().lower()] = value.strip()
            if headers.get("sec-websocket-accept") != accept_key(key):
                raise WebSocketError(f"{url}: wrong Sec-WebSocket-Accept in the handshake")
            if headers.get("sec-websocket-extensions"):
                raise WebSocketError(f"{url}: the server chose extensions {headers['sec-websocket-extensions']!r}, "
                                     "which were not offered")
        except BaseException:
            sock.close()
            raise
        sock.settimeout(None)
        return cls(sock, rest, max_size)

    # -- sending
    def _send(self, opcode: int, payload: bytes) -> None:
        if self.closed:
            raise WebSocketError("the connection is closed")
        self.sock.sendall(encode_frame(opcode, payload))

    def send_text(self, text: str) -> None:
        """Send one text message (a single masked frame)."""
        self._send(OP_TEXT, text.encode("utf-8"))

    def ping(self, payload: bytes = b"") -> None:
        self._send(OP_PING, payload)

    def close(self, code: int = 1000, reason: str = "") -> None:
        """Send a close frame (if still open) and close the socket; idempotent."""
        if not self.closed:
            try:
                self._send(OP_CLOSE, struct.pack("!H", code) + reason.encode("utf-8")[:123])
            except OSError:
                pass
            self.closed = True
        try:
            self.sock.close()
        except OSError:
            pass

    # -- receiving
    def pending(self) -> bool:
        """Bytes already read from the socket (or held by TLS) that a recv would use without waiting."""
        return bool(self._buffer) or (isinstance(self.sock, ssl.SSLSocket) and self.sock.pending() > 0)

    def _read(self, n: int) -> bytes:
        while len(self._buffer) < n:
            chunk = self.sock.recv(max(65536, n - len(self._buffer)))
            if not chunk:
                self.closed = True
                raise WebSocketError("the server dropped the connection")
            self._buffer += chunk
        out = bytes(self._buffer[:n])
        del self._buffer[:n]
        return out

    def _fail(self, code: int, why: str):
        self.close(code, why[:100])
        raise WebSocketError(why)

    def _frame(self) -> tuple[bool, int, bytes]:
        b0, b1 = self._read(2)
        fin, opcode, masked, n = bool(b0 & 0x80), b0 & 0x0F, bool(b1 & 0x80), b1 & 0x7F
        if b0 & 0x70:
            self._fail(1002, "a frame with reserved bits set (no extension was negotiated)")
        if masked:
            self._fail(1002, "a masked frame from the server (RFC 6455 5.1)")
        if n == 126:
            n = struct.unpack("!H", self._read(2))[0]
        elif n == 127:
            n = struct.unpack("!Q", self._read(8))[0]
        if opcode >= 0x8 and (n > 125 or not fin):
            self._fail(1002, "a fragmented or oversized control frame")
        if n > self.max_size:
            self._fail(1009, f"a frame of {n} bytes is over the {self.max_size}-byte limit")
        return fin, opcode, self._read(n)

    def recv(self) -> str | None:
        """The next text message (pings answered, pongs skipped); None once the server closed."""
        if self.closed:
            return None
        parts, kind, size = [], None, 0
        while True:
            fin, opcode, payload = self._frame()
            if opcode == OP_PING:
                self._send(OP_PONG, payload)
                continue
            if opcode == OP_PONG:
                continue
            if opcode == OP_CLOSE:
                self.close_code = struct.unpack("!H", payload[:2])[0] if len(payload) >= 2 else 1005
                self.close_reason = payload[2:].decode("utf-8", "replace")
                self.close(1000 if self.close_code == 1005 else self.close_code)
                return None
            if opcode == OP_CONTINUATION:
                if kind is None:
                    self._fail(1002, "a continuation frame without a message")
            elif opcode in (OP_TEXT, OP_BINARY):
                if kind is not None:
                    self._fail(1002, "a new message inside a fragmented one")
                kind = opcode
            else:
                self._fail(1002, f"unknown opcode {opcode:#x}")
            parts.append(payload)
            size += len(payload)
            if size > self.max_size:
                self._fail(1009, f"a message over the {self.max_size}-byte limit")
            if fin:
                data = b"".join(parts)
                if kind == OP_BINARY:  # protocol v1 is text only: skip it
                    parts, kind, size = [], None, 0
                    continue
                try:
                    return data.decode("utf-8")
                except UnicodeDecodeError:
                    self._fail(1007, "a text message that is not UTF-8")


# ------------------------------------------------------- network thread ---

class LiveClient:
    """The connection to the live server, on a background thread that reconnects after drops.

    The main thread calls :meth:`send_frame` (the newest unsent frame wins), :meth:`send_control`
    and :meth:`take_pose` (the newest pose since the last call, parsed; older ones are dropped).
    After each (re)connection the thread sends ``hello`` first.

    Args:
        url: ``ws://HOST:PORT`` of ``avatarposer live serve``.
        hello: the hello message (:func:`hello_message`).
        reconnect_seconds: wait between connection attempts.
    """

    def __init__(self, url: str, hello: dict, reconnect_seconds: float = 1.0, timeout: float = 5.0):
        parse_ws_url(url)  # fail now on a bad URL
        self.url, self.hello = url, dict(hello)
        self.reconnect_seconds, self.timeout = reconnect_seconds, timeout
        self._lock = threading.Lock()
        self._frame: dict | None = None
        self._controls: list[dict] = []
        self._pose: dict | None = None
        self._stop = threading.Event()
        self._wake_r, self._wake_w = socket.socketpair()
        self._thread: threading.Thread | None = None
        self.state = "idle"  # idle | connecting | open | reconnecting | closed
        self.error = ""
        self.rest_joints: np.ndarray | None = None  # from the last "ready"
        self.ready_count = 0
        self.connects = 0
        self.poses_received = 0
        self.errors: list[str] = []  # the server's error messages (last 20)

    def start(self) -> "LiveClient":
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="avatarposer-live-client", daemon=True)
            self._thread.start()
        return self

    def _wake(self) -> None:
        try:
            self._wake_w.send(b"\0")
        except OSError:
            pass

    def send_frame(self, message: dict) -> None:
        """Queue a frame message; replaces a frame not sent yet."""
        with self._lock:
            self._frame = message
        self._wake()

    def send_control(self, kind: str) -> None:
        """Queue ``{"type": kind}`` ("calibrate" or "reset"); sent before the next frame."""
        with self._lock:
            self._controls.append({"type": kind})
        self._wake()

    def take_pose(self) -> dict | None:
        """The newest parsed ``pose`` message since the last call, or None."""
        with self._lock:
            pose, self._pose = self._pose, None
        return pose

    def stop(self, timeout: float = 5.0) -> None:
        """Close the connection and end the thread; idempotent."""
        self._stop.set()
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout)
        self.state = "closed"
        for s in (self._wake_r, self._wake_w):
            try:
                s.close()
            except OSError:
                pass

    # -- the thread
    def _run(self) -> None:
        while not self._stop.is_set():
            self.state = "connecting"
            ws = None
            try:
                ws = WebSocket.connect(self.url, timeout=self.timeout)
                ws.send_text(json.dumps(self.hello))
                with self._lock:
                    self._frame = None  # frames made before this connection are stale
                self.connects += 1
                self.error = ""
                self.state = "open"
                self._serve(ws)
            except (OSError, WebSocketError) as exc:
                self.error = str(exc) or type(exc).__name__
            finally:
                if ws is not None:
                    ws.close()
            if self._stop.is_set():
                break
            self.state = "reconnecting"
            self._stop.wait(self.reconnect_seconds)
        self.state = "closed"

    def _serve(self, ws: WebSocket) -> None:
        while not self._stop.is_set():
            if not ws.pending():
                readable, _, _ = select.select([ws.sock, self._wake_r], [], [], 1.0)
                if self._wake_r in readable:
                    self._wake_r.recv(4096)
                    self._flush(ws)
                if ws.sock not in readable:
                    continue
            text = ws.recv()
            if text is None:
                self.error = f"server closed the connection ({ws.close_code} {ws.close_reason})".strip()
                return
            self._handle(text)

    def _flush(self, ws: WebSocket) -> None:
        with self._lock:
            controls, self._controls = self._controls, []
            frame, self._frame = self._frame, None
        for message in controls + ([frame] if frame is not None else []):
            ws.send_text(json.dumps(message, allow_nan=False))

    def _handle(self, text: str) -> None:
        try:
            msg = parse_server_message(text)
        except ProtocolError as exc:
            self.error = str(exc)
            return
        if msg["type"] == "pose":
            with self._lock:
                self._pose = msg
            self.poses_received += 1
        elif msg["type"] == "ready":
            self.rest_joints = msg["rest_joints"]
            self.ready_count += 1
        else:
            self.errors = (self.errors + [str(msg.get("message", ""))])[-20:]
            self.error = "server: " + self.errors[-1]


# ================================================================= Blender ===

if bpy is not None:
    from bpy.props import EnumProperty, FloatProperty, PointerProperty, StringProperty
    from bpy_extras.io_utils import ImportHelper
    from mathutils import Matrix, Quaternion

    _client: LiveClient | None = None
    _seq = 0
    _t0 = 0.0
    _last_pose: dict | None = None
    # armature object name -> (its action unlinked while live, that action's use_fake_user, bone rotation modes)
    _held: dict = {}

    def _settings(context=None):
        return (context or bpy.context).scene.avatarposer_live

    def _object_pose(obj) -> tuple[np.ndarray, np.ndarray]:
        m = obj.matrix_world
        q = m.to_quaternion()
        return np.array(m.translation), np.array([q.x, q.y, q.z, q.w])

    def _read_source(context, settings):
        """(positions (3,3), quaternions xyzw (3,4), lost (3,)) of the source, in the hello's convention."""
        positions, quats, lost = np.zeros((3, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (3, 1)), [False] * 3
        if settings.source == "VR":
            state = context.window_manager.xr_session_state
            if state is None or not bpy.types.XrSessionState.is_running(context):
                return positions, quats, [True] * 3
            poses = [(state.viewer_pose_location, state.viewer_pose_rotation)]
            for index in (0, 1):  # 0 = left hand, 1 = right hand (the VR add-on's user paths)
                poses.append((state.controller_grip_location_get(context, index),
                              state.controller_grip_rotation_get(context, index)))
            for k, (loc, rot) in enumerate(poses):
                q = np.array([rot[0], rot[1], rot[2], rot[3]], dtype=np.float64)  # mathutils: wxyz
                if not np.any(q):
                    lost[k] = True
                    continue
                positions[k], quats[k] = world_to_openxr_pose(np.array(loc), q)
            return positions, quats, lost
        for k, obj in enumerate((settings.head_object, settings.left_object, settings.right_object)):
            if obj is None:
                lost[k] = True
            else:
                positions[k], quats[k] = _object_pose(obj)
        return positions, quats, lost

    def _ensure_empties(context):
        """The root empty and the 22 joint empties, parented as the SMPL tree (created once)."""
        collection = context.scene.collection
        root = bpy.data.objects.get(EMPTY_ROOT)
        if root is None:
            root = bpy.data.objects.new(EMPTY_ROOT, None)
            root.empty_display_type = "PLAIN_AXES"
            collection.objects.link(root)
        empties = []
        for j, name in enumerate(JOINT_NAMES):
            obj = bpy.data.objects.get(EMPTY_PREFIX + name)
            if obj is None:
                obj = bpy.data.objects.new(EMPTY_PREFIX + name, None)
                obj.empty_display_type = "ARROWS"
                obj.empty_display_size = 0.06
                collection.objects.link(obj)
            parent = root if j == 0 else empties[PARENTS[j]]
            if obj.parent != parent:
                obj.parent = parent
                obj.matrix_parent_inverse = Matrix.Identity(4)
            obj.rotation_mode = "QUATERNION"
            empties.append(obj)
        return empties

    def _hold_armature(arm) -> None:
        """Before a live pose on ``arm``: unlink its action (kept alive with a fake user) and note its bones'
        rotation modes. Otherwise a frame change or playback re-applies the action's keys: the imported BVH's
        root location snaps back while the quaternions (the action keys Euler angles) stay live.
        :func:`_release_armatures` puts both back."""
        if arm.name not in _held:
            _held[arm.name] = (None, False, {b.name: b.rotation_mode for b in arm.pose.bones})
        anim = arm.animation_data
        if anim is not None and anim.action is not None:
            action, fake_user, modes = _held[arm.name]
            if action is None:
                _held[arm.name] = (anim.action, anim.action.use_fake_user, modes)
                anim.action.use_fake_user = True
            anim.action = None

    def _release_armatures() -> None:
        """Give every armature driven since the connection its action and bone rotation modes back."""
        for name, (action, fake_user, modes) in _held.items():
            arm = bpy.data.objects.get(name)
            if arm is None or arm.type != "ARMATURE":
                continue
            for bone in arm.pose.bones:
                if bone.name in modes:
                    bone.rotation_mode = modes[bone.name]
            try:
                alive = action is not None and action.name in bpy.data.actions
            except ReferenceError:  # the action was deleted meanwhile
                alive = False
            if alive:
                action.use_fake_user = fake_user
                (arm.animation_data or arm.animation_data_create()).action = action
        _held.clear()

    def _apply_pose(context, settings, pose: dict, rest_joints) -> None:
        if rest_joints is None:
            return
        if settings.target == "EMPTIES":
            locations, rotations = empty_transforms(pose["poses"], pose["trans"], rest_joints)
            for obj, loc, rot in zip(_ensure_empties(context), locations, rotations):
                obj.location = loc
                obj.rotation_quaternion = Quaternion(rot)
            return
        arm = settings.armature
        if arm is None or arm.type != "ARMATURE":
            return
        bones = [arm.pose.bones.get(name) for name in JOINT_NAMES]
        if bones[0] is None:
            settings.status = f"{arm.name} has no bone named 'pelvis' (SMPL joint names needed)"
            return
        _hold_armature(arm)
        rest = np.stack([np.array(b.bone.matrix_local) if b is not None else np.eye(4) for b in bones])
        locations, rotations = armature_basis(pose["poses"], pose["trans"], rest_joints, rest)
        for j, bone in enumerate(bones):
            if bone is None:
                continue
            bone.rotation_mode = "QUATERNION"
            bone.rotation_quaternion = Quaternion(rotations[j])
            if j == 0:
                bone.location = locations[0]

    def _tick():
        """bpy.app.timers callback (main thread): send the source's frame, apply the newest pose."""
        global _seq, _last_pose
        client = _client
        if client is None:
            return None
        context = bpy.context
        settings = _settings(context)
        try:
            if client.state == "open":
                positions, quats, lost = _read_source(context, settings)
                client.send_frame(frame_message(_seq, time.monotonic() - _t0, positions, quats, lost))
                _seq += 1
            pose = client.take_pose()
            if pose is not None:
                _last_pose = pose
                _apply_pose(context, settings, pose, client.rest_joints)
            status = client.state + (f" | pose {_last_pose['status']} #{_last_pose['seq']}" if _last_pose else "")
            settings.status = status + (f" | {client.error}" if client.error else "")
        except Exception as exc:  # keep the timer alive; show what went wrong
            settings.status = f"error: {type(exc).__name__}: {exc}"
        for window in context.window_manager.windows:
            for area in window.screen.areas:
                if area.type == "VIEW_3D":
                    area.tag_redraw()
        return 1.0 / max(settings.rate, 1.0)

    def _disconnect():
        global _client, _last_pose
        if _client is not None:
            _client.stop()
        _client, _last_pose = None, None
        _release_armatures()
        if bpy.app.timers.is_registered(_tick):
            bpy.app.timers.unregister(_tick)

    class AvatarPoserLiveSettings(bpy.types.PropertyGroup):
        url: StringProperty(name="URL", default=DEFAULT_URL, description="avatarposer live serve address")
        source: EnumProperty(name="Source", items=[
            ("VR", "VR session", "Blender's VR session (OpenXR): viewer pose and controller grip poses"),
            ("OBJECTS", "Objects", "Three objects whose world transforms are the SMPL head and wrist joint poses"),
        ], default="VR")
        target: EnumProperty(name="Drive", items=[
            ("ARMATURE", "Armature", "An armature with bones named as the SMPL joints (the imported BVH)"),
            ("EMPTIES", "Empties", "22 empties parented as the SMPL tree under an 'AvatarPoser' empty"),
        ], default="EMPTIES")
        armature: PointerProperty(name="Armature", type=bpy.types.Object)
        head_object: PointerProperty(name="Head", type=bpy.types.Object)
        left_object: PointerProperty(name="Left wrist", type=bpy.types.Object)
        right_object: PointerProperty(name="Right wrist", type=bpy.types.Object)
        rate: FloatProperty(name="Rate", default=60.0, min=1.0, max=240.0, description="Frames sent per second [Hz]")
        status: StringProperty(name="Status", default="disconnected")

    class AVATARPOSER_OT_connect(bpy.types.Operator):
        bl_idname = "avatarposer.connect"
        bl_label = "Connect"
        bl_description = "Connect to the live server and drive the target"

        def execute(self, context):
            global _client, _seq, _t0
            _disconnect()
            settings = _settings(context)
            convention = "openxr" if settings.source == "VR" else "world"
            try:
                _client = LiveClient(settings.url, hello_message(convention, settings.rate)).start()
            except WebSocketError as exc:
                self.report({"ERROR"}, str(exc))
                return {"CANCELLED"}
            _seq, _t0 = 0, time.monotonic()
            bpy.app.timers.register(_tick, first_interval=0.05)
            settings.status = "connecting"
            return {"FINISHED"}

    class AVATARPOSER_OT_disconnect(bpy.types.Operator):
        bl_idname = "avatarposer.disconnect"
        bl_label = "Disconnect"

        def execute(self, context):
            _disconnect()
            _settings(context).status = "disconnected"
            return {"FINISHED"}

    class AVATARPOSER_OT_calibrate(bpy.types.Operator):
        bl_idname = "avatarposer.calibrate"
        bl_label = "Calibrate"
        bl_description = "Recalibrate the body from the last seconds: stand still, upright"

        def execute(self, context):
            if _client is None:
                self.report({"WARNING"}, "not connected")
                return {"CANCELLED"}
            _client.send_control("calibrate")
            return {"FINISHED"}

    class AVATARPOSER_OT_reset(bpy.types.Operator):
        bl_idname = "avatarposer.reset"
        bl_label = "Reset"
        bl_description = "Reset the stream (after a recentre)"

        def execute(self, context):
            if _client is not None:
                _client.send_control("reset")
            return {"FINISHED"}

    class AVATARPOSER_OT_import_bvh(bpy.types.Operator, ImportHelper):
        bl_idname = "avatarposer.import_bvh"
        bl_label = "Import AvatarPoser BVH"
        bl_description = "Import a BVH written by `avatarposer data export` (y-up, SMPL joint names)"
        filename_ext = ".bvh"
        filter_glob: StringProperty(default="*.bvh", options={"HIDDEN"})
        unit: EnumProperty(name="Unit", items=[("cm", "Centimetres", "the export's default"),
                                               ("m", "Metres", "--unit m")], default="cm")

        def execute(self, context):
            result = bpy.ops.import_anim.bvh(filepath=self.filepath, global_scale=BVH_UNIT_SCALES[self.unit],
                                             **BVH_IMPORT_SETTINGS)
            if "FINISHED" in result and context.active_object is not None:
                _settings(context).armature = context.active_object
                _settings(context).target = "ARMATURE"
            return result

    class AVATARPOSER_PT_panel(bpy.types.Panel):
        bl_label = "AvatarPoser Live"
        bl_space_type = "VIEW_3D"
        bl_region_type = "UI"
        bl_category = "AvatarPoser"

        def draw(self, context):
            s = _settings(context)
            layout = self.layout
            layout.prop(s, "url")
            layout.prop(s, "source")
            if s.source == "OBJECTS":
                for name in ("head_object", "left_object", "right_object"):
                    layout.prop(s, name)
            layout.prop(s, "rate")
            layout.prop(s, "target")
            if s.target == "ARMATURE":
                layout.prop(s, "armature")
            row = layout.row()
            row.operator(AVATARPOSER_OT_connect.bl_idname)
            row.operator(AVATARPOSER_OT_disconnect.bl_idname)
            row = layout.row()
            row.operator(AVATARPOSER_OT_calibrate.bl_idname)
            row.operator(AVATARPOSER_OT_reset.bl_idname)
            layout.operator(AVATARPOSER_OT_import_bvh.bl_idname, icon="ARMATURE_DATA")
            layout.label(text=s.status)

    _CLASSES = (AvatarPoserLiveSettings, AVATARPOSER_OT_connect, AVATARPOSER_OT_disconnect,
                AVATARPOSER_OT_calibrate, AVATARPOSER_OT_reset, AVATARPOSER_OT_import_bvh, AVATARPOSER_PT_panel)

    def register():
        for cls in _CLASSES:
            bpy.utils.register_class(cls)
        bpy.types.Scene.avatarposer_live = PointerProperty(type=AvatarPoserLiveSettings)

    def unregister():
        _disconnect()
        del bpy.types.Scene.avatarposer_live
        for cls in reversed(_CLASSES):
            bpy.utils.unregister_class(cls)
