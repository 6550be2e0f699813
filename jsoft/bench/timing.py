"""Timing after compilation: interleaved rounds of alternatives, thunks, compile times, XLA's own numbers.

Alternatives that answer one question are timed by `interleaved`: rounds of `calls` calls of each in
turn, the median over rounds reported, and each one's ratio to a baseline taken round by round, so
comparisons stay fair while other processes load the machine and absolute times drift. Beside the
median: the minimum (the best a quiet machine would do) and the process CPU time per call (`cpu_ms`),
which other processes inflate far less than wall time.
"""
from __future__ import annotations

import resource
import time
from collections.abc import Callable
from typing import Any

import jax
import numpy as np


def summarize(wall_s: list[float], cpu_s: list[float] | None = None, per: int = 1) -> dict:
    """Median / min / 90th percentile (ms) of per-call times, divided by `per` items per call."""
    w = np.asarray(wall_s) * 1e3 / per
    out = {"median_ms": float(np.median(w)), "min_ms": float(np.min(w)), "p90_ms": float(np.percentile(w, 90)),
           "repeats": len(w)}
    if cpu_s is not None:
        out["cpu_ms"] = float(np.median(np.asarray(cpu_s) * 1e3 / per))
    return out


def interleaved(thunks: dict[str, Callable[[], Any]], *, rounds: int = 30, calls: int = 10, warmup: int = 2,
                baseline: str | None = None) -> dict:
    """Time several alternatives in alternating rounds so that they all see the same machine load.

    thunks: name -> a function doing one complete call (outputs made ready) and returning how many
    frames it computed (None counts as 1). Each round runs `calls` calls of every thunk, in an order
    rotated every round; the result per thunk is `summarize` of the per-round means (ms per frame),
    and with `baseline`, "ratio" = the median over rounds of (this / baseline): a paired comparison
    that stays meaningful on a loaded machine where absolute times drift.
    """
    names = list(thunks)
    for name in names:
        for _ in range(warmup):
            thunks[name]()
    wall = {k: [] for k in names}
    cpu = {k: [] for k in names}
    for r in range(rounds):
        order = names[r % len(names):] + names[:r % len(names)]
        for name in order:
            frames = 0
            c0, t0 = time.process_time(), time.perf_counter()
            for _ in range(calls):
                frames += thunks[name]() or 1
            wall[name].append((time.perf_counter() - t0) / frames)
            cpu[name].append((time.process_time() - c0) / frames)
    out = {k: summarize(wall[k], cpu[k]) for k in names}
    if baseline is not None:
        base = np.asarray(wall[baseline])
        for k in names:
            out[k]["ratio"] = float(np.median(np.asarray(wall[k]) / base))
    return out


def blocking(fn: Callable, *args, frames: int = 1) -> Callable[[], int]:
    """A thunk for `interleaved`: fn(*args) with its outputs made ready."""
    def thunk():
        jax.block_until_ready(fn(*args))
        return frames
    return thunk


def streaming(fn: Callable, carry, *args, frames: int = 1, block_every: int = 1) -> Callable[[], int]:
    """A thunk for `interleaved` threading a carry: carry, out = fn(carry, *args), `block_every` calls per
    thunk with only the last one waited for (block_every > 1 lets dispatch overlap computation)."""
    cell = [carry]

    def thunk():
        out = None
        for _ in range(block_every):
            cell[0], out = fn(cell[0], *args)
        jax.block_until_ready(out)
        return frames * block_every
    return thunk


def compile_fn(fn: Callable, *args, **jit_kwargs):
    """(compiled, seconds to compile, XLA's memory and cost analysis) of jax.jit(fn) on these arguments."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn, **jit_kwargs).lower(*args).compile()
    return compiled, time.perf_counter() - t0, xla_analysis(compiled)


def xla_analysis(compiled) -> dict:
    """XLA's own numbers for a compiled call: buffer sizes (MB) and the FLOPs / bytes it counts."""
    out: dict[str, Any] = {}
    try:
        mem = compiled.memory_analysis()
        for name in ("argument_size_in_bytes", "output_size_in_bytes", "temp_size_in_bytes",
                     "generated_code_size_in_bytes", "alias_size_in_bytes"):
            value = getattr(mem, name, None)
            if value is not None:
                out[name.replace("_size_in_bytes", "_mb")] = value / 1e6
    except Exception:  # noqa: BLE001 - not every backend or version provides it
        pass
    try:
        cost = compiled.cost_analysis()
        if isinstance(cost, (list, tuple)):
            cost = cost[0] if cost else {}
        if cost:
            out["flops"] = float(cost.get("flops", 0.0))
            out["bytes_accessed"] = float(cost.get("bytes accessed", 0.0))
    except Exception:  # noqa: BLE001
        pass
    return out


def _rusage():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return np.array([time.perf_counter(), r.ru_utime, r.ru_stime, r.ru_minflt], np.float64)


def time_with_faults(fn: Callable, *args, repeats: int = 5) -> dict:
    """Per-call wall, user and system CPU time (ms) and minor page faults: where big outputs spend time."""
    jax.block_until_ready(fn(*args))
    a = _rusage()
    for _ in range(repeats):
        jax.block_until_ready(fn(*args))
    d = (_rusage() - a) / repeats
    return {"wall_ms": 1e3 * d[0], "user_ms": 1e3 * d[1], "sys_ms": 1e3 * d[2], "page_faults": int(d[3])}
