import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jsoft.body import rotations as R


def _random_aa(rng, n, max_angle=np.pi):
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return (axis * rng.uniform(0, max_angle, size=(n, 1))).astype(np.float32)


def test_aa_matrix_matches_scipy_and_round_trips():
    rng = np.random.default_rng(0)
    aa = _random_aa(rng, 200, np.pi - 1e-3)
    m = np.asarray(R.aa_to_matrix(jnp.asarray(aa)))
    np.testing.assert_allclose(m, Rotation.from_rotvec(aa).as_matrix(), atol=2e-6)
    np.testing.assert_allclose(np.asarray(R.matrix_to_aa(jnp.asarray(m))), aa, atol=2e-4)


@pytest.mark.parametrize("angle", [0.0, 1e-8, 1e-5, 1e-3])
def test_near_zero_exact_and_finite_gradient(angle):
    aa = jnp.array([angle, -0.5 * angle, 0.25 * angle], jnp.float32)
    m = R.aa_to_matrix(aa)
    np.testing.assert_allclose(np.asarray(m), Rotation.from_rotvec(np.asarray(aa, np.float64)).as_matrix(), atol=1e-7)
    g = jax.grad(lambda a: jnp.sum(R.aa_to_matrix(a) * jnp.arange(9.0).reshape(3, 3)))(aa)
    assert np.all(np.isfinite(np.asarray(g)))
    g2 = jax.grad(lambda a: jnp.sum(R.matrix_to_aa(R.aa_to_matrix(a)) ** 2))(aa + 1e-7)
    assert np.all(np.isfinite(np.asarray(g2)))
    # At angle 0 the derivative of R w.r.t. aa is the skew generator: d R / d aa_x = [e_x]_x.
    jac = jax.jacfwd(R.aa_to_matrix)(jnp.zeros(3))
    np.testing.assert_allclose(np.asarray(jac[..., 0]), np.array([[0, 0, 0], [0, 0, -1], [0, 1, 0]]), atol=1e-7)


@pytest.mark.parametrize("eps", [1e-2, 1e-4, 0.0])
def test_near_pi_round_trip(eps):
    rng = np.random.default_rng(1)
    axis = rng.normal(size=(50, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    aa = (axis * (np.pi - eps)).astype(np.float32)
    m = R.aa_to_matrix(jnp.asarray(aa))
    back = R.aa_to_matrix(R.matrix_to_aa(m))
    np.testing.assert_allclose(np.asarray(back), np.asarray(m), atol=5e-5)
    # The angle itself is recovered (the axis may flip sign exactly at pi).
    np.testing.assert_allclose(np.linalg.norm(np.asarray(R.matrix_to_aa(m)), axis=1), np.pi - eps, atol=2e-4)


@pytest.mark.parametrize("order", R.EULER_ORDERS)
def test_euler_all_orders_against_scipy(order):
    rng = np.random.default_rng(2)
    ang = rng.uniform(-1.4, 1.4, size=(100, 3)).astype(np.float32)
    m = np.asarray(R.euler_to_matrix(jnp.asarray(ang), order))
    # Upper-case scipy sequences are intrinsic rotations: R = R_a R_b R_c, the BVH convention.
    np.testing.assert_allclose(m, Rotation.from_euler(order, ang).as_matrix(), atol=2e-6)
    np.testing.assert_allclose(np.asarray(R.matrix_to_euler(jnp.asarray(m), order)), ang, atol=2e-4)


def test_bvh_zyx_is_product_of_elementary_rotations():
    z, y, x = 0.3, -0.7, 1.1
    m = R.euler_to_matrix(jnp.array([z, y, x]), "ZYX")
    expected = R.axis_rotation("Z", z) @ R.axis_rotation("Y", y) @ R.axis_rotation("X", x)
    np.testing.assert_allclose(np.asarray(m), np.asarray(expected), atol=1e-6)
    with pytest.raises(ValueError, match="Euler order"):
        R.euler_to_matrix(jnp.zeros(3), "XXY")


def test_sixd_and_quaternions_round_trip():
    rng = np.random.default_rng(3)
    m = R.aa_to_matrix(jnp.asarray(_random_aa(rng, 100)))
    np.testing.assert_allclose(np.asarray(R.sixd_to_matrix(R.matrix_to_6d(m))), np.asarray(m), atol=1e-5)
    q = R.matrix_to_quat(m)
    np.testing.assert_allclose(np.asarray(R.quat_to_matrix(q)), np.asarray(m), atol=1e-5)
    np.testing.assert_allclose(np.asarray(R.aa_to_quat(R.quat_to_aa(q))), np.asarray(q), atol=1e-5)


def test_slerp_midpoint_is_half_angle():
    q0 = R.aa_to_quat(jnp.zeros(3))
    q1 = R.aa_to_quat(jnp.array([0.0, 1.2, 0.0]))
    mid = R.quat_to_aa(R.quat_slerp(q0, q1, jnp.asarray(0.5)))
    np.testing.assert_allclose(np.asarray(mid), [0.0, 0.6, 0.0], atol=1e-6)
