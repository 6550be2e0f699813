"""Benchmark speed and memory (inference, fitting, simulation, training, body model) against the targets.

    python -m experiments.run bench [--run RUN] --out bench.json [--quick] [--sections inference,train]

Writes bench.json and bench.md (the Markdown table, also printed) beside it. Rerun it on a quiet
machine for numbers worth quoting: the table names the load average before and after.
"""
from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--run", default=None,
                        help="run folder whose model.msgpack to time (default: an untrained model at the default sizes)")
    parser.add_argument("--out", default="bench.json", help="results file (default: %(default)s); the table goes beside it")
    parser.add_argument("--quick", action="store_true",
                        help="about a minute on a quiet machine: fewer rounds, no variants or XLA option sets,"
                             " no fit or sim sections")
    parser.add_argument("--sections", default=None,
                        help="comma-separated subset of inference,fit,sim,train,body (default: all; --quick: "
                             "inference,train,body)")
    parser.add_argument("--no-flags", action="store_true", help="skip the comparison of XLA CPU option sets")


def run(args: argparse.Namespace) -> int:
    from jsoft import bench
    from jsoft.errors import InputError

    config = bench.SuiteConfig.quick() if args.quick else bench.SuiteConfig()
    if args.sections:
        sections = tuple(s.strip() for s in args.sections.split(",") if s.strip())
        unknown = sorted(set(sections) - set(bench.SECTIONS))
        if unknown:
            raise InputError(None, f"--sections has unknown name(s) {', '.join(unknown)}",
                             "some of " + ",".join(bench.SECTIONS))
        config = config._replace(sections=sections)
    if args.no_flags:
        config = config._replace(flags=False)
    results = bench.run_suite(args.run, config, progress=lambda msg: print(msg, flush=True))  # also in a log
    json_path, md_path = bench.write_results(results, args.out)
    print()
    print(bench.markdown_table(results))
    print(f"\nwrote {json_path} and {md_path}")
    return 0
