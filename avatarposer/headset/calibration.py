"""Per-user calibration: floor, standing height, body scale and arm span.

A tracker capture (``TrackerSignals``: world poses of the SMPL head joint 15 and
the wrist joints 20, 21; z-up, metres) is measured, and a *template* skeleton
(the body the network was trained on) is scaled to the user:

* **standing window** -- the stillest window of ``window_seconds`` with the head
  upright (head speed, wrist speed and head tilt under ``MAX_HEAD_SPEED``,
  ``MAX_WRIST_SPEED``, ``MAX_HEAD_TILT_DEG``). A capture without one is rejected
  with :class:`CalibrationError`, whose message gives those residuals; or, with
  ``require_still=False``, its standing head is estimated from its upright head
  (``UPRIGHT_HEAD_RATIO``), for logs that start in motion.
* **floor** -- a controller lying on the floor (a wrist tracker that rests,
  still, near its lowest point and more than ``FLOOR_MIN_DROP`` below the
  standing head); else the ``floor_z`` given; else derived from a given
  ``height``; else 0 (OpenXR stage space has its floor at 0).
* **head height** -- the standing head joint height above the floor, or
  ``HEAD_JOINT_FRACTION * height`` when the user's height (stature) is given.
* **skeleton** -- :func:`scale_skeleton`: the template scaled uniformly so that
  standing, its head joint is at the user's head height (people stand
  ``STANDING_HEAD_RATIO`` lower than the T-pose rest), then the arm chains
  scaled to the arm span measured in a T- or A-pose, when the capture holds one.
* **body scale** -- user rest head height / template rest head height, the
  factor by which the network's inputs are divided so it sees its training body.

Heights are measured to the *sole*: ``sole_clearance`` below the lowest foot
joint of the rest skeleton (SMPL's toe joint sits above the sole of the foot).

:func:`fit_body` and :func:`refit_calibration` refit that skeleton once the network has
posed the log (``pipeline.predict_from_trackers``): scaled so the posed soles meet the floor
where a foot stands (a stoop or bent knees the standing ratio does not know), and, without a
T- or A-pose, the arms sized where the network holds them straight.

A :class:`Calibration` is saved as JSON (``Calibration.save`` / ``load``). Elsewhere: the device-to-joint
offsets from a T-pose of device poses (``headset/offsets.py``), and the same estimator run on ground-truth
mocap, for evaluation and the training body's reference (``evaluate/ground_truth.py``).
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..atomic import json_text, write_text
from ..geometry.heading import facing_rotations_np
from ..geometry.rotations import geodesic_angle_np
from ..geometry.skeleton import (ARM_CHAINS, ARM_SCALE_RANGE, BODY_TO_WORLD, HEAD, LEFT_WRIST, MAX_POSITION,
                                 MAX_REST_COORD, NUM_JOINTS, RIGHT_WRIST, SOLE_BELOW_TOE, STANDING_HEAD_RATIO,
                                 STANDING_HEIGHT_RANGE, InputError, Skeleton, SkeletonError, check_rest_plausible,
                                 clip_text, rest_head_height, rest_joints_array, scale_arms, scale_skeleton,
                                 sole_clearance, uniform_scale)
from ..geometry.splines import true_runs

if TYPE_CHECKING:  # devices.py imports nothing from here; imported lazily so this module loads on its own
    from .devices import DeviceOffsets
    from .features import TrackerSignals
    from ..data.motion import Motion

__all__ = [
    "BodyFit", "Calibration", "CalibrationError", "arm_factor_from_reach", "calibrate", "fit_body",
    "refit_calibration",
    "rest_head_height", "scale_arms", "scale_skeleton",
    "sole_clearance",
    "STANDING_HEAD_RATIO", "HEAD_JOINT_FRACTION", "SOLE_BELOW_TOE", "MAX_HEAD_SPEED", "MAX_WRIST_SPEED",
    "MAX_HEAD_TILT_DEG", "UPRIGHT_HEAD_RATIO",
]

# ------------------------------------------------------------- constants ---
# SOLE_BELOW_TOE (skeleton.py, re-exported here): the sole of the foot below the lowest foot
# joint [m] for the neutral skeleton, scaled by the head-to-toe joint span for others; the
# MuJoCo humanoid's foot geoms (mjcf/humanoid.py) use the same value.

# STANDING_HEAD_RATIO (skeleton.py, re-exported here): standing head joint height over the T-pose rest head
# height, both above the sole (0.982, measured on the training clips; see skeleton.py).

# A capture that never stands still (``calibrate(require_still=False)``): the head height's
# UPRIGHT_PERCENTILE-th percentile over the frames with the head upright (tilt at most
# MAX_HEAD_TILT_DEG), / rest head height. Measured with ``measure_head_ratios`` on the same
# 2612 clips: median 0.9880 (10th-90th percentile 0.970-0.996); by activity
# 0.983 (walk-turn) to 0.993 (run), by style 0.966 (elderly) to 0.993 (youthful).
UPRIGHT_PERCENTILE = 90
UPRIGHT_HEAD_RATIO = 0.988

# Head joint height above the floor / stature, standing. SMPL's head joint (the skull's
# pivot on the neck) sits near chin height, 0.870 H in Drillis & Contini's segment
# proportions (Winter, Biomechanics and Motor Control of Human Movement, Fig. 4.1); placing
# the neutral skeleton's hip, knee and shoulder joints at their fractions there (0.50, 0.285,
# 0.80 H) gives it a stature of 1.69-1.75 m and a head joint at 0.87-0.90 H. Converts a
# user's height (``calibrate(height=...)``, ``--height``) into a head height, and back.
HEAD_JOINT_FRACTION = 0.88

# Standing window (speeds over SPEED_STRIDE, so tracker noise does not read as motion).
SPEED_STRIDE = 0.1  # [s] positions this far apart give a speed; 1 mm of jitter reads as 1.4 cm/s
MAX_HEAD_SPEED = 0.05  # [m/s] mean head speed; standing sway is 1-2 cm/s, slow walking 50+ cm/s
MAX_WRIST_SPEED = 0.25  # [m/s] mean speed of the faster wrist: hands may drift, not gesture
# The head joint's up axis (body +y) from vertical. Still, upright standing frames of the
# data set above have a median 19 deg and a 95th percentile 38 deg (the mocap head frame
# is not the eyes' frame); lying down or bending over reads 60-90 deg.
MAX_HEAD_TILT_DEG = 45.0
# [m] standing head joint heights accepted (a sitting user reads lower); at most that of the tallest stature
# (skeleton.STANDING_HEIGHT_RANGE).
HEAD_HEIGHT_RANGE = (0.9, round(HEAD_JOINT_FRACTION * STANDING_HEIGHT_RANGE[1], 3))

# A controller lying on the floor.
FLOOR_MAX_SPEED = 0.01  # [m/s] a resting controller moves by tracking noise only
FLOOR_MAX_ANGULAR_SPEED_DEG = 5.0  # [deg/s]
FLOOR_MIN_SECONDS = 0.5  # [s] it rests at least this long
FLOOR_MIN_DROP = 1.1  # [m] below the standing head joint: a hanging wrist is 0.6-0.9 m below it
FLOOR_NEAR_MINIMUM = 0.05  # [m] within this of that wrist's lowest point in the capture
# Height [m] of the controller's grip pose origin (the centre of the handle, OpenXR's grip
# pose) above the floor when the controller lies there: handles are 4-6 cm thick (Quest,
# Index, Vive), so about 3.5 cm, +-1.5 cm with the controller's shape and how it lies.
GRIP_HEIGHT_ON_FLOOR = 0.035

# Arm span from a T-pose (arms level) or an A-pose (arms lowered, straight).
ARM_MAX_WRIST_SPEED = 0.1  # [m/s] both wrists held still
TPOSE_MAX_ELEVATION_DEG = 15.0  # arms within this of level: a T-pose, span = wrist-to-wrist distance
APOSE_MIN_ELEVATION_DEG = -60.0  # arms lowered at most this far (below horizontal)
ARM_MAX_FORWARD_DEG = 30.0  # the arm's horizontal direction within this of the body's side axis
ARM_MIN_EXTENSION = 0.85  # shoulder-to-wrist distance / the uniformly scaled skeleton's: a straight arm
ARM_MAX_ASYMMETRY_DEG = 15.0  # left and right arm elevations within this of each other


BODY_SCALE_RANGE = (0.1, 10.0)  # a calibration's body_scale: the user is 0.1-10 times the template's size
# A calibration's fields are measured together (``calibrate``): head_height within 2-4 % of the rest skeleton's
# head height, height = head_height / HEAD_JOINT_FRACTION. A file whose fields differ by more than this
# fraction (``abs(a / b - 1)``) was damaged or edited, and is refused (Calibration.load).
FIELD_TOLERANCE = 0.2

FLOOR_SOURCES = ("controller", "given", "height", "default")
HEAD_SOURCES = ("standing", "moving", "height")
CALIBRATION_FORMAT, CALIBRATION_VERSION = "avatarposer-calibration", 1
_KEYS = ("format", "version", "floor_z", "head_height", "height", "arm_span", "body_scale", "rest_joints",
         "offsets", "residuals", "source", "floor_source", "head_source")


class CalibrationError(InputError):
    """A capture that cannot be calibrated, or a bad calibration file; the message says which and why (at most
    ``errors.MAX_MESSAGE_CHARS`` characters)."""


# ------------------------------------------------------------- skeleton ---

def _check_rest(rest_joints, what: str = "template_rest") -> np.ndarray:
    """(22,3) float rest joints, or a CalibrationError (``skeleton.rest_joints_array``'s check)."""
    try:
        return rest_joints_array(rest_joints, what)
    except SkeletonError as exc:
        raise CalibrationError(str(exc)) from None


REACH_PERCENTILE = 99  # arms must reach the controllers on all but the farthest 1 % of frames


def arm_factor_from_reach(local_rotmats: np.ndarray, trans: np.ndarray, rest_joints: np.ndarray,
                          hand_targets: np.ndarray) -> float:
    """Factor (>= 1) for the arm chains so the wrists can reach the tracked controllers.

    With no T-pose in a capture, the arm span is unknown; a user with longer arms
    than the scaled template's reaches further than its arms can. The reach needed
    is the ``REACH_PERCENTILE``-th percentile over frames of the distance from each
    predicted shoulder to its controller, over the arm's length (shoulder->elbow->wrist).

    Args:
        local_rotmats: (T,22,3,3) a predicted motion's local rotations.
        trans: (T,3) [m] its translation.
        rest_joints: (22,3) [m] its skeleton.
        hand_targets: (T,2,3) [m] the left and right wrist trackers.

    Returns:
        The factor for :func:`scale_arms`, clipped to [1, ``ARM_SCALE_RANGE[1]``].
    """
    from ..geometry.fk import forward_kinematics_np

    rest = _check_rest(rest_joints, "rest_joints")
    need = _reach_needed(forward_kinematics_np(local_rotmats, trans, rest)[0], rest, hand_targets, REACH_PERCENTILE)
    return float(np.clip(need, 1.0, ARM_SCALE_RANGE[1]))


def _reach_needed(joints: np.ndarray, rest: np.ndarray, hand_targets: np.ndarray, percentile: float) -> float:
    """The larger over both arms of the ``percentile``-th percentile over frames of the distance from the
    posed shoulder ((T,22,3) ``joints``) to its controller ((T,2,3)), over the arm's rest length."""
    shoulders = joints[:, [s for _, s, _, _ in ARM_CHAINS]]
    need = np.nanpercentile(np.linalg.norm(hand_targets - shoulders, axis=-1), percentile, axis=0)
    length = np.array([np.linalg.norm(rest[e] - rest[s]) + np.linalg.norm(rest[w] - rest[e])
                       for _, s, e, w in ARM_CHAINS])
    return float((need / length).max())


# --------------------------------------------------- the body, from the network's poses ---
# A head and two hands show the standing head's height, not how far the soles are below it for
# this user (a stoop, bent knees: STANDING_HEAD_RATIO is the median of one performer's styles,
# 0.961-0.992), nor, without a T-pose, how long the arms are. The network's poses of the log show
# both (``fit_body``; ``pipeline.predict_from_trackers`` refits the skeleton with them):
# * scale: hung from the tracked head, the posed skeleton's lowest sole meets the floor (z = 0)
#   while a foot stands on it; the median over those frames of (tracked head height) / (the pose's
#   head height above its lowest sole) scales the whole skeleton;
# * arms: where the network holds an arm (nearly) straight, the tracked wrist's distance from the
#   posed shoulder over the posed arm's shoulder-to-wrist distance is the arm's length factor; never
#   less than the arms need to reach the controllers in FIT_REACH_PERCENTILE % of the frames.
# Measured on 10 held-out Bandai clips x 11 bodies, 8 CMU and 5 DeepMimic clips (docs/calibration.md).
# Leg length from the first steps was measured too and is not used: the compass-gait estimate (step
# length^2 / 8 x the head's vertical excursion) varied 0.54-1.30 x over one performer's walking styles,
# and stance feet held still under the network's leg rotations put standing clips 7-13 % off.
FIT_STANCE_SPEED = 0.2  # [m/s] the lowest sole point moving slower (floor.STANCE_SPEED): a foot on the floor
FIT_ARM_STRAIGHT = 0.85  # posed shoulder-to-wrist distance / arm length: a (nearly) straight arm
FIT_REACH_PERCENTILE = 95  # [%] of the frames in which the fitted arms reach the controllers
FIT_MIN_FRAMES = 10  # frames needed for either estimate
FIT_MIN_HEAD_SPAN = 0.5  # poses whose head is less than this share of the rest head height above the soles
# (crouching, lying) are left out of the scale
FIT_SCALE_RANGE = (0.85, 1.15)  # the scale is clipped to this: a larger change is a wrong pose, not a body


@dataclasses.dataclass(frozen=True)
class BodyFit:
    """What a prediction's poses say of the skeleton that posed them (:func:`fit_body`).

    Attributes:
        scale: factor for the whole skeleton so that its soles meet the floor where a foot stands
            (``FIT_SCALE_RANGE``); 1.0 when fewer than ``FIT_MIN_FRAMES`` frames stand, or not asked for.
        arms: factor for both arm chains (:func:`scale_arms`) of the skeleton once scaled, from the
            straight-arm frames, at least what reaching the controllers in ``FIT_REACH_PERCENTILE`` % of
            the frames needs; or, with fewer than ``FIT_MIN_FRAMES`` straight-arm frames, the reach rule
            (:func:`arm_factor_from_reach`: the arms only lengthen).
        residuals: ``fit_scale``, ``fit_stance_frames``, ``fit_arms``, ``fit_straight_arm_frames``
            and, where the reach rule gave the arms, ``arm_factor_from_reach``.
    """

    scale: float
    arms: float
    residuals: dict[str, float]


def fit_body(local_rotmats: np.ndarray, head_positions: np.ndarray, hand_targets: np.ndarray,
             rest_joints: np.ndarray, fps: float, *, rescale: bool = True) -> BodyFit:
    """The skeleton's scale and arm length as the network's poses of a tracker log show them.

    Args:
        local_rotmats: (T,22,3,3) the network's local rotations (before arm IK).
        head_positions: (T,3) [m] the tracked head, floor at z = 0.
        hand_targets: (T,2,3) [m] the left and right wrist trackers.
        rest_joints: (22,3) [m] the skeleton the poses were predicted for (the calibration's).
        fps: [Hz] the poses' frame rate.
        rescale: measure the scale (else it is 1.0: a given calibration keeps its size); the arms
            are measured on the skeleton scaled by it.

    Returns:
        A :class:`BodyFit` (the comment above ``FIT_STANCE_SPEED`` gives the two estimates).
    """
    from ..geometry.fk import forward_kinematics_np
    from ..data.floor import sole_points

    rest = _check_rest(rest_joints, "rest_joints")
    local = np.asarray(local_rotmats, np.float64)
    head, hands = np.asarray(head_positions, np.float64), np.asarray(hand_targets, np.float64)

    def posed(skeleton: np.ndarray):  # world joints and rotations, hung from the tracked head
        trans = head - forward_kinematics_np(local, np.zeros_like(head), skeleton)[0][:, HEAD]
        return (*forward_kinematics_np(local, trans, skeleton), trans)

    scale, residuals = 1.0, {}
    if rescale:
        pos, rot, _ = posed(rest)
        soles = sole_points(pos, rot, rest)  # (T,4,3)
        frames, lowest = np.arange(len(soles)), soles[..., 2].argmin(1)
        span = pos[:, HEAD, 2] - soles[frames, lowest, 2]  # the pose's head above its lowest sole
        speed = (np.linalg.norm(np.gradient(soles[..., :2], 1.0 / fps, axis=0)[frames, lowest], axis=-1)
                 if len(soles) > 1 else np.zeros(len(soles)))
        standing = ((speed < FIT_STANCE_SPEED) & (span > FIT_MIN_HEAD_SPAN * rest_head_height(rest))
                    & np.isfinite(head[:, 2]))
        if standing.sum() >= FIT_MIN_FRAMES:
            scale = float(np.clip(np.median(head[standing, 2] / span[standing]), *FIT_SCALE_RANGE))
        residuals.update(fit_scale=scale, fit_stance_frames=float(standing.sum()))

    rest = rest * scale
    pos, _, trans = posed(rest)
    ratios = []
    for (_, shoulder, elbow, wrist), k in zip(ARM_CHAINS, (0, 1)):
        length = np.linalg.norm(rest[elbow] - rest[shoulder]) + np.linalg.norm(rest[wrist] - rest[elbow])
        reach = np.linalg.norm(pos[:, wrist] - pos[:, shoulder], axis=-1)
        tracked = np.linalg.norm(hands[:, k] - pos[:, shoulder], axis=-1)
        straight = (reach >= FIT_ARM_STRAIGHT * length) & np.isfinite(tracked)
        ratios.append(tracked[straight] / reach[straight])
    ratios = np.concatenate(ratios)
    residuals["fit_straight_arm_frames"] = float(len(ratios))
    if len(ratios) >= FIT_MIN_FRAMES:
        reach = _reach_needed(pos, rest, hands, FIT_REACH_PERCENTILE)
        arms = float(np.clip(max(np.median(ratios), reach), *ARM_SCALE_RANGE))
    else:  # never straight (bent-elbow runs): the arms only lengthen, until they reach
        arms = arm_factor_from_reach(local, trans, rest, hands)
        residuals["arm_factor_from_reach"] = arms
    residuals["fit_arms"] = arms
    return BodyFit(scale, arms, residuals)


def refit_calibration(calibration: "Calibration", fit: BodyFit) -> "Calibration":
    """``calibration`` with its skeleton refitted by a :class:`BodyFit` of a prediction on its rest joints.

    The whole skeleton takes ``fit.scale``, and ``body_scale`` with it (``head_height``, ``height`` and
    ``floor_z`` stay as measured); then the arm chains take ``fit.arms`` when the calibration has no
    arm span (no T- or A-pose measured them). The fit's residuals are added.
    """
    rest = calibration.rest_joints * fit.scale
    if calibration.arm_span is None:
        rest = scale_arms(rest, fit.arms)
    return dataclasses.replace(calibration, rest_joints=rest, body_scale=calibration.body_scale * fit.scale,
                               residuals={**calibration.residuals, **fit.residuals})


# ------------------------------------------------------------ calibration ---

@dataclasses.dataclass
class Calibration:
    """A user's calibration.

    Attributes:
        floor_z: [m] world height of the floor.
        head_height: [m] standing head joint height above the floor.
        height: [m] standing height (stature) estimate, ``head_height / HEAD_JOINT_FRACTION``.
        arm_span: [m] T-pose wrist-to-wrist distance, or None when not measured.
        body_scale: the user's rest head height / the template's (network inputs are divided by it).
        rest_joints: (22,3) [m] the user's skeleton, SMPL body frame.
        offsets: device-to-joint offsets (``avatarposer.headset.devices.DeviceOffsets``), or None.
        residuals: measurement residuals by name, units in the name (``head_speed_m_s``, ...).
        source: what was measured (a log path, "stream", ...).
        floor_source: how the floor was found, one of ``FLOOR_SOURCES``.
        head_source: how the head height was found, one of ``HEAD_SOURCES``: a still
            standing window, a moving capture's upright head, or the given height.
    """

    floor_z: float
    head_height: float
    height: float
    arm_span: float | None
    body_scale: float
    rest_joints: np.ndarray
    offsets: "DeviceOffsets | None" = None
    residuals: dict[str, float] = dataclasses.field(default_factory=dict)
    source: str = ""
    floor_source: str = "default"
    head_source: str = "standing"

    def __post_init__(self):
        self._validate("Calibration")

    def _validate(self, where: str) -> None:
        for name in ("floor_z", "head_height", "height", "body_scale", "arm_span"):
            value = getattr(self, name)
            if value is None and name == "arm_span":
                continue
            if not _is_real(value):
                raise CalibrationError(f"{where}: {name} must be a number, got {_quote(value)}")
            try:
                value = float(value)
            except OverflowError:  # an integer of hundreds of digits
                value = math.inf
            if not math.isfinite(value):
                raise CalibrationError(f"{where}: {name} is {value}, not a finite number")
            if name != "floor_z" and value <= 0:
                raise CalibrationError(f"{where}: {name} must be > 0, got {value}")
            low, high = {"floor_z": (-MAX_POSITION, MAX_POSITION),
                         "body_scale": BODY_SCALE_RANGE}.get(name, (0.0, MAX_REST_COORD))
            if not low <= value <= high:
                raise CalibrationError(f"{where}: {name} is {value:g}, outside [{low:g}, {high:g}]"
                                       f"{'' if name == 'body_scale' else ' m'}")
            setattr(self, name, value)
        rest = np.asarray(self.rest_joints, dtype=np.float64) if _is_numeric(self.rest_joints) else None
        if rest is None or rest.shape != (NUM_JOINTS, 3):
            shape = None if rest is None else rest.shape
            raise CalibrationError(f"{where}: rest_joints must be 22 rows of 3 numbers [m], got shape {shape}")
        if not np.isfinite(rest).all():
            raise CalibrationError(f"{where}: rest_joints contain NaN or inf (row {int(np.argwhere(~np.isfinite(rest))[0][0])})")
        if np.abs(rest).max() > MAX_REST_COORD:
            raise CalibrationError(f"{where}: rest_joints beyond {MAX_REST_COORD:g} m "
                                   f"(row {int(np.argwhere(np.abs(rest) > MAX_REST_COORD)[0][0])}); metres, body frame")
        self.rest_joints = rest
        if not isinstance(self.residuals, dict):
            raise CalibrationError(f"{where}: residuals must be an object of name: number, got "
                                   f"{_quote(self.residuals)}")
        for key, value in self.residuals.items():
            if not (isinstance(key, str) and _is_real(value) and abs(value) <= _FLOAT_MAX):
                raise CalibrationError(f"{where}: residual {_quote(key)} must be a finite number, got {_quote(value)}")
        self.residuals = {k: float(v) for k, v in self.residuals.items()}
        if not isinstance(self.source, str):
            raise CalibrationError(f"{where}: source must be a string, got {_quote(self.source)}")
        if self.floor_source not in FLOOR_SOURCES:
            raise CalibrationError(f"{where}: floor_source must be one of {', '.join(FLOOR_SOURCES)}, "
                                   f"got {_quote(self.floor_source)}")
        if self.head_source not in HEAD_SOURCES:
            raise CalibrationError(f"{where}: head_source must be one of {', '.join(HEAD_SOURCES)}, "
                                   f"got {_quote(self.head_source)}")
        if self.offsets is not None and not hasattr(self.offsets, "to_dict"):
            raise CalibrationError(f"{where}: offsets must be a DeviceOffsets or None, got {type(self.offsets).__name__}")
        self._check_agreement(where)

    def _check_agreement(self, where: str) -> None:
        """The rest skeleton is a plausible body and the fields agree with it and with each other
        (``FIELD_TOLERANCE``): head_height, height and arm_span with the rest joints, body_scale with a
        plausible template. Raises :class:`CalibrationError` naming ``where``."""
        check_rest_plausible(self.rest_joints, f"{where}: rest_joints", error=CalibrationError)
        rest = self.rest_joints
        low, high = STANDING_HEIGHT_RANGE
        if not low <= self.height <= high:
            raise CalibrationError(f"{where}: height is {self.height:g} m, outside {low:g}-{high:g} m")
        span = float(np.linalg.norm(rest[LEFT_WRIST] - rest[RIGHT_WRIST]))
        pairs = [("head_height", self.head_height, "the rest joints' head height", rest_head_height(rest)),
                 ("height", self.height * HEAD_JOINT_FRACTION, "the rest joints' head height", rest_head_height(rest)),
                 ("height", self.height * HEAD_JOINT_FRACTION, "head_height", self.head_height)]
        if self.arm_span is not None:
            pairs.append(("arm_span", self.arm_span, "the rest joints' wrist-to-wrist span", span))
        for name, value, other, expected in pairs:
            if abs(expected / value - 1) > FIELD_TOLERANCE:
                shown = (f"height {self.height:.3f} m (head joint at {HEAD_JOINT_FRACTION:g} of it: {value:.3f} m)"
                         if name == "height" else f"{name} {value:.3f} m")
                raise CalibrationError(f"{where}: {shown} disagrees with {other}, {expected:.3f} m (more than "
                                       f"{FIELD_TOLERANCE:.0%} apart); a calibration's fields are measured together")
        template = Skeleton(rest).height / self.body_scale
        if not low <= template <= high:
            raise CalibrationError(f"{where}: body_scale {self.body_scale:g} disagrees with rest_joints: the template "
                                   f"body it implies (rest joints / body_scale) is {template:.3g} m tall, outside "
                                   f"{low:g}-{high:g} m")

    @property
    def skeleton(self):
        """The user's :class:`~avatarposer.geometry.skeleton.Skeleton`."""
        return Skeleton(self.rest_joints, f"calibration:{self.source}" if self.source else "calibration")

    def to_dict(self) -> dict:
        """JSON-safe dict (lists and numbers), as :meth:`save` writes it."""
        return {
            "format": CALIBRATION_FORMAT, "version": CALIBRATION_VERSION,
            "floor_z": self.floor_z, "head_height": self.head_height, "height": self.height,
            "arm_span": self.arm_span, "body_scale": self.body_scale,
            "rest_joints": self.rest_joints.tolist(),
            "offsets": None if self.offsets is None else self.offsets.to_dict(),
            "residuals": dict(self.residuals), "source": self.source, "floor_source": self.floor_source,
            "head_source": self.head_source,
        }

    @classmethod
    def from_dict(cls, d, where: str = "calibration") -> "Calibration":
        """Inverse of :meth:`to_dict`; raises :class:`CalibrationError` naming ``where`` and the problem."""
        if not isinstance(d, dict):
            raise CalibrationError(f"{where}: a calibration must be a JSON object, got {type(d).__name__}")
        if d.get("format") != CALIBRATION_FORMAT:
            raise CalibrationError(f"{where}: not a calibration file (format {d.get('format')!r}, "
                                   f"expected {CALIBRATION_FORMAT!r})")
        if d.get("version") != CALIBRATION_VERSION:
            raise CalibrationError(f"{where}: calibration version {d.get('version')!r} is not supported "
                                   f"(this version reads {CALIBRATION_VERSION})")
        missing = [k for k in _KEYS if k not in d]
        unknown = sorted(set(d) - set(_KEYS))
        if missing or unknown:
            problems = [f"{what} keys {keys}" for what, keys in (("missing", missing), ("unknown", unknown)) if keys]
            raise CalibrationError(f"{where}: {' and '.join(problems)}; a calibration has exactly {', '.join(_KEYS)}")
        offsets = d["offsets"]
        if offsets is not None:
            from .devices import DeviceOffsets

            try:
                offsets = DeviceOffsets.from_dict(offsets, f"{where}: offsets")
            except ValueError as exc:  # DeviceOffsetsError, its message already names where
                raise CalibrationError(str(exc)) from None
            except OverflowError as exc:  # an integer of hundreds of digits
                raise CalibrationError(f"{where}: offsets: a number out of range ({exc})") from None
        fields = {k: d[k] for k in _KEYS if k not in ("format", "version", "offsets")}
        calib = cls.__new__(cls)
        for k, v in fields.items():
            setattr(calib, k, v)
        calib.offsets = offsets
        calib._validate(where)
        return calib

    def save(self, path: str | os.PathLike) -> Path:
        """Write the calibration as JSON to ``path``, atomically; returns the path."""
        path = Path(path)
        write_text(path, json_text(self.to_dict()) + "\n")  # strict: a NaN is refused, not nulled
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Calibration":
        """Read a calibration JSON file; raises :class:`CalibrationError` naming the file and the problem."""
        path = Path(path)
        if not path.is_file():
            raise CalibrationError(f"{path}: no such calibration file")
        try:
            d = json.loads(path.read_bytes().decode("utf-8"))
        except UnicodeDecodeError as exc:
            raise CalibrationError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
        except json.JSONDecodeError as exc:
            raise CalibrationError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})") from None
        except ValueError as exc:  # an integer beyond Python's digit limit
            raise CalibrationError(f"{path}: not a calibration ({exc})") from None
        except RecursionError:
            raise CalibrationError(f"{path}: JSON nested too deeply; not a calibration") from None
        return cls.from_dict(d, str(path))


_FLOAT_MAX = float(np.finfo(np.float64).max)


def _quote(value) -> str:
    """A value read from a calibration file for a message: its ``repr``, at most about 60 characters."""
    try:
        return clip_text(repr(value), 60)
    except ValueError:  # an integer beyond Python's digit limit for printing
        return f"a {type(value).__name__} too long to print"


def _is_real(value) -> bool:
    """True for a real number (Python or numpy int or float, not a bool)."""
    return isinstance(value, (int, float, np.floating, np.integer)) and not isinstance(value, bool)


def _is_numeric(value) -> bool:
    """True for a (nested) list/array of real numbers (no strings, bools or None)."""
    try:
        arr = np.asarray(value)
    except (ValueError, TypeError):  # ragged nesting
        return False
    return arr.dtype.kind in "iuf"


# -------------------------------------------------------------- measuring ---

def stride_speed(positions: np.ndarray, times: np.ndarray, rotations: np.ndarray | None = None):
    """Speed [m/s] (and angular speed [deg/s]) of each frame over ``SPEED_STRIDE``.

    Args:
        positions: (T,...,3) [m]; rotations: (T,...,3,3) or None; times: (T,) [s].

    Returns:
        (T,...) speed from frame t to the first frame at least ``SPEED_STRIDE`` later
        (NaN where there is none), and the angular speed likewise (or None).
    """
    n = len(times)
    later = _stride_ends(times)
    valid = later < n
    later = np.minimum(later, n - 1)
    dt = np.where(valid, times[later] - times, np.nan).reshape(n, *([1] * (positions.ndim - 2)))
    speed = np.linalg.norm(positions[later] - positions, axis=-1) / dt
    angular = None
    if rotations is not None:
        angular = np.degrees(geodesic_angle_np(rotations[later], rotations)) / dt
    return speed, angular


def _stride_ends(times: np.ndarray) -> np.ndarray:
    """(T,) index of the first frame at least ``SPEED_STRIDE`` after each of (T,) ``times`` [s] (T where none)."""
    return np.searchsorted(times, times + SPEED_STRIDE - 1e-9)


def tilt_deg(rotations: np.ndarray) -> np.ndarray:
    """(...) angle [deg] of a joint's up axis (body +y, column 1 of (...,3,3)) from world +z."""
    return np.degrees(np.arccos(np.clip(rotations[..., 2, 1], -1.0, 1.0)))


def _body_frames(head_rotations: np.ndarray, head_positions: np.ndarray) -> np.ndarray:
    """(T,3,3) upright body frame (body -> world) facing the head's heading (:mod:`avatarposer.geometry.heading`)."""
    return facing_rotations_np(head_rotations) @ BODY_TO_WORLD


@dataclasses.dataclass
class _Window:
    start: int
    stop: int
    time: float  # [s] start
    head_speed: float
    wrist_speed: float
    tilt_deg: float


def _windows(times: np.ndarray, seconds: float, head_speed, wrist_speed, tilt) -> list[_Window]:
    """Windows of ``seconds`` starting every ~``seconds / 10``, with their mean speeds and tilt.

    A window with a NaN tilt (the head lost) is left out; NaN speeds (a wrist lost
    for a few frames) are left out of the means.
    """
    n = len(times)
    ends = np.searchsorted(times, times + seconds, side="right")
    step = max(1, int(round(seconds / 10 * n / max(times[-1] - times[0], 1e-9))))
    stride_ends = _stride_ends(times)
    out = []
    for i in range(0, n, step):
        stop = ends[i]
        if times[stop - 1] - times[i] < 0.9 * seconds:  # the end, or a gap in the capture
            if stop == n:
                break
            continue
        hs, ws = head_speed[i:stop], wrist_speed[i:stop]
        keep = np.isfinite(hs) & np.isfinite(ws)
        # Only speeds measured inside the window count (a stride crossing its end does not).
        keep &= stride_ends[i:stop] < stop
        if keep.sum() < 2 or not np.isfinite(tilt[i:stop]).all():
            continue
        out.append(_Window(i, stop, float(times[i]), float(hs[keep].mean()), float(ws[keep].mean()),
                           float(tilt[i:stop].mean())))
    return out


def _residual_text(res: dict[str, float]) -> str:
    return ", ".join(f"{k} {v:.3g}" for k, v in res.items())


def calibrate(signals: "TrackerSignals", template_rest: np.ndarray, *, floor_z: float | None = None,
              height: float | None = None, window_seconds: float = 1.0, search_seconds: float | None = None,
              max_head_speed: float = MAX_HEAD_SPEED, max_wrist_speed: float = MAX_WRIST_SPEED,
              require_still: bool = True, offsets: "DeviceOffsets | None" = None,
              source: str = "tracker signals", template_head_height: float | None = None) -> Calibration:
    """Measure a user from a tracker capture and scale ``template_rest`` to them.

    Args:
        signals: world poses (z-up, metres) of the head (15) and wrist (20, 21)
            joints, any rate (``signals.times`` when set, else ``fps``).
        template_rest: (22,3) [m] the template skeleton (the network's training body).
        floor_z: [m] the floor's world height when known; a controller lying on the
            floor in the capture takes precedence.
        height: [m] the user's height (stature), when known: the head height is then
            ``HEAD_JOINT_FRACTION * height``, and without another floor the floor is
            the standing head minus that.
        window_seconds: [s] length of the still windows (standing, T-/A-pose).
        search_seconds: [s] search only the capture's first seconds; None: all of it.
        max_head_speed, max_wrist_speed: [m/s] limits of the standing window's mean
            head speed and the faster wrist's mean speed.
        require_still: reject a capture without a still standing window (the
            default). False: estimate the standing head from the capture's upright
            head instead (its ``UPRIGHT_PERCENTILE``-th percentile height, scaled by
            ``STANDING_HEAD_RATIO / UPRIGHT_HEAD_RATIO``; ``head_source`` "moving"):
            for logs that start in motion, about 1-2 % less accurate.
        offsets: the device-to-joint offsets that made these joint poses, or None;
            they locate a floor-resting controller's grip and are kept in the result.
        source: names the capture in messages and in ``Calibration.source``.
        template_head_height: [m] the template body's standing head height as this
            function measures it on the template's own data
            (``Predictor.training_head_height``); then ``body_scale`` is exactly the
            ratio the network's inputs need. None: from ``STANDING_HEAD_RATIO``.

    Returns:
        A :class:`Calibration` with residuals ``head_speed_m_s``, ``wrist_speed_m_s``,
        ``head_tilt_deg``, ``window_start_s`` (of the stillest window) and, when
        measured, the floor's (``floor_*``), the height's (``height_mismatch_m``), the
        arms' (``arm_*``) and a moving capture's ``upright_fraction``.

    Raises:
        CalibrationError: no still, upright window with ``require_still`` (the message
            gives the stillest window's residuals and the limits), a head height outside
            ``HEAD_HEIGHT_RANGE``, or an implausible arm span.
    """
    rest = _check_rest(template_rest)
    try:
        head_i, left_i, right_i = signals.index(HEAD, LEFT_WRIST, RIGHT_WRIST)
    except ValueError as exc:
        raise CalibrationError(f"calibration needs trackers on the head and both wrists: {exc}") from None
    if height is not None and not (np.isfinite(height) and height > 0):
        raise CalibrationError(f"{source}: height must be a positive number of metres, got {height}")
    if floor_z is not None and not np.isfinite(floor_z):
        raise CalibrationError(f"{source}: floor_z must be a finite number of metres, got {floor_z}")
    if search_seconds is not None and not search_seconds > 0:
        raise CalibrationError(f"{source}: search_seconds must be > 0 or None, got {search_seconds}")
    times = signals.frame_times()
    n = len(times) if search_seconds is None else int(np.searchsorted(times, times[0] + search_seconds, "right"))
    times, pos, rot = times[:n], signals.positions[:n], signals.rotations[:n]
    if not window_seconds > 0:
        raise CalibrationError(f"{source}: window_seconds must be > 0, got {window_seconds}")
    if len(times) < 2 or times[-1] - times[0] < 0.9 * window_seconds:
        raise CalibrationError(f"{source}: the capture searched is {times[-1] - times[0]:.2f} s long; "
                               f"calibration needs at least one {window_seconds:g} s window")
    speed, angular = stride_speed(pos, times, rot)  # (T,K)
    head_speed, wrist_speed = speed[:, head_i], np.maximum(speed[:, left_i], speed[:, right_i])
    tilt = tilt_deg(rot[:, head_i])

    # Standing: the stillest upright window.
    windows = _windows(times, window_seconds, head_speed, wrist_speed, tilt)
    if not windows:
        raise CalibrationError(f"{source}: no {window_seconds:g} s window with every tracker present")

    def score(w: _Window) -> float:
        return max(w.head_speed / max_head_speed, w.wrist_speed / max_wrist_speed, w.tilt_deg / MAX_HEAD_TILT_DEG)

    best = min(windows, key=score)
    residuals = {"head_speed_m_s": best.head_speed, "wrist_speed_m_s": best.wrist_speed,
                 "head_tilt_deg": best.tilt_deg, "window_start_s": best.time}
    if score(best) <= 1:  # the standing head, as it is
        head_source, head_z, to_standing = "standing", float(np.median(pos[best.start:best.stop, head_i, 2])), 1.0
    else:
        span = "" if search_seconds is None else f" in the first {search_seconds:g} s"
        moving = (f"{source}: the capture never stands still{span}: the stillest {window_seconds:g} s window "
                  f"(at {best.time:.2f} s) has head speed {best.head_speed:.3f} m/s (max {max_head_speed:g}), "
                  f"wrist speed {best.wrist_speed:.3f} m/s (max {max_wrist_speed:g}), head tilt {best.tilt_deg:.1f} "
                  f"deg (max {MAX_HEAD_TILT_DEG:g})")
        upright = (tilt <= MAX_HEAD_TILT_DEG) & np.isfinite(pos[:, head_i, 2])
        if require_still or not upright.any():
            hint = f"stand upright and still for {window_seconds:g} s" if require_still else "the head is never upright"
            raise CalibrationError(f"{moving}; {hint}")
        # A high percentile of the upright head stands for the standing head (UPRIGHT_HEAD_RATIO).
        head_source, head_z = "moving", float(np.percentile(pos[upright, head_i, 2], UPRIGHT_PERCENTILE))
        to_standing = STANDING_HEAD_RATIO / UPRIGHT_HEAD_RATIO
        residuals["upright_fraction"] = float(upright.mean())

    # Floor. head_z - floor is the head height in the measured frames; times to_standing, standing.
    floor_source = "default"
    floor = _floor_from_controller(times, pos, rot, speed, angular, (left_i, right_i), head_z, offsets, residuals)
    if floor is not None:
        floor_source = "controller"
        if floor_z is not None:
            residuals["floor_vs_given_m"] = floor - float(floor_z)
    elif floor_z is not None:
        floor, floor_source = float(floor_z), "given"
    elif height is not None:
        floor, floor_source = head_z - HEAD_JOINT_FRACTION * float(height) / to_standing, "height"
    else:
        floor = 0.0

    if height is not None:
        head_height, head_source = HEAD_JOINT_FRACTION * float(height), "height"
        if floor_source != "height":
            residuals["height_mismatch_m"] = (head_z - floor) * to_standing - head_height
    else:
        head_height = (head_z - floor) * to_standing
    if not HEAD_HEIGHT_RANGE[0] <= head_height <= HEAD_HEIGHT_RANGE[1]:
        raise CalibrationError(
            f"{source}: the standing head is {head_height:.3f} m above the floor at z = {floor:.3f} m "
            f"({floor_source}), outside {HEAD_HEIGHT_RANGE[0]}-{HEAD_HEIGHT_RANGE[1]} m: is the user sitting or "
            f"crouching, or is the floor elsewhere? give the floor height or the user's height")
    try:
        scale = uniform_scale(rest, head_height, template_head_height)
    except SkeletonError as exc:  # a bad template_head_height
        raise CalibrationError(f"{source}: {exc}") from None

    arm_span = _arm_span(times, pos, rot, head_speed, wrist_speed, (head_i, left_i, right_i), rest * scale,
                         window_seconds, max_head_speed, residuals)
    try:
        user_rest = scale_skeleton(rest, head_height, arm_span, template_head_height)
    except SkeletonError as exc:  # an implausible span
        raise CalibrationError(f"{source}: {exc}") from None
    if arm_span is not None:
        residuals["arm_span_fit_m"] = float(np.linalg.norm(user_rest[LEFT_WRIST] - user_rest[RIGHT_WRIST]) - arm_span)
    return Calibration(floor_z=floor, head_height=head_height, height=head_height / HEAD_JOINT_FRACTION,
                       arm_span=arm_span, body_scale=rest_head_height(user_rest) / rest_head_height(rest),
                       rest_joints=user_rest, offsets=offsets, residuals=residuals, source=source,
                       floor_source=floor_source, head_source=head_source)


def _floor_from_controller(times, pos, rot, speed, angular, wrists, head_z, offsets, residuals) -> float | None:
    """Floor z [m] from a controller resting on the floor, or None; adds ``floor_*`` residuals."""
    found = []
    for k, name in zip(wrists, ("left_wrist", "right_wrist")):
        grip = pos[:, k]
        if offsets is not None:  # undo the wrist offset: grip = p_wrist - R_grip t, R_grip = R_wrist rot^T
            off = getattr(offsets, name)
            grip = grip - rot[:, k] @ np.asarray(off.rotation).T @ np.asarray(off.translation)
        z = grip[:, 2]
        lowest = np.nanmin(z)
        resting = ((speed[:, k] < FLOOR_MAX_SPEED) & (angular[:, k] < FLOOR_MAX_ANGULAR_SPEED_DEG)
                   & (z <= lowest + FLOOR_NEAR_MINIMUM) & (head_z - z >= FLOOR_MIN_DROP))
        for start, stop in true_runs(resting):
            # A run's last frame's speed reaches SPEED_STRIDE past it, so the run lasts that much longer.
            if times[stop - 1] - times[start] + SPEED_STRIDE >= FLOOR_MIN_SECONDS:
                found.append((z[start:stop], speed[start:stop, k]))
    if not found:
        return None
    z = np.concatenate([f[0] for f in found])
    residuals["floor_controller_speed_m_s"] = float(np.concatenate([f[1] for f in found]).mean())
    residuals["floor_spread_m"] = float(np.ptp([np.median(f[0]) for f in found]))
    return float(np.median(z)) - GRIP_HEIGHT_ON_FLOOR


def _arm_span(times, pos, rot, head_speed, wrist_speed, trackers, rest, window_seconds, max_head_speed,
              residuals) -> float | None:
    """T-pose or A-pose arm span [m] of the stillest such window, or None; adds ``arm_*`` residuals.

    ``rest`` is the template uniformly scaled to the user; its shoulders, hung from
    the tracked head in the head's heading frame, give the arms' angles.
    """
    head_i, left_i, right_i = trackers
    body = _body_frames(rot[:, head_i], pos[:, head_i])  # (T,3,3)
    arms = []  # per side: wrist world (T,3), shoulder world (T,3), arm in body axes (T,3)
    for (_, shoulder, _, wrist), k in zip(ARM_CHAINS, (left_i, right_i)):
        s = pos[:, head_i] + body @ (rest[shoulder] - rest[HEAD])
        arms.append((pos[:, k], s, np.einsum("tji,tj->ti", body, pos[:, k] - s)))
    side = np.array([1.0, -1.0])  # the left arm points to body +x, the right to -x
    lateral = np.stack([a[2][:, 0] for a in arms], 1) * side  # (T,2)
    forward = np.stack([a[2][:, 2] for a in arms], 1)
    reach = np.stack([np.linalg.norm(a[2], axis=-1) for a in arms], 1)
    elevation = np.degrees(np.arcsin(np.clip(np.stack([a[2][:, 1] for a in arms], 1) / reach, -1, 1)))
    rest_reach = np.array([np.linalg.norm(rest[w] - rest[s]) for _, s, _, w in ARM_CHAINS])
    ok = ((lateral > 0) & (np.degrees(np.arctan2(np.abs(forward), lateral)) <= ARM_MAX_FORWARD_DEG)
          & (elevation >= APOSE_MIN_ELEVATION_DEG) & (elevation <= TPOSE_MAX_ELEVATION_DEG)
          & (reach >= ARM_MIN_EXTENSION * rest_reach)).all(1)
    ok &= np.abs(elevation[:, 0] - elevation[:, 1]) <= ARM_MAX_ASYMMETRY_DEG
    candidates = [w for w in _windows(times, window_seconds, head_speed, wrist_speed, np.zeros(len(times)))
                  if ok[w.start:w.stop].all() and w.head_speed <= max_head_speed and w.wrist_speed <= ARM_MAX_WRIST_SPEED]
    if not candidates:
        return None
    # A T-pose needs no shoulder estimate: take the stillest one, else the stillest A-pose.
    level = [w for w in candidates if (np.abs(elevation[w.start:w.stop]) <= TPOSE_MAX_ELEVATION_DEG).all()]
    w = min(level or candidates, key=lambda w: max(w.head_speed / max_head_speed, w.wrist_speed / ARM_MAX_WRIST_SPEED))
    sl = slice(w.start, w.stop)
    elev = float(elevation[sl].mean())
    if level:  # T-pose: the wrists' distance itself
        span = float(np.median(np.linalg.norm(arms[0][0][sl] - arms[1][0][sl], axis=-1)))
    else:  # A-pose: each arm raised to the skeleton's T-pose direction about its shoulder, keeping its reach
        tpose = [a[1][sl] + (body[sl] @ (rest[wr] - rest[sh])) * (reach[sl, i] / rest_reach[i])[:, None]
                 for i, (a, (_, sh, _, wr)) in enumerate(zip(arms, ARM_CHAINS))]
        span = float(np.median(np.linalg.norm(tpose[0] - tpose[1], axis=-1)))
    residuals.update({"arm_elevation_deg": elev, "arm_asymmetry_m": float(np.abs(reach[sl, 0] - reach[sl, 1]).mean()),
                      "arm_window_start_s": w.time, "arm_wrist_speed_m_s": w.wrist_speed})
    return span
