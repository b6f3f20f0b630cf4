"""Tests of avatarposer.runtime.streaming: frame-by-frame prediction equals offline prediction."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from avatarposer.headset.features import TrackerSignals
from avatarposer.learn.predictor import Predictor
from avatarposer.learn.networks import build_model
from avatarposer.data.motion import Motion
from avatarposer.geometry.skeleton import NEUTRAL_REST_JOINTS
from avatarposer.runtime.streaming import StreamingPoser


def _motion(frames=70, seed=0) -> Motion:
    rng = np.random.default_rng(seed)
    t = np.arange(frames)[:, None, None] / 60
    poses = 0.3 * np.sin(2 * np.pi * (0.5 + rng.random((1, 22, 3))) * t + 6 * rng.random((1, 22, 3)))
    poses[:, 0] = (math.pi / 2, 0, 0)
    trans = np.concatenate([0.8 * t[:, 0], 0 * t[:, 0], 0.9 + 0 * t[:, 0]], -1)
    return Motion(poses, trans, NEUTRAL_REST_JOINTS, 60)


def _signals(frames=70, seed=0) -> TrackerSignals:
    return TrackerSignals.from_motion(_motion(frames, seed))


def _predictor(name: str) -> Predictor:
    torch.manual_seed(0)
    net = build_model(name, 3, embed_dim=32, num_heads=4, ff_dim=64)
    if name == "default":  # trained-looking buffers, so the numpy step must use them the way torch does
        net.set_normalization(0.1 * torch.randn(54), 0.5 + torch.rand(54))
        with torch.no_grad():
            net.relative_bias.normal_()
    return Predictor(net)


@pytest.mark.parametrize("name", ["default", "avatarposer"])
@pytest.mark.parametrize("ik", ["fast", "none"])
def test_streaming_equals_offline_prediction(name, ik):
    predictor, signals = _predictor(name), _signals()
    offline = predictor.predict_motion(signals, NEUTRAL_REST_JOINTS, ik=ik)
    stream = StreamingPoser(predictor, NEUTRAL_REST_JOINTS, ik=ik, quantize="none")
    assert stream.step(signals.rotations[0], signals.positions[0]) is None  # the first frame only primes
    for t in range(1, len(signals.positions)):
        local, trans = stream.step(signals.rotations[t], signals.positions[t])
        np.testing.assert_allclose(local, offline.local_rotmats()[t], atol=2e-4)
        np.testing.assert_allclose(trans, offline.trans[t], atol=1e-5)


@pytest.mark.parametrize("name", ["default", "avatarposer"])
def test_four_input_streaming_equals_offline_prediction(name):
    torch.manual_seed(0)
    predictor = Predictor(build_model(name, 4, embed_dim=32, num_heads=4, ff_dim=64))
    signals = TrackerSignals.from_motion(_motion(50), 4)
    offline = predictor.predict_motion(signals, NEUTRAL_REST_JOINTS)
    stream = StreamingPoser(predictor, NEUTRAL_REST_JOINTS, quantize="none")
    out = [stream.step(r, p) for r, p in zip(signals.rotations, signals.positions)]
    np.testing.assert_allclose(np.stack([o[0] for o in out[1:]]), offline.local_rotmats()[1:], atol=2e-4)


def test_streaming_the_no_stabilizer_ablation_equals_offline_prediction():
    torch.manual_seed(0)
    predictor = Predictor(build_model("default", 3, stabilizer=False, embed_dim=32, num_heads=4, ff_dim=64))
    signals = _signals(50)
    offline = predictor.predict_motion(signals, NEUTRAL_REST_JOINTS)
    stream = StreamingPoser(predictor, NEUTRAL_REST_JOINTS, quantize="none")
    out = [stream.step(r, p) for r, p in zip(signals.rotations, signals.positions)]
    np.testing.assert_allclose(np.stack([o[0] for o in out[1:]]), offline.local_rotmats()[1:], atol=2e-4)
    np.testing.assert_allclose(np.stack([o[1] for o in out[1:]]), offline.trans[1:], atol=1e-5)
    pelvis = Predictor(build_model("default", 3, regress_pelvis=True, embed_dim=32, num_heads=4, ff_dim=64))
    with pytest.raises(ValueError, match="streaming does not support the pelvis-regression ablation"):
        StreamingPoser(pelvis, NEUTRAL_REST_JOINTS)


def test_reset_starts_a_new_stream():
    predictor, signals = _predictor("default"), _signals(30)
    stream = StreamingPoser(predictor, NEUTRAL_REST_JOINTS, quantize="none")
    first = [stream.step(r, p) for r, p in zip(signals.rotations[:10], signals.positions[:10])]
    stream.reset()
    again = [stream.step(r, p) for r, p in zip(signals.rotations[:10], signals.positions[:10])]
    assert again[0] is None
    np.testing.assert_allclose(again[-1][0], first[-1][0], atol=1e-6)


def test_streaming_rejects_bad_input():
    predictor = _predictor("default")
    with pytest.raises(ValueError, match="'adam'"):
        StreamingPoser(predictor, NEUTRAL_REST_JOINTS, ik="adam")
    with pytest.raises(ValueError, match=r"rest_joints must have shape \(22, 3\)"):
        StreamingPoser(predictor, np.zeros((24, 3)))
    stream = StreamingPoser(predictor, NEUTRAL_REST_JOINTS, quantize="none")
    with pytest.raises(ValueError, match=r"3-input model needs rotations \(3, 3, 3\)"):
        stream.step(np.zeros((4, 3, 3)), np.zeros((4, 3)))


def test_streaming_with_output_smoothing_equals_offline_prediction():
    from avatarposer.learn.predictor import smoothing_alpha

    predictor = _predictor("default")
    predictor.smoothing = smoothing_alpha(0.3, 0.6)
    signals = _signals()
    offline = predictor.predict_motion(signals, NEUTRAL_REST_JOINTS, ik="fast")
    stream = StreamingPoser(predictor, NEUTRAL_REST_JOINTS, ik="fast", quantize="none")
    outputs = [stream.step(r, p) for r, p in zip(signals.rotations, signals.positions)]
    local = np.stack([o[0] for o in outputs[1:]])
    assert np.abs(local - offline.local_rotmats()[1:]).max() < 1e-4
    unsmoothed = Predictor(predictor.model).predict_motion(signals, NEUTRAL_REST_JOINTS, ik="fast")
    assert np.abs(unsmoothed.local_rotmats()[2:, 1] - offline.local_rotmats()[2:, 1]).max() > 1e-3


# ------------------------------------------------------------------ push: real devices ---

from avatarposer.geometry.rotations import matrix_to_quaternion_np  # noqa: E402
from avatarposer.runtime.streaming import HOLD_SECONDS, STATUSES  # noqa: E402


def _device_frames(frames=90, fps=60.0, seed=0):
    """(T,) times, (T,3,3) positions, (T,3,4) wxyz quaternions of a smooth motion sampled at ``fps``."""
    motion = _motion(int(frames * 60 / fps) + 2, seed)
    sig = TrackerSignals.from_motion(motion)
    t60 = np.arange(len(sig.positions)) / 60
    times = np.arange(frames) / fps
    from scipy.interpolate import interp1d
    from scipy.spatial.transform import Rotation, Slerp

    pos = interp1d(t60, sig.positions, axis=0)(times)
    quat = np.stack([matrix_to_quaternion_np(Rotation.as_matrix(Slerp(t60, Rotation.from_matrix(sig.rotations[:, k]))(times)))
                     for k in range(3)], 1)
    return times, pos, quat


def _push_all(stream, times, pos, quat, lost=None):
    return [stream.push(pos[i], quat[i], times[i], None if lost is None else lost[i]) for i in range(len(times))]


def test_push_clean_stream_is_ok_and_matches_step():
    predictor = _predictor("default")
    times, pos, quat = _device_frames(130)
    out = _push_all(StreamingPoser(predictor, NEUTRAL_REST_JOINTS, quantize="none"), times, pos, quat)
    assert out[0].status == "reset" and all(o.status == "ok" for o in out[1:]), [o.message for o in out if o.status != "ok"]
    stepper = StreamingPoser(predictor, NEUTRAL_REST_JOINTS, quantize="none")
    from avatarposer.geometry.rotations import quaternion_to_matrix_np

    stepped = [stepper.step(quaternion_to_matrix_np(q), p) for q, p in zip(quat, pos)]
    # push primes its first frame with zero velocity: one extra cached frame, whose influence fades
    # over the 3 layers' receptive field (3 x 39 frames).
    err = [np.abs(o.local_rotmats - s[0]).max() for o, s in zip(out[120:], stepped[120:])]
    assert max(err) < 0.01
    np.testing.assert_allclose(out[-1].trans, stepped[-1][1], atol=0.02)


@pytest.mark.parametrize("fps", [30.0, 72.0, 90.0, 120.0])
def test_push_any_rate_gives_the_60hz_pose(fps):
    predictor = _predictor("default")
    t60, p60, q60 = _device_frames(120)
    ref = _push_all(StreamingPoser(predictor, NEUTRAL_REST_JOINTS, quantize="none"), t60, p60, q60)
    times, pos, quat = _device_frames(int(2 * fps), fps)
    out = _push_all(StreamingPoser(predictor, NEUTRAL_REST_JOINTS, quantize="none"), times, pos, quat)
    assert all(o.status == "ok" for o in out[1:])
    # Compare at the shared timestamps (multiples of the slower grid), after the context filled.
    for o in out[len(out) // 2:]:
        i = int(round(o.time * 60))
        if abs(i / 60 - o.time) < 1e-6:
            np.testing.assert_allclose(o.local_rotmats, ref[i].local_rotmats, atol=0.05)
            np.testing.assert_allclose(o.trans, ref[i].trans, atol=5e-3)


def test_push_nan_and_zero_quaternion_frames_never_poison_the_stream():
    predictor = _predictor("default")
    times, pos, quat = _device_frames(80)
    clean = _push_all(StreamingPoser(predictor, NEUTRAL_REST_JOINTS, quantize="none"), times, pos, quat)
    bad_pos, bad_quat = pos.copy(), quat.copy()
    bad_pos[30, 1] = np.nan
    bad_quat[40, 0] = 0.0
    bad_quat[50, 2] = np.nan
    out = _push_all(StreamingPoser(predictor, NEUTRAL_REST_JOINTS, quantize="none"), times, bad_pos, bad_quat)
    for o in out:
        assert o.status in STATUSES and np.isfinite(o.local_rotmats).all() and np.isfinite(o.trans).all()
    assert out[30].status == "degraded" and "carried" in out[30].message  # a wrist missing briefly: carried
    assert out[40].status == "lost" and "zero quaternion" in out[40].message  # no head: the last pose held
    np.testing.assert_array_equal(out[40].local_rotmats, out[39].local_rotmats)
    assert out[50].status == "degraded"
    assert all(o.status == "ok" for o in out[52:])
    np.testing.assert_allclose(out[-1].local_rotmats, clean[-1].local_rotmats, atol=0.05)


def test_push_non_unit_quaternion_is_normalised_and_flagged():
    predictor = _predictor("default")
    times, pos, quat = _device_frames(20)
    scaled = quat.copy()
    scaled[10] *= 1.7
    a = _push_all(StreamingPoser(predictor, NEUTRAL_REST_JOINTS, quantize="none"), times, pos, quat)
    b = _push_all(StreamingPoser(predictor, NEUTRAL_REST_JOINTS, quantize="none"), times, pos, scaled)
    assert b[10].status == "degraded" and "norm 1.7" in b[10].message
    np.testing.assert_allclose(b[10].local_rotmats, a[10].local_rotmats, atol=1e-9)


def test_push_jump_is_held_then_resets_after_the_hold_time():
    predictor = _predictor("default")
    times, pos, quat = _device_frames(120)
    jumped = pos.copy()
    jumped[40, 2] += 10.0  # one frame: a glitch
    jumped[60:, 1] += 10.0  # from frame 60 on: the left controller re-tracked 10 m away
    out = _push_all(StreamingPoser(predictor, NEUTRAL_REST_JOINTS, quantize="none"), times, jumped, quat)
    assert out[40].status == "lost" and "jumped" in out[40].message
    np.testing.assert_array_equal(out[40].trans, out[39].trans)
    assert out[41].status == "ok"
    held = [o for o in out[60:] if o.status == "lost"]
    assert len(held) == pytest.approx(HOLD_SECONDS * 60, abs=2)
    first_back = next(o for o in out[60:] if o.status != "lost")
    assert first_back.status == "reset" and first_back.time - times[60] == pytest.approx(HOLD_SECONDS, abs=0.04)


def test_push_recentre_resets_and_follows_the_new_frame():
    predictor = _predictor("default")
    times, pos, quat = _device_frames(90)
    from scipy.spatial.transform import Rotation

    turn = Rotation.from_euler("z", 90, degrees=True)
    moved_pos, moved_quat = pos.copy(), quat.copy()
    moved_pos[45:] = turn.apply(pos[45:].reshape(-1, 3)).reshape(-1, 3, 3) + [2.0, -1.0, 0.0]
    wxyz = (turn * Rotation.from_quat(np.roll(quat[45:].reshape(-1, 4), -1, -1))).as_quat()
    moved_quat[45:] = np.roll(wxyz, 1, -1).reshape(-1, 3, 4)
    out = _push_all(StreamingPoser(predictor, NEUTRAL_REST_JOINTS, quantize="none"), times, moved_pos, moved_quat)
    assert out[45].status == "reset" and "recentre" in out[45].message
    assert all(o.status == "ok" for o in out[46:])
    # The avatar follows: its head ends where the head tracker is.
    from avatarposer.geometry.fk import forward_kinematics_np

    head = forward_kinematics_np(out[-1].local_rotmats[None], out[-1].trans[None], NEUTRAL_REST_JOINTS)[0][0, 15]
    np.testing.assert_allclose(head, moved_pos[-1, 0], atol=1e-6)


def test_push_gaps_and_time_going_back():
    predictor = _predictor("default")
    times, pos, quat = _device_frames(100)
    times = times.copy()
    times[40:] += 0.2  # a 217 ms gap: degraded
    times[70:] += 0.8  # a long gap: reset
    out = _push_all(StreamingPoser(predictor, NEUTRAL_REST_JOINTS, quantize="none"), times, pos, quat)
    assert out[40].status == "degraded" and "gap of 217 ms" in out[40].message
    assert out[41].status == "ok"
    assert out[70].status == "reset" and "gap" in out[70].message
    stream = StreamingPoser(predictor, NEUTRAL_REST_JOINTS, quantize="none")
    a = stream.push(pos[0], quat[0], 1.0)
    b = stream.push(pos[1], quat[1], 0.9)
    assert b.status == "degraded" and "did not increase" in b.message
    np.testing.assert_array_equal(a.local_rotmats, b.local_rotmats)


def test_push_head_lost_holds_up_to_half_a_second_then_restarts():
    predictor = _predictor("default")
    times, pos, quat = _device_frames(120)
    lost = np.zeros((120, 3), bool)
    lost[30:40, 0] = True  # 167 ms: held, then the stream goes on
    lost[60:100, 0] = True  # 667 ms: held, then a restart
    out = _push_all(StreamingPoser(predictor, NEUTRAL_REST_JOINTS, quantize="none"), times, pos, quat, lost)
    assert all(o.status == "lost" for o in out[30:40]) and all(o.status == "lost" for o in out[60:100])
    np.testing.assert_array_equal(out[99].local_rotmats, out[59].local_rotmats)
    assert out[40].status == "degraded" and "gap" in out[40].message  # back after 167 ms: velocities restart
    assert out[100].status == "reset"


def test_push_outputs_are_always_finite_on_garbage():
    from hypothesis import given, settings, strategies as st
    from hypothesis.extra.numpy import arrays

    predictor = _predictor("default")
    stream = StreamingPoser(predictor, NEUTRAL_REST_JOINTS, quantize="none")
    floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
    clock = iter(np.arange(10_000) / 90)

    @settings(max_examples=200, deadline=None)
    @given(arrays(np.float64, (3, 3), elements=floats), arrays(np.float64, (3, 4), elements=floats), st.booleans())
    def check(p, q, lost):
        o = stream.push(p, q, next(clock), [lost, False, False])
        assert o.status in STATUSES
        assert np.isfinite(o.local_rotmats).all() and np.isfinite(o.trans).all()

    check()


def test_push_rejects_wrong_shapes():
    stream = StreamingPoser(_predictor("default"), NEUTRAL_REST_JOINTS, quantize="none")
    with pytest.raises(ValueError, match=r"positions \(3, 3\) and quaternions \(3, 4\)"):
        stream.push(np.zeros((2, 3)), np.zeros((3, 4)))


def test_body_scale_feeds_the_network_the_training_size():
    """A user twice the size, on a skeleton twice the size, with body_scale 2: the same rotations."""
    predictor = _predictor("default")
    times, pos, quat = _device_frames(50)
    a = _push_all(StreamingPoser(predictor, NEUTRAL_REST_JOINTS, ik="none", quantize="none"), times, pos, quat)
    b = _push_all(StreamingPoser(predictor, 2 * NEUTRAL_REST_JOINTS, ik="none", body_scale=2.0, quantize="none"), times, 2 * pos, quat)
    np.testing.assert_allclose(b[-1].local_rotmats, a[-1].local_rotmats, atol=1e-5)
    np.testing.assert_allclose(b[-1].trans + 2 * NEUTRAL_REST_JOINTS[0], 2 * (a[-1].trans + NEUTRAL_REST_JOINTS[0]), atol=1e-5)


def test_shipped_model_streams_int8_close_to_fp32():
    """The default int8 ONNX step follows the fp32 one on the shipped model (held-out MPJPE +0.001 cm)."""
    from avatarposer.learn.checkpoint import load_checkpoint

    predictor = load_checkpoint("default")
    times, pos, quat = _device_frames(90)
    a = _push_all(StreamingPoser(predictor, predictor.training_rest_joints, quantize="none"), times, pos, quat)
    b = _push_all(StreamingPoser(predictor, predictor.training_rest_joints), times, pos, quat)
    assert max(np.abs(x.local_rotmats - y.local_rotmats).max() for x, y in zip(a, b)) < 0.05


def test_push_between_grid_frames_does_not_lag():
    """A 90 Hz frame halfway between two 60 Hz grid frames gets the pose carried on at its rate:
    much closer to the halfway pose than the newest grid frame's pose is."""
    from avatarposer.learn.checkpoint import load_checkpoint
    from scipy.spatial.transform import Rotation, Slerp

    predictor = load_checkpoint("default")
    t60, p60, q60 = _device_frames(120)
    ref = _push_all(StreamingPoser(predictor, predictor.training_rest_joints), t60, p60, q60)
    times, pos, quat = _device_frames(180, 90.0)
    out = _push_all(StreamingPoser(predictor, predictor.training_rest_joints), times, pos, quat)
    lag, carried = [], []
    for i in range(61, 179, 2):  # odd 90 Hz frames sit halfway between 60 Hz frames k and k + 1
        k = int(np.floor(times[i] * 60 + 1e-9))
        halfway = np.stack([Slerp([0, 1], Rotation.from_matrix(np.stack([ref[k].local_rotmats[j], ref[k + 1].local_rotmats[j]])))(0.5).as_matrix()
                            for j in range(22)])
        lag.append(np.abs(ref[k].local_rotmats - halfway).max())
        carried.append(np.abs(out[i].local_rotmats - halfway).max())
    assert np.median(carried) < 0.7 * np.median(lag), (np.median(carried), np.median(lag))


def test_step_refuses_unclean_frames_without_touching_the_stream():
    predictor, signals = _predictor("default"), _signals(20)
    clean = StreamingPoser(predictor, NEUTRAL_REST_JOINTS, quantize="none")
    probed = StreamingPoser(predictor, NEUTRAL_REST_JOINTS, quantize="none")
    for t in range(10):
        a, b = clean.step(signals.rotations[t], signals.positions[t]), probed.step(signals.rotations[t], signals.positions[t])
    nan = signals.positions[10].copy()
    nan[1, 0] = np.nan
    for rot, pos in ((signals.rotations[10], nan), (1.5 * signals.rotations[10], signals.positions[10])):
        with pytest.raises(ValueError, match="clean frames"):
            probed.step(rot, pos)
    for t in range(10, 20):
        a, b = clean.step(signals.rotations[t], signals.positions[t]), probed.step(signals.rotations[t], signals.positions[t])
    np.testing.assert_array_equal(a[0], b[0])


@pytest.mark.parametrize("first", [0.0, 5e-324, -1e9])
def test_push_runs_a_bounded_number_of_grid_frames_whatever_the_times(first):
    """Grid frames are computed from the times, never counted up to them: a gap of a million frames,
    a huge start time (where 1/60 s added no longer changes the number) or a denormal all return."""
    from avatarposer.runtime.streaming import MAX_TICKS_PER_FRAME

    predictor = _predictor("default")
    stream = StreamingPoser(predictor, NEUTRAL_REST_JOINTS, quantize="none")
    times, pos, quat = _device_frames(4)
    calls = []
    network = stream._network
    stream._network = lambda *a: calls.append(1) or network(*a)  # count the network runs (real network)
    outs = [stream.push(pos[0], quat[0], first), stream.push(pos[1], quat[1], first + 1e6 / 60),
            stream.push(pos[2], quat[2], first + 1e6 / 60 + 1 / 90), stream.push(pos[3], quat[3], first + 1e6 / 60)]
    assert len(calls) <= 4 * MAX_TICKS_PER_FRAME
    assert [o.status for o in outs[:2]] == ["reset", "reset"] and outs[3].status == "degraded"
    assert all(np.isfinite(o.local_rotmats).all() for o in outs)


@pytest.mark.parametrize("bad", [3e14, 1e16, 1e300, -1e308, math.inf, math.nan])
def test_push_refuses_absurd_timestamps_and_keeps_the_stream(bad):
    stream = StreamingPoser(_predictor("default"), NEUTRAL_REST_JOINTS, quantize="none")
    times, pos, quat = _device_frames(3)
    stream.push(pos[0], quat[0], times[0])
    with pytest.raises(ValueError, match="timestamp") as info:
        stream.push(pos[1], quat[1], bad)
    assert len(str(info.value)) < 200
    assert stream.push(pos[1], quat[1], times[1]).status == "ok"


def test_push_reports_a_far_tracker_by_its_distance():
    stream = StreamingPoser(_predictor("default"), NEUTRAL_REST_JOINTS, quantize="none")
    times, pos, quat = _device_frames(2)
    stream.push(pos[0], quat[0], times[0])
    far = pos[1].copy()
    far[1, 0] = 10001.0
    out = stream.push(far, quat[1], times[1])
    assert "1e+04 m away" in out.message and "NaN" not in out.message
