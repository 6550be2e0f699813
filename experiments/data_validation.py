"""The simulated dataset's validation report (`python -m experiments.run data --validate`).

`validate_dataset` measures a run's data/ (displacement per region and motion category, spectra,
round trip, strain-limit activity, the Dyna-style linearity index) and runs the controlled simulations
of `jsoft.sim.checks` (free decay, stop decay, fat sweep, substep convergence, Galilean invariance);
every number is judged against `TARGETS`, the simulator's validation targets (docs/measurements/sim.md).
It writes data/validation.json, figures/data_validation.png and renders/data_heavy_thin.png.
Data made by the volume engine is validated by `experiments.volume_validation` (fem.md's targets).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from experiments.validation_common import judge, motion_category, within
from jsoft.body import regions as R
from jsoft.data import names as seqnames
from jsoft.sim.checks import (
    fat_sweep,
    free_decay_by_region,
    galilean,
    stop_decay,
    substep_convergence,
)
from jsoft.sim.signals import (
    ar2_residual_fast,
    band_fraction,
    motion_features,
    region_stats,
    spectrum,
)

# The simulator's validation targets (docs/measurements/sim.md), as (low, high) bounds; None = open side.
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
    return within(TARGETS[name], value)


def judged(name: str, value) -> dict:
    """{"value", "target", "ok"} for a report."""
    return judge(TARGETS[name], value)


def validate_dataset(run_dir, body, splits: dict, config=None, out_dir=None, plots: bool = True,
                     progress=print, model: str = "membrane", budget=None) -> dict:
    """Check a simulated dataset (data/ of a run folder) and the simulator against `TARGETS`.

    Writes data/validation.json (everything measured, each target with its value and ok flag) and
    figures/data_*.png; returns the compact summary for metrics.json (fat_ratio, linearity_residual,
    magnitudes, frequencies, decay times, ...). config: the SimConfig (VolumeConfig) the data was made
    with. model: the engine that made it; "volume" data is checked against fem.md's targets by
    `experiments.volume_validation.validate_volume` (budget: its `Budget` of probe lengths and steps).
    """
    if model == "volume":
        from experiments.volume_validation import Budget, validate_volume

        return validate_volume(run_dir, body, splits, config, out_dir=out_dir, plots=plots, progress=progress,
                               budget=budget or Budget())
    if model != "membrane":
        raise ValueError(f"unknown soft-tissue engine {model!r} (expected membrane or volume)")
    import jax

    from jsoft.body.lbs import skin
    from jsoft.data.dyna import DynaFile
    from jsoft.data.store import read_truth
    from jsoft.files import write_json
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
    pose = jax.jit(lambda b, th, tr: skin(body, b, th, tr))
    pose_offsets = jax.jit(lambda b, th, tr, o: skin(body, b, th, tr, o))
    soft_mask = regions.label != regions.index(R.STIFF)

    # -- 1. the dataset itself -------------------------------------------------------------------
    progress("validate: reading the dataset")
    per_cat: dict = {"walk": [], "run": [], "other": []}
    spectra: dict = {}
    round_trip = 0.0
    strain = []
    by_subject: dict = {}
    whole_body = []
    linearity_inputs = {}  # name -> soft offsets, motion features, phi (the AR(2) fit below)
    with DynaFile(h5) as f:
        for name in names:
            t = read_truth(run_dir, name)
            verts = f.read(name)
            xhat = np.asarray(pose(t["beta"], t["theta"], t["trans"]))
            u = verts - xhat
            mag = 1000.0 * np.linalg.norm(u, axis=-1)  # (T, V) mm
            subject = seqnames.subject_of(name)
            phi = float(R.fatness(body, t["beta"], stats))
            cat = motion_category(name)
            average = abs(phi) < 1.0
            stats_r = region_stats(mag, regions)
            per_cat[cat].append({"name": name, "phi": phi, "average": average, "regions": stats_r,
                                 "mean": float(mag.mean())})
            if average:
                whole_body.append(float(mag.mean()))
            if cat in ("walk", "run"):
                fr, pw = spectrum(u[:, soft_mask], fps)  # a clip shorter than a segment has a coarser grid
                spectra.setdefault(cat, []).append((fr, pw.reshape(len(fr), -1).sum(1)))
            if len(strain) < 4:  # round trip on a few sequences: LBS(v + Delta) = x
                posed = np.asarray(pose_offsets(t["beta"], t["theta"], t["trans"], t["offsets"]))
                round_trip = max(round_trip, 1000.0 * float(np.abs(posed - verts).max()))
            if "strain_limit_fraction" in t:
                strain.append(float(t["strain_limit_fraction"]))
            else:
                strain.append(float("nan"))
            by_subject.setdefault(subject, []).append(name)
            linearity_inputs[name] = (np.asarray(t["offsets"][:, soft_mask], np.float32),
                                      motion_features(t["theta"], t["trans"], fps), phi)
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
    if spectra:
        for cat, pws in spectra.items():
            # Each sequence's power density (a fraction of its total per Hz), on the finest grid of the category.
            fr = max((f for f, _ in pws), key=len)
            pw = np.mean([np.interp(fr, f, p / max(p.sum() * (f[1] - f[0]), 1e-30)) for f, p in pws], 0)
            peaks = [int(i) for i in np.argsort(pw)[::-1] if 0 < i < len(pw) - 1 and pw[i] >= pw[i - 1] and pw[i] >= pw[i + 1]][:4]
            ds[f"{cat}_spectrum_peaks_hz"] = sorted(float(fr[i]) for i in peaks)
            tgt[f"energy_above_15hz_{cat}"] = judged("energy_above_15hz", band_fraction(fr, pw, 15.0))
            spectra[cat] = (fr, pw)

    # Linearity index: the Dyna-style AR(2) baseline (PCA of the offsets, motion inputs, coefficients
    # linear in phi) fitted in-sample on the whole dataset; also per subject (no phi terms).
    progress("validate: linearity index (AR(2) in-sample)")
    offs, feats, phis, owner = [], [], [], []
    for subject, seqs in sorted(by_subject.items()):
        for name in seqs:
            o, feat, phi = linearity_inputs[name]
            offs.append(o)
            feats.append(feat)
            phis.append(phi)
            owner.append(subject)
    every = np.ones(int(soft_mask.sum()), bool)
    joint = ar2_residual_fast(offs, feats, every, phis=phis)
    lin = {s: ar2_residual_fast([o for o, w in zip(offs, owner) if w == s], [f for f, w in zip(feats, owner) if w == s], every)
           for s in sorted(by_subject)}
    del offs, linearity_inputs
    ds["linearity_dyna_style"] = joint
    ds["linearity_per_subject"] = lin
    lin_mean = float(joint["residual"])
    lin_free = float(joint["residual_free_running"])
    tgt["linearity_residual"] = judged("linearity_residual", lin_mean)
    tgt["linearity_residual_free_running"] = judged("linearity_residual", lin_free)

    # -- 2. controlled simulations on the mean shape and a fat sweep ---------------------------------
    ctl = report["controlled"]
    progress("validate: controlled simulations (free decay, stop decay, fat sweep, substeps)")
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
    write_json(out_dir / "validation.json", report)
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
