"""What every stage shares: standard arguments, config + run folder setup, metrics.json, input checks, and the
training of one regressor variant (the regress stage's model and the eval stage's ablations)."""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

from experiments.config import dump, load_config
from jsoft.errors import InputError, StageOrderError
from jsoft.files import write_json, write_text

DEFAULT_CONFIG = "experiments/configs/default.yaml"


def add_stage_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default=DEFAULT_CONFIG, help="run config (YAML); default: %(default)s")
    parser.add_argument("--out", default=None, help="run folder (default: runs/<config name>)")
    parser.add_argument("--force", action="store_true", help="redo the stage even if its outputs exist")


def resolve_config_path(path: str | None) -> str | None:
    """Configs named like the packaged ones also resolve from any working folder."""
    if path is None or os.path.exists(path):
        return path
    packaged = Path(__file__).parent / "configs" / Path(path).name
    return str(packaged) if packaged.exists() else path


def setup(args: argparse.Namespace, stage: str) -> tuple[dict, Path]:
    """Validated config and the run folder (created; the resolved config written to config.yaml).

    Joins the other processes of a multi-host run first (`jsoft.distributed.initialize`: JAX requires it
    before any computation); one process, the default, is left as it is.
    """
    from jsoft import distributed
    from jsoft.errors import ConfigError

    path = resolve_config_path(getattr(args, "config", None))
    cfg = load_config(path)
    try:
        distributed.initialize(cfg["distributed"])
    except ConfigError as err:
        raise ConfigError(path, err.problem, err.expected) from None
    run = Path(args.out) if getattr(args, "out", None) else Path("runs") / cfg["name"]
    run.mkdir(parents=True, exist_ok=True)
    (run / "logs").mkdir(exist_ok=True)
    write_text(run / "config.yaml", dump(cfg))
    return cfg, run


def read_metrics(run: Path) -> dict:
    path = Path(run) / "metrics.json"
    if not path.exists():
        return {}
    try:
        metrics = json.loads(path.read_bytes().decode("utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as err:
        raise InputError(path, f"not valid JSON ({err})", "the metrics.json the stages write; delete it to start over") from None
    if not isinstance(metrics, dict):
        raise InputError(path, f"holds a {type(metrics).__name__}", "a JSON object with one key per stage")
    return metrics


def update_metrics(run: Path, stage: str, values: dict) -> dict:
    """Replace this stage's part of metrics.json, leaving the other stages' parts alone."""
    metrics = read_metrics(run)
    metrics[stage] = values
    write_json(Path(run) / "metrics.json", metrics)
    return metrics


def require(run: Path, paths, stage: str) -> None:
    """Raise StageOrderError when an input of this stage is missing, naming the stage that makes it."""
    missing = [str(p) for p in ([paths] if isinstance(paths, (str, Path)) else paths) if not (Path(run) / p).exists()]
    if missing:
        raise StageOrderError(f"{run}: missing {', '.join(missing)}; run `python -m experiments.run {stage}` first")


def load_body(cfg: dict):
    """The run's body model: the embedded default or a user's model file."""
    import jsoft.body as jb

    return jb.default() if cfg["body"] == "default" else jb.load(cfg["body"])


class Timer:
    """`with Timer() as t: ...; t.s` — wall time in seconds."""

    def __enter__(self):
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.s = time.perf_counter() - self.t0
        return False


def load_run(run: Path | None):
    """(params, meta, body) of a run folder: model.msgpack and the body named in its config.yaml; with no
    run, the model shipped in the package (`jsoft.pretrained`) on the embedded default body."""
    import yaml

    import jsoft

    if run is None:
        import jsoft.body
        from jsoft.shipped import pretrained

        params, meta = pretrained()
        return params, meta, jsoft.body.default()
    run = Path(run)
    model = run / "model.msgpack"
    if not model.is_file():
        raise StageOrderError(f"{model}: no trained model; run `python -m experiments.run regress` first")
    params, meta = jsoft.load(model)
    cfg = {"body": "default"}
    if (run / "config.yaml").is_file():
        try:
            loaded = yaml.safe_load((run / "config.yaml").read_text()) or {}
        except yaml.YAMLError as err:
            raise InputError(run / "config.yaml", f"not valid YAML ({err})") from None
        cfg["body"] = loaded.get("body", "default") if isinstance(loaded, dict) else "default"
    body = load_body(cfg)
    from jsoft.viz.viewer import check_model

    check_model(params, body, model)
    return params, meta, body


def seed_dir(run: Path, k: int) -> Path:
    """Folder of seed k's autoencoder and regressors: the run folder for seed 0, seeds/<k>/ for the others."""
    return Path(run) if k == 0 else Path(run) / "seeds" / str(k)


def seed_of(cfg: dict, k: int) -> int:
    """The random seed of a run's k-th seed (seed 0 is the config's own, so one-seed runs keep their numbers)."""
    return cfg["seed"] + k


def training_records(run: Path, cfg: dict, body, k: int = 0) -> list[dict]:
    """The regressor's training records (`jsoft.data.sequences.sequence_records`) under seed k's autoencoder,
    cached in seed k's logs/ (every row of a seed reads them; valid while the training names, the mirror
    setting and the autoencoder and pose encoder files are the same)."""
    from jsoft import api
    from jsoft.data.sequences import load_records, save_records, sequence_records
    from jsoft.data.store import read_splits

    run, mirror = Path(run), cfg["regress"]["mirror"]
    names = read_splits(run)["sequences"]["train"]
    files = [seed_dir(run, k) / "soft_ae.msgpack", run / "pose_ae.msgpack"]
    key = {"names": names, "mirror": mirror, "files": [[f.name, f.stat().st_size, f.stat().st_mtime_ns] for f in files]}
    path = seed_dir(run, k) / "logs" / f"records{'' if mirror else '_nomirror'}.npz"
    out = load_records(path, key)
    if out is None:
        out = sequence_records(run, names, body, api.load(files[0])[0], api.load(files[1])[0], mirror)
        save_records(path, out, key)
    return out


def records_job(job: dict) -> float:
    """Seed k's training records written to their cache (job: run, cfg, k)."""
    with Timer() as t:
        training_records(Path(job["run"]), job["cfg"], load_body(job["cfg"]), job["k"])
    return t.s


def train_regressor_variant(run: Path, cfg: dict, body, overrides: dict | None = None, out_dir: Path | None = None,
                            force: bool = False, records=None, redo_transfer: bool | None = None, k: int = 0,
                            curves: bool = False, desc: str = "regress") -> dict:
    """Train one regressor variant (the full model, or an ablation via overrides of the regress settings) of
    seed k (its autoencoder, `seed_dir`, and its random seed, `seed_of`) on the run's training fits and write
    its regressor.msgpack and model.msgpack; returns the stage report ({} on every process but the main one).

    force retrains from scratch; seed 0's transferred sequences are redone too unless redo_transfer is False
    (variants of one eval run share them, every seed reads them: `shared_transfer`; the variants of a seed
    share its records: `training_records`). curves: record
    train and validation vertex error vs step (`jsoft.transfer.curve_validation`) in the report's "curves"."""
    from jsoft import api, distributed
    from jsoft.data.sequences import with_gamma
    from jsoft.transfer import assemble, curve_validation, train_regressor

    rcfg = dict(cfg["regress"], **(overrides or {}))
    out_dir = Path(out_dir or run)
    out_dir.mkdir(parents=True, exist_ok=True)
    soft_params, soft_meta = api.load(seed_dir(run, k) / "soft_ae.msgpack")
    pose_params, _ = api.load(run / "pose_ae.msgpack")
    with Timer() as t_prep:
        if records is None:
            records = training_records(run, dict(cfg, regress=rcfg), body, k)
        if not rcfg["mirror"]:
            records = [r for r in records if not r["mirror"]]
    with Timer() as t_transfer:
        extra = shared_transfer(run, cfg, body, rcfg, k, soft_params,
                                redo=force if redo_transfer is None else redo_transfer) if rcfg["transfer"] else []
    validate, zero = None, None
    if curves:
        from jsoft.data.sequences import sequence_records
        from jsoft.data.store import read_splits

        val = sequence_records(run, read_splits(run)["sequences"]["validation"], body, soft_params, pose_params, False)
        parts = {"train": with_gamma([r for r in records if not r["mirror"]], rcfg["raw_theta"]),
                 "validation": with_gamma(val, rcfg["raw_theta"])}
        validate, zero = curve_validation(soft_params, parts, rcfg)
    with Timer() as t_train:
        params, history = train_regressor(with_gamma(records + extra, rcfg["raw_theta"]), rcfg, seed_of(cfg, k),
                                          out_dir / "logs" / "regress_ckpt", resume=not force, desc=desc,
                                          mesh=distributed.mesh_from_config(cfg), validate=validate)
    if not distributed.is_main():  # every process trained the same replicated params; one writes them
        return {}
    api.save(out_dir / "regressor.msgpack", params, {"format": "jsoft-regressor-1", "config": rcfg})
    model = assemble(soft_params, pose_params, params, rcfg["raw_theta"])
    meta = {"fps": api.MODEL_FPS, "raw_theta": rcfg["raw_theta"], "transfer": rcfg["transfer"], "mirror": rcfg["mirror"],
            "soft_ae": soft_meta.get("config"), "regress": rcfg, "body": body.info.get("name"),
            "num_betas": body.num_betas, "num_vertices": body.num_vertices, "seed": seed_of(cfg, k)}
    api.save(out_dir / "model.msgpack", model, meta)
    report = {"train_s": t_train.s, "transfer_s": t_transfer.s, "prepare_s": t_prep.s,
              "sequences": len(records), "transferred_sequences": len(extra),
              "steps_per_s": history.get("steps_per_s"),
              "final_loss": float(history["loss"][-1]) if history["loss"] else None}
    if curves and "validation" in (zero or {}):
        report["curves"] = {"regressor": curve_of(history, zero["validation"])}
    return report


def transfer_folder(run: Path, rcfg: dict) -> Path:
    """Where seed 0's transferred sequences of regress settings rcfg are cached (`jsoft.transfer.transfer_cache`)."""
    return seed_dir(run, 0) / "logs" / f"transfer{'' if rcfg['mirror'] else '_nomirror'}"


def shared_transfer(run: Path, cfg: dict, body, rcfg: dict, k: int, soft_params=None, redo: bool = False) -> list[dict]:
    """The transferred sequences of regress settings rcfg, in seed k's codes (soft_params: seed k's
    autoencoder; unused for seed 0). Motion transfer is data augmentation: its subject regressors are
    trained once per run and settings, with seed 0's records and random seed, and every other seed reads
    the same transferred offsets through its own encoder (`jsoft.transfer.recode`), as it shares the
    simulated data and the fit. redo retrains seed 0's."""
    from jsoft import api
    from jsoft.transfer import cached_transfer, recode, transfer_cache

    folder, seed = transfer_folder(run, rcfg), seed_of(cfg, 0)
    # Records (rcfg's mirror setting) only when the subject regressors have to be trained.
    todo = redo or not transfer_cache(rcfg, seed, folder).exists()
    new = cached_transfer(training_records(run, dict(cfg, regress=rcfg), body, 0) if todo else None, rcfg, seed,
                          folder, resume=not redo)
    return new if k == 0 else recode(new, api.load(seed_dir(run, 0) / "soft_ae.msgpack")[0], soft_params)


def variant_job(job: dict) -> tuple[float, str | None]:
    """One regressor variant, trained from a plain job dict (run, cfg, overrides, out_dir, force, k, desc) with
    seed 0's transferred sequences already on disk: what `run_jobs` sends to a worker. Returns (seconds, None),
    or (seconds, the error's line) when its training diverged (no model is written for it)."""
    from jsoft.errors import NumericalError

    cfg, run = job["cfg"], Path(job["run"])
    error = None
    with Timer() as t:
        try:
            train_regressor_variant(run, cfg, load_body(cfg), job["overrides"], Path(job["out_dir"]),
                                    force=job["force"], redo_transfer=False, k=job["k"], desc=job["desc"])
        except NumericalError as err:
            error = str(err)
    return t.s, error


def transfer_job(job: dict) -> float:
    """Seed 0's transferred sequences of one set of regress settings (job: run, cfg, overrides, force)."""
    cfg = job["cfg"]
    with Timer() as t:
        shared_transfer(Path(job["run"]), cfg, load_body(cfg), dict(cfg["regress"], **job["overrides"]), 0, redo=job["force"])
    return t.s


def train_rows(run: Path, cfg: dict, rows: list[dict], force: bool, workers: int) -> dict:
    """Train regressor rows (dicts: name, overrides, out_dir, k) of a run, `workers` at a time: first seed 0's
    transferred sequences of every transfer setting the rows need (once each: every seed reads them,
    `shared_transfer`), then the rows. Returns {"<name>_train_s": s, "transfer_s": s, "rows_s": s, "failed":
    {name: error}} (a row whose training diverged is named there and has no model; the others go on)."""
    import jax
    from jsoft.transfer import transfer_cache

    transfers = {}
    for row in rows:
        rcfg = dict(cfg["regress"], **row["overrides"])
        cache = transfer_cache(rcfg, seed_of(cfg, 0), transfer_folder(run, rcfg))
        if rcfg["transfer"] and (force or not cache.exists()):
            transfers[cache] = {"run": str(run), "cfg": cfg, "overrides": row["overrides"], "force": force}
    jobs = [{"run": str(run), "cfg": cfg, "force": force, "desc": row["name"], **row, "out_dir": str(row["out_dir"])}
            for row in rows]
    workers = workers if jax.process_count() == 1 else 1  # several hosts: each process trains every row itself
    print(f"{len(transfers)} motion transfer(s), then {len(jobs)} regressor row(s), {max(min(workers, len(jobs)), 1)} at a time",
          flush=True)
    out = {}
    with Timer() as t:  # each seed's records once (the rows of a seed read them from the cache)
        run_jobs(records_job, [{"run": str(run), "cfg": cfg, "k": k} for k in sorted({row["k"] for row in rows})], workers)
    out["records_s"] = t.s
    with Timer() as t:
        run_jobs(transfer_job, list(transfers.values()), workers)
    out["transfer_s"] = t.s
    with Timer() as t:
        out["failed"] = {}
        for job, (seconds, error) in zip(jobs, run_jobs(variant_job, jobs, workers)):
            out[f"{job['name']}_train_s"] = seconds
            if error:
                out["failed"][job["name"]] = error
                print(f"{job['name']}: {error}; the row is left out", flush=True)
    out["rows_s"] = t.s
    return out


def run_jobs(fn, jobs: list, workers: int) -> list:
    """[fn(job) for job in jobs], in `workers` processes at once when workers > 1. A small GRU's training
    step is a chain of small ops that keeps about one core busy, so independent trainings side by side use
    the other cores (docs/measurements/eval.md). Workers are spawned: JAX's threads do not survive fork."""
    if workers <= 1 or len(jobs) <= 1:
        return [fn(j) for j in jobs]
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(min(workers, len(jobs)), mp_context=multiprocessing.get_context("spawn")) as pool:
        return list(pool.map(fn, jobs))


def curve_of(history: dict, floor: float | None) -> dict:
    """A convergence curve from a training history's validation records ("train_mm", "validation_mm")."""
    val = history.get("val", [])
    return {"step": [v["step"] for v in val], "train_mm": [v["train_mm"] for v in val],
            "validation_mm": [v["validation_mm"] for v in val], "floor_mm": floor}


# ---------------------------------------------------------------------------------------------------
# The soft-tissue engine of a run (the data stage's, and the eval stage's truth for new shapes)

SIM_FPS = 60.0  # the simulated data's frame rate


def volume_config(cfg: dict):
    """The VolumeConfig of a run: its defaults, the data section's fps and burn-in, then `sim.volume`."""
    from jsoft.sim.volume import VolumeConfig

    vol = {k: (float(v) if isinstance(getattr(VolumeConfig, k), float) else v) for k, v in cfg["sim"]["volume"].items()}
    return VolumeConfig(fps=SIM_FPS, burn_in=cfg["data"]["burn_in"]).replace(**vol)


def engine_config(cfg: dict):
    """The run's engine settings: the VolumeConfig (`volume_config`) or the membrane's SimConfig."""
    from jsoft.sim import SimConfig

    if cfg["sim"]["model"] == "volume":
        return volume_config(cfg)
    return SimConfig(substeps=cfg["data"]["substeps"], burn_in=cfg["data"]["burn_in"], fps=SIM_FPS)


def simulator(cfg: dict, body, betas, regions=None, devices=None):
    """The run's soft-tissue engine (`sim.model`) with the data stage's settings, for sequences of the
    shapes `betas` (the volume engine makes its tet layout valid for all of them)."""
    from jsoft.sim import Simulator

    batch = cfg["data"]["batch"]
    if cfg["sim"]["model"] == "volume":
        from jsoft.sim.volume import VolumeSimulator

        return VolumeSimulator(body, engine_config(cfg), batch=batch, regions=regions, betas=betas)
    return Simulator(body, engine_config(cfg), batch=batch, regions=regions, devices=devices)
