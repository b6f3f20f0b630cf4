"""Tests of avatarposer.live.vmc: the HumanBodyBones table, Unity local rotations, and real OSC bundles on loopback."""
from __future__ import annotations

import asyncio
import json
import math
import threading
import time

import numpy as np
import pytest
import torch
from pythonosc.dispatcher import Dispatcher
from pythonosc.osc_server import ThreadingOSCUDPServer
from scipy.spatial.transform import Rotation

from avatarposer.headset import devices
from avatarposer.geometry.fk import forward_kinematics_np
from avatarposer.live import vmc
from avatarposer.live.server import BackgroundServer, LiveServer
from avatarposer.learn.predictor import Predictor
from avatarposer.learn.networks import build_model
from avatarposer.geometry.rotations import axis_angle_to_matrix_np
from avatarposer.geometry.skeleton import JOINT_NAMES, NEUTRAL_REST_JOINTS, PARENTS


# The T-pose facing Unity's forward (+z = world +y): body +x (left) -> world -x, +y (up) -> +z, +z -> +y.
FACING_UNITY_FORWARD = np.array([[-1.0, 0, 0], [0, 0, 1], [0, 1, 0]])
IDENTITY_XYZW = [0.0, 0.0, 0.0, 1.0]


def _t_pose() -> np.ndarray:
    local = np.broadcast_to(np.eye(3), (22, 3, 3)).copy()
    local[0] = FACING_UNITY_FORWARD
    return local


class _Receiver:
    """A python-osc UDP server on a free loopback port collecting every message (bundles unpacked)."""

    def __init__(self):
        self.messages: list[tuple[str, tuple]] = []
        self.lock = threading.Lock()
        dispatcher = Dispatcher()
        dispatcher.set_default_handler(self._collect)
        self.server = ThreadingOSCUDPServer(("127.0.0.1", 0), dispatcher)
        self.port = self.server.server_address[1]
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def _collect(self, address, *args):
        with self.lock:
            self.messages.append((address, args))

    def wait_for(self, address: str, count: int, timeout: float = 10.0) -> list[tuple]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                got = [a for addr, a in self.messages if addr == address]
            if len(got) >= count:
                return got
            time.sleep(0.01)
        raise AssertionError(f"only {len(got)} of {count} {address} messages arrived")

    def close(self):
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def receiver():
    r = _Receiver()
    yield r
    r.close()


def test_table_maps_every_smpl_joint_to_a_distinct_humanbodybones_name():
    assert [s for s, _ in vmc.HUMANOID_BONES] == list(JOINT_NAMES)
    assert len(set(vmc.BONE_NAMES)) == 22
    assert vmc.BONE_NAMES[0] == "Hips" and vmc.BONE_NAMES[15] == "Head"
    assert vmc.BONE_NAMES[18] == "LeftLowerArm" and vmc.BONE_NAMES[21] == "RightHand"
    # left joints map to left bones
    for smpl, unity in vmc.HUMANOID_BONES:
        assert smpl.startswith("left_") == unity.startswith("Left")
        assert smpl.startswith("right_") == unity.startswith("Right")


def test_t_pose_gives_identity_local_rotations_and_rest_offsets():
    pose = vmc.vmc_pose(_t_pose(), np.zeros(3), NEUTRAL_REST_JOINTS)
    np.testing.assert_allclose(pose.bone_rotations, np.tile(IDENTITY_XYZW, (22, 1)), atol=1e-9)
    # Hips at the pelvis (AMASS: trans + rest pelvis) in Unity axes: world (x, y, z) -> Unity (x, z, y)
    pelvis_world = NEUTRAL_REST_JOINTS[0]
    np.testing.assert_allclose(pose.bone_positions[0], pelvis_world[[0, 2, 1]], atol=1e-9)
    # The left elbow is to the avatar's left: Unity -x (Unity's +x is the avatar's right)
    left_elbow = pose.bone_positions[18]
    assert left_elbow[0] < -0.2 and abs(left_elbow[1]) < 0.05 and abs(left_elbow[2]) < 0.05
    bone_lengths = np.linalg.norm(NEUTRAL_REST_JOINTS[1:] - NEUTRAL_REST_JOINTS[list(PARENTS[1:])], axis=-1)
    np.testing.assert_allclose(np.linalg.norm(pose.bone_positions[1:], axis=-1), bone_lengths, atol=1e-9)


def test_known_elbow_bend_gives_the_expected_unity_rotation():
    local = _t_pose()
    # SMPL: the left forearm (along body +x) swung forward (+z): -90 deg about the body's y axis.
    local[18] = Rotation.from_euler("y", -90, degrees=True).as_matrix()
    # Unity: the left forearm (along -x) swung forward (+z): +90 deg about +y, Quaternion.Euler(0, 90, 0).
    expected = [0.0, math.sin(math.pi / 4), 0.0, math.cos(math.pi / 4)]
    pose = vmc.vmc_pose(local, np.zeros(3), NEUTRAL_REST_JOINTS)
    np.testing.assert_allclose(pose.bone_rotations[18], expected, atol=1e-9)
    others = np.delete(pose.bone_rotations, 18, axis=0)
    np.testing.assert_allclose(others, np.tile(IDENTITY_XYZW, (21, 1)), atol=1e-9)
    # and the wrist really moved forward in Unity: +z of the elbow
    forearm = Rotation.from_quat(pose.bone_rotations[18]).apply(pose.bone_positions[20])
    assert forearm[2] > 0.2 and abs(forearm[0]) < 0.02


def test_hips_carry_the_global_orientation_in_unity_axes():
    local = _t_pose()
    turn = Rotation.from_euler("z", 90, degrees=True).as_matrix()  # a left turn about the world's up
    local[0] = turn @ FACING_UNITY_FORWARD
    pose = vmc.vmc_pose(local, np.array([1.0, 2.0, 0.5]), NEUTRAL_REST_JOINTS)
    _, global_rotmats = forward_kinematics_np(local, np.array([1.0, 2.0, 0.5]), NEUTRAL_REST_JOINTS)
    np.testing.assert_allclose(pose.bone_rotations[0], devices.bone_rotations("unity", global_rotmats)[0], atol=1e-9)
    # a turn about up is a rotation about Unity's y axis only
    assert abs(pose.bone_rotations[0][0]) < 1e-9 and abs(pose.bone_rotations[0][2]) < 1e-9
    np.testing.assert_allclose(np.abs(pose.bone_rotations[0][[1, 3]]), [math.sqrt(0.5)] * 2, atol=1e-9)


def test_bundles_decode_with_a_real_python_osc_receiver(receiver):
    rng = np.random.default_rng(0)
    local = axis_angle_to_matrix_np(0.5 * rng.normal(size=(22, 3)))
    with vmc.VmcSender("127.0.0.1", receiver.port) as sender:
        sender.send(local, np.array([0.2, -0.1, 0.0]), NEUTRAL_REST_JOINTS, time=1.5)
        bones = receiver.wait_for(vmc.BONE_ADDRESS, 22)
        roots = receiver.wait_for(vmc.ROOT_ADDRESS, 1)
        oks = receiver.wait_for(vmc.OK_ADDRESS, 1)
        times = receiver.wait_for(vmc.TIME_ADDRESS, 1)
    assert sorted(b[0] for b in bones) == sorted(vmc.BONE_NAMES)
    assert roots[0][0] == "root" and len(roots[0]) == 8
    np.testing.assert_allclose(roots[0][1:], [0, 0, 0, 0, 0, 0, 1], atol=1e-7)
    assert oks[0] == (1,) and times[0][0] == pytest.approx(1.5)
    expected = vmc.vmc_pose(local, np.array([0.2, -0.1, 0.0]), NEUTRAL_REST_JOINTS)
    for name, *values in bones:
        assert len(values) == 7
        q = np.array(values[3:])
        assert abs(np.linalg.norm(q) - 1) < 1e-5
        k = vmc.BONE_NAMES.index(name)
        np.testing.assert_allclose(values[:3], expected.bone_positions[k], atol=1e-6)  # float32 on the wire
        np.testing.assert_allclose(q, expected.bone_rotations[k], atol=1e-6)


def test_closed_sender_raises():
    sender = vmc.VmcSender("127.0.0.1", 9)
    sender.close()
    sender.close()
    with pytest.raises(RuntimeError, match="closed"):
        sender.send(_t_pose(), np.zeros(3), NEUTRAL_REST_JOINTS, 0.0)


@pytest.mark.parametrize("text, expected", [("127.0.0.1:39539", ("127.0.0.1", 39539)), ("39540", ("127.0.0.1", 39540)),
                                            ("[::1]:5000", ("::1", 5000))])
def test_parse_vmc_address(text, expected):
    assert vmc.parse_vmc_address(text) == expected


@pytest.mark.parametrize("text", ["host:port", "host:0", "host:70000"])
def test_parse_vmc_address_rejects(text):
    with pytest.raises(ValueError, match="--vmc"):
        vmc.parse_vmc_address(text)


def test_server_sends_one_bundle_per_pose(receiver):
    from websockets.asyncio.client import connect

    torch.manual_seed(0)
    predictor = Predictor(build_model("default", 3, embed_dim=32, num_heads=4, ff_dim=64))
    sender = vmc.VmcSender("127.0.0.1", receiver.port)
    frames = 5

    async def client(url):
        async with connect(url) as ws:
            await ws.send(json.dumps({"type": "hello", "convention": "world", "rate": 60}))
            assert json.loads(await ws.recv())["type"] == "ready"
            for i in range(frames):
                pose = {"position": {"x": 0.0, "y": 0.0, "z": 1.6}, "rotation": {"x": 0.7071068, "y": 0, "z": 0,
                                                                                  "w": 0.7071068}}
                hand = {"position": {"x": 0.3 * (i % 2 * 2 - 1), "y": 0.0, "z": 1.0}, "rotation": pose["rotation"]}
                await ws.send(json.dumps({"type": "frame", "seq": i, "time": i / 60, "head": pose,
                                          "left_wrist": hand, "right_wrist": hand}))
                assert json.loads(await ws.recv())["type"] == "pose"  # one at a time: none dropped

    with BackgroundServer(LiveServer(predictor, port=0, vmc=sender)) as server:
        asyncio.run(client(server.url))
    sender.close()
    assert len(receiver.wait_for(vmc.TIME_ADDRESS, frames)) == frames
    assert len(receiver.wait_for(vmc.BONE_ADDRESS, 22 * frames)) == 22 * frames
    times = [t[0] for t in receiver.wait_for(vmc.TIME_ADDRESS, frames)]
    np.testing.assert_allclose(sorted(times), np.arange(frames) / 60, atol=1e-6)


# ======================================================= an independent VMC parser: PyPI vmcp ===
#
# vmcp (osc4py3 backend) is another implementation of the VMC protocol, with its own OSC decoder and
# its own table of Unity's HumanBodyBones: what it parses is what a Marionette would see.

# Unity's humanoid hierarchy (HumanBodyBones, a VRM's required bones and Chest/UpperChest/Toes), written
# out here rather than taken from vmc.py: bone -> parent, Hips -> the model root.
UNITY_PARENTS = {
    "Hips": None, "Spine": "Hips", "Chest": "Spine", "UpperChest": "Chest", "Neck": "UpperChest", "Head": "Neck",
    "LeftShoulder": "UpperChest", "LeftUpperArm": "LeftShoulder", "LeftLowerArm": "LeftUpperArm",
    "LeftHand": "LeftLowerArm", "RightShoulder": "UpperChest", "RightUpperArm": "RightShoulder",
    "RightLowerArm": "RightUpperArm", "RightHand": "RightLowerArm", "LeftUpperLeg": "Hips",
    "LeftLowerLeg": "LeftUpperLeg", "LeftFoot": "LeftLowerLeg", "LeftToes": "LeftFoot", "RightUpperLeg": "Hips",
    "RightLowerLeg": "RightUpperLeg", "RightFoot": "RightLowerLeg", "RightToes": "RightFoot",
}
# The project world (right-handed, z up) -> Unity (left-handed, y up, z forward): (x, y, z) -> (x, z, y).
WORLD_TO_UNITY = np.array([[1.0, 0, 0], [0, 0, 1], [0, 1, 0]])
# The SMPL body frame (y up, facing +z, +x the body's left) -> Unity's for an avatar facing +z (+x its right).
BODY_TO_UNITY = np.diag([-1.0, 1.0, 1.0])
VMC_ADDRESSES = {"/VMC/Ext/Root/Pos", "/VMC/Ext/Bone/Pos", "/VMC/Ext/OK", "/VMC/Ext/T"}


def _free_udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _VmcpReceiver:
    """vmcp's receiver on a free loopback UDP port: its parsed events in arrival order, and every address."""

    def __init__(self, osc, events_module):
        self.osc, self.ev = osc, events_module
        self.port = _free_udp_port()
        receiver = osc.create_receiver("127.0.0.1", self.port, f"avatarposer-test-{self.port}").open()
        self.events, self.addresses = [], []
        for event in (self.ev.RootTransformEvent, self.ev.BoneTransformEvent, self.ev.StateEvent,
                      self.ev.RelativeTimeEvent):
            receiver.register_handler(event.ADDRESS_PATTERN,
                                      lambda *args, event=event: self.events.append(event.from_message_data(*args)),
                                      osc.backend.ARG_READERNAME + osc.backend.ARG_ADDRESS + osc.backend.ARG_DATA)
        receiver.register_handler("*", lambda address, *args: self.addresses.append(address),
                                  osc.backend.ARG_ADDRESS + osc.backend.ARG_DATAUNPACK)

    def collect(self, count: int, timeout: float = 20.0) -> list:
        """Process incoming datagrams until ``count`` events arrived (then a little longer for strays)."""
        deadline = time.monotonic() + timeout
        while len(self.events) < count and time.monotonic() < deadline:
            self.osc.run()
            time.sleep(0.001)
        for _ in range(50):  # anything beyond count is a stray message the test should see
            self.osc.run()
            time.sleep(0.001)
        assert len(self.events) >= count, f"only {len(self.events)} of {count} VMC events arrived"
        return self.events


@pytest.fixture(scope="module")
def vmcp_osc():
    """One osc4py3 event loop for the module (osc4py3 1.0.3 cannot start again once terminated in a process)."""
    pytest.importorskip("vmcp", reason="PyPI vmcp is in the test extras: pip install -e '.[test]'")
    from vmcp.osc import OSC
    from vmcp.osc.backend.osc4py3 import as_eventloop

    with OSC(as_eventloop) as osc:
        yield osc


@pytest.fixture
def vmcp_receiver(vmcp_osc):
    from vmcp import events

    return _VmcpReceiver(vmcp_osc, events)


def _bundles(receiver) -> list[dict]:
    """The events cut into VMC bundles: each must be Root, 22 Bones, OK, T in this order (one bundle a pose)."""
    ev, out, current = receiver.ev, [], []
    for event in receiver.events:
        current.append(event)
        if isinstance(event, ev.RelativeTimeEvent):
            kinds = [type(e).__name__ for e in current]
            assert kinds == ["RootTransformEvent"] + ["BoneTransformEvent"] * 22 + ["StateEvent",
                                                                                    "RelativeTimeEvent"], kinds
            root, bones, state, stamp = current[0], current[1:23], current[23], current[24]
            out.append({"root": root, "bones": {b.joint.value: b for b in bones}, "state": state,
                        "time": stamp.delta, "names": [b.joint for b in bones]})
            current = []
    assert current == [], "a bundle was cut short"
    return out


def _unity_chain(bundle) -> tuple[dict, dict]:
    """World positions [m] and rotation matrices of every bone, composed in Unity from the local transforms:
    world = parent.world * (localPosition, localRotation), Hips under the model root."""
    root = bundle["root"]
    positions = {None: np.array([root.position.x, root.position.y, root.position.z])}
    rotations = {None: Rotation.from_quat([root.rotation.x, root.rotation.y, root.rotation.z, root.rotation.w])}
    for name in UNITY_PARENTS:  # parents come first in the table
        bone, parent = bundle["bones"][name], UNITY_PARENTS[name]
        local_p = np.array([bone.position.x, bone.position.y, bone.position.z])
        local_q = Rotation.from_quat([bone.rotation.x, bone.rotation.y, bone.rotation.z, bone.rotation.w])
        positions[name] = positions[parent] + rotations[parent].apply(local_p)
        rotations[name] = rotations[parent] * local_q
    return ({k: v for k, v in positions.items() if k}, {k: v.as_matrix() for k, v in rotations.items() if k})


def test_vmcp_reads_a_t_pose_as_identity_bones_at_the_rest_offsets_in_unity_axes(vmcp_receiver):
    from vmcp.typing import Bone, ModelState

    rest = NEUTRAL_REST_JOINTS * 1.1  # another body than the template
    trans = np.array([0.3, -0.2, 0.05])
    with vmc.VmcSender("127.0.0.1", vmcp_receiver.port) as sender:
        sender.send(_t_pose(), trans, rest, time=2.5)
        vmcp_receiver.collect(25)
    (bundle,) = _bundles(vmcp_receiver)
    assert set(vmcp_receiver.addresses) == VMC_ADDRESSES and len(vmcp_receiver.addresses) == 25
    # message types and names as vmcp reads them: the model root, 22 HumanBodyBones, "loaded", the time
    assert bundle["root"].joint == "root" and bundle["root"].address == "/VMC/Ext/Root/Pos"
    np.testing.assert_array_equal([bundle["root"].position.x, bundle["root"].position.y, bundle["root"].position.z,
                                   bundle["root"].rotation.w], [0, 0, 0, 1])
    assert all(isinstance(name, Bone) for name in bundle["names"]) and set(bundle["bones"]) == set(UNITY_PARENTS)
    assert bundle["state"].model_state == ModelState.LOADED and bundle["time"] == pytest.approx(2.5)
    smpl = dict(zip(vmc.BONE_NAMES, range(22)))
    for name, bone in bundle["bones"].items():
        assert bone.address == "/VMC/Ext/Bone/Pos"
        # the T-pose is every bone's identity
        np.testing.assert_allclose([bone.rotation.x, bone.rotation.y, bone.rotation.z, bone.rotation.w],
                                   IDENTITY_XYZW, atol=1e-7)
        j = smpl[name]
        if name == "Hips":  # the pelvis (AMASS: trans + rest pelvis), world z up -> Unity y up
            expected = WORLD_TO_UNITY @ (trans + rest[0])
        else:  # the rest offset from the parent joint, body frame -> Unity (mirrored x: left-handed)
            expected = BODY_TO_UNITY @ (rest[j] - rest[PARENTS[j]])
        np.testing.assert_allclose([bone.position.x, bone.position.y, bone.position.z], expected, atol=1e-6,
                                   err_msg=name)
    # Unity's axes, read off the avatar: +x its right, +y up, +z forward
    p = {name: np.array([b.position.x, b.position.y, b.position.z]) for name, b in bundle["bones"].items()}
    assert p["LeftUpperArm"][0] < -0.05 and p["RightUpperArm"][0] > 0.05
    assert p["Head"][1] > 0.05 and p["LeftLowerLeg"][1] < -0.3 and p["LeftToes"][2] > 0.08


def test_vmcp_reads_the_servers_stream_as_the_forward_kinematics_of_its_poses(vmcp_receiver):
    """The live server with the shipped model streams a walk; vmcp's bones, chained in Unity, are the FK joints
    of the server's pose replies in Unity axes, and turn as the joints do."""
    from websockets.sync.client import connect

    from avatarposer.headset.features import TrackerSignals
    from avatarposer.live import protocol
    from avatarposer.learn.checkpoint import load_checkpoint
    from avatarposer.geometry.rotations import matrix_to_quaternion_np, quat_wxyz_to_xyzw
    from avatarposer.geometry.skeleton import Skeleton
    from avatarposer.data.synthetic import synthetic_motion

    predictor = load_checkpoint("default")
    signals = TrackerSignals.from_motion(synthetic_motion("walk", seconds=0.3, fps=60.0,
                                                          skeleton=Skeleton(predictor.training_rest_joints)))
    quats = quat_wxyz_to_xyzw(matrix_to_quaternion_np(signals.rotations))
    replies = {}
    with vmc.VmcSender("127.0.0.1", vmcp_receiver.port) as sender, \
            BackgroundServer(LiveServer(predictor, port=0, vmc=sender)) as server, \
            connect(server.url, compression=None, open_timeout=30) as ws:
        ws.send(protocol.encode(protocol.hello_message("world", 60.0)))
        ready = protocol.parse_server_message(ws.recv(timeout=60))
        for k, (p, q) in enumerate(zip(signals.positions, quats)):
            ws.send(protocol.encode(protocol.frame_message(k, k / 60, p, q)))
            reply = protocol.parse_server_message(ws.recv(timeout=30))
            assert reply["type"] == "pose" and reply["seq"] == k, reply
            replies[round(reply["time"], 6)] = reply
        vmcp_receiver.collect(25 * len(replies))
    bundles = _bundles(vmcp_receiver)
    assert len(bundles) == len(replies) and set(vmcp_receiver.addresses) == VMC_ADDRESSES
    rest = np.array(ready["rest_joints"])
    worst_p = worst_r = 0.0
    for bundle in bundles:
        reply = replies[round(bundle["time"], 6)]
        pos, rot = forward_kinematics_np(axis_angle_to_matrix_np(np.reshape(reply["poses"], (22, 3))),
                                         np.array(reply["trans"]), rest)
        chain_p, chain_r = _unity_chain(bundle)
        for name, j in zip(vmc.BONE_NAMES, range(22)):
            worst_p = max(worst_p, np.abs(chain_p[name] - WORLD_TO_UNITY @ pos[j]).max())
            # the joint's rotation from the T-pose facing Unity's forward, seen in Unity's axes
            expected = WORLD_TO_UNITY @ rot[j] @ FACING_UNITY_FORWARD.T @ WORLD_TO_UNITY.T
            worst_r = max(worst_r, Rotation.from_matrix(chain_r[name].T @ expected).magnitude())
    assert worst_p < 2e-5 and worst_r < 5e-5, (worst_p, worst_r)  # float32 on the wire [m], [rad]
