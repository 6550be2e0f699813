"""Run every pipeline stage that exists, in order, on one config."""
from __future__ import annotations

import argparse
import importlib
import importlib.util

# Pipeline order; `all` runs the stages of PIPELINE that exist, in this order.
PIPELINE = ["data", "fit", "ae", "pose", "regress", "eval"]


def available(name: str) -> bool:
    """Whether experiments/stages/<name>.py exists."""
    return importlib.util.find_spec(f"experiments.stages.{name}") is not None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default="experiments/configs/default.yaml", help="run config (YAML)")
    parser.add_argument("--out", default=None, help="run folder (default runs/<config name>)")
    parser.add_argument("--force", action="store_true", help="redo finished stages")
    parser.add_argument("--seeds", type=int, default=1,
                        help="seeds of the autoencoder at the pipeline's size and of every regressor row (data, fit "
                             "and pose shared); passed to the stages that take --seeds")


def run(args: argparse.Namespace) -> int:
    missing = [s for s in PIPELINE if not available(s)]
    present = [s for s in PIPELINE if available(s)]
    if not present:
        print("no pipeline stage is implemented yet; missing: " + ", ".join(missing))
        return 0
    for stage in present:
        module = importlib.import_module(f"experiments.stages.{stage}")
        parser = argparse.ArgumentParser(prog=f"python -m experiments.run {stage}")
        module.add_arguments(parser)  # the stage's own defaults for every option `all` does not pass
        argv = ["--config", args.config] + (["--out", args.out] if args.out else [])
        argv += ["--force"] if args.force else []
        if "seeds" in vars(parser.parse_args(argv)):  # the stages whose models have seeds
            argv += ["--seeds", str(args.seeds)]
        stage_args = parser.parse_args(argv)
        stage_args.stage = stage
        print(f"== {stage} ==", flush=True)
        rc = int(module.run(stage_args) or 0)
        if rc:
            return rc
    if missing:
        print("not implemented yet: " + ", ".join(missing))
    return 0
