"""Simulation speed and memory: simulated frames per second of the simulator, all sequences vmapped.

    from jsoft.bench.sim import benchmark
    benchmark(frames=300, sequences=8)   # default body, synthetic running-like motion
    {'frames_per_s': ..., 'ms_per_frame': ..., 'compile_s': ..., 'bytes_per_sequence_frame': ..., ...}

    benchmark(model="volume")            # the tetrahedral engine (jsoft.sim.volume), same motion

The motion is synthetic (a bouncing, swaying root with swinging legs and arms) so the benchmark needs no
mocap files; the simulator's cost does not depend on what the motion is. The suite runs it in a child
process with a time limit (`bench_sim`), the surface model and then the volume model, whose numbers sit
under "volume". Timings on a shared CPU are pessimistic: other processes take cores away (and cost the
volume engine's many small parallel loops more, docs/measurements/volume.md).
"""
from __future__ import annotations

import os
import time
from collections.abc import Callable

import numpy as np

from jsoft.bench.external import run_external
from jsoft.bench.machine import peak_rss_mb
from jsoft.bench.targets import TARGETS

VOLUME_FRAMES_PER_S = 100.0  # the volume engine's target, output frames/s batched (issue 20)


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
        if j == 0:  # the root ("Hips" on the CMU rig) only bounces: a swing of the whole body about it
            continue  # moved the head and feet at up to 30 m/s in the lead-in (a blow-up for the volume model)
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
              config=None, verbose: bool = True, model: str = "membrane") -> dict:
    """Simulated frames per second (all sequences together) on `body` (default: the embedded default body).

    Returns frames_per_s, ms_per_frame (per sequence-frame), compile_s (first call, compile included),
    bytes_per_sequence_frame (output vertices + offsets float32), state_bytes_per_sequence (the scan carry),
    peak_rss_mb (the process's resident peak), vertices, substeps, sequences, cpu count. model "volume":
    the tetrahedral engine (config a VolumeConfig), frames_per_s counts output frames there (its target),
    simulated_frames_per_s the lead-in too.
    """
    import jax

    import jsoft.body as jb
    from jsoft.sim import Chunk, Job, SimConfig, Simulator

    body = jb.default() if body is None else body
    if model == "volume":
        from jsoft.sim.volume import VolumeConfig, VolumeSimulator

        cfg = config or VolumeConfig(chunk=30)  # 30 | frames + lead-in - 1 at the suite's sizes: no padded frames
    else:
        cfg = config or SimConfig()
    if substeps is not None:
        cfg = cfg.replace(substeps=int(substeps))
    rng = np.random.default_rng(0)
    betas = (rng.normal(size=(sequences, body.num_betas)) * 0.8).astype(np.float32)
    if model == "volume":  # it batches the sequences of one shape (one prefactored matrix): one body
        betas[:] = betas[0]
        sim = VolumeSimulator(body, cfg, batch=sequences, betas=betas[:1])
    else:
        sim = Simulator(body, cfg, batch=sequences)
    jobs = []
    for i, beta in enumerate(betas):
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
        "model": model,
        "load_average": os.getloadavg()[0],
    }
    if model == "volume":  # its lead-in is simulated and dropped; the target counts output frames
        simulated = sequences * (frames + cfg.burn_in)
        out.update(frames_per_s=n / best, ms_per_frame=1000 * best / max(n, 1), simulated_frames_per_s=simulated / best,
                   frames_per_cpu_s=n / min(cpu), iterations=cfg.iterations,
                   free_nodes=int(sim.layout.free.sum()), tets=int(sim.layout.keep.sum()))
    if verbose and model == "volume":
        print(f"volume: {out['frames_per_s']:.1f} output frames/s ({out['simulated_frames_per_s']:.1f} simulated, "
              f"lead-in included) on {out['tets']} tets, {cfg.substeps} substeps x {cfg.iterations} iterations, "
              f"{sequences} sequences, compile {out['compile_s']:.1f} s, load {out['load_average']:.1f}")
    elif verbose:
        print(f"{out['frames_per_s']:.0f} simulated frames/s ({out['ms_per_frame']:.2f} ms per frame; "
              f"{out['frames_per_cpu_s']:.0f} per CPU-second) on {v} vertices, "
              f"S = {cfg.substeps}, {sequences} sequences vmapped, compile {out['compile_s']:.1f} s; "
              f"{out['bytes_per_sequence_frame'] / 1e3:.0f} kB output per sequence-frame, "
              f"peak RSS {out['peak_rss_mb']:.0f} MB (shared CPU: timings are pessimistic)")
    return out


def bench_sim(frames: int = 120, sequences: int = 4, repeats: int = 1, *, timeout_s: float = 180.0,
              progress: Callable[[str], None] = print, volume_frames: int | None = 60, volume_sequences: int = 8) -> dict:
    """`benchmark(...)` in a child process: simulated frames per second, all sequences together (target >= 250);
    then the volume engine in a child of its own under "volume" (output frames/s, target 100), on
    volume_frames frames (fewer than the surface model's, to keep the suite quick; None: skipped) of
    volume_sequences sequences (its batch: 8 gave ~1.7x the throughput of 4, measured)."""
    kwargs = {"frames": frames, "sequences": sequences, "repeats": repeats, "verbose": False}
    out = run_external(__name__, kwargs, TARGETS["sim_frames_per_s"], timeout_s=timeout_s, progress=progress)
    if volume_frames:
        kwargs = {**kwargs, "frames": int(volume_frames), "sequences": int(volume_sequences), "model": "volume"}
        out["volume"] = run_external(__name__, kwargs, VOLUME_FRAMES_PER_S, timeout_s=timeout_s, progress=progress)
    return out
