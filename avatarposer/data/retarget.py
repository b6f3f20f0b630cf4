"""Retarget BVH mocap onto the SMPL-22 skeleton, and export SMPL-22 motions as BVH.

Method (per clip):

1. Source world -> AMASS world by a constant ``A``: identity for z-up files,
   ``x->x, y->z, z->-y`` for y-up files. Up axis and unit are detected from the median over
   the animated frames of the head minus the mean of the ankles, unless given (the zero pose
   is never used: Character Creator / iClone rigs do not stand in it).
2. Every mapped SMPL joint gets the global rotation ``Q_j(t) = A G_src_j(t) C_j`` (so the
   rotation between any two frames of a joint is the source's). The constant ``C_j`` is found
   per joint, in this order of priority:

   a. **map**: the joint map's stored calibration (``"tpose"``: the source T-pose with global
      rotations ``G^T``; ``C_j = (A G^T_j)^T R_root``, ``R_root`` the body frame of that T-pose:
      up = world z, left = right hip -> left hip made horizontal). In the T-pose every local
      rotation is then the identity.
   b. **geometry**: the joint's bone vectors are constant in its own local frame: for each
      mapped SMPL child (nearest mapped descendant) ``c``, the median over frames of
      ``G_src_j^T (p_c - p_j)``. Landmark joints found by name below the joint add more:
      hands: wrist -> mean(index, little finger base) and index -> little finger base; head:
      right eye -> left eye and a head top (joint or End Site); feet: big toe -> little toe;
      toes: mean of the big and little toe and their line; a leaf without landmarks uses its
      End Site or only child. Their SMPL rest directions (body frame x left, y up, z forward;
      every global rotation is the identity at rest) are the neutral rest joint directions and
      ``_LEAF_DIRECTIONS``/``_PALM_LINE``/``_EYE_LINE``/``_TOE_LINES`` (arms along +-x, palms
      down, thumbs forward, for both hands). With two non-parallel directions ``C_j^T`` is
      their ``align_vectors`` fit (the hand's, head's and feet's first direction exactly).
   c. **twist** (one bone direction: limbs, spine segments, neck, collars; twist bones are
      colinear and add nothing): ``C_j = S_j T_b(phi)``, ``S_j`` the minimal rotation taking the
      bone onto its rest direction ``b``, and ``phi`` such that the circular mean over the clip
      of the local twist about ``b`` (swing-twist decomposition of ``Q_parent^T Q_j``; with
      ``Q' = Q T_b(phi)`` the twist is exactly additive) is zero. Joints are resolved
      top-down, parents first.
   d. **mean** (no geometry: zero-length End Sites): ``C_j`` makes the chordal mean over the
      clip of the joint's local rotation the identity.

   e. **clip rules** (not for joints a map calibrates, whose stored T-pose already holds them; see
      :func:`calibrate_map`): the pelvis and chest take the hip (collar) line exactly and the world's
      up averaged over the upright frames; the neck's and collars' rest bone is the clip's median
      bone in the parent's frame; each ankle's up is the world's up averaged over its planted frames
      (``floor.planted_mask``), so planted soles lie flat, and a foot without a toe joint gets SMPL's
      toe at its End Site; thighs and upper arms turn about their bones, shins and forearms take the
      knee's (elbow's) flexion axis read from the clip (:func:`_hinge_axis`) onto SMPL's.

   Rules b-e depend on the skeleton's geometry and the motion only, never on the zero pose or
   frame 0, so the result is the same whatever the source's per-joint local frames, unit, up
   axis or channel orders. SMPL joints with no source joint get the parent's global rotation.
   Then, per frame (every rig but an SMPL BVH): knees and elbows turn about their flexion axis
   plus the least swing onto the source's bone (:func:`_bend_hinges`); the spine's total rotation,
   pelvis -> highest mapped spine joint, is split evenly over spine1-3 with the rest spine fitted
   to the source's (:func:`_spread_chain`); the head's twist about the neck is shared by the neck
   and head (:func:`_share_neck_twist`).
3. Rest joints: ``J_c = J_a + C_a^T v_c`` down the tree (``a`` the nearest mapped ancestor,
   ``v_c`` the bone vector above, in the T-pose for map-calibrated joints), hung from the
   neutral rest pelvis; SMPL joints with no source joint lie on the segment between their
   mapped neighbours (or at the scaled neutral offset for a leaf). Joint positions from FK
   then match the source's exactly where the map follows the source's tree, except above a spine
   whose bend the even split redistributes (within a few cm: the rest spine is a least-squares fit).
4. ``trans = A P_src(pelvis)(t) - J_0``, whatever the rig's origin (a root at the hip or a
   ``joint_Root`` above it); the motion is put on the floor (``avatarposer.data.floor``, unless
   ``keep_height``) and resampled to ``fps`` (C2 splines).

Joint maps are ``{smpl_joint_name: source_joint_name}``; built-in ones live in
``avatarposer/data/maps/*.json`` and are chosen from the file's joint names (namespace
prefixes such as ``mixamorig:`` are ignored). A map's ``"tpose"`` is either
``{source joint: T-pose local rotation vector [deg]}`` (see :func:`calibrate_tpose`)
or ``"smpl_rest"``: the file is an SMPL-22 BVH as written by :func:`export_bvh`,
whose world is the SMPL body frame and whose zero pose is the rest pose.
"""
from __future__ import annotations

import dataclasses
import json
import os
import re
import warnings
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..geometry.fk import tree_fk
from ..geometry.skeleton import (BODY_TO_WORLD, InputError, FOOT_JOINTS, FPS_RANGE, HEAD, HINGE_FLEXION_AXES,
                                 JOINT_NAMES, NEUTRAL_REST_JOINTS, NUM_JOINTS, PARENTS)
from .bvh import BvhError, BvhFile, parse_bvh, write_bvh
from .floor import place_on_floor, planted_mask
from .motion import DEFAULT_FPS, Motion
from .repair import MIN_BONE_M as _MIN_BONE_M, repair_impossible_rotations, twist_angle

MAPS_DIR = Path(__file__).resolve().parent / "maps"
BUILTIN_MAPS: tuple[str, ...] = ("bandai_namco", "character_creator", "cmu", "daz", "mixamo", "smpl")

# SMPL joints a map must provide; the others (spine1-3, neck, collars, toes) are optional.
REQUIRED_JOINTS: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle", "head",
    "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
)
UNIT_SCALES = {"m": 1.0, "cm": 0.01, "mm": 0.001, "inch": 0.0254}  # file unit -> metres
# Head-to-ankle height [m] accepted when detecting the unit (children to tall adults).
HEAD_ANKLE_HEIGHT_RANGE = (0.6, 2.4)
# Directions in the SMPL rest (body frame: x left, y up, z forward; every global rotation is the
# identity) of rig landmarks that are not SMPL joints. They match ``export_bvh``'s End Sites.
_LEAF_DIRECTIONS = {HEAD: (0.0, 1.0, 0.0), 10: (0.0, 0.0, 1.0), 11: (0.0, 0.0, 1.0),  # head top, toes forward
                    20: (1.0, 0.0, 0.0), 21: (-1.0, 0.0, 0.0)}  # wrist -> finger bases: along the arm
_PALM_LINE = (0.0, 0.0, -1.0)  # index -> little finger base, both hands (palms down, thumbs forward)
_EYE_LINE = (1.0, 0.0, 0.0)  # right eye -> left eye
_TOE_LINES = {7: (1.0, 0.0, 0.0), 10: (1.0, 0.0, 0.0), 8: (-1.0, 0.0, 0.0), 11: (-1.0, 0.0, 0.0)}  # big -> little toe
# Landmark joints found by name among a mapped joint's descendants (names lower-cased, without
# namespace, '_', '-', '.', ' '): CC_Base_L_Index1, mixamorig:LeftHandPinky1, CC_Base_R_Eye, HeadTop_End...
_LANDMARK_PATTERNS = {kind: re.compile(pattern) for kind, pattern in (
    ("index", r"index1$"), ("pinky", r"(pinky|little)1$"), ("left_eye", r"(^|[^a-z]|base)(l|left)eye$"),
    ("right_eye", r"(^|[^a-z]|base)(r|right)eye$"), ("head_top", r"headtop|headend$"),
    ("big_toe", r"bigtoe1$"), ("pinky_toe", r"(pinky|little)toe1$"))}
_PRIMARY_FIRST = (0, 7, 8, 10, 11, HEAD, 20, 21)  # their first direction is matched exactly, the others fitted
_PARALLEL_SIN = np.sin(np.radians(10.0))  # directions closer than this fix one axis only
_LEFT_HIP, _RIGHT_HIP, _LEFT_ANKLE, _RIGHT_ANKLE = 1, 2, 7, 8
Y_UP_TO_Z_UP = BODY_TO_WORLD  # x->x, y->z, z->-y
_TRUNK = (3, 6, 9, 12, HEAD)  # spine1-3, neck, head
_SPINE = (3, 6, 9)  # spine1-3
_SPREAD_FIT_FRAMES = 3000  # frames a chain's rest bones are fitted on (evenly spaced)
_TRUNK_BONES = (12, 13, 14)  # neck, collars: their rest bone is the clip's median bone in the parent's frame
_HINGE_CHAINS = {4: (1, 7), 5: (2, 8), 18: (16, 20), 19: (17, 21)}  # knee / elbow: (joint above, joint below)
_HINGE_OF = {1: 4, 2: 5, 16: 18, 17: 19, 4: 4, 5: 5, 18: 18, 19: 19}  # joint -> the hinge that sets its twist
_MIN_HINGE_SIN = 0.05  # mean |sin flexion| below which a knee or elbow's axis is not read from the clip
_HINGE_ARC_VAR = 1e-4  # covariance of the bone's unit directions above which their arc gives the hinge axis
_HINGE_AGREE_DEG = 15.0  # [deg] the arc's axis is taken only this close to the summed cross products' one
_MIN_PLANTED_FRAMES = 10  # planted frames needed to level a foot from the clip
_UPRIGHT_DEG = 10.0  # [deg] trunk and legs this close to vertical: the body stands upright (_upright_frames)
_MIN_UPRIGHT_FRAMES = 10  # upright frames needed to level the pelvis and chest from the clip
_CHILDREN = tuple(tuple(c for c, p in enumerate(PARENTS) if p == j) for j in range(NUM_JOINTS))


class RetargetError(InputError):
    """A BVH that cannot be retargeted (unknown rig, bad joint map, undetectable unit...)."""


MAX_JOINT_MAP_BYTES = 1 << 20  # [bytes] of a joint map file; the built-in maps have 2-10 kB
MAX_TPOSE_DEGREES = 3600.0  # [deg] |T-pose rotation vector| of a map; calibrate_tpose writes at most 180


@dataclasses.dataclass(frozen=True)
class _Rig:
    """A joint map resolved against one file: source joint index per SMPL joint (-1: none)."""

    name: str
    source: np.ndarray  # (22,) int
    tpose: object  # None, "smpl_rest", or {source joint name: (3,) rotation vector [deg]}


# ----------------------------------------------------------------- joint maps ---
def load_joint_map(name_or_path: str | os.PathLike) -> dict:
    """A built-in joint map by name (see ``BUILTIN_MAPS``) or a JSON file.

    Returns a dict with ``"joints"`` ({smpl_joint_name: source_joint_name}) and, where
    present, ``"tpose"``. A JSON file may also be a bare ``{smpl: source}`` object.
    """
    if str(name_or_path) in BUILTIN_MAPS:
        path = MAPS_DIR / f"{name_or_path}.json"
    else:
        path = Path(name_or_path)
        if not path.is_file():
            raise RetargetError(f"{path}: no such joint map file (built-in maps: {', '.join(BUILTIN_MAPS)})")
    try:
        size = path.stat().st_size
        if size > MAX_JOINT_MAP_BYTES:
            raise RetargetError(f"{path}: {size} bytes; a joint map has at most {MAX_JOINT_MAP_BYTES}")
        data = json.loads(path.read_bytes().decode("utf-8"))
    except RetargetError:
        raise
    except UnicodeDecodeError as exc:
        raise RetargetError(f"{path}: cannot read joint map JSON: not UTF-8 text (byte {exc.start})") from None
    except json.JSONDecodeError as exc:
        raise RetargetError(f"{path}: cannot read joint map JSON ({exc.msg} at line {exc.lineno} "
                            f"column {exc.colno})") from None
    except RecursionError:
        raise RetargetError(f"{path}: cannot read joint map JSON: nested too deep") from None
    except (OSError, ValueError) as exc:  # unreadable; a number of thousands of digits
        raise RetargetError(f"{path}: cannot read joint map JSON ({_short(exc, 160)})") from None
    return parse_joint_map(data, str(path), path.stem)


def _short(value, limit: int = 60) -> str:
    """``str(value)`` cut to ``limit`` characters, for messages."""
    text = str(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def parse_joint_map(data, where: str = "joint map", name: str = "user") -> dict:
    """A joint map's JSON value checked: ``{smpl_joint_name: source_joint_name}``, or an object with
    ``joints`` (that), optional ``name`` (a string) and ``tpose`` (None, ``"smpl_rest"`` or
    ``{source joint name: [x, y, z] rotation vector [deg]}``, finite, at most ``MAX_TPOSE_DEGREES``).

    Returns ``{"name", "joints", "tpose", ...}`` (other keys kept); raises RetargetError naming ``where``.
    """
    if not isinstance(data, dict):
        raise RetargetError(f"{where}: a joint map must be a JSON object {{smpl_joint_name: source_joint_name}}, "
                            f"got {type(data).__name__}")
    data = dict(data) if "joints" in data else {"joints": data}
    joints, tpose = data["joints"], data.get("tpose")
    if not isinstance(joints, dict):
        raise RetargetError(f"{where}: joints must be an object {{smpl_joint_name: source_joint_name}}, "
                            f"got {type(joints).__name__}")
    bad = next(((k, v) for k, v in joints.items() if not (isinstance(v, str) and 0 < len(v) <= 256)), None)
    if bad is not None:
        raise RetargetError(f"{where}: joint {_short(bad[0])!r} maps to {_short(repr(bad[1]))}; each SMPL joint "
                            "maps to a source joint's name (a string of 1-256 characters)")
    unknown = [_short(k) for k in joints if k not in JOINT_NAMES]
    if unknown:
        raise RetargetError(f"{where}: unknown SMPL joint name(s) {unknown[:5]}; valid: {', '.join(JOINT_NAMES)}")
    if not (tpose is None or tpose == "smpl_rest" or isinstance(tpose, dict)):
        raise RetargetError(f"{where}: tpose must be null, \"smpl_rest\" or {{source joint: [x, y, z] degrees}}, "
                            f"got {_short(repr(tpose))}")
    for joint, rotvec in (tpose.items() if isinstance(tpose, dict) else ()):
        ok = isinstance(rotvec, list) and len(rotvec) == 3 and all(
            type(v) in (int, float) and abs(v) <= MAX_TPOSE_DEGREES for v in rotvec)  # NaN, inf, 10**400 fail
        if not ok or np.linalg.norm(np.asarray(rotvec, dtype=np.float64)) > MAX_TPOSE_DEGREES:
            raise RetargetError(f"{where}: tpose of {_short(joint)!r} must be a rotation vector [x, y, z] in degrees "
                                f"of at most {MAX_TPOSE_DEGREES:g}, got {_short(repr(rotvec))}")
    map_name = data.get("name", name)
    if not isinstance(map_name, str):
        raise RetargetError(f"{where}: name must be a string, got {_short(repr(map_name))}")
    return {**data, "name": map_name, "joints": dict(joints), "tpose": tpose}


def _strip_prefix(name: str) -> str:
    """``mixamorig:Hips`` -> ``Hips`` (namespace prefixes of exported rigs)."""
    return name.rsplit(":", 1)[-1]


def detect_joint_map(names: list[str]) -> tuple[str, dict[str, str]]:
    """Pick the built-in map that fits a file's joint names.

    Args:
        names: the BVH joint names.

    Returns:
        (map name, {smpl_joint_name: joint name as spelled in the file}) for the mapped joints.

    Raises:
        RetargetError listing, per built-in map, the joints it expected and did not find.
    """
    by_key = {}
    for n in names:
        by_key.setdefault(_strip_prefix(n), n)
    best, report = None, []
    for map_name in BUILTIN_MAPS:
        joints = load_joint_map(map_name)["joints"]
        found = {smpl: by_key[src] for smpl, src in joints.items() if src in by_key}
        missing = [joints[s] for s in REQUIRED_JOINTS if s not in found]
        if missing:
            report.append(f"{map_name} needs {', '.join(missing[:2])}{' ...' if len(missing) > 2 else ''}")
        elif best is None or len(found) > len(best[1]):
            best = (map_name, found)
    if best is None:
        raise RetargetError("unknown rig: the joint names match no built-in map (" + "; ".join(report)
                            + f"). File joints: {', '.join(n[:24] for n in names[:12])}{' ...' if len(names) > 12 else ''}. "
                            "Pass joint_map={smpl_joint_name: source_joint_name} or a JSON file.")
    return best


def _resolve_rig(bvh: BvhFile, joint_map) -> _Rig:
    where = bvh.path
    if joint_map is None:
        try:
            name, mapping = detect_joint_map(bvh.names)
        except RetargetError as exc:
            raise RetargetError(f"{where}: {exc}") from None
        tpose = load_joint_map(name)["tpose"]
    else:
        data = {**parse_joint_map({"joints": joint_map}, f"{where}: joint map 'user'"), "tpose": None} \
            if isinstance(joint_map, dict) else load_joint_map(joint_map)
        name, tpose = data["name"], data["tpose"]
        by_key = {}
        for n in bvh.names:
            by_key.setdefault(_strip_prefix(n), n)
        mapping = {smpl: src if src in bvh.names else by_key.get(_strip_prefix(src))
                   for smpl, src in data["joints"].items()}
        absent = [data["joints"][k] for k, v in mapping.items() if v is None]
        if isinstance(joint_map, str) and joint_map in BUILTIN_MAPS:  # optional joints may be absent
            absent = [v for k, v in data["joints"].items() if mapping[k] is None and k in REQUIRED_JOINTS]
            mapping = {k: v for k, v in mapping.items() if v is not None}
        if absent:
            shown = [_short(a, 40) for a in absent[:8]]
            raise RetargetError(f"{where}: joint map {_short(name, 40)!r} names source joint(s) {shown} not in the "
                                f"file; file joints: {_short(', '.join(bvh.names), 300)}")
        missing = [s for s in REQUIRED_JOINTS if s not in mapping]
        if missing:
            raise RetargetError(f"{where}: joint map {name!r} lacks required SMPL joint(s) {missing}")
    source = np.full(NUM_JOINTS, -1)
    for smpl, src in mapping.items():
        source[JOINT_NAMES.index(smpl)] = bvh.names.index(src)
    return _Rig(name, source, tpose)


# ----------------------------------------------------------- frames and units ---
def _up_matrix(up: str) -> np.ndarray:
    return np.eye(3) if up == "z" else Y_UP_TO_Z_UP


def _detect_up_and_scale(bvh: BvhFile, rig: _Rig, up: str | None, unit: str | None, pos: np.ndarray
                         ) -> tuple[str, float]:
    """Up axis ('y'/'z') and file-unit -> metre scale, from the median over the animated frames
    (positions (T,J,3), file units) of the head minus the mean of the ankles. The zero pose is
    never used: many rigs (Character Creator, iClone) do not stand in it."""
    if up not in (None, "auto", "y", "z"):
        raise RetargetError(f"{bvh.path}: up must be 'auto', 'y' or 'z', got {up!r}")
    if unit not in (None, "auto", *UNIT_SCALES):
        raise RetargetError(f"{bvh.path}: unit must be 'auto' or one of {', '.join(UNIT_SCALES)}, got {unit!r}")
    head, ankles = rig.source[HEAD], rig.source[[_LEFT_ANKLE, _RIGHT_ANKLE]]
    vec = np.median(pos[:, head] - pos[:, ankles].mean(1), axis=0)
    if up in (None, "auto"):
        axis = 1 + int(np.argmax(np.abs(vec[1:])))
        if vec[axis] <= 0:
            raise RetargetError(f"{bvh.path}: cannot detect the up axis: the head is below the ankles along "
                                f"{'yz'[axis - 1]}; pass up='y' or up='z'")
        up = "yz"[axis - 1]
    height = vec["xyz".index(up)]
    if unit in (None, "auto"):
        for name, s in UNIT_SCALES.items():
            if HEAD_ANKLE_HEIGHT_RANGE[0] <= height * s <= HEAD_ANKLE_HEIGHT_RANGE[1]:
                return up, s
        raise RetargetError(f"{bvh.path}: cannot detect the unit: head-to-ankle height is {height:.4g} file units, "
                            f"which is no person's height in any of {', '.join(UNIT_SCALES)}; pass unit=")
    return up, UNIT_SCALES[unit]


def _body_frame(left_hip: np.ndarray, right_hip: np.ndarray, where: str) -> np.ndarray:
    """(3,3) SMPL body frame -> AMASS world from world hip positions: y -> world z, x -> body left."""
    left = left_hip - right_hip
    left[2] = 0.0
    norm = np.linalg.norm(left)
    if norm < 1e-6:
        raise RetargetError(f"{where}: the hips coincide in the horizontal plane; cannot find the body's facing")
    left /= norm
    up = np.array([0.0, 0.0, 1.0])
    return np.stack([left, up, np.cross(left, up)], axis=1)


# -------------------------------------------------------------------- T-pose ---
def _swing_targets(rig: _Rig, j: int) -> list[int]:
    """SMPL joints whose direction from ``j`` the T-pose matches to the neutral rest.

    The pelvis is fitted to the hips and the head (upright trunk, level hips); the trunk
    joints keep the reference posture (their SMPL joint placement differs from most rigs:
    matching the neutral neck -> head direction would tilt the head by ~40 deg); the limbs
    and collars are swung onto the neutral direction to their mapped child.
    """
    if j == 0:
        return [1, 2, HEAD]
    if j in _TRUNK:
        return []
    return _mapped_descendants(rig, j)


def _mapped_descendants(rig: _Rig, j: int) -> list[int]:
    """Nearest mapped SMPL joint down each child chain of ``j``."""
    out = []
    for c in _CHILDREN[j]:
        while c >= 0 and rig.source[c] < 0:
            c = _CHILDREN[c][0] if _CHILDREN[c] else -1
        if c >= 0:
            out.append(c)
    return out


def _synthesise_tpose(bvh: BvhFile, rig: _Rig, A: np.ndarray, ref_rot: np.ndarray, ref_pos: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """T-pose global rotations (J_src,3,3) and positions (J_src,3) from one reference pose.

    Top-down over the source tree: ``G^T_j = S_j Δ_p G^ref_j`` with ``Δ_p`` the parent's
    correction and ``S_j`` the minimal rotation (Kabsch fit for several targets) taking the
    corrected direction(s) from ``j`` to its targets (``_swing_targets``) onto the neutral
    SMPL rest direction(s).
    """
    r_root = _body_frame(A @ ref_pos[rig.source[_LEFT_HIP]], A @ ref_pos[rig.source[_RIGHT_HIP]], bvh.path)
    to_source = A.T @ r_root  # SMPL body frame -> source world
    smpl_of = {int(s): j for j, s in enumerate(rig.source) if s >= 0}
    n = bvh.num_joints
    rot, pos, corr = np.empty((n, 3, 3)), np.empty((n, 3)), np.empty((n, 3, 3))
    for s, p in enumerate(bvh.parents):
        delta = corr[p] if p >= 0 else np.eye(3)
        pos[s] = pos[p] + delta @ (ref_pos[s] - ref_pos[p]) if p >= 0 else ref_pos[s]
        swing = np.eye(3)
        if s in smpl_of:
            j = smpl_of[s]
            u, d = [], []
            for c in _swing_targets(rig, j):
                bone = delta @ (ref_pos[rig.source[c]] - ref_pos[s])
                if np.linalg.norm(bone) > 1e-6 * max(1.0, np.abs(ref_pos).max()):
                    u.append(bone / np.linalg.norm(bone))
                    target = to_source @ (NEUTRAL_REST_JOINTS[c] - NEUTRAL_REST_JOINTS[j])
                    d.append(target / np.linalg.norm(target))
            if u:
                swing = Rotation.align_vectors(np.array(d), np.array(u))[0].as_matrix()
        if s in smpl_of and smpl_of[s] in FOOT_JOINTS:
            # Feet keep their reference (standing, flat-footed) orientation in the body frame, so
            # standing retargets to a near-zero ankle rotation whatever the rig's ankle-to-toe slope.
            corr[s] = corr[rig.source[0]]
        else:
            corr[s] = swing @ delta
        rot[s] = corr[s] @ ref_rot[s]
    return rot, pos


def calibrate_tpose(path: str | os.PathLike, joint_map=None, frame: int = 0, up: str | None = None,
                    unit: str | None = None) -> dict[str, list[float]]:
    """T-pose calibration of a rig from a standing frame, for a joint map's ``"tpose"`` entry.

    Returns:
        {source joint name: T-pose LOCAL rotation as a rotation vector [deg]} for every joint.
    """
    bvh = parse_bvh(path)
    rig = _resolve_rig(bvh, joint_map)
    up, scale = _detect_up_and_scale(bvh, rig, up, unit, bvh.global_transforms()[1])
    if not 0 <= frame < bvh.num_frames:
        raise RetargetError(f"{path}: frame {frame} out of range (file has {bvh.num_frames} frames)")
    ref_rot, ref_pos = dataclasses.replace(bvh, motion=bvh.motion[frame:frame + 1]).global_transforms(scale)
    rot, _ = _synthesise_tpose(bvh, rig, _up_matrix(up), ref_rot[0], ref_pos[0])
    local = [rot[j] if p < 0 else rot[p].T @ rot[j] for j, p in enumerate(bvh.parents)]
    rotvecs = Rotation.from_matrix(np.array(local)).as_rotvec(degrees=True)
    return {name: [round(float(v), 4) for v in rv] for name, rv in zip(bvh.names, rotvecs)}


def calibrate_map(path: str | os.PathLike, joint_map, up: str | None = None, unit: str | None = None
                  ) -> dict[str, list[float]]:
    """A map's stored T-pose (``"tpose"``) refined on a clip by the clip rules: trunk bones' median rest,
    planted feet level, knees and elbows bending about their axes (:func:`_calibrate` with ``refine_map``).

    Args:
        path: a clip of the rig (a walk: planted feet, upright frames, bending knees and elbows).
        joint_map: the built-in map name or JSON file with the ``"tpose"`` to refine.

    Returns:
        {source joint name: T-pose LOCAL rotation vector [deg]}, as :func:`calibrate_tpose` gives.
    """
    prep = _prepare(path, joint_map, up, unit)
    stored = _stored_calibration(prep)
    if stored is None or prep.rig.tpose == "smpl_rest":
        raise RetargetError(f"{path}: joint map {prep.rig.name!r} has no stored T-pose to refine")
    calib, _, _, _ = _calibrate(prep, refine_map=True)
    bvh, rig = prep.bvh, prep.rig
    smpl_of = {int(s): j for j, s in enumerate(rig.source) if s >= 0}
    old_rot = stored[0]
    new_rot = np.empty_like(old_rot)
    for s, p in enumerate(bvh.parents):
        if s in smpl_of and s in stored[4]:  # stored_rot = A^T R_root C^T, inverting C = (A G)^T R_root
            new_rot[s] = prep.A.T @ stored[2] @ calib[smpl_of[s]].T
        else:  # unmapped joints keep their T-pose local rotation
            local = old_rot[s] if p < 0 else old_rot[p].T @ old_rot[s]
            new_rot[s] = local if p < 0 else new_rot[p] @ local
    local = [new_rot[s] if p < 0 else new_rot[p].T @ new_rot[s] for s, p in enumerate(bvh.parents)]
    rotvecs = Rotation.from_matrix(np.array(local)).as_rotvec(degrees=True)
    return {name: [round(float(v), 4) for v in rv] for name, rv in zip(bvh.names, rotvecs)}


# --------------------------------------------------------------- calibration ---
def _stored_calibration(prep: "_Prepared"):
    """The map's stored calibration as (T-pose rotations (J,3,3), positions (J,3) [m] in the source
    world, R_root (3,3), rest pelvis (3,), indices of the source joints it calibrates), or None."""
    bvh, rig = prep.bvh, prep.rig
    if rig.tpose == "smpl_rest":  # the file's world is the SMPL body frame and its zero pose the rest pose
        return prep.zero_rot, prep.zero_pos, prep.A, prep.zero_pos[rig.source[0]], set(range(bvh.num_joints))
    if not isinstance(rig.tpose, dict):
        return None
    local = np.broadcast_to(np.eye(3), (bvh.num_joints, 3, 3)).copy()
    for name, rotvec in rig.tpose.items():
        if name in bvh.names:
            local[bvh.names.index(name)] = Rotation.from_rotvec(rotvec, degrees=True).as_matrix()
    rot, pos = tree_fk(local, bvh.zero_pose().local_transforms()[1][0] * prep.scale, bvh.parents)
    if not (np.isfinite(rot).all() and np.isfinite(pos).all()):
        raise RetargetError(f"{bvh.path}: joint map {rig.name!r}: its T-pose gives NaN or inf joint positions")
    world = pos @ prep.A.T
    r_root = _body_frame(world[rig.source[_LEFT_HIP]], world[rig.source[_RIGHT_HIP]], bvh.path)
    listed = {bvh.names.index(name) for name in rig.tpose if name in bvh.names}
    return rot, pos, r_root, NEUTRAL_REST_JOINTS[0], listed


def _normalised_name(name: str) -> str:
    return re.sub(r"[_\-. ]", "", _strip_prefix(name).lower())


def _landmarks(bvh: BvhFile, s: int) -> dict[str, int]:
    """{landmark kind: source joint} among the descendants of source joint ``s`` (shallowest first)."""
    found: dict[str, int] = {}
    queue = [c for c, p in enumerate(bvh.parents) if p == s]
    while queue:
        k = queue.pop(0)
        name = _normalised_name(bvh.names[k])
        for kind, pattern in _LANDMARK_PATTERNS.items():
            if kind not in found and pattern.search(name):
                found[kind] = k
        queue += [c for c, p in enumerate(bvh.parents) if p == k]
    return found


def _foot_front(prep: "_Prepared", j: int) -> np.ndarray | None:
    """(T,3) [m] source-world positions of the front of the foot of SMPL ankle ``j``: the mapped toe joint,
    else the mean of the big and little toe landmarks, else the ankle's End Site or only child; None if none."""
    bvh, rig = prep.bvh, prep.rig
    s = rig.source[j]
    toe = rig.source[j + 3]
    if toe >= 0:
        return prep.pos[:, toe]
    marks = _landmarks(bvh, s)
    if {"big_toe", "pinky_toe"} <= marks.keys():
        return (prep.pos[:, marks["big_toe"]] + prep.pos[:, marks["pinky_toe"]]) / 2
    children = [c for c, p in enumerate(bvh.parents) if p == s]
    if len(children) == 1:
        return prep.pos[:, children[0]]
    end = bvh.end_sites.get(s)
    if not children and end is not None and np.linalg.norm(end) * prep.scale > _MIN_BONE_M:
        return prep.pos[:, s] + (prep.rot[:, s] @ (end * prep.scale))
    return None


def _planted_up(prep: "_Prepared", j: int, front: np.ndarray | None) -> np.ndarray | None:
    """The world's up in the source ankle's local frame (unit (3,)), the robust mean over the frames where SMPL
    ankle ``j``'s foot is planted (:func:`avatarposer.data.floor.planted_mask` of the ankle and ``front``); None
    with fewer than ``_MIN_PLANTED_FRAMES`` of them."""
    if front is None:
        return None
    s = prep.rig.source[j]
    planted = planted_mask(prep.pos[:, s] @ prep.A.T, front @ prep.A.T, prep.fps)
    if planted.sum() < _MIN_PLANTED_FRAMES:
        return None
    up = prep.A.T @ np.array([0.0, 0.0, 1.0])  # world up in the source world
    return _robust_mean_direction(np.swapaxes(prep.rot[planted, s], -1, -2) @ up)


def _robust_mean_direction(vectors: np.ndarray) -> np.ndarray:
    """Unit (3,) mean direction of (N,3) unit vectors without the farthest fifth from the first mean (a foot on
    its toes, a stumble). Angles and means only, so the result turns with the frame the vectors are in."""
    mean = vectors.mean(0)
    mean /= np.linalg.norm(mean)
    near = vectors @ mean >= np.percentile(vectors @ mean, 20)
    mean = vectors[near].mean(0)
    return mean / np.linalg.norm(mean)


def _upright_frames(prep: "_Prepared") -> np.ndarray | None:
    """(T,) bool: the frames where the source body stands upright (the mid-hip -> neck line and the mean of the
    two hip -> ankle lines within ``_UPRIGHT_DEG`` of the world's up), or None with fewer than
    ``_MIN_UPRIGHT_FRAMES`` of them (crawls, rolls, a clip lying down)."""
    src = prep.rig.source
    top = next((k for k in (12, *_SPINE[::-1], HEAD) if src[k] >= 0), None)
    if top is None:
        return None
    world = prep.pos @ prep.A.T
    hips = world[:, [src[_LEFT_HIP], src[_RIGHT_HIP]]].mean(1)
    trunk = world[:, src[top]] - hips
    legs = hips - world[:, [src[_LEFT_ANKLE], src[_RIGHT_ANKLE]]].mean(1)
    cos = np.cos(np.radians(_UPRIGHT_DEG))
    mask = np.ones(len(world), bool)
    for v in (trunk, legs):
        mask &= v[:, 2] > cos * np.linalg.norm(v, axis=-1)
    return mask if mask.sum() >= _MIN_UPRIGHT_FRAMES else None


def _levels_chest(prep: "_Prepared") -> bool:
    """Whether the chest (spine3) frame comes from its collar line and the world's up in upright frames."""
    src = prep.rig.source
    return min(src[9], src[13], src[14]) >= 0 and _upright_frames(prep) is not None


def _bone_directions(prep: "_Prepared", j: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(vector in the source joint's local frame [m], SMPL rest direction) pairs that fix the
    frame of SMPL joint ``j``; the primary one first. Zero-length vectors are left out."""
    bvh, rig = prep.bvh, prep.rig
    s = rig.source[j]
    g_t = np.swapaxes(prep.rot[:, s], -1, -2)

    def local(world_vec: np.ndarray) -> np.ndarray:  # (T,3) world vectors -> median source-local vector
        return np.median((g_t @ world_vec[..., None])[..., 0], axis=0)

    def to(k: int) -> np.ndarray:
        return prep.pos[:, k] - prep.pos[:, s]

    marks = _landmarks(bvh, s)
    end = bvh.end_sites.get(s)
    pairs = []
    if j == 0 or (j == 9 and _levels_chest(prep)):
        # Pelvis and chest: the hip (collar) line exactly; then, where the body stands upright in enough
        # frames, the world's up there; else the mid-hip -> lowest spine joint (pelvis), the children (chest).
        left, right = (_LEFT_HIP, _RIGHT_HIP) if j == 0 else (13, 14)
        sides = [rig.source[left], rig.source[right]]
        pairs.append((local(prep.pos[:, sides[0]] - prep.pos[:, sides[1]]),
                      NEUTRAL_REST_JOINTS[left] - NEUTRAL_REST_JOINTS[right]))
        spine = next((k for k in (*_SPINE, 12) if rig.source[k] >= 0), None)
        upright = _upright_frames(prep)
        if upright is not None:
            world_up = prep.A.T @ np.array([0.0, 0.0, 1.0])  # in the source world
            up = _robust_mean_direction(np.swapaxes(prep.rot[upright, s], -1, -2) @ world_up)
            pairs.append((up, (0.0, 1.0, 0.0)))
        elif spine is not None:
            mid = NEUTRAL_REST_JOINTS[[_LEFT_HIP, _RIGHT_HIP]].mean(0)
            pairs.append((local(prep.pos[:, rig.source[spine]] - prep.pos[:, sides].mean(1)),
                          NEUTRAL_REST_JOINTS[spine] - mid))
        return [(u, np.asarray(d, np.float64) / np.linalg.norm(d)) for u, d in pairs
                if np.linalg.norm(u) > _MIN_BONE_M]
    if j in (_LEFT_ANKLE, _RIGHT_ANKLE):  # flat when planted: the world's up is the rest's up, exactly
        front = _foot_front(prep, j)
        up = _planted_up(prep, j, front)
        if up is not None:
            pairs.append((up, (0.0, 1.0, 0.0)))
        if front is not None and rig.source[j + 3] < 0:  # no toe joint: the front of the foot is the toe
            pairs.append((local(front - prep.pos[:, s]), NEUTRAL_REST_JOINTS[j + 3] - NEUTRAL_REST_JOINTS[j]))
    if j in (20, 21) and {"index", "pinky"} <= marks.keys():
        a, b = to(marks["index"]), to(marks["pinky"])
        pairs += [(local((a + b) / 2), _LEAF_DIRECTIONS[j]), (local(b - a), _PALM_LINE)]
    elif j == HEAD and {"left_eye", "right_eye"} <= marks.keys():
        pairs.append((local(to(marks["left_eye"]) - to(marks["right_eye"])), _EYE_LINE))
        if "head_top" in marks:
            pairs.append((local(to(marks["head_top"])), _LEAF_DIRECTIONS[HEAD]))
        elif end is not None:
            pairs.append((end * prep.scale, _LEAF_DIRECTIONS[HEAD]))
    elif j in (10, 11) and {"big_toe", "pinky_toe"} <= marks.keys():
        a, b = to(marks["big_toe"]), to(marks["pinky_toe"])
        pairs += [(local((a + b) / 2), _LEAF_DIRECTIONS[j]), (local(b - a), _TOE_LINES[j])]
    for c in _mapped_descendants(rig, j):
        pairs.append((local(to(rig.source[c])), NEUTRAL_REST_JOINTS[c] - NEUTRAL_REST_JOINTS[j]))
    if j in (7, 8) and {"big_toe", "pinky_toe"} <= marks.keys():
        pairs.append((local(to(marks["pinky_toe"]) - to(marks["big_toe"])), _TOE_LINES[j]))
    if not pairs and j in _LEAF_DIRECTIONS:  # a leaf without landmarks: its End Site or its only child
        children = [c for c, p in enumerate(bvh.parents) if p == s]
        if len(children) == 1:
            pairs.append((local(to(children[0])), _LEAF_DIRECTIONS[j]))
        elif not children and end is not None:
            pairs.append((end * prep.scale, _LEAF_DIRECTIONS[j]))
    return [(u, np.asarray(d, np.float64) / np.linalg.norm(d)) for u, d in pairs
            if np.linalg.norm(u) > _MIN_BONE_M]


def _median_local(prep: "_Prepared", s: int, k: int) -> np.ndarray:
    """(3,) [m] median over the clip of source joint ``k``'s position in source joint ``s``'s local frame."""
    g_t = np.swapaxes(prep.rot[:, s], -1, -2)
    return np.median((g_t @ (prep.pos[:, k] - prep.pos[:, s])[..., None])[..., 0], axis=0)


def _hinge_axis(prep: "_Prepared", j: int) -> np.ndarray | None:
    """Unit (3,) flexion axis, in the local frame of SMPL joint ``j``'s source joint, of the knee or elbow whose
    twist ``j`` takes (``_HINGE_OF``); None where the limb hardly bends or bends about no one axis.

    Seen from the thigh (upper arm), the shin (forearm) turns about the hinge axis, so its directions over
    the clip lie on a cone about the axis: where they span an arc (the second eigenvalue of their
    covariance over ``_HINGE_ARC_VAR`` and four times the third) and that axis is within ``_HINGE_AGREE_DEG`` of
    the one below, the axis is the cone's (the third eigenvector; likewise the thigh seen from the shin), which
    holds for a bone that is not square to the axis. Otherwise it is the clip's sum of ``u x v / (|u| |v|)``
    (u, v the two bones), which needs a mean weight of ``_MIN_HINGE_SIN`` and weights that agree (the sum
    over half of their total); this sum also gives the axis its sign (flexion is a positive turn).
    """
    src = prep.rig.source
    hinge = _HINGE_OF[j]
    upper, lower = _HINGE_CHAINS[hinge]
    if min(src[upper], src[hinge], src[lower]) < 0:
        return None
    u = prep.pos[:, src[hinge]] - prep.pos[:, src[upper]]
    v = prep.pos[:, src[lower]] - prep.pos[:, src[hinge]]
    g_t = np.swapaxes(prep.rot[:, src[j]], -1, -2)
    norm = np.linalg.norm(u, axis=-1) * np.linalg.norm(v, axis=-1)
    cross = (g_t @ (np.cross(u, v) / np.maximum(norm, 1e-12)[:, None])[..., None])[..., 0]
    total = cross.sum(0)
    weight = np.linalg.norm(cross, axis=-1).sum()
    if weight < _MIN_HINGE_SIN * len(cross) or np.linalg.norm(total) < 0.5 * weight:
        return None
    other = (g_t @ (v if j == upper else u)[..., None])[..., 0]  # the other bone, seen from j's
    other /= np.maximum(np.linalg.norm(other, axis=-1), 1e-12)[:, None]
    summed = total / np.linalg.norm(total)
    if len(other) < 3 or not np.isfinite(other).all():
        return summed
    values, vectors = np.linalg.eigh(np.cov(other.T))  # ascending
    if values[1] > _HINGE_ARC_VAR and values[1] > 4.0 * values[0]:
        axis = vectors[:, 0] if vectors[:, 0] @ total > 0 else -vectors[:, 0]
        if axis @ summed > np.cos(np.radians(_HINGE_AGREE_DEG)):  # a joint that is no clean hinge: the sum
            return axis
    return summed


def _turn_about_bone(calib: np.ndarray, bone: np.ndarray, source_dir: np.ndarray, rest_dir: np.ndarray) -> np.ndarray:
    """``C R^T``: the calibration turned about its rest bone direction ``b = C^T bone`` by the angle that brings
    ``C^T source_dir`` into the half-plane of ``b`` and ``rest_dir`` (source-local ``bone``, ``source_dir``;
    SMPL-frame ``rest_dir``). ``C^T bone`` is kept."""
    b = calib.T @ bone
    b /= np.linalg.norm(b)
    h = calib.T @ source_dir
    h_perp, a_perp = h - (h @ b) * b, rest_dir - (rest_dir @ b) * b
    if min(np.linalg.norm(h_perp), np.linalg.norm(a_perp)) < 1e-6:
        return calib
    phi = np.arctan2(b @ np.cross(h_perp, a_perp), h_perp @ a_perp)
    return calib @ Rotation.from_rotvec(phi * b).as_matrix().T


def _hinge_calibration(calib: np.ndarray, bone: np.ndarray, source_axis: np.ndarray, rest_axis: np.ndarray
                       ) -> np.ndarray:
    """The calibration that takes the source-local hinge axis exactly onto ``rest_axis`` and the source-local
    ``bone`` as near as it can onto its rest direction under ``calib`` (``C^T bone``), i.e. turned about the
    axis; (3,3). Applied to its own output it changes nothing (re-rigging an import gives it back)."""
    rest_bone = calib.T @ bone
    fit = Rotation.align_vectors([rest_axis, rest_bone / np.linalg.norm(rest_bone)],
                                 [source_axis, bone / np.linalg.norm(bone)], [np.inf, 1.0])[0]
    return fit.as_matrix().T


def _calibrate(prep: "_Prepared", refine_map: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """Per SMPL joint: ``C_j`` (22,3,3; identity where unmapped), the global rotations
    ``Q_j(t) = A G_src_j(t) C_j`` (T,22,3,3; the parent's where unmapped), the rest joints
    (22,3) [m] of the mapped joints and of toes taken from the feet's fronts (NaN elsewhere), and how
    each ``C_j`` was found ("map", "geometry", "twist", "mean", "spread" or "" for unmapped joints;
    "+hinge" where a knee or elbow set its twist, "+trunk" where the rest bone is the clip's median).

    Joints a map's stored calibration covers keep it (so every clip of that rig has one rest skeleton);
    ``refine_map`` applies the clip rules to them too (trunk bones, planted feet, hinges), to make a map
    (:func:`calibrate_map`). Then, for every rig but an SMPL BVH (its spine is SMPL's), the spine's total
    rotation is spread evenly over spine1-3 and the head's twist about the neck shared by the neck and head
    (:func:`_spread_spine`)."""
    bvh, rig, A = prep.bvh, prep.rig, prep.A
    src = rig.source
    stored = _stored_calibration(prep)
    calib = np.broadcast_to(np.eye(3), (NUM_JOINTS, 3, 3)).copy()
    glob = np.empty((bvh.num_frames, NUM_JOINTS, 3, 3))
    rest = np.full((NUM_JOINTS, 3), np.nan)
    rest[0] = NEUTRAL_REST_JOINTS[0] if stored is None else stored[3]
    how = [""] * NUM_JOINTS
    smpl = rig.tpose == "smpl_rest"
    for j in range(NUM_JOINTS):
        from_map = stored is not None and src[j] in stored[4]
        clip_rules = not smpl and (refine_map or not from_map)
        parent = glob[:, PARENTS[j]] if j else np.broadcast_to(np.eye(3), (bvh.num_frames, 3, 3))
        s = src[j]
        if s < 0:
            glob[:, j] = parent
            continue
        base = A @ prep.rot[:, s]  # Q_j(t) = base(t) C_j
        child = next(iter(_mapped_descendants(rig, j)), None) if j in _TRUNK_BONES and clip_rules else None
        trunk_dir = None  # collars, neck: the rest bone is the clip's median bone in the parent's frame
        if child is not None:
            bone_world = (A @ (prep.pos[:, src[child]] - prep.pos[:, s])[..., None])[..., 0]
            median = np.median((np.swapaxes(parent, -1, -2) @ bone_world[..., None])[..., 0], axis=0)
            trunk_dir = median / np.linalg.norm(median) if np.linalg.norm(median) > _MIN_BONE_M else None
        pairs = [] if from_map else _bone_directions(prep, j)
        units = [u / np.linalg.norm(u) for u, _ in pairs]
        if from_map:
            calib[j] = (A @ stored[0][s]).T @ stored[2]
            how[j] = "map"
            if trunk_dir is not None:  # swing the map's rest bone onto the median one
                bone = _median_local(prep, s, src[child])
                rest_bone = calib[j].T @ bone
                calib[j] = calib[j] @ Rotation.align_vectors([trunk_dir], [rest_bone])[0].as_matrix().T
                how[j] += "+trunk"
            if j in (_LEFT_ANKLE, _RIGHT_ANKLE) and clip_rules:  # level the map's foot where it is planted
                up = _planted_up(prep, j, _foot_front(prep, j))
                if up is not None:
                    level = Rotation.align_vectors([[0.0, 1.0, 0.0]], [calib[j].T @ up])[0].as_matrix()
                    calib[j] = calib[j] @ level.T
                    how[j] += "+planted"
        elif any(np.linalg.norm(np.cross(units[0], u)) > _PARALLEL_SIN for u in units[1:]):
            weights = np.ones(len(pairs))
            if j in _PRIMARY_FIRST or (j == 9 and _levels_chest(prep)):
                weights[0] = np.inf
            fit = Rotation.align_vectors([d for _, d in pairs], units, weights)[0]
            calib[j] = fit.as_matrix().T
            how[j] = "geometry"
        elif pairs:  # one bone direction: swing onto the rest direction, twist with zero circular mean
            axis = pairs[0][1] if trunk_dir is None else trunk_dir
            swing = Rotation.align_vectors([axis], [units[0]])[0].as_matrix().T
            twist = twist_angle(np.swapaxes(parent, -1, -2) @ base @ swing, axis)
            phi = -np.arctan2(np.sin(twist).sum(), np.cos(twist).sum())
            calib[j] = swing @ Rotation.from_rotvec(phi * axis).as_matrix()
            how[j] = "twist" if trunk_dir is None else "twist+trunk"
        else:  # no geometry: the local rotation's (chordal) mean over the clip is the identity
            mean = Rotation.from_matrix(np.swapaxes(parent, -1, -2) @ base).mean().as_matrix()
            calib[j] = mean.T
            how[j] = "mean"
        if j in _HINGE_OF and clip_rules:  # thigh, shin, upper arm, forearm: the knee or elbow bends about its axis
            hinge_axis = _hinge_axis(prep, j)
            bone_to = _HINGE_CHAINS[_HINGE_OF[j]][1] if j == _HINGE_OF[j] else _HINGE_OF[j]
            if hinge_axis is not None:
                fit = _hinge_calibration if j == _HINGE_OF[j] else _turn_about_bone
                calib[j] = fit(calib[j], _median_local(prep, s, src[bone_to]), hinge_axis,
                               np.asarray(HINGE_FLEXION_AXES[JOINT_NAMES[_HINGE_OF[j]]]))
                how[j] += "+hinge"
        glob[:, j] = base @ calib[j]
        if j:
            a = PARENTS[j]
            while src[a] < 0:
                a = PARENTS[a]
            sa = src[a]
            if how[a].startswith("map"):
                vec = stored[0][sa].T @ (stored[1][s] - stored[1][sa])
            else:
                vec = _median_local(prep, sa, s)
            rest[j] = rest[a] + calib[a].T @ vec
    for ankle in (_LEFT_ANKLE, _RIGHT_ANKLE):  # no toe joint: the toe is the front of the foot
        toe = ankle + 3
        if src[toe] < 0 and src[ankle] >= 0 and not how[ankle].startswith("map"):
            front = _foot_front(prep, ankle)
            if front is not None:
                g_t = np.swapaxes(prep.rot[:, src[ankle]], -1, -2)
                vec = np.median((g_t @ (front - prep.pos[:, src[ankle]])[..., None])[..., 0], axis=0)
                rest[toe] = rest[ankle] + calib[ankle].T @ vec
    if not smpl:
        glob = _bend_hinges(prep, glob, rest, how)
        glob, rest = _spread_spine(prep, glob, rest, how)
    return calib, glob, rest, how


def _bend_hinges(prep: "_Prepared", glob: np.ndarray, rest: np.ndarray, how: list[str]) -> np.ndarray:
    """Knees and elbows turned per frame about their flexion axis, plus the least swing that puts the shin
    (forearm) where the source has it: no twist about the bone.

    In the thigh's (upper arm's) frame the rest shin direction ``d0`` goes to the source's ``d(t)`` by
    ``S(t) R_a(theta(t))``: ``R_a`` about the SMPL flexion axis ``a`` (``HINGE_FLEXION_AXES``) by the angle
    between the two directions' projections on the plane normal to ``a``, then the minimal rotation ``S``
    that is left (a bone off the hinge plane). A rig's lower-leg or forearm bone also carries the shin's
    twist and the forearm's pronation; here they go to the ankle's and wrist's local rotations, where the
    humanoid's ranges have them. Joint positions are the source's. Returns the new (T,22,3,3) rotations.
    """
    src = prep.rig.source
    glob = glob.copy()
    for hinge, (upper, lower) in _HINGE_CHAINS.items():
        if min(src[upper], src[hinge], src[lower]) < 0:
            continue
        axis = np.asarray(HINGE_FLEXION_AXES[JOINT_NAMES[hinge]])
        d0 = rest[lower] - rest[hinge]
        d0 = d0 / np.linalg.norm(d0)
        world = (prep.A @ (prep.pos[:, src[lower]] - prep.pos[:, src[hinge]])[..., None])[..., 0]
        d = (np.swapaxes(glob[:, upper], -1, -2) @ world[..., None])[..., 0]
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        d0p, dp = d0 - (d0 @ axis) * axis, d - (d @ axis)[:, None] * axis
        if np.linalg.norm(d0p) < 1e-6:
            continue
        theta = np.arctan2(np.cross(d0p, dp) @ axis, dp @ d0p)
        turn = Rotation.from_rotvec(theta[:, None] * axis)
        e = turn.apply(d0)
        cross = np.cross(e, d)
        sin = np.linalg.norm(cross, axis=-1)
        swing = Rotation.from_rotvec(cross / np.maximum(sin, 1e-12)[:, None]
                                     * np.arctan2(sin, np.einsum("ti,ti->t", e, d))[:, None])
        glob[:, hinge] = glob[:, upper] @ (swing * turn).as_matrix()
        how[hinge] += "+bent"
    return glob


def _spread_spine(prep: "_Prepared", glob: np.ndarray, rest: np.ndarray, how: list[str]
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The spine's total rotation spread evenly over spine1-3, its rest bones fitted to the source's
    (:func:`_spread_chain`), and the head's twist about the neck shared by the neck and the head
    (:func:`_share_neck_twist`). Returns the new (T,22,3,3) global rotations and (22,3) rest joints."""
    glob, rest = _spread_chain(prep, glob, rest, how, 0, _SPINE)
    return _share_neck_twist(prep, glob, rest, how), rest


def _share_neck_twist(prep: "_Prepared", glob: np.ndarray, rest: np.ndarray, how: list[str]) -> np.ndarray:
    """The neck turned about its own bone so that its local twist and the head's are equal (their sum kept).

    Rigs put a head turn in the head, the neck or both; the humanoid's neck and head each turn about 45 deg.
    The twist is about the neck's rest bone ``b`` (neck -> head): the neck's from its local rotation
    ``S T_b`` (swing then twist), the head's from its local rotation ``T_b S`` (twist then swing), so that
    turning the neck by ``phi`` about ``b`` adds ``phi`` to the one and takes it from the other. The head's
    frame and every joint position are unchanged (the head joint lies on ``b``).
    """
    src = prep.rig.source
    if src[12] < 0 or src[HEAD] < 0 or src[9] < 0:
        return glob
    b = rest[HEAD] - rest[12]
    if not np.isfinite(b).all() or np.linalg.norm(b) < _MIN_BONE_M:
        return glob
    b = b / np.linalg.norm(b)
    neck = np.swapaxes(glob[:, 9], -1, -2) @ glob[:, 12]
    head = np.swapaxes(glob[:, 12], -1, -2) @ glob[:, HEAD]
    tau_neck = twist_angle(neck, b)
    tau_head = -twist_angle(np.swapaxes(head, -1, -2), b)
    phi = np.angle(np.exp(1j * (tau_head - tau_neck))) / 2
    glob = glob.copy()
    glob[:, 12] = glob[:, 12] @ Rotation.from_rotvec(phi[:, None] * b).as_matrix()
    how[12] += "+shared twist"
    return glob


def _spread_chain(prep: "_Prepared", glob: np.ndarray, rest: np.ndarray, how: list[str], base: int,
                  chain: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """A chain's total rotation spread evenly over its SMPL joints; its rest bones fitted to the source's.

    ``R(t) = Q_base^T Q_top`` (``top``: the highest mapped joint of ``chain``, its frame from the geometry or
    the map like every joint's) with rotation vector ``w(t)``; chain joint ``i`` of the ``n`` up to ``top``
    gets ``Q_i = Q_base exp(i w / n)``, so every local rotation in the chain is ``exp(w / n)`` and ``top``
    keeps its frame (the joints above are unchanged). The rest offsets ``o_i`` of those joints (base ->
    first -> ... -> top) are the linear least-squares fit of the source's mapped chain joints' positions
    in the base's frame, ``d_k(t) = sum_{i <= k} exp((i - 1) w / n) o_i``; an unmapped joint lies on the
    line between its mapped neighbours at SMPL's neutral proportions. Everything above ``top`` moves
    with it; a map-calibrated ``top`` keeps the map's rest spine instead. Returns the new (T,22,3,3)
    global rotations and (22,3) rest joints.
    """
    src = prep.rig.source
    mapped = [j for j in chain if src[j] >= 0]
    if not mapped or src[base] < 0 or len(chain[:chain.index(mapped[-1]) + 1]) < 2:
        return glob, rest
    top = mapped[-1]
    chain = chain[:chain.index(top) + 1]
    n = len(chain)
    omega = Rotation.from_matrix(np.swapaxes(glob[:, base], -1, -2) @ glob[:, top]).as_rotvec()  # (T,3)
    glob = glob.copy()
    for i, j in enumerate(chain[:-1], start=1):
        glob[:, j] = glob[:, base] @ Rotation.from_rotvec(omega * (i / n)).as_matrix()
        how[j] = "spread"
    how[top] += "+spread"
    # Segments between anchors (the base, the mapped chain joints), each chain joint's share of its segment.
    anchors = [base] + [j for j in chain if src[j] >= 0]
    segment, share = [], []
    for k in range(1, len(anchors)):
        joints = chain[chain.index(anchors[k - 1]) + 1 if k > 1 else 0:chain.index(anchors[k]) + 1]
        lengths = np.linalg.norm(np.diff(NEUTRAL_REST_JOINTS[[PARENTS[joints[0]], *joints]], axis=0), axis=1)
        segment += [k - 1] * len(joints)
        share += list(lengths / lengths.sum())
    if how[top].startswith("map"):  # a map's rest spine is its T-pose's, the same for every clip of the rig
        return glob, rest
    step = max(1, len(omega) // _SPREAD_FIT_FRAMES)
    w = omega[::step]
    powers = [Rotation.from_rotvec(w * (i / n)).as_matrix() for i in range(n)]  # exp(i w / n), i = 0..n-1
    base_t = np.swapaxes(glob[::step, base], -1, -2)
    origin = prep.pos[::step, src[base]]
    rows, obs = [], []
    for joint in anchors[1:]:
        block = np.zeros((len(w), 3, 3 * (len(anchors) - 1)))
        for i in range(chain.index(joint) + 1):
            block[..., 3 * segment[i]:3 * segment[i] + 3] += share[i] * powers[i]
        rows.append(block)
        world = (prep.A @ (prep.pos[::step, src[joint]] - origin)[..., None])[..., 0]
        obs.append((base_t @ world[..., None])[..., 0])
    solution = np.linalg.lstsq(np.concatenate(rows).reshape(-1, 3 * (len(anchors) - 1)),
                               np.concatenate(obs).reshape(-1), rcond=None)[0].reshape(-1, 3)
    old_top = rest[top].copy()
    point = rest[base].copy()
    for i, j in enumerate(chain):
        point = point + share[i] * solution[segment[i]]
        rest[j] = point
    above = [j for j in range(NUM_JOINTS) if j != top and top in _ancestors(j) and not np.isnan(rest[j]).any()]
    rest[above] += rest[top] - old_top
    return glob, rest


def _ancestors(j: int) -> list[int]:
    out = []
    while PARENTS[j] >= 0:
        j = PARENTS[j]
        out.append(j)
    return out


# ----------------------------------------------------------------- retarget ---
@dataclasses.dataclass(frozen=True)
class _Prepared:
    bvh: BvhFile
    rig: _Rig
    A: np.ndarray
    scale: float
    rot: np.ndarray  # (T,J,3,3) source world
    pos: np.ndarray  # (T,J,3) source world [m]
    zero_rot: np.ndarray  # (J,3,3) zero pose, source world
    zero_pos: np.ndarray  # (J,3) zero pose, source world [m]
    fps: float  # [Hz] the file's frame rate (its header's, or the caller's fps_in)


def _prepare(path, joint_map, up, unit, fps_in: float | None = None) -> _Prepared:
    bvh = parse_bvh(path)
    if fps_in is not None and not (FPS_RANGE[0] <= fps_in <= FPS_RANGE[1]):
        raise RetargetError(f"{bvh.path}: fps_in must be a frame rate in {FPS_RANGE[0]:g}-{FPS_RANGE[1]:g} Hz, "
                            f"got {fps_in!r}")
    rig = _resolve_rig(bvh, joint_map)
    zero_rot, zero_pos = bvh.zero_pose().global_transforms()
    rot, pos = bvh.global_transforms()
    up, scale = _detect_up_and_scale(bvh, rig, up, unit, pos)
    pos *= scale
    return _Prepared(bvh, rig, _up_matrix(up), scale, rot, pos, zero_rot[0], zero_pos[0] * scale,
                     _file_fps(bvh) if fps_in is None else float(fps_in))


def _fill_rest_joints(rest: np.ndarray, rig: _Rig) -> np.ndarray:
    """(22,3) rest joints [m] in the body frame: those of the mapped joints given (NaN rows
    elsewhere), the others on the segment between mapped neighbours or scaled neutral leaves."""
    rest = rest.copy()
    mapped = rig.source >= 0
    neutral = NEUTRAL_REST_JOINTS
    ankles = [_LEFT_ANKLE, _RIGHT_ANKLE]
    ratio = np.linalg.norm(rest[HEAD] - rest[ankles].mean(0)) / np.linalg.norm(neutral[HEAD] - neutral[ankles].mean(0))
    for j in range(1, NUM_JOINTS):
        if mapped[j] or not np.isnan(rest[j]).any():  # mapped, or placed by the calibration (spine, toes)
            continue
        a = PARENTS[j]  # already placed (parents come first)
        chain, c = [j], j
        while not mapped[c] and _CHILDREN[c]:
            c = _CHILDREN[c][0]
            chain.append(c)
        if mapped[c]:  # intermediate: on the segment a -> c at the neutral proportion
            lengths = np.linalg.norm(np.diff(neutral[[a] + chain], axis=0), axis=1)
            t = lengths[0] / lengths.sum()
            rest[j] = rest[a] + t * (rest[c] - rest[a])
        else:  # leaf: neutral offset scaled by the performer's height
            rest[j] = rest[a] + (neutral[j] - neutral[a]) * ratio
    return rest


def retarget_bvh(path: str | os.PathLike, joint_map=None, fps: float | None = None, up: str | None = None,
                 unit: str | None = None, keep_height: bool = False, fps_in: float | None = None) -> Motion:
    """Retarget a BVH clip onto SMPL-22 (see the module docstring for the method).

    Args:
        path: the BVH file.
        joint_map: None (detect a built-in map from the joint names), a built-in map name,
            a JSON file, or a dict {smpl_joint_name: source_joint_name}.
        fps: output frame rate; default 60 (``DEFAULT_FPS``). Pass the file's rate to keep its frames.
        up: 'y' or 'z', the file's up axis; None/'auto' detects it.
        unit: the file's length unit ('m', 'cm', 'mm', 'inch'); None/'auto' detects it.
        keep_height: keep the file's vertical placement; by default the motion is put on the
            floor (:func:`avatarposer.data.floor.place_on_floor`).
        fps_in: the file's true frame rate [Hz], read instead of its ``Frame Time`` (a header that is
            wrong: the acRNN salsa clips say 120 and are 60); None trusts the header.

    Returns:
        A :class:`Motion` (poses (T,22,3) axis-angle, trans (T,3) [m], performer rest joints).

    Raises:
        BvhError for a malformed file, RetargetError for an unusable rig or map, MotionFileError for a
        physically absurd result (:meth:`Motion.check_plausible`: no standing body, a root over 30 m/s).
    """
    prep = _prepare(path, joint_map, up, unit, fps_in)
    bvh, rig, A = prep.bvh, prep.rig, prep.A
    src = rig.source
    _, glob, rest, _ = _calibrate(prep)
    rest = _fill_rest_joints(rest, rig)
    local = np.empty_like(glob)
    local[:, 0] = glob[:, 0]
    local[:, 1:] = np.swapaxes(glob[:, list(PARENTS[1:])], -1, -2) @ glob[:, 1:]
    if rig.tpose != "smpl_rest":  # an SMPL BVH (this project's export) is read back exactly
        local, _ = repair_impossible_rotations(local, rest, prep.fps)
    poses = Rotation.from_matrix(local.reshape(-1, 3, 3)).as_rotvec().reshape(-1, NUM_JOINTS, 3)
    trans = prep.pos[:, src[0]] @ A.T - rest[0]
    motion = Motion(poses, trans, rest, prep.fps, str(path)).check_plausible()  # upright, in range, no teleport
    if not keep_height:
        motion = place_on_floor(motion)
    return motion.resample(DEFAULT_FPS if fps is None else fps)


def _file_fps(bvh: BvhFile) -> float:
    """The file's frame rate, snapped to a whole number when ``Frame Time`` was rounded (0.0333333 -> 30)."""
    fps = bvh.fps
    return float(round(fps)) if abs(fps - round(fps)) < 1e-3 * fps else fps


def bvh_global_positions(path: str | os.PathLike, joint_map=None, up: str | None = None,
                         unit: str | None = None) -> np.ndarray:
    """(T,22,3) world positions [m] (z-up, AMASS world) of the source joints mapped to each
    SMPL joint, at the file's own frame rate; NaN rows for SMPL joints with no source."""
    prep = _prepare(path, joint_map, up, unit)
    out = np.full((prep.bvh.num_frames, NUM_JOINTS, 3), np.nan)
    mapped = np.flatnonzero(prep.rig.source >= 0)
    out[:, mapped] = prep.pos[:, prep.rig.source[mapped]] @ prep.A.T
    return out


# ------------------------------------------------------------------- export ---
_EXPORT_ORDER = "ZYX"
_EXPORT_ROT_CHANNELS = tuple(f"{a}rotation" for a in _EXPORT_ORDER)
# End Sites [m] along the leaves' rest directions (``_LEAF_DIRECTIONS``), so that importing reads them back.
_END_SITE_LENGTHS = {HEAD: 0.1, 10: 0.05, 11: 0.05, 20: 0.08, 21: 0.08}


def export_bvh(motion: Motion, path: str | os.PathLike, unit: str = "cm") -> Path:
    """Write a motion as a BVH on the SMPL-22 skeleton (atomically); returns the path.

    The BVH world is y-up (AMASS world rotated back by ``A^T``); joints are named as in
    ``JOINT_NAMES`` with rest offsets from ``motion.rest_joints``; the root has 6 channels,
    the others ``Zrotation Yrotation Xrotation``; frame time ``1 / motion.fps``. Reading it
    back with :func:`retarget_bvh` (built-in map ``smpl``) reproduces the motion.
    """
    if unit not in UNIT_SCALES:
        raise RetargetError(f"{path}: unit must be one of {', '.join(UNIT_SCALES)}, got {unit!r}")
    s = UNIT_SCALES[unit]
    A = Y_UP_TO_Z_UP
    rest = motion.rest_joints
    offsets = rest.copy()
    offsets[1:] -= rest[list(PARENTS[1:])]
    local = motion.local_rotmats()
    local[:, 0] = A.T @ local[:, 0]
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Gimbal lock detected")
        euler = Rotation.from_matrix(local.reshape(-1, 3, 3)).as_euler(_EXPORT_ORDER, degrees=True)
    euler = euler.reshape(motion.num_frames, NUM_JOINTS, 3)
    root = (motion.trans + rest[0]) @ A / s  # A^T x for row vectors
    columns = np.concatenate([root, euler.reshape(motion.num_frames, -1)], axis=1)
    channels = [("Xposition", "Yposition", "Zposition") + _EXPORT_ROT_CHANNELS] + \
        [_EXPORT_ROT_CHANNELS] * (NUM_JOINTS - 1)
    ends = {j: np.array(_LEAF_DIRECTIONS[j]) * length / s for j, length in _END_SITE_LENGTHS.items()}
    return write_bvh(path, list(JOINT_NAMES), list(PARENTS), offsets / s, channels, columns, 1.0 / motion.fps, ends)


__all__ = ["BUILTIN_MAPS", "BvhError", "RetargetError", "bvh_global_positions", "calibrate_map", "calibrate_tpose",
           "detect_joint_map", "export_bvh", "load_joint_map", "parse_joint_map", "retarget_bvh"]
