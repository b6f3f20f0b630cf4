"""What a headset gives and how it is read: device conventions, the tracker signals, resampling, calibration.

* ``devices``: OpenXR, OpenVR, WebXR, Unity and the other axis conventions, device-to-joint offsets.
* ``features``: :class:`TrackerSignals` (head and wrist poses over time), the network's 54 (or 72) input
  numbers a frame, and the tracker-log CSV.
* ``resample``: any rate, jitter and gaps -> the model's 60 Hz, and back to the log's timestamps.
* ``calibration``: floor, standing height, body scale and arm span of one user, from the log
  (:class:`Calibration`); ``offsets``: device-to-joint offsets from a T-pose of device poses.
"""
from .calibration import Calibration, CalibrationError, calibrate
from .devices import CONVENTIONS, DeviceOffsets, device_to_joint_poses, joint_to_device_poses
from .features import TrackerSignals, load_tracker_log, save_tracker_log
from .resample import resample_tracker_signals

__all__ = ["CONVENTIONS", "Calibration", "CalibrationError", "DeviceOffsets", "TrackerSignals", "calibrate",
           "device_to_joint_poses", "joint_to_device_poses", "load_tracker_log", "resample_tracker_signals",
           "save_tracker_log"]
