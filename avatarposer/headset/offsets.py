"""Device-to-joint offsets from a T-pose capture of the headset's and controllers' own poses.

:func:`calibrate_offsets` finds the stillest T-pose window (``headset.calibration``'s windows) and reads
each device's rotation to its joint there; translations stay the device family's defaults
(``headset.devices.DEFAULT_OFFSETS``); a ``Calibration`` carries them (its ``offsets``) to the live server.
"""
from __future__ import annotations

import math
import numpy as np
from scipy.spatial.transform import Rotation

from ..geometry.rotations import geodesic_angle_np, quaternion_to_matrix_np
from .calibration import (ARM_MAX_FORWARD_DEG, ARM_MAX_WRIST_SPEED, CalibrationError, _body_frames, _residual_text,
                          _Window, _windows, stride_speed)
from .devices import DEFAULT_OFFSETS, DeviceOffsets, JointOffset, device_to_joint_poses

# A T-pose of device poses.
OFFSETS_MAX_LEVEL_DEG = 15.0  # the line between the grips within this of horizontal
OFFSETS_MIN_GRIP_SPAN = 0.9  # [m] grips at least this far apart (arms out)


def calibrate_offsets(convention: str, positions: np.ndarray, quaternions_xyzw: np.ndarray, *,
                      times: np.ndarray | None = None, fps: float | None = None, family: str = "generic",
                      window_seconds: float = 1.0, max_speed: float = ARM_MAX_WRIST_SPEED,
                      source: str = "device poses") -> tuple[DeviceOffsets, dict[str, float]]:
    """Device-to-joint offset rotations from a T-pose capture of device poses.

    The user stands in a T-pose, looking ahead, holding the controllers with the
    palms down. SMPL's T-pose then fixes every joint's world rotation: all equal
    the root's, upright and facing the head's heading. For each device,
    ``rotation = R_device^T R_joint`` (``R_joint = R_device @ rotation``), averaged
    over the stillest T-pose window. Translations stay the family's defaults: a
    T-pose does not separate them from the skeleton's proportions.

    Args:
        convention: a device convention of ``avatarposer.headset.devices.CONVENTIONS`` (not "world").
        positions: (T,3,3) device positions (head view, left grip, right grip) in that convention.
        quaternions_xyzw: (T,3,4) device rotations, xyzw, in that convention.
        times: (T,) [s] timestamps, or None for frames at ``fps``.
        fps: frame rate when ``times`` is None.
        family: device family whose default offsets give the translations (``DEFAULT_OFFSETS``).
        window_seconds: [s] length of the still T-pose window.
        max_speed: [m/s] mean speed limit of every device in that window.
        source: names the capture in messages.

    Returns:
        (offsets, residuals): residuals ``still_speed_m_s``, ``head_pitch_deg`` (view
        above the horizon), ``grip_level_deg``, ``grip_span_m``, ``*_vs_default_deg``
        per device, ``mirror_asymmetry_deg`` (left vs mirrored right grip offset),
        ``rotation_spread_deg`` (largest wobble in the window) and ``window_start_s``.
    """
    if convention == "world":
        raise CalibrationError(f"{source}: convention 'world' gives joint poses, not device poses; "
                               f"device offsets need the headset's and controllers' own poses")
    if family not in DEFAULT_OFFSETS:
        raise CalibrationError(f"{source}: unknown device family {family!r}; known: {', '.join(DEFAULT_OFFSETS)}")
    positions, quaternions_xyzw = np.asarray(positions, np.float64), np.asarray(quaternions_xyzw, np.float64)
    if positions.ndim != 3 or positions.shape[1:] != (3, 3) or quaternions_xyzw.shape != (*positions.shape[:2], 4):
        raise CalibrationError(f"{source}: positions must be (T,3,3) and quaternions (T,3,4) for head, left and "
                               f"right devices, got {positions.shape} and {quaternions_xyzw.shape}")
    if times is None:
        if fps is None or not fps > 0:
            raise CalibrationError(f"{source}: give times or fps > 0")
        times = np.arange(len(positions)) / float(fps)
    times = np.asarray(times, np.float64)
    default = DEFAULT_OFFSETS[family]
    identity = JointOffset(np.eye(3), np.zeros(3))
    world_pos, world_quat = device_to_joint_poses(
        convention, positions, quaternions_xyzw, DeviceOffsets(identity, identity, identity, family))
    norm = np.linalg.norm(world_quat, axis=-1, keepdims=True)
    bad = ~(np.isfinite(world_pos).all(-1) & np.isfinite(world_quat).all(-1) & (norm[..., 0] > 1e-6)).all(-1)
    world_quat = np.where(bad[:, None, None], [1.0, 0.0, 0.0, 0.0], world_quat / np.where(norm > 1e-6, norm, 1.0))
    world_rot = quaternion_to_matrix_np(world_quat)  # (T,3,3,3) device frame -> world
    world_pos = np.where(bad[:, None, None], np.nan, world_pos)
    speed, _ = stride_speed(world_pos, times)
    device_speed = speed.max(1)  # NaN where a device is missing
    # The view looks along device -z with +y up, +x right: as a body frame (+z forward, +x left) that is
    # the view turned 180 deg about its y axis; its heading gives the T-pose's root.
    view_as_body = world_rot[:, 0] @ np.diag([-1.0, 1.0, -1.0])
    root = _body_frames(view_as_body, np.nan_to_num(world_pos[:, 0]))  # (T,3,3)
    across = world_pos[:, 1] - world_pos[:, 2]  # right grip -> left grip: the body's left in a T-pose
    span = np.linalg.norm(across, axis=-1)
    level = np.degrees(np.arcsin(np.clip(across[:, 2] / np.maximum(span, 1e-9), -1, 1)))
    lateral = np.degrees(np.arccos(np.clip(np.einsum("ti,ti->t", across, root[:, :, 0]) / np.maximum(span, 1e-9),
                                           -1, 1)))
    windows = _windows(times, window_seconds, device_speed, device_speed, np.zeros(len(times)))
    if not windows:
        raise CalibrationError(f"{source}: no {window_seconds:g} s window with every device tracked")

    def geometry(w: _Window) -> dict[str, float]:
        sl = slice(w.start, w.stop)
        return {"still_speed_m_s": w.head_speed, "window_start_s": w.time, "grip_level_deg": float(np.median(level[sl])),
                "grip_span_m": float(np.median(span[sl])), "grip_lateral_deg": float(np.median(lateral[sl]))}

    def is_tpose(g: dict[str, float]) -> bool:
        return (abs(g["grip_level_deg"]) <= OFFSETS_MAX_LEVEL_DEG and g["grip_span_m"] >= OFFSETS_MIN_GRIP_SPAN
                and g["grip_lateral_deg"] <= ARM_MAX_FORWARD_DEG)

    tposes = [w for w in windows if is_tpose(geometry(w))]
    best = min(tposes or windows, key=lambda w: w.head_speed)
    residuals = geometry(best)
    limits = (f"limits: speed {max_speed:g} m/s, grips level within {OFFSETS_MAX_LEVEL_DEG:g} deg, at least "
              f"{OFFSETS_MIN_GRIP_SPAN:g} m apart, within {ARM_MAX_FORWARD_DEG:g} deg of the view's left-right axis")
    if not tposes:
        raise CalibrationError(f"{source}: no T-pose facing the view: the stillest {window_seconds:g} s window has "
                               f"{_residual_text(residuals)} ({limits}); hold a T-pose, palms down, looking ahead")
    if best.head_speed > max_speed:
        raise CalibrationError(f"{source}: the T-pose never holds still: the stillest {window_seconds:g} s window has "
                               f"{_residual_text(residuals)} ({limits}); hold it for {window_seconds:g} s")
    sl = slice(best.start, best.stop)
    mean_rot = [Rotation.from_matrix(world_rot[sl, k]).mean().as_matrix() for k in range(3)]
    body = Rotation.from_matrix(root[sl]).mean().as_matrix()
    residuals["rotation_spread_deg"] = max(float(np.degrees(geodesic_angle_np(world_rot[sl, k], mean_rot[k])).max())
                                           for k in range(3))
    residuals["head_pitch_deg"] = math.degrees(math.asin(np.clip(-mean_rot[0][2, 2], -1, 1)))
    rotations = [r.T @ body for r in mean_rot]  # R_joint = R_device @ rotation; every T-pose joint is at the root's
    names = ("head", "left_wrist", "right_wrist")
    for name, r in zip(names, rotations):
        residuals[f"{name}_vs_default_deg"] = float(np.degrees(geodesic_angle_np(
            r, np.asarray(getattr(default, name).rotation, np.float64))))
    mirror = np.diag([-1.0, 1.0, 1.0])  # device +x right and joint +x left both flip across the body's midplane
    residuals["mirror_asymmetry_deg"] = float(np.degrees(geodesic_angle_np(rotations[1], mirror @ rotations[2] @ mirror)))
    offsets = DeviceOffsets(*(JointOffset(r, np.asarray(getattr(default, name).translation, np.float64).copy())
                              for name, r in zip(names, rotations)), family)
    return offsets, residuals
