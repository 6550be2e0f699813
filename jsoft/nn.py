"""Neural-network building blocks as pure functions on plain nested dicts of arrays.

Every block is an `init_*(key, ...) -> params` / `apply_*(params, x, ...)` pair. Params are plain
string-keyed dicts of arrays, so they serialise with `jsoft.checkpoint` without a template and pass
through `jax.jit` / `jax.grad` as pytrees. Hyper-parameters that are not implied by array shapes
(activation, dropout rate) live in small hashable `NamedTuple` configs, safe as static arguments.
Leading batch dimensions `...` broadcast everywhere. Dropout is on only when a `key` is given.

Stacks of blocks are dicts keyed "0", "1", ... (not lists) so that a checkpoint round trip returns
exactly the same tree; `apply_*` visits them in integer order.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

Array = jax.Array
Params = dict

_ACTIVATIONS: dict[str, Callable[[Array], Array]] = {
    "relu": jax.nn.relu,
    "elu": jax.nn.elu,
    "gelu": jax.nn.gelu,
    "silu": jax.nn.silu,
    "tanh": jnp.tanh,
    "identity": lambda x: x,
}


def activation(name: str) -> Callable[[Array], Array]:
    """The activation function called `name` (one of relu, elu, gelu, silu, tanh, identity)."""
    try:
        return _ACTIVATIONS[name]
    except KeyError:
        from jsoft.errors import ConfigError

        raise ConfigError(None, f"unknown activation {name!r}", "one of " + ", ".join(_ACTIVATIONS)) from None


# ---------------------------------------------------------------------------------------------
# dense

def init_dense(key: Array, d_in: int, d_out: int, *, zero: bool = False, bias: bool = True,
               scale: float = 1.0, dtype=jnp.float32) -> Params:
    """A dense layer `{"w": (d_in, d_out), "b": (d_out,)}`.

    Glorot-uniform weights times `scale` (zeros with `zero=True`), zero bias. `bias=False` omits "b".
    """
    if zero:
        w = jnp.zeros((d_in, d_out), dtype)
    else:
        lim = scale * (6.0 / (d_in + d_out)) ** 0.5
        w = jax.random.uniform(key, (d_in, d_out), dtype, -lim, lim)
    params = {"w": w}
    if bias:
        params["b"] = jnp.zeros((d_out,), dtype)
    return params


def apply_dense(params: Params, x: Array) -> Array:
    """x (..., d_in) -> (..., d_out) = x @ w + b.

    When `w` is stored in a lower precision (float16 / bfloat16, for inference) the input is cast to
    it and the product is accumulated and returned in float32.
    """
    w = params["w"]
    if w.dtype != x.dtype and w.dtype in (jnp.float16, jnp.bfloat16):
        y = jnp.matmul(x.astype(w.dtype), w, preferred_element_type=jnp.float32)
    else:
        y = x @ w
    if "b" in params:
        y = y + params["b"].astype(y.dtype)
    return y


# ---------------------------------------------------------------------------------------------
# dropout

def dropout(x: Array, rate: float, key: Array | None) -> Array:
    """Inverted dropout: zero each entry with probability `rate`, scale the rest by 1/(1-rate).

    The identity when `key` is None or `rate` is 0 (evaluation), so the expectation is unchanged.
    """
    if key is None or rate <= 0.0:
        return x
    keep = jax.random.bernoulli(key, 1.0 - rate, x.shape)
    return jnp.where(keep, x / (1.0 - rate), jnp.zeros_like(x))


# ---------------------------------------------------------------------------------------------
# residual units

class ResidualConfig(NamedTuple):
    """Static hyper-parameters of a residual unit (widths come from the param shapes)."""

    activation: str = "elu"
    dropout: float = 0.0


def init_residual(key: Array, width: int, hidden: int | None = None, *, zero_init: bool = True) -> Params:
    """A pre-activation residual unit (He et al. 2016, identity mappings) without normalisation.

    y = x + W2 act(dropout(W1 act(x))) with W1 (width, hidden), W2 (hidden, width). With `zero_init`
    (default) W2 and its bias start at zero, so the unit starts as the exact identity: a stack of
    them can be put between PCA layers without changing what the PCA layers compute.
    """
    hidden = width if hidden is None else hidden
    k1, k2 = jax.random.split(key)
    return {"dense1": init_dense(k1, width, hidden), "dense2": init_dense(k2, hidden, width, zero=zero_init)}


def apply_residual(params: Params, x: Array, config: ResidualConfig = ResidualConfig(), *,
                   key: Array | None = None) -> Array:
    """x (..., width) -> (..., width). Dropout (rate `config.dropout`) on the hidden layer if `key`."""
    act = activation(config.activation)
    h = apply_dense(params["dense1"], act(x))
    h = dropout(act(h), config.dropout, key)
    return x + apply_dense(params["dense2"], h)


def init_residual_stack(key: Array, n: int, width: int, hidden: int | None = None, *,
                        zero_init: bool = True) -> Params:
    """`n` residual units of the same width, as {"0": unit, "1": unit, ...} (empty dict for n = 0)."""
    keys = jax.random.split(key, max(n, 1))
    return {str(i): init_residual(keys[i], width, hidden, zero_init=zero_init) for i in range(n)}


def apply_residual_stack(params: Params, x: Array, config: ResidualConfig = ResidualConfig(), *,
                         key: Array | None = None) -> Array:
    """Apply the units of `init_residual_stack` in order: x (..., width) -> (..., width)."""
    names = sorted(params, key=int)
    keys = [None] * len(names) if key is None else list(jax.random.split(key, max(len(names), 1)))
    for name, k in zip(names, keys):
        x = apply_residual(params[name], x, config, key=k)
    return x


# ---------------------------------------------------------------------------------------------
# GRU

def _orthogonal(key: Array, shape: tuple[int, ...], dtype) -> Array:
    """Random orthogonal (..., n, n) matrices: QR of Gaussians, signs fixed so they are Haar-distributed."""
    q, r = jnp.linalg.qr(jax.random.normal(key, shape, jnp.float32))
    return (q * jnp.sign(jnp.diagonal(r, axis1=-2, axis2=-1))[..., None, :]).astype(dtype)


def init_gru(key: Array, d_in: int, hidden: int, dtype=jnp.float32) -> Params:
    """GRU cell params, gates stacked in the order (r, z, n) along the last axis (as PyTorch).

    {"wi": (d_in, 3H), "bi": (3H,), "wh": (H, 3H), "bh": (3H,)}: Glorot-uniform input kernel,
    orthogonal recurrent kernel per gate, zero biases (Keras' defaults).
    """
    ki, kh = jax.random.split(key)
    wi = init_dense(ki, d_in, 3 * hidden, bias=False, dtype=dtype)["w"]
    # Glorot over the whole (d_in, 3H) block is what Keras does; per-gate orthogonal for the recurrence
    # keeps the state's norm from growing or vanishing at the start of training.
    gates = _orthogonal(kh, (3, hidden, hidden), dtype)  # one batched QR for the three gates
    wh = jnp.concatenate([gates[0], gates[1], gates[2]], axis=1)
    zeros = jnp.zeros((3 * hidden,), dtype)
    return {"wi": wi, "bi": zeros, "wh": wh, "bh": zeros}


def gru_hidden_size(params: Params) -> int:
    """H of a GRU param dict."""
    return params["wh"].shape[0]


def _gru_update(params: Params, h: Array, xi: Array) -> Array:
    """One recurrent update given the input projection xi = x @ wi + bi (..., 3H); h (..., H)."""
    hh = h @ params["wh"] + params["bh"]
    xr, xz, xn = jnp.split(xi, 3, axis=-1)
    hr, hz, hn = jnp.split(hh, 3, axis=-1)
    r = jax.nn.sigmoid(xr + hr)
    z = jax.nn.sigmoid(xz + hz)
    n = jnp.tanh(xn + r * hn)  # reset applied after the recurrent matmul (reset_after=True)
    return (1.0 - z) * n + z * h


def apply_gru_cell(params: Params, h: Array, x: Array) -> Array:
    """One GRU step: state h (..., H), input x (..., D) -> new state (..., H).

    r = sig(W_ir x + b_ir + W_hr h + b_hr), z = sig(W_iz x + b_iz + W_hz h + b_hz),
    n = tanh(W_in x + b_in + r * (W_hn h + b_hn)), h' = (1 - z) * n + z * h.
    Batch dims of h and x broadcast against each other.
    """
    return _gru_update(params, h, x @ params["wi"] + params["bi"])


def apply_gru(params: Params, xs: Array, h0: Array | None = None, *, unroll: int = 1) -> tuple[Array, Array]:
    """Run the GRU over time with `lax.scan`: xs (..., T, D), h0 (..., H) or None -> (hs, h_T).

    hs (..., T, H) holds the state after each step and h_T (..., H) the last one (h0 when T = 0).
    h0 = None is a zero state (the start of a sequence); pass the returned h_T back in as h0 to
    continue a sequence in chunks, which gives the same numbers as one call on the whole sequence.
    The input projection of all T steps is one matmul outside the scan; only the recurrence is
    sequential.
    """
    hidden = gru_hidden_size(params)
    batch = xs.shape[:-2]
    if h0 is None:
        h0 = jnp.zeros(batch + (hidden,), xs.dtype)
    else:
        batch = jnp.broadcast_shapes(batch, h0.shape[:-1])
        h0 = jnp.broadcast_to(h0, batch + (hidden,))
    xi = xs @ params["wi"] + params["bi"]  # (..., T, 3H)
    xi = jnp.broadcast_to(xi, batch + xi.shape[-2:])
    xi_t = jnp.moveaxis(xi, -2, 0)  # scan runs over the leading axis

    def step(h, x_t):
        h = _gru_update(params, h, x_t)
        return h, h

    h_last, hs = jax.lax.scan(step, h0, xi_t, unroll=unroll)
    return jnp.moveaxis(hs, 0, -2), h_last
