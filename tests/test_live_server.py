"""Tests of avatarposer.live.server: a real server on a free loopback port, real ``websockets`` clients."""
from __future__ import annotations

import asyncio
import contextlib
import json
import math
import socket

import numpy as np
import pytest
import torch
from websockets.asyncio.client import connect

from avatarposer.headset import devices
from avatarposer.headset.calibration import Calibration, rest_head_height
from avatarposer.cli import main as cli_main
from avatarposer.headset.features import TrackerSignals
from avatarposer.live import protocol
from avatarposer.live.server import BackgroundServer, LiveServer, RemoteHostError, check_host, is_loopback
from avatarposer.learn.predictor import Predictor
from avatarposer.learn.networks import build_model
from avatarposer.data.motion import Motion
from avatarposer.geometry.rotations import (axis_angle_to_matrix_np, matrix_to_quaternion_np, quat_wxyz_to_xyzw,
                                            quat_xyzw_to_wxyz)
from avatarposer.geometry.skeleton import BODY_TO_WORLD, NEUTRAL_REST_JOINTS
from avatarposer.data.synthetic import synthetic_motion

TIMEOUT = 30.0  # [s] per reply: generous for a shared CPU; never a timing assertion


def _predictor() -> Predictor:
    torch.manual_seed(0)
    return Predictor(build_model("default", 3, embed_dim=32, num_heads=4, ff_dim=64))


@pytest.fixture(scope="module")
def predictor() -> Predictor:
    return _predictor()


@pytest.fixture(scope="module")
def server(predictor):
    with BackgroundServer(LiveServer(predictor, port=0)) as running:
        yield running


def _walk_frames(seconds=1.0, fps=60.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """times (T,), positions (T,3,3), quaternions xyzw (T,3,4): SMPL joint world poses of a synthetic walk."""
    sig = TrackerSignals.from_motion(synthetic_motion("walk", seconds=seconds, fps=fps))
    return (np.arange(len(sig.positions)) / fps, sig.positions,
            quat_wxyz_to_xyzw(matrix_to_quaternion_np(sig.rotations)))


class _Client:
    """A protocol v1 client on a real websocket."""

    def __init__(self, ws):
        self.ws = ws

    async def send(self, message) -> None:
        await self.ws.send(message if isinstance(message, (str, bytes)) else json.dumps(message))

    async def recv(self) -> dict:
        return json.loads(await asyncio.wait_for(self.ws.recv(), TIMEOUT))

    async def hello(self, convention="world", rate=60.0, **extra) -> dict:
        await self.send({"type": "hello", "convention": convention, "rate": rate, **extra})
        reply = await self.recv()
        assert reply["type"] == "ready", reply
        return reply

    async def frame(self, seq, time, positions, quats) -> None:
        await self.send(protocol.frame_message(seq, time, positions, quats))

    async def pose(self, seq, time, positions, quats) -> dict:
        await self.frame(seq, time, positions, quats)
        reply = await self.recv()
        assert reply["type"] == "pose" and reply["seq"] == seq, reply
        return reply


def _run(url, scenario):
    async def main():
        async with connect(url, max_size=protocol.MAX_ACCEPTED_BYTES) as ws:
            return await scenario(_Client(ws))

    return asyncio.run(main())


def _finite(reply: dict) -> bool:
    values = [*reply["poses"], *reply["trans"]]
    values += sum(reply.get("bone_rotations", []), []) + reply.get("root_position", [])
    return all(isinstance(v, float) and math.isfinite(v) for v in values)


# ------------------------------------------------------------------ tests ---

def test_hello_gets_ready_with_the_template_body(server, predictor):
    ready = _run(server.url, lambda c: c.hello("openxr", 90))
    assert ready["version"] == 1 and ready["fps"] == 60 and ready["convention"] == "openxr"
    assert ready["calibration"] is None
    np.testing.assert_allclose(ready["rest_joints"], predictor.training_rest_joints, atol=1e-7)


def test_each_frame_gets_one_pose_with_its_seq(server):
    times, pos, quat = _walk_frames(0.5)

    async def scenario(c):
        await c.hello()
        return [await c.pose(i, times[i], pos[i], quat[i]) for i in range(len(times))]

    replies = _run(server.url, scenario)
    assert [r["seq"] for r in replies] == list(range(len(times)))
    assert replies[0]["status"] == "reset" and {r["status"] for r in replies[1:]} == {"ok"}
    assert not any(r["dropped"] for r in replies)  # one frame at a time: nothing overtaken
    assert all(_finite(r) and len(r["poses"]) == 66 and len(r["trans"]) == 3 for r in replies)
    assert "bone_rotations" not in replies[0]  # world convention: poses and trans only
    np.testing.assert_allclose([r["time"] for r in replies], times, atol=1e-12)


def test_a_burst_gets_exactly_one_reply_per_frame_and_the_newest_wins(predictor):
    import threading

    times, pos, quat = _walk_frames(1.0)
    n = len(times)
    entered, gate = threading.Event(), threading.Event()  # hold the model on frame 0 until the burst is in

    def hold(*_):
        entered.set()
        gate.wait(TIMEOUT)

    async def scenario(c):
        await c.hello()
        await c.frame(0, times[0], pos[0], quat[0])
        assert await asyncio.to_thread(entered.wait, TIMEOUT)  # the server is computing frame 0
        for i in range(1, n):  # all at once, while frame 0 is computed
            await c.frame(i, times[i], pos[i], quat[i])
        await asyncio.sleep(1.0)  # let them reach the server (its reader runs while the model is held)
        gate.set()
        return [await c.recv() for _ in range(n)]

    with BackgroundServer(LiveServer(predictor, port=0, listeners=(hold,))) as running:
        replies = _run(running.url, scenario)
    assert [r["type"] for r in replies] == ["pose"] * n
    assert [r["seq"] for r in replies] == list(range(n))  # one each, in order
    # frame 0 alone, then frames 1..n-1 together: the model ran on frame n-1, the others were overtaken
    assert [r["dropped"] for r in replies] == [False] + [True] * (n - 2) + [False]
    for r, t in zip(replies[1:-1], times[1:-1]):
        assert r["poses"] == replies[-1]["poses"] and r["trans"] == replies[-1]["trans"]
        assert r["status"] == replies[-1]["status"] and r["time"] == t  # the newest's pose, its own time and seq
    assert replies[0]["poses"] != replies[-1]["poses"]


BAD_MESSAGES = [
    "not json",
    b"\x00\x01binary",
    "[1, 2, 3]",
    '{"type": "dance"}',
    '{"no": "type"}',
    '{"type": "frame", "seq": 3}',
    '{"type": "frame", "seq": 3, "time": 0.1, "head": {}, "left_wrist": null, "right_wrist": null}',
    '{"type": "reset", "hard": true}',
    '{"type": "hello", "convention": "directx", "rate": 90}',
    "[" * 60000,
    '{"type":"frame","pad":"' + "x" * (70 * 1024) + '"}',  # over 64 KiB
]


def test_every_bad_message_gets_an_error_and_the_connection_goes_on(server):
    times, pos, quat = _walk_frames(0.2)

    async def scenario(c):
        await c.hello()
        out = []
        for k, bad in enumerate(BAD_MESSAGES):
            await c.send(bad)
            error = await c.recv()
            good = await c.pose(k, times[k], pos[k], quat[k])
            out.append((error, good))
        return out

    replies = _run(server.url, scenario)
    for (error, good), bad in zip(replies, BAD_MESSAGES):
        assert error["type"] == "error" and error["message"], bad
        assert good["type"] == "pose" and _finite(good)
    errors = [e["message"] for e, _ in replies]
    assert "malformed JSON" in errors[0] and "binary" in errors[1] and "unknown message type" in errors[3]
    assert "over the 65536-byte limit" in errors[-1]


def test_frame_error_names_its_seq(server):
    async def scenario(c):
        await c.hello()
        await c.send('{"type":"frame","seq":41,"time":"soon","head":null,"left_wrist":null,"right_wrist":null}')
        return await c.recv()

    error = _run(server.url, scenario)
    assert error["type"] == "error" and error["seq"] == 41 and "'time'" in error["message"]


def test_one_mebibyte_message_is_answered_with_an_error(server):
    times, pos, quat = _walk_frames(0.1)

    async def scenario(c):
        await c.hello()
        await c.send("x" * (1 << 20))
        error = await c.recv()
        return error, await c.pose(0, 0.0, pos[0], quat[0])

    error, good = _run(server.url, scenario)
    assert error["type"] == "error" and "1048576 bytes" in error["message"]
    assert good["type"] == "pose"


def test_frames_before_hello_get_errors(server):
    times, pos, quat = _walk_frames(0.1)

    async def scenario(c):
        await c.frame(7, 0.0, pos[0], quat[0])
        error = await c.recv()
        await c.send('{"type":"reset"}')
        error2 = await c.recv()
        await c.hello()
        return error, error2, await c.pose(8, 0.0, pos[0], quat[0])

    error, error2, pose = _run(server.url, scenario)
    assert error["type"] == "error" and error["seq"] == 7 and "before hello" in error["message"]
    assert error2["type"] == "error" and "before hello" in error2["message"]
    assert pose["type"] == "pose"


def test_faulty_frames_are_flagged_and_finite(server):
    times, pos, quat = _walk_frames(1.0)

    async def scenario(c):
        await c.hello()
        out = {}
        for i in range(20):
            await c.pose(i, times[i], pos[i], quat[i])
        nan = {"position": {"x": "NaN", "y": 0, "z": 1}, "rotation": {"x": 0, "y": 0, "z": 0, "w": 1}}
        text = json.dumps(protocol.frame_message(20, times[20], pos[20], quat[20]))
        frame = json.loads(text)
        frame["left_wrist"] = nan
        await c.send(json.dumps(frame).replace('"NaN"', "NaN"))
        out["nan"] = await c.recv()
        frame = protocol.frame_message(21, times[21], pos[21], quat[21])
        frame["head"]["rotation"] = {"x": 0, "y": 0, "z": 0, "w": 0}
        await c.send(frame)
        out["zero quaternion"] = await c.recv()
        frame = protocol.frame_message(22, times[22], pos[22], quat[22])
        frame["right_wrist"] = {"lost": True}
        await c.send(frame)
        out["lost"] = await c.recv()
        frame = protocol.frame_message(23, times[23], pos[23], quat[23])
        frame["head"]["position"]["z"] = None
        await c.send(frame)
        out["null"] = await c.recv()
        out["after"] = [await c.pose(i, times[i], pos[i], quat[i]) for i in range(24, 30)]
        return out

    out = _run(server.url, scenario)
    for name in ("nan", "zero quaternion", "lost", "null"):
        reply = out[name]
        assert reply["type"] == "pose" and reply["status"] in ("degraded", "lost"), (name, reply)
        assert reply["message"] and _finite(reply), name
    assert out["zero quaternion"]["status"] == "lost"  # the head is unusable: the last good pose is held
    assert out["after"][-1]["status"] == "ok" and all(_finite(r) for r in out["after"])


def test_device_convention_poses_come_with_bone_rotations(server, predictor):
    times, pos, quat = _walk_frames(0.3)
    q_wxyz = quat_xyzw_to_wxyz(quat)
    dev_p, dev_q = devices.joint_to_device_poses("unity", pos, q_wxyz, devices.DEFAULT_OFFSETS["quest"])

    async def scenario(c):
        await c.hello("unity", 60, device="quest")
        return [await c.pose(i, times[i], dev_p[i], dev_q[i]) for i in range(len(times))]

    async def world(c):
        await c.hello()
        return [await c.pose(i, times[i], pos[i], quat[i]) for i in range(len(times))]

    unity, reference = _run(server.url, scenario), _run(server.url, world)
    for u, w in zip(unity, reference):
        assert len(u["bone_rotations"]) == 22 and len(u["root_position"]) == 3
        np.testing.assert_allclose(np.linalg.norm(u["bone_rotations"], axis=-1), 1, atol=1e-6)
        # device poses with the hello's offsets give the same body as the joint poses themselves
        np.testing.assert_allclose(u["trans"], w["trans"], atol=1e-4)
        np.testing.assert_allclose(u["poses"], w["poses"], atol=1e-3)
        pelvis = devices.position_from_convention("unity", u["root_position"])
        np.testing.assert_allclose(pelvis, np.add(u["trans"], predictor.training_rest_joints[0]), atol=1e-5)


def test_reset_replies_ready_and_restarts_the_stream(server):
    times, pos, quat = _walk_frames(0.5)

    async def scenario(c):
        await c.hello()
        before = [await c.pose(i, times[i], pos[i], quat[i]) for i in range(10)]
        await c.send('{"type":"reset"}')
        ready = await c.recv()
        after = await c.pose(10, times[10], pos[10], quat[10])
        return before, ready, after

    before, ready, after = _run(server.url, scenario)
    assert before[-1]["status"] == "ok"
    assert ready["type"] == "ready" and after["status"] == "reset"


def test_two_concurrent_clients_are_independent(server):
    times, pos, quat = _walk_frames(0.5)
    other = synthetic_motion("reach", seconds=0.5, seed=3)
    sig = TrackerSignals.from_motion(other)
    pos2, quat2 = sig.positions, quat_wxyz_to_xyzw(matrix_to_quaternion_np(sig.rotations))
    n = len(times)

    async def alone(c):
        await c.hello()
        return [await c.pose(i, times[i], pos[i], quat[i]) for i in range(n)]

    async def together():
        async with connect(server.url) as a, connect(server.url) as b:
            ca, cb = _Client(a), _Client(b)
            await ca.hello()
            await cb.hello("world", 60)
            out_a, out_b = [], []
            for i in range(n):  # interleaved on the same server
                out_b.append(await cb.pose(1000 + i, times[i], pos2[i], quat2[i]))
                out_a.append(await ca.pose(i, times[i], pos[i], quat[i]))
            return out_a, out_b

    solo = _run(server.url, alone)
    out_a, out_b = asyncio.run(together())
    assert [r["seq"] for r in out_b] == [1000 + i for i in range(n)]
    for s, a in zip(solo, out_a):
        assert s["poses"] == a["poses"] and s["trans"] == a["trans"] and s["status"] == a["status"]
    assert out_b[-1]["poses"] != out_a[-1]["poses"]


def _standing(scale: float, seconds: float, fps: float = 60.0, template=NEUTRAL_REST_JOINTS) -> TrackerSignals:
    """A user ``scale`` times the template standing still (arms hanging), soles on the floor z = 0."""
    rest = template * scale
    n = int(seconds * fps)
    poses = np.zeros((n, 22, 3))
    poses[:, 0] = [math.pi / 2, 0, 0]  # BODY_TO_WORLD: upright
    poses[:, 16], poses[:, 17] = [0, 0, -1.2], [0, 0, 1.2]  # arms down
    pelvis_height = rest[0, 1] - (rest[[7, 8, 10, 11], 1].min() - 0.03)  # above the soles
    trans = np.tile(np.array([0.3, -0.2, pelvis_height]) - rest[0], (n, 1))  # AMASS: pelvis - rest pelvis
    assert np.allclose(axis_angle_to_matrix_np(poses[0, 0]), BODY_TO_WORLD)
    return TrackerSignals.from_motion(Motion(poses, trans, rest, fps))


def test_auto_calibration_sends_a_new_ready_with_the_users_body(predictor):
    sig = _standing(1.12, 2.0, template=predictor.training_rest_joints)
    quat = quat_wxyz_to_xyzw(matrix_to_quaternion_np(sig.rotations))

    async def scenario(c):
        return await c.hello(), await _stream(c, 0, 0.0, sig.positions, quat)

    with BackgroundServer(LiveServer(predictor, port=0)) as running:
        first, got = _run(running.url, scenario)
    readies = [m for m in got if m["type"] == "ready"]
    poses = [m for m in got if m["type"] == "pose"]
    assert first["calibration"] is None
    assert len(readies) == 1, "one calibration once standing still for a second"
    cal = readies[0]["calibration"]
    assert cal["source"].startswith("live stream")
    assert cal["body_scale"] == pytest.approx(1.12, rel=0.03)
    ratio = rest_head_height(np.array(readies[0]["rest_joints"])) / rest_head_height(predictor.training_rest_joints)
    assert ratio == pytest.approx(1.12, rel=0.03)
    assert len(poses) == len(sig.positions) and all(_finite(p) for p in poses)


def test_auto_calibration_of_a_user_who_never_stands_still_uses_the_moving_estimate(predictor):
    """A walk from the first frame: no still window in 10 s, so the upright head of the moving user sizes
    the avatar (as the offline pipeline does) and a ready follows."""
    times, pos, quat = _walk_frames(11.0, fps=30.0)

    async def scenario(c):
        await c.hello(rate=30.0)
        return await _stream(c, 0, 0.0, pos, quat, fps=30.0)

    with BackgroundServer(LiveServer(predictor, port=0)) as running:
        got = _run(running.url, scenario)
    readies = [m for m in got if m["type"] == "ready"]
    assert [m for m in got if m["type"] == "error"] == []
    assert len(readies) == 1 and readies[0]["calibration"]["head_source"] == "moving"
    first = next(k for k, m in enumerate(got) if m["type"] == "ready")
    assert [m for m in got[:first] if m["type"] == "pose"][-1]["time"] >= 10.0  # after the still-pose search
    walker = synthetic_motion("walk", seconds=1.0).rest_joints  # the neutral skeleton walks
    ratio = rest_head_height(np.array(readies[0]["rest_joints"])) / rest_head_height(walker)
    assert ratio == pytest.approx(1.0, abs=0.04)


async def _stream(c, seq0, t0, positions, quats, fps=60.0) -> list[dict]:
    """Send frames one at a time; every message received meanwhile (poses, readies, errors), in order."""
    got = []
    for i in range(len(positions)):
        await c.frame(seq0 + i, t0 + i / fps, positions[i], quats[i])
        while True:
            got.append(await c.recv())
            if got[-1]["type"] == "pose" and got[-1]["seq"] == seq0 + i:
                break
    return got


def test_calibrate_request_fails_with_residuals_when_the_user_never_stands_still(server):
    times, pos, quat = _walk_frames(6.5)

    async def scenario(c):
        await c.hello()
        await c.send('{"type":"calibrate"}')  # nothing yet: it waits for the next seconds
        return await _stream(c, 0, 0.0, pos, quat)

    got = _run(server.url, scenario)
    errors = [(k, m) for k, m in enumerate(got) if m["type"] == "error"]
    assert [m["type"] for m in got].count("ready") == 0
    assert len(errors) == 1 and "calibration failed" in errors[0][1]["message"]
    assert "head speed" in errors[0][1]["message"] and "next 5 s" in errors[0][1]["message"]
    before = [m for m in got[:errors[0][0]] if m["type"] == "pose"]
    assert before[-1]["time"] >= 5.0  # only once the wait is over


@pytest.fixture(scope="module")
def file_server(predictor):
    """A server with a calibration file: no auto-calibration, so only requests calibrate."""
    cal = Calibration(floor_z=0.0, head_height=1.4, height=1.6, arm_span=None, body_scale=1.0,
                      rest_joints=predictor.training_rest_joints, source="file")
    with BackgroundServer(LiveServer(predictor, port=0, calibration=cal)) as running:
        yield running


def test_calibrate_request_uses_the_recent_frames(file_server, predictor):
    sig = _standing(0.9, 1.5, template=predictor.training_rest_joints)
    quat = quat_wxyz_to_xyzw(matrix_to_quaternion_np(sig.rotations))

    async def scenario(c):
        ready = await c.hello()
        got = await _stream(c, 0, 0.0, sig.positions, quat)
        await c.send('{"type":"calibrate"}')
        return ready, got, await c.recv()

    first, got, ready = _run(file_server.url, scenario)
    assert first["calibration"]["source"] == "file" and all(m["type"] == "pose" for m in got)
    assert ready["type"] == "ready" and ready["calibration"]["source"].startswith("live stream")
    assert ready["calibration"]["body_scale"] == pytest.approx(0.9, rel=0.03)


def test_calibrate_request_waits_for_the_user_to_stand_still(file_server, predictor):
    sig = _standing(1.05, 2.0, template=predictor.training_rest_joints)
    quat = quat_wxyz_to_xyzw(matrix_to_quaternion_np(sig.rotations))
    times, wpos, wquat = _walk_frames(1.0)

    async def scenario(c):
        await c.hello()
        walking = await _stream(c, 0, 0.0, wpos, wquat)
        await c.send('{"type":"calibrate"}')  # while walking: not now
        standing = await _stream(c, 100, 1.5, sig.positions, quat)
        return walking, standing

    walking, standing = _run(file_server.url, scenario)
    assert all(m["type"] == "pose" for m in walking)
    readies = [m for m in standing if m["type"] == "ready"]
    assert len(readies) == 1 and readies[0]["calibration"]["body_scale"] == pytest.approx(1.05, rel=0.03)
    assert not [m for m in standing if m["type"] == "error"]
    after = standing[standing.index(readies[0]) + 1]
    assert after["type"] == "pose" and after["status"] == "reset"  # the stream restarts on the new body


def test_calibration_file_sets_the_body_for_every_connection(predictor):
    rest = predictor.training_rest_joints * 1.1
    cal = Calibration(floor_z=0.02, head_height=1.6, height=1.8, arm_span=None, body_scale=1.1, rest_joints=rest,
                      source="me.json")
    with BackgroundServer(LiveServer(predictor, port=0, calibration=cal)) as running:
        ready = _run(running.url, lambda c: c.hello())
    np.testing.assert_allclose(ready["rest_joints"], rest, atol=1e-7)
    assert ready["calibration"]["source"] == "me.json" and ready["calibration"]["floor_z"] == pytest.approx(0.02)


@pytest.mark.parametrize("host", ["0.0.0.0", "192.168.1.5", "example.org", "::"])
def test_remote_host_is_refused_without_allow_remote(host, predictor):
    assert not is_loopback(host)
    with pytest.raises(RemoteHostError, match="--allow-remote"):
        LiveServer(predictor, host=host, port=0)
    check_host(host, allow_remote=True)  # allowed when asked for


@pytest.mark.parametrize("host", ["127.0.0.1", "127.0.0.2", "localhost", "::1"])
def test_loopback_hosts_are_allowed(host):
    assert is_loopback(host)
    check_host(host, allow_remote=False)


def test_cli_refuses_a_remote_host_before_loading_anything(capsys):
    assert cli_main(["live", "serve", "--host", "0.0.0.0", "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert "not a loopback address" in err and "--allow-remote" in err


def test_server_needs_a_three_input_model():
    torch.manual_seed(0)
    four = Predictor(build_model("default", 4, embed_dim=32, num_heads=4, ff_dim=64))
    with pytest.raises(ValueError, match="3-input"):
        LiveServer(four, port=0)


def test_listeners_get_the_avatars_joints_of_every_pose(predictor):
    from avatarposer.geometry.fk import forward_kinematics_np

    seen = []
    times, pos, quat = _walk_frames(0.2)

    def listener(client, joints, tracker_positions, tracker_quaternions, status, frames):
        seen.append((client, joints.copy(), tracker_positions.copy(), status))

    async def scenario(c):
        await c.hello()
        return [await c.pose(i, times[i], pos[i], quat[i]) for i in range(len(times))]

    with BackgroundServer(LiveServer(predictor, port=0, listeners=(listener,))) as running:
        replies = _run(running.url, scenario)
    assert len(seen) == len(replies)
    for (client, joints, trackers, status), reply in zip(seen, replies):
        local = axis_angle_to_matrix_np(np.reshape(reply["poses"], (22, 3)))
        expected, _ = forward_kinematics_np(local, reply["trans"], predictor.training_rest_joints)
        np.testing.assert_allclose(joints, expected, atol=1e-5)
        assert status == reply["status"]
    np.testing.assert_allclose(seen[-1][2], pos[len(times) - 1], atol=1e-12)  # world convention: trackers as sent


def test_view_listener_draws_into_a_real_live_view():
    from avatarposer.cli.live import _view_listener

    listener, live = _view_listener(0)
    try:
        joints = NEUTRAL_REST_JOINTS + [0, 0, 1]
        quats = np.array([[1.0, 0, 0, 0], [np.nan] * 4, [0.0, 0, 0, 0]])
        trackers = np.array([[0, 0, 1.6], [np.nan] * 3, [0.3, 0, 1]])
        listener(1, joints, trackers, quats, "degraded")
        listener(1, joints, trackers, quats, "ok", 3)  # one pose answering three frames (two overtaken)
        assert live.received_frames == 4  # frames, not model runs
    finally:
        live.close()


def test_a_client_that_sends_without_reading_still_gets_every_reply(predictor, monkeypatch):
    from avatarposer.live import server as server_module

    monkeypatch.setattr(server_module, "MAX_INBOX", 8)  # the server stops reading after 8 unanswered messages
    times, pos, quat = _walk_frames(1.0)

    async def scenario(c):
        await c.hello()
        for i in range(len(times)):
            await c.frame(i, times[i], pos[i], quat[i])
            if i % 10 == 0:
                await c.send("junk")
        return [await c.recv() for _ in range(len(times) + 6)]

    with BackgroundServer(LiveServer(predictor, port=0)) as running:
        replies = _run(running.url, scenario)
    assert [r["seq"] for r in replies if r["type"] == "pose"] == list(range(len(times)))
    assert sum(r["type"] == "error" for r in replies) == 6


def _free_port() -> int:
    """A loopback TCP port that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _serve_process(port: int, *args: str):
    """``avatarposer live serve --port PORT ARGS`` as a real process (its own session), once it accepts connections."""
    import os
    import subprocess
    import sys
    import time

    proc = subprocess.Popen([sys.executable, "-m", "avatarposer.cli", "live", "serve", "--port", str(port), *args],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=dict(os.environ),
                            start_new_session=True)
    deadline = time.monotonic() + 180
    while True:
        if proc.poll() is not None:
            raise AssertionError(f"the server exited: {proc.stdout.read()}")
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return proc
        except OSError:
            if time.monotonic() > deadline:
                proc.kill()
                raise AssertionError("the server did not start within 180 s") from None
            time.sleep(0.2)


@pytest.mark.slow
def test_serve_command_runs_with_a_calibration_file_and_vmc(tmp_path, predictor):
    """``avatarposer live serve`` as a real process: ready carries the file's body, VMC bundles go out."""
    from pythonosc.osc_bundle import OscBundle

    from avatarposer.live import vmc
    from avatarposer.learn.checkpoint import load_checkpoint

    shipped = load_checkpoint("default").training_rest_joints
    cal = Calibration(floor_z=0.0, head_height=1.5, height=1.7, arm_span=None, body_scale=0.95,
                      rest_joints=shipped * 0.95, source="me")
    cal.save(tmp_path / "me.json")
    port = _free_port()
    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.bind(("127.0.0.1", 0))
    receiver.settimeout(30)
    proc = _serve_process(port, "--calibration", str(tmp_path / "me.json"),
                          "--vmc", f"127.0.0.1:{receiver.getsockname()[1]}")
    try:
        times, pos, quat = _walk_frames(0.1)

        async def scenario(c):
            ready = await c.hello()
            return ready, [await c.pose(i, times[i], pos[i], quat[i]) for i in range(3)]

        ready, poses = _run(f"ws://127.0.0.1:{port}", scenario)
        assert ready["calibration"]["source"] == "me"
        np.testing.assert_allclose(ready["rest_joints"], shipped * 0.95, atol=1e-6)
        assert len(poses) == 3 and all(_finite(p) for p in poses)
        for _ in range(3):  # one bundle per pose: root, 22 bones, OK, T
            bundle = OscBundle(receiver.recv(65536))
            addresses = [m.address for m in bundle]
            assert addresses == [vmc.ROOT_ADDRESS, *[vmc.BONE_ADDRESS] * 22, vmc.OK_ADDRESS, vmc.TIME_ADDRESS]
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=30)
        receiver.close()
    assert "protocol v1 on ws://127.0.0.1" in out and "calibration" in out


@pytest.mark.slow
def test_serve_workers_share_the_port_and_stop_together():
    """``--workers 2``: two server processes on one port (SO_REUSEPORT); every client is served;
    SIGTERM to the parent stops both."""
    import os
    import subprocess
    import time

    port = _free_port()
    proc = _serve_process(port, "--workers", "2")
    try:
        time.sleep(3.0)  # the second worker may bind a moment later
        times, pos, quat = _walk_frames(0.1)

        async def scenario(c):
            await c.hello()
            return await c.pose(0, times[0], pos[0], quat[0])

        replies = [_run(f"ws://127.0.0.1:{port}", scenario) for _ in range(6)]
        assert all(_finite(r) for r in replies)
        workers = subprocess.run(["pgrep", "-s", str(os.getpgid(proc.pid)), "-f", "live serve"],
                                 capture_output=True, text=True).stdout.split()
        assert len(workers) == 2, workers
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=60)
    time.sleep(1.0)
    left = subprocess.run(["pgrep", "-f", f"live serve --port {port}"], capture_output=True, text=True).stdout.split()
    assert left == [], f"workers left running: {left}\n{out}"


# --------------------------------------------- hostile input cannot stall the server (issue 18) ---

@pytest.mark.parametrize("first", [3e14, 1e16, 1e300, -1e308, 1e308, 5e-324])
def test_extreme_timestamps_get_an_error_or_a_pose_and_the_server_goes_on(server, first):
    """A 3e14 s timestamp pinned a core for good (1/60 s added to it no longer changes it)."""
    times, pos, quat = _walk_frames(0.2)

    async def scenario(c):
        await c.hello()
        await c.frame(0, first, pos[0], quat[0])
        reply = await c.recv()  # within TIMEOUT, never a hang
        later = [await c.pose(i, times[i], pos[i], quat[i]) for i in range(1, 4)]
        return reply, later

    reply, later = _run(server.url, scenario)
    if abs(first) > 1e9:
        assert reply["type"] == "error" and reply["seq"] == 0 and "1e+09" in reply["message"], reply
        assert len(reply["message"]) < 200  # no 300-digit number
    else:
        assert reply["type"] == "pose", reply
    assert all(_finite(r) for r in later)


def test_equal_times_and_a_million_frame_gap_are_answered(server):
    times, pos, quat = _walk_frames(0.2)

    async def scenario(c):
        await c.hello()
        first = await c.pose(0, 1.0, pos[0], quat[0])
        same = await c.pose(1, 1.0, pos[1], quat[1])
        replies = []
        for seq, t in ((2, 1.0 + 1e6 / 60), (3, 1.0 + 1e6 / 60 + 1 / 60)):
            await c.frame(seq, t, pos[seq], quat[seq])
            reply = await c.recv()
            while reply["type"] == "error" and "auto-calibration" in reply["message"]:  # 10 s of stream passed
                reply = await c.recv()
            replies.append(reply)
        return (first, same, *replies)

    first, same, jump, after = _run(server.url, scenario)
    assert same["status"] == "degraded" and "did not increase" in same["message"]
    assert jump["status"] == "reset" and after["status"] == "ok"


def _raw_handshake(port: int, host: str, origin: str | None = None, path: str = "/") -> str:
    """The status line of a websocket upgrade request sent over a plain socket (any Host header)."""
    lines = [f"GET {path} HTTP/1.1", f"Host: {host}", "Upgrade: websocket", "Connection: Upgrade",
             "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==", "Sec-WebSocket-Version: 13"]
    if origin is not None:
        lines.append(f"Origin: {origin}")
    with socket.create_connection(("127.0.0.1", port), timeout=TIMEOUT) as s:
        s.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
        return s.recv(4096).decode("latin-1").split("\r\n", 1)[0]


@pytest.mark.parametrize("origin, host", [("http://evil.example", "127.0.0.1:{port}"), ("null", "127.0.0.1:{port}"),
                                          (None, "evil.example:{port}"), (None, "evil.example")])
def test_web_pages_and_rebound_hosts_get_403(server, origin, host):
    port = server.server.port
    before = server.server.refused
    assert " 403 " in _raw_handshake(port, host.format(port=port), origin)
    assert server.server.refused == before + 1


def test_repeated_host_or_origin_headers_get_403(server):
    port = server.server.port
    assert " 403 " in _raw_handshake(port, f"127.0.0.1:{port}\r\nHost: evil.example")
    assert " 403 " in _raw_handshake(port, f"127.0.0.1:{port}", f"http://a.example\r\nOrigin: http://b.example")


def test_native_clients_and_allowed_origins_connect(predictor):
    with BackgroundServer(LiveServer(predictor, port=0, allowed_origins=["http://localhost:8080"])) as running:
        port = running.server.port
        assert " 101 " in _raw_handshake(port, f"127.0.0.1:{port}")
        assert " 101 " in _raw_handshake(port, f"localhost:{port}", "http://localhost:8080")
        assert " 403 " in _raw_handshake(port, f"localhost:{port}", "http://localhost:8081")


def _refused(server: LiveServer, others: int = 0) -> tuple[dict, int]:
    """The first message and the close code a silent connection gets, after ``others`` clients said hello."""
    async def main(url):
        async with contextlib.AsyncExitStack() as stack:
            for _ in range(others):
                await _Client(await stack.enter_async_context(connect(url))).hello()
            async with connect(url) as ws:
                reply = json.loads(await asyncio.wait_for(ws.recv(), TIMEOUT))
                await asyncio.wait_for(ws.wait_closed(), TIMEOUT)
                return reply, ws.close_code

    with BackgroundServer(server) as running:
        return asyncio.run(main(running.url))


def test_the_client_over_max_clients_gets_an_error_and_is_closed(predictor):
    reply, code = _refused(LiveServer(predictor, port=0, max_clients=2), others=2)
    assert reply["type"] == "error" and "max-clients" in reply["message"] and code == 1013


def test_a_connection_that_never_says_hello_is_closed(predictor):
    reply, code = _refused(LiveServer(predictor, port=0, hello_timeout=0.3))
    assert reply["type"] == "error" and "no hello within 0.3 s" in reply["message"] and code == 1008


@pytest.mark.slow
def test_calibrate_right_after_reset_is_answered_without_frames(server):
    async def scenario(c):
        await c.hello()
        await c.send({"type": "reset"})
        assert (await c.recv())["type"] == "ready"
        await c.send({"type": "calibrate"})
        return await c.recv()  # within CALIBRATE_WAIT_SECONDS + a retry, not never

    reply = _run(server.url, scenario)
    assert reply["type"] == "error" and reply["message"].startswith("calibration failed"), reply


def test_hello_streams_share_one_inference_session(server):
    """A hello builds no new onnxruntime session (150-200 ms each, which stalled every other client)."""
    from avatarposer.runtime.streaming import StreamingPoser

    a = StreamingPoser(server.server.predictor, server.server.template_rest)
    b = StreamingPoser(server.server.predictor, server.server.template_rest)
    assert a._causal._session is b._causal._session


def test_vmc_has_one_driver(predictor):
    from test_live_vmc import _Receiver

    from avatarposer.live import vmc

    receiver = _Receiver()
    sender = vmc.VmcSender("127.0.0.1", receiver.port)
    times, pos, quat = _walk_frames(0.2)

    async def main(url):
        async with connect(url) as a, connect(url) as b, connect(url) as c:
            first, second, third = _Client(a), _Client(b), _Client(c)
            await first.hello(vmc=True)
            await second.send({"type": "hello", "convention": "world", "rate": 60, "vmc": True})
            refused = await second.recv()
            await third.hello()  # did not ask: streams, but does not drive VMC
            for i in range(5):
                await first.pose(i, times[i], pos[i], quat[i])
                await third.pose(i, 100 + times[i], pos[i], quat[i])
            return refused

    try:
        with BackgroundServer(LiveServer(predictor, port=0, vmc=sender)) as running:
            refused = asyncio.run(main(running.url))
        stamps = [t[0] for t in receiver.wait_for(vmc.TIME_ADDRESS, 5)]
    finally:
        sender.close()
        receiver.close()
    assert refused["type"] == "error" and "already driven by client" in refused["message"]
    assert len(stamps) == 5 and max(stamps) < 50  # only the first client's poses (times < 1 s)
