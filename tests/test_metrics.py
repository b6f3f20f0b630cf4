import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from avatarposer.evaluate import metrics
from avatarposer.data.motion import Motion
from avatarposer.geometry.skeleton import NEUTRAL_REST_JOINTS


def _motion(t=20, fps=60.0, seed=0):
    rng = np.random.default_rng(seed)
    poses = rng.normal(scale=0.3, size=(t, 22, 3))
    trans = np.cumsum(rng.normal(scale=0.01, size=(t, 3)), 0)
    return Motion(poses, trans, NEUTRAL_REST_JOINTS, fps, "synthetic")


def test_identical_motions_give_zero_errors():
    gt = _motion()
    m = metrics.sequence_metrics(gt, gt)
    for key in ("mpjre", "mpjre_geodesic", "mpjpe", "mpjve", "hand_pe", "upper_pe", "lower_pe", "root_pe"):
        assert m[key] == pytest.approx(0.0, abs=1e-9), key
    assert m["jitter"] == pytest.approx(m["jitter_gt"])
    assert m["jitter"] > 0


def test_constant_one_cm_offset():
    gt = _motion()
    offset = np.array([0.006, -0.008, 0.0])  # norm 1 cm
    pred = Motion(gt.poses, gt.trans + offset, gt.rest_joints, gt.fps)
    m = metrics.sequence_metrics(pred, gt)
    for key in ("mpjpe", "hand_pe", "upper_pe", "lower_pe", "root_pe"):
        assert m[key] == pytest.approx(1.0), key
    assert m["mpjve"] == pytest.approx(0.0, abs=1e-9)
    assert m["mpjre"] == pytest.approx(0.0, abs=1e-9)


def test_rotation_offset_both_ways():
    t = 8
    gt = np.zeros((t, 22, 3))
    pred = gt.copy()
    pred[:, 5] = [0.3, 0.0, 0.0]  # right knee off by 0.3 rad about x
    pred[:, 0] = [1.0, 0.0, 0.0]  # the root is not part of MPJRE
    m = metrics.rotation_metrics(pred, gt)
    # 21 joints x 3 components; one component off by 0.3 rad.
    assert m["mpjre"] == pytest.approx(math.degrees(0.3 / 63))
    assert m["mpjre_geodesic"] == pytest.approx(math.degrees(0.3 / 21))


def test_reference_mpjre_differs_from_geodesic():
    gt = np.zeros((4, 22, 3))
    pred = gt.copy()
    pred[:, 3] = [0.0, 0.0, 0.5]  # 0.5 rad about z ...
    gt[:, 3] = [0.0, 0.5, 0.0]  # ... against 0.5 rad about y
    m = metrics.rotation_metrics(pred, gt)
    assert m["mpjre"] == pytest.approx(math.degrees(1.0 / 63))
    angle = (Rotation.from_rotvec([0, 0, 0.5]).inv() * Rotation.from_rotvec([0, 0.5, 0])).magnitude()
    assert m["mpjre_geodesic"] == pytest.approx(math.degrees(angle / 21))


def test_constant_acceleration_has_zero_jerk():
    fps = 30.0
    t = np.arange(50)[:, None, None] / fps
    pos = 0.5 * np.array([1.0, -2.0, 9.81]) * t ** 2 + np.array([0.1, 0.2, 1.0]) * t + np.zeros((1, 22, 3))
    assert metrics.jitter(pos, fps) == pytest.approx(0.0, abs=1e-6)


def test_cubic_has_known_jerk():
    fps = 60.0
    c = np.array([0.0, 3.0, 4.0])  # |c| = 5
    t = np.arange(40)[:, None, None] / fps
    pos = c * t ** 3 + np.zeros((1, 22, 3))
    assert metrics.jitter(pos, fps) == pytest.approx(30.0, rel=1e-6)  # |d3/dt3| = 6|c|
    m = metrics.position_metrics(pos, np.zeros_like(pos), fps)
    assert m["jitter"] == pytest.approx(0.30)  # in 10^2 m/s^3
    assert m["jitter_gt"] == 0.0


def test_velocity_error_scales_with_fps():
    gt = np.zeros((10, 22, 3))
    pred = gt.copy()
    pred[:, :, 0] = np.arange(10)[:, None] * 0.01  # 1 cm per frame
    assert metrics.position_metrics(pred, gt, 60.0)["mpjve"] == pytest.approx(60.0)
    assert metrics.position_metrics(pred, gt, 30.0)["mpjve"] == pytest.approx(30.0)


def test_region_errors_use_their_joints():
    gt = np.zeros((5, 22, 3))
    pred = gt.copy()
    pred[:, 20, 2] = 0.02  # left wrist 2 cm off
    m = metrics.position_metrics(pred, gt, 60.0)
    assert m["hand_pe"] == pytest.approx(1.0)
    assert m["upper_pe"] == pytest.approx(2.0 / 13)
    assert m["lower_pe"] == 0.0 and m["root_pe"] == 0.0
    assert m["mpjpe"] == pytest.approx(2.0 / 22)


def test_mismatched_motions_are_rejected():
    gt = _motion(t=10)
    with pytest.raises(ValueError, match="frames"):
        metrics.sequence_metrics(gt.slice(0, 8), gt)
    with pytest.raises(ValueError, match="fps"):
        metrics.sequence_metrics(Motion(gt.poses, gt.trans, gt.rest_joints, 30.0), gt)
    with pytest.raises(ValueError, match="at least 4 frames"):
        metrics.sequence_metrics(gt.slice(0, 3), gt.slice(0, 3))


def test_aggregate_and_table():
    agg = metrics.aggregate([{"mpjpe": 1.0, "jitter": 2.0}, {"mpjpe": 3.0, "jitter": 4.0}])
    assert agg == {"mpjpe": 2.0, "jitter": 3.0, "sequences": 2}
    table = metrics.markdown_table({"KNN": agg, "GT": {"jitter": 0.5}}, extra_columns=("ms_per_frame",))
    lines = table.splitlines()
    assert lines[0].startswith("| Method | MPJRE [deg] | MPJPE [cm] | MPJVE [cm/s] | Jitter [10^2 m/s^3] | H-PE [cm]")
    assert lines[0].endswith("| ms_per_frame |")
    assert lines[2] == "| KNN | - | 2.00 | - | 3.00 | - | - | - | - | - |"
    assert lines[3].startswith("| GT | - | - | - | 0.50 |")
    with pytest.raises(ValueError):
        metrics.aggregate([])


def test_aggregate_skips_nan_and_missing():
    agg = metrics.aggregate([{"a": 1.0, "b": float("nan"), "name": "x"}, {"a": 3.0, "b": 2.0, "c": float("nan")}])
    assert agg["a"] == 2.0 and agg["b"] == 2.0 and math.isnan(agg["c"]) and "name" not in agg
