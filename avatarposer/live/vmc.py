"""VMC protocol sender: every pose as OSC over UDP for VSeeFace-, EVMC4U- and VMC4B-style receivers.

The VMC protocol (https://protocol.vmc.info/english, Marionette spec
https://protocol.vmc.info/marionette-spec) carries a VRM avatar's pose as OSC
messages, which a *Performer* (here: the live server) sends to a *Marionette*
(EVMC4U in Unity, VMC4UE in Unreal, VMC4B in Blender; commonly UDP port 39539):

==========================  =============================================================
``/VMC/Ext/Root/Pos``       (s) ``"root"``, (f) p.x p.y p.z, (f) q.x q.y q.z q.w -- the model root
``/VMC/Ext/Bone/Pos``       (s) Unity ``HumanBodyBones`` name, (f) p.x p.y p.z q.x q.y q.z q.w --
                            the bone's *local* position and rotation (``Transform.localPosition`` /
                            ``localRotation``), one message per bone
``/VMC/Ext/OK``             (i) loaded: 1 once bones are being sent
``/VMC/Ext/T``              (f) the sender's relative time [s]
==========================  =============================================================

All positions and quaternions are in Unity's axes (left-handed, +y up, +z
forward, metres; ``Quaternion`` xyzw), relative to the avatar's T-pose: a
normalised VRM humanoid's bones all have identity local rotations in its
T-pose facing +z, so a T-pose here sends identity for every bone.

We send the root as the identity at the origin of the client's tracking space
(floor level) and the ``Hips`` bone at the pelvis, so receivers that apply bone
positions ("Bone Position Synchronize") place the avatar where the user is.
One OSC bundle per pose keeps a pose atomic (as the protocol's
``SampleBonesSendBundle.cs`` does).

The SMPL -> HumanBodyBones table is :data:`HUMANOID_BONES`; the axes come from
``devices.bone_rotations('unity', ...)`` and ``devices.position_to_convention``.
"""
from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import AvatarPoserError
from ..geometry.fk import forward_kinematics_np
from ..geometry.skeleton import JOINT_NAMES, PARENTS
from ..headset import devices

DEFAULT_PORT = 39539  # the VMC protocol's usual Marionette port

# SMPL joint -> Unity HumanBodyBones name (https://docs.unity3d.com/ScriptReference/HumanBodyBones.html),
# in SMPL order. Both hierarchies have the same tree: Hips > Spine > Chest > UpperChest > Neck > Head,
# UpperChest > Shoulder > UpperArm > LowerArm > Hand, Hips > UpperLeg > LowerLeg > Foot > Toes.
HUMANOID_BONES: tuple[tuple[str, str], ...] = (
    ("pelvis", "Hips"),
    ("left_hip", "LeftUpperLeg"),
    ("right_hip", "RightUpperLeg"),
    ("spine1", "Spine"),
    ("left_knee", "LeftLowerLeg"),
    ("right_knee", "RightLowerLeg"),
    ("spine2", "Chest"),
    ("left_ankle", "LeftFoot"),
    ("right_ankle", "RightFoot"),
    ("spine3", "UpperChest"),
    ("left_foot", "LeftToes"),
    ("right_foot", "RightToes"),
    ("neck", "Neck"),
    ("left_collar", "LeftShoulder"),
    ("right_collar", "RightShoulder"),
    ("head", "Head"),
    ("left_shoulder", "LeftUpperArm"),
    ("right_shoulder", "RightUpperArm"),
    ("left_elbow", "LeftLowerArm"),
    ("right_elbow", "RightLowerArm"),
    ("left_wrist", "LeftHand"),
    ("right_wrist", "RightHand"),
)
assert tuple(s for s, _ in HUMANOID_BONES) == JOINT_NAMES
BONE_NAMES: tuple[str, ...] = tuple(u for _, u in HUMANOID_BONES)  # HumanBodyBones name of SMPL joint k

ROOT_ADDRESS = "/VMC/Ext/Root/Pos"
BONE_ADDRESS = "/VMC/Ext/Bone/Pos"
OK_ADDRESS = "/VMC/Ext/OK"
TIME_ADDRESS = "/VMC/Ext/T"
ROOT_NAME = "root"  # fixed by the protocol
_PARENT_OR_SELF = [0, *PARENTS[1:]]  # the Hips (root joint) is its own parent here


@dataclasses.dataclass(frozen=True)
class VmcPose:
    """One pose in VMC terms (Unity axes).

    Attributes:
        bone_positions: (22,3) [m] ``localPosition`` of each bone (``BONE_NAMES`` order);
            the Hips' is relative to the root (the tracking-space origin).
        bone_rotations: (22,4) unit ``localRotation`` xyzw relative to the T-pose, w >= 0.
    """

    bone_positions: np.ndarray
    bone_rotations: np.ndarray


def vmc_pose(local_rotmats: np.ndarray, trans: np.ndarray, rest_joints: np.ndarray, *,
             fk: tuple[np.ndarray, np.ndarray] | None = None) -> VmcPose:
    """SMPL pose -> VMC bone transforms.

    Args:
        local_rotmats: (22,3,3) local rotations, root = global orientation (project world, z up).
        trans: (3,) [m] AMASS trans in the project world.
        rest_joints: (22,3) [m] rest joints (SMPL body frame).
        fk: the pose's ``fk.forward_kinematics_np`` result (positions, global rotations) when
            already computed.

    Returns:
        the :class:`VmcPose` (Unity axes, relative to the T-pose).
    """
    positions, global_rotmats = fk if fk is not None else forward_kinematics_np(local_rotmats, trans, rest_joints)
    world_q = devices.bone_rotations("unity", global_rotmats)  # (22,4) xyzw, identity for a T-pose facing +z
    world_p = devices.position_to_convention("unity", positions)  # (22,3)
    world = Rotation.from_quat(world_q)
    to_parent = Rotation.from_quat(world_q[_PARENT_OR_SELF]).inv()
    local_q = (to_parent * world).as_quat()
    local_p = to_parent.apply(world_p - world_p[_PARENT_OR_SELF])
    local_q[0], local_p[0] = world_q[0], world_p[0]  # Hips: relative to the root, the identity at the origin
    local_q = local_q / np.linalg.norm(local_q, axis=-1, keepdims=True)
    local_q = np.where(local_q[:, 3:] < 0, -local_q, local_q)
    return VmcPose(local_p, local_q)


def vmc_bundle(pose: VmcPose, time: float):
    """One OSC bundle (``pythonosc.osc_bundle.OscBundle``): Root, 22 Bones, OK, T."""
    from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
    from pythonosc.osc_message_builder import OscMessageBuilder

    def message(address: str, *args) -> object:
        builder = OscMessageBuilder(address)
        for a in args:
            builder.add_arg(a)
        return builder.build()

    bundle = OscBundleBuilder(IMMEDIATELY)
    bundle.add_content(message(ROOT_ADDRESS, ROOT_NAME, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0))
    for name, p, q in zip(BONE_NAMES, pose.bone_positions.tolist(), pose.bone_rotations.tolist()):
        bundle.add_content(message(BONE_ADDRESS, name, *p, *q))
    bundle.add_content(message(OK_ADDRESS, 1))
    bundle.add_content(message(TIME_ADDRESS, float(time)))
    return bundle.build()


class VmcSender:
    """Sends poses to a VMC receiver (``HOST:PORT``) over UDP; use as a context manager or :meth:`close`.

    A receiver that is not listening loses the datagrams; the sender never raises on that.
    """

    def __init__(self, host: str, port: int = DEFAULT_PORT):
        from pythonosc.udp_client import UDPClient

        self.address = (host, int(port))
        self._client = UDPClient(host, int(port))
        self.errors = 0  # datagrams the OS refused (e.g. no route)
        self._closed = False

    def send(self, local_rotmats: np.ndarray, trans: np.ndarray, rest_joints: np.ndarray, time: float, *,
             fk: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Send one pose (arguments as :func:`vmc_pose`; ``time`` [s] for ``/VMC/Ext/T``). Thread-safe."""
        if self._closed:
            raise RuntimeError(f"VmcSender to {self.address[0]}:{self.address[1]} is closed")
        bundle = vmc_bundle(vmc_pose(local_rotmats, trans, rest_joints, fk=fk), time)
        try:
            self._client.send(bundle)
        except OSError:
            self.errors += 1

    def close(self) -> None:
        """Close the socket (idempotent)."""
        if not self._closed:
            self._closed = True
            self._client.close()

    def __enter__(self) -> "VmcSender":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def parse_vmc_address(text: str) -> tuple[str, int]:
    """``'HOST:PORT'`` (or ``'PORT'``, meaning 127.0.0.1) -> (host, port); ValueError naming the problem."""
    host, sep, port = text.rpartition(":")
    host = host.strip("[]") if sep else "127.0.0.1"
    try:
        number = int(port)
    except ValueError:
        raise AvatarPoserError(f"--vmc {text!r}: expected HOST:PORT, e.g. 127.0.0.1:{DEFAULT_PORT}") from None
    if not 0 < number < 65536:
        raise AvatarPoserError(f"--vmc {text!r}: port must be in 1..65535")
    return host or "127.0.0.1", number
