"""Full-body motion from a headset, offline and live: the tracker-log pipeline and the streaming poser.

* ``pipeline``: :func:`predict_from_trackers`: a tracker log at any rate -> calibration, 60 Hz network,
  floor contact, arm IK, the motion at the log's timestamps (``avatarposer demo --input log.csv``).
* ``streaming``: :class:`StreamingPoser`: the same, one frame at a time (``avatarposer live serve``).
"""
from .._lazy import lazy_exports

_EXPORTS = {
    "TrackerPrediction": "pipeline", "predict_from_trackers": "pipeline",
    "StreamPose": "streaming", "StreamingPoser": "streaming",
}
__all__ = sorted(_EXPORTS)
__getattr__ = lazy_exports(__name__, _EXPORTS)
