"""Tests of avatarposer.live.protocol: parsing, validation and encoding of protocol v1 (no sockets)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from avatarposer.headset import devices
from avatarposer.geometry.fk import forward_kinematics_np
from avatarposer.live import protocol
from avatarposer.live.protocol import Calibrate, Frame, Hello, ProtocolError, Reset, parse_message
from avatarposer.geometry.rotations import axis_angle_to_matrix_np
from avatarposer.geometry.skeleton import BODY_TO_WORLD, NEUTRAL_REST_JOINTS

POSE = {"position": {"x": 0.1, "y": 1.6, "z": -0.2}, "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def _frame(**changes) -> dict:
    msg = {"type": "frame", "seq": 17, "time": 0.1889, "head": json.loads(json.dumps(POSE)),
           "left_wrist": json.loads(json.dumps(POSE)), "right_wrist": json.loads(json.dumps(POSE))}
    msg.update(changes)
    return msg


def _error(raw) -> ProtocolError:
    with pytest.raises(ProtocolError) as info:
        parse_message(raw if isinstance(raw, (str, bytes)) else json.dumps(raw))
    return info.value


def test_hello_parses_and_defaults_the_device_family():
    assert parse_message('{"type":"hello","convention":"openxr","rate":90}') == Hello("openxr", 90.0, "generic")
    assert parse_message('{"type":"hello","convention":"unity","rate":72.5,"device":"quest","version":1}') == \
        Hello("unity", 72.5, "quest")


@pytest.mark.parametrize("hello, words", [
    ({"type": "hello", "convention": "directx", "rate": 90}, ["unknown convention", "openxr", "unity"]),
    ({"type": "hello", "rate": 90}, ["missing 'convention'"]),
    ({"type": "hello", "convention": "world"}, ["missing 'rate'"]),
    ({"type": "hello", "convention": "world", "rate": 0}, ["'rate'", "(0, 1000]"]),
    ({"type": "hello", "convention": "world", "rate": True}, ["'rate'"]),
    ({"type": "hello", "convention": "world", "rate": "90"}, ["'rate'"]),
    ({"type": "hello", "convention": "world", "rate": 90, "fps": 60}, ["unknown key(s) 'fps'", "allowed"]),
    ({"type": "hello", "convention": "world", "rate": 90, "version": 2}, ["protocol version 1", "2"]),
    ({"type": "hello", "convention": "openxr", "rate": 90, "device": "hololens"}, ["device family", "quest"]),
])
def test_bad_hello_is_a_protocol_error_naming_the_problem(hello, words):
    message = str(_error(hello))
    for word in words:
        assert word in message


def test_frame_parses_positions_quaternions_and_lost_flags():
    msg = _frame(right_wrist={"lost": True})
    msg["left_wrist"]["rotation"] = {"x": 0.5, "y": -0.5, "z": 0.5, "w": 0.5}
    frame = parse_message(json.dumps(msg))
    assert isinstance(frame, Frame) and frame.seq == 17 and frame.time == 0.1889
    np.testing.assert_array_equal(frame.positions[:2], [[0.1, 1.6, -0.2]] * 2)
    np.testing.assert_array_equal(frame.quaternions_xyzw[1], [0.5, -0.5, 0.5, 0.5])  # xyzw kept as sent
    assert frame.lost.tolist() == [False, False, True]
    assert np.isnan(frame.positions[2]).all() and np.isnan(frame.quaternions_xyzw[2]).all()


def test_null_tracker_is_lost_and_lost_false_is_tracked():
    frame = parse_message(json.dumps(_frame(head=None, left_wrist={**POSE, "lost": False})))
    assert frame.lost.tolist() == [True, False, False]


@pytest.mark.parametrize("token, expected", [("null", math.nan), ("NaN", math.nan), ("Infinity", math.inf),
                                             ("-Infinity", -math.inf), ("1e300", 1e300), ("-2e4", -2e4),
                                             ("10001", 10001.0), ("1" + "0" * 400, math.inf)])
def test_pose_values_pass_as_numbers_for_the_stream_to_flag(token, expected):
    """Not errors: the stream reports a far tracker by its distance (10001 m was once 'NaN or inf')."""
    raw = json.dumps(_frame()).replace('"z": -0.2', f'"z": {token}', 1)
    frame = parse_message(raw)
    value = frame.positions[0, 2]
    assert (np.isnan(value) if math.isnan(expected) else value == expected)
    assert np.isfinite(frame.positions[0, :2]).all()
    assert not frame.lost.any()  # NaN is for the stream to flag, not a lost mark


def test_huge_quaternion_components_read_as_nan():
    raw = json.dumps(_frame()).replace('"w": 1.0', '"w": 1e5', 1)
    assert np.isnan(parse_message(raw).quaternions_xyzw).any()


@pytest.mark.parametrize("time", [3e14, -1e308, 1e300, "1" + "0" * 300])
def test_absurd_frame_times_are_protocol_errors_with_short_messages(time):
    raw = json.dumps(_frame()).replace('"time": ' + json.dumps(_frame()["time"]), f'"time": {time}', 1)
    with pytest.raises(ProtocolError, match="within") as info:
        parse_message(raw)
    assert info.value.seq == 17 and len(str(info.value)) < 160


def test_hello_vmc_flag():
    assert parse_message('{"type":"hello","convention":"world","rate":60,"vmc":true}').vmc is True
    assert parse_message('{"type":"hello","convention":"world","rate":60}').vmc is None
    with pytest.raises(ProtocolError, match="'vmc' must be true or false"):
        parse_message('{"type":"hello","convention":"world","rate":60,"vmc":1}')


@pytest.mark.parametrize("msg, words", [
    ({"type": "frame", "time": 0.0}, ["missing 'seq'"]),
    (_frame(seq=-1), ["'seq'", "non-negative integer"]),
    (_frame(seq=1.5), ["'seq'"]),
    (_frame(seq=True), ["'seq'"]),
    (_frame(time="now"), ["frame 17", "'time'"]),
    (_frame(time=None), ["frame 17", "'time'"]),
    ({k: v for k, v in _frame().items() if k != "left_wrist"}, ["frame 17", "missing 'left_wrist'"]),
    (_frame(extra=1), ["frame 17", "unknown key(s) 'extra'"]),
    (_frame(head=[0, 1, 2]), ["frame 17: head must be an object"]),
    (_frame(head={"position": POSE["position"]}), ["frame 17: head", "missing 'rotation'"]),
    (_frame(head={**POSE, "velocity": 1}), ["head", "unknown key(s) 'velocity'"]),
    (_frame(head={**POSE, "lost": "yes"}), ["head.lost must be true or false"]),
    (_frame(head={"position": {"x": 0, "y": 1}, "rotation": POSE["rotation"]}), ["head.position", "missing 'z'"]),
    (_frame(head={"position": {"x": 0, "y": 1, "z": "2"}, "rotation": POSE["rotation"]}),
     ["head.position.z must be a number or null"]),
    (_frame(head={"position": POSE["position"], "rotation": {"x": 0, "y": 0, "z": 0, "w": 1, "v": 0}}),
     ["head.rotation", "unknown key(s) 'v'"]),
])
def test_bad_frame_is_a_protocol_error_with_its_seq(msg, words):
    error = _error(msg)
    for word in words:
        assert word in str(error)
    assert error.seq == (17 if msg.get("seq") == 17 else None)  # the reply names the frame when it can


def test_error_carries_the_seq_when_it_can_be_read():
    assert _error(_frame(time="now")).seq == 17
    assert _error({"type": "frame", "seq": "x"}).seq is None


@pytest.mark.parametrize("raw, words", [
    (b'{"type":"reset"}', ["binary message", "JSON text"]),
    ('{"type":"frame",', ["malformed JSON"]),
    ("[" * 50000, ["malformed JSON"]),  # deeper than Python's recursion limit
    ("[1, 2]", ["JSON object", "list"]),
    ('"hello"', ["JSON object"]),
    ('{"seq": 1}', ["unknown message type null", "hello, frame, calibrate, reset"]),
    ('{"type": "pose"}', ['unknown message type "pose"']),
    ('{"type": "reset", "now": true}', ["reset: unknown key(s) 'now'"]),
    ('{"type": "calibrate", "x": 1}', ["calibrate: unknown key(s) 'x'"]),
])
def test_malformed_messages_are_protocol_errors(raw, words):
    message = str(_error(raw))
    for word in words:
        assert word in message


def test_size_limit_counts_bytes():
    pad = protocol.MAX_MESSAGE_BYTES - len('{"type":"reset"}')
    assert parse_message('{"type":"reset"' + " " * pad + "}") == Reset()  # exactly at the limit: accepted
    assert "over the 65536-byte limit" in str(_error('{"type":"reset"' + " " * (pad + 1) + "}"))
    wide = '{"type":"reset","x":"' + "\u00e9" * (protocol.MAX_MESSAGE_BYTES // 2) + '"}'  # 2 bytes per character
    assert len(wide) < protocol.MAX_MESSAGE_BYTES and "bytes is over" in str(_error(wide))
    assert "1048576 bytes" in str(_error("x" * (1 << 20)))


def test_calibrate_and_reset():
    assert parse_message('{"type":"calibrate"}') == Calibrate()
    assert parse_message('{"type":"reset"}') == Reset()


def test_client_frame_message_round_trips_and_sends_nan_as_lost():
    rng = np.random.default_rng(0)
    positions, quats = rng.normal(size=(3, 3)), Rotation.random(3, random_state=0).as_quat()
    positions[1, 2] = np.nan
    frame = parse_message(protocol.encode(protocol.frame_message(5, 1.25, positions, quats)))
    assert frame.seq == 5 and frame.time == 1.25 and frame.lost.tolist() == [False, True, False]
    np.testing.assert_array_equal(frame.positions[[0, 2]], positions[[0, 2]])
    np.testing.assert_array_equal(frame.quaternions_xyzw[[0, 2]], quats[[0, 2]])


def test_encode_refuses_nan():
    with pytest.raises(ValueError):
        protocol.encode({"type": "pose", "trans": [math.nan, 0, 0]})
    with pytest.raises(ValueError, match="non-finite"):
        protocol.pose_fields(np.full((22, 3, 3), np.nan), np.zeros(3), NEUTRAL_REST_JOINTS, "world")


def _random_pose(seed=0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    local = axis_angle_to_matrix_np(0.4 * rng.normal(size=(22, 3)))
    return local, rng.normal(size=3)


def test_pose_fields_world_are_axis_angle_and_trans():
    local, trans = _random_pose()
    fields = protocol.pose_fields(local, trans, NEUTRAL_REST_JOINTS, "world")
    assert set(fields) == {"poses", "trans"} and len(fields["poses"]) == 66
    np.testing.assert_allclose(axis_angle_to_matrix_np(np.reshape(fields["poses"], (22, 3))), local, atol=1e-6)
    np.testing.assert_allclose(fields["trans"], trans, atol=1e-7)


@pytest.mark.parametrize("convention", devices.DEVICE_CONVENTIONS)
def test_pose_fields_for_devices_add_bone_rotations_and_root_in_client_axes(convention):
    local, trans = _random_pose(1)
    fields = protocol.pose_fields(local, trans, NEUTRAL_REST_JOINTS, convention)
    q = np.array(fields["bone_rotations"])
    assert q.shape == (22, 4)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1, atol=1e-6)
    _, global_rotmats = forward_kinematics_np(local, trans, NEUTRAL_REST_JOINTS)
    np.testing.assert_allclose(q, devices.bone_rotations(convention, global_rotmats), atol=1e-6)
    pelvis = devices.position_from_convention(convention, fields["root_position"])
    np.testing.assert_allclose(pelvis, trans + NEUTRAL_REST_JOINTS[0], atol=1e-6)


def test_t_pose_facing_the_client_forward_gives_identity_bones():
    local = np.broadcast_to(np.eye(3), (22, 3, 3)).copy()
    # Facing Unity's forward (+z) = world +y: body +x (left) -> world -x, +y (up) -> +z, +z (forward) -> +y.
    local[0] = np.array([[-1.0, 0, 0], [0, 0, 1], [0, 1, 0]])
    q = np.array(protocol.pose_fields(local, np.zeros(3), NEUTRAL_REST_JOINTS, "unity")["bone_rotations"])
    np.testing.assert_allclose(q, np.tile([0, 0, 0, 1.0], (22, 1)), atol=1e-7)
    local[0] = BODY_TO_WORLD  # faces world -y = OpenXR +z (backwards): a half turn about up
    q = np.array(protocol.pose_fields(local, np.zeros(3), NEUTRAL_REST_JOINTS, "openxr")["bone_rotations"])
    np.testing.assert_allclose(np.abs(q), np.tile([0, 1.0, 0, 0], (22, 1)), atol=1e-7)


def test_pose_and_ready_messages_are_strict_json():
    local, trans = _random_pose()
    fields = protocol.pose_fields(local, trans, NEUTRAL_REST_JOINTS, "world")
    text = protocol.encode(protocol.pose_message(3, 0.5, "degraded", fields, dropped=True, message="head glitch"))
    msg = json.loads(text)
    assert msg["type"] == "pose" and msg["seq"] == 3 and msg["dropped"] is True and msg["status"] == "degraded"
    assert msg["message"] == "head glitch"
    with pytest.raises(ValueError, match="unknown pose status"):
        protocol.pose_message(3, 0.5, "fine", fields)
    ready = json.loads(protocol.encode(protocol.ready_message(NEUTRAL_REST_JOINTS, fps=60, convention="world",
                                                              calibration=None)))
    assert ready["type"] == "ready" and ready["version"] == 1 and ready["fps"] == 60
    np.testing.assert_allclose(ready["rest_joints"], NEUTRAL_REST_JOINTS, atol=1e-7)
    with pytest.raises(ValueError, match=r"\(22, 3\)"):
        protocol.ready_message(NEUTRAL_REST_JOINTS[:21], fps=60, convention="world", calibration=None)
    assert protocol.error_message("bad", 4) == {"type": "error", "message": "bad", "seq": 4}


def test_parse_server_message():
    assert protocol.parse_server_message('{"type":"error","message":"x"}')["type"] == "error"
    for raw in (b"{}", "{", '{"type":"frame"}'):
        with pytest.raises(ProtocolError):
            protocol.parse_server_message(raw)


def test_encode_poses_equals_one_encode_per_frame():
    local, trans = _random_pose(2)
    fields = protocol.pose_fields(local, trans, NEUTRAL_REST_JOINTS, "openvr")
    frames = [(4, 0.01), (5, 1 / 3), (6, 0.5)]
    texts = protocol.encode_poses(frames, "lost", fields, message="head tracker marked lost")
    expected = [protocol.encode(protocol.pose_message(s, t, "lost", fields, dropped=s != 6,
                                                      message="head tracker marked lost")) for s, t in frames]
    assert [json.loads(t) for t in texts] == [json.loads(e) for e in expected]
    assert texts[-1] == expected[-1]
    assert protocol.encode_poses([], "ok", fields) == []
