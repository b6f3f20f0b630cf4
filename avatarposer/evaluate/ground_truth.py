"""Ground-truth body measures: what the calibration estimator reads on clean mocap, for evaluation and training.

* :func:`true_body_scale`: a known skeleton's ``body_scale`` (its rest head height over a predictor's
  training body's), for evaluating with the true size.
* :func:`measure_standing_head_height`: the training body's standing head height, measured by
  ``headset.calibration.calibrate`` itself (``Predictor.training_head_height``).
* :func:`measure_head_ratios`: the standing and upright head-height ratios behind
  ``calibration.STANDING_HEAD_RATIO`` and ``UPRIGHT_HEAD_RATIO``.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, Iterable

import numpy as np

from ..geometry.skeleton import FOOT_JOINTS, HEAD, LEFT_WRIST, RIGHT_WRIST, sole_clearance
from ..headset.calibration import (MAX_HEAD_TILT_DEG, UPRIGHT_PERCENTILE, CalibrationError, calibrate, rest_head_height,
                                   stride_speed, tilt_deg)
from ..headset.features import TrackerSignals

if TYPE_CHECKING:
    from ..data.motion import Motion

_STAND_HEAD_SPEED, _STAND_WRIST_SPEED = 0.05, 0.15  # [m/s]
_STAND_TRUNK_TILT_DEG = 10.0  # pelvis -> neck from vertical
_STAND_FEET_LIFT = 0.03  # [m] toes and ankles within this of their height standing flat
_STAND_PELVIS_FRACTION = 0.85  # pelvis above this share of its rest height above the sole
_STAND_MIN_FRAMES = 10


def true_body_scale(predictor, rest_joints: np.ndarray) -> float:
    """``body_scale`` of a known skeleton (22,3): its rest head height over the predictor's training body's."""
    return rest_head_height(rest_joints) / rest_head_height(predictor.training_rest_joints)


def measure_standing_head_height(motions: Iterable["Motion"], seconds: float = 3.0) -> float:
    """[m] median standing head height that :func:`calibrate` measures on the first ``seconds`` of each motion.

    The training body's reference for ``body_scale`` (``Predictor.training_head_height``): measured
    with the same estimator a user's log goes through, on the same world (z = 0) the network saw.
    """
    heights = []
    for motion in motions:
        clip = motion.slice(0, min(motion.num_frames, max(2, int(seconds * motion.fps))))
        try:
            heights.append(calibrate(TrackerSignals.from_motion(clip), clip.rest_joints, require_still=False).head_height)
        except CalibrationError:  # never upright, or sitting: not a standing reference
            continue
    if not heights:
        raise CalibrationError("no motion gives a standing head height")
    return float(np.median(heights))


def measure_head_ratios(motions: Iterable["Motion"]) -> np.ndarray:
    """Per clip, head joint height above the floor / rest head height (:func:`rest_head_height`).

    The floor of each clip is its lowest foot joint over the clip minus
    :func:`sole_clearance`. Two statistics per clip:

    * standing: the median over its still, upright standing frames: the head moves
      under 5 cm/s and the wrists under 15 cm/s (over ``SPEED_STRIDE``), the
      pelvis-to-neck line is within 10 deg of vertical, every foot joint is within
      3 cm of its standing-flat height, and the pelvis is above 85 % of its rest
      height; NaN for a clip with fewer than 10 such frames. ``STANDING_HEAD_RATIO``
      is its median over the training clips.
    * upright: the 90th percentile over every frame whose head is upright (tilt at
      most ``MAX_HEAD_TILT_DEG``), whatever the body does: what trackers alone show
      of a moving capture. ``UPRIGHT_HEAD_RATIO`` is its median.

    Args:
        motions: SMPL-22 motions (z-up world).

    Returns:
        (N,2) ratios, columns standing and upright.
    """
    out = []
    for motion in motions:
        pos, rot = motion.forward_kinematics()
        rest = motion.rest_joints
        clearance = sole_clearance(rest)
        feet = list(FOOT_JOINTS)
        rest_sole = rest[feet, 1].min() - clearance
        floor = pos[:, feet, 2].min() - clearance
        speed, _ = stride_speed(pos, np.arange(len(pos)) / motion.fps)
        trunk = pos[:, 12] - pos[:, 0]
        trunk_tilt = np.degrees(np.arccos(np.clip(trunk[:, 2] / np.linalg.norm(trunk, axis=-1), -1, 1)))
        flat = rest[feet, 1] - rest_sole  # each foot joint's height standing flat
        still = ((speed[:, HEAD] < _STAND_HEAD_SPEED) & (speed[:, [LEFT_WRIST, RIGHT_WRIST]].max(1) < _STAND_WRIST_SPEED)
                 & (trunk_tilt < _STAND_TRUNK_TILT_DEG)
                 & (pos[:, feet, 2] - floor < flat + _STAND_FEET_LIFT).all(1)
                 & (pos[:, 0, 2] - floor > _STAND_PELVIS_FRACTION * (rest[0, 1] - rest_sole)))
        ratio = (pos[:, HEAD, 2] - floor) / rest_head_height(rest)
        upright = tilt_deg(rot[:, HEAD]) <= MAX_HEAD_TILT_DEG
        out.append((float(np.median(ratio[still])) if still.sum() >= _STAND_MIN_FRAMES else math.nan,
                    float(np.percentile(ratio[upright], UPRIGHT_PERCENTILE)) if upright.any() else math.nan))
    return np.array(out).reshape(-1, 2)


