"""fem.md's validation targets 1-9 on a dataset made by the volume engine (`data --validate` with
`sim.model: volume`; how each is measured: docs/measurements/volume_validation.md).

  1 rest stability  still rest pose; a still body bent forward, after settling; constant-velocity translation
  2 convergence     2x iterations and 2x substeps on a running clip; inverted tets and NaN in the dataset
  3 volume          per-region volume change of the engine's runs of dataset clips (total, and over LBS's)
  4 gravity         bent forward 90 degrees: the belly / breast rest-space sag
  5 contact         thigh-thigh and upper arm-torso penetration on sampled dataset frames (simulated, LBS);
                    breast-torso and belly-thigh reported beside them
  6 magnitudes      whole-body mean |Delta|, soft-region per-sequence max (running), still-vertex fraction
  7 spectra         free-decay frequency per soft region (root bump); the dataset's energy above 15 Hz
  8 fat             fat sweep phi -2 .. +2 (`jsoft.sim.checks.fat_sweep`)
  9 nonlinearity    held-out PCA vs autoencoder, in-sample AR(2) on a PCA code: reported, not judged

The controlled simulations (`jsoft.sim.volume.checks`) run the mean shape in batches of one with the
dataset's VolumeConfig. Writes data/validation.json and figures/volume_validation.png.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from experiments.validation_common import judge, motion_category
from jsoft.body import regions as R

# fem.md's targets as (low, high) bounds; None = open side. Per-region / per-pair entries share a row.
VOLUME_TARGETS = {
    "rest_still_max_mm": (None, 0.1),  # 1: |u| of a still body after settling
    "posed_still_drift_mm": (None, 0.1),
    "galilean_max_mm": (None, 0.1),  # fem.md gives no number: the stillness bound
    "iterations_rel_rms": (None, 0.03),  # 2
    "substeps_rel_rms": (None, 0.03),
    "inverted_tet_frames": (None, 0.0),
    "nan_sequences": (None, 0.0),
    "volume_change_max": (None, 0.02),  # 3 (the change over pure skinning is reported beside, not judged)
    "gravity_sag_mm": (5.0, None),  # 4: gravity_sag_mm_<region>
    "penetration_mm": (None, 1.0),  # 5: penetration_mm_<pair>
    "whole_body_mean_mm": (3.0, 7.0),  # 6
    "running_soft_max_mm": (20.0, 60.0),
    "still_vertex_fraction": (None, 0.30),
    "free_decay_hz": (1.5, 6.0),  # 7: free_decay_hz_<region>
    "energy_above_15hz": (None, 0.05),
    "fat_ratio": (2.0, None),  # 8
    "fat_speed_ratio": (2.0, None),
    "fat_monotonic": (1.0, None),
}


def judged(row: str, value) -> dict:
    """{"value", "target", "ok"} of target `row` of VOLUME_TARGETS (per-region entries share their row)."""
    return judge(VOLUME_TARGETS[row], value)


class Budget(NamedTuple):
    """Sizes of the validation (defaults: a few minutes on the default dataset, 2 CPU cores).

    clip_frames: frames of a dataset clip in the convergence, volume and fat-sweep runs; fat_motions: dataset
    clips in the fat sweep and the volume runs (a running one first, then a walk); still_frames: the
    constant-velocity run; bend_frames / settle_frames: the bent-forward hold and when it counts as settled;
    contact_stride: every n-th frame of each sequence for the contact measure (dense: the deepest contact
    can last a few frames); decay_window: seconds of free decay after the root bump; ae_*: the
    autoencoder's sizes, Adam steps (0: PCA only), batch (32 trains more samples per second than 64 or more
    on 2 cores, measured) and training-frame stride; ar2_components: the AR(2)'s PCA code."""

    clip_frames: int = 120
    still_frames: int = 120
    bend_frames: int = 180
    settle_frames: int = 120
    fat_phis: tuple = (-2.0, -1.0, 0.0, 1.0, 2.0)
    fat_motions: int = 1
    contact_stride: int = 3
    decay_window: float = 2.1
    ae_sizes: tuple = (25, 50, 100)
    ae_steps: int = 400
    ae_batch: int = 32
    ae_stride: int = 4
    ar2_components: int = 25


def validate_volume(run_dir, body, splits: dict, config, out_dir=None, plots: bool = True, progress=print,
                    budget: Budget = Budget()) -> dict:
    """Measure fem.md's targets on a run's volume-engine data; config: the VolumeConfig it was made with.

    Returns the summary for metrics.json's data.validation: "targets" {name: {"value", "target", "ok"}},
    "nonlinearity" (target 9's measures), "all_ok", and fat_ratio / linearity_residual for the log line."""
    from jsoft.files import write_json
    from jsoft.sim.volume import VolumeConfig, VolumeSimulator

    run_dir = Path(run_dir)
    out_dir = Path(out_dir) if out_dir is not None else run_dir / "data"
    config = config or VolumeConfig()
    regions = R.paint(body)
    start = t0 = time.perf_counter()
    timings: dict = {}

    def lap(key):
        nonlocal t0
        timings[key] = time.perf_counter() - t0
        t0 = time.perf_counter()

    progress("validate (volume): reading the dataset (magnitudes, spectra, inverted tets, NaN, contact)")
    betas = _betas(body, splits, budget)
    sim = VolumeSimulator(body, config, batch=1, regions=regions, betas=betas)
    free = np.asarray(sim.layout.free[: body.num_vertices], bool)
    ds, arrays = _dataset(run_dir, body, splits, regions, free, budget, config.fps)
    if ds["inverted_tet_frames"] is not None:  # of kept tets (with a simulated node; this layout's) x frames
        ds["inverted_fraction"] = ds["inverted_tet_frames"] / max(int(sim.layout.keep.sum()) * ds["frames"], 1)
    lap("dataset_s")
    progress("validate (volume): nonlinearity (AR(2) in-sample, PCA vs autoencoder held out)")
    nl = _nonlinearity(body, arrays, budget)
    del arrays
    lap("nonlinearity_s")
    ctl = _controlled(sim, ds, run_dir, budget, progress, timings)
    lap("controlled_s")
    tgt = _targets(ds, ctl)
    report = {"engine": "volume", "targets": tgt, "dataset": ds, "controlled": ctl, "nonlinearity": nl,
              "budget": budget._asdict(), "all_ok": all(v["ok"] for v in tgt.values())}
    if plots:
        _plots(run_dir / "figures" / "volume_validation.png", report)
    lap("plots_s")
    timings["total_s"] = time.perf_counter() - start
    report["timings_s"] = timings
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json(out_dir / "validation.json", report)
    ar2 = nl["ar2"]
    return {"model": "volume", "targets": tgt, "targets_ok": {k: v["ok"] for k, v in tgt.items()},
            "all_ok": report["all_ok"], "fat_ratio": tgt["fat_ratio"]["value"],
            "linearity_residual": ar2["residual"], "linearity_residual_free_running": ar2["residual_free_running"],
            "nonlinearity": {"ar2_residual": ar2["residual"], "ar2_residual_free_running": ar2["residual_free_running"],
                             "ar2_components": ar2["components"], "ar2_explained": ar2["explained"],
                             "pca_vs_ae": nl["subspace"]["rows"], "ae_steps": nl["subspace"]["steps"]},
            "timings_s": timings}


def _betas(body, splits, budget: Budget) -> list:
    """Every dataset body and fat-sweep body: the controlled runs' layout (which nodes are free) is made
    valid for all of them, as the data stage's is for its bodies."""
    from jsoft.sim.checks import beta_for_fatness

    stats = R.population_stats(body)
    fat = [beta_for_fatness(body, p, stats) for p in budget.fat_phis]
    return [np.asarray(b, np.float32) for b in splits.get("betas", {}).values()] + fat


# ---------------------------------------------------------------------------------------------------
# The dataset itself (targets 2, 5, 6, 7) and what target 9 needs


def _dataset(run_dir, body, splits, regions, free, budget: Budget, fps: float) -> tuple[dict, dict]:
    """(measures, arrays for the nonlinearity) from one pass over every sequence of the dataset."""
    from jsoft.body import hostmath
    from jsoft.data.dyna import DynaFile
    from jsoft.data.names import subject_of
    from jsoft.data.store import read_truth
    from jsoft.sim.signals import band_fraction, motion_features, spectrum
    from jsoft.body.regions import contact_parts, tissue_contact_parts
    from jsoft.sim.volume.checks import contact_depths, skinned

    seq = splits["sequences"]
    judged = contact_parts(body)  # fem.md's target 5; the tissue pairs are reported beside them
    parts = {**judged, **tissue_contact_parts(body, regions=regions)}
    surfaces = {**contact_parts(body, 0), **tissue_contact_parts(body, 0, regions)}
    stats = R.population_stats(body)
    soft = regions.label != regions.index(R.STIFF)
    rows, depth = [], {p: {"simulated": [], "lbs": []} for p in parts}
    vsum = {True: np.zeros(body.num_vertices), False: np.zeros(body.num_vertices)}
    vframes = {True: 0, False: 0}
    grid = np.linspace(0.0, fps / 2, 61)
    density, sampled = [], 0
    arrays = {"ar2": [], "train": [], "test": [], "rests": {}}
    with DynaFile(run_dir / "data" / "dyna.h5") as f:
        for part in ("train", "validation", "test"):
            for name in seq.get(part, []):
                t = read_truth(run_dir, name)
                verts = f.read(name)
                off = np.asarray(t["offsets"], np.float32)
                finite = bool(np.isfinite(verts).all() and np.isfinite(off).all())
                mag = 1000.0 * np.linalg.norm(off, axis=-1)  # (T, V) mm
                phi = float(R.fatness(body, t["beta"], stats))
                average = abs(phi) < 1.0
                vsum[average] += mag.sum(0)
                vframes[average] += len(mag)
                fr, pw = spectrum(off[:, free], fps)
                total = pw.reshape(len(fr), -1).sum(1)
                if len(fr) > 1 and total.sum() > 0:
                    density.append(np.interp(grid, fr, total / (total.sum() * (fr[1] - fr[0]))))
                rows.append({"name": name, "split": part, "category": motion_category(name), "phi": phi,
                             "average": average, "frames": int(len(off)), "finite": finite,
                             "mean_mm": float(mag.mean()), "soft_max_mm": float(mag[:, soft].max(initial=0.0)),
                             "energy_above_15hz": band_fraction(fr, pw, 15.0),
                             "inverted_tet_frames": int(t["inverted_tet_frames"]) if "inverted_tet_frames" in t else None,
                             "skinning_inverted_tet_frames": int(t["skinning_inverted_tet_frames"])
                             if "skinning_inverted_tet_frames" in t else None})
                pick = np.arange(0, len(off), budget.contact_stride)
                sampled += len(pick)
                lbs = skinned(body, t["beta"], t["theta"][pick], t["trans"][pick])
                for key, v in (("simulated", verts[pick]), ("lbs", lbs)):
                    for pair, d in contact_depths(v, body.faces, parts, surfaces).items():
                        depth[pair][key].append(1000.0 * d)
                if part == "validation":
                    continue
                arrays["ar2"].append((off[:, free], motion_features(t["theta"], t["trans"], fps), phi))
                subject = subject_of(name)
                if subject not in arrays["rests"]:
                    arrays["rests"][subject] = hostmath.shaped(body, t["beta"]).astype(np.float32)
                arrays[part].append((off[::budget.ae_stride].copy(), subject))  # a view would keep all of off
    ds = {"sequences": rows, "frames": int(sum(r["frames"] for r in rows))}
    ds["nan_sequences"] = [r["name"] for r in rows if not r["finite"]]
    inv = [r["inverted_tet_frames"] for r in rows if r["inverted_tet_frames"] is not None]
    ds["inverted_tet_frames"] = int(sum(inv)) if inv else None
    ds["skinning_inverted_tet_frames"] = int(sum(r["skinning_inverted_tet_frames"] or 0 for r in rows))
    use = [True] if vframes[True] else [True, False]  # the average bodies (|phi| < 1), else every body
    per_vertex = sum(vsum[k] for k in use) / max(sum(vframes[k] for k in use), 1)
    ds["magnitude_bodies"] = "average (|phi| < 1)" if len(use) == 1 else "all (no average body)"
    ds["per_vertex_mean_mm"] = per_vertex.tolist()
    ds["whole_body_mean_mm"] = float(per_vertex.mean())
    ds["still_vertex_fraction"] = float((per_vertex < 0.5).mean())
    for source, keep in (("run, average bodies", lambda r: r["category"] == "run" and r["average"]),
                         ("run, all bodies", lambda r: r["category"] == "run"), ("every sequence", lambda r: True)):
        peaks = [r["soft_max_mm"] for r in rows if keep(r)]
        if peaks:
            ds["running_soft_max"] = {"source": source, "median_mm": float(np.median(peaks)),
                                      "max_mm": float(np.max(peaks)), "sequences": len(peaks)}
            break
    weights = np.array([r["frames"] for r in rows], np.float64)
    ds["energy_above_15hz"] = float(np.average([r["energy_above_15hz"] for r in rows], weights=weights))
    ds["spectrum"] = {"hz": grid.tolist(), "density": np.mean(density, 0).tolist() if density else []}
    ds["contact"] = {"stride": budget.contact_stride, "pairs": {}, "judged": list(judged)}
    for pair, got in depth.items():
        out = {}
        for key, vals in got.items():
            v = np.concatenate(vals) if vals else np.zeros(0)
            out[key] = {"max_mm": float(v.max(initial=0.0)), "p99_mm": float(np.percentile(v, 99)) if len(v) else 0.0,
                        "frames_over_1mm": float((v > 1.0).mean()) if len(v) else 0.0}
        ds["contact"]["pairs"][pair] = out
    ds["contact"]["frames"] = sampled
    return ds, arrays


def _nonlinearity(body, arrays, budget: Budget) -> dict:
    """Target 9: the AR(2) residual of a PCA code (Dyna's model: coefficients linear in phi) in-sample on the
    train and test sequences, and held-out PCA vs the PCA-initialised autoencoder (train -> test)."""
    from jsoft.sim.nonlinearity import Offsets, subspace_errors
    from jsoft.sim.signals import ar2_residual_fast

    offs, feats, phis = zip(*arrays["ar2"])
    every = np.ones(offs[0].shape[1], bool)
    ar2 = ar2_residual_fast(list(offs), list(feats), every, components=budget.ar2_components, phis=list(phis))
    names = sorted(arrays["rests"])
    rests = np.stack([arrays["rests"][s] for s in names])

    def stacked(items):
        if not items:
            return Offsets(np.zeros((0, body.num_vertices, 3), np.float32), np.zeros(0, np.int32), rests)
        return Offsets(np.concatenate([d for d, _ in items]),
                       np.concatenate([np.full(len(d), names.index(s), np.int32) for d, s in items]), rests)

    sub = subspace_errors(stacked(arrays["train"]), stacked(arrays["test"]), np.asarray(body.faces),
                          budget.ae_sizes, budget.ae_steps, batch=budget.ae_batch)
    return {"ar2": ar2, "subspace": sub}


# ---------------------------------------------------------------------------------------------------
# Controlled simulations (targets 1, 2, 3, 4, 7, 8)


def _clips(rows, run_dir, frames: int, count: int) -> dict:
    """{sequence name: (theta, trans)} of up to `count` dataset clips, cut to `frames`: a running one first,
    then a walk, then any (average bodies first, each by name)."""
    from jsoft.data.store import read_truth

    order = sorted(rows, key=lambda r: (not r["average"], r["name"]))
    picked: list[str] = []
    for category in ("run", "walk", None):
        for r in order:
            if len(picked) < count and r["name"] not in picked and category in (None, r["category"]):
                picked.append(r["name"])
                if category is not None:
                    break
    clips = {}
    for name in picked:
        t = read_truth(run_dir, name)
        clips[name] = (t["theta"][:frames], t["trans"][:frames])
    return clips


def _controlled(sim, ds, run_dir, budget: Budget, progress, timings) -> dict:
    """The mean shape's probes, convergence and volume on dataset clips, and the fat sweep (sim: batch 1,
    its layout made for the dataset's and the fat sweep's bodies, `_betas`)."""
    from jsoft.sim.checks import fat_sweep, galilean
    from jsoft.sim.simulator import Job
    from jsoft.sim.volume.checks import Batched, convergence, free_decay_spectrum, gravity_sag

    body = sim.body
    zero = np.zeros(body.num_betas, np.float32)
    stats = R.population_stats(body)
    clips = _clips(ds["sequences"], run_dir, budget.clip_frames, max(budget.fat_motions, 1))
    ctl: dict = {"clips": list(clips)}
    t0 = time.perf_counter()
    progress("validate (volume): rest stability and gravity (still rest pose, bent forward 90 deg, constant velocity)")
    ctl["gravity"] = gravity_sag(sim, 90.0, budget.bend_frames, budget.settle_frames)
    ctl["galilean_max_mm"] = galilean(sim, frames=budget.still_frames)
    timings["rest_gravity_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    progress("validate (volume): free decay per region (a 4 cm raised-cosine bump of the root)")
    ctl["free_decay"] = free_decay_spectrum(sim, window=budget.decay_window)
    timings["free_decay_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    name, (theta, trans) = next(iter(clips.items()))
    progress(f"validate (volume): convergence (2x iterations, 2x substeps) on {name}, mean shape, {len(theta)} frames")
    conv = convergence(sim, Job(name, zero, theta, trans))
    runs = {name: conv.pop("base_stats")}
    for other, (th, tr) in list(clips.items())[1:]:
        runs[other] = sim.simulate_one(Job(other, zero, th, tr)).stats
    ctl["convergence"] = dict(conv, clip=name)
    ctl["volume"] = _volume_stats(runs)
    timings["convergence_volume_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    progress(f"validate (volume): fat sweep phi {budget.fat_phis[0]:+.0f} .. {budget.fat_phis[-1]:+.0f} on {', '.join(clips)}")
    fat = fat_sweep(Batched(sim), clips, stats=stats, phis=budget.fat_phis)
    ctl["fat_sweep"] = {k: v for k, v in fat.items() if k != "_renders"}
    timings["fat_sweep_s"] = time.perf_counter() - t0
    return ctl


def _volume_stats(runs: dict) -> dict:
    """Per region, the max over runs of the engine's volume statistics (fractions |V / V_ref - 1|)."""
    out = {"runs": list(runs)}
    for key in ("volume_change", "skinning_volume_change", "excess_volume_change"):
        regions = sorted({r for s in runs.values() for r in s.get(key, {})})
        out[key] = {r: max(s[key][r] for s in runs.values() if r in s.get(key, {})) for r in regions}
    return out


def _targets(ds, ctl) -> dict:
    grav, conv, vol, fat = ctl["gravity"], ctl["convergence"], ctl["volume"], ctl["fat_sweep"]
    nan = float("nan")
    tgt = {"rest_still_max_mm": judged("rest_still_max_mm", grav["rest_max_mm"]),
           "posed_still_drift_mm": judged("posed_still_drift_mm", grav["drift_mm"]),
           "galilean_max_mm": judged("galilean_max_mm", ctl["galilean_max_mm"]),
           "iterations_rel_rms": judged("iterations_rel_rms", conv["iterations"]),
           "substeps_rel_rms": judged("substeps_rel_rms", conv["substeps"]),
           "inverted_tet_frames": judged("inverted_tet_frames", nan if ds["inverted_tet_frames"] is None
                                         else ds["inverted_tet_frames"]),
           "nan_sequences": judged("nan_sequences", len(ds["nan_sequences"])),
           "volume_change_max": judged("volume_change_max", max(vol["volume_change"].values(), default=nan))}
    for region, r in grav["regions"].items():
        tgt[f"gravity_sag_mm_{region}"] = judged("gravity_sag_mm", r["sag_mm"])
    for pair in ds["contact"]["judged"]:
        tgt[f"penetration_mm_{pair}"] = judged("penetration_mm", ds["contact"]["pairs"][pair]["simulated"]["max_mm"])
    tgt["whole_body_mean_mm"] = judged("whole_body_mean_mm", ds["whole_body_mean_mm"])
    tgt["running_soft_max_mm"] = judged("running_soft_max_mm", ds.get("running_soft_max", {}).get("median_mm", nan))
    tgt["still_vertex_fraction"] = judged("still_vertex_fraction", ds["still_vertex_fraction"])
    for region, r in ctl["free_decay"].items():
        tgt[f"free_decay_hz_{region}"] = judged("free_decay_hz", r["freq_hz"])
    tgt["energy_above_15hz"] = judged("energy_above_15hz", ds["energy_above_15hz"])
    tgt["fat_ratio"] = judged("fat_ratio", fat["ratio_mean_offset"])
    tgt["fat_speed_ratio"] = judged("fat_speed_ratio", fat["ratio_speed"])
    tgt["fat_monotonic"] = judged("fat_monotonic", float(fat["monotonic"]))
    return tgt


def _plots(path: Path, report: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jsoft.viz.render import save_figure

    ds, ctl, nl, tgt = report["dataset"], report["controlled"], report["nonlinearity"], report["targets"]
    fig, ax = plt.subplots(2, 5, figsize=(24, 9))

    def bars(a, labels, values, title, bounds, ylabel, log=False):
        x = np.arange(len(labels))
        a.bar(x, values, 0.6, color="tab:blue", zorder=2)
        lo, hi = bounds
        if lo is not None and hi is not None:
            a.axhspan(lo, hi, color="tab:green", alpha=0.15, label="target", zorder=1)
        for b in (lo, hi):
            if b is not None:
                a.axhline(b, color="k", ls="--", lw=0.8, label=None if lo is not None and hi is not None else "target")
        if log:
            a.set_yscale("log")
        a.legend(fontsize=7)
        a.set_xticks(x, labels, rotation=40, ha="right", fontsize=8)
        a.set_ylabel(ylabel)
        a.set_title(title, fontsize=10)

    names = ["rest_still_max_mm", "posed_still_drift_mm", "galilean_max_mm"]
    bars(ax[0, 0], ["rest still", "bent, settled", "constant velocity"], [max(tgt[n]["value"], 1e-4) for n in names],
         "1: still bodies stay still (max |u|, mm)", (None, 0.1), "mm", log=True)
    sag = {k[len("gravity_sag_mm_"):]: v["value"] for k, v in tgt.items() if k.startswith("gravity_sag_mm_")}
    bars(ax[0, 1], list(sag), [np.nan_to_num(v) for v in sag.values()], "4: sag bent forward 90 deg (mean, mm)",
         (5.0, None), "mm")
    vol = ctl["volume"]
    regs = list(vol["volume_change"])
    x = np.arange(len(regs))
    a = ax[0, 2]
    for k, (key, col) in enumerate((("volume_change", "tab:blue"), ("skinning_volume_change", "0.6"),
                                    ("excess_volume_change", "tab:red"))):
        a.bar(x + (k - 1) * 0.27, [100 * vol[key].get(r, 0) for r in regs], 0.27, color=col, label=key.replace("_", " "))
    a.axhline(2.0, color="k", ls="--", lw=0.8)
    a.set_xticks(x, regs, rotation=40, ha="right", fontsize=8)
    a.set_ylabel("max |V / V_ref - 1| (%)")
    a.legend(fontsize=7)
    a.set_title("3: region volume under motion (target 2 %)", fontsize=10)
    conv = ctl["convergence"]
    bars(ax[0, 3], ["2x iterations", "2x substeps"], [100 * conv["iterations"], 100 * conv["substeps"]],
         f"2: convergence on {conv['clip']} (RMS change, %)", (None, 3.0), "%")
    pairs = ds["contact"]["pairs"]
    a = ax[0, 4]
    x = np.arange(len(pairs))
    a.bar(x - 0.2, [p["simulated"]["max_mm"] for p in pairs.values()], 0.4, label="simulated")
    a.bar(x + 0.2, [p["lbs"]["max_mm"] for p in pairs.values()], 0.4, color="0.6", label="LBS of the same frames")
    a.axhline(1.0, color="k", ls="--", lw=0.8)
    a.set_xticks(x, list(pairs))
    a.set_ylabel("deepest penetration (mm)")
    a.legend(fontsize=7)
    a.set_title("5: contact (sampled dataset frames)", fontsize=10)
    a = ax[1, 0]
    a.hist(np.asarray(ds["per_vertex_mean_mm"]), bins=60, color="tab:blue")
    a.axvline(0.5, color="k", ls="--", lw=0.8)
    a.set_xlabel("per-vertex mean |Delta| (mm)")
    a.set_ylabel("vertices")
    a.set_title(f"6: whole-body mean {ds['whole_body_mean_mm']:.2f} mm (3-7), "
                f"{100 * ds['still_vertex_fraction']:.0f} % < 0.5 mm (< 30)", fontsize=10)
    a = ax[1, 1]
    if ds["spectrum"]["density"]:
        a.semilogy(ds["spectrum"]["hz"], ds["spectrum"]["density"])
    a.axvline(15, color="k", ls="--", lw=0.8)
    a.set_xlabel("Hz")
    a.set_ylabel("power density (1 / Hz)")
    a.set_title(f"7: dataset spectrum, {100 * ds['energy_above_15hz']:.1f} % above 15 Hz (< 5)", fontsize=10)
    fd = ctl["free_decay"]
    bars(ax[1, 2], list(fd), [v["freq_hz"] for v in fd.values()], "7: free-decay frequency per region (Hz)",
         (1.5, 6.0), "Hz")
    a = ax[1, 3]
    rows = ctl["fat_sweep"]["rows"]
    a.plot([r["phi"] for r in rows], [r["mean_offset_mm"] for r in rows], "o-", label="mean |Delta| (mm)")
    a2 = a.twinx()
    a2.plot([r["phi"] for r in rows], [r["mean_speed_mm_s"] for r in rows], "s--", color="tab:orange",
            label="mean speed (mm/s)")
    a.set_xlabel("fatness phi")
    a.legend(fontsize=7, loc="upper left")
    a2.legend(fontsize=7, loc="lower right")
    a.set_title(f"8: fat sweep, ratio +2 / -2: {ctl['fat_sweep']['ratio_mean_offset']:.2f} (|Delta|), "
                f"{ctl['fat_sweep']['ratio_speed']:.2f} (speed); >= 2", fontsize=10)
    a = ax[1, 4]
    sub = nl["subspace"]["rows"]
    if sub:
        a.plot([r["size"] for r in sub], [r["pca_mm"] for r in sub], "s--", label="PCA")
        if all(r["ae_mm"] is not None for r in sub):
            a.plot([r["size"] for r in sub], [r["ae_mm"] for r in sub], "^-", label=f"AE ({nl['subspace']['steps']} steps)")
    a.set_xlabel("subspace size")
    a.set_ylabel("held-out mean vertex error (mm)")
    a.legend(fontsize=7)
    a.set_title(f"9: PCA vs AE (test split); AR(2) residual {nl['ar2']['residual']:.3f} (reported)", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    save_figure(path, fig, dpi=80)
    plt.close(fig)
