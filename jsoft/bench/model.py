"""The model that is timed: RUN/model.msgpack, or an untrained one built with the networks' real `init`s.

The speed does not depend on the weights' values, so an untrained model at the default sizes on the
default body times what a trained one would.
"""
from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import jsoft
from jsoft.models import pose_ae, regressor, soft_ae


class ModelSizes(NamedTuple):
    """Network sizes for a built (untrained) model; the defaults are the networks' default configs."""

    pose_latent: int = 10
    pose_hidden: int = 256
    pose_units: int = 2
    mesh_pcs: int = 128
    soft_latent: int = 50
    soft_pca_dim: int | None = None  # None -> 2 * soft_latent
    soft_hidden: int = 256
    soft_units: int = 2
    reg_hidden: int = 256
    reg_ar_order: int = 4  # the default regress config's autoregressive path


TINY = ModelSizes(pose_latent=4, pose_hidden=16, pose_units=1, mesh_pcs=8, soft_latent=4, soft_hidden=8,
                  soft_units=1, reg_hidden=16)


def synthetic_walk(num_joints: int, frames: int, fps: float = 60.0, seed: int = 0):
    """theta (T, K, 3), trans (T, 3): every joint swinging at its own phase, the root moving forward."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames, dtype=np.float32)[:, None, None] / fps
    amp = rng.uniform(0.05, 0.4, (1, num_joints, 3))
    phase = rng.uniform(0, 2 * np.pi, (1, num_joints, 3))
    theta = (amp * np.sin(2 * np.pi * 1.2 * t + phase)).astype(np.float32)
    trans = np.stack([0.02 * np.sin(2 * np.pi * t[:, 0, 0]), 0.9 + 0.03 * np.abs(np.sin(2 * np.pi * 1.2 * t[:, 0, 0])),
                      1.4 * t[:, 0, 0]], -1).astype(np.float32)
    return theta, trans


def build_model(body, sizes: ModelSizes = ModelSizes(), seed: int = 0,
                progress: Callable[[str], None] = lambda msg: None) -> dict:
    """{"pose_ae", "regressor", "soft_ae"} params from the real init functions on synthetic data.

    Random poses for the pose AE's mesh basis, smooth random offsets (combinations of the shape
    directions plus noise) for the soft-tissue AE's PCA, a synthetic walk for the regressor's
    normalisation statistics. Untrained: the values do not change the speed. `progress` hears of
    each network (a minute in all on a loaded 2-core CPU).
    """
    rng = np.random.default_rng(seed)
    k_pose, k_soft, k_reg = jax.random.split(jax.random.PRNGKey(seed), 3)
    k, b, v = body.num_joints, body.num_betas, body.num_vertices
    n = max(sizes.mesh_pcs, (sizes.soft_pca_dim or 2 * sizes.soft_latent)) + 32  # PCA needs more samples than components
    theta = (0.3 * rng.normal(size=(n, k, 3))).astype(np.float32)
    progress("  building the pose autoencoder")
    pose_cfg = pose_ae.PoseAEConfig(latent=sizes.pose_latent, hidden=sizes.pose_hidden,
                                    residual_units=sizes.pose_units, mesh_pcs=sizes.mesh_pcs)
    pose_params = pose_ae.init(k_pose, pose_cfg, body, theta)

    progress("  building the soft-tissue autoencoder (PCA of synthetic offsets)")
    sd = np.asarray(body.shapedirs)
    offsets = (np.einsum("vcb,nb->nvc", sd, 0.3 * rng.normal(size=(n, b)))
               + 0.002 * rng.normal(size=(n, v, 3))).astype(np.float32)
    soft_cfg = soft_ae.SoftAEConfig(latent=sizes.soft_latent, pca_dim=sizes.soft_pca_dim, hidden=sizes.soft_hidden,
                                    units=sizes.soft_units)
    soft_params = soft_ae.init(k_soft, soft_cfg, jnp.asarray(offsets))

    progress("  building the regressor")
    walks = [synthetic_walk(k, 60, seed=seed + s) for s in range(2)]
    th = jnp.asarray(np.stack([w[0] for w in walks]))
    tr = jnp.asarray(np.stack([w[1] for w in walks]))
    gamma = jax.jit(jsoft.descriptor, static_argnums=3)({"pose_ae": pose_params}, th, tr, 60.0)
    beta = jnp.asarray(rng.normal(size=(len(walks), b)), jnp.float32)
    codes = soft_ae.encode(soft_params, jnp.asarray(offsets))
    z = codes[np.arange(2 * 60) % n].reshape(2, 60, -1)
    # One compiled call instead of dozens of eagerly dispatched small ops (QR of the GRU kernels, statistics).
    reg_init = jax.jit(regressor.init, static_argnums=1)
    reg_params = reg_init(k_reg, regressor.RegressorConfig(hidden=sizes.reg_hidden, ar_order=sizes.reg_ar_order),
                          gamma, beta, z)
    return {"pose_ae": pose_params, "regressor": reg_params, "soft_ae": soft_params}


def load_model(run: str | os.PathLike | None, body, sizes: ModelSizes = ModelSizes(),
               progress: Callable[[str], None] = print) -> tuple[dict, dict]:
    """(params, description): RUN/model.msgpack when it exists, else a model built by `build_model`."""
    if run is not None:
        path = Path(run) / "model.msgpack" if Path(run).is_dir() else Path(run)
        if path.is_file():
            params, meta = jsoft.load(path)
            return params, {"source": os.fspath(path), "trained": meta.get("trained", True)}
        progress(f"  no model at {path}: building an untrained one")
    t0 = time.perf_counter()
    params = build_model(body, sizes, progress=progress)
    return params, {"source": "built (real init functions, untrained)", "sizes": sizes._asdict(),
                    "build_s": time.perf_counter() - t0}


def model_summary(params: dict) -> dict:
    """Sizes that set the cost: parameter counts per network and the decoder's last layer."""
    count = {k: int(sum(np.size(x) for x in jax.tree_util.tree_leaves(v))) for k, v in params.items()}
    weights = {k: int(sum(np.size(x) * np.dtype(x.dtype).itemsize for x in jax.tree_util.tree_leaves(v)))
               for k, v in params.items()}
    shape = [int(s) for s in soft_ae.last_layer(params["soft_ae"]).shape]
    return {"params": count, "param_bytes": weights, "vertices": soft_ae.num_vertices(params["soft_ae"]),
            "soft_latent": soft_ae.latent_size(params["soft_ae"]),
            "state_size": regressor.state_size(params["regressor"]), "ar_order": regressor.ar_order(params["regressor"]),
            "pose_latent": pose_ae.latent_size(params["pose_ae"]) if "pose_ae" in params else None,
            "gamma_dim": regressor.gamma_size(params["regressor"]),
            "decoder_last_layer": {"shape": shape, "mb_float32": shape[0] * shape[1] * 4 / 1e6}}


def frame_inputs(params: dict, n: int | None, seed: int = 0):
    """theta_t, trans_t, beta, gamma_t for n avatars (None = one, unbatched)."""
    k = pose_ae.num_joints(params["pose_ae"])
    b = regressor.num_betas(params["regressor"])
    d = regressor.gamma_size(params["regressor"])
    rng = np.random.default_rng(seed)
    shape = () if n is None else (n,)
    theta = jnp.asarray(0.3 * rng.normal(size=shape + (k, 3)), jnp.float32)
    trans = jnp.asarray(rng.normal(size=shape + (3,)), jnp.float32)
    beta = jnp.asarray(rng.normal(size=shape + (b,)), jnp.float32)
    gamma = jnp.asarray(rng.normal(size=shape + (d,)), jnp.float32)
    return theta, trans, beta, gamma
