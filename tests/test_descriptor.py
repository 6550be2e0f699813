import jax
import jax.numpy as jnp
import numpy as np

from jsoft.body.rotations import aa_to_matrix, axis_rotation, matrix_to_aa
from jsoft.body.toy import toy_body
from jsoft.models import descriptor as D
from jsoft.models import pose_ae


def _motion(t=40, fps=60.0, seed=0):
    rng = np.random.default_rng(seed)
    time = np.arange(t) / fps
    theta = np.zeros((t, 7, 3), np.float32)
    theta[:, 1:, :] = 0.4 * np.sin(2 * np.pi * 1.3 * time[:, None, None] + rng.uniform(0, 6, (1, 6, 3)))
    theta[:, 0, :] = np.stack([0.1 * np.sin(3 * time), 0.8 * time, 0.05 * np.cos(2 * time)], 1)
    trans = np.stack([np.sin(time), 0.9 + 0.05 * np.sin(9 * time), 3.0 * time], 1).astype(np.float32)
    return jnp.asarray(theta), jnp.asarray(trans), fps


def test_time_derivative_exact_on_quadratics():
    fps = 60.0
    t = jnp.arange(30) / fps
    x = jnp.stack([3 * t**2 + 2 * t, -t], 1)
    v = D.time_derivative(x, fps)
    np.testing.assert_allclose(np.asarray(v[1:-1, 0]), np.asarray(6 * t[1:-1] + 2), atol=1e-4)
    np.testing.assert_allclose(np.asarray(v[:, 1]), -1.0, atol=1e-5)


def test_descriptor_invariant_to_heading_and_position():
    body = toy_body()
    theta, trans, fps = _motion()
    params = pose_ae.init(jax.random.PRNGKey(0), pose_ae.PoseAEConfig(hidden=16, mesh_pcs=8, latent=4), body, theta)
    gamma = D.descriptor(params, theta, trans, fps)
    assert gamma.shape == (40, 3 * 4 + 12)
    # Turn the whole performance by 70 degrees about the vertical and move it elsewhere.
    ry = axis_rotation("Y", jnp.asarray(1.2217))
    root = matrix_to_aa(ry @ aa_to_matrix(theta[:, 0]))
    theta2 = theta.at[:, 0].set(root)
    trans2 = trans @ ry.T + jnp.array([5.0, 0.0, -2.0])
    gamma2 = D.descriptor(params, theta2, trans2, fps)
    np.testing.assert_allclose(np.asarray(gamma2), np.asarray(gamma), atol=2e-3)
    raw = D.descriptor(params, theta, trans, fps, raw_theta=True)
    assert raw.shape == (40, 3 * 54 + 12)


def test_root_motion_velocity_in_heading_frame():
    fps = 60.0
    t = jnp.arange(20) / fps
    # Facing +X (yaw 90 deg) and walking along +X at 1.5 m/s: forward speed in the heading frame.
    theta = jnp.zeros((20, 7, 3)).at[:, 0, 1].set(jnp.pi / 2)
    trans = jnp.stack([1.5 * t, jnp.zeros_like(t), jnp.zeros_like(t)], 1)
    rm = D.root_motion(theta, trans, fps)
    np.testing.assert_allclose(np.asarray(rm[:, :3]), np.tile([0.0, 0.0, 1.5], (20, 1)), atol=1e-5)
    np.testing.assert_allclose(np.asarray(rm[:, 9:]), np.tile([0.0, 1.0, 0.0], (20, 1)), atol=1e-6)
