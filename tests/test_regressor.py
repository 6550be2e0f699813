import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jsoft.models import regressor as R


def _data(seed=0, n=3, t=12, d=9, b=4, latent=5):
    rng = np.random.default_rng(seed)
    gamma = jnp.asarray(rng.normal(size=(n, t, d)), jnp.float32)
    beta = jnp.asarray(rng.normal(size=(n, b)), jnp.float32)
    z = jnp.asarray(rng.normal(size=(n, t, latent)), jnp.float32)
    return gamma, beta, z


def _with_random_autoregression(params, seed=0):
    """A small random (stable) autoregressive path, so that tests see it act."""
    rng = np.random.default_rng(seed)
    ar = {k: jnp.asarray(rng.normal(size=v.shape) * (0.1 if k in ("a", "b", "c") else 0) + v, jnp.float32)
          for k, v in params["ar"].items()}
    return {**params, "ar": ar}


@pytest.mark.parametrize("order", [0, 2])
def test_scan_equals_step_loop_and_zero_initial_state(order):
    gamma, beta, z = _data()
    cfg = R.RegressorConfig(hidden=16, ar_order=order)
    params = R.init(jax.random.PRNGKey(0), cfg, gamma, beta, z)
    if order:
        params = _with_random_autoregression(params)
    codes, h_last = R.apply(params, gamma, beta)
    state = jnp.zeros((gamma.shape[0], R.state_size(params)))
    codes_zero, _ = R.apply(params, gamma, beta, state)
    np.testing.assert_allclose(np.asarray(codes_zero), np.asarray(codes), atol=1e-6)
    steps = []
    for t in range(gamma.shape[1]):
        state, zt = R.step(params, state, gamma[:, t], beta)
        steps.append(zt)
    np.testing.assert_allclose(np.asarray(jnp.stack(steps, 1)), np.asarray(codes), atol=1e-5)
    np.testing.assert_allclose(np.asarray(state), np.asarray(h_last), atol=1e-5)


@pytest.mark.parametrize("order", [0, 2])
def test_batch_equals_single_and_chunks_continue(order):
    gamma, beta, z = _data(1)
    cfg = R.RegressorConfig(hidden=16, ar_order=order)
    params = R.init(jax.random.PRNGKey(1), cfg, gamma, beta, z)
    if order:
        params = _with_random_autoregression(params, 1)
    batched, _ = R.apply(params, gamma, beta)
    single, _ = R.apply(params, gamma[1], beta[1])
    np.testing.assert_allclose(np.asarray(batched[1]), np.asarray(single), atol=1e-6)
    first, h = R.apply(params, gamma[1, :5], beta[1])
    rest, _ = R.apply(params, gamma[1, 5:], beta[1], h)
    np.testing.assert_allclose(np.asarray(jnp.concatenate([first, rest])), np.asarray(single), atol=1e-5)


def test_loss_terms_and_finite_gradients():
    gamma, beta, z = _data(2)
    cfg = R.RegressorConfig(hidden=16)
    params = R.init(jax.random.PRNGKey(2), cfg, gamma, beta, z)
    batch = {"gamma": gamma, "beta": beta, "z": z, "mask": jnp.ones(gamma.shape[:2])}
    (value, terms), grads = jax.value_and_grad(lambda p: R.loss(p, batch), has_aux=True)(params)
    assert set(terms) == {"pos", "vel", "acc"}
    np.testing.assert_allclose(float(value), float(sum(terms.values())), rtol=1e-6)
    assert all(np.all(np.isfinite(np.asarray(g))) for g in jax.tree_util.tree_leaves(grads))
    # A perfect prediction has zero loss: check the pos term by hand on the readout itself.
    pred, _ = R.apply(params, gamma, beta)
    zero, _ = R.loss(params, dict(batch, z=pred))
    assert float(zero) < 1e-10


def test_same_seed_same_params():
    gamma, beta, z = _data(3)
    a = R.init(jax.random.PRNGKey(7), R.RegressorConfig(hidden=8), gamma, beta, z)
    b = R.init(jax.random.PRNGKey(7), R.RegressorConfig(hidden=8), gamma, beta, z)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_model_trained_on_the_first_betas_reads_only_those():
    gamma, beta, z = _data(2, b=6)
    cfg = R.RegressorConfig(hidden=16)
    params = R.init(jax.random.PRNGKey(2), cfg, gamma, beta[:, :2], z)
    assert R.num_betas(params) == 2 and R.cut_beta(params, beta).shape == (beta.shape[0], 2)
    assert (R.gamma_size(params), R.latent_size(params)) == (gamma.shape[-1], z.shape[-1])
    short, _ = R.apply(params, gamma, beta[:, :2])
    full, _ = R.apply(params, gamma, beta)  # the other four are ignored, not an error
    np.testing.assert_array_equal(np.asarray(full), np.asarray(short))
    other = beta.at[:, 2:].set(100.0)
    np.testing.assert_array_equal(np.asarray(R.apply(params, gamma, other)[0]), np.asarray(short))
    changed = beta.at[:, 1].add(1.0)
    assert not np.allclose(np.asarray(R.apply(params, gamma, changed)[0]), np.asarray(short))


def _linear_ar_data(seed=0, n=12, t=200, d=3, latent=2):
    """Codes of a known shape-dependent AR(2) system driven by x, in the regressor's normalised space.

    Per mode a damped oscillator z_t = (2 r cos(w) + 0.05 beta) z_{t-1} - r^2 z_{t-2} + B(beta) x_t + c:
    a larger beta lowers its frequency (as heavier bodies jiggle slower). Returns (gamma, beta, z).
    """
    rng = np.random.default_rng(seed)
    beta = rng.uniform(-1, 1, size=(n, 1))
    gamma = rng.normal(size=(n, t, d))
    b0, b1 = rng.normal(size=(d, latent)) * 0.3, rng.normal(size=(d, latent)) * 0.1
    z = np.zeros((n, t, latent))
    for i in range(n):
        w, r = np.array([0.5, 0.9]), np.array([0.9, 0.8])
        a1, a2 = np.diag(2 * r * np.cos(w) + 0.05 * beta[i, 0]), np.diag(-r ** 2)
        for k in range(t):
            zm1 = z[i, k - 1] if k >= 1 else 0 * z[i, 0]
            zm2 = z[i, k - 2] if k >= 2 else 0 * z[i, 0]
            z[i, k] = a1 @ zm1 + a2 @ zm2 + gamma[i, k] @ (b0 + beta[i, 0] * b1) + 0.05
    return (jnp.asarray(gamma, jnp.float32), jnp.asarray(beta, jnp.float32), jnp.asarray(z, jnp.float32))


def test_autoregression_fit_recovers_a_known_linear_system():
    gamma, beta, z = _linear_ar_data()
    cfg = R.RegressorConfig(hidden=8, ar_order=2)
    params = R.init(jax.random.PRNGKey(0), cfg, gamma, beta, z)
    # Unit normalisation so that the fitted coefficients are those of the generating system.
    d, b, latent = gamma.shape[-1], beta.shape[-1], z.shape[-1]
    params["norm"] = {k: {"mean": jnp.zeros(s), "std": jnp.ones(s)} for k, s in (("gamma", d), ("beta", b), ("z", latent))}
    params["ar"]["lo"], params["ar"]["hi"] = jnp.min(beta, 0), jnp.max(beta, 0)
    data = {"gamma": gamma, "beta": beta, "z": z, "mask": jnp.ones(z.shape[:2])}
    fitted, report = R.init_autoregression(params, data, ridges=(1e-8, 1e-2))
    assert report["ridge"] == 1e-8 and report["candidates"][0]["spectral_radius"] < 1
    # The free-running model (GRU output zeroed) reproduces the system it was fitted on.
    silent = {**fitted, "out": jax.tree_util.tree_map(jnp.zeros_like, fitted["out"])}
    pred, _ = R.apply(silent, gamma, beta)
    np.testing.assert_allclose(np.asarray(pred), np.asarray(z), atol=1e-3 * float(jnp.abs(z).max()))
    # The coefficients are the oscillators' (shape-independent part and slope per unit beta).
    a = np.asarray(fitted["ar"]["a"]).transpose(2, 0, 3, 1)  # (set, order, L_out, L_in)
    a0, a_slope = a[0], a[1]
    w, r = np.array([0.5, 0.9]), np.array([0.9, 0.8])
    np.testing.assert_allclose(a0[0], np.diag(2 * r * np.cos(w)), atol=1e-3)
    np.testing.assert_allclose(a0[1], np.diag(-r ** 2), atol=1e-3)
    np.testing.assert_allclose(a_slope[0], 0.05 * np.eye(2), atol=1e-3)
    np.testing.assert_allclose(a_slope[1], 0, atol=1e-3)


def test_autoregression_holds_its_coefficients_outside_the_training_shapes():
    gamma, beta, z = _linear_ar_data(1)
    cfg = R.RegressorConfig(hidden=8, ar_order=2)
    params = R.init(jax.random.PRNGKey(0), cfg, gamma, beta, z)
    fitted, _ = R.init_autoregression(params, {"gamma": gamma, "beta": beta, "z": z, "mask": jnp.ones(z.shape[:2])})
    hi = float(beta.max())
    # Beyond the heaviest training shape the autoregression stays at its boundary value (stable)...
    edge = R.companion_radius(fitted, (np.array([hi]) - fitted["norm"]["beta"]["mean"]) / fitted["norm"]["beta"]["std"])
    far = R.companion_radius(fitted, (np.array([hi + 5.0]) - fitted["norm"]["beta"]["mean"]) / fitted["norm"]["beta"]["std"])
    assert edge == pytest.approx(far) and far < 1
    # ... and a sequence there stays bounded over a long run.
    long = jnp.tile(gamma[:1], (1, 10, 1))
    codes, _ = R.apply(fitted, long, jnp.array([[hi + 5.0]]))
    assert np.all(np.isfinite(np.asarray(codes))) and float(jnp.abs(codes).max()) < 10 * float(jnp.abs(z).max())
