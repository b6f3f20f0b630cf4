"""Tests of avatarposer.geometry.ik: two-bone arm IK and the official Adam refinement."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from avatarposer.geometry.fk import forward_kinematics
from avatarposer.geometry.ik import (ARM_JOINTS, ELBOWS, MAX_BASE_SWING, SHOULDERS, refine_arms, rotation_between,
                                     two_bone_ik)
from avatarposer.geometry.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from avatarposer.geometry.skeleton import NEUTRAL_REST_JOINTS, Skeleton
from avatarposer.data.synthetic import synthetic_motion


REST = torch.tensor(NEUTRAL_REST_JOINTS)
OTHER_JOINTS = [j for j in range(22) if j not in ARM_JOINTS]


def _poses(frames=64, seed=0, scale=0.5):
    g = torch.Generator().manual_seed(seed)
    local = axis_angle_to_matrix(scale * torch.randn(frames, 22, 3, generator=g, dtype=torch.float64))
    return local, 0.2 * torch.randn(frames, 3, generator=g, dtype=torch.float64)


def _wrists(local, trans):
    return forward_kinematics(local, trans, REST)[0][:, [20, 21]]


def test_fast_ik_reaches_reachable_targets_and_changes_only_the_arms():
    local, trans = _poses()
    other, _ = _poses(seed=1)
    target_pose = local.clone()
    target_pose[:, list(ARM_JOINTS)] = other[:, list(ARM_JOINTS)]  # same torso, different arms: reachable
    targets = _wrists(target_pose, trans)
    out = refine_arms(local, trans, REST, targets, "fast")
    error = (_wrists(out, trans) - targets).norm(dim=-1)
    assert error.max() < 1e-3  # < 1 mm
    assert torch.equal(out[:, OTHER_JOINTS], local[:, OTHER_JOINTS])
    np.testing.assert_allclose(torch.linalg.det(out).numpy(), 1.0, atol=1e-9)


def test_fast_ik_keeps_a_pose_that_already_reaches():
    local, trans = _poses(seed=2)
    out = refine_arms(local, trans, REST, _wrists(local, trans), "fast")
    torch.testing.assert_close(out, local, rtol=0, atol=1e-6)


def test_fast_ik_points_a_straight_arm_at_unreachable_targets():
    local, trans = _poses(frames=8, seed=3)
    shoulders = forward_kinematics(local, trans, REST)[0][:, [16, 17]]
    direction = torch.nn.functional.normalize(torch.randn(8, 2, 3, dtype=torch.float64,
                                                          generator=torch.Generator().manual_seed(3)), dim=-1)
    targets = shoulders + 2.0 * direction  # 2 m away: out of reach
    out = refine_arms(local, trans, REST, targets, "fast")
    wrists = _wrists(out, trans)
    moved = forward_kinematics(out, trans, REST)[0][:, [16, 17]]  # the collars shrugged toward the target
    arm = (REST[[18, 19]] - REST[[16, 17]]).norm(dim=-1) + (REST[[20, 21]] - REST[[18, 19]]).norm(dim=-1)
    torch.testing.assert_close((wrists - moved).norm(dim=-1), arm.expand(8, 2), rtol=0, atol=1e-4)
    torch.testing.assert_close(torch.nn.functional.normalize(wrists - moved, dim=-1),
                               torch.nn.functional.normalize(targets - moved, dim=-1), rtol=0, atol=1e-4)
    closer = (targets - shoulders).norm(dim=-1) - (targets - moved).norm(dim=-1)
    assert (closer > -1e-9).all() and closer.mean() > 0.01  # the shrug never moves the shoulder away
    collar_turn = matrix_to_axis_angle(local[:, [13, 14]].transpose(-1, -2) @ out[:, [13, 14]]).norm(dim=-1)
    assert collar_turn.max() <= MAX_BASE_SWING + 1e-6  # by no more than the clavicle's range


def test_fast_ik_reaches_a_controller_just_beyond_the_straight_arm_with_the_collar():
    # A controller 3 cm beyond the straight arm's reach (a user with longer arms than the avatar's):
    # the collar turns toward it, and the wrist lands on it; nothing else below the collars changes.
    walk = synthetic_motion("walk", seconds=0.5, fps=30.0, skeleton=Skeleton(NEUTRAL_REST_JOINTS))
    local, trans = torch.as_tensor(walk.local_rotmats()), torch.as_tensor(walk.trans)  # arms hanging, swinging
    pos = forward_kinematics(local, trans, REST)[0]
    arm = (REST[[18, 19]] - REST[[16, 17]]).norm(dim=-1) + (REST[[20, 21]] - REST[[18, 19]]).norm(dim=-1)
    direction = torch.nn.functional.normalize(pos[:, [20, 21]] - pos[:, [16, 17]], dim=-1)
    targets = pos[:, [16, 17]] + (arm + 0.03)[..., None] * direction
    out = refine_arms(local, trans, REST, targets, "fast")
    assert (_wrists(out, trans) - targets).norm(dim=-1).max() < 1e-6
    kept = [j for j in range(22) if j not in (13, 14, *ARM_JOINTS)]
    torch.testing.assert_close(out[:, kept], local[:, kept], rtol=0, atol=0)
    assert not torch.equal(out[:, [13, 14]], local[:, [13, 14]])


def test_adam_ik_moves_the_wrists_towards_the_targets():
    local, trans = _poses(frames=16, seed=4)
    other, _ = _poses(frames=16, seed=5, scale=0.2)
    target_pose = local.clone()
    target_pose[:, list(ARM_JOINTS)] = local[:, list(ARM_JOINTS)] @ other[:, list(ARM_JOINTS)]
    targets = _wrists(target_pose, trans)
    out = refine_arms(local, trans, REST, targets, "adam")
    before = (_wrists(local, trans) - targets).norm(dim=-1).mean()
    after = (_wrists(out, trans) - targets).norm(dim=-1).mean()
    assert after < 0.7 * before
    torch.testing.assert_close(out[:, OTHER_JOINTS], local[:, OTHER_JOINTS])


def test_none_and_bad_method():
    local, trans = _poses(frames=2)
    assert refine_arms(local, trans, REST, torch.zeros(2, 2, 3), "none") is local
    with pytest.raises(ValueError, match="unknown IK method 'ccd'"):
        refine_arms(local, trans, REST, torch.zeros(2, 2, 3), "ccd")


def test_rotation_between_is_the_smallest_rotation():
    rng = np.random.default_rng(0)
    a, b = rng.standard_normal((50, 3)), rng.standard_normal((50, 3))
    r = rotation_between(a, b)
    unit = lambda v: v / np.linalg.norm(v, axis=-1, keepdims=True)
    np.testing.assert_allclose((r @ unit(a)[..., None])[..., 0], unit(b), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)
    axis = np.cross(a, b)
    np.testing.assert_allclose((r @ axis[..., None])[..., 0], axis, atol=1e-12)  # rotates about a x b only


def test_fast_ik_of_one_frame_equals_its_row_of_the_batch():
    # Streaming calls two_bone_ik frame by frame (T = 1); offline prediction calls it on the whole motion.
    local, trans = (x.numpy() for x in _poses(frames=32, seed=6))
    rng = np.random.default_rng(6)
    targets = _wrists(torch.as_tensor(local), torch.as_tensor(trans)).numpy() + 0.1 * rng.standard_normal((32, 2, 3))
    shoulders = forward_kinematics(torch.as_tensor(local[3:4]), torch.as_tensor(trans[3:4]), REST)[0][0, [16, 17]]
    targets[3] = shoulders.numpy() + 5.0  # out of reach
    rest = NEUTRAL_REST_JOINTS
    batch = two_bone_ik(local, trans, rest, targets)
    for t in range(32):  # one frame has its own path (3x3 matrices, Python floats): equal to float rounding
        np.testing.assert_allclose(two_bone_ik(local[t:t + 1], trans[t:t + 1], rest, targets[t:t + 1])[0], batch[t],
                                   rtol=0, atol=1e-12)
    assert not np.array_equal(batch[:, list(ARM_JOINTS)], local[:, list(ARM_JOINTS)])  # the arms did move


def test_fast_ik_follows_the_skeleton_it_is_given():
    # Per-skeleton constants are cached by value: a second skeleton must not reuse the first one's.
    local, trans = (x.numpy() for x in _poses(frames=4, seed=7))
    tall = NEUTRAL_REST_JOINTS * 1.2
    for rest in (NEUTRAL_REST_JOINTS, tall, NEUTRAL_REST_JOINTS):
        rest_t = torch.as_tensor(rest)
        other, _ = _poses(frames=4, seed=8)
        pose = torch.as_tensor(local).clone()
        pose[:, list(ARM_JOINTS)] = other[:, list(ARM_JOINTS)]
        targets = forward_kinematics(pose, torch.as_tensor(trans), rest_t)[0][:, [20, 21]]
        out = two_bone_ik(local, trans, rest, targets.numpy())
        reached = forward_kinematics(torch.as_tensor(out), torch.as_tensor(trans), rest_t)[0][:, [20, 21]]
        assert (reached - targets).norm(dim=-1).max() < 1e-6


def test_fast_ik_bends_an_arm_whose_elbow_lies_on_the_target_line_downwards():
    # The network's elbow lies on the shoulder-target line: the swivel plane falls back to world down.
    local, trans = _poses(frames=3, seed=9)
    pos = forward_kinematics(local, trans, REST)[0]
    shoulders, elbows = pos[:, list(SHOULDERS)], pos[:, list(ELBOWS)]
    line = torch.nn.functional.normalize(elbows - shoulders, dim=-1)
    targets = shoulders + 0.4 * line  # along the upper arm, within reach
    out = refine_arms(local, trans, REST, targets, "fast")
    assert torch.isfinite(out).all()
    assert (_wrists(out, trans) - targets).norm(dim=-1).max() < 1e-6
    bent = forward_kinematics(out, trans, REST)[0][:, list(ELBOWS)] - shoulders
    off_line = bent - (bent * line).sum(-1, keepdim=True) * line
    down = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)
    perpendicular_down = torch.nn.functional.normalize(down - (down * line).sum(-1, keepdim=True) * line, dim=-1)
    torch.testing.assert_close(torch.nn.functional.normalize(off_line, dim=-1), perpendicular_down, rtol=0, atol=1e-6)


def test_fast_ik_with_poles_bends_each_elbow_toward_its_pole():
    local, trans = _poses(frames=16, seed=6)
    other, _ = _poses(frames=16, seed=7)
    target_pose = local.clone()
    target_pose[:, list(ARM_JOINTS)] = other[:, list(ARM_JOINTS)]
    targets = _wrists(target_pose, trans).numpy()
    poles = np.random.default_rng(0).normal(size=(16, 2, 3))
    out = two_bone_ik(local.numpy(), trans.numpy(), NEUTRAL_REST_JOINTS, targets, poles)
    pos = forward_kinematics(torch.as_tensor(out), trans, REST)[0].numpy()
    np.testing.assert_allclose(pos[:, [20, 21]], targets, atol=1e-6)
    shoulder, elbow = pos[:, [16, 17]], pos[:, [18, 19]]
    u = (targets - shoulder) / np.linalg.norm(targets - shoulder, axis=-1, keepdims=True)
    bend = elbow - shoulder - ((elbow - shoulder) * u).sum(-1, keepdims=True) * u  # elbow off the shoulder-wrist line
    toward = poles - (poles * u).sum(-1, keepdims=True) * u
    cosine = (bend * toward).sum(-1) / (np.linalg.norm(bend, axis=-1) * np.linalg.norm(toward, axis=-1))
    np.testing.assert_allclose(cosine, 1.0, atol=1e-6)
