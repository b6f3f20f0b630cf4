"""Device conventions: OpenXR, WebXR, OpenVR/SteamVR and Unity poses <-> SMPL joint world poses.

Everything a headset client needs to agree on with this project is written once
here, as module-level tables with their sources:

* **Axes** (:data:`CONVENTION_TABLE`). The project world is z-up, right-handed,
  metres. OpenXR, WebXR and OpenVR reference spaces are right-handed, +y up,
  -z forward, metres; Unity is left-handed, +y up, +z forward. The mapping is
  ``world (x, y, z) = xr (x, -z, y)``: xr up (+y) is world +z and xr forward
  (-z) is world +y. Unity is OpenXR with z negated.
* **Device frames** are expressed in one canonical right-handed local frame,
  +x right, +y up, -z forward: the axes of the OpenXR view and grip poses.
  Unity's left-handed local axes are converted by negating z (the conversion
  Unity's own OpenXR plugin makes).
* **Device-to-joint offsets** (:class:`JointOffset`, :class:`DeviceOffsets`,
  :data:`DEFAULT_OFFSETS`): the SMPL joint frame expressed in the device frame,
  ``R_joint = R_device @ rotation``, ``p_joint = p_device + R_device @ translation``
  (all in the world). Trackers are ordered head, left wrist, right wrist
  (:data:`TRACKERS`, SMPL joints 15, 20, 21). The devices are the HMD **view**
  pose (the midpoint between the eyes) and the controllers' **grip** poses.
  Never the aim/pointer pose: it follows a platform's pointing convention (on
  Quest Touch it is tilted about 45 deg from the grip), not the hand.

Quaternions are ``xyzw`` on the device side (OpenXR ``XrQuaternionf``, WebXR
``DOMPointReadOnly``, Unity ``Quaternion``) and ``wxyz`` on the project side
(MuJoCo order), as every function name says. The conversions multiply by unit
quaternions only, so a non-unit input quaternion stays non-unit by the same
factor (the stream can flag it), NaN in gives NaN out, and nothing raises on
values; bad shapes and unknown conventions raise :class:`DeviceConventionError`.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Mapping

import numpy as np
import torch

from ..errors import AvatarPoserError
from ..geometry.rotations import (matrix_to_quaternion_np, quat_wxyz_to_xyzw, quat_xyzw_to_wxyz,
                                  quaternion_conjugate_np, quaternion_multiply_np, quaternion_to_matrix)
from ..geometry.skeleton import BODY_TO_WORLD, TRACKED_JOINTS

CONVENTIONS: tuple[str, ...] = ("world", "openxr", "webxr", "openvr", "unity")
DEVICE_CONVENTIONS: tuple[str, ...] = CONVENTIONS[1:]
TRACKERS: tuple[str, ...] = ("head", "left_wrist", "right_wrist")  # device order: HMD, left grip, right grip
TRACKER_JOINTS: tuple[int, ...] = TRACKED_JOINTS  # SMPL joints 15, 20, 21
FAMILIES: tuple[str, ...] = ("generic", "quest", "index", "vive", "pico")

# A rotation read from a file or an OpenVR matrix counts as orthonormal when
# max |R^T R - I| is below this. HmdMatrix34_t is float32 (rounding ~1e-7);
# an offsets file written with repr() floats is exact to 1e-16.
ORTHONORMAL_TOLERANCE = 1e-5


class DeviceConventionError(AvatarPoserError):
    """An unknown convention or a wrongly shaped pose array; the message names it and the valid choices."""


class DeviceOffsetsError(DeviceConventionError):
    """Device-to-joint offsets that are malformed; the message names where they came from and the problem."""


# --------------------------------------------------------------- axes ---

@dataclasses.dataclass(frozen=True)
class AxisConvention:
    """One client's axes.

    Attributes:
        name: key in :data:`CONVENTIONS`.
        handedness: "right" or "left".
        to_world: (3,3) maps the client's reference-space coordinates to the
            project world: ``p_world = to_world @ p_client``.
        canonical_to_local: (3,3) maps the canonical device frame (+x right,
            +y up, -z forward) to the client's local axes; identity except
            Unity (z negated).
        up, forward, right: unit vectors in the client's reference coordinates.
            A T-pose avatar facing ``forward`` gets identity bone rotations.
        quaternion: component order on the wire.
        pose: how the client reports a pose.
        source: where these conventions are specified.
    """

    name: str
    handedness: str
    to_world: np.ndarray
    canonical_to_local: np.ndarray
    up: tuple[float, float, float]
    forward: tuple[float, float, float]
    right: tuple[float, float, float]
    quaternion: str
    pose: str
    source: str

    def __post_init__(self):
        for name in ("to_world", "canonical_to_local"):
            matrix = np.array(getattr(self, name), dtype=np.float64)
            matrix.flags.writeable = False
            object.__setattr__(self, name, matrix)


_I3 = np.eye(3)
# world (x, y, z) = xr (x, -z, y): columns are the xr axes in the world.
XR_TO_WORLD = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
# Unity = OpenXR with z negated: Unity's OpenXR plugin converts XrVector3f (x, y, z) -> Vector3(x, y, -z)
# and XrQuaternionf (x, y, z, w) -> Quaternion(-x, -y, z, w).
UNITY_TO_XR = np.diag([1.0, 1.0, -1.0])
# OpenXR, WebXR and OpenVR share these axes: right-handed, +y up, -z forward, +x right.
_XR_AXES = dict(handedness="right", to_world=XR_TO_WORLD, canonical_to_local=_I3, up=(0.0, 1.0, 0.0),
                forward=(0.0, 0.0, -1.0), right=(1.0, 0.0, 0.0))

CONVENTION_TABLE: dict[str, AxisConvention] = {
    "world": AxisConvention(
        "world", "right", _I3, _I3, up=(0.0, 0.0, 1.0), forward=(0.0, -1.0, 0.0), right=(-1.0, 0.0, 0.0),
        quaternion="xyzw on the wire (the project itself uses wxyz)",
        pose="SMPL joint world poses (head 15, wrists 20, 21), as in the tracker CSV; no offsets",
        # forward -y: the upright T-pose of skeleton.BODY_TO_WORLD (body +z -> world -y), Blender's front.
        source="avatarposer/geometry/skeleton.py (AMASS / MuJoCo z-up world, SMPL body frame)"),
    "openxr": AxisConvention(
        "openxr", **_XR_AXES,
        quaternion="xyzw (XrQuaternionf)",
        pose="XrPosef in a LOCAL/STAGE reference space: VIEW space for the head, /input/grip/pose for the hands",
        # OpenXR spec, "Coordinate System": right-handed, +x right, +y up, +z back (toward the user),
        # metres; XR_REFERENCE_SPACE_TYPE_VIEW: centroid of the view origins, +y up, +x right, -z forward.
        source="OpenXR specification: Coordinate System; Reference Spaces; Standard pose identifiers"),
    "webxr": AxisConvention(
        "webxr", **_XR_AXES,
        quaternion="xyzw (XRRigidTransform.orientation, a DOMPointReadOnly)",
        pose="XRPose.transform: XRViewerPose for the head, XRInputSource.gripSpace for the hands",
        # WebXR Device API: spaces are right-handed, +x right, +y up, -z forward, metres; gripSpace
        # origin at the fist centroid with the same axes as the OpenXR grip pose.
        source="WebXR Device API (W3C): XRSpace, XRRigidTransform, XRInputSource.gripSpace"),
    "openvr": AxisConvention(
        "openvr", **_XR_AXES,
        quaternion="xyzw after openvr_matrix_to_pose",
        pose="HmdMatrix34_t (float m[3][4], row-major [R | t]) in TrackingUniverseStanding",
        # openvr.h: "right-handed system; +y is up; +x is to the right; -z is forward; Distance unit is meters"
        # above struct HmdMatrix34_t { float m[3][4]; }.
        source="ValveSoftware/openvr headers/openvr.h (HmdMatrix34_t, TrackedDevicePose_t)"),
    "unity": AxisConvention(
        "unity", "left", XR_TO_WORLD @ UNITY_TO_XR, UNITY_TO_XR, up=(0.0, 1.0, 0.0), forward=(0.0, 0.0, 1.0),
        right=(1.0, 0.0, 0.0),
        quaternion="xyzw (UnityEngine.Quaternion x, y, z, w)",
        pose="Transform.localPosition/localRotation relative to the XR Origin: the camera, and the OpenXR "
             "devicePosition/deviceRotation (= /input/grip/pose) of each controller, never pointerPosition",
        # Unity Manual: left-handed, +y up, +z forward, +x right, metres; com.unity.xr.openxr converts
        # OpenXR poses by negating z of positions and x, y of quaternions.
        source="Unity Manual (Transform, Quaternion); com.unity.xr.openxr pose conversion"),
}


def convention_info(convention: str) -> AxisConvention:
    """The :class:`AxisConvention` of ``convention``; raises :class:`DeviceConventionError` listing valid ones."""
    try:
        return CONVENTION_TABLE[convention]
    except (KeyError, TypeError):
        raise DeviceConventionError(
            f"unknown device convention {convention!r}; valid conventions: {', '.join(CONVENTIONS)}") from None


def _body_to_client(info: AxisConvention) -> np.ndarray:
    """(3,3) SMPL body frame (x left, y up, z forward) -> client coordinates, for a T-pose facing forward."""
    return np.stack([-np.array(info.right), np.array(info.up), np.array(info.forward)], -1)


# ------------------------------------------------------------ quaternions ---

def _conjugate_by(q: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """Quaternion (wxyz) of ``basis @ R(q) @ basis.T`` for an orthogonal ``basis`` (det +-1), same norm as ``q``."""
    vec = q[..., 1:] @ basis.T * np.linalg.det(basis)  # an axial vector flips under a reflection
    return np.concatenate([q[..., :1], vec], -1)


def _rotmat(q: np.ndarray) -> np.ndarray:
    """(...,4) wxyz -> (...,3,3) rotation of ``q / |q|``; a zero or NaN quaternion gives NaN (never raises)."""
    return quaternion_to_matrix(torch.from_numpy(np.ascontiguousarray(q, dtype=np.float64))).numpy()


def _finite_quat(matrix: np.ndarray) -> np.ndarray:
    """(...,3,3) -> (...,4) unit wxyz, NaN where the matrix has a non-finite entry."""
    ok = np.isfinite(matrix).all((-1, -2))
    q = matrix_to_quaternion_np(np.where(ok[..., None, None], matrix, np.eye(3)))
    return np.where(ok[..., None], q, np.nan)


# -------------------------------------------------------------- offsets ---

def _check_rotation(rotation: np.ndarray, what: str) -> None:
    if rotation.shape != (3, 3):
        raise DeviceOffsetsError(f"{what}: rotation must have shape (3, 3), got {rotation.shape}")
    if not np.isfinite(rotation).all():
        raise DeviceOffsetsError(f"{what}: rotation contains NaN or inf")
    err = float(np.abs(rotation.T @ rotation - np.eye(3)).max())
    det = float(np.linalg.det(rotation))
    if err > ORTHONORMAL_TOLERANCE or det <= 0:
        raise DeviceOffsetsError(f"{what}: rotation must be orthonormal with det +1, got max |R^T R - I| = "
                                 f"{err:.3g} and det = {det:.6g}")


@dataclasses.dataclass(frozen=True, eq=False)
class JointOffset:
    """The SMPL joint's frame expressed in a device frame.

    ``R_joint = R_device @ rotation`` and ``p_joint = p_device + R_device @ translation``,
    with ``R_device`` the device frame (canonical axes: +x right, +y up, -z forward)
    in the world.

    Attributes:
        rotation: (3,3) rotation, the joint axes as columns in device coordinates.
        translation: (3,) [m] the joint's position in device coordinates.
    """

    rotation: np.ndarray
    translation: np.ndarray

    def __post_init__(self):
        rotation = np.array(self.rotation, dtype=np.float64)
        translation = np.array(self.translation, dtype=np.float64)
        _check_rotation(rotation, "JointOffset")
        if translation.shape != (3,):
            raise DeviceOffsetsError(f"JointOffset: translation must have shape (3,), got {translation.shape}")
        if not np.isfinite(translation).all():
            raise DeviceOffsetsError("JointOffset: translation contains NaN or inf")
        rotation.flags.writeable = translation.flags.writeable = False
        object.__setattr__(self, "rotation", rotation)
        object.__setattr__(self, "translation", translation)

    def __eq__(self, other) -> bool:
        return (isinstance(other, JointOffset) and np.array_equal(self.rotation, other.rotation)
                and np.array_equal(self.translation, other.translation))

    __hash__ = None

    def to_dict(self) -> dict[str, list]:
        """JSON-safe ``{"rotation": 3x3 rows, "translation": [x, y, z]}`` [m]."""
        return {"rotation": (self.rotation + 0.0).tolist(), "translation": (self.translation + 0.0).tolist()}  # no -0.0


@dataclasses.dataclass(frozen=True, eq=False)
class DeviceOffsets:
    """Device-to-joint offsets of the three trackers (see :class:`JointOffset`).

    Attributes:
        head: HMD view pose -> SMPL head joint (15).
        left_wrist: left controller grip pose -> SMPL left wrist (20).
        right_wrist: right controller grip pose -> SMPL right wrist (21).
        family: the device family or provenance, e.g. "quest" or "calibrated".
    """

    head: JointOffset
    left_wrist: JointOffset
    right_wrist: JointOffset
    family: str = "generic"

    def __post_init__(self):
        for name in TRACKERS:
            if not isinstance(getattr(self, name), JointOffset):
                raise DeviceOffsetsError(f"DeviceOffsets.{name} must be a JointOffset, "
                                         f"got {type(getattr(self, name)).__name__}")
        if not isinstance(self.family, str) or not self.family:
            raise DeviceOffsetsError(f"DeviceOffsets.family must be a non-empty string, got {self.family!r}")

    def __eq__(self, other) -> bool:
        return (isinstance(other, DeviceOffsets) and self.family == other.family
                and all(getattr(self, n) == getattr(other, n) for n in TRACKERS))

    __hash__ = None

    @property
    def rotations(self) -> np.ndarray:
        """(3,3,3) offset rotations in :data:`TRACKERS` order."""
        return np.stack([getattr(self, n).rotation for n in TRACKERS])

    @property
    def translations(self) -> np.ndarray:
        """(3,3) [m] offset translations in :data:`TRACKERS` order."""
        return np.stack([getattr(self, n).translation for n in TRACKERS])

    @functools.cached_property
    def _quaternions(self) -> np.ndarray:
        """(3,4) wxyz of :attr:`rotations`, converted once: the live server applies them every frame."""
        q = matrix_to_quaternion_np(self.rotations)
        q.flags.writeable = False
        return q

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dict: ``family`` and, per tracker, ``rotation`` (3x3 rows) and ``translation`` [m]."""
        return {"family": self.family, **{n: getattr(self, n).to_dict() for n in TRACKERS}}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "offsets") -> "DeviceOffsets":
        """Inverse of :meth:`to_dict`, validated; raises :class:`DeviceOffsetsError` naming ``where``.

        Checks: a mapping with exactly the keys ``family``, ``head``, ``left_wrist``,
        ``right_wrist``; each tracker a mapping with ``rotation`` (3,3) and
        ``translation`` (3,), finite numbers, the rotation orthonormal with det +1.
        """
        if not isinstance(d, Mapping):
            raise DeviceOffsetsError(f"{where}: device offsets must be a JSON object, got {type(d).__name__}")
        keys = ("family", *TRACKERS)
        missing = [k for k in keys if k not in d]
        unknown = sorted(str(k) for k in d if k not in keys)
        if missing or unknown:
            raise DeviceOffsetsError(f"{where}: device offsets need keys {list(keys)}"
                                     + (f"; missing {missing}" if missing else "")
                                     + (f"; unknown {unknown}" if unknown else ""))
        if not isinstance(d["family"], str) or not d["family"]:
            raise DeviceOffsetsError(f"{where}: family must be a non-empty string, got {d['family']!r}")
        joints = {}
        for name in TRACKERS:
            entry = d[name]
            if not isinstance(entry, Mapping) or sorted(entry) != ["rotation", "translation"]:
                got = sorted(map(str, entry)) if isinstance(entry, Mapping) else type(entry).__name__
                raise DeviceOffsetsError(f"{where}: {name} must be an object with exactly 'rotation' and "
                                         f"'translation', got {got}")
            try:
                rotation = np.array(entry["rotation"], dtype=np.float64)
                translation = np.array(entry["translation"], dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise DeviceOffsetsError(f"{where}: {name}: rotation and translation must be lists of numbers "
                                         f"({exc})") from None
            try:
                joints[name] = JointOffset(rotation, translation)
            except DeviceOffsetsError as exc:
                raise DeviceOffsetsError(f"{where}: {name}: {str(exc).removeprefix('JointOffset: ')}") from None
        return cls(family=d["family"], **joints)


# Default offsets: anatomical estimates for an adult, replaced by `avatarposer calibrate` (a T-pose capture).
#
# Head. The OpenXR VIEW space (and WebXR's viewer pose, Unity's camera) sits at the midpoint between
# the eyes, +x right, +y up, -z forward. The SMPL head joint (15) is the skull's pivot on the neck,
# near the top of the cervical spine: behind and below the eyes. We take the eye midpoint 8 cm in
# front of it (about 40 % of a 19-20 cm head length, glabella to back of the head) and 6 cm above it
# (the eyes sit above the Frankfort plane through the ear canals; the joint sits below it).
# The upright head joint frame is y up, +z forward, +x = the body's left: 180 deg about y of the view.
HEAD_BEHIND_EYES = 0.08  # [m] along the view's +z
HEAD_BELOW_EYES = 0.06  # [m] along the view's -y
HEAD_ROTATION = np.diag([-1.0, 1.0, -1.0])  # 180 deg about y
#
# Hands. OpenXR "Standard pose identifiers", grip: the position lines up with the palm centroid of the
# closed hand (WebXR: the fist centroid); +X is normal to the palm, "away from the palm in the left
# hand, into the palm in the right hand" (so it points to the user's right on both hands when the palms
# face each other); -Z runs through the tube of the closed non-thumb fingers from the little finger to
# the thumb; +Y = Z x X. In SMPL's T-pose (all local rotations zero) each wrist frame is the body frame
# (x left, y up, z forward): the arms point +x (left) and -x (right), palms down, thumbs forward. Then
#   left grip:  +X = palm normal = down (-y), -Z = thumb side = forward (+z), +Y = towards the shoulder (-x);
#   right grip: +X = into the palm = up (+y), -Z = forward (+z),             +Y = towards the shoulder (+x).
# The fist's tube is not square to the hand: a cylindrical handle held naturally makes 65 +- 7 deg with
# the hand's long axis (Young, Lin, Chang, McGorry 2013, "The natural angle between the hand and handle...",
# Ergonomics 56(4)), the thumb end leaning towards the fingers. GRIP_TUBE_TILT_DEG = 90 - 65 turns -Z
# from straight ahead towards the fingertips about the palm normal. OpenXR defines the grip by the hand,
# not by the controller, so a conforming runtime gives the same hand-relative frame for every controller:
# all families share these numbers. Family entries exist so clients and calibration files can name
# their device; a measured per-family correction belongs in its entry.
GRIP_TUBE_TILT_DEG = 25.0
# The wrist joint sits proximal of the grip centre along the hand (palm length ~10-11 cm from the wrist
# crease to the knuckles; the closed fist's centre is ~6 cm past the crease, the joint ~2 cm before it)
# and towards the back of the hand (the grip centre is inside the handle, ~1.5-2 cm from the palm
# surface; the joint centre is ~1.5 cm inside the wrist from the palm side).
WRIST_BEHIND_GRIP = 0.08  # [m] along the hand towards the elbow
WRIST_DORSAL_OF_GRIP = 0.03  # [m] towards the back of the hand


def _head_offset() -> JointOffset:
    return JointOffset(HEAD_ROTATION, (0.0, -HEAD_BELOW_EYES, HEAD_BEHIND_EYES))


def _grip_offset(side: str, tilt_deg: float = GRIP_TUBE_TILT_DEG, behind: float = WRIST_BEHIND_GRIP,
                 dorsal: float = WRIST_DORSAL_OF_GRIP) -> JointOffset:
    """Grip -> wrist offset of one hand ("left" or "right"), from the definitions above."""
    # Work in the T-pose wrist frame (= body frame), then transpose: the offset rotation holds the
    # wrist axes in grip coordinates, the inverse of the grip axes in wrist coordinates.
    distal = np.array([1.0, 0.0, 0.0]) if side == "left" else np.array([-1.0, 0.0, 0.0])
    palm_faces = np.array([0.0, -1.0, 0.0])
    thumb = np.array([0.0, 0.0, 1.0])
    t = math.radians(tilt_deg)
    grip_x = palm_faces if side == "left" else -palm_faces
    grip_z = -(math.cos(t) * thumb + math.sin(t) * distal)
    grip_y = np.cross(grip_z, grip_x)
    grip_in_wrist = np.stack([grip_x, grip_y, grip_z], -1)
    rotation = grip_in_wrist.T
    wrist_from_grip = -behind * distal - dorsal * palm_faces  # in wrist coordinates
    return JointOffset(rotation, rotation @ wrist_from_grip)


def _default_offsets(family: str) -> DeviceOffsets:
    return DeviceOffsets(_head_offset(), _grip_offset("left"), _grip_offset("right"), family)


DEFAULT_OFFSETS: dict[str, DeviceOffsets] = {family: _default_offsets(family) for family in FAMILIES}


# ----------------------------------------------------------- conversions ---

def _as_float(x, name: str) -> np.ndarray:
    try:
        return np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DeviceConventionError(f"{name} must be an array of numbers ({exc})") from None


def _poses(positions, quaternions, qname: str) -> tuple[np.ndarray, np.ndarray]:
    pos = _as_float(positions, "positions")
    quat = _as_float(quaternions, qname)
    k = len(TRACKERS)
    if pos.ndim < 2 or pos.shape[-2:] != (k, 3):
        raise DeviceConventionError(f"positions must have shape (..., {k}, 3) (trackers {', '.join(TRACKERS)}; "
                                    f"x, y, z), got {pos.shape}")
    if quat.shape != (*pos.shape[:-1], 4):
        raise DeviceConventionError(f"{qname} must have shape {(*pos.shape[:-1], 4)} to match positions "
                                    f"{pos.shape}, got {quat.shape}")
    return pos, quat


def _offsets(offsets: DeviceOffsets | None) -> DeviceOffsets:
    if offsets is None:
        return DEFAULT_OFFSETS["generic"]
    if not isinstance(offsets, DeviceOffsets):
        raise DeviceConventionError(f"offsets must be a DeviceOffsets or None, got {type(offsets).__name__}")
    return offsets


def _proper(info: AxisConvention) -> np.ndarray:
    """(3,3) proper rotation ``to_world @ canonical_to_local``: the canonical device axes in the world at
    client identity. A device rotation R_c (client axes) is ``proper @ (L.T @ R_c @ L)`` in the world,
    L = ``canonical_to_local``."""
    return info.to_world @ info.canonical_to_local


# (4,) wxyz of each convention's :func:`_proper` rotation, converted once (it is used every frame).
_PROPER_WXYZ: dict[str, np.ndarray] = {name: matrix_to_quaternion_np(_proper(info))
                                       for name, info in CONVENTION_TABLE.items()}


def device_to_joint_poses(convention: str, positions, quaternions_xyzw, offsets: DeviceOffsets | None = None
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Device poses in a client's convention -> SMPL joint world poses.

    Args:
        convention: one of :data:`CONVENTIONS`. For "world" the inputs already are
            SMPL joint world poses (the tracker CSV's) and ``offsets`` is not applied.
        positions: (...,3,3) [m] head (HMD view), left grip, right grip in the client's
            reference space.
        quaternions_xyzw: (...,3,4) their orientations, xyzw, in the client's axes
            (OpenVR: from :func:`openvr_matrix_to_pose`). Controllers must give the
            **grip** pose, never the aim/pointer pose.
        offsets: device-to-joint offsets; None = ``DEFAULT_OFFSETS["generic"]``.

    Returns:
        positions (...,3,3) [m] world and quaternions (...,3,4) **wxyz** world of the
        SMPL head, left wrist and right wrist. A quaternion of norm s gives one of
        norm s; NaN gives NaN; a zero quaternion gives a zero quaternion and a NaN
        joint position (the offset cannot be applied).
    """
    info = convention_info(convention)
    pos, quat = _poses(positions, quaternions_xyzw, "quaternions_xyzw")
    q = quat_xyzw_to_wxyz(quat)
    if convention == "world":
        return pos.copy(), q
    off = _offsets(offsets)
    device_q = quaternion_multiply_np(_PROPER_WXYZ[convention], _conjugate_by(q, info.canonical_to_local.T))
    device_p = pos @ info.to_world.T
    with np.errstate(invalid="ignore", divide="ignore"):
        joint_p = device_p + (_rotmat(device_q) @ off.translations[..., None])[..., 0]
    joint_q = quaternion_multiply_np(device_q, off._quaternions)
    return joint_p, joint_q


def joint_to_device_poses(convention: str, positions, quaternions_wxyz, offsets: DeviceOffsets | None = None
                          ) -> tuple[np.ndarray, np.ndarray]:
    """SMPL joint world poses -> device poses in a client's convention: the inverse of :func:`device_to_joint_poses`.

    Args:
        convention: one of :data:`CONVENTIONS` ("world": no offsets, only wxyz -> xyzw).
        positions: (...,3,3) [m] world positions of the SMPL head, left wrist, right wrist.
        quaternions_wxyz: (...,3,4) their world orientations, wxyz.
        offsets: device-to-joint offsets; None = ``DEFAULT_OFFSETS["generic"]``.

    Returns:
        positions (...,3,3) [m] and quaternions (...,3,4) xyzw of the HMD view pose
        and the two grip poses in the client's reference space and axes.
    """
    info = convention_info(convention)
    pos, q = _poses(positions, quaternions_wxyz, "quaternions_wxyz")
    if convention == "world":
        return pos.copy(), quat_wxyz_to_xyzw(q)
    off = _offsets(offsets)
    device_q = quaternion_multiply_np(q, quaternion_conjugate_np(off._quaternions))
    with np.errstate(invalid="ignore", divide="ignore"):
        device_p = pos - (_rotmat(device_q) @ off.translations[..., None])[..., 0]
    world_to_proper = quaternion_conjugate_np(_PROPER_WXYZ[convention])
    client_q = _conjugate_by(quaternion_multiply_np(world_to_proper, device_q), info.canonical_to_local)
    return device_p @ info.to_world, quat_wxyz_to_xyzw(client_q)


def _points(positions) -> np.ndarray:
    pos = _as_float(positions, "positions")
    if pos.ndim < 1 or pos.shape[-1] != 3:
        raise DeviceConventionError(f"positions must have shape (..., 3), got {pos.shape}")
    return pos


def position_to_convention(convention: str, positions) -> np.ndarray:
    """(...,3) [m] project-world positions -> (...,3) [m] in the client's reference axes."""
    info = convention_info(convention)
    return _points(positions) @ info.to_world  # to_world is orthogonal: its inverse is its transpose


def position_from_convention(convention: str, positions) -> np.ndarray:
    """(...,3) [m] positions in the client's reference axes -> (...,3) [m] project world."""
    info = convention_info(convention)
    return _points(positions) @ info.to_world.T


def bone_rotations(convention: str, global_rotmats) -> np.ndarray:
    """World rotation of each SMPL joint relative to the SMPL T-pose, in the client's axes.

    A T-pose avatar (all local rotations zero) facing the client's forward
    (``CONVENTION_TABLE[c].forward``: -z for openxr/webxr/openvr, +z for unity,
    -y for world, the upright ``BODY_TO_WORLD`` T-pose) gets identity for every
    joint. A client drives a humanoid rig whose bind pose is that T-pose by
    setting each bone's world rotation to ``bone_rotation * bind_rotation``.

    Args:
        convention: one of :data:`CONVENTIONS`.
        global_rotmats: (...,J,3,3) global joint rotations (body frame -> world), e.g.
            from ``fk.forward_kinematics_np``.

    Returns:
        (...,J,4) unit quaternions xyzw with w >= 0, in the client's axes; NaN where
        the input has NaN.
    """
    info = convention_info(convention)
    rot = _as_float(global_rotmats, "global_rotmats")
    if rot.ndim < 3 or rot.shape[-2:] != (3, 3):
        raise DeviceConventionError(f"global_rotmats must have shape (..., J, 3, 3), got {rot.shape}")
    body_to_client = BODY_TO_WORLD if convention == "world" else _body_to_client(info)
    rel = info.to_world.T @ rot @ body_to_client.T
    return quat_wxyz_to_xyzw(_finite_quat(rel))


def openvr_matrix_to_pose(matrix) -> tuple[np.ndarray, np.ndarray]:
    """OpenVR ``HmdMatrix34_t`` (row-major 3x4 ``[R | t]``) -> position and quaternion xyzw.

    Args:
        matrix: (...,3,4) device-to-tracking-space transforms (``TrackedDevicePose_t
            .mDeviceToAbsoluteTracking``), metres, OpenVR axes.

    Returns:
        position (...,3) [m] and quaternion (...,4) xyzw (w >= 0) in OpenVR axes. A
        rotation scaled uniformly by s > 0 gives a quaternion of norm s (the stream
        flags it); a skewed, reflected or NaN rotation block gives a NaN quaternion.
    """
    m = _as_float(matrix, "matrix")
    if m.ndim < 2 or m.shape[-2:] != (3, 4):
        raise DeviceConventionError(f"an OpenVR HmdMatrix34_t must have shape (..., 3, 4), got {m.shape}")
    block = m[..., :3]
    with np.errstate(invalid="ignore", divide="ignore"):
        det = np.linalg.det(block)
        scale = np.cbrt(det)
        unit = block / scale[..., None, None]
        err = np.abs(np.swapaxes(unit, -1, -2) @ unit - np.eye(3)).max((-1, -2))
    ok = (scale > 0) & (err <= ORTHONORMAL_TOLERANCE)  # False for NaN
    q = matrix_to_quaternion_np(np.where(ok[..., None, None], unit, np.eye(3))) * np.where(ok, scale, np.nan)[..., None]
    return m[..., 3].copy(), quat_wxyz_to_xyzw(q)


def pose_to_openvr_matrix(position, quaternion_xyzw) -> np.ndarray:
    """Position (...,3) [m] and quaternion (...,4) xyzw -> (...,3,4) ``HmdMatrix34_t`` ``[s R | t]``.

    The inverse of :func:`openvr_matrix_to_pose`: a quaternion of norm s gives a
    rotation block scaled by s; zero or NaN gives NaN.
    """
    p = _as_float(position, "position")
    q = _as_float(quaternion_xyzw, "quaternion_xyzw")
    if p.ndim < 1 or p.shape[-1] != 3 or q.shape != (*p.shape[:-1], 4):
        raise DeviceConventionError(f"position must have shape (..., 3) and quaternion_xyzw the matching (..., 4), "
                                    f"got {p.shape} and {q.shape}")
    q = quat_xyzw_to_wxyz(q)
    with np.errstate(invalid="ignore"):
        block = _rotmat(q) * np.linalg.norm(q, axis=-1)[..., None, None]
    return np.concatenate([block, p[..., None]], -1)
