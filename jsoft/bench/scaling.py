"""Scaling benchmark of the data-parallel paths: throughput on 1, 2, 4 ... devices.

    python -m jsoft.bench.scaling                    # train, sim and fit on 1, 2, 4 devices; a markdown table
    python -m jsoft.bench.scaling --devices 1 2 4 8 --workloads train --json scaling.json

    rows = jsoft.bench.scaling.measure(devices=(1, 2, 4), workloads=("train", "sim", "fit"))

Every (workload, device count) runs in a fresh subprocess: JAX fixes its device list when it starts, and
on a CPU-only machine the devices are forced host devices (XLA_FLAGS=--xla_force_host_platform_device_count=n)
that share the same cores, so that table shows the overhead of the sharded paths, not a speed-up. On a
machine with n GPUs the same command uses the first n of them.

Workloads (fixed total work, so ideal scaling is n x the one-device rate: strong scaling):
  train  `jsoft.train.fit` of a 3-layer MLP (width 512) on a global batch of 1024 samples; samples/s
         after the first (compiling) step.
  sim    the simulator on the toy body, 8 sequences of 240 frames in one batch; frames/s of a second pass.
  fit    `jsoft.fit.fit_sequences` of 8 toy-body sequences of 32 frames; frames/s of a second pass.
"""
from __future__ import annotations

import argparse
import itertools
import json
import os
import subprocess
import sys
import time

WORKLOADS = ("train", "sim", "fit")


# ---------------------------------------------------------------------------------------------------
# One measurement (in the subprocess)


def _train(n: int) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jsoft import distributed, train

    rng = np.random.default_rng(0)
    width, batch = 512, 1024
    data = {"x": rng.normal(size=(batch * 8, 64)).astype(np.float32),
            "y": rng.normal(size=(batch * 8, 16)).astype(np.float32)}
    sizes = [64, width, width, 16]
    params = [{"w": (rng.normal(size=(a, b)) / np.sqrt(a)).astype(np.float32), "b": np.zeros(b, np.float32)}
              for a, b in itertools.pairwise(sizes)]

    def loss_fn(p, b, key):
        h = b["x"]
        for layer in p[:-1]:
            h = jax.nn.gelu(h @ layer["w"] + layer["b"])
        err = jnp.mean((h @ p[-1]["w"] + p[-1]["b"] - b["y"]) ** 2)
        return err, {}

    mesh = distributed.data_mesh(n) if n > 1 else None
    tc = train.TrainConfig(epochs=3, batch_size=batch, learning_rate=1e-3)
    _, hist = train.fit(loss_fn, params, data, tc, progress=False, mesh=mesh)
    return {"rate": hist["samples_per_s"], "unit": "samples/s", "steps_per_s": hist["steps_per_s"],
            "compile_s": hist["compile_s"]}


def _sim(n: int) -> dict:
    import numpy as np

    from jsoft import distributed
    from jsoft.body.toy import toy_body
    from jsoft.sim import Chunk, Job, SimConfig, Simulator

    body = toy_body()
    frames, count = 240, 8
    t = np.arange(frames) / 60.0
    jobs = []
    for i in range(count):
        theta = np.zeros((frames, body.num_joints, 3), np.float32)
        theta[:, 3, 0] = 0.5 * np.sin(2 * np.pi * (1.0 + 0.1 * i) * t)
        theta[:, 4, 0] = 0.4 * (1 + np.sin(2 * np.pi * 1.4 * t + i))
        trans = np.stack([0 * t, 0.05 * np.abs(np.sin(2 * np.pi * 1.4 * t)), 1.2 * t], 1).astype(np.float32)
        jobs.append(Job(f"s{i}", np.zeros(body.num_betas, np.float32), theta, trans))
    sim = Simulator(body, SimConfig(), batch=count, devices=distributed.data_mesh(n) if n > 1 else None)
    t0 = time.perf_counter()
    for _ in sim.stream(jobs):
        pass
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    done = sum(len(ev.vertices) for ev in sim.stream(jobs) if isinstance(ev, Chunk))
    return {"rate": done / (time.perf_counter() - t0), "unit": "frames/s", "compile_s": compile_s}


def _fit(n: int) -> dict:
    from jsoft import distributed
    from jsoft.body.toy import toy_body
    from jsoft.fit import FitOptions, fit_sequences, synthetic_sequence

    body = toy_body(pose_correctives=True)
    frames = 32
    seqs = [synthetic_sequence(body, frames, seed=i, amplitude=0.4)["meshes"] for i in range(8)]
    opt = FitOptions(chunk=frames)
    mesh = distributed.data_mesh(n) if n > 1 else None
    t0 = time.perf_counter()
    fit_sequences(body, seqs, options=opt, devices=mesh)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    fit_sequences(body, seqs, options=opt, devices=mesh)
    return {"rate": frames * len(seqs) / (time.perf_counter() - t0), "unit": "frames/s", "compile_s": compile_s}


def run_one(workload: str, n: int) -> dict:
    """Measure `workload` on the first n devices of this process (call in a fresh process)."""
    import jax

    got = {"train": _train, "sim": _sim, "fit": _fit}[workload](n)
    return {"workload": workload, "devices": n, "platform": jax.devices()[0].platform,
            "device_kind": jax.devices()[0].device_kind, **got}


# ---------------------------------------------------------------------------------------------------
# The sweep (in the parent)


def _platform() -> tuple[str, int]:
    """(backend, device count) a fresh JAX would pick, without starting one here (the parent stays light)."""
    out = subprocess.run([sys.executable, "-c", "import jax; print(jax.default_backend(), jax.device_count())"],
                         capture_output=True, text=True, check=True)
    name, count = out.stdout.split()
    return name, int(count)


def measure(devices=(1, 2, 4), workloads=WORKLOADS, timeout: float = 600) -> list[dict]:
    """One row per (workload, device count): rate (and its unit), speed-up over 1 device, compile_s."""
    platform, available = _platform()
    rows = []
    for workload in workloads:
        for n in devices:
            env = dict(os.environ)
            if platform == "cpu":
                env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={n}".strip()
            elif n > available:
                continue
            cmd = [sys.executable, "-m", "jsoft.bench.scaling", "--worker", workload, str(n)]
            out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout, check=False)
            if out.returncode != 0:
                raise RuntimeError(f"scaling {workload} on {n} devices failed:\n{out.stderr[-2000:]}")
            rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    for row in rows:
        base = next((r for r in rows if r["workload"] == row["workload"] and r["devices"] == 1), None)
        row["speedup"] = row["rate"] / base["rate"] if base and base["rate"] else None
    return rows


def table(rows: list[dict]) -> str:
    """The rows as a markdown table."""
    lines = ["| workload | devices | rate | speed-up vs 1 | compile s | device |", "|---|---|---|---|---|---|"]
    for r in rows:
        speed = "" if r["speedup"] is None else f"{r['speedup']:.2f}x"
        lines.append(f"| {r['workload']} | {r['devices']} | {r['rate']:.0f} {r['unit']} | {speed} | "
                     f"{r['compile_s']:.1f} | {r['platform']} ({r['device_kind']}) |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m jsoft.bench.scaling", description=__doc__.splitlines()[0])
    parser.add_argument("--devices", type=int, nargs="+", default=[1, 2, 4])
    parser.add_argument("--workloads", nargs="+", choices=WORKLOADS, default=list(WORKLOADS))
    parser.add_argument("--json", help="also write the rows to this file")
    parser.add_argument("--worker", nargs=2, metavar=("WORKLOAD", "N"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        print(json.dumps(run_one(args.worker[0], int(args.worker[1]))))
        return 0
    rows = measure(args.devices, args.workloads)
    if args.json:
        from jsoft.files import write_json

        write_json(args.json, rows)
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
