import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from avatarposer.geometry.splines import MIN_SPLINE_SAMPLES, interpolate_positions, interpolate_rotations, locate, slerp

DELTA = 1e-5  # [s] finite-difference step around a knot


def _knots(n=12, seed=0):
    """(n,) uneven knot times [s] (steps 25-50 ms), (n,3) positions [m] and (n,) rotations, all random."""
    rng = np.random.default_rng(seed)
    t = np.r_[0.0, np.cumsum(rng.uniform(0.025, 0.05, n - 1))]
    return t, rng.normal(0, 0.1, (n, 3)), Rotation.from_rotvec(rng.normal(0, 0.6, (n, 3)))


def _linear_slerp(t, values, rotations, out_t):
    i, w = locate(t, out_t)
    return values[i] + w[:, None] * (values[i + 1] - values[i]), slerp(rotations[i], rotations[i + 1], w)


def _around(t, k):
    """Five times t_k + (-2..2) * DELTA around knot k."""
    return t[k] + DELTA * np.arange(-2, 3)


def _acceleration(p):
    """One-sided second differences before and after the middle of five samples, and the central one [units/s^2]."""
    before = (p[0] - 2 * p[1] + p[2]) / DELTA ** 2
    after = (p[2] - 2 * p[3] + p[4]) / DELTA ** 2
    return before, after, (p[1] - 2 * p[2] + p[3]) / DELTA ** 2


def _angular_acceleration(r):
    """Same for rotations: body angular rates of the four steps, then their one-sided and central changes [rad/s^2]."""
    omega = [(r[i].inv() * r[i + 1]).as_rotvec() / DELTA for i in range(4)]
    return (omega[1] - omega[0]) / DELTA, (omega[3] - omega[2]) / DELTA, (omega[2] - omega[1]) / DELTA


def test_exact_at_the_knots():
    t, p, r = _knots()
    np.testing.assert_allclose(interpolate_positions(t, p, t), p, rtol=0, atol=1e-12)
    np.testing.assert_allclose(interpolate_rotations(t, r, t).as_matrix(), r.as_matrix(), rtol=0, atol=1e-9)
    joints = np.stack([p, 2 * p, -p], 1)  # (T,3,3): any trailing shape
    np.testing.assert_allclose(interpolate_positions(t, joints, t[3:5]), joints[3:5], rtol=0, atol=1e-12)


def test_c2_across_knots_unlike_linear_and_slerp():
    t, p, r = _knots()
    scale_p = np.abs(np.diff(p, 2, axis=0)).max() / np.diff(t).min() ** 2  # a typical acceleration of these knots
    for k in range(2, len(t) - 2):  # interior knots
        times = _around(t, k)
        before, after, _ = _acceleration(interpolate_positions(t, p, times))
        assert np.abs(after - before).max() < 1e-2 * scale_p, k  # continuous acceleration
        rot_before, rot_after, _ = _angular_acceleration(interpolate_rotations(t, r, times))
        assert np.abs(rot_after - rot_before).max() < 1e-2 * np.abs(rot_before).max() + 1e-3, k

        lin, sl = _linear_slerp(t, p, r, times)
        central = _acceleration(lin)[2]
        assert np.abs(central).max() > 10 * scale_p  # a kink: the central second difference grows as 1 / DELTA
        assert np.abs(_angular_acceleration(sl)[2]).max() > 10 * np.abs(rot_before).max()


def test_dense_second_differences_stay_bounded():
    """C2: the peak second difference of a dense resample does not grow as the step shrinks (a kink's does, as 1/h)."""
    t, p, r = _knots(seed=1)

    def peak(rate, interpolate):
        out_t = np.arange(0.0, t[-1], 1 / rate)
        return np.abs(np.diff(interpolate(out_t), 2, axis=0)).max() * rate ** 2

    spline = [peak(rate, lambda s: interpolate_positions(t, p, s)) for rate in (2000, 8000)]
    linear = [peak(rate, lambda s: _linear_slerp(t, p, r, s)[0]) for rate in (2000, 8000)]
    assert spline[1] == pytest.approx(spline[0], rel=0.05)
    assert linear[1] > 3.5 * linear[0] and linear[0] > 10 * spline[0]


@pytest.mark.parametrize("count", [2, 3])
def test_fewer_than_four_samples_fall_back_to_linear_and_slerp(count):
    assert count < MIN_SPLINE_SAMPLES
    t = np.array([0.0, 0.1, 0.3])[:count]
    p = np.array([[0.0, 0, 0], [1.0, 2, 0], [1.5, 2, 4]])[:count]
    r = Rotation.from_rotvec(np.array([[0, 0, 0], [0, 0, 1.0], [0, 0, 1.5]])[:count])
    out_t = np.array([0.05, 0.2])[:count - 1]
    np.testing.assert_allclose(interpolate_positions(t, p, out_t), [[0.5, 1, 0], [1.25, 2, 2]][:count - 1], atol=1e-12)
    np.testing.assert_allclose(interpolate_rotations(t, r, out_t).as_rotvec(), [[0, 0, 0.5], [0, 0, 1.25]][:count - 1],
                               atol=1e-12)


def test_slerp_takes_the_short_way():
    r0, r1 = Rotation.from_rotvec([[0, 0, np.pi - 0.1]]), Rotation.from_rotvec([[0, 0, -(np.pi - 0.1)]])
    mid = slerp(r0, r1, np.array([0.5]))
    assert abs(mid.magnitude()[0] - np.pi) < 1e-9  # through pi, not through 0


def test_true_runs_are_the_half_open_ranges_of_true():
    from avatarposer.geometry.splines import true_runs

    assert true_runs(np.array([True, True, False, True, False, False, True])) == [(0, 2), (3, 4), (6, 7)]
    assert true_runs(np.zeros(4, bool)) == [] and true_runs(np.ones(3, bool)) == [(0, 3)]
