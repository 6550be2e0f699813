import jax
import jax.numpy as jnp
import numpy as np

from jsoft.body.toy import toy_body
from jsoft.models import pose_ae
from jsoft.train import TrainConfig, fit

CFG = pose_ae.PoseAEConfig(latent=4, hidden=32, residual_units=1, mesh_pcs=16)


def _poses(n=256, seed=0):
    rng = np.random.default_rng(seed)
    theta = np.zeros((n, 7, 3), np.float32)
    # Two underlying factors (like "raise leg", "bend spine") plus small independent noise.
    f = rng.uniform(-1, 1, size=(n, 2))
    theta[:, 3, 0] = 0.8 * f[:, 0]
    theta[:, 4, 0] = -0.6 * np.abs(f[:, 0])
    theta[:, 1, 2] = 0.5 * f[:, 1]
    theta[:, 0] = rng.normal(size=(n, 3))  # root: must be ignored
    theta[:, 1:] += rng.normal(size=(n, 6, 3)) * 0.02
    return theta


def test_shapes_determinism_and_root_ignored():
    body = toy_body()
    theta = _poses()
    a = pose_ae.init(jax.random.key(0), CFG, body, theta)
    b = pose_ae.init(jax.random.key(0), CFG, body, theta)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    z = pose_ae.encode_pose(a, jnp.asarray(theta))
    assert z.shape == (256, 4)
    spun = jnp.asarray(theta).at[:, 0].set(0.0)
    np.testing.assert_allclose(np.asarray(pose_ae.encode_pose(a, spun)), np.asarray(z), atol=1e-6)
    assert pose_ae.decode_mesh(a, z).shape == (256, body.num_vertices, 3)
    assert pose_ae.latent_size(a) == CFG.latent and pose_ae.num_joints(a) == body.num_joints


def test_mesh_basis_is_exact_for_the_vertex_loss():
    body = toy_body()
    theta = jnp.asarray(_poses(64))
    params = pose_ae.init(jax.random.key(1), pose_ae.PoseAEConfig(latent=4, hidden=8, mesh_pcs=40), body, theta)
    meshes = pose_ae.mesh_at_mean_shape(body, theta)
    # Poses driven by 2 factors + noise: 40 PCs reproduce the training meshes almost exactly.
    rec = pose_ae.from_coefficients(params, pose_ae.to_coefficients(params, meshes))
    assert float(jnp.max(jnp.abs(rec - meshes))) < 1e-4


def test_loss_decreases_and_beats_the_mean_pose(tmp_path):
    body = toy_body()
    theta = _poses(512)
    params = pose_ae.init(jax.random.key(2), CFG, body, theta)
    t = jnp.asarray(theta, jnp.float32)
    data = {"feat": pose_ae.pose_input(t), "coef": pose_ae.to_coefficients(params, pose_ae.mesh_at_mean_shape(body, t))}
    before = pose_ae.mesh_error_mm(params, body, jnp.asarray(theta[:128]))
    params, hist = fit(pose_ae.loss, params, {k: np.asarray(v) for k, v in data.items()},
                       TrainConfig(epochs=30, batch_size=64, learning_rate=3e-3), progress=False)
    assert hist["loss"][-1] < 0.3 * hist["loss"][0]
    after = float(pose_ae.mesh_error_mm(params, body, jnp.asarray(theta[:128])))
    mean_mesh = pose_ae.mesh_at_mean_shape(body, jnp.asarray(theta[:128])).mean(0)
    baseline = 1000 * float(jnp.mean(jnp.linalg.norm(pose_ae.mesh_at_mean_shape(body, jnp.asarray(theta[:128])) - mean_mesh, axis=-1)))
    assert after < float(before) and after < 0.5 * baseline


def test_theta_bar_is_smooth_on_a_real_clip():
    from jsoft.body import default
    from jsoft.motion import SHIPPED_CLIPS, load_bvh, resample, retarget

    body = default()
    theta, trans, fps = retarget(load_bvh(SHIPPED_CLIPS / "09_10.bvh.gz"), body)
    theta, trans = resample(theta, trans, fps, 60.0)
    cfg = pose_ae.PoseAEConfig(latent=10, hidden=64, residual_units=1, mesh_pcs=32)
    params = pose_ae.init(jax.random.key(3), cfg, body, np.asarray(theta))
    z = np.asarray(pose_ae.encode_pose(params, jnp.asarray(theta)))
    x = np.asarray(pose_ae.pose_input(jnp.asarray(theta)))

    def roughness(sig):
        # second differences relative to first differences: ~0 for smooth signals, ~2 for noise
        return np.abs(np.diff(sig, n=2, axis=0)).mean() / np.abs(np.diff(sig, axis=0)).mean()

    # The descriptor differentiates theta_bar twice, so the encoder must not add roughness to the clip.
    assert np.isfinite(z).all()
    assert roughness(z) < 1.5 * roughness(x) + 0.05
    assert roughness(z) < 1.0
