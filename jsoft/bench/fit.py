"""Fitting speed: frames of a synthetic sequence fitted per second (`jsoft.fit.fit_sequence`), after compilation.

    from jsoft.bench.fit import benchmark
    benchmark(frames=256)    # {'frames_per_s': ..., 'ms_per_frame': ..., 'compile_s': ..., 'steps_mean': ...}

The suite runs it in a child process with a time limit (`bench_fit`). Not a test: timings depend on
the machine and its load.
"""
from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

from jsoft.bench.external import run_external
from jsoft.bench.targets import TARGETS


def benchmark(body=None, frames: int = 256, *, options=None, seed: int = 0, noise_mm: float = 1.0,
              offsets_mm: float = 20.0, soft_weight: float = 1.0) -> dict:
    """Frames fitted per second on `body` (default: the embedded default body), after compilation.

    Fits one synthetic sequence (1 mm noise, 20 mm soft bulges) twice: the first call's extra time is the
    compile time, the second gives the throughput (shape solve, pose solves, full-mesh residual and
    offsets, checks: everything `fit_sequence` does). soft_weight < 1 weights soft-region vertices as the
    fit stage does. options: a `jsoft.fit.FitOptions` (default: its defaults).
    """
    from jsoft.fit import FitOptions, evaluate, fit_sequence, soft_weights, synthetic_sequence

    if body is None:
        from jsoft.body import default

        body = default()
    opt = options or FitOptions()
    seq = synthetic_sequence(body, frames, seed=seed, noise_mm=noise_mm, offsets_mm=offsets_mm)
    weights = soft_weights(body, soft_weight) if soft_weight < 1.0 else None
    t0 = time.perf_counter()
    fit_sequence(body, seq["meshes"], options=opt, vertex_weights=weights)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = fit_sequence(body, seq["meshes"], options=opt, vertex_weights=weights)
    second = time.perf_counter() - t0
    acc = evaluate(body, res, seq, span_frames=0)
    return {"frames": frames, "frames_per_s": frames / second, "ms_per_frame": 1e3 * second / frames,
            "compile_s": max(first - second, 0.0), "steps_mean": float(res.steps.mean()),
            "timing": res.timing, "residual_mm_mean": acc["residual_mm_mean"],
            "joint_angle_error_deg_mean": acc["joint_angle_error_deg_mean"],
            "offset_error_mm_mean": acc.get("offset_error_mm_mean"), "failed_frames": res.failed_frames,
            "vertices": body.num_vertices, "joints": body.num_joints, "options": dataclasses.asdict(opt)}


def bench_fit(frames: int = 128, *, timeout_s: float = 240.0, progress: Callable[[str], None] = print) -> dict:
    """`benchmark(frames=...)` in a child process: fitted frames per second (target >= 50) and compile time."""
    return run_external(__name__, {"frames": frames}, TARGETS["fit_frames_per_s"], timeout_s=timeout_s,
                        progress=progress)
