"""The jsoft command line: `python -m experiments.run STAGE [options]`.

Each stage lives in `experiments/stages/<stage>.py` and exposes `add_arguments(parser)` and
`run(args) -> int`. Stages read the previous stage's files in the run folder and write their own.
Errors raised on purpose (`jsoft.errors.JsoftError`) are printed as one line and exit with status 2.
"""
from __future__ import annotations

import argparse
import importlib
import signal
import sys

from experiments.stages import all as all_stage  # noqa: A004  (the pipeline's order and the `all` stage)

TOOLS = ["body", "motion", "demo", "export", "bench", "sweep"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m experiments.run", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="stage", required=True)
    for name in all_stage.PIPELINE + TOOLS:
        if not all_stage.available(name):
            continue
        module = importlib.import_module(f"experiments.stages.{name}")
        p = sub.add_parser(name, help=(module.__doc__ or "").strip().splitlines()[0] if module.__doc__ else None)
        module.add_arguments(p)
    all_stage.add_arguments(sub.add_parser("all", help="run every pipeline stage in order"))
    return parser


def _interrupt(signum, frame):
    raise KeyboardInterrupt(f"signal {signum}")


def install_signal_handlers() -> None:
    """SIGTERM (what `kill`, batch schedulers and container stops send) is handled like Ctrl-C: the
    training loop writes an "interrupted" checkpoint and the stage can be resumed by rerunning it.
    SIGKILL cannot be caught; atomic writes and periodic checkpoints cover that case."""
    signal.signal(signal.SIGTERM, _interrupt)


def main(argv: list[str] | None = None) -> int:
    from jsoft.errors import JsoftError, one_line

    args = build_parser().parse_args(argv)
    module = importlib.import_module(f"experiments.stages.{args.stage}")
    try:
        return int(module.run(args) or 0)
    except JsoftError as err:
        print(f"error: {one_line(str(err), 2000)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: rerun the same command to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    install_signal_handlers()  # only as a program: a library caller keeps its own handlers
    sys.exit(main())
