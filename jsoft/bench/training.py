"""Training speed: steps and samples per second of `jsoft.train.fit` with the real losses, synthetic batches."""
from __future__ import annotations

import time
from collections.abc import Callable
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from jsoft.bench.model import model_summary


def _time_fit(loss_fn, params, batch, batch_size: int, steps: int, desc: str) -> dict:
    """Steps of `jsoft.train.fit` on one device-resident batch fed `steps` + 1 times; the first compiles.

    The per-step time is measured between the loop's callbacks (which run after each step's results
    reach the host), so it covers the whole loop: dispatch, step, device_get, bookkeeping.
    """
    from jsoft import train

    config = train.TrainConfig(epochs=1, batch_size=batch_size, learning_rate=1e-4, checkpoint_every=0, shuffle=False)
    stamps: list[float] = []

    def data(epoch, key):
        return (batch for _ in range(steps + 1))

    def callback(step, params, record):
        stamps.append(time.perf_counter())

    t0 = time.perf_counter()
    _, hist = train.fit(loss_fn, params, data, config, steps_per_epoch=steps + 1, callback=callback,
                        progress=False, desc=desc)
    wall = time.perf_counter() - t0
    per_step = np.diff(stamps)
    med = float(np.median(per_step)) if len(per_step) else float("nan")
    return {"steps_per_s": 1.0 / med, "samples_per_s": batch_size / med, "step_ms": 1e3 * med,
            "loop_steps_per_s": hist.get("steps_per_s"), "loop_samples_per_s": hist.get("samples_per_s"),
            "compile_s": hist.get("compile_s"), "batch": batch_size, "timed_steps": len(per_step), "wall_s": wall}


def bench_train(params: dict, body, *, steps: int = 8, ae_batch: int = 256, pose_batch: int = 256,
                regress_batch: int = 16, window: int = 240, stages=("ae", "pose", "regress"),
                progress: Callable[[str], None] = print) -> dict:
    """Steps and samples per second of `jsoft.train.fit` with the real losses on synthetic batches.

    ae: (ae_batch, V, 3) offsets with per-sample rest bodies; pose: pose features and mesh-basis
    coefficients; regress: regress_batch windows of `window` frames (a sample = a window).
    """
    from jsoft.models import pose_ae, regressor, soft_ae

    rng = np.random.default_rng(0)
    s = model_summary(params)
    v, b = s["vertices"], regressor.num_betas(params["regressor"])
    out = {}
    if "ae" in stages:
        # The loss reads only the training settings (dropout, lambda_norm, train_pca), not the sizes.
        loss = partial(soft_ae.loss, config=soft_ae.SoftAEConfig(), faces=jnp.asarray(body.faces))
        rest = jnp.asarray(body.template)[None] + 0.01 * jnp.asarray(rng.normal(size=(ae_batch, 1, 3)), jnp.float32)
        batch = {"delta": 0.01 * jnp.asarray(rng.normal(size=(ae_batch, v, 3)), jnp.float32), "rest": rest}
        out["ae"] = _time_fit(loss, params["soft_ae"], batch, ae_batch, steps, "bench ae")
        progress(f"  ae: {out['ae']['steps_per_s']:.2f} steps/s ({out['ae']['samples_per_s']:,.0f} samples/s), "
                 f"compile {out['ae']['compile_s']:.1f} s")
    if "pose" in stages and "pose_ae" in params:
        pp = params["pose_ae"]
        # Sizes of the loss's inputs from the model's own functions (shapes only, nothing computed).
        theta = jax.ShapeDtypeStruct((pose_ae.num_joints(pp), 3), jnp.float32)
        feat_dim = jax.eval_shape(pose_ae.pose_input, theta).shape[-1]
        coef_dim = jax.eval_shape(partial(pose_ae.decode_coef, pp), jnp.zeros(pose_ae.latent_size(pp))).shape[-1]
        batch = {"feat": jnp.asarray(0.1 * rng.normal(size=(pose_batch, feat_dim)), jnp.float32),
                 "coef": jnp.asarray(rng.normal(size=(pose_batch, coef_dim)), jnp.float32)}
        out["pose"] = _time_fit(pose_ae.loss, pp, batch, pose_batch, steps, "bench pose")
        progress(f"  pose: {out['pose']['steps_per_s']:.2f} steps/s ({out['pose']['samples_per_s']:,.0f} samples/s), "
                 f"compile {out['pose']['compile_s']:.1f} s")
    if "regress" in stages:
        d = s["gamma_dim"]
        batch = {"gamma": jnp.asarray(rng.normal(size=(regress_batch, window, d)), jnp.float32),
                 "beta": jnp.asarray(rng.normal(size=(regress_batch, b)), jnp.float32),
                 "z": jnp.asarray(rng.normal(size=(regress_batch, window, s["soft_latent"])), jnp.float32),
                 "mask": jnp.ones((regress_batch, window), jnp.float32)}
        out["regress"] = _time_fit(regressor.loss, params["regressor"], batch, regress_batch, steps, "bench regress")
        out["regress"]["window"] = window
        out["regress"]["frames_per_s"] = out["regress"]["samples_per_s"] * window
        progress(f"  regress: {out['regress']['steps_per_s']:.2f} steps/s ({out['regress']['samples_per_s']:,.1f} "
                 f"windows/s = {out['regress']['frames_per_s']:,.0f} frames/s), "
                 f"compile {out['regress']['compile_s']:.1f} s")
    return out
