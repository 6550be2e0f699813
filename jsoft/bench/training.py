"""Training speed: steps and samples per second of `jsoft.train.fit` with the real losses, synthetic batches."""
from __future__ import annotations

import time
from collections.abc import Callable
from functools import partial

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
    v, b = s["vertices"], int(params["regressor"]["norm"]["beta"]["mean"].shape[0])
    out = {}
    if "ae" in stages:
        sp = params["soft_ae"]
        cfg = soft_ae.SoftAEConfig(latent=s["soft_latent"], pca_dim=int(sp["norm"]["scale"].shape[0]),
                                   hidden=int(next(iter(sp["decoder"]["res"].values()))["dense1"]["w"].shape[1])
                                   if sp["decoder"]["res"] else 1,
                                   units=len(sp["decoder"]["res"]))
        loss = partial(soft_ae.loss, config=cfg, faces=jnp.asarray(body.faces))
        rest = jnp.asarray(body.template)[None] + 0.01 * jnp.asarray(rng.normal(size=(ae_batch, 1, 3)), jnp.float32)
        batch = {"delta": 0.01 * jnp.asarray(rng.normal(size=(ae_batch, v, 3)), jnp.float32), "rest": rest}
        out["ae"] = _time_fit(loss, sp, batch, ae_batch, steps, "bench ae")
        progress(f"  ae: {out['ae']['steps_per_s']:.2f} steps/s ({out['ae']['samples_per_s']:,.0f} samples/s), "
                 f"compile {out['ae']['compile_s']:.1f} s")
    if "pose" in stages and "pose_ae" in params:
        pp = params["pose_ae"]
        cfg = pose_ae.PoseAEConfig(latent=s["pose_latent"], hidden=int(pp["e_pose"]["inp"]["w"].shape[1]),
                                   residual_units=len(pp["e_pose"]["res"]),
                                   mesh_pcs=int(pp["mesh_basis"]["basis"].shape[1]))
        feat_dim = pp["pose_norm"]["mean"].shape[0]
        batch = {"feat": jnp.asarray(0.1 * rng.normal(size=(pose_batch, feat_dim)), jnp.float32),
                 "coef": jnp.asarray(rng.normal(size=(pose_batch, cfg.mesh_pcs)), jnp.float32)}
        out["pose"] = _time_fit(partial(pose_ae.loss, config=cfg), pp, batch, pose_batch, steps, "bench pose")
        progress(f"  pose: {out['pose']['steps_per_s']:.2f} steps/s ({out['pose']['samples_per_s']:,.0f} samples/s), "
                 f"compile {out['pose']['compile_s']:.1f} s")
    if "regress" in stages:
        rp = params["regressor"]
        d = s["gamma_dim"]
        batch = {"gamma": jnp.asarray(rng.normal(size=(regress_batch, window, d)), jnp.float32),
                 "beta": jnp.asarray(rng.normal(size=(regress_batch, b)), jnp.float32),
                 "z": jnp.asarray(rng.normal(size=(regress_batch, window, s["soft_latent"])), jnp.float32),
                 "mask": jnp.ones((regress_batch, window), jnp.float32)}
        out["regress"] = _time_fit(partial(regressor.loss, config=regressor.RegressorConfig(hidden=s["gru_hidden"])),
                                   rp, batch, regress_batch, steps, "bench regress")
        out["regress"]["window"] = window
        out["regress"]["frames_per_s"] = out["regress"]["samples_per_s"] * window
        progress(f"  regress: {out['regress']['steps_per_s']:.2f} steps/s ({out['regress']['samples_per_s']:,.1f} "
                 f"windows/s = {out['regress']['frames_per_s']:,.0f} frames/s), "
                 f"compile {out['regress']['compile_s']:.1f} s")
    return out
