"""The recurrent soft-tissue regressor R(gamma, beta) -> latent soft-tissue code (SoftSMPL Section 4.3).

x_t = [normalised gamma_t, normalised beta]  ->  h_t = act(W_in x_t)  ->  g_t = GRU(h_1..t)
      ->  z_t = W_out act(g_t + h_t)   (the shortcut around the GRU layer)
The GRU state is zero at the start of every sequence. Normalisation statistics of gamma, beta and the
target codes live in the params, so `apply` takes raw descriptors and returns codes in the soft-tissue
autoencoder's latent space. Training loss: L_pos + L_vel + L_acc on the codes.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jsoft import nn


class RegressorConfig(NamedTuple):
    hidden: int = 256
    activation: str = "elu"


def _stats(x, axes):
    # The floor keeps features that barely vary in training (e.g. the root's up vector on level ground)
    # from being multiplied by huge factors on new motions.
    return {"mean": jnp.mean(x, axes), "std": jnp.maximum(jnp.std(x, axes), 1e-2)}


def init(key, config: RegressorConfig, gamma, beta, z) -> dict:
    """Params sized and normalised from training data: gamma (N, T, D), beta (N, B), codes z (N, T, L)."""
    d, b, latent = gamma.shape[-1], beta.shape[-1], z.shape[-1]
    k1, k2, k3 = jax.random.split(key, 3)
    return {
        "norm": {"gamma": _stats(gamma, (0, 1)), "beta": _stats(beta, 0), "z": _stats(z, (0, 1))},
        "inp": nn.init_dense(k1, d + b, config.hidden),
        "gru": nn.init_gru(k2, config.hidden, config.hidden),
        "out": nn.init_dense(k3, config.hidden, latent, scale=0.1),
    }


def _inputs(params, gamma, beta, config: RegressorConfig):
    # A model trained on the first k shape parameters reads those of any longer beta.
    beta = beta[..., : params["norm"]["beta"]["mean"].shape[-1]]
    g = (gamma - params["norm"]["gamma"]["mean"]) / params["norm"]["gamma"]["std"]
    bn = (beta - params["norm"]["beta"]["mean"]) / params["norm"]["beta"]["std"]
    bn = jnp.broadcast_to(bn[..., None, :], g.shape[:-1] + bn.shape[-1:])
    act = nn.activation(config.activation)
    return act(nn.apply_dense(params["inp"], jnp.concatenate([g, bn], -1)))


def _readout(params, g, h, config: RegressorConfig):
    act = nn.activation(config.activation)
    zn = nn.apply_dense(params["out"], act(g + h))
    return zn * params["norm"]["z"]["std"] + params["norm"]["z"]["mean"]


def state_size(params) -> int:
    return nn.gru_hidden_size(params["gru"])


def apply(params, gamma, beta, h0=None, config: RegressorConfig = RegressorConfig()):
    """gamma (..., T, D), beta (..., B) -> (codes (..., T, L), final GRU state (..., H)).

    beta's leading dims broadcast against gamma's; only its first k entries are read (k = the size of
    the training betas). h0 = None starts from the zero state.
    """
    h = _inputs(params, gamma, beta, config)
    g, h_last = nn.apply_gru(params["gru"], h, h0)
    return _readout(params, g, h, config), h_last


def step(params, state, gamma_t, beta, config: RegressorConfig = RegressorConfig()):
    """One streaming step: state (..., H), gamma_t (..., D), beta (..., B) -> (new state, code (..., L))."""
    h = _inputs(params, gamma_t[..., None, :], beta, config)[..., 0, :]
    g = nn.apply_gru_cell(params["gru"], state, h)
    return g, _readout(params, g, h, config)


def loss(params, batch, key=None, config: RegressorConfig = RegressorConfig()):
    """L_pos + L_vel + L_acc on normalised codes; batch {"gamma" (N,T,D), "beta" (N,B), "z" (N,T,L), "mask" (N,T)}.

    Velocities and accelerations are first and second differences in frames; the mask drops padded
    frames (and differences that touch them).
    """
    pred, _ = apply(params, batch["gamma"], batch["beta"], None, config)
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
