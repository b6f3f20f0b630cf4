import numpy as np
import torch

from avatarposer.geometry.fk import forward_kinematics, forward_kinematics_np, tree_fk
from avatarposer.geometry.rotations import axis_angle_to_matrix_np
from avatarposer.geometry.skeleton import NEUTRAL_REST_JOINTS, PARENTS


def _chain_reference(local, trans, rest):
    """Brute force: each joint's world transform is the product of homogeneous transforms along its chain."""
    pos, rot = np.zeros((22, 3)), np.zeros((22, 3, 3))
    for j in range(22):
        chain = [j]
        while PARENTS[chain[-1]] >= 0:
            chain.append(PARENTS[chain[-1]])
        world = np.eye(4)
        for k in reversed(chain):  # root first
            t = np.eye(4)
            t[:3, :3] = local[k]
            t[:3, 3] = rest[k] - (rest[PARENTS[k]] if PARENTS[k] >= 0 else -trans)
            world = world @ t
        pos[j], rot[j] = world[:3, 3], world[:3, :3]
    return pos, rot


def test_matches_chain_product_reference_for_random_poses():
    rng = np.random.default_rng(0)
    local = axis_angle_to_matrix_np(rng.normal(0, 0.8, (4, 22, 3)))
    trans = rng.normal(0, 1, (4, 3))
    rest = NEUTRAL_REST_JOINTS * rng.uniform(0.8, 1.2)
    pos, rot = forward_kinematics_np(local, trans, rest)
    for t in range(4):
        ref_pos, ref_rot = _chain_reference(local[t], trans[t], rest)
        np.testing.assert_allclose(pos[t], ref_pos, atol=1e-12)
        np.testing.assert_allclose(rot[t], ref_rot, atol=1e-12)


def test_rest_pose_and_pelvis_semantics():
    trans = np.array([[0.3, -1.0, 0.9]])
    pos, rot = forward_kinematics_np(np.tile(np.eye(3), (1, 22, 1, 1)), trans, NEUTRAL_REST_JOINTS)
    np.testing.assert_allclose(pos[0], NEUTRAL_REST_JOINTS + trans)  # identity pose: rest joints shifted by trans
    np.testing.assert_allclose(rot[0], np.broadcast_to(np.eye(3), (22, 3, 3)))
    # a root rotation turns everything about the pelvis, which stays at rest pelvis + trans
    local = np.broadcast_to(np.eye(3), (1, 22, 3, 3)).copy()
    local[0, 0] = axis_angle_to_matrix_np(np.array([0.0, 0.0, np.pi / 2]))
    pos2, _ = forward_kinematics_np(local, trans, NEUTRAL_REST_JOINTS)
    np.testing.assert_allclose(pos2[0, 0], NEUTRAL_REST_JOINTS[0] + trans[0])
    np.testing.assert_allclose(np.linalg.norm(pos2[0] - pos2[0, :1], axis=1),
                               np.linalg.norm(NEUTRAL_REST_JOINTS - NEUTRAL_REST_JOINTS[:1], axis=1))


def test_batch_shapes_per_batch_rest_joints_and_gradients():
    rng = np.random.default_rng(1)
    local = torch.as_tensor(axis_angle_to_matrix_np(rng.normal(0, 0.5, (2, 5, 22, 3))), dtype=torch.float32)
    local.requires_grad_(True)
    rest = torch.as_tensor(NEUTRAL_REST_JOINTS, dtype=torch.float64).expand(2, 5, 22, 3)
    pos, rot = forward_kinematics(local, torch.zeros(2, 5, 3), rest)
    assert pos.shape == (2, 5, 22, 3) and rot.shape == (2, 5, 22, 3, 3) and pos.dtype == torch.float32
    pos[..., 20, :].sum().backward()  # the left wrist depends on its chain only
    grad = local.grad.abs().sum((0, 1, 3, 4))
    chain = {20, 18, 16, 13, 9, 6, 3, 0}
    assert all((grad[j] > 0) == (j in chain) for j in range(22) if j != 20)  # own rotation moves only children
    ref, _ = forward_kinematics_np(local.detach().double().numpy(), np.zeros((2, 5, 3)), NEUTRAL_REST_JOINTS)
    np.testing.assert_allclose(pos.detach().numpy(), ref, atol=1e-5)


def test_tree_fk_any_tree_numpy_and_torch_agree():
    """The one tree FK (also behind BVH files and the arm IK) on a wider, deeper tree than SMPL-22."""
    rng = np.random.default_rng(2)
    parents = [-1, 0, 1, 1, 0, 4, 5, 6, 3, 8, 2]
    local = axis_angle_to_matrix_np(rng.normal(0, 0.7, (3, len(parents), 3)))
    trans = rng.normal(0, 1, (3, len(parents), 3))
    rot, pos = tree_fk(local, trans, parents)
    for j, p in enumerate(parents):  # G_j = G_p L_j, p_j = p_p + G_p t_j
        want_rot = local[:, j] if p < 0 else rot[:, p] @ local[:, j]
        want_pos = trans[:, j] if p < 0 else pos[:, p] + np.einsum("tij,tj->ti", rot[:, p], trans[:, j])
        np.testing.assert_allclose(rot[:, j], want_rot, atol=1e-12)
        np.testing.assert_allclose(pos[:, j], want_pos, atol=1e-12)
    rot_t, pos_t = tree_fk(torch.from_numpy(local), torch.from_numpy(trans), parents)
    np.testing.assert_allclose(rot_t.numpy(), rot, atol=1e-12)
    np.testing.assert_allclose(pos_t.numpy(), pos, atol=1e-12)
