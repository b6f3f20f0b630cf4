"""Tests of the drop-in clients in clients/: the Blender add-on and the Unity script.

* Blender (``clients/blender/avatarposer_live.py``): its bpy-free part is imported as a plain
  module. Its RFC 6455 client talks to a real ``websockets`` server and to the real live server.
  In real Blender (PyPI ``bpy`` in .venv-blender, which scripts/test.sh installs, or a ``blender``
  binary) the add-on is installed from the preferences, imports the project's BVH, streams three
  scene objects to the real server and poses the armature and the empties: every bone is checked
  against ``fk.forward_kinematics_np`` of the library's pose for the same frames. Where real
  Blender cannot run, stand-ins evaluate the empties and the armature the way Blender does
  (parent chains, ``matrix_basis``) instead.
* Unity (``clients/unity/AvatarPoserClient.cs``): compiled with Mono's C# compiler against the stub
  UnityEngine types at the end of this file (Unity's quaternion and Transform semantics), then run:
  its JSON and protocol code, the retargeting and IK math against ``devices.bone_rotations`` and FK,
  and the MonoBehaviour itself, streaming through the real live server. Skips without ``mcs``
  (Debian: ``apt-get install mono-mcs``).
"""
from __future__ import annotations

import asyncio
import contextlib
import functools
import importlib.util
import json
import math
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from avatarposer.headset import devices
from avatarposer.geometry.fk import forward_kinematics_np
from avatarposer.live import protocol
from avatarposer.live.server import BackgroundServer, LiveServer
from avatarposer.learn.checkpoint import load_checkpoint
from avatarposer.data.motion import Motion
from avatarposer.data.retarget import UNIT_SCALES, Y_UP_TO_Z_UP, export_bvh
from avatarposer.geometry.rotations import (axis_angle_to_matrix_np, axis_angle_to_quaternion_np,
                                            matrix_to_quaternion_np, quat_wxyz_to_xyzw)
from avatarposer.geometry.skeleton import BODY_TO_WORLD, JOINT_NAMES, NEUTRAL_REST_JOINTS, PARENTS, Skeleton
from avatarposer.data.synthetic import synthetic_motion


REPO = Path(__file__).resolve().parents[1]
ADDON = REPO / "clients" / "blender" / "avatarposer_live.py"
UNITY_SCRIPT = REPO / "clients" / "unity" / "AvatarPoserClient.cs"
TRACKED = (15, 20, 21)


def _load_addon():
    spec = importlib.util.spec_from_file_location("avatarposer_live", ADDON)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


addon = _load_addon()


def _random_pose(rng, scale=0.6):
    """(22,3) axis-angle: random joints, the root roughly upright; (3,) trans [m]."""
    poses = scale * rng.standard_normal((22, 3))
    poses[0] = (Rotation.from_rotvec(rng.standard_normal(3) * 0.5) * Rotation.from_matrix(BODY_TO_WORLD)).as_rotvec()
    return poses, rng.uniform(-1, 1, 3) + (0, 0, 0.9)


def _homogeneous(rotation, translation):
    m = np.eye(4)
    m[:3, :3] = rotation
    m[:3, 3] = translation
    return m


def _quat_matrix_wxyz(q):
    return Rotation.from_quat(quat_wxyz_to_xyzw(np.asarray(q))).as_matrix()


# ================================================================ Blender: tables and math ===

def test_addon_imports_without_blender_and_carries_the_project_tables():
    assert addon.bpy is None
    assert {"name", "blender", "category", "version", "location"} <= set(addon.bl_info)
    assert addon.JOINT_NAMES == JOINT_NAMES and addon.PARENTS == PARENTS
    np.testing.assert_array_equal(addon.BODY_TO_WORLD, BODY_TO_WORLD)
    # the add-on's world -> OpenXR axes are the inverse of devices' OpenXR -> world
    np.testing.assert_array_equal(addon.WORLD_TO_OPENXR, devices.XR_TO_WORLD.T)


def test_addon_rotations_match_the_project_helpers():
    rng = np.random.default_rng(0)
    axis = rng.standard_normal((200, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angles = np.concatenate([rng.uniform(0, math.pi, 190), [0.0, 1e-9, 1e-6, 1e-4, math.pi - 1e-6, math.pi,
                                                             0.5, 1.0, 2.0, 3.0]])
    aa = axis * angles[:, None]
    q = addon.axis_angle_to_quaternion(aa)
    expected = axis_angle_to_quaternion_np(aa)
    np.testing.assert_allclose(np.abs((q * expected).sum(-1)), 1.0, atol=1e-12)  # same rotation, +-q
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(addon.quaternion_to_matrix(q), axis_angle_to_matrix_np(aa), atol=1e-12)
    m = Rotation.random(300, random_state=1).as_matrix()
    m = np.concatenate([m, Rotation.from_rotvec(axis[:20] * math.pi).as_matrix(), np.eye(3)[None]])  # w = 0, w = 1
    back = addon.matrix_to_quaternion(m)
    assert (back[:, 0] >= 0).all()
    np.testing.assert_allclose(addon.quaternion_to_matrix(back), m, atol=1e-12)
    np.testing.assert_allclose(np.abs((back * matrix_to_quaternion_np(m)).sum(-1)), 1.0, atol=1e-12)


def _blender_world_of_empties(root_world, locations, rotations):
    """Blender's parenting with identity parent-inverse: world_j = world_parent @ T(loc_j) @ R(rot_j)."""
    world = []
    for j in range(22):
        parent = root_world if j == 0 else world[PARENTS[j]]
        world.append(parent @ _homogeneous(_quat_matrix_wxyz(rotations[j]), locations[j]))
    return np.stack(world)


def test_empties_follow_smpl_forward_kinematics(stub_blender):
    rng = np.random.default_rng(2)
    rest = NEUTRAL_REST_JOINTS * rng.uniform(0.85, 1.15)
    for _ in range(5):
        poses, trans = _random_pose(rng)
        locations, rotations = addon.empty_transforms(poses.ravel(), trans, rest)
        pos, rot = forward_kinematics_np(axis_angle_to_matrix_np(poses), trans, rest)
        world = _blender_world_of_empties(np.eye(4), locations, rotations)
        np.testing.assert_allclose(world[:, :3, 3], pos, atol=1e-12)
        np.testing.assert_allclose(world[:, :3, :3], rot, atol=1e-12)
        # the root empty places the whole avatar: moved root = moved FK
        root = _homogeneous(Rotation.from_euler("z", 40, degrees=True).as_matrix(), (2.0, -1.0, 0.5))
        moved = _blender_world_of_empties(root, locations, rotations)
        np.testing.assert_allclose(moved[:, :3, 3], pos @ root[:3, :3].T + root[:3, 3], atol=1e-12)


def _blender_pose_bones(rest_matrices, basis_locations, basis_rotations):
    """Blender's pose evaluation (armature space): pose_j = pose_p @ rest_p^-1 @ rest_j @ basis_j."""
    pose = []
    for j in range(22):
        basis = _homogeneous(_quat_matrix_wxyz(basis_rotations[j]), basis_locations[j])
        if j == 0:
            pose.append(rest_matrices[0] @ basis)
        else:
            p = PARENTS[j]
            pose.append(pose[p] @ np.linalg.inv(rest_matrices[p]) @ rest_matrices[j] @ basis)
    return np.stack(pose)


def _bone_rest(rest, rng_seed):
    """Bone rest matrices as Blender's BVH importer leaves them: heads at the upright T-pose (armature
    space z-up, metres), bone rolls arbitrary."""
    rolls = Rotation.random(22, random_state=rng_seed).as_matrix()
    return np.stack([_homogeneous(r, BODY_TO_WORLD @ h) for r, h in zip(rolls, rest)])


def test_armature_basis_poses_any_rig_like_forward_kinematics(stub_blender):
    """Any bone rolls: the posed heads are the FK joints, every bone turns with its joint, and the armature
    object's transform places the result."""
    rng = np.random.default_rng(3)
    rest = NEUTRAL_REST_JOINTS * 1.07
    bone_rest = _bone_rest(rest, 4)
    obj = _homogeneous(Rotation.from_euler("z", 30, degrees=True).as_matrix(), (1.0, 2.0, 0.0))
    for _ in range(4):
        poses, trans = _random_pose(rng)
        locations, rotations = addon.armature_basis(poses, trans, rest, bone_rest)
        assert np.abs(locations[1:]).max() == 0.0  # only the root bone moves
        posed = _blender_pose_bones(bone_rest, locations, rotations)
        pos, rot = forward_kinematics_np(axis_angle_to_matrix_np(poses), trans, rest)
        np.testing.assert_allclose(posed[:, :3, 3], pos, atol=1e-9)
        np.testing.assert_allclose(posed[:, :3, :3], rot @ BODY_TO_WORLD.T @ bone_rest[:, :3, :3], atol=1e-9)
        world = obj @ posed
        np.testing.assert_allclose(world[:, :3, 3], pos @ obj[:3, :3].T + obj[:3, 3], atol=1e-9)


def test_armature_basis_keeps_the_armatures_own_bone_lengths(stub_blender):
    """An armature of another body: the root goes to the pelvis, bones turn as the joints do, lengths stay."""
    rng = np.random.default_rng(6)
    rest, other = NEUTRAL_REST_JOINTS, NEUTRAL_REST_JOINTS * 0.9
    bone_rest = _bone_rest(other, 7)
    poses, trans = _random_pose(rng)
    locations, rotations = addon.armature_basis(poses, trans, rest, bone_rest)
    posed = _blender_pose_bones(bone_rest, locations, rotations)
    pos, rot = forward_kinematics_np(axis_angle_to_matrix_np(poses), trans, rest)
    np.testing.assert_allclose(posed[0, :3, 3], pos[0], atol=1e-9)
    np.testing.assert_allclose(posed[:, :3, :3], rot @ BODY_TO_WORLD.T @ bone_rest[:, :3, :3], atol=1e-9)
    other_pos, _ = forward_kinematics_np(axis_angle_to_matrix_np(poses), trans + rest[0] - other[0], other)
    np.testing.assert_allclose(posed[:, :3, 3], other_pos, atol=1e-9)
    with pytest.raises(ValueError, match=r"bone_rest must have shape \(22, 4, 4\)"):
        addon.armature_basis(poses, trans, rest, bone_rest[:21])


def test_blender_vr_poses_convert_to_openxr_as_the_server_reads_them():
    """A device pose in Blender's z-up world, sent as OpenXR, gives the server the same joint as applying
    the device offset in the world directly."""
    rng = np.random.default_rng(8)
    rot = Rotation.random(3, random_state=9)
    positions = rng.uniform(-1, 1, (3, 3)) + (0, 0, 1.2)
    quats_wxyz = matrix_to_quaternion_np(rot.as_matrix())
    sent_p, sent_q = zip(*(addon.world_to_openxr_pose(p, q) for p, q in zip(positions, quats_wxyz)))
    sent_p, sent_q = np.stack(sent_p), np.stack(sent_q)
    np.testing.assert_allclose(sent_p, devices.position_to_convention("openxr", positions), atol=1e-12)
    offsets = devices.DEFAULT_OFFSETS["quest"]
    joint_p, joint_q = devices.device_to_joint_poses("openxr", sent_p, sent_q, offsets)
    for k, off in enumerate((offsets.head, offsets.left_wrist, offsets.right_wrist)):
        r_device = rot[k].as_matrix()
        np.testing.assert_allclose(joint_p[k], positions[k] + r_device @ off.translation, atol=1e-9)
        np.testing.assert_allclose(_quat_matrix_wxyz(joint_q[k]), r_device @ off.rotation, atol=1e-9)
    # a non-unit quaternion stays non-unit by the same factor (the server flags it)
    _, q = addon.world_to_openxr_pose(positions[0], 2.0 * quats_wxyz[0])
    assert np.linalg.norm(q) == pytest.approx(2.0)


def _axis(name: str) -> np.ndarray:
    v = np.zeros(3)
    v["XYZ".index(name[-1])] = -1.0 if name.startswith("-") else 1.0
    return v


def test_bvh_import_settings_undo_the_export(tmp_path):
    """import_anim.bvh maps the file's forward (axis_forward) to Blender's +Y and its up to +Z: that must
    be the export's y-up -> z-up map, and global_scale its unit."""
    settings = addon.BVH_IMPORT_SETTINGS
    fwd, up = _axis(settings["axis_forward"]), _axis(settings["axis_up"])
    file_to_blender = np.stack([np.cross(fwd, up), fwd, up])  # rows: Blender x, y, z in file axes
    np.testing.assert_array_equal(file_to_blender, Y_UP_TO_Z_UP)
    for unit, scale in addon.BVH_UNIT_SCALES.items():
        assert scale == UNIT_SCALES[unit]
    motion = synthetic_motion("walk", seconds=0.1)
    text = export_bvh(motion, tmp_path / "walk.bvh").read_text()
    names = [line.split()[1] for line in text.splitlines() if line.strip().split()[:1] in (["ROOT"], ["JOINT"])]
    assert sorted(names) == sorted(addon.JOINT_NAMES)  # the bones the add-on drives, by name (depth-first order)


def test_addon_frames_are_protocol_v1_and_mark_lost_trackers():
    positions = np.array([[0.0, -0.1, 1.6], [0.3, 0.1, 1.0], [np.nan, 0.0, 1.0]])
    quats = np.array([[0.0, 0.0, 0.0, 1.0], [0.5, 0.5, 0.5, 0.5], [0.0, 0.0, 0.0, 1.0]])
    msg = addon.frame_message(17, 0.1889, positions, quats, lost=(False, True, False))
    frame = protocol.parse_message(json.dumps(msg))
    assert isinstance(frame, protocol.Frame) and frame.seq == 17 and frame.time == 0.1889
    np.testing.assert_array_equal(frame.lost, [False, True, True])  # marked lost, and NaN
    np.testing.assert_array_equal(frame.positions[0], positions[0])
    np.testing.assert_array_equal(frame.quaternions_xyzw[0], quats[0])
    hello = protocol.parse_message(json.dumps(addon.hello_message("openxr", 72)))
    assert hello == protocol.Hello("openxr", 72.0)
    with pytest.raises(ValueError, match=r"positions \(3, 3\)"):
        addon.frame_message(0, 0.0, positions[:2], quats)


def test_addon_reads_server_messages_and_rejects_bad_ones():
    rest = NEUTRAL_REST_JOINTS
    ready = addon.parse_server_message(protocol.encode(protocol.ready_message(rest, fps=60, convention="world",
                                                                              calibration=None)))
    np.testing.assert_allclose(ready["rest_joints"], rest, atol=1e-7)
    local = axis_angle_to_matrix_np(np.full((22, 3), 0.1))
    fields = protocol.pose_fields(local, np.array([0.1, 0.2, 0.3]), rest, "world")
    pose = addon.parse_server_message(protocol.encode(protocol.pose_message(3, 0.05, "ok", fields)))
    assert pose["poses"].shape == (22, 3) and pose["seq"] == 3
    np.testing.assert_allclose(pose["poses"], 0.1, atol=1e-7)
    for bad, why in [("{", "malformed JSON"), ('{"type":"nope"}', "unknown message"), ("[1]", "unknown message"),
                     ('{"type":"pose","poses":[1,2],"trans":[0,0,0]}', r"pose.poses .*shape \(66,\)"),
                     ('{"type":"ready","rest_joints":"x"}', "ready.rest_joints")]:
        with pytest.raises(addon.ProtocolError, match=why):
            addon.parse_server_message(bad)


# ============================================================ Blender: the RFC 6455 client ===

@contextlib.contextmanager
def _websockets_server(handler, **kwargs):
    """A real ``websockets`` server on a free loopback port, in a thread; yields its ws:// URL."""
    from websockets.asyncio.server import serve

    started, state = threading.Event(), {}

    async def main():
        stop = asyncio.Event()
        state["loop"], state["stop"] = asyncio.get_running_loop(), stop
        async with serve(handler, "127.0.0.1", 0, compression=None, **kwargs) as server:
            state["port"] = server.sockets[0].getsockname()[1]
            started.set()
            await stop.wait()

    thread = threading.Thread(target=asyncio.run, args=(main(),), daemon=True)
    thread.start()
    assert started.wait(10), "the test websockets server did not start"
    try:
        yield f"ws://127.0.0.1:{state['port']}"
    finally:
        state["loop"].call_soon_threadsafe(state["stop"].set)
        thread.join(10)


def test_encode_frame_layout_and_masking():
    mask = b"\x01\x02\x03\x04"
    assert addon.mask_payload(addon.mask_payload(b"hello world", mask), mask) == b"hello world"
    assert addon.mask_payload(b"\x00\x00\x00\x00\x00", mask) == b"\x01\x02\x03\x04\x01"
    for n, header in [(0, b"\x81\x80"), (125, b"\x81\xfd"), (126, b"\x81\xfe\x00\x7e"), (65535, b"\x81\xfe\xff\xff"),
                      (65536, b"\x81\xff" + (65536).to_bytes(8, "big"))]:
        frame = addon.encode_frame(addon.OP_TEXT, b"a" * n, mask)
        assert frame.startswith(header + mask) and len(frame) == len(header) + 4 + n
    assert addon.accept_key("dGhlIHNhbXBsZSBub25jZQ==") == "s3pPLMBiTxaQ9kYGzzhZRbK+xOo="  # RFC 6455 1.3


def test_websocket_round_trips_text_of_every_length_class():
    closes = []

    async def echo(ws):
        async for message in ws:
            await ws.send(message)
        closes.append(ws.close_code)

    with _websockets_server(echo, max_size=None) as url:
        ws = addon.WebSocket.connect(url)
        for n in (0, 1, 125, 126, 127, 65535, 65536, 300_000):
            text = ("ü€" * n)[:n] if n % 2 else "x" * n
            ws.send_text(text)
            assert ws.recv() == text
        ws.close()
        assert _wait(lambda: closes, 10)
    assert closes == [1000]  # the client's close frame arrived (masked, or the server would say 1002)


def test_websocket_answers_pings_and_joins_fragments():
    async def handler(ws):
        pong = await ws.ping(b"are you there")
        await asyncio.wait_for(pong, 5)
        await ws.send("pong received")
        await ws.send(["frag", "mented ", "ü"])  # one message in three frames
        await ws.send(b"\x00binary")  # protocol v1 is text: the client skips it
        await ws.send("after binary")
        await ws.wait_closed()

    with _websockets_server(handler) as url:
        ws = addon.WebSocket.connect(url)
        assert ws.recv() == "pong received"
        assert ws.recv() == "fragmented ü"
        assert ws.recv() == "after binary"
        ws.close()


def test_websocket_close_from_the_server():
    async def handler(ws):
        await ws.send("bye soon")
        await ws.close(4001, "test over")

    with _websockets_server(handler) as url:
        ws = addon.WebSocket.connect(url)
        assert ws.recv() == "bye soon"
        assert ws.recv() is None
        assert (ws.close_code, ws.close_reason) == (4001, "test over")
        assert ws.recv() is None and ws.closed
        with pytest.raises(addon.WebSocketError, match="closed"):
            ws.send_text("too late")


def test_websocket_refuses_what_is_not_a_websocket_server():
    def refuse(connection, request):
        return connection.respond(404, "no websocket here\n")

    async def never(ws):
        raise AssertionError("not reached")

    with _websockets_server(never, process_request=refuse) as url:
        with pytest.raises(addon.WebSocketError, match="not a WebSocket server.*404"):
            addon.WebSocket.connect(url)
    for bad in ("http://127.0.0.1:8765", "127.0.0.1:8765", "ws://", "ws://host:99999"):
        with pytest.raises(addon.WebSocketError, match="ws://HOST:PORT|bad port"):
            addon.parse_ws_url(bad)
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(OSError):
        addon.WebSocket.connect(f"ws://127.0.0.1:{port}", timeout=2)
    assert addon.parse_ws_url("wss://example.org/live?x=1") == ("example.org", 443, "/live?x=1", True)


# ================================================== Blender: the network thread, real server ===

@pytest.fixture(scope="module")
def predictor():
    return load_checkpoint("default")


@pytest.fixture(scope="module")
def live_url(predictor):
    with BackgroundServer(LiveServer(predictor, port=0)) as running:
        yield running.url


def _tracker_stream(predictor, seconds=1.5, kind="walk", skeleton=None):
    """A synthetic clip on the server's own body: world joint poses of head and wrists, (T,3,3), (T,3,4) wxyz."""
    skeleton = skeleton or Skeleton(predictor.training_rest_joints)
    motion = synthetic_motion(kind, seconds=seconds, fps=60.0, skeleton=skeleton)
    pos, rot = motion.forward_kinematics()
    return pos[:, TRACKED], matrix_to_quaternion_np(rot[:, TRACKED])


def _wait(condition, seconds=20.0):
    until = time.monotonic() + seconds
    while not condition():
        if time.monotonic() > until:
            return False
        time.sleep(0.001)
    return True


def _next_pose(client, seconds=20.0):
    until = time.monotonic() + seconds
    while time.monotonic() < until:
        pose = client.take_pose()
        if pose is not None:
            return pose
        time.sleep(0.001)
    return None


def test_live_client_drives_empties_from_the_real_server(stub_blender, predictor, live_url):
    positions, quats = _tracker_stream(predictor)
    client = addon.LiveClient(live_url, addon.hello_message("world", 60)).start()
    try:
        assert _wait(lambda: client.state == "open" and client.rest_joints is not None), client.error
        np.testing.assert_allclose(client.rest_joints, predictor.training_rest_joints, atol=1e-7)
        worst, statuses = 0.0, set()
        for k in range(len(positions)):
            client.send_frame(addon.frame_message(k, k / 60, positions[k], quat_wxyz_to_xyzw(quats[k])))
            pose = _next_pose(client)
            assert pose is not None, f"no pose for frame {k}"
            assert pose["seq"] == k and pose["status"] in protocol.STATUSES
            statuses.add(pose["status"])
            locations, rotations = addon.empty_transforms(pose["poses"], pose["trans"], client.rest_joints)
            world = _blender_world_of_empties(np.eye(4), locations, rotations)
            # the avatar's head and wrists, as the empties put them, are where the trackers are
            worst = max(worst, np.linalg.norm(world[list(TRACKED), :3, 3] - positions[k], axis=-1).max())
        assert worst < 1e-3, f"empties' head/wrists {worst * 100:.2f} cm from the trackers"
        assert "ok" in statuses
        assert client.errors == [] and client.poses_received == len(positions)
    finally:
        client.stop()
    assert client.state == "closed"


def test_live_client_sends_controls_and_shows_server_errors(predictor, live_url):
    client = addon.LiveClient(live_url, addon.hello_message("world", 60)).start()
    try:
        assert _wait(lambda: client.ready_count == 1), client.error
        client.send_control("reset")
        assert _wait(lambda: client.ready_count == 2), "reset did not bring a new ready"
        client.send_control("dance")  # not a protocol v1 type: the server says so, the connection goes on
        assert _wait(lambda: client.errors), "no error reply"
        assert "unknown message type" in client.errors[-1] and client.error.startswith("server: ")
        client.send_control("reset")
        assert _wait(lambda: client.ready_count == 3) and client.state == "open"
    finally:
        client.stop()


def _recording_server_handler(received):
    """A protocol v1 stand-in that records every client message: ready after hello, a T-pose per frame."""
    rest = NEUTRAL_REST_JOINTS
    local = np.tile(np.eye(3), (22, 1, 1))
    local[0] = BODY_TO_WORLD

    async def handler(ws):
        convention = "world"
        async for raw in ws:
            msg = protocol.parse_message(raw)
            received.append(msg)
            if isinstance(msg, protocol.Hello):
                convention = msg.convention
                await ws.send(protocol.encode(protocol.ready_message(rest, fps=60, convention=convention,
                                                                     calibration=None)))
            elif isinstance(msg, protocol.Frame):
                fields = protocol.pose_fields(local, np.zeros(3), rest, convention)
                await ws.send(protocol.encode(protocol.pose_message(msg.seq, msg.time, "ok", fields)))

    return handler


def test_live_client_sends_calibrate_and_reset_before_the_next_frame():
    received = []
    with _websockets_server(_recording_server_handler(received)) as url:
        client = addon.LiveClient(url, addon.hello_message("world", 60)).start()
        try:
            assert _wait(lambda: client.ready_count == 1), client.error
            client.send_control("calibrate")
            client.send_control("reset")
            client.send_frame(addon.frame_message(0, 0.0, np.zeros((3, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (3, 1))))
            pose = _next_pose(client)
        finally:
            client.stop()
    assert pose is not None and pose["seq"] == 0
    assert [type(m).__name__ for m in received] == ["Hello", "Calibrate", "Reset", "Frame"]


def test_live_client_reconnects_after_drops_and_says_hello_each_time():
    hellos = []

    async def drop_after_hello(ws):
        hellos.append(json.loads(await ws.recv()))
        await ws.close(1001, "going away")

    with _websockets_server(drop_after_hello) as url:
        client = addon.LiveClient(url, addon.hello_message("openxr", 90), reconnect_seconds=0.05).start()
        try:
            assert _wait(lambda: client.connects >= 3, 20), client.error
        finally:
            client.stop()
    assert len(hellos) >= 3 and all(h == {"type": "hello", "convention": "openxr", "rate": 90.0} for h in hellos)
    assert client.state == "closed"


# ========================================================== Blender: the add-on in real Blender ===
#
# PyPI's ``bpy`` is Blender itself as a Python module. It is built for one Python (4.5 LTS: 3.11) and pins
# numpy < 2, so scripts/test.sh installs it into its own venv, .venv-blender; a ``blender`` binary on PATH
# works too. The script below runs there, in its own process: it installs the add-on through Blender's
# preferences operators, drives it, and writes what Blender computed to JSON for the checks here.

BLENDER_VENV_PYTHON = REPO / ".venv-blender" / "bin" / "python"


@functools.lru_cache(maxsize=1)
def _real_blender() -> tuple[tuple[str, ...] | None, str]:
    """(the command prefix that runs a script in real Blender, its version) or (None, why there is none)."""
    candidates = []
    for python in (os.environ.get("AVATARPOSER_BLENDER_PYTHON"), str(BLENDER_VENV_PYTHON)):
        if python and Path(python).exists():
            candidates.append(((python,), (python, "-c", "import bpy; print(bpy.app.version_string)")))
    if importlib.util.find_spec("bpy") is not None:
        candidates.append(((sys.executable,), (sys.executable, "-c", "import bpy; print(bpy.app.version_string)")))
    if shutil.which("blender"):
        blender = shutil.which("blender")
        candidates.append(((blender, "-b", "--factory-startup", "--python-exit-code", "1", "--python"),
                           (blender, "-b", "--factory-startup", "--version")))
    why = []
    for prefix, probe in candidates:
        try:
            run = subprocess.run(probe, capture_output=True, text=True, timeout=120)
        except (OSError, subprocess.TimeoutExpired) as exc:
            why.append(f"{probe[0]}: {exc}")
            continue
        if run.returncode == 0:
            return prefix, run.stdout.strip().splitlines()[-1] if run.stdout.strip() else "?"
        why.append(f"{probe[0]}: {(run.stderr.strip().splitlines() or ['exit ' + str(run.returncode)])[-1][:200]}")
    return None, ("no real Blender: scripts/test.sh installs PyPI bpy (Blender as a Python module, Python 3.11 "
                  "only) into .venv-blender" + (f" ({'; '.join(why)})" if why else ""))


@pytest.fixture(scope="module")
def real_blender():
    prefix, version = _real_blender()
    if prefix is None:
        pytest.skip(version)
    return prefix


@pytest.fixture
def stub_blender():
    """For the tests that evaluate Blender's maths here: they run only where real Blender cannot."""
    if _real_blender()[0] is not None:
        pytest.skip("real Blender runs here: test_addon_*_in_real_blender check this inside Blender")


def _run_in_blender(prefix, tmp_path, job: dict) -> dict:
    """Run BLENDER_DRIVER with ``job`` in real Blender (user resources in tmp_path); its JSON result."""
    script, job_file = tmp_path / "driver.py", tmp_path / "job.json"
    script.write_text(BLENDER_DRIVER)
    job_file.write_text(json.dumps({**job, "addon": str(ADDON), "out": str(tmp_path / "out.json")}))
    user = tmp_path / "blender-user"
    env = {**os.environ, "BLENDER_USER_RESOURCES": str(user), "BLENDER_USER_SCRIPTS": str(user / "scripts"),
           "BLENDER_USER_CONFIG": str(user / "config")}
    args = [*prefix, str(script)] + (["--"] if len(prefix) > 1 else []) + [str(job_file)]
    run = subprocess.run(args, capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    out = json.loads((tmp_path / "out.json").read_text())
    # installed as a user installs it, registered, and gone again after the add-on is disabled
    assert Path(out["installed_at"]).parent == user / "scripts" / "addons"
    assert all(out["registered"]) and all(out["unregistered"]), (out["registered"], out["unregistered"])
    return out


def _library_poses(url: str, frames: list[dict]) -> dict[int, dict]:
    """The library's poses for ``frames`` (sent as they are, one at a time, on a new connection): seq -> pose."""
    from websockets.sync.client import connect

    replies = {}
    with connect(url, compression=None, open_timeout=30) as ws:
        ws.send(protocol.encode(protocol.hello_message("world", 60.0)))
        assert protocol.parse_server_message(ws.recv(timeout=60))["type"] == "ready"
        for frame in frames:
            ws.send(json.dumps(frame))
            reply = protocol.parse_server_message(ws.recv(timeout=30))
            assert reply["type"] == "pose" and reply["seq"] == frame["seq"], reply
            replies[reply["seq"]] = reply
    return replies


def _rotation_error(a: np.ndarray, b: np.ndarray) -> float:
    """Largest angle [rad] between the rotations of (N,3,3) ``a`` and ``b`` (Blender's float32 matrices included:
    scipy takes the nearest rotation, and its angle comes from a quaternion, well-conditioned near 0)."""
    return float(Rotation.from_matrix(np.swapaxes(a, -1, -2) @ b).magnitude().max())


def test_addon_drives_an_armature_and_empties_in_real_blender_like_the_library(real_blender, predictor, live_url,
                                                                               tmp_path):
    """Real Blender: the add-on installed from the preferences, the project's BVH imported through it, three
    scene objects as trackers (a synthetic walk on the server's body), connected to the real server and
    ticked as its timer would (at most 60 Hz, each pose awaited), the timeline playing. Every pose bone, and then every empty, lands where the library's FK puts that joint for
    the library's own pose of the same frames."""
    rest = predictor.training_rest_joints
    still = np.zeros((2, 22, 3))
    still[:, 0] = Rotation.from_matrix(BODY_TO_WORLD).as_rotvec()  # the upright T-pose: the armature's rest
    bvh = export_bvh(Motion(still, np.zeros((2, 3)), rest, 60), tmp_path / "rest.bvh")
    positions, quats = _tracker_stream(predictor, seconds=0.3)
    out = _run_in_blender(real_blender, tmp_path, {"kind": "live", "url": live_url, "bvh": str(bvh),
                                                   "positions": positions.tolist(), "quats_wxyz": quats.tolist()})
    assert out["armature"][1:3] == ["ARMATURE", "ARMATURE"] and out["timer_registered"]
    np.testing.assert_array_equal(out["armature"][3], np.eye(4))  # armature space is the scene: z up, metres
    np.testing.assert_allclose(out["rest_joints"], rest, atol=1e-7)
    bone_rest = np.array(out["bone_rest"])
    np.testing.assert_allclose(bone_rest[:, :3, 3], rest @ BODY_TO_WORLD.T, atol=1e-6)  # the upright T-pose
    assert out["interval"] == pytest.approx(1 / 60) and out["errors"] == []
    assert out["status"].startswith("open | pose ") and "error" not in out["status"], out["status"]

    # what the add-on sent: protocol v1 frames of the objects' world poses (Blender keeps float32)
    n = len(positions)
    sent = out["sent"][:2 * n]
    assert [f["seq"] for f in sent] == list(range(2 * n))
    parsed = [protocol.parse_message(json.dumps(f)) for f in sent]
    assert all(np.diff([f.time for f in parsed]) > 0)
    got_p = np.array([f.positions for f in parsed])
    got_q = np.array([f.quaternions_xyzw for f in parsed])
    np.testing.assert_allclose(got_p, np.concatenate([positions, positions]), atol=1e-6)
    np.testing.assert_allclose(np.abs((got_q * quat_wxyz_to_xyzw(np.concatenate([quats, quats]))).sum(-1)), 1.0,
                               atol=1e-6)

    library = _library_poses(live_url, sent)
    readback = out["readback"]
    assert [r["seq"] for r in readback] == list(range(2 * n))  # each tick applied the pose of the frame before
    assert [r["target"] for r in readback] == ["ARMATURE"] * (n - 1) + ["EMPTIES"] * (n + 1)
    worst = {"pose": 0.0, "position": 0.0, "rotation": 0.0, "tracker": 0.0}
    for r in readback:
        ref = library[r["seq"]]
        ref_poses, ref_trans = np.reshape(ref["poses"], (22, 3)), np.array(ref["trans"])
        assert r["status"] == ref["status"]
        worst["pose"] = max(worst["pose"], np.abs(np.array(r["poses"]) - ref_poses).max(),
                            np.abs(np.array(r["trans"]) - ref_trans).max())
        pos, rot = forward_kinematics_np(axis_angle_to_matrix_np(ref_poses), ref_trans, rest)
        world = np.array(r["world"])
        # a pose bone turns with its joint from its own rest orientation; an empty is the joint frame itself
        expected = rot @ BODY_TO_WORLD.T @ bone_rest[:, :3, :3] if r["target"] == "ARMATURE" else rot
        worst["position"] = max(worst["position"], np.abs(world[:, :3, 3] - pos).max())
        worst["rotation"] = max(worst["rotation"], _rotation_error(world[:, :3, :3], expected))
        worst["tracker"] = max(worst["tracker"], np.linalg.norm(world[list(TRACKED), :3, 3] -
                                                                positions[r["seq"] % n], axis=-1).max())
    assert worst["pose"] < 1e-6, worst  # the server gave Blender the library's pose for the frames it sent
    assert worst["position"] < 2e-5 and worst["rotation"] < 5e-5, worst  # Blender's float32 [m], [rad]
    assert worst["tracker"] < 1e-4, worst  # the avatar's head and wrists are on the tracker objects
    assert {r["status"] for r in readback} >= {"ok"}

    # the VR source without a VR session sends every tracker lost, and the API it reads exists
    assert out["vr_frame"]["seq"] == 2 * n + 1
    assert all(out["vr_frame"][name] == {"lost": True} for name in addon.TRACKERS)
    assert all(out["xr_api"]) and "error" not in out["vr_status"], out["vr_status"]
    assert out["after_disconnect"] == ["closed", False, "disconnected"]
    # the imported action was unlinked while live (the timeline played above) and is linked again after
    assert out["action_after"] == out["action_before"] and out["action_before"][1] is False
    assert "QUATERNION" not in out["action_before"][2]  # the BVH's Euler modes, back after the quaternion poses


def test_addon_poses_any_armature_in_real_blender_like_forward_kinematics(real_blender, tmp_path):
    """Real Blender: an armature built in edit mode with random bone rolls and tails, of another body, moved
    and turned in the scene, posed by the add-on: the root at the pelvis, every bone turned as its joint,
    the armature's own bone lengths kept."""
    rng = np.random.default_rng(11)
    rest, other = NEUTRAL_REST_JOINTS, NEUTRAL_REST_JOINTS * 0.9
    obj = _homogeneous(Rotation.from_euler("z", 30, degrees=True).as_matrix(), (1.0, 2.0, 0.0))
    poses, trans = zip(*(_random_pose(rng) for _ in range(4)))
    tails = rng.standard_normal((22, 3))
    tails *= rng.uniform(0.03, 0.15, (22, 1)) / np.linalg.norm(tails, axis=1, keepdims=True)
    out = _run_in_blender(real_blender, tmp_path, {
        "kind": "rig", "heads": (other @ BODY_TO_WORLD.T).tolist(), "tail_offsets": tails.tolist(),
        "rolls": rng.uniform(-math.pi, math.pi, 22).tolist(), "object_matrix": obj.tolist(), "rest": rest.tolist(),
        "poses": [p.tolist() for p in poses], "trans": [t.tolist() for t in trans]})
    assert "has no bone" not in out["status"]
    np.testing.assert_allclose(out["object_matrix"], obj, atol=1e-6)
    bone_rest = np.array(out["bone_rest"])
    assert np.ptp(bone_rest[:, :3, :3].reshape(22, -1), axis=0).max() > 1.0  # the rolls differ bone to bone
    for p, t, world in zip(poses, trans, np.array(out["world"])):
        pos, rot = forward_kinematics_np(axis_angle_to_matrix_np(p), t, rest)
        other_pos, _ = forward_kinematics_np(axis_angle_to_matrix_np(p), t + rest[0] - other[0], other)
        np.testing.assert_allclose(world[:, :3, 3], other_pos @ obj[:3, :3].T + obj[:3, 3], atol=2e-5)
        np.testing.assert_allclose(world[0, :3, 3], pos[0] @ obj[:3, :3].T + obj[:3, 3], atol=2e-5)
        assert _rotation_error(world[:, :3, :3], obj[:3, :3] @ rot @ BODY_TO_WORLD.T @ bone_rest[:, :3, :3]) < 5e-5


BLENDER_DRIVER = r'''
"""Runs in real Blender (tests/test_clients.py writes it out): argv[-1] is the job, a JSON file."""
import json, sys, time
import bpy
import numpy as np
from mathutils import Matrix

job = json.load(open(sys.argv[-1]))
out = {"version": bpy.app.version_string}


def deadline_wait(condition, seconds, what):
    until = time.monotonic() + seconds
    while not condition():
        if time.monotonic() > until:
            raise SystemExit(f"timed out waiting for {what}")
        time.sleep(0.001)


def matrix(m):
    return [list(row) for row in m]


# Edit > Preferences > Add-ons > Install... and tick the box, as a user does (into BLENDER_USER_RESOURCES)
assert bpy.ops.preferences.addon_install(filepath=job["addon"], overwrite=True) == {"FINISHED"}
assert bpy.ops.preferences.addon_enable(module="avatarposer_live") == {"FINISHED"}
import avatarposer_live as mod  # noqa: E402  (the installed copy)
out["installed_at"] = mod.__file__
out["registered"] = [hasattr(bpy.types, "AVATARPOSER_PT_panel"), hasattr(bpy.types.Scene, "avatarposer_live"),
                     *(hasattr(bpy.ops.avatarposer, op) for op in ("connect", "disconnect", "calibrate", "reset",
                                                                   "import_bvh"))]
scene = bpy.context.scene
settings = scene.avatarposer_live

if job["kind"] == "live":
    assert bpy.ops.avatarposer.import_bvh(filepath=job["bvh"], unit="cm") == {"FINISHED"}
    arm = settings.armature
    out["armature"] = [arm.name, arm.type, settings.target, matrix(arm.matrix_world)]
    out["bone_rest"] = [matrix(arm.data.bones[name].matrix_local) for name in mod.JOINT_NAMES]
    action = arm.animation_data.action
    out["action_before"] = [action.name, action.use_fake_user, [b.rotation_mode for b in arm.pose.bones]]
    trackers = []
    for name in ("head", "left", "right"):  # the OBJECTS source: three empties at the SMPL head and wrist joints
        obj = bpy.data.objects.new("tracker_" + name, None)
        scene.collection.objects.link(obj)
        obj.rotation_mode = "QUATERNION"
        trackers.append(obj)
    settings.head_object, settings.left_object, settings.right_object = trackers
    settings.source, settings.url, settings.rate = "OBJECTS", job["url"], 60.0
    sent = []  # every frame the add-on sends, exactly (a spy around the add-on's own builder)
    build = mod.frame_message
    mod.frame_message = lambda *args, **kwargs: sent.append(build(*args, **kwargs)) or sent[-1]

    assert bpy.ops.avatarposer.connect() == {"FINISHED"}
    out["timer_registered"] = bpy.app.timers.is_registered(mod._tick)
    client = mod._client
    deadline_wait(lambda: client.rest_joints is not None, 60, "ready")
    out["rest_joints"] = client.rest_joints.tolist()
    positions, quats = job["positions"], job["quats_wxyz"]
    readback, start = [], time.monotonic()
    steps = [("ARMATURE", k) for k in range(len(positions))] + [("EMPTIES", k) for k in range(len(positions))]
    for step, (target, k) in enumerate(steps + [("EMPTIES", None)]):  # the last tick only applies the last pose
        settings.target = target
        if k is not None:
            for obj, p, q in zip(trackers, positions[k], quats[k]):
                obj.location, obj.rotation_quaternion = p, q
        bpy.context.view_layer.update()
        time.sleep(max(0.0, start + step / 60.0 - time.monotonic()))  # 60 Hz, as the timer would run
        before = client.poses_received
        interval = mod._tick()  # what bpy.app.timers runs (no event loop in a background Blender)
        bpy.context.view_layer.update()
        pose = mod._last_pose
        if target == "ARMATURE":
            scene.frame_set(1 + step % 2)  # the timeline plays: the imported action must not win over the live pose
        if pose is not None:
            if target == "ARMATURE":
                world = [matrix(arm.matrix_world @ arm.pose.bones[name].matrix) for name in mod.JOINT_NAMES]
            else:
                world = [matrix(bpy.data.objects[mod.EMPTY_PREFIX + name].matrix_world) for name in mod.JOINT_NAMES]
            readback.append({"target": target, "seq": pose["seq"], "status": pose["status"],
                             "poses": pose["poses"].tolist(), "trans": pose["trans"].tolist(), "world": world})
        if k is not None:
            deadline_wait(lambda: client.poses_received > before or client.errors, 30, f"the pose of frame {step}")
    out["interval"] = interval
    out["sent"] = sent
    out["readback"] = readback
    out["status"] = settings.status
    out["errors"] = list(client.errors)
    # The VR source without a VR session: every tracker is sent lost, and nothing raises
    settings.source = "VR"
    before = client.poses_received
    mod._tick()
    deadline_wait(lambda: client.poses_received > before or client.errors, 30, "the pose of the lost frame")
    out["vr_frame"] = sent[-1]
    out["vr_status"] = settings.status
    xr = bpy.types.XrSessionState.bl_rna
    out["xr_api"] = [name in xr.functions for name in ("is_running", "controller_grip_location_get",
                                                       "controller_grip_rotation_get")] + \
                    [name in xr.properties for name in ("viewer_pose_location", "viewer_pose_rotation")]
    # Reset from the panel's button: the server answers with a new ready
    assert bpy.ops.avatarposer.reset() == {"FINISHED"}
    deadline_wait(lambda: client.ready_count >= 2, 30, "the ready after reset")
    assert bpy.ops.avatarposer.disconnect() == {"FINISHED"}
    out["after_disconnect"] = [client.state, bpy.app.timers.is_registered(mod._tick), settings.status]
    action = arm.animation_data.action
    out["action_after"] = [action and action.name, action and action.use_fake_user,
                           [b.rotation_mode for b in arm.pose.bones]]
else:  # "rig": an armature of any bone rolls and lengths, moved in the scene, posed by _apply_pose
    data = bpy.data.armatures.new("rig")
    arm = bpy.data.objects.new("rig", data)
    scene.collection.objects.link(arm)
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode="EDIT")
    bones = []
    for j, name in enumerate(mod.JOINT_NAMES):
        bone = data.edit_bones.new(name)
        bone.head = job["heads"][j]
        bone.tail = [h + d for h, d in zip(job["heads"][j], job["tail_offsets"][j])]
        bone.roll = job["rolls"][j]
        if j:
            bone.parent = bones[mod.PARENTS[j]]
        bones.append(bone)
    bpy.ops.object.mode_set(mode="OBJECT")
    arm.matrix_world = Matrix(job["object_matrix"])
    settings.armature, settings.target = arm, "ARMATURE"
    out["bone_rest"] = [matrix(data.bones[name].matrix_local) for name in mod.JOINT_NAMES]
    out["object_matrix"] = matrix(arm.matrix_world)
    out["world"] = []
    rest = np.array(job["rest"])
    for poses, trans in zip(job["poses"], job["trans"]):
        mod._apply_pose(bpy.context, settings, {"poses": np.array(poses), "trans": np.array(trans)}, rest)
        bpy.context.view_layer.update()
        out["world"].append([matrix(arm.matrix_world @ arm.pose.bones[name].matrix) for name in mod.JOINT_NAMES])
    out["status"] = settings.status

assert bpy.ops.preferences.addon_disable(module="avatarposer_live") == {"FINISHED"}
out["unregistered"] = [not hasattr(bpy.types, "AVATARPOSER_PT_panel"), not hasattr(bpy.types.Scene, "avatarposer_live")]
json.dump(out, open(job["out"], "w"))
'''


# =========================================================================== Unity ===

@pytest.fixture(scope="module")
def unity_build(tmp_path_factory):
    """The Unity script compiled with Mono's mcs against the stubs below, and the test harness; their paths."""
    mcs, mono = shutil.which("mcs"), shutil.which("mono")
    if mcs is None or mono is None:
        pytest.skip("no C# compiler: Mono's `mcs` and `mono` are missing (Debian: apt-get install mono-mcs); "
                    "the Unity script was not compiled")
    out = tmp_path_factory.mktemp("unity")
    (out / "UnityStubs.cs").write_text(UNITY_STUBS)
    (out / "Harness.cs").write_text(HARNESS)
    logs = {}
    for args in (["-target:library", "-out:UnityEngine.dll", "UnityStubs.cs"],
                 ["-target:library", "-warn:4", "-r:UnityEngine.dll", "-out:AvatarPoserClient.dll", str(UNITY_SCRIPT)],
                 ["-r:UnityEngine.dll", "-r:AvatarPoserClient.dll", "-out:Harness.exe", "Harness.cs"]):
        run = subprocess.run([mcs, *args], cwd=out, capture_output=True, text=True, timeout=300)
        assert run.returncode == 0, f"mcs {' '.join(args)} failed:\n{run.stdout}\n{run.stderr}"
        logs[args[-1]] = run.stdout + run.stderr
    return {"dir": out, "mono": mono, "client_log": logs[str(UNITY_SCRIPT)]}


def _harness(build, *args, input_data=None, timeout=120):
    files = []
    if input_data is not None:
        path = build["dir"] / f"input_{time.monotonic_ns()}.json"
        path.write_text(json.dumps(input_data))
        files = [str(path)]
    run = subprocess.run([build["mono"], str(build["dir"] / "Harness.exe"), *args, *files], capture_output=True,
                         text=True, timeout=timeout)
    assert run.returncode == 0, f"harness {args[0]} failed:\n{run.stdout[-3000:]}\n{run.stderr[-3000:]}"
    return run.stdout


def test_unity_script_compiles_without_warnings_and_needs_no_packages(unity_build):
    assert "warning" not in unity_build["client_log"].lower(), unity_build["client_log"]
    source = UNITY_SCRIPT.read_text()
    usings = {line.split()[1].rstrip(";") for line in source.splitlines() if line.startswith("using ")}
    assert usings <= {"System", "System.Collections.Concurrent", "System.Collections.Generic", "System.Globalization",
                      "System.IO", "System.Net.WebSockets", "System.Text", "System.Threading",
                      "System.Threading.Tasks", "UnityEngine", "UnityEngine.XR"}, usings
    assert "ClientWebSocket" in source and "GetBoneTransform" in source
    code = "\n".join(line for line in source.splitlines() if not line.lstrip().startswith("//"))
    assert "CommonUsages.devicePosition" in code and "pointer" not in code.lower()  # the grip, never the aim pose


def test_unity_messages_are_protocol_v1(unity_build):
    hello, frame, control = _harness(unity_build, "frame").splitlines()
    assert protocol.parse_message(hello) == protocol.Hello("unity", 90.0, "quest")
    parsed = protocol.parse_message(frame)
    assert parsed.seq == 17 and parsed.time == pytest.approx(0.1889)
    np.testing.assert_array_equal(parsed.lost, [False, True, False])
    np.testing.assert_allclose(parsed.positions[[0, 2]], [[0.1, 1.6, -0.25], [0.3, 1.1, 0.2]], rtol=1e-7)
    np.testing.assert_allclose(parsed.quaternions_xyzw[2], [0.5, 0.5, 0.5, 0.5])
    assert isinstance(protocol.parse_message(control), protocol.Calibrate)


def test_unity_reads_server_messages(unity_build, tmp_path):
    rest = NEUTRAL_REST_JOINTS
    local = axis_angle_to_matrix_np(np.full((22, 3), 0.1))
    lines = [
        protocol.encode(protocol.ready_message(rest, fps=60, convention="unity", calibration={"height": 1.7})),
        protocol.encode(protocol.pose_message(9, 0.1, "degraded", protocol.pose_fields(local, np.zeros(3), rest, "unity"))),
        protocol.encode(protocol.pose_message(10, 0.1, "ok", protocol.pose_fields(local, np.zeros(3), rest, "world"))),
        protocol.encode(protocol.error_message('bad "frame"\n', 4)),
        '{"type":"pose","seq":1,"status":"ok","poses":[1,2],"trans":[0,0,0]}',
        '{"type":"ready","rest_joints":[[1,2,3]]}',
        '{"type":"pose",', "[1,2]", '{"type":"pose","seq":1e400x}',
    ]
    (tmp_path / "lines.txt").write_text("\n".join(lines))
    out = json.loads(_harness(unity_build, "json", str(tmp_path / "lines.txt")))
    assert out[0] == f"ok ready {float(round(rest[21, 0], 7))!r}"
    assert out[1].startswith("ok pose 9 degraded True 0.1")
    assert out[2].startswith("ok pose 10 ok False")  # world convention: no bone rotations
    assert out[3] == 'ok error bad "frame"\n'
    assert out[4] == "error poses must be a list of 66 numbers"
    assert out[5] == "error rest_joints must be 22 rows of [x, y, z]"
    assert all(o.startswith("error JSON") or o.startswith("error message is not") for o in out[6:]), out[6:]


def _unity_transform_point(origin, v):
    return Rotation.from_quat(origin["rotation"]).apply(v) + np.array(origin["position"])


def test_unity_retarget_reproduces_forward_kinematics_in_unity_axes(unity_build):
    """bone_rotations applied to a Humanoid whose bones have arbitrary own axes: every bone (and end site)
    lands where FK puts the joint, converted to Unity axes and placed under the XR Origin."""
    rng = np.random.default_rng(11)
    rest = NEUTRAL_REST_JOINTS * 1.1
    poses, trans = _random_pose(rng)
    pos, rot = forward_kinematics_np(axis_angle_to_matrix_np(poses), trans, rest)
    ends = {10: (0.0, 0.0, 0.05), 15: (0.0, 0.1, 0.0), 20: (0.08, 0.0, 0.0), 21: (-0.08, 0.0, 0.0)}
    origin = {"position": [0.5, 0.0, -2.0], "rotation": Rotation.from_euler("y", 35, degrees=True).as_quat().tolist()}
    data = {
        "origin": origin,
        "avatar_root": {"position": [3.0, 0.1, 1.0],
                        "rotation": Rotation.from_euler("y", -80, degrees=True).as_quat().tolist()},
        "avatar_rest": rest.tolist(), "user_rest": rest.tolist(),
        "bone_frames": Rotation.random(22, random_state=12).as_quat().tolist(),
        "end_sites": {str(j): list(o) for j, o in ends.items()},
        "bone_rotations": devices.bone_rotations("unity", rot).tolist(),
        "root_position": devices.position_to_convention("unity", pos[0]).tolist(),
    }
    out = json.loads(_harness(unity_build, "retarget", input_data=data))
    expected = _unity_transform_point(origin, devices.position_to_convention("unity", pos))
    np.testing.assert_allclose(out["bones"], expected, atol=2e-5)
    np.testing.assert_allclose(out["joint_positions"], devices.position_to_convention("unity", pos), atol=2e-5)
    for j, offset in ends.items():  # the leaf joints turn too (positions alone would not show it)
        end_world = pos[j] + rot[j] @ np.array(offset)
        np.testing.assert_allclose(out["ends"][str(j)], _unity_transform_point(
            origin, devices.position_to_convention("unity", end_world)), atol=2e-5)
    legs = rest[0, 1] - rest[[7, 8], 1].min()  # hips above the lower ankle, in the avatar's T-pose
    assert out["leg_length"] == pytest.approx(legs, abs=1e-5)


def test_unity_two_bone_ik_reaches_and_keeps_bone_lengths(unity_build):
    rng = np.random.default_rng(13)
    cases, expect = [], []
    for k in range(40):
        a = rng.uniform(-1, 1, 3)
        b = a + rng.standard_normal(3) * 0.3
        c = b + rng.standard_normal(3) * 0.25
        if k == 0:
            c = b + (b - a) * 0.8  # a straight arm: the hint picks the bend plane
        lab, lbc = np.linalg.norm(b - a), np.linalg.norm(c - b)
        reach = rng.uniform(abs(lab - lbc) + 0.02, lab + lbc - 0.02) if k < 30 else (lab + lbc) * 1.5
        direction = rng.standard_normal(3)
        target = a + direction / np.linalg.norm(direction) * reach
        weight = 1.0 if k != 5 else 0.0
        cases.append({"a": a.tolist(), "b": b.tolist(), "c": c.tolist(), "target": target.tolist(),
                      "qa": Rotation.random(random_state=k).as_quat().tolist(),
                      "qb": Rotation.random(random_state=100 + k).as_quat().tolist(),
                      "hint": [0.0, 0.0, -1.0], "weight": weight})
        expect.append((a, lab, lbc, target, reach, weight, c))
    out = json.loads(_harness(unity_build, "ik", input_data={"cases": cases}))
    for k, (res, (a, lab, lbc, target, reach, weight, c)) in enumerate(zip(out, expect)):
        ra, rb, rc = (np.array(res[key]) for key in "abc")
        np.testing.assert_allclose(ra, a, atol=1e-5)  # the root of the chain stays
        assert np.linalg.norm(rb - ra) == pytest.approx(lab, abs=1e-4)
        assert np.linalg.norm(rc - rb) == pytest.approx(lbc, abs=1e-4)
        if weight == 0.0:
            np.testing.assert_allclose(rc, c, atol=1e-5)
        elif k < 30:
            assert np.linalg.norm(rc - target) < 2e-4, (k, np.linalg.norm(rc - target))
        else:  # out of reach: stretched towards the target
            toward = (target - a) / np.linalg.norm(target - a)
            np.testing.assert_allclose(rc, a + toward * (lab + lbc), atol=2e-3)
            assert res["left"] == pytest.approx(reach - (lab + lbc), abs=2e-3)


def _unity_frames(predictor, origin, offsets=None, seconds=1.5):
    """Device poses of a synthetic clip in the Unity convention: the camera and the two grips relative to
    the XR Origin (local), and their world poses under the origin."""
    positions, quats = _tracker_stream(predictor, seconds)
    dev_p, dev_q = devices.joint_to_device_poses("unity", positions, quats, offsets)
    r_origin = Rotation.from_quat(origin["rotation"])
    frames = []
    for p, q in zip(dev_p, dev_q):
        world_p = r_origin.apply(p) + origin["position"]
        world_q = (r_origin * Rotation.from_quat(q)).as_quat()
        frames.append({name: {"position": wp.tolist(), "rotation": wq.tolist()}
                       for name, wp, wq in zip(("head", "left", "right"), world_p, world_q)})
    return frames, positions


@pytest.mark.parametrize("pin", [1.0, 0.0])
def test_unity_component_streams_through_the_server_and_pins_the_hands(unity_build, predictor, live_url, pin):
    """The MonoBehaviour end to end on stub Transforms: the XR rig under a moved XR Origin, an avatar with
    its own proportions (smaller, longer arms), frames through the real server. Pinned, the avatar's hands
    are at the user's wrists; unpinned they are not."""
    origin = {"position": [1.0, 0.0, 2.0], "rotation": Rotation.from_euler("y", 120, degrees=True).as_quat().tolist()}
    frames, joints = _unity_frames(predictor, origin)
    offsets = Skeleton(np.array(predictor.training_rest_joints) * 0.8).offsets
    offsets[[18, 19, 20, 21]] *= 1.15  # longer upper arms and forearms than the user's, relative to the legs
    avatar = np.zeros((22, 3))
    for j in range(22):
        avatar[j] = offsets[j] + (avatar[PARENTS[j]] if j else 0.0)
    data = {"origin": origin, "avatar_rest": avatar.tolist(), "frames": frames, "reset_at": 45,
            "bone_frames": Rotation.random(22, random_state=14).as_quat().tolist(), "pin": pin}
    out = json.loads(_harness(unity_build, "stream", live_url, input_data=data, timeout=300))
    assert out["received"] >= len(frames) and out["last_seq"] >= len(frames) - 1
    wrists = devices.position_to_convention("unity", joints[-1, 1:])
    expected = _unity_transform_point(origin, wrists)  # the user's wrists in the scene
    for side, want in zip(("left_hand", "right_hand"), expected):
        miss = np.linalg.norm(np.array(out[side]) - want)
        assert miss < 2e-3 if pin else miss > 1e-2, (side, miss)
    rest = np.array(predictor.training_rest_joints)
    user_legs = rest[0, 1] - rest[[7, 8], 1].min()
    avatar_legs = avatar[0, 1] - avatar[[7, 8], 1].min()
    np.testing.assert_allclose(out["scale"], [user_legs / avatar_legs] * 3, rtol=1e-4)
    assert out["status"].startswith("AvatarPoser open | pose ") and out["errors"] == 0
    # ResetStream() restarted the stream: the server answered with a new ready before the next pose. (The
    # statuses applied need not show "reset": a newer pose may overtake it before LateUpdate takes it.)
    assert out["ready_before_reset"] >= 1 and out["ready_after_reset"] >= out["ready_before_reset"] + 1
    assert set(out["statuses"]) <= set(protocol.STATUSES) | {"none"}


def test_unity_component_sends_calibrate_and_reset_before_the_next_frame(unity_build, predictor):
    received = []
    origin = {"position": [0.0, 0.0, 0.0], "rotation": [0.0, 0.0, 0.0, 1.0]}
    frames, _ = _unity_frames(predictor, origin, seconds=0.1)
    data = {"origin": origin, "avatar_rest": np.array(predictor.training_rest_joints).tolist(), "frames": frames,
            "bone_frames": Rotation.identity(22).as_quat().tolist(), "pin": 1.0}
    with _websockets_server(_recording_server_handler(received)) as url:
        out = json.loads(_harness(unity_build, "controls", url, input_data=data))
    assert out["answered"] and out["status"].startswith("AvatarPoser open | pose ok #"), out
    kinds = [type(m).__name__ for m in received]
    assert kinds[:4] == ["Hello", "Calibrate", "Reset", "Frame"], kinds
    assert received[0] == protocol.Hello("unity", 60.0)
    assert not received[3].lost.any()


def test_unity_connection_reconnects_after_drops(unity_build):
    hellos = []

    async def drop_after_hello(ws):
        hellos.append(json.loads(await ws.recv()))
        await ws.close(1001, "going away")

    with _websockets_server(drop_after_hello) as url:
        out = json.loads(_harness(unity_build, "reconnect", url))
    assert out["reached"] and out["connects"] >= 3 and out["state"] == "Closed"
    assert len(hellos) >= 3 and all(h == {"type": "hello", "convention": "unity", "rate": 90} for h in hellos)


# ====================================================== C# sources the tests compile ===

UNITY_STUBS = r"""// Minimal stand-ins for the UnityEngine types AvatarPoserClient.cs uses, with Unity's semantics:
// Quaternion (x, y, z, w), Hamilton product, q * v rotates v; Transform with a parent chain.
using System;
using System.Collections.Generic;

namespace UnityEngine
{
    public struct Vector3
    {
        public float x, y, z;
        public Vector3(float x, float y, float z) { this.x = x; this.y = y; this.z = z; }
        public static Vector3 zero { get { return new Vector3(0, 0, 0); } }
        public static Vector3 up { get { return new Vector3(0, 1, 0); } }
        public static Vector3 forward { get { return new Vector3(0, 0, 1); } }
        public static Vector3 back { get { return new Vector3(0, 0, -1); } }
        public float magnitude { get { return (float)Math.Sqrt(x * x + y * y + z * z); } }
        public Vector3 normalized { get { float m = magnitude; return m > 1e-5f ? this / m : zero; } }
        public static Vector3 operator +(Vector3 a, Vector3 b) { return new Vector3(a.x + b.x, a.y + b.y, a.z + b.z); }
        public static Vector3 operator -(Vector3 a, Vector3 b) { return new Vector3(a.x - b.x, a.y - b.y, a.z - b.z); }
        public static Vector3 operator -(Vector3 a) { return new Vector3(-a.x, -a.y, -a.z); }
        public static Vector3 operator *(Vector3 a, float s) { return new Vector3(a.x * s, a.y * s, a.z * s); }
        public static Vector3 operator *(float s, Vector3 a) { return a * s; }
        public static Vector3 operator /(Vector3 a, float s) { return new Vector3(a.x / s, a.y / s, a.z / s); }
        public static float Dot(Vector3 a, Vector3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
        public static Vector3 Cross(Vector3 a, Vector3 b)
        { return new Vector3(a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x); }
        public static Vector3 Scale(Vector3 a, Vector3 b) { return new Vector3(a.x * b.x, a.y * b.y, a.z * b.z); }
        public static float Angle(Vector3 a, Vector3 b)
        {
            double d = Math.Sqrt((double)Dot(a, a) * Dot(b, b));
            if (d < 1e-15) return 0f;
            return (float)(Math.Acos(Math.Max(-1.0, Math.Min(1.0, Dot(a, b) / d))) * 180.0 / Math.PI);
        }
        public static Vector3 Lerp(Vector3 a, Vector3 b, float t) { t = Mathf.Clamp01(t); return a + (b - a) * t; }
        public override string ToString() { return "(" + x + ", " + y + ", " + z + ")"; }
    }

    public struct Quaternion
    {
        public float x, y, z, w;
        public Quaternion(float x, float y, float z, float w) { this.x = x; this.y = y; this.z = z; this.w = w; }
        public static Quaternion identity { get { return new Quaternion(0, 0, 0, 1); } }
        public static Quaternion operator *(Quaternion a, Quaternion b)
        {
            return new Quaternion(a.w * b.x + a.x * b.w + a.y * b.z - a.z * b.y,
                                  a.w * b.y + a.y * b.w + a.z * b.x - a.x * b.z,
                                  a.w * b.z + a.z * b.w + a.x * b.y - a.y * b.x,
                                  a.w * b.w - a.x * b.x - a.y * b.y - a.z * b.z);
        }
        public static Vector3 operator *(Quaternion q, Vector3 v)
        {
            var p = q * new Quaternion(v.x, v.y, v.z, 0) * Inverse(q);
            return new Vector3(p.x, p.y, p.z);
        }
        public static Quaternion Inverse(Quaternion q)
        {
            float n = q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w;
            return new Quaternion(-q.x / n, -q.y / n, -q.z / n, q.w / n);
        }
        public static Quaternion AngleAxis(float degrees, Vector3 axis)
        {
            var n = axis.normalized;
            double h = degrees * Math.PI / 360.0;
            float s = (float)Math.Sin(h);
            return new Quaternion(n.x * s, n.y * s, n.z * s, (float)Math.Cos(h));
        }
        public static Quaternion FromToRotation(Vector3 from, Vector3 to)
        {
            var axis = Vector3.Cross(from, to);
            float angle = Vector3.Angle(from, to);
            if (axis.magnitude < 1e-7f) axis = Math.Abs(from.x) < 0.9f ? Vector3.Cross(from, new Vector3(1, 0, 0)) : Vector3.Cross(from, Vector3.up);
            return AngleAxis(angle, axis);
        }
        public override string ToString() { return "(" + x + ", " + y + ", " + z + ", " + w + ")"; }
    }

    public static class Mathf
    {
        public const float Rad2Deg = (float)(180.0 / Math.PI);
        public static float Min(float a, float b) { return Math.Min(a, b); }
        public static float Max(float a, float b) { return Math.Max(a, b); }
        public static float Abs(float a) { return Math.Abs(a); }
        public static float Acos(float a) { return (float)Math.Acos(a); }
        public static float Clamp(float v, float lo, float hi) { return v < lo ? lo : v > hi ? hi : v; }
        public static float Clamp01(float v) { return Clamp(v, 0f, 1f); }
        public static float Lerp(float a, float b, float t) { return a + (b - a) * Clamp01(t); }
    }

    public struct Rect { public Rect(float x, float y, float w, float h) { } }

    public class Object
    {
        public string name = "";
    }

    public class GameObject : Object
    {
        public bool activeInHierarchy = true;
    }

    public class Component : Object
    {
        public Transform transformField;
        public GameObject gameObject = new GameObject();
        public Transform transform { get { return transformField; } }
        public T GetComponentInChildren<T>() where T : Component { return Children<T>(false).Count > 0 ? Children<T>(false)[0] : null; }
        public T[] GetComponentsInChildren<T>(bool includeInactive) where T : Component { return Children<T>(includeInactive).ToArray(); }
        public static readonly List<Component> All = new List<Component>();
        List<T> Children<T>(bool inactive) where T : Component
        {
            var found = new List<T>();
            foreach (var c in All)
            {
                var t = c as T;
                if (t == null) continue;
                for (var p = c.transform; p != null; p = p.parent)
                    if (p == transform) { found.Add(t); break; }
            }
            return found;
        }
    }

    public class Transform : Component
    {
        public Transform parent;
        public Vector3 localPosition = Vector3.zero;
        public Quaternion localRotation = Quaternion.identity;
        public Vector3 localScale = new Vector3(1, 1, 1);
        public Transform(string name, Transform parent) { this.name = name; this.parent = parent; transformField = this; All.Add(this); }
        public Vector3 TransformPoint(Vector3 p)
        {
            var local = localPosition + localRotation * Vector3.Scale(localScale, p);
            return parent == null ? local : parent.TransformPoint(local);
        }
        public Vector3 InverseTransformPoint(Vector3 p)
        {
            var inParent = parent == null ? p : parent.InverseTransformPoint(p);
            var v = Quaternion.Inverse(localRotation) * (inParent - localPosition);
            return new Vector3(v.x / localScale.x, v.y / localScale.y, v.z / localScale.z);
        }
        public Vector3 position
        {
            get { return parent == null ? localPosition : parent.TransformPoint(localPosition); }
            set { localPosition = parent == null ? value : parent.InverseTransformPoint(value); }
        }
        public Quaternion rotation
        {
            get { return parent == null ? localRotation : parent.rotation * localRotation; }
            set { localRotation = parent == null ? value : Quaternion.Inverse(parent.rotation) * value; }
        }
    }

    public class Behaviour : Component { public bool enabled = true; }
    public class MonoBehaviour : Behaviour { }

    public class Camera : Behaviour { public static Camera main; }

    public enum HumanBodyBones
    {
        Hips, LeftUpperLeg, RightUpperLeg, LeftLowerLeg, RightLowerLeg, LeftFoot, RightFoot, Spine, Chest, Neck,
        Head, LeftShoulder, RightShoulder, LeftUpperArm, RightUpperArm, LeftLowerArm, RightLowerArm, LeftHand,
        RightHand, LeftToes, RightToes, LeftEye, RightEye, Jaw, UpperChest = 54, LastBone = 55
    }

    public struct SkeletonBone { public string name; public Vector3 position; public Quaternion rotation; public Vector3 scale; }
    public struct HumanDescription { public SkeletonBone[] skeleton; }
    public class Avatar : Object { public HumanDescription humanDescription; }

    public class Animator : Behaviour
    {
        public Avatar avatar;
        public bool isHuman = true;
        public readonly Dictionary<HumanBodyBones, Transform> bones = new Dictionary<HumanBodyBones, Transform>();
        public Transform GetBoneTransform(HumanBodyBones bone) { Transform t; return bones.TryGetValue(bone, out t) ? t : null; }
    }

    public static class Debug
    {
        public static readonly List<string> Errors = new List<string>();
        public static void LogError(object message, Object context) { Errors.Add(message.ToString()); }
    }

    public static class Time
    {
        public static float unscaledDeltaTime = 1f / 90f;
        public static double realtimeSinceStartupAsDouble;
    }

    public static class GUI { public static void Label(Rect r, string text) { } }

    [AttributeUsage(AttributeTargets.Field)] public class HeaderAttribute : Attribute { public HeaderAttribute(string h) { } }
    [AttributeUsage(AttributeTargets.Field)] public class TooltipAttribute : Attribute { public TooltipAttribute(string t) { } }
    [AttributeUsage(AttributeTargets.Field)] public class RangeAttribute : Attribute { public RangeAttribute(float a, float b) { } }
    [AttributeUsage(AttributeTargets.Class)] public class DisallowMultipleComponentAttribute : Attribute { }
}

namespace UnityEngine.XR
{
    public enum XRNode { LeftEye, RightEye, CenterEye, Head, LeftHand, RightHand }
    public struct InputFeatureUsage<T> { public string name; public InputFeatureUsage(string n) { name = n; } }
    public static class CommonUsages
    {
        public static InputFeatureUsage<Vector3> devicePosition = new InputFeatureUsage<Vector3>("DevicePosition");
        public static InputFeatureUsage<Quaternion> deviceRotation = new InputFeatureUsage<Quaternion>("DeviceRotation");
        public static InputFeatureUsage<bool> isTracked = new InputFeatureUsage<bool>("IsTracked");
    }
    public struct InputDevice
    {
        public bool isValid;
        public Vector3 position; public Quaternion rotation; public bool tracked;
        public bool TryGetFeatureValue(InputFeatureUsage<Vector3> u, out Vector3 v) { v = position; return isValid; }
        public bool TryGetFeatureValue(InputFeatureUsage<Quaternion> u, out Quaternion v) { v = rotation; return isValid; }
        public bool TryGetFeatureValue(InputFeatureUsage<bool> u, out bool v) { v = tracked; return isValid; }
    }
    public static class InputDevices
    {
        public static readonly Dictionary<XRNode, InputDevice> Devices = new Dictionary<XRNode, InputDevice>();
        public static InputDevice GetDeviceAtXRNode(XRNode node) { InputDevice d; Devices.TryGetValue(node, out d); return d; }
    }
}
"""

HARNESS = r"""// Test harness: runs the engine-free parts of AvatarPoserClient.cs, and the component itself on stub
// UnityEngine types, and writes what it saw as JSON for tests/test_clients.py.
using System;
using System.Collections.Generic;
using System.Globalization;
using System.IO;
using System.Reflection;
using System.Text;
using System.Threading;
using AvatarPoser;
using UnityEngine;

static class Harness
{
    static Dictionary<string, object> Obj(object o) { return (Dictionary<string, object>)o; }
    static List<object> List(object o) { return (List<object>)o; }
    static double D(object o) { return (double)o; }
    static Vector3 V(object o) { var l = List(o); return new Vector3((float)D(l[0]), (float)D(l[1]), (float)D(l[2])); }
    static Quaternion Q(object o) { var l = List(o); return new Quaternion((float)D(l[0]), (float)D(l[1]), (float)D(l[2]), (float)D(l[3])); }
    static double[][] Rows(object o)
    {
        var l = List(o); var r = new double[l.Count][];
        for (int i = 0; i < l.Count; i++) { var row = List(l[i]); r[i] = new double[row.Count]; for (int k = 0; k < row.Count; k++) r[i][k] = D(row[k]); }
        return r;
    }
    static string J(Vector3 v) { return "[" + MiniJson.Number(v.x) + "," + MiniJson.Number(v.y) + "," + MiniJson.Number(v.z) + "]"; }
    static string J(Quaternion q) { return "[" + MiniJson.Number(q.x) + "," + MiniJson.Number(q.y) + "," + MiniJson.Number(q.z) + "," + MiniJson.Number(q.w) + "]"; }
    static string J(IEnumerable<Vector3> vs) { var parts = new List<string>(); foreach (var v in vs) parts.Add(J(v)); return "[" + string.Join(",", parts) + "]"; }

    /// An avatar of stub Transforms in its T-pose facing root +z: bones at the rest joints, with the given
    /// bone frames (rotation relative to the root), end sites as children of leaf bones.
    static Transform[] BuildAvatar(Transform root, double[][] rest, Quaternion[] frames, Dictionary<int, Transform> ends,
                                   Dictionary<string, object> endOffsets)
    {
        var bones = new Transform[SmplHumanoid.Count];
        for (int j = 0; j < bones.Length; j++)
        {
            int p = SmplHumanoid.Joints[j].Parent;
            bones[j] = new Transform(SmplHumanoid.Joints[j].Name, p < 0 ? root : bones[p]);
            bones[j].position = root.TransformPoint(SmplHumanoid.BodyToUnity(rest[j][0], rest[j][1], rest[j][2]));
            bones[j].rotation = root.rotation * frames[j];
        }
        if (endOffsets != null)
            foreach (var kv in endOffsets)
            {
                int j = int.Parse(kv.Key, CultureInfo.InvariantCulture);
                var o = List(kv.Value);
                var end = new Transform(SmplHumanoid.Joints[j].Name + "_end", bones[j]);
                end.position = bones[j].position + root.rotation * SmplHumanoid.BodyToUnity(D(o[0]), D(o[1]), D(o[2]));
                ends[j] = end;
            }
        return bones;
    }

    static Quaternion[] Quats(object o) { var l = List(o); var r = new Quaternion[l.Count]; for (int i = 0; i < l.Count; i++) r[i] = Q(l[i]); return r; }

    static Transform Place(Transform t, object pose)
    {
        var p = Obj(pose);
        t.position = V(p["position"]);
        t.rotation = Q(p["rotation"]);
        return t;
    }

    static string Retarget(Dictionary<string, object> input)
    {
        var origin = Place(new Transform("XR Origin", null), input["origin"]);
        var root = Place(new Transform("Avatar", null), input["avatar_root"]);
        var ends = new Dictionary<int, Transform>();
        var bones = BuildAvatar(root, Rows(input["avatar_rest"]), Quats(input["bone_frames"]), ends,
                                Obj(input["end_sites"]));
        var rig = HumanoidRig.Capture(root, bones);
        var rotations = Quats(input["bone_rotations"]);
        var rootPosition = V(input["root_position"]);
        rig.Apply(origin, rotations, rootPosition);
        var positions = new List<Vector3>();
        foreach (var b in bones) positions.Add(b.position);
        var endParts = new List<string>();
        foreach (var kv in ends) endParts.Add("\"" + kv.Key + "\":" + J(kv.Value.position));
        var joints = PoseMath.JointPositions(Rows(input["user_rest"]), rotations, rootPosition);
        return "{\"bones\":" + J(positions) + ",\"ends\":{" + string.Join(",", endParts) + "},\"joint_positions\":" +
               J(joints) + ",\"leg_length\":" + MiniJson.Number(rig.LegLength) + "}";
    }

    static string Ik(Dictionary<string, object> input)
    {
        var results = new List<string>();
        foreach (var c in List(input["cases"]))
        {
            var cs = Obj(c);
            var upper = new Transform("upper", null);
            upper.position = V(cs["a"]); upper.rotation = Q(cs["qa"]);
            var lower = new Transform("lower", upper);
            lower.position = V(cs["b"]); lower.rotation = Q(cs["qb"]);
            var end = new Transform("end", lower);
            end.position = V(cs["c"]);
            float left = PoseMath.TwoBoneIk(upper, lower, end, V(cs["target"]), V(cs["hint"]), (float)D(cs["weight"]));
            results.Add("{\"a\":" + J(upper.position) + ",\"b\":" + J(lower.position) + ",\"c\":" + J(end.position) +
                        ",\"left\":" + MiniJson.Number(left) + "}");
        }
        return "[" + string.Join(",", results) + "]";
    }

    static object Private(object o, string field)
    {
        return o.GetType().GetField(field, BindingFlags.NonPublic | BindingFlags.Instance).GetValue(o);
    }

    static void Call(object o, string method)
    {
        o.GetType().GetMethod(method, BindingFlags.NonPublic | BindingFlags.Instance).Invoke(o, null);
    }

    static bool WaitFor(Func<bool> condition, double seconds)
    {
        var until = DateTime.UtcNow.AddSeconds(seconds);
        while (!condition()) { if (DateTime.UtcNow > until) return false; Thread.Sleep(1); }
        return true;
    }

    sealed class Rig
    {
        public Transform Origin, Camera, Left, Right, AvatarRoot;
        public Transform[] Bones;
        public AvatarPoserClient Client;
        public Connection Connection;
    }

    /// An XR rig of stub Transforms (XR Origin > Camera Offset > camera, controllers), a Humanoid avatar
    /// under the origin, and the component, started and connected to url.
    static Rig StartRig(string url, Dictionary<string, object> input)
    {
        var rig = new Rig();
        rig.Origin = Place(new Transform("XR Origin", null), input["origin"]);
        var offset = new Transform("Camera Offset", rig.Origin);
        offset.localPosition = new Vector3(0f, 0.05f, 0f);
        rig.Camera = new Transform("Main Camera", offset);
        rig.Left = new Transform("LeftHand Controller", offset);
        rig.Right = new Transform("RightHand Controller", offset);
        rig.AvatarRoot = new Transform("Avatar", rig.Origin);
        var ends = new Dictionary<int, Transform>();
        rig.Bones = BuildAvatar(rig.AvatarRoot, Rows(input["avatar_rest"]), Quats(input["bone_frames"]), ends, null);
        var animator = new Animator();
        animator.transformField = rig.AvatarRoot;
        Component.All.Add(animator);
        for (int j = 0; j < rig.Bones.Length; j++) animator.bones[SmplHumanoid.Joints[j].Bone] = rig.Bones[j];

        var client = new AvatarPoserClient();
        client.transformField = new Transform("AvatarPoser", null);
        client.serverUrl = url;
        client.xrOrigin = rig.Origin;
        client.headCamera = rig.Camera;
        client.leftController = rig.Left;
        client.rightController = rig.Right;
        client.avatar = animator;
        client.rate = 60f;
        client.handPinWeight = (float)D(input["pin"]);
        Call(client, "Start");
        rig.Client = client;
        rig.Connection = (Connection)Private(client, "connection");
        var connection = rig.Connection;
        if (!WaitFor(() => connection.State == ConnectionState.Open, 20)) throw new Exception("never connected: " + connection.LastError);
        return rig;
    }

    /// The component end to end: frames through the real server, one at a time.
    static string Stream(string url, Dictionary<string, object> input)
    {
        var rig = StartRig(url, input);
        var client = rig.Client;
        var connection = rig.Connection;
        var frames = List(input["frames"]);
        int resetAt = (int)D(input["reset_at"]);
        var statuses = new List<string>();
        long readyBefore = -1, readyAfter = -1;
        for (int k = 0; k < frames.Count; k++)
        {
            var f = Obj(frames[k]);
            Place(rig.Camera, f["head"]); Place(rig.Left, f["left"]); Place(rig.Right, f["right"]);
            Time.realtimeSinceStartupAsDouble = k / 60.0;
            if (k == resetAt) { readyBefore = connection.ReadyReceived; client.ResetStream(); }
            Call(client, "LateUpdate");
            statuses.Add(client.PoseStatus ?? "none");
            int sent = k + 1;
            if (!WaitFor(() => connection.PosesReceived >= sent, 20)) throw new Exception("no pose for frame " + k);
            if (k == resetAt) readyAfter = connection.ReadyReceived;  // the server answers reset before the frame
        }
        Call(client, "LateUpdate");  // applies the pose of the last frame
        var pose = (PoseMessage)Private(client, "pose");
        string status = client.Status;
        long received = connection.PosesReceived;
        client.Disconnect();
        var statusParts = new List<string>();
        foreach (var s in statuses) statusParts.Add(MiniJson.Quote(s));
        var bones = rig.Bones;
        return "{\"left_hand\":" + J(bones[SmplHumanoid.LeftWrist].position) + ",\"right_hand\":" +
               J(bones[SmplHumanoid.RightWrist].position) + ",\"hips\":" + J(bones[0].position) +
               ",\"scale\":" + J(rig.AvatarRoot.localScale) +
               ",\"last_seq\":" + pose.Seq + ",\"received\":" + received + ",\"status\":" + MiniJson.Quote(status) +
               ",\"statuses\":[" + string.Join(",", statusParts) + "],\"errors\":" + connection.ErrorsReceived +
               ",\"ready_before_reset\":" + readyBefore + ",\"ready_after_reset\":" + readyAfter + "}";
    }

    /// Calibrate(), ResetStream() and one frame, against a server that records what it gets.
    static string Controls(string url, Dictionary<string, object> input)
    {
        var rig = StartRig(url, input);
        var f = Obj(List(input["frames"])[0]);
        Place(rig.Camera, f["head"]); Place(rig.Left, f["left"]); Place(rig.Right, f["right"]);
        rig.Client.Calibrate();
        rig.Client.ResetStream();
        Call(rig.Client, "LateUpdate");
        var connection = rig.Connection;
        bool answered = WaitFor(() => connection.PosesReceived >= 1, 20);
        Call(rig.Client, "LateUpdate");
        string status = rig.Client.Status;
        rig.Client.Disconnect();
        return "{\"answered\":" + (answered ? "true" : "false") + ",\"status\":" + MiniJson.Quote(status) + "}";
    }

    static string Reconnect(string url)
    {
        var connection = new Connection(url);
        connection.ReconnectSeconds = 0.1f;
        connection.Start();
        bool ok = WaitFor(() => connection.Connects >= 3, 20);
        string error = connection.LastError;
        connection.SendFrame("{}");
        connection.Dispose();
        return "{\"connects\":" + connection.Connects + ",\"reached\":" + (ok ? "true" : "false") +
               ",\"state\":" + MiniJson.Quote(connection.State.ToString()) + ",\"error\":" + MiniJson.Quote(error) + "}";
    }

    static string Json(string[] lines)
    {
        var parts = new List<string>();
        foreach (var line in lines)
        {
            try
            {
                Dictionary<string, object> obj;
                string type = Protocol.TypeOf(line, out obj);
                string detail = "";
                if (type == "pose") { var p = Protocol.ReadPose(obj); detail = p.Seq + " " + p.Status + " " + p.HasBoneRotations + " " + p.Poses[3].ToString("R", CultureInfo.InvariantCulture); }
                else if (type == "ready") detail = Protocol.ReadReady(obj)[21][0].ToString("R", CultureInfo.InvariantCulture);
                else if (obj.ContainsKey("message")) detail = (string)obj["message"];
                parts.Add(MiniJson.Quote("ok " + type + " " + detail));
            }
            catch (ProtocolException e) { parts.Add(MiniJson.Quote("error " + e.Message)); }
        }
        return "[" + string.Join(",", parts) + "]";
    }

    static int Main(string[] args)
    {
        Thread.CurrentThread.CurrentCulture = new CultureInfo("de-DE");  // a comma decimal separator must not leak in
        string mode = args[0], output;
        if (mode == "retarget") output = Retarget(Obj(MiniJson.Parse(File.ReadAllText(args[1]))));
        else if (mode == "ik") output = Ik(Obj(MiniJson.Parse(File.ReadAllText(args[1]))));
        else if (mode == "stream") output = Stream(args[1], Obj(MiniJson.Parse(File.ReadAllText(args[2]))));
        else if (mode == "controls") output = Controls(args[1], Obj(MiniJson.Parse(File.ReadAllText(args[2]))));
        else if (mode == "reconnect") output = Reconnect(args[1]);
        else if (mode == "json") output = Json(File.ReadAllLines(args[1]));
        else if (mode == "frame")
            output = Protocol.Hello(90f, "quest") + "\n" + Protocol.Frame(17, 0.1889, new TrackerPose(new Vector3(0.1f, 1.6f, -0.25f), new Quaternion(0f, 0.1f, 0f, 0.995f), true),
                                                   new TrackerPose(Vector3.zero, Quaternion.identity, false),
                                                   new TrackerPose(new Vector3(0.3f, 1.1f, 0.2f), new Quaternion(0.5f, 0.5f, 0.5f, 0.5f), true))
                     + "\n" + Protocol.Control("calibrate");
        else { Console.Error.WriteLine("unknown mode " + mode); return 2; }
        Console.Out.Write(output);
        return 0;
    }
}
"""
