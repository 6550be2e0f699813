"""jsoft.nn against independent NumPy implementations of the same equations."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jsoft import nn

D, H, T, B = 3, 4, 8, 2


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def _gru_reference(p, xs, h0):
    """Textbook GRU (Keras reset_after=True / PyTorch) with per-gate matrices, one sample: xs (T, D)."""
    p = {k: np.asarray(v, np.float64) for k, v in p.items()}
    wir, wiz, win = np.split(p["wi"], 3, axis=1)
    whr, whz, whn = np.split(p["wh"], 3, axis=1)
    bir, biz, bin_ = np.split(p["bi"], 3)
    bhr, bhz, bhn = np.split(p["bh"], 3)
    h = np.asarray(h0, np.float64)
    out = []
    for x in np.asarray(xs, np.float64):
        r = _sigmoid(x @ wir + bir + h @ whr + bhr)
        z = _sigmoid(x @ wiz + biz + h @ whz + bhz)
        n = np.tanh(x @ win + bin_ + r * (h @ whn + bhn))
        h = (1 - z) * n + z * h
        out.append(h)
    return np.stack(out), h


# Inputs and extra parameters come from NumPy: on CPU every new jax.random shape is a compile, and
# the suite must stay fast on two cores.
apply_gru = jax.jit(nn.apply_gru)
apply_gru_cell = jax.jit(nn.apply_gru_cell)
RNG = np.random.default_rng(0)


@pytest.fixture(scope="module")
def gru():
    p = nn.init_gru(jax.random.key(0), D, H)
    # Non-zero biases so that every bias term of the equations is exercised.
    return {**p, "bi": 0.3 * RNG.standard_normal(3 * H).astype(np.float32),
            "bh": 0.3 * RNG.standard_normal(3 * H).astype(np.float32)}


@pytest.fixture(scope="module")
def xs():
    return RNG.standard_normal((B, T, D)).astype(np.float32)


def test_gru_init_shapes_and_orthogonal_recurrence(gru):
    assert gru["wi"].shape == (D, 3 * H) and gru["wh"].shape == (H, 3 * H)
    for w in np.split(np.asarray(gru["wh"]), 3, axis=1):
        np.testing.assert_allclose(w.T @ w, np.eye(H), atol=1e-5)


def test_gru_scan_matches_reference_and_step_loop(gru, xs):
    h0 = 0.5 * RNG.standard_normal((B, H)).astype(np.float32)
    hs, h_last = apply_gru(gru, xs, h0)
    assert hs.shape == (B, T, H) and h_last.shape == (B, H)
    for b in range(B):
        ref_hs, ref_last = _gru_reference(gru, xs[b], h0[b])
        np.testing.assert_allclose(hs[b], ref_hs, atol=1e-5)
        np.testing.assert_allclose(h_last[b], ref_last, atol=1e-5)
    h = h0  # the streaming form: one cell call per frame
    for t in range(T):
        h = apply_gru_cell(gru, h, xs[:, t])
        np.testing.assert_allclose(h, hs[:, t], atol=1e-6)


def test_gru_batch_equals_single(gru, xs):
    hs, _ = apply_gru(gru, xs)
    for b in range(B):
        single, _ = apply_gru(gru, xs[b])
        np.testing.assert_allclose(hs[b], single, atol=1e-6)
    # extra leading dims broadcast, and a single h0 broadcasts over the batch
    h0 = jnp.full((H,), 0.2)
    hs2, _ = apply_gru(gru, xs[None], h0)
    assert hs2.shape == (1, B, T, H)
    np.testing.assert_allclose(hs2[0, 1], _gru_reference(gru, xs[1], np.full(H, 0.2))[0], atol=1e-5)


def test_gru_zero_initial_state_and_chunked_streaming(gru, xs):
    hs, h_last = apply_gru(gru, xs)
    np.testing.assert_allclose(hs, apply_gru(gru, xs, jnp.zeros((B, H)))[0], atol=0)
    np.testing.assert_allclose(hs[0], _gru_reference(gru, xs[0], np.zeros(H))[0], atol=1e-5)
    first, h_mid = apply_gru(gru, xs[:, :4])
    second, h_end = apply_gru(gru, xs[:, 4:], h_mid)
    np.testing.assert_allclose(jnp.concatenate([first, second], axis=1), hs, atol=1e-6)
    np.testing.assert_allclose(h_end, h_last, atol=1e-6)
    empty, h_same = apply_gru(gru, xs[:, :0], h_mid)
    assert empty.shape == (B, 0, H)
    np.testing.assert_allclose(h_same, h_mid)


def test_gru_grads_finite_and_match_finite_differences(gru, xs):
    def f(p):
        hs, _ = nn.apply_gru(p, xs)
        return jnp.sum(jnp.sin(hs))

    @jax.jit
    def check(p, v, eps):
        g = jax.grad(f)(p)
        ad = sum(jnp.vdot(a, b) for a, b in zip(jax.tree_util.tree_leaves(g), jax.tree_util.tree_leaves(v)))
        shifted = lambda s: f(jax.tree_util.tree_map(lambda a, d: a + s * d, p, v))  # noqa: E731
        return g, ad, (shifted(eps) - shifted(-eps)) / (2 * eps)

    v = jax.tree_util.tree_map(lambda x: np.cos(np.arange(x.size, dtype=np.float32)).reshape(x.shape), gru)
    g, ad, fd = check(gru, v, 1e-2)
    leaves = jax.tree_util.tree_leaves(g)
    assert all(bool(jnp.all(jnp.isfinite(x))) and float(jnp.abs(x).max()) > 0 for x in leaves)
    # the directional derivative against a central difference (independent of autodiff)
    np.testing.assert_allclose(ad, fd, rtol=2e-2)


def test_dense_matches_numpy_and_half_precision_weights():
    rng = np.random.default_rng(4)
    p = nn.init_dense(jax.random.key(4), D, 3 * H)  # the GRU kernel's shape: no new random compile
    p["b"] = jnp.arange(3.0 * H)
    x = rng.standard_normal((2, 4, D)).astype(np.float32)
    y = nn.apply_dense(p, x)
    np.testing.assert_allclose(y, x @ np.asarray(p["w"]) + np.arange(3.0 * H), atol=1e-5)
    assert float(jnp.abs(p["w"]).max()) <= (6 / (D + 3 * H)) ** 0.5  # Glorot-uniform bound
    assert not np.any(nn.init_dense(jax.random.key(4), D, 3 * H, zero=True)["w"])
    for dtype, tol in ((jnp.bfloat16, 3e-2), (jnp.float16, 3e-3)):
        yh = jax.jit(nn.apply_dense)({**p, "w": p["w"].astype(dtype)}, x)
        assert yh.dtype == jnp.float32
        np.testing.assert_allclose(yh, y, atol=tol * float(jnp.abs(y).max()))


def test_residual_units_zero_init_are_identity_and_match_formula():
    width, hidden = D, 3 * H  # the GRU's (D, 3H) kernel shape: its random init is already compiled
    cfg = nn.ResidualConfig(activation="elu", dropout=0.5)

    stack = nn.init_residual_stack(jax.random.key(7), 3, width, hidden)
    unit = {"dense1": {"w": RNG.standard_normal((width, hidden)).astype(np.float32),
                       "b": RNG.standard_normal(hidden).astype(np.float32)},
            "dense2": {"w": RNG.standard_normal((hidden, width)).astype(np.float32),
                       "b": RNG.standard_normal(width).astype(np.float32)}}

    @jax.jit
    def run(key, x):
        return (nn.apply_residual_stack(stack, x, cfg), nn.apply_residual_stack(stack, x, cfg, key=key),
                nn.apply_residual(unit, x, cfg))

    x = RNG.standard_normal((3, width)).astype(np.float32)
    y_eval, y_drop, y_unit = run(jax.random.key(8), x)
    assert sorted(stack) == ["0", "1", "2"]
    np.testing.assert_array_equal(y_eval, x)
    np.testing.assert_array_equal(y_drop, x)
    np.testing.assert_array_equal(nn.apply_residual_stack({}, x, cfg), x)
    # a non-zero unit against the formula x + W2 elu(W1 elu(x) + b1) + b2, written in NumPy
    w1, b1 = np.asarray(unit["dense1"]["w"]), np.asarray(unit["dense1"]["b"])
    w2, b2 = np.asarray(unit["dense2"]["w"]), np.asarray(unit["dense2"]["b"])
    elu = lambda a: np.where(a > 0, a, np.expm1(np.minimum(a, 0)))  # noqa: E731
    expected = x + elu(elu(x) @ w1 + b1) @ w2 + b2
    np.testing.assert_allclose(y_unit, expected, atol=1e-5)
    assert float(np.abs(y_unit - x).max()) > 1e-3


def test_dropout():
    x = jnp.ones((4000,))
    np.testing.assert_array_equal(nn.dropout(x, 0.3, None), x)
    y = np.asarray(nn.dropout(x, 0.25, jax.random.key(10)))
    kept = y != 0
    assert abs(kept.mean() - 0.75) < 0.03
    np.testing.assert_allclose(y[kept], 1 / 0.75, rtol=1e-6)
    np.testing.assert_array_equal(y, nn.dropout(x, 0.25, jax.random.key(10)))  # same key, same mask


def test_unknown_activation_is_a_config_error():
    from jsoft.errors import ConfigError

    with pytest.raises(ConfigError, match="unknown activation 'swish2'"):
        nn.activation("swish2")
