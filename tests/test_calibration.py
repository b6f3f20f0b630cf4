"""Calibration: skeleton scaling, standing/T-/A-pose measurement, floor, rejection, device offsets, JSON, CLI."""
from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from avatarposer import cli
from avatarposer.evaluate.ground_truth import measure_head_ratios
from avatarposer.headset.calibration import (GRIP_HEIGHT_ON_FLOOR, HEAD_JOINT_FRACTION, MAX_HEAD_SPEED, SOLE_BELOW_TOE,
                                             STANDING_HEAD_RATIO, UPRIGHT_HEAD_RATIO, Calibration, CalibrationError,
                                             calibrate, fit_body, refit_calibration, rest_head_height, scale_skeleton,
                                             sole_clearance)
from avatarposer.headset.offsets import calibrate_offsets
from avatarposer.headset.devices import DEFAULT_OFFSETS, DeviceOffsets, JointOffset, joint_to_device_poses
from avatarposer.headset.features import TrackerSignals, load_tracker_log, save_tracker_log
from avatarposer.geometry.fk import forward_kinematics_np
from avatarposer.data.motion import Motion
from avatarposer.geometry.rotations import axis_angle_to_matrix_np, matrix_to_quaternion_np
from avatarposer.geometry.skeleton import (BODY_TO_WORLD, FOOT_JOINTS, HEAD, LEFT_WRIST, NEUTRAL_REST_JOINTS, PARENTS,
                                           RIGHT_WRIST, Skeleton)
from avatarposer.data.synthetic import GROUND_CLEARANCE, synthetic_motion

FPS = 60.0
TRACKERS = (HEAD, LEFT_WRIST, RIGHT_WRIST)
FEET = list(FOOT_JOINTS)


# ---------------------------------------------------------------- helpers ---

def _performer(stature: float, arm_factor: float = 1.0) -> np.ndarray:
    """Neutral skeleton scaled to a stature [m], its arm chains by ``arm_factor`` more."""
    uniform = scale_skeleton(NEUTRAL_REST_JOINTS, HEAD_JOINT_FRACTION * stature)
    if arm_factor == 1.0:
        return uniform
    span = np.linalg.norm(uniform[LEFT_WRIST] - uniform[RIGHT_WRIST])
    return scale_skeleton(NEUTRAL_REST_JOINTS, HEAD_JOINT_FRACTION * stature,
                          arm_span=span * (1 + (arm_factor - 1) * 0.9))


def _pose(seconds: float, arms: str = "down", knee: float = 0.15, neck: float = 0.2, yaw: float = 0.4,
          seed: int = 0) -> np.ndarray:
    """(T,22,3) axis-angle of someone standing still: arms "down", "T" (level) or "A" (40 deg down).

    Knees bent by ``knee`` with the feet flat, neck flexed by ``neck`` [rad]; a slow
    trunk sway of a few mm keeps the capture from being perfectly rigid.
    """
    n = int(round(seconds * FPS))
    t = np.arange(n) / FPS
    rng = np.random.default_rng(seed)
    p = np.zeros((n, 22, 3))
    p[:, [1, 2], 0] = -knee / 2
    p[:, [4, 5], 0] = knee
    p[:, [7, 8], 0] = -knee / 2
    p[:, 3, 0] = 0.05
    p[:, 12, 0], p[:, 15, 0] = neck, neck / 2
    down = {"down": math.radians(75), "T": 0.0, "A": math.radians(40)}[arms]
    p[:, 16, 2], p[:, 17, 2] = -down, down
    p[:, 18, 1], p[:, 19, 1] = (-0.3, 0.3) if arms == "down" else (0.0, 0.0)
    p[:, 9, 0] += 0.004 * np.sin(2 * np.pi * 0.3 * t + rng.uniform(0, 6))
    p[:, 0] = (Rotation.from_rotvec([0.0, 0.0, yaw]) * Rotation.from_matrix(BODY_TO_WORLD)).as_rotvec()
    return p


def _on_floor(poses: np.ndarray, rest: np.ndarray, floor: float, xy=(0.4, -0.3)) -> np.ndarray:
    """(T,3) trans putting the lowest sole on the floor at ``floor`` and the pelvis over ``xy``."""
    pos, _ = forward_kinematics_np(axis_angle_to_matrix_np(poses), np.zeros((len(poses), 3)), rest)
    trans = np.zeros((len(poses), 3))
    trans[:, :2] = xy
    trans[:, 2] = floor + sole_clearance(rest) - pos[:, FEET, 2].min(1)
    return trans


def _walk(rest: np.ndarray, seconds: float, floor: float, seed: int = 1) -> Motion:
    m = synthetic_motion("walk", seconds, FPS, seed, skeleton=Skeleton(rest))
    m.trans[:, 2] += floor + sole_clearance(rest) - GROUND_CLEARANCE
    return m


def _capture(rest: np.ndarray, parts: list, floor: float = 0.0) -> Motion:
    """Concatenate standing parts (axis-angle arrays, placed on the floor) and Motions.

    A standing part stands where the walk before it ended, so the head never teleports (tracker logs
    refuse a head faster than 30 m/s).
    """
    poses, trans, xy = [], [], (0.4, -0.3)
    for part in parts:
        if isinstance(part, Motion):
            poses.append(part.poses), trans.append(part.trans)
            xy = tuple(part.trans[-1, :2])
        else:
            poses.append(part), trans.append(_on_floor(part, rest, floor, xy))
    return Motion(np.concatenate(poses), np.concatenate(trans), rest, FPS, "test capture")


def _signals(motion: Motion, noise: float = 3e-4, seed: int = 0) -> TrackerSignals:
    """Head and wrist trackers of ``motion`` with ``noise`` [m] of position jitter."""
    sig = TrackerSignals.from_motion(motion)
    sig.positions = sig.positions + np.random.default_rng(seed).normal(0, noise, sig.positions.shape)
    return sig


def _fk_at_head(rest: np.ndarray, poses: np.ndarray, head: np.ndarray) -> np.ndarray:
    """(T,22,3) joints of ``poses`` on ``rest`` with the root placed so the head is at ``head`` (T,3)."""
    pos, _ = forward_kinematics_np(axis_angle_to_matrix_np(poses), np.zeros((len(poses), 3)), rest)
    return pos + (head - pos[:, HEAD])[:, None]


def _sole(rest: np.ndarray, joints: np.ndarray) -> np.ndarray:
    return joints[..., FEET, 2].min(-1) - sole_clearance(rest)


# ---------------------------------------------------------------- skeleton ---

# ------------------------------------------------------ synthetic performers ---

PERFORMERS = [  # stature [m], arm chain factor, knee bend, neck flexion [rad], arms in the span pose
    (1.50, 1.00, 0.10, 0.15, "T"),
    (1.65, 1.06, 0.20, 0.25, "T"),
    (1.80, 0.94, 0.15, 0.20, "A"),
    (1.95, 1.04, 0.12, 0.30, "A"),
]


@pytest.mark.parametrize("stature, arm_factor, knee, neck, span_pose", PERFORMERS)
def test_calibrate_synthetic_performer(stature, arm_factor, knee, neck, span_pose):
    rest = _performer(stature, arm_factor)
    floor = 0.0
    stand = _pose(1.5, "down", knee, neck, seed=1)
    span = _pose(1.5, span_pose, knee, neck, seed=2)
    motion = _capture(rest, [_walk(rest, 2.0, floor), stand, span, _walk(rest, 2.0, floor, seed=3)], floor)
    calib = calibrate(_signals(motion), NEUTRAL_REST_JOINTS)

    pos, _ = motion.forward_kinematics()
    stand_frames = slice(120, 210)
    true_head_height = float(np.median(pos[stand_frames, HEAD, 2])) - floor
    assert calib.head_height == pytest.approx(true_head_height, abs=0.02)
    assert calib.floor_z == 0.0 and calib.floor_source == "default"
    assert calib.residuals["head_speed_m_s"] < MAX_HEAD_SPEED
    assert 2.0 <= calib.residuals["window_start_s"] <= 4.5  # the still parts, not the walks
    assert calib.body_scale == pytest.approx(rest_head_height(rest) / rest_head_height(NEUTRAL_REST_JOINTS), rel=0.015)
    assert calib.height == pytest.approx(calib.head_height / HEAD_JOINT_FRACTION)

    true_span = np.linalg.norm(rest[LEFT_WRIST] - rest[RIGHT_WRIST])
    # A T-pose gives the wrists' distance itself; an A-pose needs the shoulders, estimated from the head,
    # which a flexed neck lowers (2 cm at 0.3 rad).
    assert calib.arm_span == pytest.approx(true_span, abs=0.005 if span_pose == "T" else 0.035)
    assert (abs(calib.residuals["arm_elevation_deg"]) < 5) == (span_pose == "T")

    # The calibrated avatar, posed as the performer stands, hung from the tracked head:
    # the feet meet the floor and the wrists the trackers.
    for part, frames in ((stand, stand_frames), (span, slice(210, 300))):
        ours = _fk_at_head(calib.rest_joints, part, pos[frames, HEAD])
        np.testing.assert_array_less(np.abs(_sole(calib.rest_joints, ours) - _sole(rest, pos[frames])), 0.02)
        wrist_error = np.linalg.norm(ours[:, [LEFT_WRIST, RIGHT_WRIST]] - pos[frames][:, [LEFT_WRIST, RIGHT_WRIST]], axis=-1)
        assert wrist_error.max() < 0.035


def test_calibrate_without_a_span_pose_keeps_the_template_arms():
    rest = _performer(1.7)
    motion = _capture(rest, [_pose(2.0, "down")])
    calib = calibrate(_signals(motion), NEUTRAL_REST_JOINTS)
    assert calib.arm_span is None and not any(k.startswith("arm_") for k in calib.residuals)
    np.testing.assert_allclose(calib.rest_joints, scale_skeleton(NEUTRAL_REST_JOINTS, calib.head_height))


def test_bent_arms_are_not_a_span_pose():
    rest = _performer(1.7)
    pose = _pose(2.0, "T")
    pose[:, 18, 1], pose[:, 19, 1] = -1.2, 1.2  # elbows bent 70 deg: the wrists are nowhere near a straight arm
    calib = calibrate(_signals(_capture(rest, [pose])), NEUTRAL_REST_JOINTS)
    assert calib.arm_span is None


# --------------------------------------------------------------------- floor ---

def _lying_controller(motion: Motion, frames: slice, floor: float, offsets=None) -> TrackerSignals:
    """Tracker signals where the left controller lies on the floor (still) during ``frames``."""
    sig = _signals(motion, noise=0.0)
    lying = Rotation.from_euler("xyz", [90, 10, 35], degrees=True).as_matrix()  # on its side
    grip = np.array([0.9, 0.2, floor + GRIP_HEIGHT_ON_FLOOR])
    if offsets is None:
        sig.rotations[frames, 1], sig.positions[frames, 1] = lying, grip
    else:  # the log holds the wrist joint: grip pose through the offsets
        off = offsets.left_wrist
        sig.rotations[frames, 1] = lying @ off.rotation
        sig.positions[frames, 1] = grip + lying @ off.translation
    return sig


@pytest.mark.parametrize("with_offsets", [False, True])
def test_floor_from_a_controller_lying_on_the_floor(with_offsets):
    floor = 0.37  # a LOCAL reference space: the floor is not at z = 0
    rest = _performer(1.75)
    motion = _capture(rest, [_pose(1.5, "down"), _pose(1.5, "down", seed=4)], floor)
    offsets = DEFAULT_OFFSETS["quest"] if with_offsets else None
    sig = _lying_controller(motion, slice(100, 170), floor, offsets)
    calib = calibrate(sig, NEUTRAL_REST_JOINTS, floor_z=0.0, offsets=offsets)
    assert calib.floor_source == "controller"
    assert calib.floor_z == pytest.approx(floor, abs=1e-6)
    assert calib.residuals["floor_vs_given_m"] == pytest.approx(floor, abs=1e-6)
    pos, _ = motion.forward_kinematics()
    assert calib.head_height == pytest.approx(pos[0, HEAD, 2] - floor, abs=0.005)
    assert calib.offsets is offsets


def test_a_resting_hand_is_not_the_floor():
    rest = _performer(1.95)  # tall: the hanging wrists are furthest below the head
    motion = _capture(rest, [_pose(2.0, "down", knee=0.0, neck=0.0)])
    sig = _signals(motion, noise=0.0)  # perfectly still, hands hanging
    calib = calibrate(sig, NEUTRAL_REST_JOINTS, floor_z=0.0)
    assert calib.floor_source == "given" and "floor_controller_speed_m_s" not in calib.residuals


def test_height_sets_the_head_height_and_the_floor():
    floor, stature = -0.12, 1.70
    rest = _performer(stature)
    motion = _capture(rest, [_pose(2.0)], floor)
    calib = calibrate(_signals(motion), NEUTRAL_REST_JOINTS, height=stature)
    assert calib.head_height == pytest.approx(HEAD_JOINT_FRACTION * stature)
    assert calib.floor_source == "height"
    pos, _ = motion.forward_kinematics()
    assert calib.floor_z == pytest.approx(pos[:, HEAD, 2].mean() - HEAD_JOINT_FRACTION * stature, abs=0.003)
    # With a floor as well, the height still rules and the mismatch is reported.
    calib = calibrate(_signals(motion), NEUTRAL_REST_JOINTS, height=stature, floor_z=floor)
    assert calib.floor_z == floor and calib.head_height == pytest.approx(HEAD_JOINT_FRACTION * stature)
    assert calib.residuals["height_mismatch_m"] == pytest.approx(pos[:, HEAD, 2].mean() - floor - calib.head_height,
                                                                 abs=0.003)


# ---------------------------------------------------------------- rejection ---

def test_moving_capture_is_rejected_with_its_residuals():
    rest = _performer(1.7)
    sig = _signals(_walk(rest, 4.0, 0.0))
    with pytest.raises(CalibrationError) as err:
        calibrate(sig, NEUTRAL_REST_JOINTS)
    msg = str(err.value)
    assert "never stands still" in msg and "\n" not in msg
    head_speed = float(msg.split("head speed ")[1].split(" m/s")[0])
    assert head_speed > 0.5  # a walk moves the head at about 1 m/s
    assert "max 0.05" in msg and "wrist speed" in msg and "head tilt" in msg


def test_moving_synthetic_capture_estimated_on_request():
    rest = _performer(1.58)
    sig = _signals(_walk(rest, 4.0, 0.0))
    calib = calibrate(sig, NEUTRAL_REST_JOINTS, require_still=False)
    assert calib.head_source == "moving" and calib.residuals["head_speed_m_s"] > 0.5
    assert calib.body_scale == pytest.approx(rest_head_height(rest) / rest_head_height(NEUTRAL_REST_JOINTS), rel=0.025)
    # A head that is never upright cannot be estimated.
    lying = sig.rotations @ Rotation.from_rotvec([math.pi / 2, 0, 0]).as_matrix()
    with pytest.raises(CalibrationError, match="the head is never upright"):
        calibrate(TrackerSignals(lying, sig.positions, sig.joints, FPS), NEUTRAL_REST_JOINTS, require_still=False)


def test_standing_after_the_searched_seconds_is_rejected():
    rest = _performer(1.7)
    sig = _signals(_capture(rest, [_walk(rest, 3.0, 0.0), _pose(1.5)]))
    with pytest.raises(CalibrationError, match="never stands still in the first 2.5 s"):
        calibrate(sig, NEUTRAL_REST_JOINTS, search_seconds=2.5)
    assert calibrate(sig, NEUTRAL_REST_JOINTS).residuals["window_start_s"] >= 3.0


def test_lying_down_is_rejected_by_the_head_tilt():
    rest = _performer(1.7)
    pose = _pose(2.0)
    pose[:, 0] = [0.0, 0.0, 0.4]  # the body frame's y (up) lies along the floor: on the back, face up
    with pytest.raises(CalibrationError, match=r"head tilt \d+\.\d deg \(max 45\)") as err:
        calibrate(_signals(_capture(rest, [pose])), NEUTRAL_REST_JOINTS)
    assert float(str(err.value).split("head tilt ")[1].split(" deg")[0]) > 60


def test_a_head_too_low_for_standing_is_rejected():
    rest = _performer(1.7)
    sig = _signals(_capture(rest, [_pose(2.0)], floor=0.0))
    with pytest.raises(CalibrationError, match="0.5.. m above the floor at z = 0.950 m.*sitting or crouching"):
        calibrate(sig, NEUTRAL_REST_JOINTS, floor_z=0.95)


def test_calibrate_rejects_bad_arguments():
    rest = _performer(1.7)
    sig = _signals(_capture(rest, [_pose(2.0)]))
    with pytest.raises(CalibrationError, match="head and both wrists"):
        calibrate(TrackerSignals(sig.rotations[:, :2], sig.positions[:, :2], (15, 20), FPS), NEUTRAL_REST_JOINTS)
    with pytest.raises(CalibrationError, match="height must be a positive"):
        calibrate(sig, NEUTRAL_REST_JOINTS, height=-1.7)
    with pytest.raises(CalibrationError, match="needs at least one 3 s window"):
        calibrate(sig, NEUTRAL_REST_JOINTS, window_seconds=3.0)


def test_irregular_timestamps():
    """A 90 Hz capture with jitter gives the same calibration as the clean one."""
    rest = _performer(1.62, 1.05)
    motion = _capture(rest, [_walk(rest, 1.5, 0.0), _pose(1.5), _pose(1.5, "T")]).resample(90.0)
    sig = _signals(motion)
    clean = calibrate(sig, NEUTRAL_REST_JOINTS)
    times = np.arange(len(sig.positions)) / 90.0
    times[1:-1] += np.random.default_rng(0).uniform(-0.002, 0.002, len(times) - 2)
    jittered = calibrate(TrackerSignals(sig.rotations, sig.positions, sig.joints, 90.0, times), NEUTRAL_REST_JOINTS)
    assert jittered.head_height == pytest.approx(clean.head_height, abs=2e-3)
    assert jittered.arm_span == pytest.approx(clean.arm_span, abs=2e-3)


def test_lost_tracker_frames_are_skipped():
    rest = _performer(1.7, 1.03)
    sig = _signals(_capture(rest, [_walk(rest, 1.0, 0.0), _pose(1.5), _pose(1.5, "T")]))
    clean = calibrate(sig, NEUTRAL_REST_JOINTS)
    missing = np.zeros(sig.positions.shape[:2], bool)
    missing[100:110, 1] = True  # the left wrist while standing: its speed there is left out
    missing[130:133, 0] = True  # the head while standing: no window may hold it
    missing[235:240, 0] = True  # the head after the T-pose
    pos, rot = sig.positions.copy(), sig.rotations.copy()
    pos[missing], rot[missing] = np.nan, np.nan
    lost = calibrate(TrackerSignals(rot, pos, sig.joints, FPS, missing=missing), NEUTRAL_REST_JOINTS)
    assert lost.head_height == pytest.approx(clean.head_height, abs=2e-3)
    assert lost.arm_span == pytest.approx(clean.arm_span, abs=1e-3)
    start = lost.residuals["window_start_s"]
    assert start >= 133 / FPS or start + 1.0 < 130 / FPS


# ------------------------------------------------------------- real clips ---

def _bvh(bandai_bvh_dir, name: str):
    from avatarposer.data.retarget import retarget_bvh

    return retarget_bvh(next(bandai_bvh_dir.glob(f"*_{name}.bvh")))


def _reposed(motion: Motion, scale: float, arm_factor: float) -> Motion:
    """The same local rotations on the skeleton scaled by ``scale`` (arms by ``arm_factor`` more), trans scaled."""
    uniform = motion.rest_joints * scale
    span = arm_factor * np.linalg.norm(uniform[LEFT_WRIST] - uniform[RIGHT_WRIST])
    rest = scale_skeleton(motion.rest_joints, STANDING_HEAD_RATIO * rest_head_height(uniform), arm_span=span)
    return Motion(motion.poses, motion.trans * scale, rest, motion.fps, f"{motion.source} x{scale}")


@pytest.mark.slow
@pytest.mark.parametrize("clip", ["wave-both-hands_normal_001", "raise-up-right-hand_exhausted_001"])
@pytest.mark.parametrize("scale, arm_factor", [(0.88, 1.05), (1.12, 0.95)])
def test_calibrate_real_clips_on_scaled_bodies(bandai_bvh_dir, clip, scale, arm_factor):
    """Real standing postures (Bandai Namco mocap) on bodies 12 % smaller and larger.

    The clip's stillest standing frame (arms lowest) is held for 1.5 s before the
    clip, as a user stands for calibration; the template is the clip's own body,
    the training body of the default model.
    """
    source = _bvh(bandai_bvh_dir, clip)
    pos0, _ = source.forward_kinematics()
    hold = int(np.argmin(pos0[:, [LEFT_WRIST, RIGHT_WRIST], 2].mean(1)))
    held = Motion(np.concatenate([np.repeat(source.poses[hold:hold + 1], 90, 0), source.poses]),
                  np.concatenate([np.repeat(source.trans[hold:hold + 1], 90, 0), source.trans]),
                  source.rest_joints, FPS, source.source)
    truth = _reposed(held, scale, arm_factor)
    pos, _ = truth.forward_kinematics()
    floor = float(_sole(truth.rest_joints, pos).min())  # the clips hover ~1 cm above z = 0
    calib = calibrate(_signals(truth), source.rest_joints, floor_z=floor)

    assert calib.residuals["window_start_s"] < 0.6  # the held frame
    assert calib.head_height == pytest.approx(pos[0, HEAD, 2] - floor, abs=0.02)
    assert calib.body_scale == pytest.approx(scale, rel=0.03)
    ours = _fk_at_head(calib.rest_joints, held.poses[:90], pos[:90, HEAD])
    assert np.abs(_sole(calib.rest_joints, ours) - _sole(truth.rest_joints, pos[:90])).max() < 0.03
    wrists = np.linalg.norm(ours[:, [LEFT_WRIST, RIGHT_WRIST]] - pos[:90][:, [LEFT_WRIST, RIGHT_WRIST]], axis=-1)
    assert wrists.max() < 0.045  # no span pose: the arms keep the template's proportions, 5 % off


def test_real_run_is_rejected(bandai_bvh_dir):
    motion = _reposed(_bvh(bandai_bvh_dir, "run_active_001"), 1.1, 1.0)
    with pytest.raises(CalibrationError, match=r"never stands still.*head speed [1-9]\.\d+ m/s"):
        calibrate(TrackerSignals.from_motion(motion), motion.rest_joints)


def test_head_ratios_of_real_clips(bandai_bvh_dir):
    """The measurement behind STANDING_HEAD_RATIO and UPRIGHT_HEAD_RATIO, on the real clips here."""
    clips = ["wave-both-hands_normal_001", "raise-up-right-hand_exhausted_001", "run_active_001", "walk_normal_001"]
    ratios = measure_head_ratios(_bvh(bandai_bvh_dir, c) for c in clips)
    standing, upright = ratios.T
    assert np.isnan(standing[2:]).all()  # a run and a walk never stand
    assert 0.95 < standing[1] < standing[0] < 1.0  # the exhausted style stands lower than the normal
    assert abs(np.mean(standing[:2]) - STANDING_HEAD_RATIO) < 0.015
    assert np.abs(upright - UPRIGHT_HEAD_RATIO).max() < 0.02


@pytest.mark.parametrize("clip", ["walk_normal_001", "run_active_001", "walk-turn-left_feminine_001"])
@pytest.mark.parametrize("scale", [0.88, 1.12])
def test_moving_real_clips_estimated_from_the_upright_head(bandai_bvh_dir, clip, scale):
    truth = _reposed(_bvh(bandai_bvh_dir, clip), scale, 1.0)
    sig = _signals(truth)
    with pytest.raises(CalibrationError, match="never stands still"):
        calibrate(sig, truth.rest_joints / scale)
    pos, _ = truth.forward_kinematics()
    floor = float(_sole(truth.rest_joints, pos).min())
    calib = calibrate(sig, truth.rest_joints / scale, floor_z=floor, require_still=False)
    assert calib.head_source == "moving" and calib.residuals["upright_fraction"] > 0.9
    assert calib.body_scale == pytest.approx(scale, rel=0.02)
    standing = STANDING_HEAD_RATIO * rest_head_height(truth.rest_joints)
    assert calib.head_height == pytest.approx(standing, abs=0.03)


# ------------------------------------------------- the body, from the poses ---

def _chain(rest: np.ndarray, chains) -> float:
    return float(np.mean([np.linalg.norm(rest[a] - rest[b]) + np.linalg.norm(rest[b] - rest[c]) for a, b, c in chains]))


_ARM_CHAINS, _LEG_CHAINS = ((16, 18, 20), (17, 19, 21)), ((1, 4, 7), (2, 5, 8))


def _fit_true_poses(truth: Motion, calib: Calibration):
    """:func:`fit_body` on the ground truth's own rotations (a network that is never wrong), then refitted."""
    sig = TrackerSignals.from_motion(truth)
    fit = fit_body(truth.local_rotmats(), sig.positions[:, 0], sig.positions[:, 1:], calib.rest_joints, truth.fps)
    return fit, refit_calibration(calib, fit)


@pytest.mark.parametrize("scale, legs, arms", [(1.15, 1.08, 0.92), (0.85, 0.92, 1.08)])
def test_fit_body_measures_arms_and_soles_of_a_reproportioned_real_walk(bandai_bvh_dir, scale, legs, arms):
    """A real walk on bodies 15 % taller / shorter with legs and arms 8 % off the template's, no T-pose.

    ``calibrate`` scales the template uniformly: its arms are 12-15 % off. Posed by the walk's own
    rotations, the straight-arm frames give the arms within 2.5 %, and the soles meeting the floor
    keep the head-to-sole span within 0.5 %; legs and trunk keep the template's split.
    """
    from avatarposer.data.synthetic import reproportion_motion

    clip = _bvh(bandai_bvh_dir, "walk_normal_001")
    truth = reproportion_motion(clip, scale, legs, arms)
    calib = calibrate(TrackerSignals.from_motion(truth), clip.rest_joints, require_still=False)
    fit, refit = _fit_true_poses(truth, calib)
    true_arms = _chain(truth.rest_joints, _ARM_CHAINS)
    assert abs(_chain(calib.rest_joints, _ARM_CHAINS) / true_arms - 1) > 0.1
    assert _chain(refit.rest_joints, _ARM_CHAINS) / true_arms == pytest.approx(1.0, abs=0.025)
    assert rest_head_height(refit.rest_joints) == pytest.approx(rest_head_height(truth.rest_joints), rel=0.005)
    assert fit.residuals["fit_straight_arm_frames"] > 500 and fit.residuals["fit_stance_frames"] > 400
    assert refit.body_scale == pytest.approx(calib.body_scale * fit.scale)
    assert (refit.head_height, refit.height, refit.floor_z) == (calib.head_height, calib.height, calib.floor_z)


def test_fit_body_scale_meets_the_floor_for_a_stooped_posture():
    """Standing with knees bent and the neck flexed, the head is lower than ``STANDING_HEAD_RATIO`` says:
    calibrate's skeleton is too small, and the soles hung from the head float. The fit restores it."""
    rest = _performer(1.80)
    stooped = _pose(3.0, knee=0.8, neck=0.35)
    truth = Motion(stooped, _on_floor(stooped, rest, 0.0), rest, FPS, "stooped")
    calib = calibrate(_signals(truth), NEUTRAL_REST_JOINTS)
    assert rest_head_height(calib.rest_joints) < 0.96 * rest_head_height(rest)
    head = truth.forward_kinematics()[0][:, HEAD]
    assert _sole(calib.rest_joints, _fk_at_head(calib.rest_joints, stooped, head)).min() > 0.06  # floating
    fit, refit = _fit_true_poses(truth, calib)
    assert fit.scale > 1.04
    assert rest_head_height(refit.rest_joints) == pytest.approx(rest_head_height(rest), rel=0.002)
    assert np.abs(_sole(refit.rest_joints, _fk_at_head(refit.rest_joints, stooped, head))).max() < 0.002


def test_fit_body_bent_arms_only_lengthen_and_a_measured_span_is_kept():
    """Arms never straight give no length: the reach rule may only lengthen them. A calibration with a
    measured arm span keeps its arms; a fit without ``rescale`` keeps the size."""
    rest = _performer(1.70)
    bent = _pose(2.0, arms="down")
    bent[:, 18, 1], bent[:, 19, 1] = -1.6, 1.6  # elbows at ~90 deg
    truth = Motion(bent, _on_floor(bent, rest, 0.0), rest, FPS, "bent arms")
    calib = calibrate(_signals(truth), NEUTRAL_REST_JOINTS)
    sig = TrackerSignals.from_motion(truth)
    fit = fit_body(truth.local_rotmats(), sig.positions[:, 0], sig.positions[:, 1:], calib.rest_joints, FPS,
                   rescale=False)
    assert fit.scale == 1.0 and "fit_scale" not in fit.residuals
    assert fit.residuals["fit_straight_arm_frames"] == 0 and fit.arms == fit.residuals["arm_factor_from_reach"] >= 1.0
    spanned = dataclasses.replace(calib, arm_span=float(np.linalg.norm(calib.rest_joints[20] - calib.rest_joints[21])))
    kept = refit_calibration(spanned, dataclasses.replace(fit, arms=1.3))
    np.testing.assert_array_equal(kept.rest_joints, spanned.rest_joints)


def test_a_refitted_calibration_is_a_valid_file(tmp_path, bandai_bvh_dir):
    from avatarposer.data.synthetic import reproportion_motion

    truth = reproportion_motion(_bvh(bandai_bvh_dir, "walk_normal_001"), 1.15, 1.08, 0.92)
    calib = calibrate(TrackerSignals.from_motion(truth), truth.rest_joints / 1.15, require_still=False)
    _, refit = _fit_true_poses(truth, calib)
    loaded = Calibration.load(refit.save(tmp_path / "refit.json"))
    np.testing.assert_allclose(loaded.rest_joints, refit.rest_joints)
    assert loaded.residuals["fit_arms"] == refit.residuals["fit_arms"] and loaded.body_scale == refit.body_scale


# ----------------------------------------------------------- device offsets ---

def _tpose_joint_poses(rest: np.ndarray, seconds: float, yaw: float, moving: bool = False, arms: str = "T"):
    """(T,3,3) world positions and (T,3,4) wxyz rotations of head, left and right wrist in a T-pose."""
    pose = _pose(seconds, arms, knee=0.0, neck=0.0, yaw=yaw)
    pose[:, 1:] = 0.0 if arms == "T" else pose[:, 1:]  # SMPL's T-pose: every local rotation zero
    trans = _on_floor(pose, rest, 0.0)
    if moving:
        trans[:, 0] += 0.3 * np.sin(np.arange(len(pose)) / FPS * 3)
    pos, rot = forward_kinematics_np(axis_angle_to_matrix_np(pose), trans, rest)
    return pos[:, list(TRACKERS)], matrix_to_quaternion_np(rot[:, list(TRACKERS)])


def _perturbed(offsets: DeviceOffsets, seed: int) -> DeviceOffsets:
    rng = np.random.default_rng(seed)

    def turn(off: JointOffset, vec) -> JointOffset:
        return JointOffset(off.rotation @ Rotation.from_rotvec(vec).as_matrix(), off.translation)

    # The headset sits pitched on the face. Its yaw (and, with a pitch, its roll) cannot be told apart
    # from where the body faces: calibration takes the view's heading as the body's.
    head_tilt = np.array([rng.uniform(-0.25, 0.25), 0.0, 0.0])
    return DeviceOffsets(turn(offsets.head, head_tilt), turn(offsets.left_wrist, rng.uniform(-0.3, 0.3, 3)),
                         turn(offsets.right_wrist, rng.uniform(-0.3, 0.3, 3)), "quest")


@pytest.mark.parametrize("convention", ["openxr", "unity", "openvr"])
def test_calibrate_offsets_recovers_the_rotations(convention):
    true = _perturbed(DEFAULT_OFFSETS["quest"], seed=len(convention))
    pos, quat = _tpose_joint_poses(_performer(1.72), 1.5, yaw=2.0)
    dev_pos, dev_quat = joint_to_device_poses(convention, pos, quat, true)
    offsets, res = calibrate_offsets(convention, dev_pos, dev_quat, fps=FPS, family="quest")
    for name in ("head", "left_wrist", "right_wrist"):
        np.testing.assert_allclose(getattr(offsets, name).rotation, getattr(true, name).rotation, atol=1e-6)
        np.testing.assert_array_equal(getattr(offsets, name).translation, getattr(DEFAULT_OFFSETS["quest"], name).translation)
    assert offsets.family == "quest"
    assert res["left_wrist_vs_default_deg"] > 1.0 and res["rotation_spread_deg"] < 1e-4
    assert abs(res["grip_level_deg"]) < 1.0 and res["grip_span_m"] > 1.0
    # The default offsets give a mirror-symmetric pair; these perturbed ones do not.
    _, res_default = calibrate_offsets(convention, *joint_to_device_poses(convention, pos, quat, DEFAULT_OFFSETS["quest"]),
                                       fps=FPS, family="quest")
    assert res_default["mirror_asymmetry_deg"] < 1e-6 and res["mirror_asymmetry_deg"] > 1.0
    assert res_default["head_vs_default_deg"] < 1e-6


def test_calibrate_offsets_rejects_what_is_not_a_still_tpose():
    rest = _performer(1.72)
    dev = joint_to_device_poses("openxr", *_tpose_joint_poses(rest, 1.5, yaw=0.5, arms="down"), DEFAULT_OFFSETS["quest"])
    with pytest.raises(CalibrationError, match="no T-pose facing the view.*grip_span_m 0.[0-8]"):
        calibrate_offsets("openxr", *dev, fps=FPS)
    dev = joint_to_device_poses("openxr", *_tpose_joint_poses(rest, 3.0, yaw=0.5, moving=True), DEFAULT_OFFSETS["quest"])
    with pytest.raises(CalibrationError, match="never holds still.*still_speed_m_s 0.[1-9]"):
        calibrate_offsets("openxr", *dev, fps=FPS)
    with pytest.raises(CalibrationError, match="convention 'world' gives joint poses"):
        calibrate_offsets("world", *dev, fps=FPS)
    with pytest.raises(CalibrationError, match="unknown device family 'nokia'"):
        calibrate_offsets("openxr", *dev, fps=FPS, family="nokia")


# ---------------------------------------------------------------------- JSON ---

def _calibration(offsets=None) -> Calibration:
    rest = _performer(1.66, 1.03)
    return calibrate(_signals(_capture(rest, [_pose(1.5), _pose(1.5, "T")])), NEUTRAL_REST_JOINTS, offsets=offsets,
                     source="me.csv")


@pytest.mark.parametrize("offsets", [None, DEFAULT_OFFSETS["index"]])
def test_json_round_trip(tmp_path, offsets):
    calib = _calibration(offsets)
    path = calib.save(tmp_path / "me.json")
    back = Calibration.load(path)
    for name in ("floor_z", "head_height", "height", "arm_span", "body_scale", "residuals", "source", "floor_source"):
        assert getattr(back, name) == getattr(calib, name)
    np.testing.assert_array_equal(back.rest_joints, calib.rest_joints)
    assert back.offsets == offsets
    assert back.skeleton.rest_joints.shape == (22, 3)
    assert not list(tmp_path.glob(".me*"))  # no temporary file left behind


def _bad(d: dict, key: str, value) -> dict:
    d = json.loads(json.dumps(d))
    if value is _DELETE:
        del d[key]
    else:
        d[key] = value
    return d


_DELETE = object()
_BAD_FIELDS = [
    ("floor_z", float("nan"), "floor_z is nan"),
    ("head_height", float("inf"), "head_height is inf"),
    ("head_height", -1.5, "head_height must be > 0"),
    ("body_scale", 0, "body_scale must be > 0"),
    ("height", "1.8", "height must be a number"),
    ("arm_span", True, "arm_span must be a number"),
    ("arm_span", -0.2, "arm_span must be > 0"),
    ("rest_joints", [[0.0, 0.0, 0.0]] * 21, r"rest_joints must be 22 rows of 3 numbers \[m\], got shape \(21, 3\)"),
    ("rest_joints", [[0.0, 0.0, None]] * 22, "rest_joints must be 22 rows of 3 numbers"),
    ("rest_joints", [[0.0, 0.0]] * 21 + [[0.0, 0.0, 0.0]], "rest_joints must be 22 rows of 3 numbers"),
    ("rest_joints", [[0.0, float("nan"), 0.0]] * 22, r"rest_joints contain NaN or inf \(row 0\)"),
    ("residuals", {"head_speed_m_s": float("nan")}, "residual 'head_speed_m_s' must be a finite number"),
    ("residuals", [1.0], "residuals must be an object"),
    ("source", 3, "source must be a string"),
    ("floor_source", "guess", "floor_source must be one of controller, given, height, default"),
    ("head_source", None, "head_source must be one of standing, moving, height"),
    ("format", "something-else", "not a calibration file"),
    ("version", 2, "calibration version 2 is not supported"),
    ("body_scale", _DELETE, r"missing keys \['body_scale'\]"),
    ("extra", 1, r"unknown keys \['extra'\]"),
    ("offsets", {"family": "quest"}, r"bad.json: offsets: .*missing \['head', 'left_wrist', 'right_wrist'\]"),
    ("floor_z", 1e30, r"floor_z is 1e\+30, outside \[-1000, 1000\] m"),
    ("height", 10**400, "height is inf, not a finite number"),
    ("head_height", 170.0, r"head_height is 170, outside \[0, 10\] m"),
    ("body_scale", 1e-300, r"body_scale is 1e-300, outside \[0.1, 10\]"),
    ("rest_joints", (NEUTRAL_REST_JOINTS * 100).tolist(), r"rest_joints beyond 10 m \(row 0\)"),
    ("residuals", {"head_speed_m_s": 10**400}, "residual 'head_speed_m_s' must be a finite number"),
]


@pytest.mark.parametrize("key, value, message", _BAD_FIELDS)
def test_bad_calibration_files_name_the_file_and_the_problem(tmp_path, key, value, message):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(_bad(_calibration(DEFAULT_OFFSETS["generic"]).to_dict(), key, value)))
    with pytest.raises(CalibrationError, match=message) as err:
        Calibration.load(path)
    assert str(path) in str(err.value)


def _long_forearm(rest: np.ndarray, length: float) -> np.ndarray:
    out = np.array(rest)
    direction = (out[LEFT_WRIST] - out[18]) / np.linalg.norm(out[LEFT_WRIST] - out[18])
    out[LEFT_WRIST] = out[18] + length * direction
    return out


# Fields that are numbers in range but no body, or that disagree with each other (the fuzzer's "silent garbage").
_ABSURD_FIELDS = [
    (lambda d: {"rest_joints": (np.array(d["rest_joints"]) * [1, -1, 1]).tolist()},
     r"rest_joints: rest skeleton is not upright: in the SMPL body frame \(y up\) the head joint"),
    (lambda d: {"rest_joints": np.zeros((22, 3)).tolist()}, r"rest_joints: rest skeleton is degenerate"),
    (lambda d: {"rest_joints": (np.array(d["rest_joints"]) * 6).tolist(), "head_height": 6 * d["head_height"]},
     r"rest_joints: rest skeleton is 8\.9 m tall, outside 0\.5-2\.6 m"),
    (lambda d: {"rest_joints": _long_forearm(d["rest_joints"], 1.02).tolist()},
     r"rest_joints: rest bone left_elbow -> left_wrist is 1\.02 m long, outside 0\.001-1 m"),
    (lambda d: {"head_height": 2.0}, r"head_height 2\.000 m disagrees with the rest joints' head height, 1\.496 m"),
    (lambda d: {"height": 2.4}, r"height 2\.400 m \(head joint at 0\.88 of it: 2\.112 m\) disagrees with the rest"),
    (lambda d: {"height": 3.0}, r"height is 3 m, outside 0\.5-2\.6 m"),
    (lambda d: {"arm_span": 2.0}, r"arm_span 2\.000 m disagrees with the rest joints' wrist-to-wrist span, 1\.367 m"),
    (lambda d: {"body_scale": 0.3}, r"body_scale 0\.3 disagrees with rest_joints: the template body it implies "
                                    r"\(rest joints / body_scale\) is 5\.22 m tall, outside 0\.5-2\.6 m"),
    (lambda d: {"body_scale": 9.0}, r"body_scale 9 disagrees with rest_joints: .* is 0\.174 m tall"),
]


@pytest.mark.parametrize("change, message", _ABSURD_FIELDS)
def test_calibration_files_that_are_no_body_or_disagree_are_refused(tmp_path, change, message):
    d = _calibration().to_dict()
    path = tmp_path / "odd.json"
    path.write_text(json.dumps(d | change(d)))
    with pytest.raises(CalibrationError, match=rf"^{path}: {message}"):
        Calibration.load(path)


def test_calibration_fields_agree_in_a_measured_calibration(tmp_path):
    calib = _calibration(DEFAULT_OFFSETS["generic"])
    assert abs(calib.head_height / rest_head_height(calib.rest_joints) - STANDING_HEAD_RATIO) < 1e-9
    back = Calibration.load(calib.save(tmp_path / "me.json"))  # what calibrate writes, load accepts
    assert back.height == pytest.approx(calib.height)


def test_calibration_error_messages_are_capped(tmp_path):
    d = _calibration().to_dict()
    for change in ({"floor_source": "x" * 10**6}, {"head_height": "1" * 10**6}, {"residuals": {"k" * 10**6: None}}):
        path = tmp_path / "long.json"
        path.write_text(json.dumps(d | change))
        with pytest.raises(CalibrationError) as err:
            Calibration.load(path)
        assert str(err.value).startswith(f"{path}: ") and len(str(err.value)) < 300, change.keys()


def test_demo_refuses_an_upside_down_calibration_before_predicting(tmp_path, capsys):
    d = _calibration().to_dict()
    d["rest_joints"] = (np.array(d["rest_joints"]) * [1, -1, 1]).tolist()  # its height still says 1.67 m
    path = tmp_path / "upside_down.json"
    path.write_text(json.dumps(d))
    out = tmp_path / "demo"
    assert cli.main(["demo", "--synthetic", "walk", "--seconds", "2", "--no-video", "--no-reference",
                     "--calibration", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"{path}: rest_joints: rest skeleton is not upright" in err and "Traceback" not in err
    assert not (out / "prediction.npz").exists() and not (out / "prediction.bvh").exists()


def test_bad_offsets_rotation_is_reported(tmp_path):
    d = _calibration(DEFAULT_OFFSETS["generic"]).to_dict()
    d["offsets"]["head"]["rotation"] = [[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match=f"^{path}: offsets: head: rotation must be orthonormal"):
        Calibration.load(path)


@pytest.mark.parametrize("content, message", [
    (b"{\"floor_z\": ", "not valid JSON"),
    (b"\xff\xfe{}", "not UTF-8"),
    (b"[1, 2]", "must be a JSON object, got list"),
    (b"", "not valid JSON"),
    (b"[" * 100_000, "JSON nested too deeply"),
    (b"1" * 5000, "not a calibration .*digits"),
])
def test_unreadable_calibration_files(tmp_path, content, message):
    path = tmp_path / "bad.json"
    path.write_bytes(content)
    with pytest.raises(CalibrationError, match=message) as err:
        Calibration.load(path)
    assert str(path) in str(err.value)
    with pytest.raises(CalibrationError, match="no such calibration file"):
        Calibration.load(tmp_path / "missing.json")


def test_save_refuses_non_finite_values(tmp_path):
    calib = _calibration()
    calib.floor_z = float("nan")  # set after validation
    with pytest.raises(ValueError):
        calib.save(tmp_path / "me.json")
    assert not (tmp_path / "me.json").exists()


# ----------------------------------------------------------------------- CLI ---

def test_cli_end_to_end(tmp_path, capsys):
    rest = _performer(1.85, 1.04)
    motion = _capture(rest, [_walk(rest, 1.0, 0.0), _pose(1.5), _pose(1.5, "T")])
    log = tmp_path / "log.csv"
    save_tracker_log(_signals(motion), log)
    template = Motion(motion.poses[:2], motion.trans[:2], NEUTRAL_REST_JOINTS, FPS, "template").save(tmp_path / "t.npz")
    out = tmp_path / "me.json"
    assert cli.main(["calibrate", str(log), "--out", str(out), "--template", str(template)]) == 0
    text = capsys.readouterr().out
    assert "head height" in text and "arm span" in text and "T-pose" in text and "residuals:" in text
    assert "head_speed_m_s" in text and "(max 0.05)" in text and f"wrote {out}" in text
    calib = Calibration.load(out)
    expected = calibrate(load_tracker_log(log), NEUTRAL_REST_JOINTS, source=str(log))
    assert calib.head_height == pytest.approx(expected.head_height, abs=1e-12)
    np.testing.assert_allclose(calib.rest_joints, expected.rest_joints, atol=1e-12)
    assert calib.source == str(log)
    pos, _ = motion.forward_kinematics()
    assert calib.arm_span == pytest.approx(np.linalg.norm(rest[LEFT_WRIST] - rest[RIGHT_WRIST]), abs=0.005)

    # the default template, a given height and floor
    out2 = tmp_path / "me2.json"
    assert cli.main(["calibrate", str(log), "--out", str(out2), "--height", "1.85", "--floor", "0"]) == 0
    text = capsys.readouterr().out
    calib2 = Calibration.load(out2)
    assert calib2.head_height == pytest.approx(HEAD_JOINT_FRACTION * 1.85) and calib2.floor_source == "given"
    assert "height_mismatch_m" in text and "body scale" in text


def test_cli_moving_capture_exits_2_with_one_line(tmp_path, capsys):
    rest = _performer(1.7)
    log = tmp_path / "walk.csv"
    save_tracker_log(_signals(_walk(rest, 3.0, 0.0)), log)
    out = tmp_path / "me.json"
    assert cli.main(["calibrate", str(log), "--out", str(out), "--template", "default"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("avatarposer calibrate: error: ") and "\n" not in err
    assert "never stands still" in err and "head speed" in err and str(log) in err
    assert not out.exists()
    assert cli.main(["calibrate", str(log), "--out", str(out), "--allow-moving"]) == 0
    assert "estimated from the upright head" in capsys.readouterr().out
    assert Calibration.load(out).head_source == "moving"
