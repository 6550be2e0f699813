"""Benchmarks run in a child process with a time limit (fit, sim): `<module>.benchmark(**kwargs)`.

The child is `python -m jsoft.bench external MODULE KWARGS_JSON TARGET` (jsoft/bench/__main__.py); it
prints `call_external`'s result as one JSON line. A slow benchmark cannot stall the suite, and its
memory does not count in the suite's peak RSS.
"""
from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from jsoft.bench.targets import target
from jsoft.files import to_jsonable


def call_external(module_name: str, kwargs: dict, goal: float, progress: Callable[[str], None]) -> dict:
    """Call `<module>.benchmark(**kwargs)`; "missing" if it does not exist, "error: ..." if it fails."""
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        return {"status": f"missing ({err})", "frames_per_s": target(None, goal, "higher", "frames/s")}
    fn = getattr(module, "benchmark", None)
    if fn is None:
        return {"status": "missing", "frames_per_s": target(None, goal, "higher", "frames/s")}
    t0 = time.perf_counter()
    try:
        r = fn(**kwargs)
    except Exception as err:  # noqa: BLE001 - a failing benchmark is reported, it does not crash the suite
        progress(f"  {module_name}.benchmark failed: {type(err).__name__}: {err}")
        return {"status": f"error: {type(err).__name__}: {str(err)[:300]}",
                "frames_per_s": target(None, goal, "higher", "frames/s")}
    return {"status": "ok", "frames_per_s": target(r.get("frames_per_s"), goal, "higher", "frames/s"),
            "compile_s": r.get("compile_s"), "wall_s": time.perf_counter() - t0, "called_with": kwargs,
            "detail": to_jsonable(r, default=repr)}


def run_external(module_name: str, kwargs: dict, goal: float, *, timeout_s: float = 240.0,
                 progress: Callable[[str], None] = print) -> dict:
    """`call_external` in a child process with a time limit; the child's progress goes to its stderr."""
    root = str(Path(__file__).resolve().parents[2])
    env = {**os.environ, "PYTHONPATH": root + os.pathsep + os.environ.get("PYTHONPATH", "")}
    cmd = [sys.executable, "-m", "jsoft.bench", "external", module_name, json.dumps(kwargs), str(goal)]
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(cmd, check=False, env=env, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return {"status": f"timeout: no result within {timeout_s:.0f} s", "called_with": kwargs,
                "frames_per_s": target(None, goal, "higher", "frames/s")}
    last = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if proc.returncode != 0 or not last:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
        return {"status": f"error: exit {proc.returncode}: {tail[0][:300]}", "called_with": kwargs,
                "frames_per_s": target(None, goal, "higher", "frames/s")}
    out = json.loads(last[-1])
    out["process_wall_s"] = time.perf_counter() - t0
    return out
