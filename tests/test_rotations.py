import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from avatarposer.geometry import rotations as R

DTYPES = (torch.float32, torch.float64)


def _random_axis_angle(shape, seed=0, max_angle=np.pi - 1e-3):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=(*shape, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    return axis * rng.uniform(0, max_angle, size=(*shape, 1))


def _tol(dtype):
    return {"atol": 2e-5, "rtol": 1e-5} if dtype == torch.float32 else {"atol": 1e-10, "rtol": 1e-10}


@pytest.mark.parametrize("dtype", DTYPES)
def test_torch_round_trips_with_batch_shapes(dtype):
    aa = torch.as_tensor(_random_axis_angle((2, 3, 4)), dtype=dtype)
    m = R.axis_angle_to_matrix(aa)
    assert m.shape == (2, 3, 4, 3, 3) and m.dtype == dtype
    torch.testing.assert_close(m @ m.transpose(-1, -2), torch.eye(3, dtype=dtype).expand_as(m), **_tol(dtype))
    torch.testing.assert_close(R.matrix_to_axis_angle(m), aa, **{k: 10 * v for k, v in _tol(dtype).items()})
    q = R.matrix_to_quaternion(m)
    assert q.shape == (2, 3, 4, 4) and (q[..., 0] >= 0).all()
    torch.testing.assert_close(R.quaternion_to_matrix(q), m, **_tol(dtype))
    torch.testing.assert_close(R.quaternion_to_axis_angle(R.axis_angle_to_quaternion(aa)), aa, **_tol(dtype))
    six = R.matrix_to_rot6d(m)
    assert six.shape == (2, 3, 4, 6)
    torch.testing.assert_close(R.rot6d_to_matrix(six), m, **_tol(dtype))
    torch.testing.assert_close(R.rot6d_to_axis_angle(R.axis_angle_to_rot6d(aa)), aa,
                               **{k: 10 * v for k, v in _tol(dtype).items()})


def test_numpy_agrees_with_torch_and_scipy():
    aa = _random_axis_angle((5, 7), seed=1)
    m_np = R.axis_angle_to_matrix_np(aa)
    np.testing.assert_allclose(R.axis_angle_to_matrix(torch.as_tensor(aa)).numpy(), m_np, atol=1e-12)
    np.testing.assert_allclose(m_np, Rotation.from_rotvec(aa.reshape(-1, 3)).as_matrix().reshape(5, 7, 3, 3))
    np.testing.assert_allclose(R.matrix_to_axis_angle_np(m_np), aa, atol=1e-10)
    q_np = R.matrix_to_quaternion_np(m_np)
    np.testing.assert_allclose(R.matrix_to_quaternion(torch.as_tensor(m_np)).numpy(), q_np, atol=1e-10)
    np.testing.assert_allclose(R.axis_angle_to_quaternion_np(aa), q_np, atol=1e-12)
    np.testing.assert_allclose(R.quaternion_to_matrix_np(q_np), m_np, atol=1e-12)
    np.testing.assert_allclose(R.quaternion_to_axis_angle_np(q_np), aa, atol=1e-10)
    np.testing.assert_allclose(R.rot6d_to_matrix_np(R.matrix_to_rot6d_np(m_np)), m_np, atol=1e-12)


def test_conventions_wxyz_and_6d_columns():
    quarter_z = np.array([0.0, 0.0, np.pi / 2])
    np.testing.assert_allclose(R.axis_angle_to_quaternion_np(quarter_z), [np.sqrt(0.5), 0, 0, np.sqrt(0.5)], atol=1e-12)
    np.testing.assert_array_equal(R.quat_wxyz_to_xyzw(np.array([1, 2, 3, 4])), [2, 3, 4, 1])
    np.testing.assert_array_equal(R.quat_xyzw_to_wxyz(np.array([2, 3, 4, 1])), [1, 2, 3, 4])
    m = R.axis_angle_to_matrix_np(quarter_z)
    np.testing.assert_allclose(m @ [1.0, 0, 0], [0, 1, 0], atol=1e-12)  # acts on column vectors
    np.testing.assert_allclose(R.matrix_to_rot6d_np(m), [*m[:, 0], *m[:, 1]])  # columns, not rows
    np.testing.assert_allclose(R.matrix_to_rot6d_np(np.eye(3)), [1, 0, 0, 0, 1, 0])


def test_rot6d_gram_schmidt_projects_non_orthogonal_input():
    six = torch.tensor([2.0, 0.0, 0.0, 1.0, 3.0, 0.0], dtype=torch.float64)  # scaled, skewed columns
    torch.testing.assert_close(R.rot6d_to_matrix(six), torch.eye(3, dtype=torch.float64))


@pytest.mark.parametrize("dtype", DTYPES)
def test_finite_gradients_at_and_near_zero_angle(dtype):
    for angle in (0.0, 1e-9, 1e-5, 1e-3):
        aa = torch.tensor([angle, -angle / 2, angle / 3], dtype=dtype, requires_grad=True)
        for f in (R.axis_angle_to_matrix, R.axis_angle_to_quaternion, R.axis_angle_to_rot6d,
                  lambda x: R.quaternion_to_axis_angle(R.axis_angle_to_quaternion(x)),
                  lambda x: R.matrix_to_axis_angle(R.axis_angle_to_matrix(x))):
            (grad,) = torch.autograd.grad(f(aa).sum(), aa)
            assert torch.isfinite(grad).all(), (f, angle, dtype)
        # d(R(aa))/d(aa) at zero is the skew map: d R[2,1]/d x = 1
        (g,) = torch.autograd.grad(R.axis_angle_to_matrix(aa)[2, 1], aa)
        torch.testing.assert_close(g, torch.tensor([1.0, 0.0, 0.0], dtype=dtype), atol=1e-3, rtol=0)
    eye = torch.eye(3, dtype=dtype).requires_grad_(True)
    for f in (R.matrix_to_quaternion, R.rot6d_to_matrix):
        x = eye if f is R.matrix_to_quaternion else R.matrix_to_rot6d(eye)
        (grad,) = torch.autograd.grad(f(x).sum(), eye)
        assert torch.isfinite(grad).all()


def test_angles_near_pi_and_geodesic():
    aa = np.array([[0.0, 0.0, np.pi - 1e-6], [np.pi - 1e-4, 0.0, 0.0]])
    m = torch.as_tensor(R.axis_angle_to_matrix_np(aa))
    back = R.matrix_to_axis_angle(m)
    torch.testing.assert_close(R.axis_angle_to_matrix(back), m, atol=1e-6, rtol=0)
    angle = R.geodesic_angle(torch.eye(3, dtype=torch.float64), R.axis_angle_to_matrix(torch.tensor([0.0, 0.3, 0.0],
                                                                                                    dtype=torch.float64)))
    assert float(angle) == pytest.approx(0.3, abs=1e-6)
    same = R.geodesic_angle(m, m)
    assert torch.isfinite(same).all() and (same < 1e-3).all()


def test_quaternion_product_and_conjugate_compose_rotations_like_scipy():
    a, b = Rotation.random(20, random_state=3), Rotation.random(20, random_state=4)
    qa, qb = R.quat_xyzw_to_wxyz(a.as_quat()), R.quat_xyzw_to_wxyz(b.as_quat())
    np.testing.assert_allclose(R.quaternion_to_matrix_np(R.quaternion_multiply_np(qa, qb)), (a * b).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(R.quaternion_to_matrix_np(R.quaternion_conjugate_np(qa)), a.inv().as_matrix(), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(R.quaternion_multiply_np(2 * qa, qb), axis=-1), 2.0)  # |a b| = |a| |b|
