"""The recurrent soft-tissue regressor R(gamma, beta) -> latent soft-tissue code (SoftSMPL Section 4.3).

x_t = [normalised gamma_t, normalised beta]  ->  h_t = act(W_in x_t)  ->  g_t = GRU(h_1..t)
      ->  y_t = W_out act(g_t + h_t)   (the shortcut around the GRU layer)
Without the autoregressive path (`ar_order = 0`, the paper's regressor) the code is z_t = y_t. With it,
the normalised code is filtered by a linear autoregression whose coefficients depend on the shape:

    z_t = y_t + sum_k A_k(beta) z_{t-k} + B(beta) x_t + c(beta),    M(beta) = M_0 + sum_b beta_b M_b

(x_t, beta normalised). This is the Dyna-style model's structure (damped linear oscillators driven by
the motion) with the GRU as a nonlinear residual; `init_autoregression` fits A, B, c by ridge least
squares before training, so training starts from the linear model and the GRU learns what it misses.
The GRU state and the past codes are zero at the start of every sequence. Normalisation statistics of
gamma, beta and the target codes live in the params, so `apply` takes raw descriptors and returns codes
in the soft-tissue autoencoder's latent space. Training loss: L_pos + L_vel + L_acc on the codes.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jsoft import nn
from jsoft.models.dyna_baseline import ar_spectral_radius

ACTIVATION = "elu"  # fixed, so the params alone define the forward pass (no config at apply time)


class RegressorConfig(NamedTuple):
    """Sizes of the regressor, used by `init` only: the forward pass reads them from the param shapes."""

    hidden: int = 256
    ar_order: int = 0  # past codes the linear autoregressive path reads (0: no such path)


def _stats(x, axes):
    # The floor keeps features that barely vary in training (e.g. the root's up vector on level ground)
    # from being multiplied by huge factors on new motions.
    return {"mean": jnp.mean(x, axes), "std": jnp.maximum(jnp.std(x, axes), 1e-2)}


def init(key, config: RegressorConfig, gamma, beta, z) -> dict:
    """Params sized and normalised from training data: gamma (N, T, D), beta (N, B), codes z (N, T, L).

    The autoregressive path (ar_order > 0) starts at zero: `init_autoregression` fits it.
    """
    d, b, latent = gamma.shape[-1], beta.shape[-1], z.shape[-1]
    k1, k2, k3 = jax.random.split(key, 3)
    params = {
        "norm": {"gamma": _stats(gamma, (0, 1)), "beta": _stats(beta, 0), "z": _stats(z, (0, 1))},
        "inp": nn.init_dense(k1, d + b, config.hidden),
        "gru": nn.init_gru(k2, config.hidden, config.hidden),
        "out": nn.init_dense(k3, config.hidden, latent, scale=0.1),
    }
    if config.ar_order:
        # S = 1 + B coefficient sets s: the shape-independent one, then one slope per shape parameter.
        # a[k, j, s, i] weighs z_{t-k-1}[j] in z_t[i], b[d, s, i] weighs x_t[d]: laid out so that both
        # reshape for free into one matmul over all sets.
        bn = (beta - params["norm"]["beta"]["mean"]) / params["norm"]["beta"]["std"]
        params["ar"] = {"a": jnp.zeros((config.ar_order, latent, 1 + b, latent)),
                        "b": jnp.zeros((d, 1 + b, latent)), "c": jnp.zeros((1 + b, latent)),
                        "lo": jnp.min(bn, 0), "hi": jnp.max(bn, 0)}
    return params


def num_betas(params) -> int:
    """B, the number of shape parameters the regressor was trained with (and reads)."""
    return params["norm"]["beta"]["mean"].shape[-1]


def cut_beta(params, beta):
    """beta (..., B') -> (..., B): the first B = `num_betas` entries, the ones the regressor reads."""
    return beta[..., :num_betas(params)]


def gamma_size(params) -> int:
    """D, the size of the motion descriptor the regressor reads."""
    return params["norm"]["gamma"]["mean"].shape[-1]


def latent_size(params) -> int:
    """L, the size of the soft-tissue codes it returns."""
    return params["norm"]["z"]["mean"].shape[-1]


def _normalised(params, gamma, beta):
    """Normalised descriptor (..., T, D) and shape (..., B) (beta cut to the training size)."""
    beta = cut_beta(params, beta)
    g = (gamma - params["norm"]["gamma"]["mean"]) / params["norm"]["gamma"]["std"]
    bn = (beta - params["norm"]["beta"]["mean"]) / params["norm"]["beta"]["std"]
    return g, bn


def ar_order(params) -> int:
    """Past codes the autoregressive path reads (0: no such path)."""
    return params["ar"]["a"].shape[0] if "ar" in params else 0


def _ar_weights(params, bn):
    """Weights (..., 1 + B) of the coefficient sets at normalised shape bn (..., B): [1, clip(bn)].

    bn is clipped to the box of the training shapes: a linear family of autoregressions that is stable on
    the training bodies can turn unstable a little outside them (a body heavier than any in training then
    diverges). Outside the box the GRU, which reads the unclipped shape, carries the trend.
    """
    bn = jnp.clip(bn, params["ar"]["lo"], params["ar"]["hi"])
    return jnp.concatenate([jnp.ones(bn.shape[:-1] + (1,), bn.dtype), bn], -1)


def _ar_drive(params, g_in, w):
    """B(beta) x_t + c(beta) (..., T, L) for normalised x (..., T, D) and set weights w (..., 1 + B)."""
    ar = params["ar"]
    d, s, latent = ar["b"].shape
    per_set = (g_in @ ar["b"].reshape(d, s * latent)).reshape(g_in.shape[:-1] + (s, latent))
    return jnp.einsum("...s,...tsl->...tl", w, per_set) + (w @ ar["c"])[..., None, :]


def _ar_step(params, w, past, u):
    """z_t = u_t + sum_k A_k(beta) z_{t-k}: past (..., order, L) newest first -> (z_t (..., L), new past).

    The past codes meet the (1 + B) shared coefficient sets in one matmul, then the set weights mix the
    results: many avatars with different shapes then read order (1 + B) L^2 numbers, not one A each.
    """
    a = params["ar"]["a"]
    order, latent, s = a.shape[:3]
    flat = a.reshape(order * latent, s * latent)
    per_set = (past.reshape(past.shape[:-2] + (-1,)) @ flat).reshape(past.shape[:-2] + (s, latent))
    z = u + jnp.einsum("...s,...si->...i", w, per_set)
    return z, jnp.concatenate([z[..., None, :], past[..., :-1, :]], -2)


def init_autoregression(params, data, ridges=(1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0), max_radius: float = 0.995):
    """Fit the autoregressive path (A, B, c) by ridge least squares; returns (params, report).

    data: training windows {"gamma" (N, W, D), "beta" (N, B), "z" (N, W, L), "mask" (N, W)}. The rows
    are teacher-forced (true past codes); each ridge weight's model then runs free (feeding itself, GRU
    output zero) over the windows and the one with the smallest masked code error wins, among those
    whose autoregression is stable (companion spectral radius < max_radius) at every training shape.
    The weights reach 100 x the Gram matrix's mean diagonal: with few training bodies the shape-linear
    family can be unstable at a corner of the training box for every weight up to 1 (the default data of
    issue 21's split), and a heavier ridge shrinks A towards zero, where the family is stable.
    """
    order = ar_order(params)
    g, bn = (np.asarray(x, np.float64) for x in _normalised(params, data["gamma"], data["beta"]))
    z, z_std = np.asarray(data["z"]), np.asarray(params["norm"]["z"]["std"])
    zn = (z - np.asarray(params["norm"]["z"]["mean"])) / z_std
    m = np.asarray(data["mask"]) > 0
    n, w, latent = zn.shape
    keep = m[:, order:].copy()
    past = []
    for k in range(1, order + 1):
        keep &= m[:, order - k: w - k]
        past.append(zn[:, order - k: w - k])
    ones = np.ones(keep.shape + (1,))
    base = np.concatenate(past + [g[:, order:], ones], -1)[keep]  # rows [z_{t-1} .. z_{t-order}, x_t, 1]
    shape = np.concatenate([np.ones((n, 1)), bn], -1)  # set weights [1, bn] of each window
    row_shape = np.broadcast_to(shape[:, None, :], keep.shape + shape.shape[-1:])[keep]
    rows = (row_shape[:, :, None] * base[:, None, :]).reshape(len(base), -1)  # one block per coefficient set
    target = zn[:, order:][keep]
    gram, rhs = rows.T @ rows, rows.T @ target
    scale = np.trace(gram) / len(gram)
    d = g.shape[-1]
    silent = {**params, "out": jax.tree_util.tree_map(jnp.zeros_like, params["out"])}
    run = jax.jit(lambda p: apply(p, data["gamma"], data["beta"])[0])
    shapes = list(np.unique(bn, axis=0))
    lo, hi = np.asarray(params["ar"]["lo"]), np.asarray(params["ar"]["hi"])
    if len(lo) <= 6:  # and the corners of the training box, where the clipped family is most extreme
        shapes += [np.where(np.array(c), hi, lo) for c in np.ndindex(*(2,) * len(lo))]
    report, best = {"candidates": []}, None
    for lam in ridges:
        sol = np.linalg.solve(gram + lam * scale * np.eye(len(gram)), rhs).reshape(shape.shape[-1], -1, latent)
        ar = {"a": sol[:, : order * latent].reshape(-1, order, latent, latent).transpose(1, 2, 0, 3),
              "b": sol[:, order * latent: order * latent + d].transpose(1, 0, 2), "c": sol[:, -1]}
        ar = {**params["ar"], **{k: jnp.asarray(v, jnp.float32) for k, v in ar.items()}}
        radius = max(companion_radius({"ar": ar}, b) for b in shapes)
        err = np.inf
        if radius < max_radius:
            err = float(np.mean(((np.asarray(run({**silent, "ar": ar})) - z) / z_std)[m] ** 2))
        report["candidates"].append({"ridge": lam, "rollout_mse": err, "spectral_radius": radius})
        if np.isfinite(err) and (best is None or err < best[0]):
            best = (err, lam, ar)
    if best is None:
        raise FloatingPointError("every ridge weight gave an unstable autoregression; widen `ridges`")
    report.update({"ridge": best[1], "rollout_mse": best[0]})
    return {**params, "ar": best[2]}, report


def companion_radius(params, bn) -> float:
    """Largest |eigenvalue| of the autoregression's companion matrix at normalised shape bn (B,)."""
    w = np.asarray(_ar_weights(params, jnp.asarray(bn, jnp.float32)), np.float64)
    return ar_spectral_radius(np.einsum("s,kjsi->kij", w, np.asarray(params["ar"]["a"], np.float64)))


def _inputs(params, g, bn):
    """h (..., T, H) = act(W_in [g, bn]) for normalised g (..., T, D), bn (..., B)."""
    bn = jnp.broadcast_to(bn[..., None, :], g.shape[:-1] + bn.shape[-1:])
    act = nn.activation(ACTIVATION)
    return act(nn.apply_dense(params["inp"], jnp.concatenate([g, bn], -1)))


def _readout(params, g, h):
    """Normalised GRU output y (..., L)."""
    act = nn.activation(ACTIVATION)
    return nn.apply_dense(params["out"], act(g + h))


def _denormalise(params, zn):
    return zn * params["norm"]["z"]["std"] + params["norm"]["z"]["mean"]


def state_size(params) -> int:
    """Size of the streaming state: the GRU's, plus the last ar_order normalised codes."""
    return nn.gru_hidden_size(params["gru"]) + ar_order(params) * latent_size(params)


def _split_state(params, state):
    h, order = nn.gru_hidden_size(params["gru"]), ar_order(params)
    return state[..., :h], state[..., h:].reshape(state.shape[:-1] + (order, -1)) if order else None


def apply(params, gamma, beta, h0=None):
    """gamma (..., T, D), beta (..., B) -> (codes (..., T, L), final state (..., S), S = `state_size`).

    beta's leading dims broadcast against gamma's; only its first k entries are read (k = the size of
    the training betas). h0 = None starts from the zero state.
    """
    g_in, bn = _normalised(params, gamma, beta)
    h = _inputs(params, g_in, bn)
    order = ar_order(params)
    h_gru, past = (None, None) if h0 is None else _split_state(params, h0)
    g, h_last = nn.apply_gru(params["gru"], h, h_gru)
    y = _readout(params, g, h)
    if not order:
        return _denormalise(params, y), h_last
    w = _ar_weights(params, bn)
    u = y + _ar_drive(params, g_in, w)
    batch = jnp.broadcast_shapes(u.shape[:-2], w.shape[:-1], h_last.shape[:-1])
    past = jnp.zeros(batch + (order, u.shape[-1]), u.dtype) if past is None else jnp.broadcast_to(
        past, batch + past.shape[-2:])
    w = jnp.broadcast_to(w, batch + w.shape[-1:])
    u = jnp.moveaxis(jnp.broadcast_to(u, batch + u.shape[-2:]), -2, 0)

    def ar(past, u_t):
        z, past = _ar_step(params, w, past, u_t)
        return past, z

    past, zn = jax.lax.scan(ar, past, u)
    h_last = jnp.broadcast_to(h_last, batch + h_last.shape[-1:])
    state = jnp.concatenate([h_last, past.reshape(batch + (-1,))], -1)
    return _denormalise(params, jnp.moveaxis(zn, 0, -2)), state


def step(params, state, gamma_t, beta):
    """One streaming step: state (..., S), gamma_t (..., D), beta (..., B) -> (new state, code (..., L))."""
    g_in, bn = _normalised(params, gamma_t[..., None, :], beta)  # g_in (..., 1, D): a sequence of one frame
    h = _inputs(params, g_in, bn)[..., 0, :]
    h_gru, past = _split_state(params, state)
    g = nn.apply_gru_cell(params["gru"], h_gru, h)
    y = _readout(params, g, h)
    if not ar_order(params):
        return g, _denormalise(params, y)
    w = _ar_weights(params, bn)
    zn, past = _ar_step(params, w, past, y + _ar_drive(params, g_in, w)[..., 0, :])
    return jnp.concatenate([g, past.reshape(past.shape[:-2] + (-1,))], -1), _denormalise(params, zn)


def loss(params, batch, key=None):
    """L_pos + L_vel + L_acc on normalised codes; batch {"gamma" (N,T,D), "beta" (N,B), "z" (N,T,L), "mask" (N,T)}.

    Velocities and accelerations are first and second differences in frames; the mask drops padded
    frames (and differences that touch them).
    """
    # Normalisation statistics and the shape box are data, not weights.
    params = {**params, "norm": jax.lax.stop_gradient(params["norm"])}
    if "ar" in params:
        params["ar"] = {**params["ar"], "lo": jax.lax.stop_gradient(params["ar"]["lo"]),
                        "hi": jax.lax.stop_gradient(params["ar"]["hi"])}
    pred, _ = apply(params, batch["gamma"], batch["beta"])
    std = params["norm"]["z"]["std"]
    e = (pred - batch["z"]) / std
    m = batch.get("mask", jnp.ones(e.shape[:-1], e.dtype))[..., None]
    m1 = m[..., 1:, :] * m[..., :-1, :]
    m2 = m1[..., 1:, :] * m1[..., :-1, :]
    ev = e[..., 1:, :] - e[..., :-1, :]
    ea = ev[..., 1:, :] - ev[..., :-1, :]
    mse = lambda err, mask: jnp.sum(mask * err**2) / jnp.maximum(jnp.sum(mask) * err.shape[-1], 1.0)  # noqa: E731
    terms = {"pos": mse(e, m), "vel": mse(ev, m1), "acc": mse(ea, m2)}
    return terms["pos"] + terms["vel"] + terms["acc"], terms
