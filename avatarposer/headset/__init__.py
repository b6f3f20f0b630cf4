"""What a headset gives and how it is read: device conventions, the tracker signals, resampling, calibration.

* ``devices``: OpenXR, OpenVR, WebXR, Unity and the other axis conventions, device-to-joint offsets.
* ``features``: :class:`TrackerSignals` (head and wrist poses over time), the network's 54 (or 72) input
  numbers a frame, and the tracker-log CSV.
* ``resample``: any rate, jitter and gaps -> the model's 60 Hz, and back to the log's timestamps.
* ``calibration``: floor, standing height, body scale and arm span of one user, from the log
  (:class:`Calibration`); ``offsets``: device-to-joint offsets from a T-pose of device poses.
"""
from .._lazy import lazy_exports

_EXPORTS = {
    "Calibration": "calibration", "CalibrationError": "calibration", "calibrate": "calibration",
    "CONVENTIONS": "devices", "DeviceOffsets": "devices", "device_to_joint_poses": "devices",
    "joint_to_device_poses": "devices",
    "TrackerSignals": "features", "load_tracker_log": "features", "save_tracker_log": "features",
    "resample_tracker_signals": "resample",
}
__all__ = sorted(_EXPORTS)
__getattr__ = lazy_exports(__name__, _EXPORTS)
