"""sweep: train regressor variants on train, score them on validation, record runs/<run>/sweeps/<name>.json.

    python -m experiments.run sweep --config C --grid regress.ar_order=0,2,4 --grid regress.transfer=true,false

Every combination of the grids' values is one variant of the run's regress settings; it reuses the run's
data, fit, autoencoder and pose encoder (their stages must have run), and is scored by
`jsoft.evaluation.selection_score` (validation sequences, fitted protocol): test sequences are never
read. A variant already trained under sweeps/<name>/ is scored again, not retrained (--force retrains); variants
train `--workers` at a time (`experiments.common.train_rows`).
"""
from __future__ import annotations

import argparse
import itertools
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from experiments.common import add_stage_arguments

    add_stage_arguments(parser)
    parser.add_argument("--grid", action="append", required=True, metavar="KEY=V1,V2,...",
                        help="a regress setting and its values (YAML scalars), e.g. regress.ar_order=0,2,4; repeatable")
    parser.add_argument("--name", default=None, help="sweep name (default: the grid keys joined by '+')")
    parser.add_argument("--workers", type=int, default=2, help="variants trained side by side (default: %(default)s)")


def parse_grid(specs: list[str]) -> dict[str, list]:
    """['regress.ar_order=0,2', 'transfer=true,false'] -> {'ar_order': [0, 2], 'transfer': [True, False]}."""
    import yaml

    from jsoft.errors import ConfigError

    grid = {}
    for spec in specs:
        key, sep, values = spec.partition("=")
        key = key.strip().removeprefix("regress.")
        if not sep or not key or "." in key or not values:
            raise ConfigError("--grid", f"{spec!r}", "KEY=V1,V2,... with KEY a regress setting, e.g. regress.ar_order=0,2,4")
        grid[key] = [yaml.safe_load(v) for v in values.split(",")]
    return grid


def variants(grid: dict[str, list]) -> list[dict]:
    """Every combination of the grid's values, in grid order."""
    keys = list(grid)
    return [dict(zip(keys, combo)) for combo in itertools.product(*(grid[k] for k in keys))]


def run(args: argparse.Namespace) -> int:
    from experiments.common import Timer, load_body, require, resolve_config_path, setup, train_rows
    from experiments.config import load_config
    from jsoft import api, distributed
    from jsoft.data.store import read_splits
    from jsoft.errors import InputError
    from jsoft.evaluation import regressor_model, selection_score
    from jsoft.files import write_json

    cfg, run_dir = setup(args, "sweep")
    for path, stage in (("data/splits.json", "data"), ("fit/summary.json", "fit"), ("soft_ae.msgpack", "ae"),
                        ("pose_ae.msgpack", "pose")):
        require(run_dir, [path], stage)
    grid = parse_grid(args.grid)
    name = args.name or "+".join(grid)
    val = read_splits(run_dir)["sequences"]["validation"]
    if not val:
        raise InputError(run_dir / "data" / "splits.json", "no validation sequences",
                         "a data split with validation subjects and motions (data.validation_subjects / validation_motions)")
    body = load_body(cfg)
    todo, settings = [], []
    for i, overrides in enumerate(variants(grid)):
        # Each variant's settings are checked like a config file's (types, ranges) before anything trains.
        settings.append(load_config(resolve_config_path(args.config), {"regress": overrides})["regress"])
        out = run_dir / "sweeps" / name / str(i)
        if args.force or not (out / "model.msgpack").exists():
            todo.append({"name": f"variant{i}", "overrides": overrides, "out_dir": out, "k": 0})
    print(f"sweep {name}: ", end="")
    timings = train_rows(run_dir, cfg, todo, args.force, args.workers)
    if not distributed.is_main():
        return 0
    rows = []
    for i, overrides in enumerate(variants(grid)):
        with Timer() as t:
            params, _ = api.load(run_dir / "sweeps" / name / str(i) / "model.msgpack")
            score = selection_score(run_dir, body, regressor_model(params), val)
        rows.append({"variant": i, "overrides": overrides, "config": settings[i], "validation_mm": score,
                     "train_s": timings.get(f"variant{i}_train_s"), "score_s": t.s,
                     "wall_s": (timings.get(f"variant{i}_train_s") or 0.0) + t.s})
        print(f"sweep {name}: {overrides} -> validation {score:.3f} mm", flush=True)
    best = min(rows, key=lambda r: r["validation_mm"])
    record = {"name": name, "grid": grid, "score": "validation mean vertex error (mm), fitted protocol",
              "validation_sequences": val, "variants": rows, "best": best}
    write_json(Path(run_dir) / "sweeps" / f"{name}.json", record)
    print(f"sweep {name}: best {best['overrides']} at {best['validation_mm']:.3f} mm on {len(val)} validation "
          f"sequences -> {run_dir / 'sweeps' / f'{name}.json'}")
    return 0
