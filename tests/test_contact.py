"""Tests of avatarposer.data.contact: the feet's causal floor contact."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from avatarposer.data.contact import ContactRule, FloorContact, apply_floor_contact, contact_mask, lowest_soles
from avatarposer.geometry.fk import forward_kinematics_np
from avatarposer.geometry.ik import LEGS
from avatarposer.geometry.skeleton import NEUTRAL_REST_JOINTS
from avatarposer.data.synthetic import synthetic_motion

LEG_JOINTS = [*LEGS.upper, *LEGS.middle, *LEGS.end]


def _soles(local, trans):
    pos, rot = forward_kinematics_np(local, trans, NEUTRAL_REST_JOINTS)
    return lowest_soles(pos, rot, NEUTRAL_REST_JOINTS)


def _standing(frames=60):
    m = synthetic_motion("reach", seconds=frames / 60, seed=0)
    return m.local_rotmats(), m.trans.copy(), np.arange(m.num_frames) / m.fps


def test_sunken_feet_come_up_by_bending_the_legs_not_by_moving_the_head():
    """The network lowered the whole body 8 cm: the knees bend, the pelvis stays where the head put it."""
    local, trans, times = _standing()
    trans[:, 2] -= 0.08
    assert _soles(local, trans)[..., 2].min() < -0.05
    out_local, out_trans = apply_floor_contact(local, trans, NEUTRAL_REST_JOINTS, times)
    soles = _soles(out_local, out_trans)[..., 2]
    assert soles.min() > -1e-3 and np.percentile(soles.min(1), 50) < 0.005  # on the floor, not above it
    np.testing.assert_array_equal(out_trans, trans)  # within the legs' reach: no lift
    others = [j for j in range(22) if j not in LEG_JOINTS]
    np.testing.assert_array_equal(out_local[:, others], local[:, others])  # only the legs turn
    assert not np.allclose(out_local[:, list(LEGS.middle)], local[:, list(LEGS.middle)])  # the knees bent


def test_out_of_reach_the_body_is_lifted():
    local, trans, times = _standing(10)
    trans[:, 2] -= 1.0  # the pelvis under the floor: no leg reaches that far up
    out_local, out_trans = apply_floor_contact(local, trans, NEUTRAL_REST_JOINTS, times)
    assert _soles(out_local, out_trans)[..., 2].min() > -1e-3
    assert (out_trans[:, 2] > trans[:, 2] + 0.1).all()


def test_a_planted_foot_stays_planted_while_the_network_lets_it_slide():
    local, trans, times = _standing(60)
    slide = np.linspace(0.0, 0.015, len(times))  # 1.5 cm in 1 s: a skating network foot
    trans[:, 0] += slide
    out_local, out_trans = apply_floor_contact(local, trans, NEUTRAL_REST_JOINTS, times)
    ankles = forward_kinematics_np(out_local, out_trans, NEUTRAL_REST_JOINTS)[0][:, list(LEGS.end)]
    assert np.ptp(ankles[5:, :, 0], axis=0).max() < 0.002  # held, where the input slid 1.5 cm
    raw = forward_kinematics_np(local, trans, NEUTRAL_REST_JOINTS)[0][:, list(LEGS.end)]
    assert np.ptp(raw[5:, :, 0], axis=0).min() > 0.012


def test_a_planted_foot_is_released_when_the_network_steps_away_slowly():
    local, trans, times = _standing(60)
    trans[:, 0] += np.linspace(0.0, 0.10, len(times))  # 10 cm at 0.1 m/s: slower than any speed threshold
    out_local, out_trans = apply_floor_contact(local, trans, NEUTRAL_REST_JOINTS, times)
    ankles = forward_kinematics_np(out_local, out_trans, NEUTRAL_REST_JOINTS)[0][:, list(LEGS.end)]
    assert np.ptp(ankles[:, :, 0], axis=0).min() > 0.07  # it followed (release_distance), not left behind


def test_a_lifted_foot_is_released_and_blends_back():
    local, trans, times = _standing(90)
    contact = FloorContact(NEUTRAL_REST_JOINTS)
    shown = []
    for t in range(len(times)):
        tr = trans[t] + [0.0005 * t if t < 30 else 0.015, 0.0, 0.0]  # slides 1.5 cm, then stays
        lift = [0.0, 0.0, 0.2 * min(max(t - 29, 0) / 5, 1.0)]  # then the whole body jumps 20 cm up in 0.08 s
        out_local, out_trans = contact(local[t], tr + lift, 1 / 60)
        shown.append(forward_kinematics_np(out_local, out_trans, NEUTRAL_REST_JOINTS)[0][7])
        if t == 29:
            assert contact.planted.all()
    assert not contact.planted.any()
    raw = forward_kinematics_np(local[-1], trans[-1] + [0.015, 0, 0.2], NEUTRAL_REST_JOINTS)[0][7]
    np.testing.assert_allclose(shown[-1], raw, atol=1e-3)  # back on the network's foot
    steps = np.linalg.norm(np.diff(np.array(shown)[:, :2], axis=0), axis=-1)
    assert steps.max() < 0.008  # no pop: the 1.5 cm are made up over several frames


def test_contact_rule_checks_its_fields():
    with pytest.raises(ValueError, match="plant_height"):
        ContactRule(plant_height=float("nan"))
    with pytest.raises(ValueError, match="release thresholds"):
        ContactRule(plant_height=0.1, release_height=0.05)


def test_apply_floor_contact_checks_shapes():
    with pytest.raises(ValueError, match=r"local \(T,22,3,3\)"):
        apply_floor_contact(np.zeros((3, 22, 3)), np.zeros((3, 3)), NEUTRAL_REST_JOINTS, np.arange(3))


def test_contact_mask_hysteresis_minimum_and_speed_axis():
    """One rule for every caller: hysteresis holds a foot between the plant and release bands, runs shorter
    than ``min_seconds`` are dropped, and ``speed_axis`` picks the horizontal or the vertical speed."""
    rule = ContactRule(plant_height=0.03, plant_speed=1.0, release_height=0.04, release_speed=1.5, min_seconds=0.1)
    times = np.arange(12) / 60.0
    height = np.array([0.05, 0.02, 0.035, 0.035, 0.035, 0.035, 0.035, 0.035, 0.035, 0.045, 0.035, 0.02])[:, None]
    speed = np.zeros_like(height)
    mask = contact_mask(height, speed, rule, times)[:, 0]
    # planted at frame 1, held at 3.5 cm (inside the band) until 4.5 cm; frame 11 alone is shorter than 0.1 s
    assert mask.tolist() == [False] + [True] * 8 + [False] * 3
    no_hysteresis = dataclasses.replace(rule, release_height=0.03, release_speed=1.0, min_seconds=0.0)
    assert contact_mask(height, speed, no_hysteresis)[:, 0].tolist() == (height[:, 0] < 0.03).tolist()
    velocity = np.array([[0.3, 0.4, 2.0]])
    assert rule.speed(velocity)[0] == pytest.approx(0.5)
    assert dataclasses.replace(rule, speed_axis="vertical").speed(velocity)[0] == pytest.approx(2.0)
    with pytest.raises(ValueError, match="speed_axis"):
        ContactRule(speed_axis="sideways")
    with pytest.raises(ValueError, match="times"):
        contact_mask(height, speed, rule)
