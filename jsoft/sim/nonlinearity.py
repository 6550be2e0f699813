"""How nonlinear a set of simulated offsets is (fem.md target 9): held-out reconstruction error of PCA and
of the PCA-initialised autoencoder (`jsoft.models.soft_ae`, trained with `jsoft.train.fit`) at the same
subspace sizes. A field of independent linear oscillators lives in a linear subspace, where the autoencoder
gains nothing over PCA; the paper's real data gave it 12-21 %.

    out = subspace_errors(train, test, faces, sizes=(25, 50, 100), steps=600)
    out["rows"]  ->  [{"size", "pca_mm", "ae_mm", "gain"}, ...]
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class Offsets(NamedTuple):
    """Frames of offsets with the rest shape each was simulated on: delta (N, V, 3) float32 metres,
    subject (N,) int32 index into rest (S, V, 3)."""

    delta: np.ndarray
    subject: np.ndarray
    rest: np.ndarray


def supported_sizes(sizes, frames: int, factor: int = 2) -> list[int]:
    """The subspace sizes a training set of `frames` frames supports: the autoencoder's PCA layers need
    factor x size components, at most frames - 1 (sizes above are clipped to that, duplicates dropped)."""
    top = (frames - 1) // factor
    return sorted({min(int(s), top) for s in sizes if top >= 1})


def mean_error_mm(reconstruct, delta, chunk: int = 512) -> float:
    """Mean per-vertex error |rec - delta| (mm) over frames delta (N, V, 3) of a jit-able reconstruction."""
    fn = jax.jit(lambda d: jnp.sum(jnp.mean(jnp.linalg.norm(reconstruct(d) - d, axis=-1), -1)))
    total = sum(float(fn(jnp.asarray(delta[i:i + chunk]))) for i in range(0, len(delta), chunk))
    return 1000.0 * total / max(len(delta), 1)


def train_autoencoder(train: Offsets, faces, pca, latent: int, steps: int, batch: int = 128, hidden: int = 256,
                      units: int = 2, learning_rate: float = 1e-4, lambda_norm: float = 1.0, seed: int = 0,
                      normal_frames: int | None = 32):
    """(params, history) of a soft_ae of `latent` codes and 2 x latent PCA directions, started from `pca` (at
    least that many components) and trained `steps` Adam steps (cosine decay to 0.1 x the rate); the normal
    term on `normal_frames` samples of each batch, as the ae stage's default."""
    from jsoft.models import soft_ae
    from jsoft.train import TrainConfig

    config = soft_ae.SoftAEConfig(latent=latent, pca_dim=2 * latent, hidden=hidden, units=units, dropout=0.1,
                                  lambda_norm=lambda_norm, train_pca=True, normal_frames=normal_frames)
    batch = min(batch, len(train.delta))
    per_epoch = len(train.delta) // batch
    tc = TrainConfig(epochs=math.ceil(steps / per_epoch), batch_size=batch, learning_rate=learning_rate, seed=seed,
                     schedule="cosine", decay_steps=steps, final_lr_scale=0.1, checkpoint_every=10 ** 9)
    params, history = soft_ae.train(config, pca, train.delta, train.subject, train.rest, faces, tc, seed,
                                    stop_after=steps, progress=False, desc=f"nonlinearity-ae-{latent}")
    return params, history


def subspace_errors(train: Offsets, test: Offsets, faces, sizes=(25, 50, 100), steps: int = 600, seed: int = 0,
                    **ae) -> dict:
    """Held-out mean vertex error (mm) of PCA and of the autoencoder at each supported size.

    Both are fitted on `train` and scored on `test` (other sequences). "gain" = 1 - ae / pca (the paper:
    0.12-0.21); "signal_mm" = mean |Delta| of the test frames (the error of reconstructing zero). steps = 0
    leaves the autoencoder out (its entries None)."""
    from jsoft.models import pca as pca_lib
    from jsoft.models import soft_ae

    used = supported_sizes(sizes, len(train.delta))
    out = {"sizes_asked": [int(s) for s in sizes], "sizes": used, "steps": int(steps),
           "train_frames": int(len(train.delta)), "test_frames": int(len(test.delta)),
           "signal_mm": 1000.0 * float(np.linalg.norm(test.delta, axis=-1).mean()), "rows": []}
    if not used or not len(test.delta):
        return out
    flat = jnp.asarray(train.delta.reshape(len(train.delta), -1))
    full = pca_lib.fit(flat, 2 * max(used), key=jax.random.key(seed))
    for size in used:
        pca = pca_lib.truncate(full, size)
        pca_mm = mean_error_mm(lambda d, p=pca: pca_lib.reconstruct(p, d.reshape(d.shape[0], -1)).reshape(d.shape),
                               test.delta)
        row = {"size": size, "pca_mm": pca_mm, "ae_mm": None, "gain": None, "final_loss": None}
        if steps > 0:  # steps = 0: PCA only
            params, history = train_autoencoder(train, faces, full, size, steps, seed=seed, **ae)
            row["ae_mm"] = soft_ae.mean_error_mm(params, test.delta)
            row["gain"] = 1.0 - row["ae_mm"] / max(pca_mm, 1e-12)
            row["final_loss"] = float(history["loss"][-1]) if len(history["loss"]) else None
        out["rows"].append(row)
    return out
