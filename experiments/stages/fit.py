"""fit: Levenberg-Marquardt fit of shape and pose to every 4D sequence, and extraction of the offsets.

Reads the run's `data/dyna.h5` (or `fit.data`: any Dyna-layout file or folder, e.g. a user's
dyna_female.h5 with `body:` set to their SMPL file) and writes `fit/<sequence>.npz` (beta, theta, trans,
offsets, per-frame residual, status, flags), one atomic file per sequence, so an interrupted run redoes
only the sequences it had not finished. A stored fit made with other fit options is redone. With the
simulator's truth (`data/truth/`), each sequence is scored (residual, beta and joint-angle error,
offset error, per region, absorbed fraction) and a few noisy copies are fitted too. Results go to
`fit/summary.json` and the `fit` part of metrics.json.

Several devices (`devices:` > 1) or processes (`distributed:`): each process fits its round-robin share of
the sequences, one host thread per local device (`jsoft.fit.fit_sequences`: the same numbers as on one
device), writing its own per-sequence files; after a barrier process 0 scores them all and writes the
summary. frames_per_s is then the sum of the devices' throughputs.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from jsoft.fit import FitOptions
from jsoft.progress import progress_bar

# The library's defaults (jsoft.fit.FitOptions) except shape_frames; why shape_frames and soft_weight have
# these values: docs/measurements/fit.md.
DEFAULTS = {"fit": {**{f.name: f.default for f in dataclasses.fields(FitOptions)},
                    "shape_frames": 8,  # frames (first, then evenly spread) that fix beta
                    "soft_weight": 0.1,  # solve weight of soft-tissue vertices (1 = plain Eq. 4)
                    "data": None,  # a Dyna-layout .h5 (or folder) to fit instead of the run's data/dyna.h5
                    "noise_mm": 1.0,  # also fit noisy copies of a few sequences (accuracy under noise)
                    "noise_sequences": 2}}


def _options(f: dict) -> FitOptions:
    return FitOptions(**{fl.name: f[fl.name] for fl in dataclasses.fields(FitOptions)})


def check_config(cfg: dict) -> str | None:
    f = cfg["fit"]
    try:
        _options(f)
    except ValueError as err:
        return f"'fit': {err}"
    if not 0.0 < f["soft_weight"] <= 1.0:
        return f"'fit.soft_weight' = {f['soft_weight']} (expected 0 < soft_weight <= 1)"
    if f["noise_mm"] < 0 or f["noise_sequences"] < 0:
        return "'fit.noise_mm' and 'fit.noise_sequences' must be >= 0"
    return None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from experiments.common import add_stage_arguments

    add_stage_arguments(parser)


def _mean(rows, key):
    vals = [r[key] for r in rows if r.get(key) is not None and np.isfinite(r[key])]
    return float(np.mean(vals)) if vals else None


def _throughput(times):
    after = times[1:] if len(times) > 1 else times
    frames, seconds = sum(n for n, _ in after), sum(t for _, t in after)
    return frames / seconds if seconds > 0 else None


def _fingerprint(f: dict, body) -> str:
    """What a stored fit depends on besides its meshes: the options, the soft weighting, the body."""
    keys = [fl.name for fl in dataclasses.fields(FitOptions)] + ["soft_weight"]
    return json.dumps({"options": {k: f[k] for k in keys}, "body": body.info.get("name"),
                       "vertices": body.num_vertices}, sort_keys=True)


def _write(run_dir, name: str, res, seconds: float, fingerprint: str) -> None:
    """Store one sequence's fit with what a resume and the summary need."""
    from jsoft.data.store import write_fit

    write_fit(run_dir, name, {**res.arrays(), "shape_steps": np.asarray(res.shape_steps),
                              "shape_status": np.asarray(res.shape_status), "timing_s": np.asarray(seconds),
                              "fingerprint": np.asarray(fingerprint)})


def run(args: argparse.Namespace) -> int:
    import jax

    from experiments.common import Timer, load_body, require, setup, update_metrics
    from jsoft import distributed
    from jsoft import fit as fitlib
    from jsoft.data.dyna import DynaFile
    from jsoft.data.store import fit_path, read_fit, read_truth
    from jsoft.errors import InputError
    from jsoft.files import write_json

    cfg, run_dir = setup(args, "fit")
    f = cfg["fit"]
    mesh = distributed.mesh_from_config(cfg)
    parallel = mesh is not None or jax.process_count() > 1
    h5 = Path(f["data"]) if f["data"] else run_dir / "data" / "dyna.h5"
    if not f["data"]:
        require(run_dir, ["data/dyna.h5"], "data")
    body = load_body(cfg)
    options = _options(f)
    weights = fitlib.soft_weights(body, f["soft_weight"]) if f["soft_weight"] < 1.0 else None
    vertices = fitlib.select_vertices(body, options.pose_vertices)
    rig = fitlib.make_rig(body, vertices, options.weight_tol, weights)  # one rig (and one compile) for all
    fingerprint = _fingerprint(f, body)
    has_truth = (run_dir / "data" / "truth").exists() and not f["data"]
    rows, times = [], []  # times: (frames, seconds) of each sequence fitted now
    with DynaFile(h5) as dyna:
        names = dyna.names
        if dyna.num_vertices and dyna.num_vertices != body.num_vertices:  # else fit_sequence checks each one
            raise InputError(h5, f"its meshes have {dyna.num_vertices} vertices but the body has {body.num_vertices}",
                             "meshes registered to the run's body (set `body:` to the model they were made with)")

        def done(name):
            path = fit_path(run_dir, name)
            if args.force or not path.exists():
                return False
            stored = read_fit(run_dir, name)
            return str(stored.get("fingerprint", "")) == fingerprint

        shared = None
        if parallel:
            mine = [n for n in distributed.process_shard(names) if not done(n)]
            shared = _fit_shard(run_dir, dyna, h5, body, mine, options, rig, vertices, fingerprint, mesh)
            if shared is None:
                return 0  # not process 0: its sequences are on disk, process 0 scores and summarises
        todo = [] if parallel else [n for n in names if not done(n)]
        if len(todo) < len(names) and not parallel:
            print(f"fit: {len(names) - len(todo)} of {len(names)} sequences already fitted with these options")
        # Progress over every sequence's frames: a fitted one advances as it is fitted, a stored one
        # when it has been scored (scoring a whole stored run takes a while too).
        bar = progress_bar(sum(dyna.num_frames(n) for n in names), "fit", unit="frame")
        try:
            for name in names:
                if name in todo:
                    meshes = dyna.read(name)
                    with Timer() as t:
                        res = fitlib.fit_sequence(body, meshes, options=options, rig=rig, vertices=vertices,
                                                  name=f"{h5}:{name}", progress=bar.update)
                    times.append((len(meshes), t.s))
                    _write(run_dir, name, res, t.s, fingerprint)
                res = fitlib.FitResult.from_arrays(read_fit(run_dir, name), options)
                ok = ~res.flagged
                row = {"name": name, "frames": len(res.theta), "failed_frames": res.failed_frames,
                       "max_steps_frames": int((res.status == fitlib.MAX_STEPS).sum()),
                       "steps_mean": float(res.steps.mean()),
                       "residual_mm_mean": float(np.nanmean(res.residual_mm[ok])) if ok.any() else None}
                if has_truth:
                    acc = fitlib.evaluate(body, res, read_truth(run_dir, name), span_frames=4)
                    row.update({k: v for k, v in acc.items() if k != "regions"})
                    row["regions"] = acc.get("regions")
                rows.append(row)
                if name not in todo:
                    bar.update(len(res.theta))
        finally:
            bar.close()
        noisy = []
        if has_truth and f["noise_mm"] > 0:
            rng = np.random.default_rng(cfg["seed"])
            for name in names[: f["noise_sequences"]]:
                meshes = dyna.read(name)
                meshes = meshes + rng.normal(size=meshes.shape).astype(np.float32) * f["noise_mm"] / 1000.0
                res = fitlib.fit_sequence(body, meshes, options=options, rig=rig, vertices=vertices, name=name)
                acc = fitlib.evaluate(body, res, read_truth(run_dir, name), span_frames=0)
                noisy.append({"name": name, **{k: v for k, v in acc.items() if k != "regions"}})
    summary = _summary(rows, noisy, times, shared, f)
    (run_dir / "fit").mkdir(exist_ok=True)
    write_json(run_dir / "fit" / "summary.json", summary)
    update_metrics(run_dir, "fit", {k: v for k, v in summary.items() if k not in ("per_sequence", "regions")})
    fmt = lambda v: "n/a" if v is None else f"{v:.2f}"
    print(f"fit: {summary['frames']} frames, residual {fmt(summary['residual_mm_mean'])} mm, offset error "
          f"{fmt(summary['offset_error_mm_mean'])} mm (offsets {fmt(summary['offset_true_mm_mean'])} mm), "
          f"{summary['failed_frames']} flagged, {fmt(summary['frames_per_s'])} frames/s")
    return 0


def _summary(rows: list[dict], noisy: list[dict], times: list, shared: dict | None, f: dict) -> dict:
    """fit/summary.json: totals and means over the sequences' rows, per-region means, the noisy fits."""
    regions = {}
    for r in rows:
        for reg, v in (r.get("regions") or {}).items():
            acc = regions.setdefault(reg, {"offset_true_mm": [], "offset_error_mm": []})
            acc["offset_true_mm"].append(v["offset_true_mm"])
            acc["offset_error_mm"].append(v["offset_error_mm"])
    regions = {k: {kk: float(np.mean(vv)) for kk, vv in v.items()} for k, v in regions.items()}
    return {
        "sequences": len(rows), "frames": int(sum(r["frames"] for r in rows)),
        "failed_frames": int(sum(r["failed_frames"] for r in rows)),
        "max_steps_frames": int(sum(r["max_steps_frames"] for r in rows)),
        "residual_mm_mean": _mean(rows, "residual_mm_mean"),
        "offset_error_mm_mean": _mean(rows, "offset_error_mm_mean"),
        "offset_true_mm_mean": _mean(rows, "offset_true_mm_mean"),
        "beta_error_mean": _mean(rows, "beta_error_mean"),
        "joint_angle_error_deg_mean": _mean(rows, "joint_angle_error_deg_mean"),
        "root_angle_error_deg_mean": _mean(rows, "root_angle_error_deg_mean"),
        "trans_error_mm_mean": _mean(rows, "trans_error_mm_mean"),
        "absorbed_fraction": _mean(rows, "absorbed_fraction"), "rig_span_fraction": _mean(rows, "rig_span_fraction"),
        "steps_mean": _mean(rows, "steps_mean"),
        # Throughput of the sequences fitted by this invocation after the first (whose time includes the
        # compilation; it is counted when it is the only one); None when every fit was reused.
        "frames_per_s": _throughput(times), "fit_s": float(sum(t for _, t in times)),
        "first_sequence_s": times[0][1] if times else None,
        **(shared or {}),
        "soft_weight": f["soft_weight"],
        "noise": {"noise_mm": f["noise_mm"], "sequences": [r["name"] for r in noisy],
                  "residual_mm_mean": _mean(noisy, "residual_mm_mean"),
                  "offset_error_mm_mean": _mean(noisy, "offset_error_mm_mean"),
                  "beta_error_mean": _mean(noisy, "beta_error_mean"),
                  "joint_angle_error_deg_mean": _mean(noisy, "joint_angle_error_deg_mean")} if noisy else None,
        "regions": regions,
        "per_sequence": [{k: v for k, v in r.items() if k != "regions"} for r in rows],
    }


def _fit_shard(run_dir, dyna, h5, body, names, options, rig, vertices, fingerprint, mesh) -> dict | None:
    """Fit and write `names` (this process's share) over this process's devices of `mesh`; then wait for
    the other processes. On process 0 returns the merged timing keys of the summary, elsewhere None.

    frames_per_s is the sum over devices of each device's throughput after its first sequence (the one
    that compiles), the one-device definition applied per device; fit_s is the slowest process's wall time.
    """
    import threading
    import time

    import jax

    from jsoft import distributed
    from jsoft import fit as fitlib
    from jsoft.files import write_json

    devices = distributed.local_devices(mesh)
    lock = threading.Lock()  # h5py reads and the progress bar, from the device threads
    per_device: list[list] = [[] for _ in devices]

    def load(name):
        with lock:
            return dyna.read(name)

    def written(i, res, seconds):
        _write(run_dir, names[i], res, seconds, fingerprint)
        per_device[i % len(devices)].append((len(res.theta), seconds))

    def progress(n):
        with lock:
            bar.update(n)

    t0 = time.perf_counter()
    bar = progress_bar(sum(dyna.num_frames(n) for n in names), "fit", unit="frame")
    try:
        fitlib.fit_sequences(body, [lambda n=n: load(n) for n in names], devices=devices, rig=rig,
                             vertices=vertices, options=options, names=[f"{h5}:{n}" for n in names],
                             on_done=written, progress=progress)
    finally:
        bar.close()
    mine = {"device_times": per_device, "wall_s": time.perf_counter() - t0}
    (run_dir / "fit").mkdir(exist_ok=True)
    if jax.process_count() > 1:
        write_json(run_dir / "fit" / f"process_{jax.process_index()}.json", mine, indent=None)
    distributed.barrier("jsoft.fit:fitted")
    if not distributed.is_main():
        return None
    got = [mine]
    if jax.process_count() > 1:
        paths = [run_dir / "fit" / f"process_{p}.json" for p in range(jax.process_count())]
        got = [json.loads(p.read_text()) for p in paths]
        for p in paths:
            p.unlink()
    rates = [_throughput(t) for g in got for t in g["device_times"] if t]
    firsts = [t[0][1] for g in got for t in g["device_times"] if t]
    return {"frames_per_s": float(sum(r for r in rates if r)) if any(rates) else None,
            "fit_s": max(g["wall_s"] for g in got) if any(firsts) else 0.0,
            "first_sequence_s": max(firsts) if firsts else None,
            "devices": int(mesh.size) if mesh is not None else jax.process_count()}
