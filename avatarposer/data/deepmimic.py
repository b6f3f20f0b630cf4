"""DeepMimic motion files (DeepMimic, AMP, ASE reference motions) on the SMPL-22 skeleton, both ways.

A DeepMimic motion is JSON ``{"Loop": "wrap"|"none", "Frames": [[dt, root position (3), root rotation
(4, wxyz), then per joint a quaternion (4, wxyz) for a spherical joint or one angle [rad] for a revolute
one, nothing for a fixed one], ...]}`` in the joint order of its character file (``humanoid3d.txt``:
``{"Skeleton": {"Joints": [...]}, "BodyDefs": [...]}``). ``dt`` is the frame's duration [s] (the last
frame's is unused): a clip keeps its rate (one over the median duration, whole Hz within 0.1 %), and
one whose durations vary by more than 1 % is resampled to that rate (C2 splines). The world is y-up,
metres, ground at y = 0. Keys other than ``Frames`` (``Loop``, ``RightJoints``, ``CycleSync*``, ...)
are ignored. Files end in ``.txt`` or ``.json`` and are told
apart from joint lists and labels by content (:func:`is_deepmimic_file`: a JSON object with a
``"Frames"`` key).

Kinematics (DeepMimic's): a joint at ``Attach{X,Y,Z}`` in its parent's frame, its rotation after the
parent's; revolute joints turn about their frame's z axis. The humanoid3d character stands in its zero
pose with the arms hanging down, facing +x, +z to its right.

Mapping onto SMPL-22 (AMASS semantics; ``A`` = ``skeleton.BODY_TO_WORLD``, y-up -> z-up: x->x, y->z,
z->-y, so DeepMimic's +x stays the world's +x). Global rotations are ``Q = A G C`` with ``G`` the
DeepMimic joint's global rotation and ``C`` a constant that takes the SMPL body frame (x left, y up,
z forward) to the joint's frame: ``B`` (body x -> -z, y -> y, z -> x) for the trunk and legs, and
``B T`` for the arms, ``T`` the 90 deg turn about the body's z axis from the T-pose (SMPL's zero pose)
to DeepMimic's arms-down zero pose.

* root -> pelvis; hips, knees, ankles, shoulders, elbows one to one (a revolute knee or elbow is a
  hinge rotation about its axis); collars are the identity (the shoulder's rotation is DeepMimic's).
* chest -> spine1, spine2, spine3: the chest's rotation relative to the root, split evenly (each joint
  gets its cube root, by rotation-vector scaling), so that spine3 has the chest's global rotation.
* neck -> neck and head, split evenly in the same way: the head has the neck joint's global rotation.
* wrists and toes (``foot``) have no motion of their own: the identity. The humanoid3d wrists are
  fixed joints and it has no toes, so the hands and feet move with the forearms and shins.

Rest skeleton (22,3) [m], SMPL body frame, hung from the neutral rest pelvis: the character's joints in
its zero pose with the arms turned into a T, so every mapped joint's bone is the character's own.
Joint positions of the SMPL forward kinematics then equal the character's exactly on the pelvis and
legs; above the three-joint spine (neck, shoulders, arms) they are within 1 cm while the chest turns up
to 40 deg, 3.6 cm at 82 deg (the real clips' most, a sideflip). Segments the character lacks take
SMPL's neutral proportions (``NEUTRAL_REST_JOINTS``) scaled to it: spine1-3 lie on the root->chest line, spaced as SMPL's and centred (mean height) on the chest
joint, which cancels the split's position error to first order in the chest's rotation; collars and
the head sit at the neutral offsets from the shoulders and neck; the toe joints at the neutral offset
from the ankle, lowered so that the sole (``calibration.sole_clearance`` below them) is the
character's foot box sole.

Writing (:func:`save_deepmimic`) is the inverse for the humanoid3d character: spine1-3 compose into
the chest, neck and head into the neck, collars into the shoulders; wrists and toes are dropped. Each
bone keeps its world direction whatever the motion's rest pose (the rest bones are aligned first);
knees and elbows keep the angle between their two bones, and the hip (shoulder) turns by the smallest
rotation that puts the ankle (wrist) back where the motion has it. The root is the hip midpoint, scaled by the
character's over the motion's leg length, then shifted so the clip keeps the motion's floor
(:func:`avatarposer.data.floor.floor_height`).

The default character is the standard humanoid3d (``HUMANOID3D``, below), from DeepMimic's
``data/characters/humanoid3d.txt`` (Xue Bin Peng, 2018, MIT licence); a character file given overrides
it and must have the same joints (names, parents and types).
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import re
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..atomic import write_text
from ..geometry.fk import tree_fk
from ..geometry.rotations import (axis_angle_to_matrix_np, matrix_to_axis_angle_np, matrix_to_quaternion_np,
                                  quat_wxyz_to_xyzw, quaternion_to_matrix_np)
from ..geometry.skeleton import (BODY_TO_WORLD, BONE_LENGTH_RANGE, FPS_RANGE, MAX_FRAMES, MAX_POSITION,
                                 MAX_RESAMPLE_RATIO, MAX_REST_COORD, MAX_ROTVEC_NORM, NEUTRAL_REST_JOINTS, NUM_JOINTS,
                                 clip_text, joint_index)
from ..geometry.splines import interpolate_positions, interpolate_rotations
from .motion import DEFAULT_FPS, Motion, MotionFileError
from .repair import repair_impossible_rotations

MAX_FILE_BYTES = 1 << 28  # [bytes] 256 MiB: ~300,000 humanoid3d frames (40 min at 120 Hz)
SNIFF_BYTES = 1 << 16  # bytes :func:`is_deepmimic_file` reads
UNIFORM_DT_TOLERANCE = 0.01  # frame durations within 1 % of their median are one rate; else resampled
QUATERNION_NORM_RANGE = (0.1, 10.0)  # lengths of file quaternions accepted (and normalised)
JOINT_DOFS = {"none": 7, "spherical": 4, "revolute": 1, "fixed": 0}  # frame values per joint type

# The humanoid3d character (DeepMimic data/characters/humanoid3d.txt, MIT): name, parent, type, attach
# point [m] in the parent's frame (x forward, y up, z right) and limits [rad] per axis (LimLow/LimHigh).
HUMANOID3D: tuple[tuple[str, int, str, tuple[float, float, float], tuple[tuple[float, float], ...]], ...] = (
    ("root", -1, "none", (0.0, 0.0, 0.0), ()),
    ("chest", 0, "spherical", (0.0, 0.236151, 0.0), ((-1.2, 1.2), (-1.2, 1.2), (-1.2, 1.2))),
    ("neck", 1, "spherical", (0.0, 0.223894, 0.0), ((-1.0, 1.0), (-1.0, 1.0), (-1.0, 1.0))),
    ("right_hip", 0, "spherical", (0.0, 0.0, 0.084887), ((-1.2, 1.2), (-1.0, 1.0), (-1.57, 2.57))),
    ("right_knee", 3, "revolute", (0.0, -0.421546, 0.0), ((-3.14, 0.0),)),
    ("right_ankle", 4, "spherical", (0.0, -0.40987, 0.0), ((-1.0, 1.0), (-1.0, 1.0), (-1.57, 1.57))),
    ("right_shoulder", 1, "spherical", (-0.02405, 0.2435, 0.18311), ((-3.14, 0.5), (-1.5, 1.5), (-0.7, 3.14))),
    ("right_elbow", 6, "revolute", (0.0, -0.274788, 0.0), ((0.0, 3.14),)),
    ("right_wrist", 7, "fixed", (0.0, -0.258947, 0.0), ()),
    ("left_hip", 0, "spherical", (0.0, 0.0, -0.084887), ((-1.2, 1.2), (-1.0, 1.0), (-1.57, 2.57))),
    ("left_knee", 9, "revolute", (0.0, -0.421546, 0.0), ((-3.14, 0.0),)),
    ("left_ankle", 10, "spherical", (0.0, -0.40987, 0.0), ((-1.0, 1.0), (-1.0, 1.0), (-1.57, 1.57))),
    ("left_shoulder", 1, "spherical", (-0.02405, 0.2435, -0.18311), ((-0.5, 3.14), (-1.5, 1.5), (-0.7, 3.14))),
    ("left_elbow", 12, "revolute", (0.0, -0.274788, 0.0), ((0.0, 3.14),)),
    ("left_wrist", 13, "fixed", (0.0, -0.258947, 0.0), ()),
)
# The foot box of humanoid3d's ankle bodies: attach (0.045, -0.0225, 0), size (0.177, 0.055, 0.09) [m].
HUMANOID3D_SOLE_DEPTH = 0.05  # [m] the box's sole below the ankle joint

# SMPL joint <- DeepMimic joint whose world position it has (wrists included: a fixed joint has one).
POSITION_MAP: dict[str, str] = {
    "pelvis": "root", "left_hip": "left_hip", "right_hip": "right_hip", "left_knee": "left_knee",
    "right_knee": "right_knee", "left_ankle": "left_ankle", "right_ankle": "right_ankle", "neck": "neck",
    "left_shoulder": "left_shoulder", "right_shoulder": "right_shoulder", "left_elbow": "left_elbow",
    "right_elbow": "right_elbow", "left_wrist": "left_wrist", "right_wrist": "right_wrist",
}
MAPPED_JOINTS: tuple[int, ...] = tuple(joint_index(n) for n in POSITION_MAP)  # SMPL indices with a DeepMimic joint

# Body frame (x left, y up, z forward) -> humanoid3d frame (x forward, y up, z right).
_B = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
# T-pose arm -> hanging arm, about the body's z axis: left -90 deg (+x -> -y), right +90 deg (-x -> -y).
_ARM_DOWN = {"left": np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),
             "right": np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])}
_DIRECT = ("pelvis", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
           "left_shoulder", "right_shoulder", "left_elbow", "right_elbow")  # one SMPL joint per DeepMimic joint
_SPINE, _NECK = (3, 6, 9), (12, 15)
# Hinge chains (upper, hinge, lower joint) and the sign of the hinge's flexion (knees bend negative).
_LIMBS = (("left_hip", "left_knee", "left_ankle", -1.0), ("right_hip", "right_knee", "right_ankle", -1.0),
          ("left_shoulder", "left_elbow", "left_wrist", 1.0), ("right_shoulder", "right_elbow", "right_wrist", 1.0))
_FRAMES_KEY = re.compile(rb'"Frames"\s*:')


class DeepMimicError(MotionFileError):
    """A DeepMimic motion or character file that is malformed or does not fit the humanoid3d layout; the
    message names the file and the problem."""


@dataclasses.dataclass(frozen=True)
class DeepMimicCharacter:
    """A DeepMimic character's skeleton.

    Attributes:
        names, parents, types: (J,) joint names, parent indices (-1 for the root, parents first) and
            types ("none" for the root, "spherical", "revolute", "fixed").
        offsets: (J,3) [m] each joint's attach point in its parent's frame (y up).
        limits: (J,) per joint a (k,2) array of [low, high] limits [rad] per axis; k = 0 without limits
            (the file's "LimLow > LimHigh", as for the root and the fixed wrists).
        sole_depth: [m] the foot's sole below the ankle joint (from the ankle body's box).
        source: where it was read from.
    """

    names: tuple[str, ...]
    parents: tuple[int, ...]
    types: tuple[str, ...]
    offsets: np.ndarray
    limits: tuple[np.ndarray, ...]
    sole_depth: float = HUMANOID3D_SOLE_DEPTH
    source: str = "humanoid3d"

    @property
    def frame_width(self) -> int:
        """Values per frame: dt and each joint's (root 7, spherical 4, revolute 1, fixed 0)."""
        return 1 + sum(JOINT_DOFS[t] for t in self.types)

    def index(self, name: str) -> int:
        """Index of joint ``name`` (file order)."""
        return self.names.index(name)

    def zero_pose(self) -> np.ndarray:
        """(J,3) [m] joint positions in the zero pose, root at the origin (the character's frame)."""
        _, pos = tree_fk(np.broadcast_to(np.eye(3), (len(self.names), 3, 3)), self.offsets, self.parents)
        return pos


def humanoid3d() -> DeepMimicCharacter:
    """The standard humanoid3d character (``HUMANOID3D``)."""
    names, parents, types, offsets, limits = zip(*HUMANOID3D)
    return DeepMimicCharacter(names, parents, types, np.array(offsets),
                              tuple(np.array(lim, dtype=np.float64).reshape(-1, 2) for lim in limits))


def _quote(value, limit: int = 60) -> str:
    return clip_text(repr(value), limit)


def _read_json(path: Path, what: str):
    """The parsed JSON of ``path``; :class:`DeepMimicError` naming it when missing, too big or not JSON."""
    if not path.is_file():
        raise DeepMimicError(f"{path}: no such DeepMimic {what} file")
    size = path.stat().st_size
    if size > MAX_FILE_BYTES:
        raise DeepMimicError(f"{path}: {size} bytes, over the {MAX_FILE_BYTES} a DeepMimic {what} file may have")
    try:
        return json.loads(path.read_bytes().decode("utf-8-sig"))
    except UnicodeDecodeError as exc:
        raise DeepMimicError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start}); not a DeepMimic "
                             f"{what}") from None
    except json.JSONDecodeError as exc:
        raise DeepMimicError(f"{path}: not JSON ({exc.msg} at line {exc.lineno} column {exc.colno}); not a "
                             f"DeepMimic {what}") from None
    except RecursionError:
        raise DeepMimicError(f"{path}: JSON nested too deeply; not a DeepMimic {what}") from None
    except ValueError as exc:  # an integer beyond Python's digit limit
        raise DeepMimicError(f"{path}: not a DeepMimic {what} ({clip_text(exc, 120)})") from None


def _number(value, where: str, limit: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise DeepMimicError(f"{where} must be a number, got {_quote(value)}")
    try:
        out = float(value)
    except OverflowError:
        raise DeepMimicError(f"{where} is beyond {limit:g}") from None
    if not (math.isfinite(out) and abs(out) <= limit):
        raise DeepMimicError(f"{where} must be finite and within {limit:g}, got {_quote(value)}")
    return out


def load_deepmimic_character(path: str | os.PathLike) -> DeepMimicCharacter:
    """Read a DeepMimic character file (``humanoid3d.txt``); raises :class:`DeepMimicError` naming it.

    The joints must be humanoid3d's (``HUMANOID3D``: names, parents, types), in any order with parents
    first; their attach points [m] (the bone lengths) and limits are the file's. Non-zero
    ``AttachTheta`` (rotated joint frames) is refused. The ankle body's box, where there is one, gives
    the sole depth.
    """
    path = Path(path)
    data = _read_json(path, "character")
    joints = data.get("Skeleton", {}).get("Joints") if isinstance(data, dict) and isinstance(
        data.get("Skeleton"), dict) else None
    if not isinstance(joints, list) or not joints:
        raise DeepMimicError(f"{path}: not a DeepMimic character: needs {{\"Skeleton\": {{\"Joints\": [...]}}}}"
                             + (" (this is a motion file)" if isinstance(data, dict) and "Frames" in data else ""))
    if len(joints) != len(HUMANOID3D):
        raise DeepMimicError(f"{path}: {len(joints)} joints; the humanoid3d layout has {len(HUMANOID3D)} "
                             f"({', '.join(j[0] for j in HUMANOID3D)})")
    names, parents, types, offsets, limits = [], [], [], [], []
    for k, joint in enumerate(joints):
        where = f"{path}: joint {k}"
        if not isinstance(joint, dict):
            raise DeepMimicError(f"{where}: a joint is a JSON object, got {type(joint).__name__}")
        name, jtype, parent = joint.get("Name"), joint.get("Type"), joint.get("Parent")
        if not isinstance(name, str) or not isinstance(jtype, str):
            raise DeepMimicError(f"{where}: Name and Type must be strings, got {_quote(name)}, {_quote(jtype)}")
        if isinstance(parent, bool) or not isinstance(parent, int) or not -1 <= parent < k:
            raise DeepMimicError(f"{where} ({_quote(name)}): Parent {_quote(parent)} must be -1 or an earlier "
                                 "joint's index")
        for axis in "XYZ":
            if _number(joint.get(f"AttachTheta{axis}", 0.0), f"{where}: AttachTheta{axis}", 10.0) != 0.0:
                raise DeepMimicError(f"{where} ({_quote(name)}): rotated joint frames (AttachTheta) are not "
                                     "supported; the humanoid3d character has none")
        offsets.append([_number(joint.get(f"Attach{a}"), f"{where}: Attach{a}", MAX_REST_COORD) for a in "XYZ"])
        low, high = BONE_LENGTH_RANGE
        if parent >= 0 and not low <= np.linalg.norm(offsets[-1]) <= high:
            raise DeepMimicError(f"{where} ({_quote(name)}): attach point {offsets[-1]} is "
                                 f"{np.linalg.norm(offsets[-1]):.4g} m from its parent, outside {low:g}-{high:g} m")
        count = len([a for a in range(3) if f"LimLow{a}" in joint])
        lim = np.array([[_number(joint.get(f"Lim{s}{a}"), f"{where}: Lim{s}{a}", 100.0) for s in ("Low", "High")]
                        for a in range(count)]).reshape(-1, 2)
        limits.append(lim if (lim[:, 0] <= lim[:, 1]).all() else np.zeros((0, 2)))  # low > high: no limits
        names.append(name)
        parents.append(parent)
        types.append(jtype)
    expected = {n: (p, t) for n, p, t, _, _ in HUMANOID3D}
    for k, name in enumerate(names):
        if name not in expected or names.count(name) > 1:
            raise DeepMimicError(f"{path}: joint {k} {_quote(name)} is {'repeated' if name in expected else 'unknown'}"
                                 f"; the humanoid3d joints are {', '.join(expected)}")
        parent = names[parents[k]] if parents[k] >= 0 else None
        want_parent = HUMANOID3D[expected[name][0]][0] if expected[name][0] >= 0 else None
        if parent != want_parent or types[k] != expected[name][1]:
            raise DeepMimicError(f"{path}: joint {_quote(name)} has parent {_quote(parent)} and type "
                                 f"{_quote(types[k])}; the humanoid3d layout has {_quote(want_parent)} and "
                                 f"{_quote(expected[name][1])}")
    sole = HUMANOID3D_SOLE_DEPTH
    bodies = data.get("BodyDefs")
    ankle = next((b for b in bodies if isinstance(b, dict) and b.get("Name") == "left_ankle"), None) \
        if isinstance(bodies, list) else None
    if ankle is not None and ankle.get("Shape") == "box":
        where = f"{path}: body left_ankle"
        sole = -(_number(ankle.get("AttachY"), f"{where}: AttachY", MAX_REST_COORD)
                 - 0.5 * _number(ankle.get("Param1"), f"{where}: Param1", MAX_REST_COORD))
        if not 0.0 < sole < 0.3:
            raise DeepMimicError(f"{where}: its box puts the sole {sole:.4g} m below the ankle joint; a foot has "
                                 "it 0-0.3 m below")
    return DeepMimicCharacter(tuple(names), tuple(parents), tuple(types), np.array(offsets), tuple(limits), sole,
                              str(path))


# ------------------------------------------------------------------ frames ---

@dataclasses.dataclass
class DeepMimicClip:
    """The frames of a DeepMimic motion, parsed.

    Attributes:
        times: (T,) [s] frame times from 0 (the running sum of the frames' durations).
        root_position: (T,3) [m] the root in DeepMimic's world (y up).
        local_quaternions: (T,J,4) unit quaternions wxyz, each joint's rotation in its parent's frame (the
            root's: world); a revolute joint's is about z, a fixed joint's the identity.
        loop: the file's ``Loop`` ("wrap", "none" or "").
    """

    times: np.ndarray
    root_position: np.ndarray
    local_quaternions: np.ndarray
    loop: str = ""

    def forward_kinematics(self, character: DeepMimicCharacter) -> tuple[np.ndarray, np.ndarray]:
        """World joint positions (T,J,3) [m] and global rotations (T,J,3,3), DeepMimic's world (y up)."""
        trans = np.broadcast_to(character.offsets, (len(self.times), len(character.names), 3)).copy()
        trans[:, 0] = self.root_position
        rots, pos = tree_fk(quaternion_to_matrix_np(self.local_quaternions), trans, character.parents)
        return pos, rots


def is_deepmimic_file(path_or_bytes) -> bool:
    """Whether a file (path) or its first bytes look like a DeepMimic motion: a JSON object with a
    ``"Frames"`` key in its first ``SNIFF_BYTES`` bytes. Cheap; :func:`load_deepmimic` checks the rest."""
    if isinstance(path_or_bytes, (bytes, bytearray)):
        head = bytes(path_or_bytes[:SNIFF_BYTES])
    else:
        try:
            with open(path_or_bytes, "rb") as f:
                head = f.read(SNIFF_BYTES)
        except OSError:
            return False
    head = head.removeprefix(b"\xef\xbb\xbf").lstrip()
    return head.startswith(b"{") and _FRAMES_KEY.search(head) is not None


def _hinge(angles: np.ndarray) -> np.ndarray:
    """(...,) angles [rad] -> (...,4) quaternions wxyz about the z axis (DeepMimic's revolute joints)."""
    zero = np.zeros_like(angles)
    return np.stack([np.cos(angles / 2), zero, zero, np.sin(angles / 2)], -1)


def read_deepmimic_frames(path: str | os.PathLike, character: DeepMimicCharacter | None = None) -> DeepMimicClip:
    """Parse a DeepMimic motion file's frames for ``character`` (default humanoid3d).

    Raises :class:`DeepMimicError` naming the file: not JSON, no ``Frames``, rows of the wrong width
    (``character.frame_width``), values that are not finite numbers in range, quaternions of a length
    outside ``QUATERNION_NORM_RANGE`` (the others are normalised), frame durations outside the frame
    rates of ``skeleton.FPS_RANGE``, or over ``MAX_FRAMES`` frames.
    """
    path = Path(path)
    character = character or humanoid3d()
    data = _read_json(path, "motion")
    if not isinstance(data, dict) or "Frames" not in data:
        hint = " (a character file, not a motion)" if isinstance(data, dict) and "Skeleton" in data else ""
        raise DeepMimicError(f"{path}: not a DeepMimic motion: needs a JSON object with \"Frames\"{hint}")
    frames, loop = data["Frames"], data.get("Loop", "")
    if not isinstance(frames, list) or not frames:
        raise DeepMimicError(f"{path}: \"Frames\" must be a non-empty list of frames, got {_quote(frames)}")
    if len(frames) > MAX_FRAMES:
        raise DeepMimicError(f"{path}: {len(frames)} frames, over the {MAX_FRAMES} cap")
    width = character.frame_width
    if {type(row) for row in frames} != {list} or {len(row) for row in frames} != {width}:
        k = next(k for k, row in enumerate(frames) if type(row) is not list or len(row) != width)
        got = f"{len(frames[k])} values" if type(frames[k]) is list else _quote(frames[k])
        raise DeepMimicError(f"{path}: frame {k} has {got}; {character.source} needs {width} (dt, root position "
                             "3, root quaternion 4, then 4 per spherical and 1 per revolute joint)")
    if not {type(v) for row in frames for v in row} <= {int, float}:  # no bools, strings, lists or nulls
        k, bad = next((k, v) for k, row in enumerate(frames) for v in row if type(v) not in (int, float))
        raise DeepMimicError(f"{path}: frame {k}: values must be numbers, got {_quote(bad)}")
    try:
        values = np.array(frames, dtype=np.float64)
    except OverflowError:  # an integer of hundreds of digits
        raise DeepMimicError(f"{path}: a frame value is beyond the range of a float") from None
    bad = ~np.isfinite(values)
    if bad.any():
        raise DeepMimicError(f"{path}: frame {int(np.argwhere(bad)[0][0])}: NaN or inf value")
    if np.abs(values[:, 1:4]).max() > MAX_POSITION:
        raise DeepMimicError(f"{path}: frame {int(np.argwhere(np.abs(values[:, 1:4]) > MAX_POSITION)[0][0])}: root "
                             f"position beyond {MAX_POSITION:g} m; a unit or parse error")
    times = _frame_times(path, values[:, 0])
    rots = np.empty((len(values), len(character.names), 4))
    col = 8
    rots[:, 0] = _quaternions(path, values[:, 4:8], "root")
    for j, (name, jtype) in enumerate(zip(character.names, character.types)):
        if j == 0:
            continue
        if jtype == "spherical":
            rots[:, j] = _quaternions(path, values[:, col:col + 4], name)
        elif jtype == "revolute":
            angle = values[:, col]
            if np.abs(angle).max() > MAX_ROTVEC_NORM:
                raise DeepMimicError(f"{path}: {name} angle beyond {MAX_ROTVEC_NORM:g} rad; a parse error")
            rots[:, j] = _hinge(angle)
        else:
            rots[:, j] = (1.0, 0.0, 0.0, 0.0)
        col += JOINT_DOFS[jtype]
    return DeepMimicClip(times, values[:, 1:4].copy(), rots, loop if isinstance(loop, str) else "")


def _quaternions(path: Path, quat: np.ndarray, name: str) -> np.ndarray:
    """(T,4) wxyz -> unit (T,4), normalised as DeepMimic does (real clips have lengths 0.58-1.12); lengths
    outside ``QUATERNION_NORM_RANGE`` (a zero quaternion, a parse error) are refused."""
    with np.errstate(over="ignore", invalid="ignore"):  # a 1e300 component: an inf norm, refused below
        norm = np.linalg.norm(quat, axis=-1)
    low, high = QUATERNION_NORM_RANGE
    bad = ~((norm >= low) & (norm <= high))
    if bad.any():
        t = int(np.argmax(bad))
        raise DeepMimicError(f"{path}: frame {t}: {name} quaternion {np.round(quat[t], 4).tolist()} has length "
                             f"{norm[t]:.4g}, outside {low:g}-{high:g}; DeepMimic rotations are quaternions (w, x, "
                             "y, z), normalised")
    return quat / norm[:, None]


def _frame_times(path: Path, dt: np.ndarray) -> np.ndarray:
    """(T,) frame times [s] from the frames' durations (the last frame's unused), checked."""
    low, high = FPS_RANGE
    steps = dt[:-1]
    bad = ~((steps >= 1.0 / high) & (steps <= 1.0 / low))
    if bad.any():
        k = int(np.argmax(bad))
        raise DeepMimicError(f"{path}: frame {k}: duration {steps[k]:g} s is outside [{1.0 / high:g}, {1.0 / low:g}] s "
                             f"(frame rates {low:g}-{high:g} Hz)")
    return np.concatenate([[0.0], np.cumsum(steps)])


def clip_rate(times: np.ndarray) -> tuple[float, bool]:
    """The frame rate [Hz] of (T,) frame ``times`` [s] and whether they are uniform.

    The rate is one over the median frame duration, rounded to a whole number of Hz within 0.1 % (files
    store 1/60 s as 0.016666); the times are uniform when every duration is within
    ``UNIFORM_DT_TOLERANCE`` of the median. One frame: ``DEFAULT_FPS``.
    """
    if len(times) < 2:
        return DEFAULT_FPS, True
    steps = np.diff(times)
    median = float(np.median(steps))
    fps = 1.0 / median
    if abs(fps - round(fps)) <= 1e-3 * fps:
        fps = float(round(fps))
    return fps, bool(np.all(np.abs(steps - median) <= UNIFORM_DT_TOLERANCE * median))


# ---------------------------------------------------------------- skeleton ---

def deepmimic_rest_joints(character: DeepMimicCharacter | None = None) -> np.ndarray:
    """(22,3) [m] SMPL rest joints (body frame, T-pose) with ``character``'s bones (module docstring)."""
    from ..geometry.skeleton import sole_clearance

    ch = character or humanoid3d()
    zero = ch.zero_pose() @ _B  # (J,3) body frame: rows are B^T p
    neutral = NEUTRAL_REST_JOINTS
    rest = np.zeros((NUM_JOINTS, 3))
    rest[0] = neutral[0]
    for smpl, dm in POSITION_MAP.items():
        rest[joint_index(smpl)] = neutral[0] + zero[ch.index(dm)]
    for side in ("left", "right"):  # arms into the T-pose about the shoulder
        s = joint_index(f"{side}_shoulder")
        for part in ("elbow", "wrist"):
            j = joint_index(f"{side}_{part}")
            rest[j] = rest[s] + (rest[j] - rest[s]) @ _ARM_DOWN[side]  # T^T v as a row
    # Spine1-3 on the root->chest line, SMPL's spacing scaled to the trunk, centred on the chest joint.
    chest = zero[ch.index("chest")]
    trunk = np.linalg.norm(zero[ch.index("neck")]) / np.linalg.norm(neutral[12] - neutral[0])
    heights = neutral[list(_SPINE), 1] - neutral[0, 1]
    heights = np.linalg.norm(chest) + (heights - heights.mean()) * trunk
    rest[list(_SPINE)] = neutral[0] + heights[:, None] * chest / np.linalg.norm(chest)
    for j, anchor in ((13, 16), (14, 17), (15, 12)):  # collars from the shoulders, head from the neck
        rest[j] = rest[anchor] + (neutral[j] - neutral[anchor]) * trunk
    leg = np.mean([np.linalg.norm(zero[ch.index(f"{s}_ankle")] - zero[ch.index(f"{s}_hip")])
                   for s in ("left", "right")])
    leg /= np.mean([np.linalg.norm(neutral[h] - neutral[k]) + np.linalg.norm(neutral[k] - neutral[a])
                    for h, k, a in ((1, 4, 7), (2, 5, 8))])
    for toe, ankle in ((10, 7), (11, 8)):
        rest[toe] = rest[ankle] + (neutral[toe] - neutral[ankle]) * leg
    for _ in range(4):  # toe joints at sole_clearance above the character's sole (it depends on their height)
        rest[[10, 11], 1] = rest[[7, 8], 1] - ch.sole_depth + sole_clearance(rest)
    return rest


def _joint_frames() -> dict[str, np.ndarray]:
    """``C`` per humanoid3d joint (3,3): SMPL body frame -> the joint's frame (module docstring)."""
    frames = {name: _B for name, *_ in HUMANOID3D}
    for side in ("left", "right"):
        for part in ("shoulder", "elbow", "wrist"):
            frames[f"{side}_{part}"] = _B @ _ARM_DOWN[side]
    return frames


_C = _joint_frames()


# ----------------------------------------------------------------- import ---

def _smpl_locals(quats: np.ndarray, parents: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """(T,K,4) DeepMimic local rotations (wxyz) -> (T,K,3) SMPL local rotation vectors ``P^T q F`` for
    (K,3,3) parent frames ``P`` and joint frames ``F``: ``P`` conjugates the quaternion (its axis turned into
    the SMPL frame), then the constant ``P^T F`` follows (the identity but for the root and the shoulders)."""
    turned = np.concatenate([quats[..., :1], np.einsum("tki,kij->tkj", quats[..., 1:], parents)], -1)
    offsets = np.broadcast_to(np.swapaxes(parents, -1, -2) @ frames, (*quats.shape[:2], 3, 3))
    rot = Rotation.from_quat(quat_wxyz_to_xyzw(turned.reshape(-1, 4)))
    return (rot * Rotation.from_matrix(offsets.reshape(-1, 3, 3))).as_rotvec().reshape(*quats.shape[:2], 3)


def clip_to_motion(clip: DeepMimicClip, character: DeepMimicCharacter | None = None, source: str = "") -> Motion:
    """A parsed clip as an SMPL-22 :class:`Motion` (module docstring), at the clip's rate; frames of varying
    duration are resampled to the rate of their median duration (C2 splines)."""
    ch = character or humanoid3d()
    # (SMPL joint, DeepMimic joint, the frame of the joint the rotation is relative to): A q B for the root.
    pairs = [(0, "root", BODY_TO_WORLD.T)]
    pairs += [(joint_index(n), n, _C[ch.names[ch.parents[ch.index(n)]]]) for n in _DIRECT[1:]]
    pairs += [(-1, "chest", _C["root"]), (-2, "neck", _C["chest"])]  # split below
    rotvecs = _smpl_locals(clip.local_quaternions[:, [ch.index(dm) for _, dm, _ in pairs]],
                           np.stack([p for *_, p in pairs]), np.stack([_C[dm] for _, dm, _ in pairs]))
    poses = np.zeros((len(clip.times), NUM_JOINTS, 3))  # collars, wrists and toes stay the identity
    poses[:, [j for j, *_ in pairs[:-2]]] = rotvecs[:, :-2]
    # Rotation vectors (angles <= pi) scaled: the even split of the chest (neck) over spine1-3 (neck, head).
    poses[:, list(_SPINE)] = rotvecs[:, -2:-1] / len(_SPINE)
    poses[:, list(_NECK)] = rotvecs[:, -1:] / len(_NECK)
    rest = deepmimic_rest_joints(ch)
    trans = clip.root_position @ BODY_TO_WORLD.T - rest[0]
    fps, uniform = clip_rate(clip.times)
    if not uniform:
        count = int(np.floor(clip.times[-1] * fps + 1e-6)) + 1
        if count > min(MAX_FRAMES, MAX_RESAMPLE_RATIO * len(clip.times)):
            raise DeepMimicError(f"{source or 'DeepMimic clip'}: {len(clip.times)} frames of varying duration "
                                 f"resample to {count} at {fps:g} fps; at most {MAX_RESAMPLE_RATIO:g}x the frames "
                                 f"and {MAX_FRAMES}")
        times = np.arange(count) / fps
        trans = interpolate_positions(clip.times, trans, times)
        poses = np.stack([interpolate_rotations(clip.times, Rotation.from_rotvec(poses[:, j]), times).as_rotvec()
                          for j in range(NUM_JOINTS)], 1)
    return Motion(poses, trans, rest, fps, source)


def load_deepmimic(path: str | os.PathLike, character: str | os.PathLike | DeepMimicCharacter | None = None
                   ) -> Motion:
    """Read a DeepMimic motion file as an SMPL-22 :class:`Motion` at the clip's own rate.

    Args:
        path: the motion (``.txt`` or ``.json``).
        character: its character file (``humanoid3d.txt``) or a parsed one; None: humanoid3d.

    The height is the file's (DeepMimic's ground y = 0 is the world's z = 0); ``data import`` then applies
    the floor rule. The local rotations go through ``repair.repair_impossible_rotations``, as every imported
    rig's (an ankle's turn beyond its range goes to the knee's twist, which a revolute knee lacks). Raises
    :class:`DeepMimicError` naming the file and the problem, also for a motion that is not a plausible body
    (:meth:`Motion.check_plausible`).
    """
    if character is not None and not isinstance(character, DeepMimicCharacter):
        character = load_deepmimic_character(character)
    clip = read_deepmimic_frames(path, character)
    try:
        motion = clip_to_motion(clip, character, str(path))
        local, _ = repair_impossible_rotations(motion.local_rotmats(), motion.rest_joints, motion.fps)
        return dataclasses.replace(motion, poses=matrix_to_axis_angle_np(local)).check_plausible(str(path))
    except DeepMimicError:
        raise
    except MotionFileError as exc:
        raise DeepMimicError(str(exc)) from None


# ----------------------------------------------------------------- export ---

def motion_to_clip(motion: Motion, character: DeepMimicCharacter | None = None) -> DeepMimicClip:
    """An SMPL-22 motion as DeepMimic frames of ``character`` (the inverse mapping, module docstring)."""
    from .floor import floor_height  # deferred: floor imports calibration

    ch = character or humanoid3d()
    pos, world = motion.forward_kinematics()
    a_t = BODY_TO_WORLD.T
    t, nj = motion.num_frames, len(ch.names)
    rest, dm_rest = motion.rest_joints, deepmimic_rest_joints(ch)
    if not _leg_length(rest) > 0.01:
        raise DeepMimicError(f"{motion.source or 'motion'}: its rest hips are not above its ankles; no legs to "
                             "scale the root by")
    glob = np.broadcast_to(np.eye(3), (t, nj, 3, 3)).copy()  # DeepMimic global rotations: A^T Q S C^T
    for smpl, dm in (("pelvis", "root"), ("spine3", "chest"), ("head", "neck"), *((n, n) for n in _DIRECT[1:])):
        j = joint_index(smpl)
        glob[:, ch.index(dm)] = a_t @ world[:, j] @ _rest_alignment(rest, dm_rest, j) @ _C[dm].T
    leg_ratio = _leg_length(dm_rest) / _leg_length(rest)
    for upper, middle, lower, sign in _LIMBS:  # hinge: keep the bone angle (its side), re-aim the upper bone
        u, m, w = (ch.index(n) for n in (upper, middle, lower))
        down = ch.offsets[m] / np.linalg.norm(ch.offsets[m])
        d1, d2 = glob[:, u] @ down, glob[:, m] @ (ch.offsets[w] / np.linalg.norm(ch.offsets[w]))
        # A bent limb: turn the upper bone about itself so that its hinge axis (z) is the bend's normal (the
        # nearer sign), which takes a twist the motion has below the hinge (SMPL's elbow x) into the upper bone.
        normal = np.cross(d1, d2)
        bent = np.linalg.norm(normal, axis=-1) > 1e-3
        if bent.any():
            z, n = glob[bent, u, :, 2], normal[bent] / np.linalg.norm(normal[bent], axis=-1, keepdims=True)
            n *= np.where(np.einsum("ti,ti->t", n, z) < 0, -1.0, 1.0)[:, None]
            turn = np.arctan2(np.einsum("ti,ti->t", np.cross(z, n), d1[bent]), np.einsum("ti,ti->t", z, n))
            glob[bent, u] = axis_angle_to_matrix_np(turn[:, None] * d1[bent]) @ glob[bent, u]
        side = np.einsum("ti,ti->t", normal, glob[:, u, :, 2])  # towards +z, the hinge axis
        bend = np.arccos(np.clip(np.einsum("ti,ti->t", d1, d2), -1.0, 1.0))
        angle = np.where(side == 0, sign, np.sign(side)) * bend
        hinge = quaternion_to_matrix_np(_hinge(angle))
        target = np.linalg.norm(ch.offsets[m]) * d1 + np.linalg.norm(ch.offsets[w]) * d2
        now = np.linalg.norm(ch.offsets[m]) * d1 + (glob[:, u] @ hinge @ ch.offsets[w][:, None])[..., 0]
        glob[:, u] = _minimal_rotation(now, target) @ glob[:, u]
        glob[:, m] = glob[:, u] @ hinge
    hips = 0.5 * (pos[:, 1] + pos[:, 2]) * leg_ratio
    root = hips @ a_t.T
    local = glob.copy()
    for j in range(1, nj):
        parent = np.swapaxes(glob[:, ch.parents[j]], -1, -2)
        local[:, j] = np.eye(3) if ch.types[j] == "fixed" else parent @ glob[:, j]
    clip = DeepMimicClip(np.arange(t) / motion.fps, root, matrix_to_quaternion_np(local), "none")
    # Keep the motion's floor: shift the root by the difference of the floor rule's heights.
    clip.root_position[:, 1] += floor_height(motion) - floor_height(clip_to_motion(clip, ch))
    return clip


_BONE_CHILD = {1: 4, 2: 5, 4: 7, 5: 8, 7: 10, 8: 11, 9: 12, 16: 18, 17: 19, 18: 20, 19: 21}  # the bone each aims


def _rest_alignment(rest: np.ndarray, dm_rest: np.ndarray, j: int) -> np.ndarray:
    """(3,3) ``S``: the smallest rotation (body frame) taking joint j's bone in ``dm_rest`` onto the one in
    ``rest``, so the exported bone keeps the motion's world direction whatever its rest pose (identity for
    the pelvis, the head and a motion on the character's own rest joints)."""
    if j not in _BONE_CHILD:
        return np.eye(3)
    c = _BONE_CHILD[j]
    return _minimal_rotation((dm_rest[c] - dm_rest[j])[None], (rest[c] - rest[j])[None])[0]


def _leg_length(rest: np.ndarray) -> float:
    """[m] mean hip-midpoint-to-ankle height of (22,3) rest joints (the root's height above the ankles)."""
    return float(0.5 * (rest[1, 1] + rest[2, 1]) - 0.5 * (rest[7, 1] + rest[8, 1]))


def _minimal_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(T,3,3) the smallest rotations taking directions (T,3) ``a`` onto ``b`` (identity where parallel)."""
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    axis = np.cross(a, b)
    sin = np.linalg.norm(axis, axis=-1, keepdims=True)
    angle = np.arctan2(sin, np.einsum("ti,ti->t", a, b)[:, None])
    return axis_angle_to_matrix_np(np.where(sin > 1e-12, axis / np.maximum(sin, 1e-12) * angle, 0.0))


def clip_frames(clip: DeepMimicClip, character: DeepMimicCharacter | None = None) -> np.ndarray:
    """(T, frame_width) the rows of a DeepMimic ``Frames`` list: dt, root position, quaternions (wxyz),
    revolute angles [rad] (about z; the off-axis part of a rotation is dropped)."""
    ch = character or humanoid3d()
    t = len(clip.times)
    dt = np.append(np.diff(clip.times), 0.0)
    quat = clip.local_quaternions * np.where(clip.local_quaternions[..., :1] < 0, -1.0, 1.0)  # w >= 0
    columns = [dt[:, None], clip.root_position, quat[:, 0]]
    for j, jtype in enumerate(ch.types[1:], 1):
        if jtype == "spherical":
            columns.append(quat[:, j])
        elif jtype == "revolute":
            columns.append(2.0 * np.arctan2(quat[:, j, 3], quat[:, j, 0])[:, None])
    return np.concatenate(columns, 1).reshape(t, ch.frame_width)


def save_deepmimic(motion: Motion, path: str | os.PathLike, character: DeepMimicCharacter | None = None) -> Path:
    """Write ``motion`` as a DeepMimic motion file for ``character`` (default humanoid3d), atomically.

    One frame per line, ``Loop`` "none", every frame's duration ``1 / motion.fps`` (the last 0, as
    DeepMimic writes it). Returns the path.
    """
    path = Path(path)
    if path.suffix.lower() not in (".txt", ".json"):
        raise DeepMimicError(f"{path}: DeepMimic motion files end in .txt or .json")
    ch = character or humanoid3d()
    rows = clip_frames(motion_to_clip(motion, ch), ch)
    rows[:-1, 0] = 1.0 / motion.fps
    lines = ",\n".join("[" + ", ".join(f"{v:.9g}" for v in row) + "]" for row in rows)
    write_text(path, '{\n"Loop": "none",\n"Frames":\n[\n' + lines + "\n]\n}\n")
    return path
