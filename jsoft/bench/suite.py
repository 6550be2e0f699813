"""The suite: every section of a `SuiteConfig`, one bench.json object (format in `jsoft.bench`)."""
from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any, NamedTuple

from jsoft.bench.body import bench_body
from jsoft.bench.fit import bench_fit
from jsoft.bench.flags import bench_flags
from jsoft.bench.inference import FRAMES_PER_CALL, bench_inference
from jsoft.bench.machine import load_average, machine_info, peak_rss_mb
from jsoft.bench.model import TINY, ModelSizes, load_model, model_summary
from jsoft.bench.sim import bench_sim
from jsoft.bench.targets import TARGETS, target
from jsoft.bench.training import bench_train
from jsoft.files import to_jsonable

FORMAT = "jsoft-bench-1"
SECTIONS = ("inference", "fit", "sim", "train", "body")


class SuiteConfig(NamedTuple):
    """How much to measure. `quick()` is the ~1-minute smoke run; `tiny()` is for tests (toy sizes)."""

    rounds: int = 30  # interleaved rounds of 10 calls per alternative (see `interleaved`)
    avatars: tuple = (1, 16, 256)
    frames_per_call: int = FRAMES_PER_CALL
    variants: bool = True
    flags: bool = True
    train_steps: int = 8
    ae_batch: int = 256
    pose_batch: int = 256
    regress_batch: int = 16
    window: int = 240
    body_batch: int = 256
    fit_frames: int = 128
    sim_frames: int = 120
    sim_sequences: int = 4
    sim_repeats: int = 1
    external_timeout_s: float = 200.0  # per external benchmark (fit, sim), run in a child process
    sections: tuple = SECTIONS
    sizes: ModelSizes = ModelSizes()

    @classmethod
    def quick(cls) -> "SuiteConfig":
        # Compiles dominate a quick run: no variants or option sets, two avatar counts, few steps.
        return cls(rounds=10, avatars=(1, 256), variants=False, flags=False, train_steps=3,
                   sections=("inference", "train", "body"))

    @classmethod
    def tiny(cls) -> "SuiteConfig":
        return cls(rounds=2, avatars=(1, 2), frames_per_call=8, variants=True, flags=False, train_steps=2,
                   ae_batch=4, pose_batch=4, regress_batch=2, window=8, body_batch=2, fit_frames=4, sim_frames=8,
                   sim_sequences=1, sim_repeats=1, sections=("inference", "train", "body"), sizes=TINY)


def run_suite(run: str | os.PathLike | None = None, config: SuiteConfig = SuiteConfig(), *, body=None,
              progress: Callable[[str], None] = print) -> dict:
    """Every section of `config.sections`; returns the bench.json object (see `jsoft.bench`)."""
    import jsoft

    t_start = time.perf_counter()
    body = jsoft.body.default() if body is None else body
    results: dict[str, Any] = {"format": FORMAT, "machine": machine_info(), "load_average": {"before": load_average()},
                               "config": config._asdict(), "targets": {**TARGETS}}  # made JSON at the end

    def stamp(msg: str) -> None:
        progress(f"[{time.perf_counter() - t_start:6.1f} s] {msg}")

    stamp(f"bench on {results['machine']['cpu']} ({results['machine']['cores_usable']} cores), "
          f"load {results['load_average']['before']}")
    params = None
    if "inference" in config.sections or "train" in config.sections:
        stamp("model")
        params, desc = load_model(run, body, config.sizes, progress=stamp)
        desc.update(model_summary(params))
        results["model"] = desc
    if "inference" in config.sections:
        stamp("inference")
        results["inference"] = bench_inference(params, rounds=config.rounds, avatars=config.avatars,
                                               frames_per_call=config.frames_per_call, variants=config.variants,
                                               progress=stamp)
        if config.flags:
            stamp("inference with XLA CPU option sets (compiled side by side, timed interleaved)")
            results["inference"]["flags"] = bench_flags(params, rounds=config.rounds, avatars=max(config.avatars),
                                                        progress=stamp)
    for name in ("fit", "sim"):
        if name not in config.sections:
            results[name] = {"status": "skipped", "frames_per_s": target(
                None, TARGETS[f"{name}_frames_per_s"], "higher", "frames/s")}
    if "fit" in config.sections:
        stamp(f"fit ({config.fit_frames} frames)")
        results["fit"] = bench_fit(config.fit_frames, timeout_s=config.external_timeout_s, progress=stamp)
        _print_external("fit", results["fit"], stamp)
    if "sim" in config.sections:
        stamp(f"sim ({config.sim_sequences} x {config.sim_frames} frames)")
        results["sim"] = bench_sim(config.sim_frames, config.sim_sequences, config.sim_repeats,
                                   timeout_s=config.external_timeout_s, progress=stamp)
        _print_external("sim", results["sim"], stamp)
    if "train" in config.sections:
        stamp("train")
        results["train"] = bench_train(params, body, steps=config.train_steps, ae_batch=config.ae_batch,
                                       pose_batch=config.pose_batch, regress_batch=config.regress_batch,
                                       window=config.window, progress=stamp)
    if "body" in config.sections:
        stamp("body")
        results["body"] = bench_body(body, batch=config.body_batch, rounds=config.rounds, progress=stamp)
    results["load_average"]["after"] = load_average()
    results["peak_rss_mb"] = peak_rss_mb()
    results["wall_s"] = time.perf_counter() - t_start
    stamp(f"done, load {results['load_average']['after']}, peak RSS {results['peak_rss_mb']:.0f} MB")
    return to_jsonable(results, default=repr)


def _print_external(name: str, r: dict, progress) -> None:
    fps = r["frames_per_s"]["value"]
    if fps is None:
        progress(f"  {name}: {r['status']}")
    else:
        progress(f"  {name}: {fps:,.1f} frames/s, compile {r.get('compile_s') or 0:.1f} s")
