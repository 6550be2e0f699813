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


def load_run(run: Path):
    """(params, meta, body) of a run folder: model.msgpack and the body named in its config.yaml."""
    import yaml

    import jsoft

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
    """The regressor's training records (`jsoft.data.sequences.sequence_records`) under seed k's autoencoder."""
    from jsoft import api
    from jsoft.data.sequences import sequence_records
    from jsoft.data.store import read_splits

    soft_params, _ = api.load(seed_dir(run, k) / "soft_ae.msgpack")
    pose_params, _ = api.load(Path(run) / "pose_ae.msgpack")
    return sequence_records(run, read_splits(run)["sequences"]["train"], body, soft_params, pose_params,
                            cfg["regress"]["mirror"])


def train_regressor_variant(run: Path, cfg: dict, body, overrides: dict | None = None, out_dir: Path | None = None,
                            force: bool = False, records=None, redo_transfer: bool | None = None, k: int = 0,
                            curves: bool = False) -> dict:
    """Train one regressor variant (the full model, or an ablation via overrides of the regress settings) of
    seed k (its autoencoder, `seed_dir`, and its random seed, `seed_of`) on the run's training fits and write
    its regressor.msgpack and model.msgpack; returns the stage report ({} on every process but the main one).

    force retrains from scratch; the transferred sequences are redone too unless redo_transfer is False
    (variants of one eval run share them, and the records of their seed: `training_records`). curves: record
    train and validation vertex error vs step (`jsoft.transfer.curve_validation`) in the report's "curves"."""
    from jsoft import api, distributed
    from jsoft.data.sequences import with_gamma
    from jsoft.transfer import assemble, cached_transfer, curve_validation, train_regressor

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
        folder = seed_dir(run, k) / "logs" / f"transfer{'' if rcfg['mirror'] else '_nomirror'}"
        extra = cached_transfer(records, rcfg, seed_of(cfg, k), folder,
                                resume=not (force if redo_transfer is None else redo_transfer)) if rcfg["transfer"] else []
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
                                          out_dir / "logs" / "regress_ckpt", resume=not force,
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


def curve_of(history: dict, floor: float | None) -> dict:
    """A convergence curve from a training history's validation records ("train_mm", "validation_mm")."""
    val = history.get("val", [])
    return {"step": [v["step"] for v in val], "train_mm": [v["train_mm"] for v in val],
            "validation_mm": [v["validation_mm"] for v in val], "floor_mm": floor}
