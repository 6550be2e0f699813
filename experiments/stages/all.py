"""Run every pipeline stage that exists, in order, on one config."""
from __future__ import annotations

import argparse
import importlib


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default="experiments/configs/default.yaml", help="run config (YAML)")
    parser.add_argument("--out", default=None, help="run folder (default runs/<config name>)")
    parser.add_argument("--force", action="store_true", help="redo finished stages")


def run(args: argparse.Namespace) -> int:
    from experiments.run import PIPELINE, _available, build_parser

    missing = [s for s in PIPELINE if not _available(s)]
    present = [s for s in PIPELINE if _available(s)]
    if not present:
        print("no pipeline stage is implemented yet; missing: " + ", ".join(missing))
        return 0
    for stage in present:
        argv = [stage, "--config", args.config] + (["--out", args.out] if args.out else [])
        argv += ["--force"] if args.force else []
        stage_args = build_parser().parse_args(argv)
        print(f"== {stage} ==", flush=True)
        rc = int(importlib.import_module(f"experiments.stages.{stage}").run(stage_args) or 0)
        if rc:
            return rc
    if missing:
        print("not implemented yet: " + ", ".join(missing))
    return 0
