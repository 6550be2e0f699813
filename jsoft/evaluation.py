"""SoftSMPL's evaluation against the simulator's truth: models under test, error tables, speed vs shape, runtime.

A model under test is a function (theta (T, K, 3), trans (T, 3), beta (B,)) -> offsets (T, V, 3):

    models = {"zero": [zero_model(body)], "ours": [regressor_model(p) for p in params_per_seed]}
    scores = score(run, body, models, test_names, "fitted")        # per model, seed and sequence
    table = summarise(scores, names.test_groups(splits))           # means, 95 % intervals, wins
    curves = speed_curves(run, body, {"ours": [fn]}, test_names, beta1=[-2, 0], frames=300)   # Figure 7

Truth and fits are read from a run folder (`jsoft.data.store`); the protocols are `PROTOCOLS`.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jsoft.api import MODEL_FPS as FPS

# ---------------------------------------------------------------------------------------------------
# Models under test


@jax.jit
def _predict(params, theta, trans, beta):
    from jsoft import api

    return api.apply(params, api.descriptor(params, theta, trans, FPS), beta)


def regressor_model(params):
    """A trained model (jsoft.load) as a model under test: descriptor and regressor in one jitted call,
    params an argument so the seeds and rows of one architecture share its compilations (one per
    sequence length)."""
    return lambda th, tr, b: np.asarray(_predict(params, jnp.asarray(th, jnp.float32), jnp.asarray(tr, jnp.float32),
                                                 jnp.asarray(b, jnp.float32)))


def dyna_model(run, body, names, latent: int, seed: int, shape: str = "phi"):
    """The Dyna-style AR(2) baseline fitted on the unflagged fitted sequences `names`: (model, fit report).

    shape: what its coefficients are linear in: "phi", the simulator's own fatness variable (which sets
    the simulated tissue, so the baseline reads a simulator variable), or "beta", the body's beta[1] (what
    a user of real scans has)."""
    from jsoft.body.regions import fatness
    from jsoft.data.store import read_fit
    from jsoft.models import dyna_baseline

    shape_of = (lambda b: float(fatness(body, b))) if shape == "phi" else (lambda b: float(np.asarray(b)[1]))
    seqs = []
    for name in names:
        f = read_fit(run, name)
        keep = ~f["flagged"].astype(bool)
        if keep.all():
            seqs.append({"offsets": f["offsets"], "theta": f["theta"], "trans": f["trans"],
                         "phi": shape_of(f["beta"])})
    n = sum(len(s["offsets"]) for s in seqs)
    params, report = dyna_baseline.fit(seqs, latent=min(latent, n - 1), fps=FPS, key=jax.random.key(seed))

    def predict(th, tr, b):
        return np.asarray(dyna_baseline.predict(params, th, tr, FPS, shape_of(b)))

    return predict, report


def zero_model(body):
    """Plain skinning: zero offsets."""
    return lambda th, tr, b: np.zeros((len(th), body.num_vertices, 3), np.float32)


# ---------------------------------------------------------------------------------------------------
# Measures

# The two protocols of the report. The paper's is what a user with 4D scans can measure; truth is what
# only a simulator can give, and shows what the fit's own error adds.
PROTOCOLS = {
    "fitted": "the paper's: fitted beta, theta, trans in; the offsets the fit extracted (Eq. 3) as the target",
    "truth": "simulator truth in; the simulator's own offsets as the target",
}
WIN_MEASURES = ("mean_mm", "soft_mm")  # the measures a model is said to beat another on
# Fewer sequences than this in a group and its interval only reflects the seeds: no win is called there.
MIN_WIN_SEQUENCES = 2


def protocol_data(run, name: str, protocol: str) -> dict:
    """{"theta", "trans", "beta"} inputs and the "target" offsets of one sequence under a protocol, and the
    simulator's "truth" offsets (which define the soft region under both)."""
    from jsoft.data.store import read_fit, read_truth

    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r} (expected one of {list(PROTOCOLS)})")
    truth = read_truth(run, name)
    src = read_fit(run, name) if protocol == "fitted" else truth
    return {"theta": src["theta"], "trans": src["trans"], "beta": src["beta"], "target": src["offsets"],
            "truth": truth["offsets"]}


def score(run, body, models: dict, names, protocol: str) -> dict:
    """Per-sequence measures (`jsoft.metrics.sequence_metrics`) of models under a protocol.

    models: {name: [model under test per seed]} (one entry for a model without seeds). Returns {"names",
    "frames" (N,), "values": {model: {measure: (S, N)}}}.
    """
    from jsoft.body.regions import paint
    from jsoft.metrics import sequence_metrics, soft_mask, target_measures
    from jsoft.progress import progress_bar

    regions = paint(body)
    values = {m: {} for m in models}
    frames = []
    bar = progress_bar(len(names), f"eval: {protocol} protocol", unit="sequence")
    for j, name in enumerate(names):
        bar.update()
        d = protocol_data(run, name, protocol)
        frames.append(len(d["target"]))
        mask = soft_mask(d["truth"])
        ref = target_measures(d["target"], mask, FPS)  # shared by every model and seed
        for m, fns in models.items():
            for s, fn in enumerate(fns):
                row = sequence_metrics(fn(d["theta"], d["trans"], d["beta"]), d["target"], mask, regions.label,
                                       regions.names, FPS, ref)
                for k, v in row.items():
                    values[m].setdefault(k, np.full((len(fns), len(names)), np.nan))[s, j] = v
    bar.close()
    return {"names": list(names), "frames": np.asarray(frames, np.float64), "values": values}


def summarise(scores: dict, groups: dict, seed: int = 0) -> dict:
    """Means with 95 % bootstrap intervals per model and group, and the wins (`jsoft.stats`).

    Returns {"models": {model: {group: {"mean", "ci95", "sequences", "measures": {measure: {"mean", "ci95"}}}}}, "wins":
    [{"group", "measure", "better", "worse", "difference", "ci95"}]}: "mean"/"ci95" are the whole-body
    error in mm; a win is a paired difference (better - worse) whose interval lies below zero, called only
    in groups of at least MIN_WIN_SEQUENCES sequences. Groups are frame-weighted over their sequences;
    "all" pools every sequence scored.
    """
    from jsoft.stats import bootstrap_ci, paired

    index = {n: i for i, n in enumerate(scores["names"])}
    groups = {g: [index[n] for n in names if n in index] for g, names in groups.items()}
    groups = {g: idx for g, idx in dict(groups, all=list(range(len(index)))).items() if idx}
    cell = lambda v, idx: dict(zip(("mean", "ci95"), bootstrap_ci(v[:, idx], scores["frames"][idx], seed=seed)))  # noqa: E731
    out = {"models": {}, "wins": []}
    for m, measures in scores["values"].items():
        out["models"][m] = {}
        for g, idx in groups.items():
            stats = {k: cell(v, idx) for k, v in measures.items() if np.isfinite(v[:, idx]).all()}
            out["models"][m][g] = {"mean": stats["mean_mm"]["mean"], "ci95": list(stats["mean_mm"]["ci95"]),
                                   "sequences": len(idx), "measures": {k: {"mean": c["mean"], "ci95": list(c["ci95"])} for k, c in stats.items()}}
    models = list(scores["values"])
    for g, idx in groups.items():
        if len(idx) < MIN_WIN_SEQUENCES:
            continue
        for k in WIN_MEASURES:
            for a in models:
                for b in models:
                    if a == b:
                        continue
                    diff = paired(scores["values"][a][k][:, idx], scores["values"][b][k][:, idx])
                    mean, (lo, hi) = bootstrap_ci(diff, scores["frames"][idx], seed=seed)
                    if hi < 0:
                        out["wins"].append({"group": g, "measure": k, "better": a, "worse": b, "difference": mean,
                                            "ci95": [lo, hi]})
    return out


def selection_score(run, body, model, names) -> float | None:
    """The score every tuned choice is selected on: whole-body mean error (mm) of one model under test on
    the (validation) sequences `names`, fitted protocol, frame-weighted. None without sequences."""
    if not names:
        return None
    s = score(run, body, {"model": [model]}, names, "fitted")
    from jsoft.stats import weighted_mean

    return weighted_mean(s["values"]["model"]["mean_mm"], s["frames"])


def speed_curves(run, body, models: dict, names, beta1, frames: int, batch: int = 8, seed: int = 0,
                 simulator=None) -> dict:
    """Mean vertex speed (mm/s) of the offsets vs beta[1] (other betas 0), per model and for the simulator.

    models {name: [predict per seed]}. The simulator's own truth comes from simulating each test motion on
    each shape: all (shape, motion) pairs run as one batched, once-compiled simulation. simulator: a
    callable betas -> the engine that made the run's data (anything with `stream(jobs)`); default the
    surface model with its default settings. Returns {"beta1",
    name: [mean per beta1], "ci95": {name: [[lo, hi] per beta1]}}: means over seeds and sequences, 95 %
    bootstrap intervals over both (`jsoft.stats`; the truth's over sequences).
    """
    from jsoft.data.store import read_truth
    from jsoft.metrics import offset_speed_mm_s
    from jsoft.sim import Job, SimConfig, Simulator
    from jsoft.stats import bootstrap_ci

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
    engine = simulator([k[2] for k in keys]) if simulator else Simulator(body, SimConfig(), batch=batch)
    for ev in engine.stream(jobs):
        if hasattr(ev, "offsets"):
            chunks.setdefault(ev.job, []).append(ev)
        else:
            parts = sorted(chunks.pop(ev.job), key=lambda c: c.start)
            truth[ev.job] = offset_speed_mm_s(np.concatenate([c.offsets for c in parts]), FPS)
    out = {"beta1": list(beta1), "truth": [], **{m: [] for m in models}, "ci95": {m: [] for m in ["truth", *models]}}
    for i in range(len(beta1)):
        idx = [j for j, k in enumerate(keys) if k[0] == i]
        cells = {"truth": [[truth[j] for j in idx]]}  # (seeds, sequences)
        for m, fns in models.items():
            cells[m] = [[offset_speed_mm_s(fn(*motions[keys[j][1]], keys[j][2]), FPS) for j in idx] for fn in fns]
        for m, v in cells.items():
            mean, ci = bootstrap_ci(v, seed=seed)
            out[m].append(mean)
            out["ci95"][m].append(list(ci))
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
