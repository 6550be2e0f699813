"""Measurements that check a simulator or a simulated dataset against the note's targets.

Pure NumPy functions of displacement signals (metres, frames at `fps` Hz):
  fit_damped_oscillation   frequency (Hz) and damping ratio of a free decay (AR(2) / Prony fit)
  peak_decrement           the same from successive peaks (a cross-check that needs no model)
  spectrum                 averaged, Hann-windowed power spectrum; band energy fractions
  decay_time_constant      exponential envelope time constant (s) of a decaying signal
  ar2_residual             the Dyna-style linearity index: AR(2) + motion inputs, fitted in-sample
  motion_features          the inputs of that AR(2): root velocity / acceleration in the root frame,
                           joint angular velocities / accelerations
  region_stats             per-region displacement statistics (mean, p99, max) in mm
and `TARGETS`, the note's validation targets, with `check(name, value)`.
"""
from __future__ import annotations

import itertools

import numpy as np

# Validation targets of simulator.md ("Validation targets"), as (low, high) bounds; None = open side.
TARGETS = {
    "galilean_max_mm": (None, 0.05),
    "free_decay_freq_rel_err": (None, 0.05),
    "free_decay_zeta_abs_err": (None, 0.03),
    "substep_rel_rms": (None, 0.03),
    "linearity_residual": (0.15, None),
    "fat_ratio": (3.0, None),
    "running_soft_peak_mm": (10.0, 40.0),
    "running_breast_peak_mm": (20.0, 60.0),
    "walking_soft_peak_mm": (2.0, 10.0),
    "whole_body_mean_mm": (1.0, 5.0),
    "stiff_p99_mm": (None, 1.0),
    "energy_above_15hz": (None, 0.05),
    "stop_decay_s": (0.15, 0.45),
    "round_trip_max_mm": (None, 0.1),
    "strain_limit_fraction": (None, 0.001),
}


def check(name: str, value) -> bool:
    """Whether `value` lies inside the target `name` of TARGETS."""
    lo, hi = TARGETS[name]
    v = float(value)
    return bool(np.isfinite(v) and (lo is None or v >= lo) and (hi is None or v <= hi))


def judged(name: str, value) -> dict:
    """{"value", "target", "ok"} for a report."""
    lo, hi = TARGETS[name]
    return {"value": float(value), "target": [lo, hi], "ok": check(name, value)}


# ---------------------------------------------------------------------------------------------------
# Oscillations


def fit_damped_oscillation(x, fps: float) -> tuple[float, float]:
    """Natural frequency (Hz) and damping ratio of a free decay x (T,), by an AR(2) least-squares fit.

    A sampled damped sinusoid obeys x_t = 2 r cos(theta) x_{t-1} - r^2 x_{t-2} exactly, with
    r = exp(-zeta w dt) and theta = w sqrt(1 - zeta^2) dt; the fit recovers r and theta.
    Returns (nan, nan) when the fitted poles are not an oscillation.
    """
    x = np.asarray(x, np.float64)
    X = np.stack([x[1:-1], x[:-2]], 1)
    c1, c2 = np.linalg.lstsq(X, x[2:], rcond=None)[0]
    r2 = -c2
    if r2 <= 0:
        return float("nan"), float("nan")
    r = np.sqrt(r2)
    cos_t = c1 / (2 * r)
    if abs(cos_t) >= 1:
        return float("nan"), float("nan")
    theta = np.arccos(cos_t)
    dt = 1.0 / fps
    sigma = -np.log(r) / dt  # zeta w
    wd = theta / dt  # w sqrt(1 - zeta^2)
    w = np.hypot(sigma, wd)
    return float(w / (2 * np.pi)), float(sigma / w)


def peak_decrement(x, fps: float) -> tuple[float, float]:
    """Frequency (Hz, from the mean spacing of same-sign peaks) and damping ratio (log decrement)."""
    x = np.asarray(x, np.float64)
    i = np.where((x[1:-1] > x[:-2]) & (x[1:-1] >= x[2:]) & (x[1:-1] > 0))[0] + 1
    if len(i) < 2:
        return float("nan"), float("nan")
    period = np.mean(np.diff(i)) / fps
    delta = np.mean(np.log(x[i[:-1]] / x[i[1:]]))
    zeta = delta / np.sqrt(4 * np.pi ** 2 + delta ** 2)
    return float(1.0 / period / np.sqrt(max(1 - zeta ** 2, 1e-9))), float(zeta)


def spectrum(x, fps: float, segment: int = 128) -> tuple[np.ndarray, np.ndarray]:
    """Averaged Hann-windowed power spectrum of x (T, ...) along time: (freqs (F,), power (F, ...)).

    Segments of `segment` frames overlap by half (Welch); a shorter signal is one segment.
    """
    x = np.asarray(x, np.float64)
    x = x - x.mean(0)
    n = min(segment, len(x))
    win = np.hanning(n).reshape((-1,) + (1,) * (x.ndim - 1))
    starts = range(0, max(len(x) - n, 0) + 1, max(n // 2, 1))
    p = sum(np.abs(np.fft.rfft(x[s:s + n] * win, axis=0)) ** 2 for s in starts) / len(starts)
    return np.fft.rfftfreq(n, 1.0 / fps), p


def band_fraction(freqs, power, lo: float = 15.0, hi: float | None = None) -> float:
    """Fraction of the total power (summed over trailing axes) in [lo, hi) Hz."""
    total = power.reshape(len(freqs), -1).sum(1)
    sel = (freqs >= lo) & (freqs < (np.inf if hi is None else hi))
    return float(total[sel].sum() / max(total.sum(), 1e-30))


def decay_time_constant(x, fps: float, window: int = 6) -> float:
    """Time constant (s) of the exponential envelope of a decaying signal x (T,) or (T, D).

    The envelope is the RMS over sliding windows of `window` frames (about one period of a 5-10 Hz
    oscillation); log(envelope) is fitted by a line until the envelope falls to 5 % of its start.
    """
    x = np.asarray(x, np.float64)
    e2 = (x ** 2).reshape(len(x), -1).sum(1)
    env = np.sqrt(np.convolve(e2, np.ones(window) / window, mode="valid"))
    if len(env) < 3 or env[0] <= 0:
        return float("nan")
    below = np.where(env < 0.05 * env[0])[0]
    end = int(below[0]) if len(below) else len(env)
    end = max(end, 3)
    t = np.arange(end) / fps
    slope = np.polyfit(t, np.log(np.maximum(env[:end], 1e-12)), 1)[0]
    return float(-1.0 / slope) if slope < 0 else float("inf")


# ---------------------------------------------------------------------------------------------------
# Linearity index (the Dyna-style AR(2) baseline, fitted in-sample)


def motion_features(theta, trans, fps: float) -> np.ndarray:
    """Dyna's AR inputs x_t (T, 6 + 6K): root velocity and acceleration in the root frame, and joint
    angular velocities and accelerations (finite differences of the axis-angle vectors)."""
    from jsoft.motion._batch import aa_to_matrix  # NumPy-side Rodrigues

    theta = np.asarray(theta, np.float64)
    trans = np.asarray(trans, np.float64)
    rot = np.asarray(aa_to_matrix(theta[:, 0]), np.float64)  # (T, 3, 3) root orientation
    vel = np.gradient(trans, 1.0 / fps, axis=0)
    acc = np.gradient(vel, 1.0 / fps, axis=0)
    local = lambda a: np.einsum("tji,tj->ti", rot, a)
    w = np.gradient(theta.reshape(len(theta), -1), 1.0 / fps, axis=0)
    dw = np.gradient(w, 1.0 / fps, axis=0)
    return np.concatenate([local(vel), local(acc), w, dw], 1)


def ar2_residual(sequences, inputs, components: int = 32, ridge: float = 1e-3, phis=None) -> dict:
    """In-sample AR(2) residual of offset sequences: the linearity index.

    sequences: list of (T_i, V, 3) offsets (one body); inputs: list of (T_i, D) motion features.
    Offsets are reduced to a PCA subspace z_t (as Dyna does); z_t = A1 z_{t-1} + A2 z_{t-2} + B x_t + c
    is fitted by ridge least squares with teacher forcing over all sequences together. With `phis` (one
    fatness per sequence) every coefficient is linear in phi, M(phi) = M0 + phi M1: Dyna's single model
    for all bodies. Returns
    {"residual": RMS(z - z_hat) / RMS(z), "residual_innovation": RMS(z - z_hat) / RMS(z_t - 2z_{t-1} + z_{t-2}),
     "components", "explained"} where "explained" is the PCA variance fraction kept.
    """
    flat = [np.asarray(s, np.float64).reshape(len(s), -1) for s in sequences]
    allx = np.concatenate(flat)
    mean = allx.mean(0)
    _, s, vt = np.linalg.svd(allx - mean, full_matrices=False)
    k = min(components, len(s))
    basis = vt[:k]
    explained = float((s[:k] ** 2).sum() / max((s ** 2).sum(), 1e-30))
    rows, targets, innov = [], [], []
    for f, x in zip(flat, inputs):
        z = (f - mean) @ basis.T
        x = np.asarray(x, np.float64)
        if len(z) < 3:
            continue
        row = np.concatenate([z[1:-1], z[:-2], x[2:], np.ones((len(z) - 2, 1))], 1)
        rows.append(row if phis is None else np.concatenate([row, phis[len(rows)] * row], 1))
        targets.append(z[2:])
        innov.append(z[2:] - 2 * z[1:-1] + z[:-2])
    a = np.concatenate(rows)
    y = np.concatenate(targets)
    scale = np.maximum(a.std(0), 1e-12)
    scale[-1] = 1.0
    an = a / scale
    coef = np.linalg.solve(an.T @ an + ridge * len(an) * np.eye(an.shape[1]), an.T @ y)
    res = y - an @ coef
    rms = lambda q: float(np.sqrt(np.mean(q ** 2)))
    # Free-running rollout of the same fitted model on the same sequences (in-sample, no teacher forcing),
    # started from the two true first frames: how the baseline is used when it predicts from motion alone.
    coef_raw = coef / scale[:, None]
    kz = y.shape[1]
    width = coef_raw.shape[0] if phis is None else coef_raw.shape[0] // 2
    errs, sig = [], []
    for i, (f, x) in enumerate(zip(flat, inputs)):
        z = (f - mean) @ basis.T
        x = np.asarray(x, np.float64)
        if len(z) < 3:
            continue
        c = coef_raw if phis is None else coef_raw[:width] + phis[i] * coef_raw[width:]
        a1, a2, b = c[:kz], c[kz:2 * kz], c[2 * kz:]
        zh = np.zeros_like(z)
        zh[:2] = z[:2]
        drive = np.concatenate([x, np.ones((len(x), 1))], 1) @ b
        with np.errstate(over="ignore", invalid="ignore"):
            for t in range(2, len(z)):
                zh[t] = zh[t - 1] @ a1 + zh[t - 2] @ a2 + drive[t]
        errs.append(z[2:] - zh[2:])
        sig.append(z[2:])
    free = rms(np.concatenate(errs)) / max(rms(np.concatenate(sig)), 1e-30) if errs else float("nan")
    return {"residual": rms(res) / max(rms(y), 1e-30),
            "residual_innovation": rms(res) / max(rms(np.concatenate(innov)), 1e-30),
            "residual_free_running": float(free) if np.isfinite(free) else float("inf"),
            "components": int(k), "explained": explained}


# ---------------------------------------------------------------------------------------------------
# Magnitudes


def region_stats(magnitude_mm, regions, names=None) -> dict:
    """Per-region statistics of |u| or |Delta| in mm: magnitude_mm (T, V) -> {region: {mean, p99, max}}."""
    m = np.asarray(magnitude_mm, np.float64)
    out = {}
    for name in names or regions.names:
        sel = regions.mask(name)
        if not sel.any():
            continue
        vals = m[:, sel]
        out[name] = {"mean": float(vals.mean()), "p99": float(np.percentile(vals, 99)), "max": float(vals.max())}
    return out


# ---------------------------------------------------------------------------------------------------
# Controlled experiments on a body (they run the simulator)


def step_motion(body, frames: int, step_frame: int, velocity) -> tuple[np.ndarray, np.ndarray]:
    """A body at rest that starts translating at `velocity` (3,) m/s at `step_frame`: theta, trans."""
    theta = np.zeros((frames, body.num_joints, 3), np.float32)
    trans = np.zeros((frames, 3), np.float32)
    t = np.arange(frames - step_frame) / 60.0
    trans[step_frame:] = t[:, None] * np.asarray(velocity, np.float32)
    return theta, trans


def free_decay_by_region(sim, beta=None, params=None, speed: float = 0.1, frames: int = 150, step: int = 40,
                         settle: int = 6, interior: float = 0.9) -> dict:
    """Free decay of every region after a sudden small velocity step, against its design.

    A body at rest starts moving at `speed` m/s along x, y or z (three sequences in one batch); each
    region is read in the push direction most aligned with its mean rest normal, as the mean normal
    displacement of its interior vertices (region weight >= `interior`, normal within 35 deg of the
    push). The step is smoothed only lightly (sim.config is used with smooth_hz = (25, 29)), so the decay
    is free from `settle` frames after the step on. Returns {region: {"freq_hz", "zeta", "design_freq_hz",
    "design_zeta", "freq_rel_err", "zeta_abs_err", "vertices"}}.
    """
    from jsoft.body.lbs import skin
    from jsoft.body import regions as R
    from jsoft.sim.simulator import Chunk, Job, Simulator

    body = sim.body
    beta = np.zeros(body.num_betas, np.float32) if beta is None else np.asarray(beta, np.float32)
    params = sim.tissue(beta) if params is None else params
    cfg = sim.config.replace(smooth_hz=(25.0, 29.0), burn_in=0)
    runner = Simulator(body, cfg, batch=3, regions=sim.regions)
    dirs = np.eye(3)
    jobs = []
    for k in range(3):
        theta, trans = step_motion(body, frames, step, speed * dirs[k])
        jobs.append(Job(f"step_{'xyz'[k]}", beta, theta, trans, params))
    out = {i: [] for i in range(3)}
    for ev in runner.stream(jobs):
        if isinstance(ev, Chunk):
            out[ev.job].append(ev.vertices)
    from jsoft.body import hostmath
    from jsoft.body.lbs import shaped

    normals = hostmath.vertex_normals(np.asarray(shaped(body, beta)), body.faces)
    res = {}
    regions = sim.regions
    for name in regions.names:
        if name == R.STIFF:
            continue
        sel = (regions.weights[:, regions.index(name)] >= interior) & (np.asarray(params.soft) > 0)
        if sel.sum() < 3:
            continue
        mean_n = normals[sel].mean(0)
        k = int(np.argmax(np.abs(mean_n)))
        sign = np.sign(mean_n[k])
        sel = sel & (sign * normals[:, k] > np.cos(np.radians(35)))
        if sel.sum() < 1:
            continue
        theta, trans = step_motion(body, frames, step, speed * dirs[k])
        xhat = np.asarray(skin(body, beta, theta, trans))
        u = np.concatenate(out[k]) - xhat
        sig = np.einsum("tvc,vc->tv", u[:, sel], normals[sel])
        seg = sig[step + settle: step + settle + 60]
        # Fit each vertex and take medians: averaging vertices first would read their small phase
        # differences as extra damping.
        fits = np.array([fit_damped_oscillation(seg[:, i], cfg.fps) for i in range(seg.shape[1])])
        f, z = (float(np.nanmedian(fits[:, 0])), float(np.nanmedian(fits[:, 1])))
        f_design = float(np.exp(np.mean(np.log(np.asarray(params.freq)[sel]))))
        z_design = float(np.mean(np.asarray(params.zeta)[sel]))
        res[name] = {"freq_hz": f, "zeta": z, "design_freq_hz": f_design, "design_zeta": z_design,
                     "freq_rel_err": abs(f - f_design) / f_design, "zeta_abs_err": abs(z - z_design),
                     "vertices": int(sel.sum())}
    return res


# ---------------------------------------------------------------------------------------------------
# The dataset report (`python -m experiments.run data --validate`)

# CMU clip categories of the shipped set (../shared/mocap/README.md descriptions).
WALK_CLIPS = ("02_01", "02_02", "07_01", "07_04", "07_12", "09_12")
RUN_CLIPS = ("02_03", "09_01", "09_02", "09_05", "09_06", "09_09", "09_10", "09_11")


def motion_category(sequence: str) -> str:
    """'walk', 'run' or 'other' for a sequence name '<subject>_<clip>[-mirror]'."""
    clip = sequence.split("_", 1)[-1].split("-")[0]
    return "walk" if clip in WALK_CLIPS else "run" if clip in RUN_CLIPS else "other"


def _randomized_basis(x, k: int, seed: int = 0, iters: int = 2):
    """Top-k right singular vectors (k, D) of x (N, D) by a randomized range finder (fast for big D)."""
    rng = np.random.default_rng(seed)
    q = x @ rng.normal(size=(x.shape[1], min(k + 10, x.shape[1])))
    for _ in range(iters):
        q, _ = np.linalg.qr(q)
        q = x @ (x.T @ q)
    q, _ = np.linalg.qr(q)
    _, _, vt = np.linalg.svd(q.T @ x, full_matrices=False)
    return vt[:k]


def ar2_residual_fast(sequences, inputs, soft_mask, components: int = 32, ridge: float = 1e-3, phis=None) -> dict:
    """`ar2_residual` on the soft vertices only, with a randomized PCA (the kinematic ones are exactly 0)."""
    seqs = [np.asarray(s, np.float32)[:, soft_mask].reshape(len(s), -1) for s in sequences]
    allx = np.concatenate(seqs)
    mean = allx.mean(0)
    basis = _randomized_basis(allx - mean, components)
    zs = [(s - mean) @ basis.T for s in seqs]
    tot = float(((allx - mean) ** 2).sum())
    kept = float(sum((z ** 2).sum() for z in zs))
    out = ar2_residual([z[:, :, None] for z in zs], inputs, components=components, ridge=ridge, phis=phis)
    out["explained"] = kept / max(tot, 1e-30)
    return out


def validate_dataset(run_dir, body, splits: dict, config=None, out_dir=None, plots: bool = True,
                     progress=print) -> dict:
    """Check a simulated dataset (data/ of a run folder) and the simulator against the note's targets.

    Writes data/validation.json (everything measured, each target with its value and ok flag) and
    figures/data_*.png; returns the compact summary for metrics.json (fat_ratio, linearity_residual,
    magnitudes, frequencies, decay times, ...). config: the SimConfig the data was made with.
    """
    import json
    from pathlib import Path

    from jsoft.body.lbs import skin
    from jsoft.data.dyna import DynaFile
    from jsoft.data.store import read_truth
    from jsoft.body import regions as R
    from jsoft.sim.simulator import SimConfig, Simulator

    run_dir = Path(run_dir)
    out_dir = Path(out_dir) if out_dir is not None else run_dir / "data"
    fig_dir = run_dir / "figures"
    config = config or SimConfig()
    fps = config.fps
    sim = Simulator(body, config, batch=8)
    regions = sim.regions
    stats = R.population_stats(body)
    names = list(splits["sequences"]["train"]) + list(splits["sequences"]["test"])
    h5 = out_dir / "dyna.h5"
    report: dict = {"targets": {}, "dataset": {}, "controlled": {}}
    tgt = report["targets"]
    soft_names = [n for n in regions.names if n != R.STIFF]

    import jax

    pose = jax.jit(lambda b, th, tr: skin(body, b, th, tr))

    # -- 1. the dataset itself -------------------------------------------------------------------
    progress("validate: reading the dataset")
    per_cat: dict = {"walk": [], "run": [], "other": []}
    spectra: dict = {}
    round_trip = 0.0
    strain = []
    by_subject: dict = {}
    whole_body = []
    with DynaFile(h5) as f:
        for name in names:
            t = read_truth(run_dir, name)
            verts = f.read(name)
            xhat = np.asarray(pose(t["beta"], t["theta"], t["trans"]))
            u = verts - xhat
            mag = 1000.0 * np.linalg.norm(u, axis=-1)  # (T, V) mm
            subject = name.split("_", 1)[0]
            phi = float(R.fatness(body, t["beta"], stats))
            cat = motion_category(name)
            average = abs(phi) < 1.0
            stats_r = region_stats(mag, regions)
            per_cat[cat].append({"name": name, "phi": phi, "average": average, "regions": stats_r,
                                 "mean": float(mag.mean())})
            if average:
                whole_body.append(float(mag.mean()))
            if cat in ("walk", "run"):
                soft = regions.label != regions.index(R.STIFF)
                fr, pw = spectrum(u[:, soft], fps)
                spectra.setdefault(cat, []).append(pw.reshape(len(fr), -1).sum(1))
                spectra.setdefault("freqs", fr)
            if len(strain) < 4:  # round trip on a few sequences: LBS(v + Delta) = x
                posed = np.asarray(jax.jit(lambda b, th, tr, o: skin(body, b, th, tr, o))(t["beta"], t["theta"], t["trans"], t["offsets"]))
                round_trip = max(round_trip, 1000.0 * float(np.abs(posed - verts).max()))
            if "strain_limit_fraction" in t:
                strain.append(float(t["strain_limit_fraction"]))
            else:
                strain.append(float("nan"))
            by_subject.setdefault(subject, []).append(name)
    ds = report["dataset"]
    for cat in ("walk", "run"):
        rows = [r for r in per_cat[cat] if r["average"]] or per_cat[cat]
        if not rows:
            continue
        regs = {}
        for reg in soft_names + [R.STIFF]:
            vals = [r["regions"][reg]["p99"] for r in rows if reg in r["regions"]]
            mx = [r["regions"][reg]["max"] for r in rows if reg in r["regions"]]
            mean = [r["regions"][reg]["mean"] for r in rows if reg in r["regions"]]
            if vals:
                regs[reg] = {"p99_mm": float(np.mean(vals)), "max_mm": float(np.max(mx)), "mean_mm": float(np.mean(mean))}
        ds[f"{cat}_regions"] = regs
        ds[f"{cat}_sequences"] = len(rows)
        soft_peaks = [regs[r]["p99_mm"] for r in soft_names if r in regs and r != "breasts"]
        if cat == "run":
            tgt["running_soft_peak_mm"] = judged("running_soft_peak_mm", np.max(soft_peaks) if soft_peaks else np.nan)
            if "breasts" in regs:
                tgt["running_breast_peak_mm"] = judged("running_breast_peak_mm", regs["breasts"]["p99_mm"])
        else:
            tgt["walking_soft_peak_mm"] = judged("walking_soft_peak_mm", np.max(soft_peaks) if soft_peaks else np.nan)
        if R.STIFF in regs:
            tgt[f"stiff_p99_mm_{cat}"] = judged("stiff_p99_mm", regs[R.STIFF]["p99_mm"])
    if not whole_body:  # no body with |phi| < 1: use every sequence
        whole_body = [r["mean"] for rows in per_cat.values() for r in rows]
    tgt["whole_body_mean_mm"] = judged("whole_body_mean_mm", np.mean(whole_body) if whole_body else np.nan)
    tgt["round_trip_max_mm"] = judged("round_trip_max_mm", round_trip)
    if strain and np.isfinite(strain).any():
        tgt["strain_limit_fraction"] = judged("strain_limit_fraction", np.nanmean(strain))
    freqs = spectra.pop("freqs", None)
    if freqs is not None:
        for cat, pws in spectra.items():
            n = min(len(p) for p in pws)
            pw = np.mean([p[:n] for p in pws], 0)
            fr = freqs[:n]
            peaks = [int(i) for i in np.argsort(pw)[::-1] if 0 < i < len(pw) - 1 and pw[i] >= pw[i - 1] and pw[i] >= pw[i + 1]][:4]
            ds[f"{cat}_spectrum_peaks_hz"] = sorted(float(fr[i]) for i in peaks)
            tgt[f"energy_above_15hz_{cat}"] = judged("energy_above_15hz", band_fraction(fr, pw, 15.0))
            spectra[cat] = (fr, pw)

    # Linearity index: the Dyna-style AR(2) baseline (PCA of the offsets, motion inputs, coefficients
    # linear in phi) fitted in-sample on the whole dataset; also per subject (no phi terms).
    progress("validate: linearity index (AR(2) in-sample)")
    soft_mask = regions.label != regions.index(R.STIFF)
    offs, feats, phis, owner = [], [], [], []
    for subject, seqs in sorted(by_subject.items()):
        for name in seqs:
            t = read_truth(run_dir, name)
            offs.append(np.asarray(t["offsets"][:, soft_mask], np.float32))
            feats.append(motion_features(t["theta"], t["trans"], fps))
            phis.append(float(R.fatness(body, t["beta"], stats)))
            owner.append(subject)
    every = np.ones(int(soft_mask.sum()), bool)
    joint = ar2_residual_fast(offs, feats, every, phis=phis)
    lin = {s: ar2_residual_fast([o for o, w in zip(offs, owner) if w == s], [f for f, w in zip(feats, owner) if w == s], every)
           for s in sorted(by_subject)}
    del offs
    ds["linearity_dyna_style"] = joint
    ds["linearity_per_subject"] = lin
    lin_mean = float(joint["residual"])
    lin_free = float(joint["residual_free_running"])
    tgt["linearity_residual"] = judged("linearity_residual", lin_mean)
    tgt["linearity_residual_free_running"] = judged("linearity_residual", lin_free)

    # -- 2. controlled simulations on the mean shape and a fat sweep ---------------------------------
    progress("validate: controlled simulations (free decay, stop decay, fat sweep, substeps)")
    ctl = report["controlled"]
    decay = free_decay_by_region(sim)
    ctl["free_decay"] = decay
    if decay:
        tgt["free_decay_freq_rel_err_max"] = judged("free_decay_freq_rel_err", max(v["freq_rel_err"] for v in decay.values()))
        tgt["free_decay_zeta_abs_err_max"] = judged("free_decay_zeta_abs_err", max(v["zeta_abs_err"] for v in decay.values()))
    run_seq = next((r["name"] for r in per_cat["run"]), None) or names[0]
    walk_seq = next((r["name"] for r in per_cat["walk"]), None) or names[-1]
    t_run, t_walk = read_truth(run_dir, run_seq), read_truth(run_dir, walk_seq)
    ctl["motions"] = {"run": run_seq, "walk": walk_seq}
    fat = fat_sweep(sim, {"run": (t_run["theta"], t_run["trans"]), "walk": (t_walk["theta"], t_walk["trans"])}, stats=stats)
    ctl["fat_sweep"] = {k: v for k, v in fat.items() if k != "_renders"}
    tgt["fat_ratio"] = judged("fat_ratio", fat["ratio_mean_offset"])
    ctl["fat_monotonic"] = fat["monotonic"]
    stop = stop_decay(sim, t_run["theta"], t_run["trans"])
    ctl["stop_decay"] = stop
    tgt["stop_decay_s"] = judged("stop_decay_s", stop["soft_time_constant_s"])
    conv = substep_convergence(body, config, t_run["theta"][:150], t_run["trans"][:150], regions=regions)
    ctl["substep_convergence"] = conv
    tgt["substep_rel_rms"] = judged("substep_rel_rms", conv["rel_rms"])
    gal = galilean(sim)
    tgt["galilean_max_mm"] = judged("galilean_max_mm", gal)

    report["all_ok"] = all(v["ok"] for v in tgt.values())
    out_dir.mkdir(parents=True, exist_ok=True)
    from jsoft.files import write_text

    write_text(out_dir / "validation.json", json.dumps(report, indent=2, default=float))
    if plots:
        fig_dir.mkdir(parents=True, exist_ok=True)
        _plots(fig_dir, report, spectra, fat, stop, soft_names)
        if fat.get("_renders"):
            _render_fat(run_dir / "renders" / "data_heavy_thin.png", body, fat["_renders"])
    summary = {"fat_ratio": tgt["fat_ratio"]["value"], "linearity_residual": lin_mean,
               "linearity_residual_free_running": lin_free,
               "targets_ok": {k: v["ok"] for k, v in tgt.items()}, "all_ok": report["all_ok"]}
    for k, v in tgt.items():
        summary[k] = v["value"]
    return summary


def _simulate_all(sim_or_body, jobs, config=None, regions=None, batch: int = 8) -> dict:
    """{job index: (vertices (T, V, 3), offsets (T, V, 3))} for a list of Jobs."""
    from jsoft.sim.simulator import Chunk, Simulator

    sim = sim_or_body if isinstance(sim_or_body, Simulator) else Simulator(sim_or_body, config, batch=batch, regions=regions)
    parts: dict = {}
    for ev in sim.stream(jobs):
        if isinstance(ev, Chunk):
            parts.setdefault(ev.job, []).append(ev)
    out = {}
    for j, chunks in parts.items():
        chunks.sort(key=lambda c: c.start)
        out[j] = (np.concatenate([c.vertices for c in chunks]), np.concatenate([c.offsets for c in chunks]))
    return out


def beta_for_fatness(body, phi_target: float, stats=None, axis: int = 1, span: float = 5.0) -> np.ndarray:
    """A beta (zeros except beta[axis]) whose fatness phi is phi_target (linear interpolation on a grid)."""
    from jsoft.body import regions as R

    grid = np.linspace(-span, span, 41).astype(np.float32)
    betas = np.zeros((len(grid), body.num_betas), np.float32)
    betas[:, axis] = grid
    phi = np.asarray(R.fatness(body, betas, stats))
    order = np.argsort(phi)
    b = np.zeros(body.num_betas, np.float32)
    b[axis] = float(np.interp(phi_target, phi[order], grid[order]))
    return b


def fat_sweep(sim, motions: dict, stats=None, phis=(-2.0, -1.0, 0.0, 1.0, 2.0)) -> dict:
    """Mean |Delta| (mm) and mean offset speed (mm/s) of the same motions on bodies of fatness phi.

    motions: {name: (theta, trans)}. Shapes vary beta[1] only (the fat axis of the default body).
    Returns per-phi numbers, ratio_mean_offset / ratio_speed (phi = +2 over phi = -2), monotonic, and
    `_renders` (frames of the first motion on the heaviest and thinnest body).
    """
    from jsoft.sim.simulator import Job

    body = sim.body
    betas = [beta_for_fatness(body, p, stats) for p in phis]
    jobs, keys = [], []
    for i, beta in enumerate(betas):
        for m, (th, tr) in motions.items():
            jobs.append(Job(f"fat_sweep_phi{phis[i]:+.0f}_{m}", beta, th, tr))
            keys.append((i, m))
    res = _simulate_all(sim, jobs)
    rows = []
    for i, p in enumerate(phis):
        mags, speeds = [], []
        for j, (k, m) in enumerate(keys):
            if k != i:
                continue
            off = res[j][1]
            mags.append(1000 * float(np.linalg.norm(off, axis=-1).mean()))
            speeds.append(1000 * float(np.linalg.norm(np.diff(off, axis=0), axis=-1).mean() * sim.config.fps))
        rows.append({"phi": p, "beta1": float(betas[i][1]), "mean_offset_mm": float(np.mean(mags)),
                     "mean_speed_mm_s": float(np.mean(speeds))})
    lo, hi = rows[0], rows[-1]
    first = next(iter(motions))
    renders = {}
    for label, i in (("thin", 0), ("heavy", len(phis) - 1)):
        j = keys.index((i, first))
        renders[label] = (betas[i], res[j][0], res[j][1], phis[i])
    mono = all(b["mean_offset_mm"] > a["mean_offset_mm"] and b["mean_speed_mm_s"] > a["mean_speed_mm_s"]
               for a, b in itertools.pairwise(rows))
    return {"rows": rows, "ratio_mean_offset": hi["mean_offset_mm"] / max(lo["mean_offset_mm"], 1e-12),
            "ratio_speed": hi["mean_speed_mm_s"] / max(lo["mean_speed_mm_s"], 1e-12), "monotonic": bool(mono),
            "_renders": renders}


def stop_decay(sim, theta, trans, stop: int | None = None, hold: int = 90, beta=None) -> dict:
    """Envelope time constant (s) of the soft tissue after the body freezes mid-motion.

    The motion plays until frame `stop` (default: its middle) and then holds that pose and position for
    `hold` frames; the decay is read from 6 frames after the stop on (the smoothed deceleration is over).
    """
    from jsoft.body import regions as R
    from jsoft.sim.simulator import Job

    body = sim.body
    theta = np.asarray(theta, np.float32)
    trans = np.asarray(trans, np.float32)
    stop = len(theta) // 2 if stop is None else int(stop)
    th = np.concatenate([theta[:stop + 1], np.repeat(theta[stop:stop + 1], hold, 0)])
    tr = np.concatenate([trans[:stop + 1], np.repeat(trans[stop:stop + 1], hold, 0)])
    beta = np.zeros(body.num_betas, np.float32) if beta is None else beta
    verts, _ = _simulate_all(sim, [Job("stop_decay", beta, th, tr)])[0]
    from jsoft.body.lbs import skin

    u = verts - np.asarray(skin(body, beta, th, tr))
    reg = sim.regions
    start = stop + 6
    out = {"stop_frame": int(stop)}
    soft = reg.label != reg.index(R.STIFF)
    seg = u[start:, soft].reshape(len(u) - start, -1)
    out["soft_time_constant_s"] = decay_time_constant(seg, sim.config.fps)
    out["regions"] = {}
    for name in reg.names:
        if name == R.STIFF or not reg.mask(name).any():
            continue
        out["regions"][name] = decay_time_constant(u[start:, reg.mask(name)].reshape(len(u) - start, -1), sim.config.fps)
    env = np.sqrt((u[:, soft] ** 2).sum(-1).mean(-1))
    out["envelope_mm"] = (1000 * env).tolist()
    return out


def substep_convergence(body, config, theta, trans, beta=None, regions=None) -> dict:
    """RMS difference of the offsets simulated with S and 2S substeps, relative to the 2S result."""
    from jsoft.sim.simulator import Job

    beta = np.zeros(body.num_betas, np.float32) if beta is None else beta
    job = [Job("substeps", beta, theta, trans)]
    a = _simulate_all(body, job, config, regions, batch=1)[0][1]
    b = _simulate_all(body, job, config.replace(substeps=2 * config.substeps), regions, batch=1)[0][1]
    rms = lambda q: float(np.sqrt(np.mean(np.asarray(q, np.float64) ** 2)))
    return {"substeps": [config.substeps, 2 * config.substeps], "rel_rms": rms(a - b) / max(rms(b), 1e-30),
            "rms_diff_mm": 1000 * rms(a - b)}


def galilean(sim, frames: int = 120, velocity=(1.5, 0.0, 2.0)) -> float:
    """Max |u| (mm) over the sequence when the body translates at constant velocity (should be ~0)."""
    from jsoft.body.lbs import skin
    from jsoft.sim.simulator import Job

    body = sim.body
    beta = np.zeros(body.num_betas, np.float32)
    theta = np.zeros((frames, body.num_joints, 3), np.float32)
    trans = (np.arange(frames)[:, None] / sim.config.fps * np.asarray(velocity)).astype(np.float32)
    verts, _ = _simulate_all(sim, [Job("galilean", beta, theta, trans)])[0]
    return 1000.0 * float(np.abs(verts - np.asarray(skin(body, beta, theta, trans))).max())


def _plots(fig_dir, report, spectra, fat, stop, soft_names) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 3, figsize=(16, 9))
    ds, ctl = report["dataset"], report["controlled"]
    # (a) magnitudes per region
    a = ax[0, 0]
    names = [n for n in soft_names + ["stiff"] if n in ds.get("run_regions", {}) or n in ds.get("walk_regions", {})]
    x = np.arange(len(names))
    for k, (cat, col) in enumerate((("walk", "tab:blue"), ("run", "tab:red"))):
        regs = ds.get(f"{cat}_regions", {})
        a.bar(x + (k - 0.5) * 0.4, [regs.get(n, {}).get("p99_mm", 0) for n in names], 0.4, color=col, label=f"{cat} p99")
    a.axhspan(10, 40, color="tab:red", alpha=0.08, label="run target 10-40 mm")
    a.axhspan(2, 10, color="tab:blue", alpha=0.08, label="walk target 2-10 mm")
    a.set_xticks(x, names, rotation=45, ha="right")
    a.set_ylabel("|u| p99 (mm), average bodies")
    a.legend(fontsize=7)
    a.set_title("displacement per region")
    # (b) spectra
    a = ax[0, 1]
    for cat, col in (("walk", "tab:blue"), ("run", "tab:red")):
        if cat in spectra:
            fr, pw = spectra[cat]
            a.semilogy(fr, pw / pw.max(), color=col, label=cat)
    a.axvline(15, color="k", ls="--", lw=0.8)
    a.set_xlabel("Hz")
    a.set_ylabel("power (normalised)")
    a.legend()
    a.set_title("spectra of soft-tissue displacement")
    # (c) stop decay
    a = ax[0, 2]
    env = np.asarray(stop["envelope_mm"])
    t = np.arange(len(env)) / 60.0
    a.plot(t, env)
    a.axvline(stop["stop_frame"] / 60.0, color="k", ls="--", lw=0.8)
    a.set_xlabel("s")
    a.set_ylabel("RMS |u| of soft vertices (mm)")
    a.set_title(f"stop decay: tau = {stop['soft_time_constant_s']:.2f} s (target 0.15-0.45)")
    # (d) fat sweep
    a = ax[1, 0]
    phis = [r["phi"] for r in fat["rows"]]
    a.plot(phis, [r["mean_offset_mm"] for r in fat["rows"]], "o-", label="mean |Delta| (mm)")
    a2 = a.twinx()
    a2.plot(phis, [r["mean_speed_mm_s"] for r in fat["rows"]], "s--", color="tab:orange", label="mean speed (mm/s)")
    a.set_xlabel("fatness phi")
    a.set_title(f"fat sweep: ratio phi+2/-2 = {fat['ratio_mean_offset']:.1f}x (target >= 3)")
    a.legend(loc="upper left", fontsize=8)
    a2.legend(loc="lower right", fontsize=8)
    # (e) free decay
    a = ax[1, 1]
    fd = ctl.get("free_decay", {})
    names = list(fd)
    x = np.arange(len(names))
    a.bar(x - 0.2, [fd[n]["design_freq_hz"] for n in names], 0.4, label="design f (Hz)", color="0.7")
    a.bar(x + 0.2, [fd[n]["freq_hz"] for n in names], 0.4, label="measured f (Hz)", color="tab:green")
    a.set_xticks(x, names, rotation=45, ha="right")
    a.legend(fontsize=8)
    a.set_title("free decay per region (mean body)")
    a = ax[1, 2]
    a.bar(x - 0.2, [fd[n]["design_zeta"] for n in names], 0.4, label="design zeta", color="0.7")
    a.bar(x + 0.2, [fd[n]["zeta"] for n in names], 0.4, label="measured zeta", color="tab:purple")
    a.set_xticks(x, names, rotation=45, ha="right")
    a.legend(fontsize=8)
    a.set_title("damping per region")
    fig.tight_layout()
    from jsoft.viz.render import save_figure

    save_figure(fig_dir / "data_validation.png", fig, dpi=90)  # atomic: never a half-written figure
    plt.close(fig)


def _render_fat(path, body, renders, frames: int = 3) -> None:
    """Front and side views of the thinnest and heaviest body on the same motion, coloured by |Delta|."""
    from jsoft.viz.render import colormap, render, save_png, tile

    faces = np.asarray(body.faces)
    images, labels = [], []
    _, _, off_h, _ = renders["heavy"]
    speed = np.linalg.norm(np.diff(off_h, axis=0), axis=-1).mean(1)
    picks = sorted(np.argsort(speed)[::-1][:: max(len(speed) // (3 * frames), 1)][:frames]) if len(speed) else [0]
    for label in ("heavy", "thin"):
        _, verts, off, phi = renders[label]
        mag = 1000 * np.linalg.norm(off, axis=-1)
        for f in picks:
            centre = verts[f].mean(0) * np.array([1, 0, 1])
            for view in ("front", "side"):
                images.append(render(verts[f] - centre, faces, colors=colormap(mag[f], 0.0, 40.0), view=view, size=(220, 300)))
                labels.append(f"{label} phi={phi:+.0f} t={f / 60:.2f}s")
    save_png(path, tile(images, cols=2 * len(picks), labels=labels, title="|Delta| 0 (dark) - 40 mm (yellow)"))
