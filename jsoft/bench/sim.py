"""Simulation speed and memory: simulated frames per second of the simulator, all sequences vmapped.

    from jsoft.bench.sim import benchmark
    benchmark(frames=300, sequences=8)   # default body, synthetic running-like motion
    {'frames_per_s': ..., 'ms_per_frame': ..., 'compile_s': ..., 'bytes_per_sequence_frame': ..., ...}

The motion is synthetic (a bouncing, swaying root with swinging legs and arms) so the benchmark needs no
mocap files; the simulator's cost does not depend on what the motion is. The suite runs it in a child
process with a time limit (`bench_sim`). Timings on a shared CPU are pessimistic: other processes take
cores away.
"""
from __future__ import annotations

import os
import time
from collections.abc import Callable

import numpy as np

from jsoft.bench.external import run_external
from jsoft.bench.machine import peak_rss_mb
from jsoft.bench.targets import TARGETS


def synthetic_motion(body, frames: int, fps: float = 60.0, seed: int = 0, speed: float = 3.0):
    """A running-like theta (T, K, 3), trans (T, 3): 2.8 Hz stride, root bounce, leg and arm swing."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames) / fps
    k = body.num_joints
    theta = np.zeros((frames, k, 3), np.float32)
    step = 2 * np.pi * 1.4 * t + rng.uniform(0, 2 * np.pi)
    names = body.joint_names
    for j, name in enumerate(names):
        low = name.lower()
        side = -1.0 if ("right" in low or low.startswith("r")) else 1.0
        if any(w in low for w in ("upleg", "hip")) and "joint" not in low:
            theta[:, j, 0] = 0.6 * side * np.sin(step)
        elif low.endswith("leg") or "knee" in low:
            theta[:, j, 0] = 0.7 + 0.6 * np.sin(step + side * 1.2)
        elif low.endswith("arm") and "fore" not in low or "shoulder" == low.split("_")[-1]:
            theta[:, j, 0] = -0.5 * side * np.sin(step)
    trans = np.zeros((frames, 3), np.float32)
    trans[:, 2] = speed * t
    trans[:, 1] = 0.05 * np.abs(np.sin(step))  # a bounce per step (twice per stride)
    trans[:, 0] = 0.02 * np.sin(step)
    return theta, trans


def benchmark(body=None, frames: int = 300, sequences: int = 8, substeps: int | None = None, repeats: int = 2,
              config=None, verbose: bool = True) -> dict:
    """Simulated frames per second (all sequences together) on `body` (default: the embedded default body).

    Returns frames_per_s, ms_per_frame (per sequence-frame), compile_s (first call, compile included),
    bytes_per_sequence_frame (output vertices + offsets float32), state_bytes_per_sequence (the scan carry),
    peak_rss_mb (the process's resident peak), vertices, substeps, sequences, cpu count.
    """
    import jax

    import jsoft.body as jb
    from jsoft.sim import Chunk, Job, SimConfig, Simulator

    body = jb.default() if body is None else body
    cfg = config or SimConfig()
    if substeps is not None:
        cfg = cfg.replace(substeps=int(substeps))
    sim = Simulator(body, cfg, batch=sequences)
    rng = np.random.default_rng(0)
    jobs = []
    for i in range(sequences):
        beta = (rng.normal(size=body.num_betas) * 0.8).astype(np.float32)
        theta, trans = synthetic_motion(body, frames, cfg.fps, seed=i)
        jobs.append(Job(f"bench{i}", beta, theta, trans))
    # Shapes and motions are prepared on the host once; time only the stream (which includes that host work).
    t0 = time.perf_counter()
    n = sum(len(ev.vertices) for ev in sim.stream(jobs[:sequences]) if isinstance(ev, Chunk))
    first = time.perf_counter() - t0
    times, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        n = sum(len(ev.vertices) for ev in sim.stream(jobs) if isinstance(ev, Chunk))
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    best = min(times)
    total_frames = sequences * frames  # burn-in frames are simulated too
    v = body.num_vertices
    out = {
        "frames_per_s": total_frames / best,
        "ms_per_frame": 1000 * best / total_frames,
        "compile_s": max(first - best, 0.0),
        # CPU seconds this process used (all its threads): the rate an idle core would give, roughly,
        # when other processes share the machine and wall-clock numbers drop.
        "frames_per_cpu_s": total_frames / min(cpu),
        "output_frames": n,
        "vertices": v,
        "substeps": cfg.substeps,
        "sequences": sequences,
        "bytes_per_sequence_frame": 2 * v * 3 * 4,
        "state_bytes_per_sequence": 3 * v * 3 * 4,
        "chunk_bytes_per_sequence": 2 * cfg.chunk * v * 3 * 4,
        "peak_rss_mb": peak_rss_mb(),
        "cpus": os.cpu_count(),
        "backend": jax.default_backend(),
    }
    if verbose:
        print(f"{out['frames_per_s']:.0f} simulated frames/s ({out['ms_per_frame']:.2f} ms per frame; "
              f"{out['frames_per_cpu_s']:.0f} per CPU-second) on {v} vertices, "
              f"S = {cfg.substeps}, {sequences} sequences vmapped, compile {out['compile_s']:.1f} s; "
              f"{out['bytes_per_sequence_frame'] / 1e3:.0f} kB output per sequence-frame, "
              f"peak RSS {out['peak_rss_mb']:.0f} MB (shared CPU: timings are pessimistic)")
    return out


def bench_sim(frames: int = 120, sequences: int = 4, repeats: int = 1, *, timeout_s: float = 180.0,
              progress: Callable[[str], None] = print) -> dict:
    """`benchmark(...)` in a child process: simulated frames per second, all sequences together (target >= 250)."""
    kwargs = {"frames": frames, "sequences": sequences, "repeats": repeats, "verbose": False}
    return run_external(__name__, kwargs, TARGETS["sim_frames_per_s"], timeout_s=timeout_s, progress=progress)
