"""The PCA subspace and the PCA-initialised soft-tissue autoencoder, on a toy mesh with a known
nonlinear offset manifold: a bump that travels around a circle on a 6 x 6 grid (one intrinsic
parameter, curved in offset space, so a 2-D linear subspace cannot hold it but a 2-D latent can)."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jsoft import checkpoint, train
from jsoft.body.geometry import face_normals
from jsoft.errors import ConfigError
from jsoft.models import pca, soft_ae

G = 6


def _grid():
    u, v = np.meshgrid(np.linspace(0, 1, G), np.linspace(0, 1, G), indexing="ij")
    verts = np.stack([u.ravel(), v.ravel(), np.zeros(G * G)], -1).astype(np.float32)
    faces = []
    for i in range(G - 1):
        for j in range(G - 1):
            a, b, c, d = i * G + j, i * G + j + 1, (i + 1) * G + j, (i + 1) * G + j + 1
            faces += [[a, c, b], [b, c, d]]
    return verts, np.array(faces, np.int32)


REST, FACES = _grid()


def _offsets(t):
    """(N,) angles -> (N, V, 3) offsets: a Gaussian bump centred on a circle, pushing up and sideways."""
    centre = 0.5 + 0.3 * np.stack([np.cos(t), np.sin(t)], -1)
    d2 = np.sum((REST[None, :, :2] - centre[:, None]) ** 2, -1)
    h = 0.05 * np.exp(-d2 / (2 * 0.12 ** 2))
    return (h[..., None] * np.array([0.3, 0.0, 1.0])).astype(np.float32)


_rng = np.random.default_rng(0)
TRAIN = _offsets(_rng.uniform(0, 2 * np.pi, 256))
TEST = _offsets(_rng.uniform(0, 2 * np.pi, 128))
# every sample carries its own rest body (slightly scaled grids), as the batches of the ae stage do
REST_TRAIN = (REST[None] * _rng.uniform(0.9, 1.1, (256, 1, 1))).astype(np.float32)
LATENT = 2
CFG = soft_ae.SoftAEConfig(latent=LATENT, pca_dim=12, hidden=32, units=2, dropout=0.1, lambda_norm=1.0)

reconstruct = jax.jit(soft_ae.reconstruct)


@pytest.fixture(scope="module")
def pca20():
    return pca.fit(TRAIN.reshape(len(TRAIN), -1), 20)


def _mean_vertex_error(a, b):
    return float(np.mean(np.linalg.norm(np.asarray(a, np.float64) - np.asarray(b, np.float64), axis=-1)))


def _numpy_pca(x, dim):
    """Reference PCA by a float64 SVD of the centred data: (mean, components (dim, D), variance)."""
    x = np.asarray(x, np.float64)
    mean = x.mean(0)
    _, s, vt = np.linalg.svd(x - mean, full_matrices=False)
    return mean, vt[:dim], s[:dim] ** 2 / (len(x) - 1), np.sum((x - mean) ** 2) / (len(x) - 1)


# ---------------------------------------------------------------------------------------------
# PCA

@pytest.mark.parametrize("shape,method", [((60, 40), "gram"), ((30, 80), "gram"), ((60, 40), "svd"),
                                          ((60, 40), "randomized")])
def test_pca_methods_match_numpy_svd(shape, method):
    rng = np.random.default_rng(1)
    n, d = shape
    x = (rng.standard_normal((n, 6)) * [5, 4, 3, 2, 1.5, 1]) @ rng.standard_normal((6, d))
    x = (x + 0.05 * rng.standard_normal((n, d)) + 3.0).astype(np.float32)
    p = pca.fit(x, 5, method=method)
    mean, comps, var, total = _numpy_pca(x, 5)
    np.testing.assert_allclose(p["mean"], mean, atol=1e-4)
    np.testing.assert_allclose(np.abs(np.sum(np.asarray(p["components"]) * comps, 1)), 1.0, atol=1e-4)
    np.testing.assert_allclose(np.asarray(p["components"]) @ np.asarray(p["components"]).T, np.eye(5), atol=1e-5)
    np.testing.assert_allclose(p["variance"], var, rtol=1e-3)
    np.testing.assert_allclose(pca.explained_variance_ratio(p), var / total, rtol=1e-3)
    ref = (x - mean) @ comps.T @ comps + mean
    np.testing.assert_allclose(pca.reconstruct(p, x), ref, atol=2e-3 * np.abs(x).max())
    # signs are fixed: the largest-magnitude coordinate of each component is positive
    c = np.asarray(p["components"])
    assert np.all(c[np.arange(5), np.abs(c).argmax(1)] > 0)


def test_pca_rejects_impossible_sizes():
    with pytest.raises(ConfigError, match="PCA dimension 10 for 8 samples"):
        pca.fit(np.zeros((8, 4 * 3), np.float32), 10)
    with pytest.raises(ConfigError, match="unknown PCA method"):
        pca.fit(np.zeros((8, 3), np.float32), 2, method="qr")


# ---------------------------------------------------------------------------------------------
# the autoencoder before training

@pytest.fixture(scope="module")
def untrained():
    return soft_ae.init(jax.random.key(0), CFG, TRAIN)


def test_untrained_autoencoder_is_exactly_the_pca_reconstruction(untrained, pca20):
    mean, comps, var, _ = _numpy_pca(TRAIN.reshape(len(TRAIN), -1), LATENT)
    x = TEST.reshape(len(TEST), -1).astype(np.float64)
    coeffs = (x - mean) @ comps.T
    expected = (coeffs @ comps + mean).reshape(TEST.shape)
    got = reconstruct(untrained, TEST)
    assert got.shape == TEST.shape
    np.testing.assert_allclose(got, expected, atol=1e-6 * np.abs(TEST).max() + 1e-8)
    # the latent codes are the whitened PCA coefficients (sign-fixed like jsoft.models.pca)
    z = np.asarray(jax.jit(soft_ae.encode)(untrained, TEST))
    np.testing.assert_allclose(np.abs(z), np.abs(coeffs / np.sqrt(var)), rtol=1e-3, atol=1e-4)
    # the same params from a precomputed, larger PCA (truncated to pca_dim) give the same model
    from_pca = soft_ae.init(jax.random.key(0), CFG, pca20)
    np.testing.assert_allclose(reconstruct(from_pca, TEST), got, atol=1e-7)
    assert soft_ae.latent_size(untrained) == LATENT and soft_ae.num_vertices(untrained) == G * G


def test_config_errors(pca20):
    with pytest.raises(ConfigError, match="smaller than ae.latent"):
        soft_ae.init(jax.random.key(0), CFG._replace(pca_dim=1), TRAIN)
    with pytest.raises(ConfigError, match="the PCA has 5 components"):
        soft_ae.init(jax.random.key(0), CFG, pca.truncate(pca20, 5))


def _numpy_normals(v, faces):
    n = np.cross(v[..., faces[:, 1], :] - v[..., faces[:, 0], :], v[..., faces[:, 2], :] - v[..., faces[:, 0], :])
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def test_loss_terms_match_hand_computation(untrained):
    tri = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    np.testing.assert_allclose(face_normals(tri, np.array([[0, 1, 2]])), [[0, 0, 1]], atol=1e-7)
    np.testing.assert_allclose(face_normals(tri, np.array([[0, 2, 1]])), [[0, 0, -1]], atol=1e-7)
    n = len(TEST)  # the batch shape of the other tests: no extra compile
    # a zero-area face: zero normal and a finite gradient (a NaN here would stop training)
    line = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], np.float32)
    g = jax.jit(jax.grad(lambda v: jnp.sum(face_normals(v, np.array([[0, 1, 2]])))))(line)
    assert np.all(np.isfinite(g)) and not np.any(face_normals(line, np.array([[0, 1, 2]])))
    batch = {"delta": TRAIN[:n], "rest": REST_TRAIN[:n]}
    rec = np.asarray(reconstruct(untrained, batch["delta"]))
    surf = np.mean(np.linalg.norm(rec - TRAIN[:n], axis=-1))
    dots = np.sum(_numpy_normals(REST_TRAIN[:n] + TRAIN[:n], FACES) * _numpy_normals(REST_TRAIN[:n] + rec, FACES), -1)
    norm = np.mean(np.abs(1 - dots))
    total, aux = jax.jit(functools.partial(soft_ae.loss, config=CFG, faces=FACES))(untrained, batch, None)
    np.testing.assert_allclose(aux["surf"], surf, rtol=1e-4)
    np.testing.assert_allclose(aux["norm"], norm, rtol=1e-3, atol=1e-7)
    np.testing.assert_allclose(total, surf + CFG.lambda_norm * norm, rtol=1e-4)
    # normal_frames: the normal term of the first k samples only, the surface term of all of them
    k = 16
    part = np.mean(np.abs(1 - dots[:k]))
    _, aux_k = jax.jit(functools.partial(soft_ae.loss, config=CFG._replace(normal_frames=k), faces=FACES))(
        untrained, batch, None)
    np.testing.assert_allclose(aux_k["surf"], surf, rtol=1e-4)
    np.testing.assert_allclose(aux_k["norm"], part, rtol=1e-3, atol=1e-7)
    assert abs(part - norm) > 1e-3 * norm  # the check above would fail on the whole batch's term
    # a perfect reconstruction has zero loss and a finite (zero) gradient of the Euclidean error
    g = jax.jit(jax.grad(soft_ae.surface_error))(batch["delta"], batch["delta"])
    assert np.all(np.isfinite(g)) and not np.any(g)


# ---------------------------------------------------------------------------------------------
# training

@pytest.fixture(scope="module")
def trained(untrained):
    loss_fn = functools.partial(soft_ae.loss, config=CFG, faces=jnp.asarray(FACES))
    config = train.TrainConfig(epochs=60, batch_size=32, learning_rate=3e-3, schedule="cosine", seed=0,
                               checkpoint_every=0)
    return train.fit(loss_fn, untrained, {"delta": TRAIN, "rest": REST_TRAIN}, config, progress=False)


def test_training_decreases_the_loss(trained):
    _, hist = trained
    assert hist["epoch_loss"][-1] < 0.5 * hist["epoch_loss"][0]
    assert hist["terms"]["surf"][-1] < hist["terms"]["surf"][0]
    assert np.all(np.isfinite(hist["loss"]))


def test_trained_autoencoder_beats_pca_at_equal_latent_size(trained, pca20):
    params, _ = trained
    linear = pca.truncate(pca20, LATENT)  # = a LATENT-component fit (checked against NumPy above)
    pca_err = _mean_vertex_error(pca.reconstruct(linear, TEST.reshape(len(TEST), -1)).reshape(TEST.shape), TEST)
    ae_err = _mean_vertex_error(reconstruct(params, TEST), TEST)
    assert ae_err < 0.6 * pca_err, (ae_err, pca_err)


def test_save_load_round_trip_gives_identical_outputs(trained, tmp_path):
    params, _ = trained
    path = tmp_path / "soft_ae.msgpack"
    checkpoint.save(path, params, {"model": "soft_ae", "config": CFG._asdict()})
    loaded, meta = checkpoint.load(path)
    assert soft_ae.SoftAEConfig(**meta["config"]) == CFG
    np.testing.assert_array_equal(reconstruct(loaded, TEST), reconstruct(params, TEST))


def test_inference_params_fold_the_decoder_and_keep_its_numbers(trained):
    params, _ = trained
    ref = np.asarray(reconstruct(params, TEST))
    z = jax.jit(soft_ae.encode)(params, TEST)
    for dtype, tol in ((jnp.float32, 1e-5), (jnp.bfloat16, 1e-2), (jnp.float16, 2e-3)):
        fast = soft_ae.for_inference(params, dtype)
        assert fast["decoder"]["folded"].dtype == dtype and params["decoder"]["pca"]["w"].dtype == jnp.float32
        assert fast["decoder"]["folded"].shape == (params["decoder"]["pca"]["w"].shape[0] + 1, ref[0].size)
        assert soft_ae.for_inference(fast) is fast  # folding twice is a no-op
        out = jax.jit(soft_ae.decode)(fast, z)
        assert out.dtype == jnp.float32
        np.testing.assert_allclose(out, ref, atol=tol * np.abs(ref).max())
