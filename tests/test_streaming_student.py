"""The shipped streaming student (``load_checkpoint('streaming')``): loads, streams, equals its own offline forward."""
from __future__ import annotations

import importlib.resources

import numpy as np

from avatarposer.headset.features import TrackerSignals
from avatarposer.learn.checkpoint import STREAMING_CHECKPOINT, load_checkpoint
from avatarposer.learn.networks import CausalAvatarPoser
from avatarposer.geometry.skeleton import Skeleton
from avatarposer.runtime.streaming import StreamingPoser
from avatarposer.data.synthetic import synthetic_motion


def _signals(frames=70) -> TrackerSignals:
    """A synthetic walk's trackers on the model's training body, 60 Hz."""
    walk = synthetic_motion("walk", seconds=frames / 60, fps=60.0,
                            skeleton=Skeleton(load_checkpoint("streaming").training_rest_joints))
    return TrackerSignals.from_motion(walk)


def test_streaming_student_loads_streams_and_matches_its_offline_forward():
    asset = importlib.resources.files("avatarposer") / "assets" / STREAMING_CHECKPOINT
    assert asset.stat().st_size < 5e6
    student, full = load_checkpoint("streaming"), load_checkpoint("default")
    assert isinstance(student.model, CausalAvatarPoser) and len(student.model.blocks) < len(full.model.blocks)
    assert (student.num_inputs, student.window) == (full.num_inputs, full.window)
    assert student.smoothing is not None and student.training_head_height == full.training_head_height
    np.testing.assert_array_equal(student.training_rest_joints, full.training_rest_joints)

    rest, signals = student.training_rest_joints, _signals()
    offline = student.predict_motion(signals, rest, ik="fast")
    fp32 = StreamingPoser(student, rest, quantize="none")
    int8 = StreamingPoser(student, rest)  # the default: int8 ONNX step
    assert fp32.step(signals.rotations[0], signals.positions[0]) is None
    int8.step(signals.rotations[0], signals.positions[0])
    worst_int8 = 0.0
    for t in range(1, len(signals.positions)):
        local, trans = fp32.step(signals.rotations[t], signals.positions[t])
        np.testing.assert_allclose(local, offline.local_rotmats()[t], atol=2e-4)
        np.testing.assert_allclose(trans, offline.trans[t], atol=1e-4)
        worst_int8 = max(worst_int8, np.abs(int8.step(signals.rotations[t], signals.positions[t])[0] - local).max())
    assert worst_int8 < 0.05
    # Not the full network's poses: the asset is the student, not a copy of the default model.
    assert np.abs(full.predict_motion(signals, rest, ik="fast").local_rotmats() - offline.local_rotmats()).max() > 1e-3
