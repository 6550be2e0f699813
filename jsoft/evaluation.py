"""SoftSMPL's evaluation against the simulator's truth: models under test, error tables, speed vs shape, runtime.

A model under test is a function (theta (T, K, 3), trans (T, 3), beta (B,)) -> offsets (T, V, 3):

    models = {"zero": zero_model(body), "full": regressor_model(params)}
    rows = errors_table(run, body, models, names.test_groups(splits))     # mm per model and split
    curves = speed_curves(run, body, models, test_names, beta1=[-2, 0], frames=300)   # Figure 7

Truth and fits are read from a run folder (`jsoft.data.store`).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jsoft.api import MODEL_FPS as FPS

# ---------------------------------------------------------------------------------------------------
# Models under test


def regressor_model(params):
    """A trained model (jsoft.load) as a model under test: descriptor and regressor in one jitted call."""
    from jsoft import api

    @jax.jit
    def predict(theta, trans, beta):
        return api.apply(params, api.descriptor(params, theta, trans, FPS), beta)

    return lambda th, tr, b: np.asarray(predict(jnp.asarray(th, jnp.float32), jnp.asarray(tr, jnp.float32),
                                                jnp.asarray(b, jnp.float32)))


def dyna_model(run, body, names, latent: int, seed: int):
    """The Dyna-style AR(2) baseline fitted on the unflagged fitted sequences `names`: (model, fit report)."""
    from jsoft.body.regions import fatness
    from jsoft.data.store import read_fit
    from jsoft.models import dyna_baseline

    seqs = []
    for name in names:
        f = read_fit(run, name)
        keep = ~f["flagged"].astype(bool)
        if keep.all():
            seqs.append({"offsets": f["offsets"], "theta": f["theta"], "trans": f["trans"],
                         "phi": float(fatness(body, f["beta"]))})
    n = sum(len(s["offsets"]) for s in seqs)
    params, report = dyna_baseline.fit(seqs, latent=min(latent, n - 1), fps=FPS, key=jax.random.key(seed))

    def predict(th, tr, b):
        return np.asarray(dyna_baseline.predict(params, th, tr, FPS, float(fatness(body, b))))

    return predict, report


def zero_model(body):
    """Plain skinning: zero offsets."""
    return lambda th, tr, b: np.zeros((len(th), body.num_vertices, 3), np.float32)


# ---------------------------------------------------------------------------------------------------
# Measures


def held_out_error(run, model, names) -> dict:
    """Mean over sequences of the offset error (mm) of a trained model driven by the fits (theta, trans,
    beta), against the simulator's truth, and the same for zero offsets."""
    from jsoft import api
    from jsoft.data.store import read_fit, read_truth
    from jsoft.metrics import vertex_error_mm

    ours, zero = [], []
    for name in names:
        truth = read_truth(run, name)
        fit = read_fit(run, name)
        gamma = api.descriptor(model, jnp.asarray(fit["theta"]), jnp.asarray(fit["trans"]), FPS)
        pred = np.asarray(jax.jit(api.apply)(model, gamma, jnp.asarray(fit["beta"])))
        ours.append(vertex_error_mm(pred, truth["offsets"]))
        zero.append(vertex_error_mm(np.zeros_like(truth["offsets"]), truth["offsets"]))
    return {"offsets_mm": float(np.mean(ours)) if ours else None, "zero_mm": float(np.mean(zero)) if zero else None,
            "sequences": len(names)}


def errors_table(run, body, models: dict, groups: dict) -> list[dict]:
    """Mean offset and posed-vertex error (mm) against the simulator's truth, per model and split (frame-weighted)."""
    from jsoft.body import skin
    from jsoft.data.store import read_truth
    from jsoft.metrics import vertex_error_mm

    pose = jax.jit(lambda b, th, tr, off: skin(body, b, th, tr, off))
    rows = []
    for split, names in groups.items():
        if not names:
            continue
        acc = {m: [0.0, 0.0, 0] for m in models}
        for name in names:
            t = read_truth(run, name)
            truth_posed = np.asarray(pose(t["beta"], t["theta"], t["trans"], t["offsets"]))
            for m, fn in models.items():
                pred = fn(t["theta"], t["trans"], t["beta"])
                posed = np.asarray(pose(t["beta"], t["theta"], t["trans"], pred))
                n = len(pred)
                acc[m][0] += vertex_error_mm(pred, t["offsets"]) * n
                acc[m][1] += vertex_error_mm(posed, truth_posed) * n
                acc[m][2] += n
        for m, (o, v, n) in acc.items():
            rows.append({"model": m, "split": split, "offsets_mm": o / n, "vertices_mm": v / n, "frames": n})
    return rows


def speed_curves(run, body, models: dict, names, beta1, frames: int, batch: int = 8) -> dict:
    """Mean vertex speed (mm/s) of the offsets vs beta[1] (other betas 0), per model and for the simulator.

    The simulator's own truth comes from simulating each test motion on each shape: all (shape, motion)
    pairs run as one batched, once-compiled simulation.
    """
    from jsoft.data.store import read_truth
    from jsoft.metrics import offset_speed_mm_s
    from jsoft.sim import Job, SimConfig, Simulator

    motions = {}
    for name in names:
        t = read_truth(run, name)
        motions[name] = (t["theta"][:frames], t["trans"][:frames])
    jobs, keys = [], []
    for i, b1 in enumerate(beta1):
        beta = np.zeros(body.num_betas, np.float32)
        beta[1] = b1
        for name, (th, tr) in motions.items():  # the simulator adds its own burn-in before frame 0
            jobs.append(Job(f"{name}@beta1={b1}", beta, th, tr))
            keys.append((i, name, beta))
    truth = {}
    chunks: dict[int, list] = {}
    for ev in Simulator(body, SimConfig(), batch=batch).stream(jobs):
        if hasattr(ev, "offsets"):
            chunks.setdefault(ev.job, []).append(ev)
        else:
            parts = sorted(chunks.pop(ev.job), key=lambda c: c.start)
            truth[ev.job] = offset_speed_mm_s(np.concatenate([c.offsets for c in parts]), FPS)
    out = {"beta1": list(beta1), "truth": [], **{m: [] for m in models}}
    for i in range(len(beta1)):
        idx = [j for j, k in enumerate(keys) if k[0] == i]
        out["truth"].append(float(np.mean([truth[j] for j in idx])))
        for m, fn in models.items():
            out[m].append(float(np.mean([offset_speed_mm_s(fn(*motions[keys[j][1]], keys[j][2]), FPS) for j in idx])))
    return out


def runtime_profile(params, rounds: int, avatars=(1, 16, 256)) -> dict:
    """Median ms per frame of one streaming avatar, split like the paper, and batched avatar-frames/s.

    Measured by `jsoft.bench.bench_inference` (after compilation, interleaved repeats) on the model in
    its inference form (`jsoft.for_inference`).
    """
    from jsoft.bench import bench_inference

    inf = bench_inference(params, rounds=rounds, avatars=avatars, variants=False, progress=lambda msg: None)
    step = inf["step_ms"]
    return {"pose_encoder": step["pose_encoder_ms"], "regressor": step["regressor_ms"], "decoder": step["decoder_ms"],
            "total": step["pose_encoder_ms"] + step["regressor_ms"] + step["decoder_ms"],
            "whole_frame": step["value"], "jsoft_step": step["jsoft_step_ms"],
            "frames_per_s": {n: r["value"] for n, r in inf["frames_per_s"].items()},
            "device": jax.devices()[0].device_kind}
