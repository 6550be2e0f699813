"""fit: Levenberg-Marquardt fit of shape and pose to every 4D sequence, and extraction of the offsets."""
from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from jsoft.fit import FitOptions

DEFAULTS = {"fit": {**{f.name: f.default for f in dataclasses.fields(FitOptions)},
                    "data": None,  # a Dyna-layout .h5 to fit instead of the run's data/dyna.h5 (e.g. dyna_female.h5)
                    "noise_mm": 1.0,  # also fit noisy copies of a few sequences (accuracy under noise)
                    "noise_sequences": 2}}


def check_config(cfg: dict) -> str | None:
    f = cfg["fit"]
    if f["strategy"] not in ("scan", "kabsch", "chunk"):
        return f"'fit.strategy' = {f['strategy']!r} (expected scan, kabsch or chunk)"
    for key in ("chunk", "max_steps", "shape_frames"):
        if f[key] < 1:
            return f"'fit.{key}' = {f[key]} (expected at least 1)"
    return None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from experiments.common import add_stage_arguments

    add_stage_arguments(parser)


def _mean(rows, key):
    vals = [r[key] for r in rows if r.get(key) is not None and np.isfinite(r[key])]
    return float(np.mean(vals)) if vals else None


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from experiments.common import Timer, load_body, require, setup, update_metrics, write_text
    from jsoft import fit as fitlib
    from jsoft.data.dyna import DynaFile
    from jsoft.data.store import fit_path, read_fit, read_truth, write_fit

    cfg, run_dir = setup(args, "fit")
    f = cfg["fit"]
    h5 = Path(f["data"]) if f["data"] else run_dir / "data" / "dyna.h5"
    if not f["data"]:
        require(run_dir, ["data/dyna.h5"], "data")
    summary_path = run_dir / "fit" / "summary.json"
    body = load_body(cfg)
    options = FitOptions(**{k: f[k] for k in (fl.name for fl in dataclasses.fields(FitOptions))})
    vertices = fitlib.select_vertices(body, options.pose_vertices)
    rig = fitlib.make_rig(body, vertices, options.weight_tol)
    has_truth = (run_dir / "data" / "truth").exists() and not f["data"]
    rows, fit_s, fitted_frames = [], 0.0, 0
    with DynaFile(h5) as dyna:
        names = dyna.names
        todo = [n for n in names if args.force or not fit_path(run_dir, n).exists()]
        total = sum(dyna.num_frames(n) for n in todo)
        with tqdm(total=total, desc="fit", unit="frame", disable=None) as bar:
            for name in names:
                if name in todo:
                    meshes = dyna.read(name)
                    if meshes.shape[1] != body.num_vertices:
                        from jsoft.errors import InputError

                        raise InputError(h5, f"sequence '{name}' has {meshes.shape[1]} vertices but the body has "
                                             f"{body.num_vertices}", "meshes registered to the run's body")
                    with Timer() as t:
                        res = fitlib.fit_sequence(body, meshes, options=options, rig=rig, vertices=vertices,
                                                  name=f"{h5}:{name}", progress=bar.update)
                    fit_s += t.s
                    fitted_frames += len(meshes)
                    write_fit(run_dir, name, {**res.arrays(), "timing_s": np.asarray(t.s)})
                stored = read_fit(run_dir, name)
                row = {"name": name, "frames": int(len(stored["theta"])), "failed_frames": int(stored["flagged"].sum()),
                       "residual_mm_mean": float(np.nanmean(stored["residual_mm"][~stored["flagged"].astype(bool)]))
                       if "residual_mm" in stored else None}
                if has_truth:
                    res = fitlib.FitResult(**{k: stored[k] for k in ("beta", "theta", "trans", "offsets", "residual_mm",
                                                                     "converged", "steps", "retried")},
                                           flagged=stored["flagged"].astype(bool), shape_steps=0, shape_converged=True,
                                           timing={}, options=options)
                    acc = fitlib.evaluate(body, res, read_truth(run_dir, name), span_frames=4)
                    row.update({k: v for k, v in acc.items() if k != "regions"})
                    row["regions"] = acc.get("regions")
                rows.append(row)
        noisy = []
        if has_truth and f["noise_mm"] > 0:
            rng = np.random.default_rng(cfg["seed"])
            for name in names[: f["noise_sequences"]]:
                meshes = dyna.read(name)
                meshes = meshes + rng.normal(size=meshes.shape).astype(np.float32) * f["noise_mm"] / 1000.0
                res = fitlib.fit_sequence(body, meshes, options=options, rig=rig, vertices=vertices, name=name)
                acc = fitlib.evaluate(body, res, read_truth(run_dir, name), span_frames=0)
                noisy.append({"name": name, **{k: v for k, v in acc.items() if k != "regions"}})
    regions = {}
    for r in rows:
        for reg, v in (r.get("regions") or {}).items():
            acc = regions.setdefault(reg, {"offset_true_mm": [], "offset_error_mm": []})
            acc["offset_true_mm"].append(v["offset_true_mm"])
            acc["offset_error_mm"].append(v["offset_error_mm"])
    regions = {k: {kk: float(np.mean(vv)) for kk, vv in v.items()} for k, v in regions.items()}
    summary = {
        "sequences": len(rows), "frames": int(sum(r["frames"] for r in rows)),
        "failed_frames": int(sum(r["failed_frames"] for r in rows)),
        "residual_mm_mean": _mean(rows, "residual_mm_mean"),
        "offset_error_mm_mean": _mean(rows, "offset_error_mm_mean"),
        "offset_true_mm_mean": _mean(rows, "offset_true_mm_mean"),
        "beta_error_mean": _mean(rows, "beta_error_mean"),
        "joint_angle_error_deg_mean": _mean(rows, "joint_angle_error_deg_mean"),
        "absorbed_fraction": _mean(rows, "absorbed_fraction"), "rig_span_fraction": _mean(rows, "rig_span_fraction"),
        "frames_per_s": fitted_frames / fit_s if fit_s > 0 else None, "fit_s": fit_s,
        "noise": {"noise_mm": f["noise_mm"], "residual_mm_mean": _mean(noisy, "residual_mm_mean"),
                  "offset_error_mm_mean": _mean(noisy, "offset_error_mm_mean"),
                  "beta_error_mean": _mean(noisy, "beta_error_mean"),
                  "joint_angle_error_deg_mean": _mean(noisy, "joint_angle_error_deg_mean")} if noisy else None,
        "regions": regions,
        "per_sequence": [{k: v for k, v in r.items() if k != "regions"} for r in rows],
    }
    write_text(summary_path, json.dumps(summary, indent=2))
    update_metrics(run_dir, "fit", {k: v for k, v in summary.items() if k != "per_sequence"})
    fmt = lambda v: "n/a" if v is None else f"{v:.2f}"  # noqa: E731
    print(f"fit: {summary['frames']} frames, residual {fmt(summary['residual_mm_mean'])} mm, offset error "
          f"{fmt(summary['offset_error_mm_mean'])} mm (offsets {fmt(summary['offset_true_mm_mean'])} mm), "
          f"{summary['failed_frames']} flagged, {fmt(summary['frames_per_s'])} frames/s")
    return 0
