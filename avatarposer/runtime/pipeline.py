"""Offline pose from a headset log: tracker input alone, any rate, a user of unknown size.

:func:`predict_from_trackers` is what ``avatarposer demo --input log.csv`` runs:

1. calibration: the given one, or measured from the log's first seconds
   (``calibration.calibrate``): floor, the user's head height and arm span, the
   avatar skeleton (the network's training body scaled to the user) and ``body_scale``;
2. positions are taken relative to the measured floor (world z-up, floor z = 0);
3. the log is resampled from its own timestamps to the model's 60 Hz
   (``resample.resample_tracker_signals``; gaps over 100 ms flagged);
4. the network predicts at 60 Hz with inputs at its training body's size;
   its poses refit the skeleton (``calibration.fit_body``, ``refit_calibration``): the
   arms, when no T-pose measured the arm span, to the tracked wrists where the network
   holds an arm straight (else lengthened until they reach the controllers); and, for a
   calibration measured from this log, the whole skeleton so that the posed soles meet
   the floor where a foot stands. Root placement and arm IK use that skeleton;
5. the prediction comes back at the log's own timestamps
   (``resample.motion_at_times``), then the root is placed on the tracked head and
   the arms are solved onto the tracked wrists again at those timestamps;
6. floor contact, frame by frame at those timestamps (``contact``): no sole under the
   calibrated floor, planted feet stay planted (the legs bend; the body is lifted only
   where they cannot reach).
"""
from __future__ import annotations

import dataclasses

import numpy as np
import torch

from ..data.contact import DEFAULT_RULE, apply_floor_contact
from ..data.motion import DEFAULT_FPS, Motion
from ..geometry.ik import refine_arms
from ..geometry.rotations import matrix_to_axis_angle_np
from ..geometry.skeleton import HEAD, LEFT_WRIST, RIGHT_WRIST
from ..headset.calibration import Calibration, calibrate, fit_body, refit_calibration
from ..headset.features import TrackerSignals
from ..headset.resample import motion_at_times, resample_tracker_signals
from ..learn.predictor import Predictor, root_translation


@dataclasses.dataclass
class TrackerPrediction:
    """What :func:`predict_from_trackers` gives.

    Attributes:
        motion: the prediction at the input's own timestamps (floor at z = 0).
        motion_60hz: the prediction on the model's 60 Hz grid, from the first input timestamp.
        calibration: the calibration used (given, or measured from the log), refitted to the
            prediction (step 4; its residuals hold ``fit_*``).
        gap: (N,) bool, 60 Hz frames inside an input gap over 100 ms.
        times: (T,) [s] the input timestamps (``motion``'s frames).
    """

    motion: Motion
    motion_60hz: Motion
    calibration: Calibration
    gap: np.ndarray
    times: np.ndarray


def floor_relative(signals: TrackerSignals, floor_z: float) -> TrackerSignals:
    """``signals`` with the floor moved to z = 0 (positions minus ``floor_z`` [m] in z)."""
    positions = signals.positions.copy()
    positions[..., 2] -= floor_z
    return dataclasses.replace(signals, positions=positions)


def predict_from_trackers(predictor: Predictor, signals: TrackerSignals, calibration: Calibration | None = None,
                          ik: str = "fast", floor_contact=DEFAULT_RULE) -> TrackerPrediction:
    """Full-body motion from head and wrist tracker poses alone (no skeleton given).

    Args:
        predictor: a loaded model.
        signals: world poses of the SMPL head and wrist joints, any rate, with or
            without timestamps (``TrackerSignals.times``).
        calibration: the user's calibration (``avatarposer calibrate``), kept but for arms it
            did not measure (step 4); measured from the log when None, and refitted to the
            network's poses (step 4).
        ik: ``'fast'``, ``'adam'`` or ``'none'``.
        floor_contact: the ``contact.ContactRule`` (step 6), or None to skip it (ablations).

    Returns:
        A :class:`TrackerPrediction`.
    """
    measured = calibration is None
    if measured:
        calibration = calibrate(signals, predictor.training_rest_joints, require_still=False,
                                source="measured from the log (automatic)",
                                template_head_height=predictor.training_head_height)
    signals = floor_relative(signals, calibration.floor_z)
    resampled = resample_tracker_signals(signals, DEFAULT_FPS)
    times = resampled.source_times
    head_i, hands_i = signals.index(HEAD), signals.index(LEFT_WRIST, RIGHT_WRIST)
    tracked = torch.as_tensor(resampled.signals.positions)
    head60, hands60 = tracked[:, head_i], tracked[:, hands_i]
    raw = predictor.predict_motion(resampled.signals, calibration.rest_joints, ik="none",
                                   body_scale=calibration.body_scale, floor_contact=None)  # contact: step 6
    local60 = torch.as_tensor(raw.local_rotmats())
    fit = fit_body(local60.numpy(), head60.numpy(), hands60.numpy(), calibration.rest_joints, DEFAULT_FPS,
                   rescale=measured)  # a given calibration keeps its size
    calibration = refit_calibration(calibration, fit)
    rest = calibration.rest_joints
    trans60 = root_translation(local60, head60, torch.as_tensor(rest))  # as predict_motion places it
    local60 = refine_arms(local60, trans60, torch.as_tensor(rest), hands60, ik)
    motion60 = Motion(matrix_to_axis_angle_np(local60.numpy()), trans60.numpy(), rest, raw.fps,
                      f"{predictor.name} prediction (ik={ik}, no floor contact)")
    motion = motion_at_times(motion60, times, start=float(resampled.times[0]))
    # Root on the tracked head and hands on the controllers at the input's own timestamps.
    local = torch.as_tensor(motion.local_rotmats())
    pos = torch.as_tensor(signals.positions)
    head, hands = pos[:, head_i], pos[:, hands_i]
    trans = root_translation(local, head, torch.as_tensor(rest))
    if floor_contact is not None:  # before the arms: a lifted body still puts its hands on the controllers
        contact_local, contact_trans = apply_floor_contact(local.numpy(), trans.numpy(), rest, times, floor_contact)
        local, trans = torch.from_numpy(contact_local), torch.from_numpy(contact_trans)
    local = refine_arms(local, trans, torch.as_tensor(rest), hands, "fast" if ik == "adam" else ik).numpy()
    trans = trans.numpy()
    motion = Motion(matrix_to_axis_angle_np(local), trans, rest, motion.fps,
                    f"{predictor.name} prediction (ik={ik}{'' if floor_contact is not None else ', no floor contact'}), "
                    "at the input timestamps")
    return TrackerPrediction(motion, motion60, calibration, resampled.gap, times)
