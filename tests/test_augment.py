"""Training augmentation: each transform does what it claims on real FK (avatarposer/data/augment.py)."""
import math

import numpy as np
import torch

from avatarposer.data.augment import (NONE, Augmentation, corrupt_trackers, curve_path, interpolate_windows, mirror,
                                      rotate_heading, scale_bodies, time_warp)
from avatarposer.geometry.fk import forward_kinematics
from avatarposer.geometry.rotations import axis_angle_to_matrix, matrix_to_quaternion
from avatarposer.geometry.skeleton import MIRRORED_JOINTS
from avatarposer.data.synthetic import synthetic_motion


def _batch(frames=30):
    motion = synthetic_motion("walk", seconds=frames / 60 + 0.1)
    local = axis_angle_to_matrix(torch.as_tensor(motion.poses[:frames]))[None].float()
    trans = torch.as_tensor(motion.trans[:frames])[None].float()
    rest = torch.as_tensor(motion.rest_joints)[None].float()
    return local, trans, rest


def test_mirror_reflects_positions_and_swaps_sides_and_is_an_involution():
    local, trans, rest = _batch()
    pos, _ = forward_kinematics(local, trans, rest[:, None])
    flags = torch.tensor([True])
    m_local, m_trans, m_rest = mirror(local, trans, rest, flags)
    m_pos, _ = forward_kinematics(m_local, m_trans, m_rest[:, None])
    expected = pos[:, :, list(MIRRORED_JOINTS)] * torch.tensor([-1.0, 1.0, 1.0])
    assert torch.allclose(m_pos, expected, atol=1e-5)
    back = mirror(m_local, m_trans, m_rest, flags)
    assert all(torch.allclose(a, b, atol=1e-6) for a, b in zip(back, (local, trans, rest)))
    same = mirror(local, trans, rest, torch.tensor([False]))
    assert all(torch.equal(a, b) for a, b in zip(same, (local, trans, rest)))


def test_heading_rotates_the_whole_body_about_world_z():
    local, trans, rest = _batch()
    pos, _ = forward_kinematics(local, trans, rest[:, None])
    r_local, r_trans = rotate_heading(local, trans, rest, torch.tensor([math.pi / 2]))
    r_pos, _ = forward_kinematics(r_local, r_trans, rest[:, None])
    expected = torch.stack([-pos[..., 1], pos[..., 0], pos[..., 2]], -1)
    assert torch.allclose(r_pos, expected, atol=1e-5)


def test_scaled_bodies_keep_their_feet_on_the_floor_and_report_the_head_ratio():
    local, trans, rest = _batch()
    rest = rest.expand(64, -1, -1)
    pos, _ = forward_kinematics(local.expand(64, -1, -1, -1, -1), trans.expand(64, -1, -1), rest[:, None])
    new_rest, new_trans, head_ratio = scale_bodies(rest, trans.expand(64, -1, -1), Augmentation(),
                                                   torch.Generator().manual_seed(0))
    new_pos, _ = forward_kinematics(local.expand(64, -1, -1, -1, -1), new_trans, new_rest[:, None])
    assert 0.85 * 0.92 <= head_ratio.min() and head_ratio.max() <= 1.15 * 1.08 and head_ratio.std() > 0.03
    # The lowest foot joint's height over the window scales with the body, instead of sinking or floating.
    low_old = pos[..., [7, 8, 10, 11], 2].amin((1, 2))
    low_new = new_pos[..., [7, 8, 10, 11], 2].amin((1, 2))
    assert (low_new - low_old).abs().max() < 0.02
    bones = (new_rest[:, 4] - new_rest[:, 1]).norm(dim=-1) / (rest[:, 4] - rest[:, 1]).norm(dim=-1)
    left_right = (new_rest[:, 5] - new_rest[:, 2]).norm(dim=-1) / (rest[:, 5] - rest[:, 2]).norm(dim=-1)
    assert torch.allclose(bones, left_right, atol=1e-5)  # segments scale alike on both sides


def test_time_warp_and_interpolation_reproduce_frames_at_unit_speed_and_interpolate_between():
    local, trans, _ = _batch()
    quats = matrix_to_quaternion(local[0])
    offsets = time_warp(2, 10, NONE, torch.Generator().manual_seed(0))
    assert torch.equal(offsets, torch.arange(10.0).expand(2, -1))
    got, got_trans = interpolate_windows(quats, trans[0], torch.tensor([3, 5]), offsets)
    assert torch.allclose(got[1], local[0, 5:15], atol=1e-5) and torch.allclose(got_trans[0], trans[0, 3:13])
    fast = time_warp(256, 10, Augmentation(), torch.Generator().manual_seed(1))
    speed = fast[:, -1] / 9
    assert (fast.diff(dim=1) > 0).all() and speed.min() > 0.8 * 0.85 and speed.max() < 1.25 * 1.15
    assert fast[:, -1].max() <= Augmentation().max_span(10) - 2


def test_tracker_corruption_is_small_and_dropout_holds_a_tracker():
    local, trans, rest = _batch(60)
    pos, rot = forward_kinematics(local, trans, rest[:, None])
    rot, pos = rot[:, :, [15, 20, 21]].expand(128, -1, -1, -1, -1), pos[:, :, [15, 20, 21]].expand(128, -1, -1, -1)
    c_rot, c_pos = corrupt_trackers(rot, pos, Augmentation(dropout=0.0), torch.Generator().manual_seed(0))
    err = (c_pos - pos).norm(dim=-1)
    assert 0.002 < err.mean() < 0.03
    cos = (((rot.transpose(-1, -2) @ c_rot).diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    assert 0.5 < np.degrees(cos.arccos().mean().item()) < 8
    _, c_pos = corrupt_trackers(rot, pos, Augmentation(dropout=1.0), torch.Generator().manual_seed(0))
    held = (c_pos.diff(dim=1).norm(dim=-1) == 0).any(-1).sum(-1)  # frames where some tracker did not move
    assert (held >= 4).all()
    assert torch.equal(corrupt_trackers(rot, pos, NONE, torch.Generator())[1], pos)


def test_curve_path_turns_heading_and_path_at_the_given_rate():
    local, trans, rest = _batch(61)
    c_local, c_trans = curve_path(local, trans, rest, torch.tensor([1.0]), 60.0)
    yaw = lambda r: torch.atan2(r[..., 1, 2], r[..., 0, 2])  # heading of the body's +z axis
    turned = (yaw(c_local[0, :, 0]) - yaw(local[0, :, 0])).remainder(2 * math.pi)
    assert torch.allclose(turned[60], torch.tensor(1.0), atol=1e-4)  # 1 rad/s for 1 s
    step, c_step = trans[0].diff(dim=0), c_trans[0].diff(dim=0)
    assert torch.allclose(step.norm(dim=-1), c_step.norm(dim=-1), atol=1e-6)  # same speed, bent path
    assert torch.allclose(c_trans[0, 0], trans[0, 0]) and torch.equal(c_local[:, :, 1:], local[:, :, 1:])
    same = curve_path(local, trans, rest, torch.tensor([0.0]), 60.0)
    assert torch.allclose(same[0], local, atol=1e-6) and torch.allclose(same[1], trans, atol=1e-6)


def test_none_switches_every_augmentation_off():
    import dataclasses

    defaults = {f.name: f.default for f in dataclasses.fields(Augmentation)}
    off = {k: v for k, v in dataclasses.asdict(NONE).items() if k not in ("turn_rate",)}
    for name, value in off.items():  # every knob differs from its default only by being off
        assert value in (0.0, False, (1.0, 1.0)), (name, value, defaults[name])
