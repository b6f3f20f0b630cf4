import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from avatarposer.evaluate import baselines

from avatarposer.headset import calibration

from avatarposer.geometry import heading
from avatarposer.headset.features import TrackerSignals, tracker_features
from avatarposer.learn.networks import head_heading
from avatarposer.geometry.rotations import matrix_to_quaternion_np
from avatarposer.geometry.skeleton import BODY_TO_WORLD, NEUTRAL_REST_JOINTS, TRACKED_JOINTS

YAW = 0.7  # [rad] the rest pose turned left about world z


def _head(pitch: float, roll: float) -> np.ndarray:
    """(3,3) head turned by YAW, then pitched about its left axis (+x) and rolled about its forward axis (+z)."""
    return (Rotation.from_euler("z", YAW) * Rotation.from_matrix(BODY_TO_WORLD)
            * Rotation.from_euler("x", pitch) * Rotation.from_euler("z", roll)).as_matrix()


def _angle_difference(a: float, b: float) -> float:
    return abs(math.remainder(a - b, 2 * math.pi))


def test_pitch_alone_keeps_the_heading_even_looking_straight_down_or_up():
    heads = np.stack([_head(0.0, 0.0), _head(np.pi / 2, 0.0), _head(-1.4, 0.0)])
    np.testing.assert_allclose(heading.heading_angle_np(heads), YAW - np.pi / 2, atol=1e-9)  # rest faces -y
    np.testing.assert_allclose(heading.facing_rotations_np(heads), np.broadcast_to(
        Rotation.from_euler("z", YAW).as_matrix(), (3, 3, 3)), atol=1e-9)


def test_numpy_and_torch_variants_agree_and_fall_back_to_world_x():
    rots = Rotation.random(64, random_state=0).as_matrix()
    rots[0] = Rotation.from_euler("y", np.pi / 2).as_matrix() @ BODY_TO_WORLD  # lying on its side: no heading
    angle = heading.heading_angle_np(rots)
    for dtype in (torch.float32, torch.float64):
        cos, sin = heading.heading_cos_sin(torch.as_tensor(rots, dtype=dtype))
        np.testing.assert_allclose(cos.numpy(), np.cos(angle), atol=1e-5)
        np.testing.assert_allclose(sin.numpy(), np.sin(angle), atol=1e-5)
    assert angle[0] == 0.0


def test_every_user_gives_the_same_heading_at_pitch_and_roll_of_0_6_rad():
    head = _head(0.6, 0.6)
    expected = float(heading.heading_angle_np(head))
    # The levelled forward axis: rolling the pitched head turns it by 21.1 deg (the bare horizontal
    # forward axis, the baselines' former formula, gave 16.3 deg).
    assert math.degrees(_angle_difference(expected, YAW - np.pi / 2)) == pytest.approx(21.12, abs=0.01)

    rotations = np.stack([head, BODY_TO_WORLD, BODY_TO_WORLD])[None].repeat(2, 0)  # (2,3,3,3)
    positions = np.array([[0.0, 0.0, 1.6], [0.2, -0.3, 1.1], [-0.2, -0.3, 1.1]])[None].repeat(2, 0)
    cos, sin, _ = head_heading(tracker_features(torch.as_tensor(rotations), torch.as_tensor(positions)))
    users = {"model.head_heading": math.atan2(float(sin[0]), float(cos[0]))}

    signals = TrackerSignals(rotations, positions, TRACKED_JOINTS, 60.0)
    root = baselines.PureIK().predict_motion(signals, NEUTRAL_REST_JOINTS).local_rotmats()[0, 0]
    users["baselines.PureIK root"] = float(heading.heading_angle_np(root))
    body = calibration._body_frames(head[None], positions[:1, 0])[0]
    users["calibration body frame"] = float(heading.heading_angle_np(body))

    from sim_eval import render

    qpos = np.concatenate([[0.0, 0.0, 1.0], matrix_to_quaternion_np(head)])
    azimuth = math.radians(render._heading_azimuth(qpos) - render.CAMERA_AZIMUTH_OFFSET_DEG)
    users["render camera (looks back at the front)"] = azimuth + math.pi
    for name, angle in users.items():
        assert _angle_difference(angle, expected) < 1e-6, name
