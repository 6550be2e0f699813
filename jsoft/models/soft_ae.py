"""The soft-tissue autoencoder E_soft / D_soft (SoftSMPL Sec. 3.2), PCA-initialised after Fulton et al.

Offsets Delta (V, 3) live in the rest space of the shaped body. Both networks are fully connected
and built from residual units (`jsoft.nn`); the encoder's first layer and the decoder's last layer
are initialised with a P-component PCA of the training offsets, P = `pca_dim` >= L = `latent`:

    encoder:  x = vec(Delta) (D = 3V)
              c = ((x - mean) @ W_pca_in) / scale          W_pca_in (D, P)  <- PCA components.T
              c = residual units (width P) (c)             branches start at zero: identity
              z = c @ W_down + b_down                      W_down (P, L)    <- [I_L; 0]
    decoder:  y = z @ W_up + b_up                          W_up (L, P)      <- [I_L, 0]
              y = residual units (width P) (y)             branches start at zero: identity
              Delta_rec = (y * scale) @ W_pca_out + b_out + mean   W_pca_out (P, D) <- components

so the UNTRAINED autoencoder is exactly the L-component PCA reconstruction (the whitening `scale`
cancels) and training starts from the linear optimum. P > L matters: a decoder whose last layer reads an
L-wide vector can only output an L-dimensional affine subspace, which PCA already fits optimally
in the squared error; the P - L extra PCA directions are where the decoder's nonlinear
corrections live. The normalisation statistics `norm` = {mean (D,), scale (P,) = the PCA
standard deviations} are part of the params, fixed (no gradient flows into them; train with
weight_decay = 0 or they would decay).

Inference cost is dominated by W_pca_out (P x 3V), a single dense matmul; `for_inference(params)`
folds the fixed scale, bias and mean into it (and can store it in half precision).
"""
from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jsoft import nn
from jsoft.body.geometry import face_normals
from jsoft.errors import ConfigError
from jsoft.models import pca as pca_lib

Array = jax.Array
ACTIVATION = "elu"  # fixed so encode/decode need no config; smooth, keeps the decoded manifold smooth


class SoftAEConfig(NamedTuple):
    """Hyper-parameters of the soft-tissue autoencoder (static; stored in checkpoint meta)."""

    latent: int = 50
    pca_dim: int | None = None  # width P of the PCA layers and residual units; None -> 2 * latent
    hidden: int = 256  # inner width of each residual unit
    units: int = 2  # residual units in the encoder, and again in the decoder
    dropout: float = 0.1  # on the residual units' hidden layers, training only
    lambda_norm: float = 1000.0
    train_pca: bool = True  # False freezes the PCA layers (the paper only says it initialises them)
    # L_norm on the first k samples of each batch (None: all). Batches are shuffled, so it estimates the
    # batch's mean without bias; the normals cost most of a CPU step, more than linearly in the batch.
    normal_frames: int | None = None

    @property
    def width(self) -> int:
        """P, the resolved pca_dim."""
        return 2 * self.latent if self.pca_dim is None else self.pca_dim


def check_config(config: SoftAEConfig) -> None:
    """ConfigError for impossible sizes or rates."""
    if config.latent < 1:
        raise ConfigError(None, f"ae.latent = {config.latent}", "latent >= 1")
    if config.width < config.latent:
        raise ConfigError(None, f"ae.pca_dim = {config.width} is smaller than ae.latent = {config.latent}",
                          "pca_dim >= latent")
    if config.hidden < 1 or config.units < 0:
        raise ConfigError(None, f"ae.hidden = {config.hidden}, ae.units = {config.units}", "hidden >= 1, units >= 0")
    if not 0.0 <= config.dropout < 1.0:
        raise ConfigError(None, f"ae.dropout = {config.dropout}", "0 <= dropout < 1")
    if config.lambda_norm < 0:
        raise ConfigError(None, f"ae.lambda_norm = {config.lambda_norm}", "lambda_norm >= 0")
    if config.normal_frames is not None and (isinstance(config.normal_frames, bool) or config.normal_frames < 1):
        raise ConfigError(None, f"ae.normal_frames = {config.normal_frames!r}", "null or an integer >= 1")


def init(key: Array, config: SoftAEConfig, pca_or_data: dict | Array) -> dict:
    """Params of an autoencoder whose untrained output is the L-component PCA reconstruction.

    pca_or_data: a `jsoft.models.pca` fit with at least P components (its first P are used), or
    training offsets (N, V, 3) / (N, 3V) to fit one on.
    """
    check_config(config)
    width = config.width
    k_pca, k_enc, k_dec = jax.random.split(key, 3)
    if isinstance(pca_or_data, dict):
        pca = pca_or_data
        if pca_lib.dim(pca) < width:
            raise ConfigError(None, f"the PCA has {pca_lib.dim(pca)} components", f"at least pca_dim = {width}")
        pca = pca_lib.truncate(pca, width)
    else:
        data = jnp.asarray(pca_or_data, jnp.float32)
        pca = pca_lib.fit(data.reshape(data.shape[0], -1), width, key=k_pca)
    comps = jnp.asarray(pca["components"], jnp.float32)  # (P, D)
    if comps.shape[1] % 3:
        raise ConfigError(None, f"PCA feature size {comps.shape[1]} is not 3 * V", "offsets of shape (V, 3)")
    return _build(k_enc, k_dec, comps, jnp.asarray(pca["variance"], jnp.float32),
                  jnp.asarray(pca["mean"], jnp.float32), config)


@partial(jax.jit, static_argnames="config")
def _build(k_enc: Array, k_dec: Array, comps: Array, variance: Array, mean: Array, config: SoftAEConfig) -> dict:
    """The param tree around a PCA basis comps (P, D); one compiled call instead of many small ones."""
    width, latent = config.width, config.latent
    d = comps.shape[1]
    std = jnp.sqrt(jnp.maximum(variance, 0.0))
    # A floor keeps whitening finite for directions with (numerically) no variance.
    scale = jnp.maximum(std, 1e-6 * std[0] + 1e-12)
    select = jnp.eye(width, latent, dtype=jnp.float32)  # (P, L) = [I_L; 0]
    encoder = {
        "pca": {"w": comps.T},
        "res": nn.init_residual_stack(k_enc, config.units, width, config.hidden),
        "down": {"w": select, "b": jnp.zeros((latent,), jnp.float32)},
    }
    decoder = {
        "up": {"w": select.T, "b": jnp.zeros((width,), jnp.float32)},
        "res": nn.init_residual_stack(k_dec, config.units, width, config.hidden),
        "pca": {"w": comps, "b": jnp.zeros((d,), jnp.float32)},
    }
    return {"norm": {"mean": mean, "scale": scale}, "encoder": encoder, "decoder": decoder}


def latent_size(params: dict) -> int:
    """L, the size of the soft-tissue codes (read from the decoder, which every model has)."""
    return params["decoder"]["up"]["w"].shape[0]


def num_vertices(params: dict) -> int:
    """V, the vertices of the offsets it decodes."""
    return params["norm"]["mean"].shape[0] // 3


def _res_config(dropout: float) -> nn.ResidualConfig:
    return nn.ResidualConfig(activation=ACTIVATION, dropout=dropout)


def _split(key: Array | None) -> tuple[Array | None, Array | None]:
    return (None, None) if key is None else tuple(jax.random.split(key))


def encode(params: dict, delta: Array, *, key: Array | None = None, dropout: float = 0.0,
           train_pca: bool = True) -> Array:
    """E_soft: offsets delta (..., V, 3) -> latent codes (..., L). Dropout only with a `key`."""
    norm = jax.lax.stop_gradient(params["norm"])
    enc = params["encoder"]
    w_pca = enc["pca"]["w"] if train_pca else jax.lax.stop_gradient(enc["pca"]["w"])
    x = delta.reshape(delta.shape[:-2] + (-1,))
    c = ((x - norm["mean"]) @ w_pca) / norm["scale"]
    c = nn.apply_residual_stack(enc["res"], c, _res_config(dropout), key=key)
    return nn.apply_dense(enc["down"], c)


def decode(params: dict, z: Array, *, key: Array | None = None, dropout: float = 0.0,
           train_pca: bool = True) -> Array:
    """D_soft: latent codes z (..., L) -> offsets (..., V, 3). Dropout only with a `key`.

    Works on trained params and on `for_inference` ones (same numbers up to float rounding).
    """
    dec = params["decoder"]
    y = decoder_features(params, z, key=key, dropout=dropout)
    if "folded" in dec:
        w = dec["folded"]  # (P + 1, 3V): the last row is the bias, read by a constant 1 appended to y,
        y = jnp.concatenate([y, jnp.ones(y.shape[:-1] + (1,), y.dtype)], -1)  # so it rides inside the matmul
        x = jnp.dot(y.astype(w.dtype), w, preferred_element_type=jnp.float32)
        return x.reshape(x.shape[:-1] + (-1, 3))
    norm = jax.lax.stop_gradient(params["norm"])
    last = dec["pca"] if train_pca else jax.lax.stop_gradient(dec["pca"])
    x = nn.apply_dense(last, y * norm["scale"]) + norm["mean"]  # the one big matmul, P x 3V
    return x.reshape(x.shape[:-1] + (-1, 3))


def decoder_features(params: dict, z: Array, *, key: Array | None = None, dropout: float = 0.0) -> Array:
    """The decoder up to its last layer: z (..., L) -> (..., P), what `last_layer` multiplies."""
    dec = params["decoder"]
    y = nn.apply_dense(dec["up"], z)
    return nn.apply_residual_stack(dec["res"], y, _res_config(dropout), key=key)


def last_layer(params: dict) -> Array:
    """The decoder's one big weight: (P, 3V), or (P + 1, 3V) with the bias as its last row once folded
    (`for_inference`); the rest of the decoder is small next to it."""
    dec = params["decoder"]
    return dec["folded"] if "folded" in dec else dec["pca"]["w"]


def reconstruct(params: dict, delta: Array, *, key: Array | None = None, dropout: float = 0.0,
                train_pca: bool = True) -> Array:
    """decode(encode(delta)): (..., V, 3) -> (..., V, 3)."""
    k_enc, k_dec = _split(key)
    z = encode(params, delta, key=k_enc, dropout=dropout, train_pca=train_pca)
    return decode(params, z, key=k_dec, dropout=dropout, train_pca=train_pca)


def for_inference(params: dict, dtype=jnp.float32) -> dict:
    """A copy of params whose decoder has its fixed affine parts folded into the last layer.

    (y * scale) @ W + b + mean = y @ (scale[:, None] * W) + (b + mean): one (P + 1, 3V) weight
    `decoder.folded`, so the (..., 3V) output is written once instead of going through two more
    full-size element-wise passes. `dtype` (float16 / bfloat16) stores it in half precision (float32
    accumulation); on CPUs without native half-precision matmuls that is slower, not faster.
    Inference only: the encoder is kept, training code needs the unfolded params.
    """
    norm, dec = params["norm"], params["decoder"]
    if "folded" in dec:
        return params
    w = jnp.concatenate([norm["scale"][:, None] * dec["pca"]["w"], (dec["pca"]["b"] + norm["mean"])[None]], 0)
    return {**params, "decoder": {"up": dec["up"], "res": dec["res"], "folded": w.astype(dtype)}}


# ---------------------------------------------------------------------------------------------
# loss

def _safe_norm(x: Array, axis: int = -1) -> Array:
    """Euclidean norm with a zero (not NaN) gradient at 0."""
    sq = jnp.sum(x * x, axis=axis)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def surface_error(delta: Array, delta_rec: Array) -> Array:
    """L_surf: mean per-vertex Euclidean error; (..., V, 3) x2 -> () (in the offsets' units)."""
    return jnp.mean(_safe_norm(delta - delta_rec))


def normal_error(rest: Array, delta: Array, delta_rec: Array, faces: Array) -> Array:
    """L_norm: mean over faces (and batch) of |1 - N_f(rest + delta) . N_f(rest + delta_rec)|.

    rest (..., V, 3) are the unposed shaped vertices T + B_S(beta) carrying the offsets.
    """
    n_true = face_normals(rest + delta, faces)
    n_rec = face_normals(rest + delta_rec, faces)
    return jnp.mean(jnp.abs(1.0 - jnp.sum(n_true * n_rec, axis=-1)))


def loss(params: dict, batch: dict, key: Array | None, config: SoftAEConfig, faces: Array
         ) -> tuple[Array, dict[str, Array]]:
    """L_rec = L_surf + lambda_norm * L_norm on a batch -> (loss, {"surf", "norm"}).

    batch: {"delta": (B, V, 3) offsets, "rest": (B, V, 3) or (V, 3) rest vertices of each sample's
    body}; L_norm reads the first config.normal_frames samples only. `key` turns on dropout (config.dropout); use it with
    `functools.partial(loss, config=config, faces=faces)` as `jsoft.train.fit`'s loss_fn.
    """
    delta, rest = batch["delta"], batch["rest"]
    rec = reconstruct(params, delta, key=key, dropout=config.dropout, train_pca=config.train_pca)
    surf = surface_error(delta, rec)
    k = config.normal_frames
    if k is not None and delta.ndim == 3 and delta.shape[0] > k:
        delta, rec, rest = delta[:k], rec[:k], rest[:k] if rest.ndim == 3 else rest
    norm = normal_error(rest, delta, rec, faces)
    return surf + config.lambda_norm * norm, {"surf": surf, "norm": norm}


@jax.jit
def _error_sum(params: dict, delta: Array) -> Array:
    return jnp.sum(jnp.mean(jnp.linalg.norm(reconstruct(params, delta) - delta, axis=-1), -1))


def mean_error_mm(params: dict, delta, chunk: int = 512) -> float:
    """Mean per-vertex reconstruction error (mm) over frames delta (N, V, 3), in chunks of frames (compiled
    once per chunk shape: the params are an argument)."""
    total = sum(float(_error_sum(params, jnp.asarray(delta[i:i + chunk]))) for i in range(0, len(delta), chunk))
    return 1000.0 * total / max(len(delta), 1)


def train(config: SoftAEConfig, pca, delta, subject, rests, faces, train_config, seed: int = 0, **fit_kw):
    """TrainResult (params, history) of an autoencoder started from `pca` and trained by `jsoft.train.fit`:
    delta (F, V, 3) offsets of rest shapes rests[subject] ((B, V, 3), subject (F,) int); fit_kw go to fit."""
    from jsoft.train import fit

    params = init(jax.random.key(seed), config, pca)
    rests_j, faces_j = jnp.asarray(rests), jnp.asarray(faces)

    def loss_fn(p, batch, key):
        return loss(p, {"delta": batch["delta"], "rest": rests_j[batch["subject"]]}, key, config, faces_j)

    return fit(loss_fn, params, {"delta": delta, "subject": subject}, train_config, **fit_kw)
