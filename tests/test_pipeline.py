"""Tests of avatarposer.runtime.pipeline: tracker input alone, any rate, a user of unknown size."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from avatarposer.demo import headset_log
from avatarposer.data.contact import lowest_soles
from avatarposer.headset.features import TrackerSignals, load_tracker_log, save_tracker_log
from avatarposer.evaluate.metrics import sequence_metrics
from avatarposer.learn.checkpoint import load_checkpoint
from avatarposer.data.motion import Motion
from avatarposer.runtime.pipeline import predict_from_trackers
from avatarposer.headset.resample import motion_at_times
from avatarposer.geometry.skeleton import NEUTRAL_REST_JOINTS
from avatarposer.data.synthetic import reproportion_motion, synthetic_motion


@pytest.fixture(scope="module")
def predictor():
    return load_checkpoint("default")


def _toe_p10(motion: Motion) -> float:
    return float(np.percentile(motion.forward_kinematics()[0][:, [10, 11], 2], 10))


def _through_csv(signals: TrackerSignals, tmp_path) -> TrackerSignals:
    save_tracker_log(signals, tmp_path / "log.csv")
    return load_tracker_log(tmp_path / "log.csv")


@pytest.mark.parametrize("height_scale", [0.9, 1.17])  # performers of about 1.50 and 1.95 m
def test_synthetic_performers_are_sized_and_stand_on_the_floor(predictor, height_scale, tmp_path):
    base = synthetic_motion("reach", seconds=4, seed=1)
    gt = reproportion_motion(base, height_scale)
    log = _through_csv(headset_log(gt, 90.0), tmp_path)
    result = predict_from_trackers(predictor, log)
    true_head = gt.forward_kinematics()[0][0, 15, 2]
    assert result.calibration.head_height == pytest.approx(true_head, abs=0.03)
    # The avatar is the training body scaled to the user: its head-to-toe span matches the performer's.
    span = lambda rest: rest[15, 1] - rest[[10, 11], 1].min()  # noqa: E731
    assert span(result.calibration.rest_joints) == pytest.approx(span(gt.rest_joints), rel=0.04)
    # Neither floating nor sinking: the feet stand on the floor (floor contact), where the synthetic
    # performer's soles hover 2 cm above it, and no sole goes under it.
    soles = lowest_soles(*result.motion.forward_kinematics(), result.motion.rest_joints)[..., 2]
    assert abs(np.percentile(soles.min(1), 10)) < 0.005 and soles.min() > -0.0005


def test_prediction_comes_back_at_the_log_timestamps_with_the_trackers_met(predictor, tmp_path):
    gt = synthetic_motion("walk", seconds=3, seed=2)
    signals = headset_log(gt, 72.0)
    jitter = np.random.default_rng(0).uniform(-0.002, 0.002, len(signals.times))
    signals = dataclasses.replace(signals, times=signals.times + jitter)
    result = predict_from_trackers(predictor, _through_csv(signals, tmp_path))
    assert result.motion.num_frames == len(signals.times)
    np.testing.assert_allclose(result.times, signals.times, atol=1e-9)
    pos = result.motion.forward_kinematics()[0]
    np.testing.assert_allclose(pos[:, 15], signals.positions[:, 0], atol=1e-4)  # the root follows the headset
    assert np.abs(pos[:, [20, 21]] - signals.positions[:, 1:]).max() < 1e-3  # hands on the controllers
    assert result.motion_60hz.fps == 60.0


def test_a_real_clip_on_a_taller_body_from_its_csv_alone(predictor, bandai_bvh_dir, tmp_path):
    """Real mocap re-posed on a body 12 % taller with longer legs: the calibrated tracker-only
    prediction is far better than posing the log on the neutral skeleton, and stands on the floor."""
    from avatarposer.data.retarget import retarget_bvh

    clip = retarget_bvh(next(bandai_bvh_dir.glob("*_walk_normal_001.bvh")), fps=60)
    gt = reproportion_motion(clip, 1.12, legs=1.05, arms=0.95)
    result = predict_from_trackers(predictor, _through_csv(headset_log(gt, 90.0), tmp_path))
    gt_at_log = motion_at_times(gt, result.times)
    calibrated = sequence_metrics(result.motion, gt_at_log)["mpjpe"]
    neutral = sequence_metrics(predictor.predict_motion(TrackerSignals.from_motion(gt), NEUTRAL_REST_JOINTS), gt)["mpjpe"]
    assert calibrated < 0.5 * neutral, (calibrated, neutral)
    assert abs(_toe_p10(result.motion) - _toe_p10(gt_at_log)) < 0.02
    assert result.calibration.body_scale == pytest.approx(1.12 * (1.0 + 0.05 * 0.55), rel=0.05)


def test_a_given_calibration_is_used_as_is(predictor, tmp_path):
    from avatarposer.headset.calibration import calibrate, scale_arms

    gt = synthetic_motion("crouch", seconds=3, seed=3)
    standing = synthetic_motion("reach", seconds=2, seed=3)
    cal = calibrate(TrackerSignals.from_motion(standing), predictor.training_rest_joints, require_still=False,
                    template_head_height=predictor.training_head_height)
    result = predict_from_trackers(predictor, headset_log(gt, 60.0), cal)
    arms = [16, 17, 18, 19, 20, 21]
    others = [j for j in range(22) if j not in arms]
    np.testing.assert_array_equal(result.calibration.rest_joints[others], cal.rest_joints[others])
    # No T-pose measured the arm span: the arms are fitted to the prediction (calibration.fit_body), the
    # size is the file's.
    fitted = result.calibration.residuals["fit_arms"]
    np.testing.assert_allclose(result.calibration.rest_joints, scale_arms(cal.rest_joints, fitted), atol=1e-12)
    assert "fit_scale" not in result.calibration.residuals
    assert result.calibration.body_scale == cal.body_scale


def _chain(rest, chains) -> float:
    return float(np.mean([np.linalg.norm(rest[a] - rest[b]) + np.linalg.norm(rest[b] - rest[c]) for a, b, c in chains]))


def test_a_stooped_real_performer_on_a_taller_body_is_refitted(predictor, bandai_bvh_dir, tmp_path):
    """The exhausted style stands stooped (head at 0.96 of its rest height, not 0.982), here on the README's
    12 % taller body (legs x1.05, arms x0.95), from its CSV alone. Calibration from the log makes the body
    2 % short and the arms 7 % long; refitted to the network's poses (soles on the floor, straight arms),
    the head-to-sole span is within 1 %, the legs are measurably closer and the arms within 2.5 %; the
    MPJPE is within 1.15x the true skeleton's."""
    from avatarposer.headset.calibration import calibrate, rest_head_height
    from avatarposer.evaluate.ground_truth import true_body_scale
    from avatarposer.data.retarget import retarget_bvh

    clip = retarget_bvh(next(bandai_bvh_dir.glob("*_raise-up-right-hand_exhausted_001.bvh")), fps=60)
    gt = reproportion_motion(clip, 1.12, legs=1.05, arms=0.95)
    log = _through_csv(headset_log(gt, 90.0), tmp_path)
    result = predict_from_trackers(predictor, log)
    before = calibrate(log, predictor.training_rest_joints, require_still=False,
                       template_head_height=predictor.training_head_height)  # the calibration alone
    true, old, new = gt.rest_joints, before.rest_joints, result.calibration.rest_joints
    error = lambda rest, f: abs(f(rest) / f(true) - 1)  # noqa: E731
    span, legs = rest_head_height, lambda r: _chain(r, ((1, 4, 7), (2, 5, 8)))  # noqa: E731
    arms = lambda r: _chain(r, ((16, 18, 20), (17, 19, 21)))  # noqa: E731
    assert error(old, span) > 0.015 and error(new, span) < 0.01
    assert error(new, legs) < error(old, legs) - 0.01
    assert error(old, arms) > 0.05 and error(new, arms) < 0.025
    tracker_only = sequence_metrics(result.motion, motion_at_times(gt, result.times))["mpjpe"]
    reference = sequence_metrics(predictor.predict_motion(TrackerSignals.from_motion(gt), true,
                                                          body_scale=true_body_scale(predictor, true)), gt)["mpjpe"]
    assert tracker_only < 1.15 * reference, (tracker_only, reference)


def test_predict_motion_refuses_uneven_or_lost_frames(predictor):
    signals = headset_log(synthetic_motion("walk", seconds=1), 60.0)
    uneven = dataclasses.replace(signals, times=signals.times + np.linspace(0, 0.01, len(signals.times)) ** 2)
    with pytest.raises(ValueError, match="uneven timestamps; resample first"):
        predictor.predict_motion(uneven, NEUTRAL_REST_JOINTS)
