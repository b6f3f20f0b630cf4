import json

import numpy as np
import pytest

from avatarposer.headset import devices as D
from avatarposer.data.motion import Motion
from avatarposer.geometry.rotations import (matrix_to_axis_angle_np, matrix_to_quaternion_np, quat_wxyz_to_xyzw,
                                            quat_xyzw_to_wxyz, quaternion_to_matrix_np)
from avatarposer.geometry.skeleton import BODY_TO_WORLD, NEUTRAL_REST_JOINTS, TRACKED_JOINTS

DEVICE_CONVENTIONS = D.DEVICE_CONVENTIONS


def _random_motion(frames=40, seed=0) -> Motion:
    """A motion with random local rotations (up to ~1 rad per joint) and a random root and position."""
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=(frames, 22, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    poses = axis * rng.uniform(0, 1.0, size=(frames, 22, 1))
    poses[:, 0] = axis[:, 0] * rng.uniform(0, np.pi, size=(frames, 1))
    trans = rng.uniform(-2, 2, size=(frames, 3))
    return Motion(poses, trans, NEUTRAL_REST_JOINTS, 60.0, "random")


def _tracker_poses(motion: Motion) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth SMPL head and wrist world poses by real FK: positions (T,3,3), quaternions wxyz (T,3,4)."""
    pos, rot = motion.forward_kinematics()
    joints = list(TRACKED_JOINTS)
    return pos[:, joints], matrix_to_quaternion_np(rot[:, joints])


def _tpose_facing_forward(convention: str) -> Motion:
    """A T-pose avatar (all local rotations zero but the root) standing upright, facing the client's forward."""
    info = D.CONVENTION_TABLE[convention]
    up = info.to_world @ np.array(info.up)
    forward = info.to_world @ np.array(info.forward)
    root = np.stack([np.cross(up, forward), up, forward], -1)  # body x = left = up x forward (right-handed world)
    poses = np.zeros((1, 22, 3))
    poses[0, 0] = matrix_to_axis_angle_np(root)
    return Motion(poses, np.array([[0.3, -0.2, 0.95]]), NEUTRAL_REST_JOINTS, 60.0, "tpose")


def _random_offsets(seed) -> D.DeviceOffsets:
    rng = np.random.default_rng(seed)
    joints = [D.JointOffset(quaternion_to_matrix_np(rng.normal(size=4)), rng.uniform(-0.2, 0.2, 3)) for _ in range(3)]
    return D.DeviceOffsets(*joints, family="random")


def _client_matrix(quat_xyzw: np.ndarray) -> np.ndarray:
    """The standard quaternion -> matrix formula, applied in the client's own coordinates."""
    return quaternion_to_matrix_np(quat_xyzw_to_wxyz(quat_xyzw))


# ----------------------------------------------------------------- round trips ---

@pytest.mark.parametrize("convention", D.CONVENTIONS)
@pytest.mark.parametrize("offsets", ["default", "quest", "random"])
def test_smpl_ground_truth_to_device_and_back(convention, offsets):
    offsets = {"default": None, "quest": D.DEFAULT_OFFSETS["quest"], "random": _random_offsets(1)}[offsets]
    pos, quat = _tracker_poses(_random_motion())
    dev_p, dev_q = D.joint_to_device_poses(convention, pos, quat, offsets)
    assert dev_p.shape == (40, 3, 3) and dev_q.shape == (40, 3, 4)
    np.testing.assert_allclose(np.linalg.norm(dev_q, axis=-1), 1.0, atol=1e-12)
    back_p, back_q = D.device_to_joint_poses(convention, dev_p, dev_q, offsets)
    np.testing.assert_allclose(back_p, pos, rtol=0, atol=1e-9)
    np.testing.assert_allclose(back_q, quat, rtol=0, atol=1e-9)  # the same sign, not only the same rotation


@pytest.mark.parametrize("convention", D.CONVENTIONS)
def test_device_poses_to_joints_and_back_keep_non_unit_quaternions(convention):
    rng = np.random.default_rng(2)
    dev_p = rng.uniform(-3, 3, size=(4, 5, 3, 3))
    dev_q = rng.normal(size=(4, 5, 3, 4))  # any norm
    joint_p, joint_q = D.device_to_joint_poses(convention, dev_p, dev_q)
    np.testing.assert_allclose(np.linalg.norm(joint_q, axis=-1), np.linalg.norm(dev_q, axis=-1), rtol=1e-12)
    back_p, back_q = D.joint_to_device_poses(convention, joint_p, joint_q)
    np.testing.assert_allclose(back_p, dev_p, rtol=0, atol=1e-9)
    np.testing.assert_allclose(back_q, dev_q, rtol=0, atol=1e-9)


def test_webxr_and_openvr_share_openxr_axes():
    pos, quat = _tracker_poses(_random_motion(seed=3))
    xr = D.joint_to_device_poses("openxr", pos, quat)
    for convention in ("webxr", "openvr"):
        other = D.joint_to_device_poses(convention, pos, quat)
        np.testing.assert_array_equal(other[0], xr[0])
        np.testing.assert_array_equal(other[1], xr[1])


def test_world_convention_is_the_tracker_csv_without_offsets():
    pos, quat = _tracker_poses(_random_motion(seed=4))
    p, q = D.device_to_joint_poses("world", pos, quat_wxyz_to_xyzw(quat), D.DEFAULT_OFFSETS["quest"])
    np.testing.assert_array_equal(p, pos)
    np.testing.assert_array_equal(q, quat)


# ------------------------------------------------------------------------ axes ---

def test_axis_mapping_world_xyz_is_xr_x_minus_z_y():
    xr = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, -1.0], [0.3, -0.7, 2.0]])
    world = D.position_from_convention("openxr", xr)
    np.testing.assert_allclose(world, [[1, 0, 0], [0, 0, 1], [0, 1, 0], [0.3, -2.0, -0.7]], atol=1e-15)
    # Unity = OpenXR with z negated: Unity forward (+z) is xr forward (-z).
    np.testing.assert_allclose(D.position_from_convention("unity", [0, 0, 1.0]), [0, 1, 0], atol=1e-15)
    rng = np.random.default_rng(5)
    p = rng.normal(size=(3, 7, 3))
    for convention in D.CONVENTIONS:
        out = D.position_to_convention(convention, p)
        assert out.shape == p.shape
        np.testing.assert_allclose(D.position_from_convention(convention, out), p, atol=1e-15)
        assert np.linalg.det(D.CONVENTION_TABLE[convention].to_world) == (-1 if convention == "unity" else 1)


def test_unity_matches_the_unity_openxr_plugin_conversion():
    # com.unity.xr.openxr: position (x, y, -z), rotation (-x, -y, z, w) of the OpenXR pose.
    pos, quat = _tracker_poses(_random_motion(seed=6))
    xr_p, xr_q = D.joint_to_device_poses("openxr", pos, quat)
    u_p, u_q = D.joint_to_device_poses("unity", pos, quat)
    np.testing.assert_allclose(u_p, xr_p * [1, 1, -1], atol=1e-12)
    np.testing.assert_allclose(u_q, xr_q * [-1, -1, 1, 1], atol=1e-12)


@pytest.mark.parametrize("convention", DEVICE_CONVENTIONS)
def test_every_converted_rotation_is_proper_and_means_the_same_frame(convention):
    """The client's matrix, read back through the axis tables, is the device frame in the world, det +1."""
    info = D.CONVENTION_TABLE[convention]
    pos, quat = _tracker_poses(_random_motion(seed=7))
    offsets = D.DEFAULT_OFFSETS["generic"]
    _, dev_q = D.joint_to_device_poses(convention, pos, quat, offsets)
    client = _client_matrix(dev_q)
    device_world = info.to_world @ client @ info.canonical_to_local  # canonical device axes in the world
    assert np.allclose(np.linalg.det(device_world), 1.0, atol=1e-12)
    joint_world = quaternion_to_matrix_np(quat)
    np.testing.assert_allclose(device_world @ offsets.rotations, joint_world, atol=1e-12)
    for offset in offsets.rotations:
        assert np.linalg.det(offset) == pytest.approx(1.0, abs=1e-12)
    rot = _random_motion(seed=8).forward_kinematics()[1]
    assert np.allclose(np.linalg.det(_client_matrix(D.bone_rotations(convention, rot))), 1.0, atol=1e-12)


# -------------------------------------------------------------- left stays left ---

@pytest.mark.parametrize("convention", D.CONVENTIONS)
def test_left_stays_left_and_the_head_is_above_the_wrists(convention):
    info = D.CONVENTION_TABLE[convention]
    pos, quat = _tracker_poses(_tpose_facing_forward(convention))
    right, up = np.array(info.right), np.array(info.up)
    for p in (D.joint_to_device_poses(convention, pos, quat)[0][0], D.position_to_convention(convention, pos[0])):
        head, left, rightw = p @ right
        assert left < head - 0.5 < rightw - 1.0  # the left wrist on the client's left, ~0.7 m from the head
        assert (p @ up)[0] > (p @ up)[1] + 0.1 and (p @ up)[0] > (p @ up)[2] + 0.1
    if convention != "world":  # every device convention: +x is the client's right, Unity included,
        assert right.tolist() == [1.0, 0.0, 0.0]  # so the left wrist is on the -x side of the head


@pytest.mark.parametrize("convention", D.CONVENTIONS)
def test_bone_rotations_of_a_tpose_facing_forward_are_identity(convention):
    _, rot = _tpose_facing_forward(convention).forward_kinematics()
    q = D.bone_rotations(convention, rot)
    assert q.shape == (1, 22, 4)
    np.testing.assert_allclose(q, np.broadcast_to([0, 0, 0, 1.0], q.shape), atol=1e-12)
    # Turned to face the client's right: every bone is a yaw of -90 deg about the client's up.
    info = D.CONVENTION_TABLE[convention]
    up = info.to_world @ np.array(info.up)
    turned = _tpose_facing_forward(convention)
    quarter = np.r_[np.cos(-np.pi / 4), np.sin(-np.pi / 4) * up]  # wxyz, -90 deg about the world up
    turned.poses[0, 0] = matrix_to_axis_angle_np(quaternion_to_matrix_np(quarter) @ turned.local_rotmats()[0, 0])
    rel = _client_matrix(D.bone_rotations(convention, turned.forward_kinematics()[1]))  # client axes
    np.testing.assert_allclose(rel @ np.array(info.forward), np.broadcast_to(info.right, (1, 22, 3)), atol=1e-12)
    np.testing.assert_allclose(rel @ np.array(info.up), np.broadcast_to(info.up, (1, 22, 3)), atol=1e-12)


def test_bone_rotations_world_and_unity_relations():
    rot = _random_motion(seed=9).forward_kinematics()[1]
    world = D.bone_rotations("world", rot)
    np.testing.assert_allclose(_client_matrix(world), rot @ BODY_TO_WORLD.T, atol=1e-12)
    xr, unity = D.bone_rotations("openxr", rot), D.bone_rotations("unity", rot)
    np.testing.assert_allclose(_client_matrix(unity), _client_matrix(xr * [-1, -1, 1, 1]), atol=1e-12)
    assert (world[..., 3] >= 0).all()


# --------------------------------------------------------------------- offsets ---

@pytest.mark.parametrize("convention", DEVICE_CONVENTIONS)
def test_default_offsets_put_the_head_joint_behind_and_below_the_view(convention):
    info = D.CONVENTION_TABLE[convention]
    view_p = np.array([[0.2, 1.7, 0.4], [0, 0, 0], [0, 0, 0]])
    view_q = np.array([[0, 0, 0, 1.0]] * 3)  # looking straight ahead, level
    joint_p, joint_q = D.device_to_joint_poses(convention, view_p, view_q)
    head = D.position_to_convention(convention, joint_p[0]) - view_p[0]
    assert head @ np.array(info.forward) == pytest.approx(-D.HEAD_BEHIND_EYES)
    assert head @ np.array(info.up) == pytest.approx(-D.HEAD_BELOW_EYES)
    assert head @ np.array(info.right) == pytest.approx(0.0, abs=1e-15)
    assert 0.06 <= D.HEAD_BEHIND_EYES <= 0.12 and 0.03 <= D.HEAD_BELOW_EYES <= 0.10
    # ... and the head joint frame is SMPL's upright head: y up, z forward, x the body's left.
    head_rot = quaternion_to_matrix_np(joint_q[0])
    world_up, world_fwd = info.to_world @ np.array(info.up), info.to_world @ np.array(info.forward)
    np.testing.assert_allclose(head_rot[:, 1], world_up, atol=1e-12)
    np.testing.assert_allclose(head_rot[:, 2], world_fwd, atol=1e-12)


@pytest.mark.parametrize("convention", DEVICE_CONVENTIONS)
def test_grip_of_a_tpose_hand_follows_the_openxr_grip_definition(convention):
    """Grip -Z = little finger -> thumb (the avatar's forward, tilted to the fingers), +X = palm normal
    (away from the left palm, into the right palm), +Y = back along the arm; the wrist behind the grip."""
    info = D.CONVENTION_TABLE[convention]
    pos, quat = _tracker_poses(_tpose_facing_forward(convention))
    dev_p, dev_q = D.joint_to_device_poses(convention, pos, quat)
    canon = _client_matrix(dev_q[0]) @ info.canonical_to_local  # canonical grip axes in client coordinates
    fwd, up, right = (np.array(v) for v in (info.forward, info.up, info.right))
    tilt = np.radians(D.GRIP_TUBE_TILT_DEG)
    for hand, fingers in ((1, -right), (2, right)):  # left arm points to the client's left
        minus_z = -canon[hand, :, 2]
        assert minus_z @ fwd == pytest.approx(np.cos(tilt))  # -Z points to the avatar's forward ...
        assert minus_z @ fingers == pytest.approx(np.sin(tilt))  # ... leaning towards the fingers
        assert canon[hand, :, 1] @ -fingers > 0.9  # +Y towards the shoulder on both hands
        wrist = D.position_to_convention(convention, pos[0, hand])
        assert (wrist - dev_p[0, hand]) @ fingers == pytest.approx(-D.WRIST_BEHIND_GRIP)
    # T-pose palms face down: left +X (away from the palm) points down, right +X (into the palm) up.
    assert canon[1, :, 0] @ up == pytest.approx(-1.0)
    assert canon[2, :, 0] @ up == pytest.approx(1.0)
    assert D.GRIP_TUBE_TILT_DEG < 45


def test_offsets_dict_round_trip_through_json():
    for offsets in (*D.DEFAULT_OFFSETS.values(), _random_offsets(10)):
        d = json.loads(json.dumps(offsets.to_dict()))
        back = D.DeviceOffsets.from_dict(d, "me.json")
        assert back == offsets and back.family == offsets.family
        np.testing.assert_array_equal(back.rotations, offsets.rotations)
    assert set(D.DEFAULT_OFFSETS) == set(D.FAMILIES) and D.DEFAULT_OFFSETS["quest"].family == "quest"
    assert D.DEFAULT_OFFSETS["generic"] != _random_offsets(10)
    with pytest.raises(ValueError):
        D.DEFAULT_OFFSETS["generic"].head.rotation[0, 0] = 2.0  # read-only


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d.pop("head"), "missing ['head']"),
    (lambda d: d.update(scale=1.0), "unknown ['scale']"),
    (lambda d: d.update(family=""), "family must be a non-empty string"),
    (lambda d: d.update(head=[1, 2]), "head must be an object"),
    (lambda d: d["left_wrist"].update(rotation=[[1, 0], [0, 1]]), "left_wrist: rotation must have shape (3, 3)"),
    (lambda d: d["left_wrist"].update(rotation=[[1, 0, 0], [0, 1, 0], [0, 0, "x"]]), "lists of numbers"),
    (lambda d: d["right_wrist"].update(translation=[0, 0]), "right_wrist: translation must have shape (3,)"),
    (lambda d: d["right_wrist"].update(translation=[0, float("nan"), 0]), "translation contains NaN"),
    (lambda d: d["head"].update(rotation=[[1, 0, 0], [0, 1, 0], [0, 0, -1]]), "det = -1"),
    (lambda d: d["head"].update(rotation=[[1, 0.1, 0], [0, 1, 0], [0, 0, 1]]), "orthonormal"),
    (lambda d: d["head"].update(rotation=[[1, 0, 0], [0, 1, 0], [0, 0, float("inf")]]), "NaN or inf"),
])
def test_offsets_from_dict_errors_name_where_and_the_problem(mutate, message):
    d = json.loads(json.dumps(D.DEFAULT_OFFSETS["generic"].to_dict()))
    mutate(d)
    with pytest.raises(D.DeviceOffsetsError) as info:
        D.DeviceOffsets.from_dict(d, "calib/me.json: offsets")
    assert str(info.value).startswith("calib/me.json: offsets") and message in str(info.value)
    assert isinstance(info.value, ValueError)


# ---------------------------------------------------------------------- OpenVR ---

def test_openvr_matrix_round_trip_and_row_major_layout():
    # 90 deg about OpenVR +y, device 1.5 m up and 0.5 m in front: row-major [R | t].
    m = np.array([[0.0, 0, 1, 0], [0, 1, 0, 1.5], [-1, 0, 0, -0.5]])
    p, q = D.openvr_matrix_to_pose(m)
    np.testing.assert_allclose(p, [0, 1.5, -0.5])
    np.testing.assert_allclose(q, [0, np.sqrt(0.5), 0, np.sqrt(0.5)], atol=1e-15)
    np.testing.assert_allclose(D.pose_to_openvr_matrix(p, q), m, atol=1e-15)
    rng = np.random.default_rng(11)
    rot = quaternion_to_matrix_np(rng.normal(size=(2, 3, 4)))
    mats = np.concatenate([rot, rng.normal(size=(2, 3, 3, 1))], -1)
    p, q = D.openvr_matrix_to_pose(mats.astype(np.float32))  # HmdMatrix34_t is float32
    assert p.shape == (2, 3, 3) and q.shape == (2, 3, 4) and not np.isnan(q).any()
    np.testing.assert_allclose(D.pose_to_openvr_matrix(p, q), mats, atol=1e-6)


def test_openvr_scaled_rotation_gives_non_unit_quaternion_and_skew_gives_nan():
    rot = quaternion_to_matrix_np(np.array([0.9, 0.1, -0.3, 0.2]))
    good = np.concatenate([rot, [[0.1], [1.2], [0.3]]], -1)
    scaled = good.copy()
    scaled[:, :3] *= 1.3
    skewed = good.copy()
    skewed[:, :3] = skewed[:, :3] @ np.array([[1, 0.05, 0], [0, 1, 0], [0, 0, 1]])
    mirrored = good.copy()
    mirrored[:, :3] *= -1.0  # det -1: not a rotation
    nan = good.copy()
    nan[1, 1] = np.nan
    p, q = D.openvr_matrix_to_pose(np.stack([good, scaled, skewed, mirrored, nan]))
    np.testing.assert_allclose(np.linalg.norm(q[:2], axis=-1), [1.0, 1.3], rtol=1e-12)
    np.testing.assert_allclose(q[1] / 1.3, q[0], atol=1e-12)
    assert np.isnan(q[2:]).all()
    np.testing.assert_allclose(p[:4], np.broadcast_to([0.1, 1.2, 0.3], (4, 3)))
    # The non-unit quaternion goes through the conversion unchanged in norm, so the stream can flag it.
    pos = np.stack([p[1]] * 3)
    _, joint_q = D.device_to_joint_poses("openvr", pos, np.stack([q[1]] * 3))
    np.testing.assert_allclose(np.linalg.norm(joint_q, axis=-1), 1.3, rtol=1e-12)


# ----------------------------------------------------------- values and errors ---

@pytest.mark.parametrize("convention", DEVICE_CONVENTIONS)
def test_nan_and_zero_quaternions_propagate_without_raising(convention):
    pos = np.array([[0, 1.7, 0], [-0.3, 1.2, -0.3], [0.3, 1.2, -0.3]])
    quat = np.array([[0, 0, 0, 1.0], [np.nan, 0, 0, 1.0], [0, 0, 0, 0.0]])
    joint_p, joint_q = D.device_to_joint_poses(convention, pos, quat)
    assert np.isfinite(joint_p[0]).all() and np.isfinite(joint_q[0]).all()  # one bad tracker spoils only itself
    assert np.isnan(joint_q[1]).any() and np.isnan(joint_p[1]).all()
    np.testing.assert_array_equal(joint_q[2], 0.0)  # zero stays zero: the stream sees it
    assert np.isnan(joint_p[2]).all()  # the offset cannot be applied without a rotation
    assert np.isnan(D.bone_rotations(convention, np.full((2, 3, 3), np.nan))).all()
    pos_nan = pos.copy()
    pos_nan[0, 2] = np.nan
    joint_p, _ = D.device_to_joint_poses(convention, pos_nan, np.array([[0, 0, 0, 1.0]] * 3))
    assert np.isnan(joint_p[0]).any() and np.isfinite(joint_p[1:]).all()


def test_errors_name_the_convention_and_the_shape():
    pos, quat = np.zeros((3, 3)), np.tile([0, 0, 0, 1.0], (3, 1))
    for bad in ("OpenXR", "steamvr", None):
        with pytest.raises(D.DeviceConventionError, match=r"unknown device convention .*valid conventions: "
                                                          r"world, openxr, webxr, openvr, unity"):
            D.device_to_joint_poses(bad, pos, quat)
    with pytest.raises(D.DeviceConventionError, match=r"'steamvr'"):
        D.bone_rotations("steamvr", np.eye(3)[None])
    with pytest.raises(D.DeviceConventionError, match=r"positions must have shape \(\.\.\., 3, 3\).*got \(2, 3\)"):
        D.device_to_joint_poses("openxr", np.zeros((2, 3)), quat[:2])
    with pytest.raises(D.DeviceConventionError, match=r"quaternions_wxyz must have shape \(5, 3, 4\).*got \(5, 3, 3\)"):
        D.joint_to_device_poses("unity", np.zeros((5, 3, 3)), np.zeros((5, 3, 3)))
    with pytest.raises(D.DeviceConventionError, match=r"HmdMatrix34_t must have shape \(\.\.\., 3, 4\), got \(4, 4\)"):
        D.openvr_matrix_to_pose(np.eye(4))
    with pytest.raises(D.DeviceConventionError, match=r"global_rotmats must have shape"):
        D.bone_rotations("unity", np.eye(3))
    with pytest.raises(D.DeviceConventionError, match=r"offsets must be a DeviceOffsets"):
        D.device_to_joint_poses("openxr", pos, quat, offsets={"family": "quest"})
    with pytest.raises(D.DeviceConventionError, match="array of numbers"):
        D.position_to_convention("openxr", [["a", "b", "c"]])
    assert issubclass(D.DeviceConventionError, ValueError)


def test_the_docs_offsets_json_is_the_code_to_full_precision():
    """docs/devices.md once rounded the wrist offsets (0.0725): a converter written from it was 0.44 mm off."""
    import re
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "devices.md").read_text()
    block = re.search(r"```json\n(\{\"family\": \"generic\",.*?)```", text, re.S).group(1)
    documented = D.DeviceOffsets.from_dict(json.loads(block), "docs/devices.md")
    code = D.DEFAULT_OFFSETS["generic"]
    for name in ("head", "left_wrist", "right_wrist"):
        ours, theirs = getattr(code, name), getattr(documented, name)
        np.testing.assert_allclose(theirs.translation, ours.translation, atol=1e-12)
        np.testing.assert_allclose(theirs.rotation, ours.rotation, atol=1e-12)
