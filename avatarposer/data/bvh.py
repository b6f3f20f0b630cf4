"""BVH motion files: reading, forward kinematics in the file's own world, writing.

Conventions of the format as read here:

* Euler angles [deg] are intrinsic in the listed channel order, so a joint with
  ``Zrotation Xrotation Yrotation`` has local rotation ``R = Rz @ Rx @ Ry``.
* A joint's local translation is its ``OFFSET``; where the joint has position
  channels, those channels replace the matching offset components (so 6-channel
  joints that repeat their offset every frame, and roots that give an absolute
  position, both come out right).
* Any joint may have 3 or 6 channels (or any subset of the six), in any order.
"""
from __future__ import annotations

import dataclasses
import math
import os
import re
from pathlib import Path

import numpy as np

from ..atomic import atomic_path
from ..geometry.skeleton import (FPS_RANGE, MAX_BVH_JOINTS, MAX_POSITION, MAX_REST_COORD, MAX_ROTVEC_NORM, InputError,
                                 axis_rotations, clip_text)

CHANNEL_NAMES = ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")

# Ranges the reader accepts (``skeleton``'s physical ranges), in file units: lengths may be in mm, the
# smallest unit BVH exporters use, and angles are degrees.
UNITS_PER_METRE_MAX = 1000.0
MAX_OFFSET = MAX_REST_COORD * UNITS_PER_METRE_MAX  # |OFFSET| and End Site coordinates
MAX_POSITION_CHANNEL = MAX_POSITION * UNITS_PER_METRE_MAX  # |X/Y/Zposition| values
MAX_ROTATION_CHANNEL = math.degrees(MAX_ROTVEC_NORM)  # |X/Y/Zrotation| values [deg]


class BvhError(InputError):
    """A malformed BVH file; the message names the file and the problem (at most ``errors.MAX_MESSAGE_CHARS``
    characters: a token, name or line of the file is quoted cut short)."""


def _quote(value, limit: int = 60) -> str:
    """``repr(value)`` of a token, name or list from the file, at most about ``limit`` characters."""
    return clip_text(repr(value), limit)


@dataclasses.dataclass
class BvhFile:
    """A parsed BVH file.

    Attributes:
        names: (J,) joint names in file order (ROOT first; End Sites are not joints).
        parents: (J,) parent index of each joint, -1 for the root.
        offsets: (J,3) OFFSET of each joint from its parent, file units.
        channels: (J,) tuple of channel names per joint, e.g. ("Zrotation", "Xrotation", "Yrotation").
        end_sites: {joint index: (3,) OFFSET of its End Site}.
        frame_time: seconds per frame.
        motion: (T,C) channel values, C = total number of channels, columns in file order.
        path: where it was read from (for messages).
    """

    names: list[str]
    parents: list[int]
    offsets: np.ndarray
    channels: list[tuple[str, ...]]
    end_sites: dict[int, np.ndarray]
    frame_time: float
    motion: np.ndarray
    path: str = ""

    @property
    def num_frames(self) -> int:
        return self.motion.shape[0]

    @property
    def num_joints(self) -> int:
        return len(self.names)

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    def channel_columns(self) -> list[np.ndarray]:
        """(J,) arrays of motion column indices of each joint's channels."""
        cols, start = [], 0
        for ch in self.channels:
            cols.append(np.arange(start, start + len(ch)))
            start += len(ch)
        return cols

    def zero_pose(self) -> "BvhFile":
        """A one-frame copy in the zero pose: all rotations 0, the root at its OFFSET, the other
        joints' position channels (bone lengths) as in frame 0."""
        row = self.motion[0].copy()
        for j, (ch, cols) in enumerate(zip(self.channels, self.channel_columns())):
            for name, c in zip(ch, cols):
                if name.endswith("rotation"):
                    row[c] = 0.0
                elif self.parents[j] < 0:
                    row[c] = self.offsets[j, "XYZ".index(name[0])]
        return dataclasses.replace(self, motion=row[None])

    def local_transforms(self) -> tuple[np.ndarray, np.ndarray]:
        """Local rotations (T,J,3,3) and translations (T,J,3) [file units] of every joint."""
        t, nj = self.num_frames, self.num_joints
        rot = np.broadcast_to(np.eye(3), (t, nj, 3, 3)).copy()
        trans = np.broadcast_to(self.offsets, (t, nj, 3)).copy()
        groups: dict[str, tuple[list[int], list[np.ndarray]]] = {}
        for j, (ch, cols) in enumerate(zip(self.channels, self.channel_columns())):
            rcols = [c for name, c in zip(ch, cols) if name.endswith("rotation")]
            order = "".join(name[0] for name in ch if name.endswith("rotation"))
            for name, c in zip(ch, cols):
                if name.endswith("position"):
                    trans[:, j, "XYZ".index(name[0])] = self.motion[:, c]
            if order:
                joints, columns = groups.setdefault(order, ([], []))
                joints.append(j)
                columns.append(np.asarray(rcols))
        for order, (joints, columns) in groups.items():
            rot[:, joints] = euler_to_matrix(self.motion[:, np.stack(columns)], order)
        return rot, trans

    def global_transforms(self, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """Global rotations (T,J,3,3) and positions (T,J,3) in the file's world, positions times ``scale``."""
        from ..geometry.fk import tree_fk  # deferred: fk imports torch, the parser does not need it

        local_rot, local_trans = self.local_transforms()
        return tree_fk(local_rot, local_trans * scale, self.parents)


def euler_to_matrix(angles_deg: np.ndarray, order: str) -> np.ndarray:
    """(...,k) intrinsic Euler angles [deg] in ``order`` (k letters of "XYZ", e.g. "ZXY") -> (...,3,3).

    ``R = R_order[0] @ R_order[1] @ ...``, the BVH convention; same as
    ``Rotation.from_euler(order.upper(), ...)``, written out because it is ~5x faster.
    """
    rad = np.radians(angles_deg)
    out = None
    for k, axis in enumerate("XYZ".index(a) for a in order.upper()):
        m = axis_rotations(axis, rad[..., k])
        out = m if out is None else out @ m
    return out


# ------------------------------------------------------------------ reading ---
_TOKEN = re.compile(r"\S+")
_MOTION_LINE = re.compile(r"^[ \t]*MOTION[ \t]*\r?$", re.MULTILINE)


def parse_bvh(path: str | os.PathLike) -> BvhFile:
    """Read a BVH file; raises :class:`BvhError` naming the file and the problem."""
    path = Path(path)
    if not path.is_file():
        raise BvhError(f"{path}: no such BVH file")
    try:
        text = path.read_text(errors="replace")
    except OSError as exc:
        raise BvhError(f"{path}: cannot read ({exc})") from exc
    if not text.strip():
        raise BvhError(f"{path}: file is empty")
    motion_line = _MOTION_LINE.search(text)
    if motion_line is None:
        raise BvhError(f"{path}: no MOTION section (truncated file or not a BVH)")
    head, body = text[:motion_line.start()], text[motion_line.start() + len("MOTION"):]
    names, parents, offsets, channels, end_sites = _parse_hierarchy(path, head)
    frame_time, motion = _parse_motion(path, body, [c for ch in channels for c in ch], head.count("\n") + 1)
    return BvhFile(names, parents, np.array(offsets, dtype=np.float64).reshape(-1, 3), channels, end_sites,
                   frame_time, motion, str(path))


def _parse_hierarchy(path: Path, head: str):
    lines = head.splitlines()
    tokens = [(n + 1, m.group()) for n, line in enumerate(lines) for m in _TOKEN.finditer(line)]
    if not tokens or tokens[0][1] != "HIERARCHY":
        raise BvhError(f"{path}: does not start with HIERARCHY")
    names, parents, offsets, channels, end_sites = [], [], [], [], {}
    seen: set[str] = set()  # the names, for a constant-time duplicate check
    stack: list[int] = []  # open joint indices; -2 marks an End Site block
    pending: int | None = None
    end_owner = -1  # the joint whose End Site is being read
    i = 1

    def take(k: int, what: str, line: int) -> list[str]:
        nonlocal i
        if i + k > len(tokens):
            raise BvhError(f"{path}: line {line}: truncated HIERARCHY while reading {what}")
        out = [tok for _, tok in tokens[i:i + k]]
        i += k
        return out

    def floats(vals: list[str], what: str, line: int) -> list[float]:
        try:
            out = [float(v) for v in vals]
        except ValueError:
            raise BvhError(f"{path}: line {line}: {what} must be numbers, got {_quote(' '.join(vals))}") from None
        if not all(math.isfinite(v) for v in out):
            raise BvhError(f"{path}: line {line}: {what} contains NaN or inf")
        if max(abs(v) for v in out) > MAX_OFFSET:
            raise BvhError(f"{path}: line {line}: {what} {out} is beyond {MAX_OFFSET:g} file units "
                           f"({MAX_REST_COORD:g} m in mm); not a body")
        return out

    while i < len(tokens):
        line, tok = tokens[i]
        i += 1
        if tok in ("ROOT", "JOINT"):
            if tok == "ROOT" and (names or stack):
                raise BvhError(f"{path}: line {line}: only one ROOT is supported")
            if tok == "JOINT" and not stack:
                raise BvhError(f"{path}: line {line}: JOINT outside any ROOT (no ROOT)")
            if stack and stack[-1] == -2:
                raise BvhError(f"{path}: line {line}: JOINT inside an End Site")
            (name,) = take(1, "a joint name", line)
            if name in seen:
                raise BvhError(f"{path}: line {line}: duplicate joint name {_quote(name)}")
            if len(names) == MAX_BVH_JOINTS:
                raise BvhError(f"{path}: line {line}: more than {MAX_BVH_JOINTS} joints; not a body skeleton")
            seen.add(name)
            names.append(name)
            parents.append(stack[-1] if stack else -1)
            offsets.append(None)
            channels.append(())
            pending = len(names) - 1
        elif tok == "End":
            take(1, "End Site", line)
            if not stack or stack[-1] < 0:
                raise BvhError(f"{path}: line {line}: End Site outside a joint")
            end_owner = stack[-1]
            pending = -2
        elif tok == "{":
            if pending is None:
                raise BvhError(f"{path}: line {line}: unexpected '{{'")
            stack.append(pending)
            pending = None
        elif tok == "}":
            if not stack:
                raise BvhError(f"{path}: line {line}: unmatched '}}'")
            stack.pop()
        elif tok == "OFFSET":
            vals = floats(take(3, "OFFSET", line), "OFFSET", line)
            if not stack:
                raise BvhError(f"{path}: line {line}: OFFSET outside a joint")
            if stack[-1] == -2:
                end_sites[end_owner] = np.array(vals)
            else:
                offsets[stack[-1]] = vals
        elif tok == "CHANNELS":
            (count,) = take(1, "CHANNELS count", line)
            if not (count.isascii() and count.isdigit() and len(count) <= 9) or not stack or stack[-1] < 0:
                raise BvhError(f"{path}: line {line}: malformed CHANNELS line (count {_quote(count, 20)})")
            names_ch = tuple(take(int(count), "CHANNELS", line))
            bad = [c for c in names_ch if c not in CHANNEL_NAMES]
            if bad:
                raise BvhError(f"{path}: line {line}: {len(bad)} unknown channel name(s) {_quote(bad[:3])} for joint "
                               f"{_quote(names[stack[-1]])}; valid: {', '.join(CHANNEL_NAMES)}")
            if len(set(names_ch)) != len(names_ch):
                raise BvhError(f"{path}: line {line}: repeated channel in {len(names_ch)} channels "
                               f"{_quote(names_ch[:6], 120)}{' ...' if len(names_ch) > 6 else ''}; a joint has "
                               "at most 6, each once")
            channels[stack[-1]] = names_ch
        else:
            raise BvhError(f"{path}: line {line}: unexpected token {_quote(tok)} in HIERARCHY")
    if not names:
        raise BvhError(f"{path}: no ROOT joint in HIERARCHY")
    if stack:
        raise BvhError(f"{path}: HIERARCHY not closed ({len(stack)} '{{' left open; truncated file?)")
    missing = [n for n, o in zip(names, offsets) if o is None]
    if missing:
        raise BvhError(f"{path}: {len(missing)} joint(s) without OFFSET: {_quote(missing[:5], 120)}")
    return names, parents, offsets, channels, end_sites


def _parse_motion(path: Path, body: str, columns: list[str], first_line: int) -> tuple[float, np.ndarray]:
    """Frame time [s] and (T,C) motion of the text after ``MOTION``; ``columns``: (C,) channel names."""
    num_channels = len(columns)
    lines = body.splitlines()
    # lines[0] is the rest of the "MOTION" line.
    header = {}
    n = 1
    while n < len(lines) and len(header) < 2:
        line = lines[n].strip()
        if line:
            key, _, value = line.partition(":")
            key = key.strip().lower()
            if key not in ("frames", "frame time"):
                raise BvhError(f"{path}: line {first_line + n}: expected 'Frames:' and 'Frame Time:', "
                               f"got {_quote(line)}")
            header[key] = (value.strip(), first_line + n)
        n += 1
    if len(header) < 2:
        raise BvhError(f"{path}: truncated MOTION header (needs 'Frames:' and 'Frame Time:')")
    try:
        num_frames = int(header["frames"][0])
        frame_time = float(header["frame time"][0])
    except ValueError:
        raise BvhError(f"{path}: malformed 'Frames:'/'Frame Time:' values {_quote(header['frames'][0])}, "
                       f"{_quote(header['frame time'][0])}") from None
    if num_frames < 1:
        raise BvhError(f"{path}: line {header['frames'][1]}: declares {num_frames} frames; needs at least 1")
    if not (math.isfinite(frame_time) and frame_time > 0):
        raise BvhError(f"{path}: line {header['frame time'][1]}: Frame Time must be > 0, got {frame_time}")
    low, high = FPS_RANGE
    if not 1.0 / high <= frame_time <= 1.0 / low:
        raise BvhError(f"{path}: line {header['frame time'][1]}: Frame Time {frame_time:g} s is outside "
                       f"[{1.0 / high:g}, {1.0 / low:g}] s (frame rates {low:g}-{high:g} Hz)")
    rows = [(first_line + k, line) for k, line in enumerate(lines[n:], start=n) if line.strip()]
    if len(rows) < num_frames:
        raise BvhError(f"{path}: truncated file: declares {num_frames} frames but has {len(rows)}")
    if len(rows) > num_frames:
        raise BvhError(f"{path}: line {rows[num_frames][0]}: more frame lines than the {num_frames} declared")
    flat = " ".join(line for _, line in rows).split()
    if len(flat) != num_frames * num_channels:
        for line_no, line in rows:
            count = len(line.split())
            if count != num_channels:
                raise BvhError(f"{path}: line {line_no}: frame has {count} values, expected {num_channels} "
                               "(one per channel)")
    try:
        motion = np.array(flat, dtype=np.float64)
    except ValueError:  # name the first line with a value that is not a number (should numpy and Python
        # disagree on a spelling, and Python read them all, those values are used)
        values = []
        for line_no, line in rows:
            try:
                values.extend(float(v) for v in line.split())
            except ValueError as exc:
                raise BvhError(f"{path}: line {line_no}: not a number ({clip_text(exc, 100)})") from None
        motion = np.array(values)
    motion = motion.reshape(num_frames, num_channels)
    bad = ~np.isfinite(motion)
    if bad.any():
        frame = int(np.argwhere(bad)[0][0])
        raise BvhError(f"{path}: line {rows[frame][0]}: NaN or inf value in frame {frame}")
    limits = np.array([MAX_ROTATION_CHANNEL if c.endswith("rotation") else MAX_POSITION_CHANNEL for c in columns])
    far = np.abs(motion) > limits
    if far.any():
        frame, col = (int(v) for v in np.argwhere(far)[0])
        raise BvhError(f"{path}: line {rows[frame][0]}: {columns[col]} value {motion[frame, col]:g} in frame {frame} "
                       f"is beyond {limits[col]:g} ({'degrees' if columns[col].endswith('rotation') else 'file units'})")
    return frame_time, motion


# ------------------------------------------------------------------ writing ---
def write_bvh(path: str | os.PathLike, names: list[str], parents: list[int], offsets: np.ndarray,
              channels: list[tuple[str, ...]], motion: np.ndarray, frame_time: float,
              end_sites: dict[int, np.ndarray] | None = None) -> Path:
    """Write a BVH file atomically; returns the path.

    Args:
        names, parents: (J,) joint names and parent indices; parents must precede children,
            joint 0 is the root.
        offsets: (J,3) OFFSETs, file units.
        channels: (J,) channel name tuples (see ``CHANNEL_NAMES``).
        motion: (T,C) channel values, columns in joint order.
        frame_time: seconds per frame.
        end_sites: {joint index: (3,) End Site OFFSET}; joints without children and not
            listed get a zero End Site.
    """
    path = Path(path)
    offsets = np.asarray(offsets, dtype=np.float64)
    motion = np.atleast_2d(np.asarray(motion, dtype=np.float64))
    end_sites = end_sites or {}
    if parents[0] != -1 or any(p >= j or p < 0 for j, p in enumerate(parents) if j):
        raise BvhError(f"{path}: joint 0 must be the only root and parents must precede children")
    if motion.shape[1] != sum(len(c) for c in channels):
        raise BvhError(f"{path}: motion has {motion.shape[1]} columns, channels need {sum(len(c) for c in channels)}")
    if not np.isfinite(motion).all():
        raise BvhError(f"{path}: motion contains NaN or inf")
    children = {j: [c for c, p in enumerate(parents) if p == j] for j in range(len(names))}
    order: list[int] = []  # file (depth-first) order of the joints
    stack = [0]
    while stack:
        j = stack.pop()
        order.append(j)
        stack.extend(reversed(children[j]))
    starts = np.cumsum([0] + [len(c) for c in channels])
    motion = motion[:, np.concatenate([np.arange(starts[j], starts[j + 1]) for j in order])]
    out = ["HIERARCHY"]

    def emit(j: int, depth: int) -> None:
        pad = "\t" * depth
        out.append(f"{pad}{'ROOT' if j == 0 else 'JOINT'} {names[j]}")
        out.append(pad + "{")
        out.append(f"{pad}\tOFFSET {' '.join(f'{v:.6f}' for v in offsets[j])}")
        out.append(f"{pad}\tCHANNELS {len(channels[j])} {' '.join(channels[j])}")
        for c in children[j]:
            emit(c, depth + 1)
        if not children[j] or j in end_sites:
            end = end_sites.get(j, np.zeros(3))
            out.extend([f"{pad}\tEnd Site", f"{pad}\t{{", f"{pad}\t\tOFFSET {' '.join(f'{v:.6f}' for v in end)}",
                        f"{pad}\t}}"])
        out.append(pad + "}")

    emit(0, 0)
    out += ["MOTION", f"Frames: {motion.shape[0]}", f"Frame Time: {frame_time:.8f}"]
    out += [" ".join(f"{v:.6f}" for v in row) for row in motion]
    with atomic_path(path) as tmp:
        Path(tmp).write_text("\n".join(out) + "\n")
    return path
