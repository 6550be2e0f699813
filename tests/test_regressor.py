import jax
import jax.numpy as jnp
import numpy as np

from jsoft.models import regressor as R


def _data(seed=0, n=3, t=12, d=9, b=4, latent=5):
    rng = np.random.default_rng(seed)
    gamma = jnp.asarray(rng.normal(size=(n, t, d)), jnp.float32)
    beta = jnp.asarray(rng.normal(size=(n, b)), jnp.float32)
    z = jnp.asarray(rng.normal(size=(n, t, latent)), jnp.float32)
    return gamma, beta, z


def test_scan_equals_step_loop_and_zero_initial_state():
    gamma, beta, z = _data()
    params = R.init(jax.random.PRNGKey(0), R.RegressorConfig(hidden=16), gamma, beta, z)
    cfg = R.RegressorConfig(hidden=16)
    codes, h_last = R.apply(params, gamma, beta, None, cfg)
    state = jnp.zeros((gamma.shape[0], R.state_size(params)))
    codes_zero, _ = R.apply(params, gamma, beta, state, cfg)
    np.testing.assert_allclose(np.asarray(codes_zero), np.asarray(codes), atol=1e-6)
    steps = []
    for t in range(gamma.shape[1]):
        state, zt = R.step(params, state, gamma[:, t], beta, cfg)
        steps.append(zt)
    np.testing.assert_allclose(np.asarray(jnp.stack(steps, 1)), np.asarray(codes), atol=1e-5)
    np.testing.assert_allclose(np.asarray(state), np.asarray(h_last), atol=1e-5)


def test_batch_equals_single_and_chunks_continue():
    gamma, beta, z = _data(1)
    cfg = R.RegressorConfig(hidden=16)
    params = R.init(jax.random.PRNGKey(1), cfg, gamma, beta, z)
    batched, _ = R.apply(params, gamma, beta, None, cfg)
    single, _ = R.apply(params, gamma[1], beta[1], None, cfg)
    np.testing.assert_allclose(np.asarray(batched[1]), np.asarray(single), atol=1e-6)
    first, h = R.apply(params, gamma[1, :5], beta[1], None, cfg)
    rest, _ = R.apply(params, gamma[1, 5:], beta[1], h, cfg)
    np.testing.assert_allclose(np.asarray(jnp.concatenate([first, rest])), np.asarray(single), atol=1e-5)


def test_loss_terms_and_finite_gradients():
    gamma, beta, z = _data(2)
    cfg = R.RegressorConfig(hidden=16)
    params = R.init(jax.random.PRNGKey(2), cfg, gamma, beta, z)
    batch = {"gamma": gamma, "beta": beta, "z": z, "mask": jnp.ones(gamma.shape[:2])}
    (value, terms), grads = jax.value_and_grad(lambda p: R.loss(p, batch, None, cfg), has_aux=True)(params)
    assert set(terms) == {"pos", "vel", "acc"}
    np.testing.assert_allclose(float(value), float(sum(terms.values())), rtol=1e-6)
    assert all(np.all(np.isfinite(np.asarray(g))) for g in jax.tree_util.tree_leaves(grads))
    # A perfect prediction has zero loss: check the pos term by hand on the readout itself.
    pred, _ = R.apply(params, gamma, beta, None, cfg)
    zero, _ = R.loss(params, dict(batch, z=pred), None, cfg)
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
    short, _ = R.apply(params, gamma, beta[:, :2], None, cfg)
    full, _ = R.apply(params, gamma, beta, None, cfg)  # the other four are ignored, not an error
    np.testing.assert_array_equal(np.asarray(full), np.asarray(short))
    other = beta.at[:, 2:].set(100.0)
    np.testing.assert_array_equal(np.asarray(R.apply(params, gamma, other, None, cfg)[0]), np.asarray(short))
    changed = beta.at[:, 1].add(1.0)
    assert not np.allclose(np.asarray(R.apply(params, gamma, changed, None, cfg)[0]), np.asarray(short))
