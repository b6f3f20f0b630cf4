"""Synthetic SMPL-22 clips (walk, turn, reach, crouch) for the demo and for tests without data.

Hand-made joint-angle curves, not captured motion: periodic hip/knee swing with
the knee bent during the swing phase, counter-swinging arms, a reach of one arm
towards a target in front of the body, a squat with the feet kept flat. Two
rules make the clips physically plausible:

* the supporting foot does not slide: each frame the horizontal ``trans``
  moves the body by minus the displacement of the lowest foot joint (walk,
  turn) or of the midpoint of the ankles (reach, crouch), so walking moves the
  body forward and turning pivots on the stance foot;
* the lowest foot joint is at ``GROUND_CLEARANCE`` above the floor z = 0.

Joint-angle conventions (SMPL body frame, y up, facing +z, +x left): hip
flexion is a negative rotation about x, knee flexion positive, ankle
dorsiflexion negative, trunk forward lean positive; the arms are lowered from
the T-pose about z. Upright means root rotation ``yaw @ BODY_TO_WORLD``.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from ..errors import AvatarPoserError
from ..geometry.fk import forward_kinematics_np
from ..geometry.skeleton import BODY_TO_WORLD, FOOT_JOINTS, NUM_JOINTS, Skeleton, joint_index
from .motion import Motion

KINDS = ("walk", "turn", "reach", "crouch")
GROUND_CLEARANCE = 0.05  # [m] height of the lowest foot joint (SMPL's toe joint sits ~5 cm above the sole)
PUSH_OFF = 0.5  # [rad] ankle plantarflexion at full hip extension
ARM_DOWN = np.deg2rad(70.0)  # [rad] arms lowered from the T-pose, relaxed stance

_J = {name: joint_index(name) for name in (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2", "left_ankle",
    "right_ankle", "spine3", "neck", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow")}


def _axis(axis: str, angle: np.ndarray) -> Rotation:
    vec = np.zeros((len(angle), 3))
    vec[:, "xyz".index(axis)] = angle
    return Rotation.from_rotvec(vec)


class _Pose:
    """Per-joint local rotations over T frames, composed as ``R = R_new @ R``."""

    def __init__(self, num_frames: int):
        self.rot = [Rotation.identity(num_frames) for _ in range(NUM_JOINTS)]

    def turn(self, joint: str, axis: str, angle: np.ndarray) -> None:
        j = _J[joint]
        self.rot[j] = _axis(axis, angle) * self.rot[j]

    def axis_angle(self) -> np.ndarray:
        return np.stack([r.as_rotvec() for r in self.rot], 1)


def _legs(pose: _Pose, hip, knee, ankle) -> None:
    """(left, right) pairs of hip flexion, knee flexion and ankle plantarflexion [rad]."""
    for side, h, k, a in zip(("left", "right"), hip, knee, ankle):
        pose.turn(f"{side}_hip", "x", -h)
        pose.turn(f"{side}_knee", "x", k)
        pose.turn(f"{side}_ankle", "x", a)


def _arms(pose: _Pose, swing_l, swing_r, elbow_l, elbow_r) -> None:
    """Arms lowered by ``ARM_DOWN``, then swung forward [rad]; elbow flexion [rad]."""
    t = len(swing_l)
    pose.turn("left_shoulder", "z", np.full(t, -ARM_DOWN))
    pose.turn("right_shoulder", "z", np.full(t, ARM_DOWN))
    pose.turn("left_shoulder", "x", -swing_l)
    pose.turn("right_shoulder", "x", -swing_r)
    pose.turn("left_elbow", "y", -elbow_l)
    pose.turn("right_elbow", "y", elbow_r)


def _sway(pose: _Pose, t: np.ndarray, rng: np.random.Generator, amplitude: float = 0.02) -> None:
    """Small smooth random motion of the trunk and head [rad], so no clip is perfectly rigid."""
    for joint in ("spine1", "spine2", "spine3", "neck", "head"):
        for axis in "xyz":
            f, phase = rng.uniform(0.1, 0.5), rng.uniform(0, 2 * np.pi)
            pose.turn(joint, axis, amplitude * np.sin(2 * np.pi * f * t + phase))


def _walk_cycle(pose: _Pose, phase: np.ndarray, hip_amp: float, knee_amp: float, arm_amp: float) -> None:
    """Gait: hip ``hip_amp*sin(phase)``, arms counter-swinging.

    A leg swings while its hip flexes (cos(phase) > 0): the knee bends early in
    the swing (peak at about a third) and is nearly straight at heel strike,
    toes up. In stance the foot stays flat, then the ankle plantarflexes as the
    hip extends (push-off), lifting the body so the other foot clears the floor.
    """
    hips, knees, ankles = [], [], []
    for left in (True, False):
        hip = (1.0 if left else -1.0) * hip_amp * np.sin(phase)
        swing = np.mod(phase + (0.5 if left else 1.5) * np.pi, 2 * np.pi) / np.pi  # 0-1 swing, 1-2 stance
        bump = np.where(swing < 1, np.sin(np.pi * np.clip(swing, 0, 1) ** 0.6) ** 2, 0.0)
        knee = 0.1 + knee_amp * bump
        flat = -np.maximum(knee - hip, 0.0)  # cancels a shin tilted back
        ankle = np.where(swing < 1, 0.7 * flat - 0.15, flat + PUSH_OFF * np.maximum(-hip, 0.0) / hip_amp)
        hips.append(hip), knees.append(knee), ankles.append(ankle)
    _legs(pose, hips, knees, ankles)
    _arms(pose, -arm_amp * np.sin(phase), arm_amp * np.sin(phase),
          0.35 + 0.15 * np.sin(phase), 0.35 - 0.15 * np.sin(phase))
    pose.turn("spine2", "y", 0.06 * np.sin(phase))  # counter-rotation of the chest


def _reach(pose: _Pose, t: np.ndarray, rng: np.random.Generator, skeleton: Skeleton) -> None:
    """One arm reaches towards a random target in front of the body, and back, periodically."""
    side = rng.choice(["left", "right"])
    shoulder = skeleton.rest_joints[_J[f"{side}_shoulder"]]
    target = shoulder + np.array([rng.uniform(-0.15, 0.15) + (0.15 if side == "left" else -0.15),
                                  rng.uniform(-0.25, 0.25), rng.uniform(0.5, 0.7)])
    rest_dir = np.array([1.0 if side == "left" else -1.0, 0.0, 0.0])
    aim = Rotation.align_vectors((target - shoulder)[None], rest_dir[None])[0]
    down = Rotation.from_rotvec([0.0, 0.0, -ARM_DOWN if side == "left" else ARM_DOWN])
    period = rng.uniform(2.0, 3.0)
    s = 0.5 - 0.5 * np.cos(2 * np.pi * t / period)  # 0 at rest, 1 at full reach
    n = len(t)
    zeros = np.zeros(n)
    _legs(pose, (np.full(n, 0.05),) * 2, (np.full(n, 0.1),) * 2, (np.full(n, -0.05),) * 2)
    _arms(pose, zeros, zeros, np.full(n, 0.3), np.full(n, 0.3))
    j = _J[f"{side}_shoulder"]
    keyed = Rotation.concatenate([down, aim])
    pose.rot[j] = Slerp([0.0, 1.0], keyed)(s)
    elbow = _J[f"{side}_elbow"]
    pose.rot[elbow] = _axis("y", (-1 if side == "left" else 1) * 0.3 * (1 - s))
    pose.turn("spine1", "x", 0.15 * s)  # lean into the reach


def _crouch(pose: _Pose, t: np.ndarray, rng: np.random.Generator) -> None:
    """Squats: hips, knees and ankles flex together, trunk leans forward, arms come forward for balance."""
    period = rng.uniform(2.5, 3.5)
    depth = rng.uniform(0.7, 1.0) * (0.5 - 0.5 * np.cos(2 * np.pi * t / period))
    hip, knee = 1.2 * depth, 2.0 * depth
    _legs(pose, (hip, hip), (knee, knee), (hip - knee, hip - knee))  # feet flat
    _arms(pose, 0.9 * depth, 0.9 * depth, 0.3 + 0.3 * depth, 0.3 + 0.3 * depth)
    pose.turn("spine1", "x", 0.45 * depth)


def _place_on_floor(poses: np.ndarray, rest_joints: np.ndarray, gait: bool) -> np.ndarray:
    """(T,3) trans that pins the supporting foot horizontally and puts the lowest foot joint at ``GROUND_CLEARANCE``.

    In a gait (``gait``) the supporting foot is the one with the lowest joint,
    and that joint is pinned; otherwise both feet stand and the midpoint of the
    ankles is pinned.
    """
    pos, _ = forward_kinematics_np(Rotation.from_rotvec(poses.reshape(-1, 3)).as_matrix().reshape(*poses.shape, 3),
                                   np.zeros((len(poses), 3)), rest_joints)
    feet = pos[:, list(FOOT_JOINTS)]  # (T,4,3) with trans = 0
    lowest = feet[..., 2].argmin(1)
    trans = np.zeros((len(poses), 3))
    for i in range(1, len(poses)):
        if gait:
            step = feet[i, lowest[i]] - feet[i - 1, lowest[i]]
        else:
            step = feet[i, :2].mean(0) - feet[i - 1, :2].mean(0)  # FOOT_JOINTS[:2] are the ankles
        trans[i, :2] = trans[i - 1, :2] - step[:2]
    trans[:, 2] = GROUND_CLEARANCE - feet[np.arange(len(poses)), lowest, 2]
    return trans


def synthetic_motion(kind: str, seconds: float = 4.0, fps: float = 60.0, seed: int = 0,
                     skeleton: Skeleton | None = None) -> Motion:
    """A synthetic SMPL-22 clip on the floor (z = 0), z-up world.

    Args:
        kind: one of ``KINDS``: "walk" (1.0-1.4 m/s forward), "turn" (stepping
            in place while turning 90-180 deg), "reach" (one arm to a target and
            back), "crouch" (squats).
        seconds: duration [s]; the clip has ``round(seconds * fps)`` frames.
        fps: frames per second.
        seed: varies cadence, amplitudes, phases and targets.
        skeleton: rest joints to use; the neutral skeleton if None.

    Returns:
        a :class:`Motion` whose ``source`` is ``"synthetic:<kind>:seed=<seed>"``.
    """
    if kind not in KINDS:
        raise AvatarPoserError(f"unknown synthetic motion kind {kind!r}; choose one of {', '.join(KINDS)}")
    num_frames = int(round(seconds * fps))
    if num_frames < 2:
        raise AvatarPoserError(f"synthetic motion needs at least 2 frames, got seconds={seconds}, fps={fps}")
    skeleton = skeleton or Skeleton.neutral()
    rng = np.random.default_rng(seed)
    t = np.arange(num_frames) / fps
    pose = _Pose(num_frames)
    yaw = np.zeros(num_frames)
    if kind == "walk":
        cadence = rng.uniform(0.85, 1.0)  # strides per second (two steps each)
        phase = 2 * np.pi * cadence * t + rng.uniform(0, 2 * np.pi)
        _walk_cycle(pose, phase, hip_amp=rng.uniform(0.33, 0.42), knee_amp=rng.uniform(0.9, 1.1), arm_amp=0.3)
    elif kind == "turn":
        cadence = rng.uniform(0.8, 0.95)
        phase = 2 * np.pi * cadence * t + rng.uniform(0, 2 * np.pi)
        _walk_cycle(pose, phase, hip_amp=0.12, knee_amp=0.7, arm_amp=0.1)
        total = rng.uniform(np.pi / 2, np.pi) * rng.choice([-1.0, 1.0])
        yaw = total * (t / t[-1] - np.sin(2 * np.pi * t / t[-1]) / (2 * np.pi))  # smooth start and stop
    elif kind == "reach":
        _reach(pose, t, rng, skeleton)
    else:
        _crouch(pose, t, rng)
    _sway(pose, t, rng)
    poses = pose.axis_angle()
    root = Rotation.from_rotvec(np.outer(yaw, [0.0, 0.0, 1.0])) * Rotation.from_matrix(BODY_TO_WORLD) * pose.rot[0]
    poses[:, 0] = root.as_rotvec()
    trans = _place_on_floor(poses, skeleton.rest_joints, gait=kind in ("walk", "turn"))
    return Motion(poses, trans, skeleton.rest_joints.copy(), fps, f"synthetic:{kind}:seed={seed}")


# Segments of the SMPL-22 tree, by the joint at the end of each bone (its offset from the parent).
LEG_BONES: tuple[int, ...] = (4, 5, 7, 8, 10, 11)  # hip->knee, knee->ankle, ankle->toe, both sides
ARM_BONES: tuple[int, ...] = (16, 17, 18, 19, 20, 21)  # collar->shoulder, shoulder->elbow, elbow->wrist


def reproportion_motion(motion: Motion, scale: float, legs: float = 1.0, arms: float = 1.0) -> Motion:
    """The same local rotations on another body: a performer of other size and proportions.

    Every bone is scaled by ``scale``; the leg bones (``LEG_BONES``) by ``scale * legs``, the
    arm bones (``ARM_BONES``) by ``scale * arms``. The pelvis path is scaled by the leg factor
    about the floor (z = 0), so the feet stay on the floor and strides lengthen with the legs.

    Args:
        motion: the source motion (any skeleton).
        scale, legs, arms: positive factors.

    Returns:
        A :class:`Motion` with new ``rest_joints`` and ``trans``, the same ``poses``.
    """
    if min(scale, legs, arms) <= 0:
        raise AvatarPoserError(f"scale factors must be positive, got scale={scale}, legs={legs}, arms={arms}")
    skeleton = motion.skeleton
    factor = np.full(NUM_JOINTS, float(scale))
    factor[list(LEG_BONES)] *= legs
    factor[list(ARM_BONES)] *= arms
    offsets = skeleton.offsets * factor[:, None]
    rest = np.zeros_like(offsets)
    rest[0] = skeleton.rest_joints[0] * scale
    for j in range(1, NUM_JOINTS):
        rest[j] = rest[skeleton.parents[j]] + offsets[j]
    # Pelvis height above the feet grows with the leg bones (and the hip offsets with the body).
    pelvis = motion.trans + motion.rest_joints[0]
    trans = pelvis * (scale * legs) - rest[0]
    return Motion(motion.poses.copy(), trans, rest, motion.fps, f"{motion.source} (x{scale:g}, legs x{legs:g}, arms x{arms:g})")
