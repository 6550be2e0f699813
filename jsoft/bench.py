"""Speed and memory benchmarks with targets (issue 14): inference, fitting, simulation, training, body model.

    from jsoft import bench
    results = bench.run_suite()                 # default sizes and body; 5-6 min on a loaded 2-core CPU
    bench.write_results(results, "bench.json")  # and bench.md beside it: the README table
    # or: python -m experiments.run bench [--run RUN] --out bench.json [--quick]

Everything is timed after compilation. Alternatives that answer one question (the parts of a frame and
its variants; apply in float32 and bfloat16; XLA option sets) are timed by `interleaved`: rounds of 10
calls of each in turn, the median over rounds reported, and each one's ratio to a baseline taken round
by round, so comparisons stay fair while other processes load the machine and absolute times drift.
Beside the median: the minimum (the best a quiet machine would do) and the process CPU time per call
(`cpu_ms`), which other processes inflate far less than wall time. The machine is described in
`machine_info` (CPU, caches, cores, memory, versions, backend, XLA_FLAGS) with the 1-minute load
average before and after: above the core count, every time here is pessimistic.

bench.json (format "jsoft-bench-1"): `machine`, `load_average` {before, after}, `model`, `inference`
{step_ms, timings, frames_per_s {"1", "16", "256"}, batched, limits, memory, flags, compile_s}, `fit`,
`sim` {status, frames_per_s, compile_s, detail}, `train` {ae, pose, regress: steps_per_s, samples_per_s,
step_ms, compile_s}, `body` {skin_ms, unskin_ms: {single, batched}}, `peak_rss_mb`, `wall_s`. Numbers
with a target are {"value", "target", "unit", "better", "met"} ("better" is "lower" for times, "higher"
for rates; "met" is None when the value is missing); `TARGETS` holds the targets, other numbers are plain.

The inference model is RUN/model.msgpack when one is given, otherwise an untrained model built with the
real `init` functions of the three networks at their default sizes on the default body (the speed does
not depend on the weights' values). Fitting and simulation call `jsoft.fit.benchmark` and
`jsoft.sim.benchmark` in a child process with a time limit. Not a test: nothing here asserts a time.
"""
from __future__ import annotations

import json
import os
import platform
import resource
import subprocess
import sys
import time
from functools import partial
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

FORMAT = "jsoft-bench-1"

# Targets of issue 14 on a 2-core CPU; the paper's GTX 1080 + TensorRT split is shown beside ours.
TARGETS = {
    "step_ms": 0.5,  # one avatar, one frame, default body: at most
    "batched_frames_per_s": 30_000.0,  # avatar-frames per second with many avatars at once: at least
    "fit_frames_per_s": 50.0,
    "sim_frames_per_s": 250.0,
}
PAPER_MS = {"pose_encoder_ms": 0.6, "regressor_ms": 1.9, "decoder_ms": 2.3, "total_ms": 4.8}

# XLA CPU options compared for inference (`bench_flags`). jaxlib 0.10 sends matrix dots to YNNPACK
# ("library fusions"); the alternatives are XLA's own dot emitter with Eigen, XNNPACK and oneDNN.
_LIB = "LIBRARY_FUSION_TYPE_"
FLAG_SETS = {
    "default": {},
    "no_ynnpack": {"xla_cpu_experimental_ynn_fusion_type": ""},
    "ynnpack_dot_eltwise": {"xla_cpu_experimental_ynn_fusion_type": f"{_LIB}INDIVIDUAL_DOT,{_LIB}DOT,{_LIB}ELTWISE"},
    "xnnpack_dot": {"xla_cpu_experimental_ynn_fusion_type": "",
                    "xla_cpu_experimental_xnn_fusion_type": f"{_LIB}INDIVIDUAL_DOT"},
    "onednn_dot": {"xla_cpu_experimental_ynn_fusion_type": "",
                   "xla_cpu_experimental_onednn_fusion_type": f"{_LIB}INDIVIDUAL_DOT"},
    "single_thread_eigen": {"xla_cpu_experimental_ynn_fusion_type": "", "xla_cpu_multi_thread_eigen": False},
    "fast_math": {"xla_cpu_enable_fast_math": True},
}
# glibc serves allocations above its mmap threshold (at most 32 MB on 64-bit) with fresh pages that the
# kernel zero-fills on first touch, on every call. Outputs are kept below it per call so that batched
# throughput measures the model, not page faults (the `large_call` measurement shows the difference).
FRAMES_PER_CALL = 512  # 512 x 3436 x 3 x 4 B = 21 MB of offsets per call at the default body


def target(value, goal, better: str, unit: str) -> dict:
    """A number beside its target: {"value", "target", "unit", "better", "met"} (met None if value is None)."""
    if value is None or goal is None:
        met = None
    else:
        met = bool(value <= goal) if better == "lower" else bool(value >= goal)
    return {"value": None if value is None else float(value), "target": goal, "unit": unit, "better": better,
            "met": met}


# ---------------------------------------------------------------------------------------------
# the machine

def load_average() -> float | None:
    """1-minute load average (runnable processes, averaged): above the core count, we share the CPU."""
    try:
        return float(os.getloadavg()[0])
    except (OSError, AttributeError):
        return None


def peak_rss_mb() -> float:
    """High-water mark of this process's resident memory (ru_maxrss is in kB on Linux, bytes on macOS)."""
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / (1024.0 * 1024.0) if sys.platform == "darwin" else rss / 1024.0


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _cpu_flags() -> list[str]:
    """The vector extensions that matter for dense layers (AVX-512, AMX, half-precision)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    have = set(line.split(":", 1)[1].split())
                    keep = ("avx2", "fma", "avx512f", "avx512_bf16", "avx512_fp16", "amx_bf16", "amx_tile", "f16c")
                    return [k for k in keep if k in have]
    except OSError:
        pass
    return []


def _caches() -> dict:
    out = {}
    base = Path("/sys/devices/system/cpu/cpu0/cache")
    for idx in sorted(base.glob("index*")) if base.exists() else []:
        try:
            level = (idx / "level").read_text().strip()
            kind = (idx / "type").read_text().strip()
            size = (idx / "size").read_text().strip()
        except OSError:
            continue
        if kind != "Instruction":
            out[f"L{level}"] = size
    return out


def _mem_total_gb() -> float | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemTotal"):
                    return round(int(line.split()[1]) / 1024**2, 1)
    except OSError:
        pass
    return None


def machine_info() -> dict:
    """What the numbers were measured on."""
    import jaxlib

    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        usable = os.cpu_count()
    thp = None
    try:
        thp = Path("/sys/kernel/mm/transparent_hugepage/enabled").read_text().strip()
    except OSError:
        pass
    return {
        "cpu": _cpu_model(), "cpu_flags": _cpu_flags(), "caches": _caches(),
        "cores": os.cpu_count(), "cores_usable": usable, "memory_gb": _mem_total_gb(),
        "python": platform.python_version(), "jax": jax.__version__, "jaxlib": jaxlib.__version__,
        "numpy": np.__version__, "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()], "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "transparent_hugepages": thp, "load_average_1min": load_average(),
    }


# ---------------------------------------------------------------------------------------------
# timing

def _ready(x):
    return jax.block_until_ready(x)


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
        _ready(fn(*args))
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
        _ready(out)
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
    _ready(fn(*args))
    a = _rusage()
    for _ in range(repeats):
        _ready(fn(*args))
    d = (_rusage() - a) / repeats
    return {"wall_ms": 1e3 * d[0], "user_ms": 1e3 * d[1], "sys_ms": 1e3 * d[2], "page_faults": int(d[3])}


# ---------------------------------------------------------------------------------------------
# the model

class ModelSizes(NamedTuple):
    """Network sizes for a built (untrained) model; the defaults are the networks' default configs."""

    pose_latent: int = 10
    pose_hidden: int = 256
    pose_units: int = 2
    mesh_pcs: int = 128
    soft_latent: int = 50
    soft_pca_dim: int | None = None  # None -> 2 * soft_latent
    soft_hidden: int = 256
    soft_units: int = 2
    reg_hidden: int = 256
    reg_ar_order: int = 4  # the default regress config's autoregressive path


TINY = ModelSizes(pose_latent=4, pose_hidden=16, pose_units=1, mesh_pcs=8, soft_latent=4, soft_hidden=8,
                  soft_units=1, reg_hidden=16)


def synthetic_walk(num_joints: int, frames: int, fps: float = 60.0, seed: int = 0):
    """theta (T, K, 3), trans (T, 3): every joint swinging at its own phase, the root moving forward."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames, dtype=np.float32)[:, None, None] / fps
    amp = rng.uniform(0.05, 0.4, (1, num_joints, 3))
    phase = rng.uniform(0, 2 * np.pi, (1, num_joints, 3))
    theta = (amp * np.sin(2 * np.pi * 1.2 * t + phase)).astype(np.float32)
    trans = np.stack([0.02 * np.sin(2 * np.pi * t[:, 0, 0]), 0.9 + 0.03 * np.abs(np.sin(2 * np.pi * 1.2 * t[:, 0, 0])),
                      1.4 * t[:, 0, 0]], -1).astype(np.float32)
    return theta, trans


def build_model(body, sizes: ModelSizes = ModelSizes(), seed: int = 0) -> dict:
    """{"pose_ae", "regressor", "soft_ae"} params from the real init functions on synthetic data.

    Random poses for the pose AE's mesh basis, smooth random offsets (combinations of the shape
    directions plus noise) for the soft-tissue AE's PCA, a synthetic walk for the regressor's
    normalisation statistics. Untrained: the values do not change the speed.
    """
    import jsoft
    from jsoft.models import pose_ae, regressor, soft_ae

    rng = np.random.default_rng(seed)
    k_pose, k_soft, k_reg = jax.random.split(jax.random.PRNGKey(seed), 3)
    k, b, v = body.num_joints, body.num_betas, body.num_vertices
    n = max(sizes.mesh_pcs, (sizes.soft_pca_dim or 2 * sizes.soft_latent)) + 32  # PCA needs more samples than components
    theta = (0.3 * rng.normal(size=(n, k, 3))).astype(np.float32)
    pose_cfg = pose_ae.PoseAEConfig(latent=sizes.pose_latent, hidden=sizes.pose_hidden,
                                    residual_units=sizes.pose_units, mesh_pcs=sizes.mesh_pcs)
    pose_params = pose_ae.init(k_pose, pose_cfg, body, theta)

    sd = np.asarray(body.shapedirs)
    offsets = (np.einsum("vcb,nb->nvc", sd, 0.3 * rng.normal(size=(n, b)))
               + 0.002 * rng.normal(size=(n, v, 3))).astype(np.float32)
    soft_cfg = soft_ae.SoftAEConfig(latent=sizes.soft_latent, pca_dim=sizes.soft_pca_dim, hidden=sizes.soft_hidden,
                                    units=sizes.soft_units)
    soft_params = soft_ae.init(k_soft, soft_cfg, jnp.asarray(offsets))

    walks = [synthetic_walk(k, 60, seed=seed + s) for s in range(2)]
    th = jnp.asarray(np.stack([w[0] for w in walks]))
    tr = jnp.asarray(np.stack([w[1] for w in walks]))
    gamma = jax.jit(jsoft.descriptor, static_argnums=3)({"pose_ae": pose_params}, th, tr, 60.0)
    beta = jnp.asarray(rng.normal(size=(len(walks), b)), jnp.float32)
    codes = soft_ae.encode(soft_params, jnp.asarray(offsets))
    z = codes[np.arange(2 * 60) % n].reshape(2, 60, -1)
    # One compiled call instead of dozens of eagerly dispatched small ops (QR of the GRU kernels, statistics).
    reg_init = jax.jit(regressor.init, static_argnums=1)
    reg_params = reg_init(k_reg, regressor.RegressorConfig(hidden=sizes.reg_hidden, ar_order=sizes.reg_ar_order),
                          gamma, beta, z)
    return {"pose_ae": pose_params, "regressor": reg_params, "soft_ae": soft_params}


def model_summary(params: dict) -> dict:
    """Sizes that set the cost: parameter counts per network and the decoder's last layer."""
    from jsoft import nn
    from jsoft.models import regressor, soft_ae

    count = {k: int(sum(np.size(x) for x in jax.tree_util.tree_leaves(v))) for k, v in params.items()}
    w = params["soft_ae"]["decoder"]["pca"]["w"]
    weights = {k: int(sum(np.size(x) * np.dtype(x.dtype).itemsize for x in jax.tree_util.tree_leaves(v)))
               for k, v in params.items()}
    return {"params": count, "param_bytes": weights, "vertices": soft_ae.num_vertices(params["soft_ae"]),
            "soft_latent": soft_ae.latent_dim(params["soft_ae"]), "gru_hidden": nn.gru_hidden_size(params["regressor"]["gru"]),
            "ar_order": regressor.ar_order(params["regressor"]),
            "pose_latent": int(params["pose_ae"]["e_pose"]["out"]["w"].shape[1]) if "pose_ae" in params else None,
            "gamma_dim": int(params["regressor"]["norm"]["gamma"]["mean"].shape[0]),
            "decoder_last_layer": {"shape": [int(s) for s in w.shape], "mb_float32": w.size * 4 / 1e6}}


# ---------------------------------------------------------------------------------------------
# inference

def stream_init(params: dict, batch_shape=()) -> dict:
    """Zero carry of `stream_frame`: GRU state and the two previous frames' descriptor inputs."""
    from jsoft.api import init_state

    latent = int(params["pose_ae"]["e_pose"]["out"]["w"].shape[1])
    bs = tuple(batch_shape)
    return {"h": init_state(params, bs), "pose": jnp.zeros(bs + (latent,)), "vel": jnp.zeros(bs + (latent,)),
            "root": jnp.zeros(bs + (2, 1, 3)), "trans": jnp.zeros(bs + (2, 3))}


def stream_frame(params: dict, carry: dict, theta_t, trans_t, beta, fps: float = 60.0):
    """One whole frame for streaming avatars: pose encoder -> descriptor -> GRU -> decoder, (..., K, 3) in.

    A causal version of `jsoft.descriptor` for a benchmark of the full runtime pipeline: backward
    differences over the last three frames (the offline descriptor uses central ones, which need the
    next frame). Its arithmetic is a few dozen floats; the cost is the three networks, as in the paper.
    """
    from jsoft.api import step
    from jsoft.models import descriptor, pose_ae

    pose = pose_ae.encode_pose(params["pose_ae"], theta_t)
    vel = (pose - carry["pose"]) * fps
    acc = (vel - carry["vel"]) * fps
    roots = jnp.concatenate([carry["root"], theta_t[..., None, :1, :]], -3)  # (..., 3, 1, 3): root only
    trans = jnp.concatenate([carry["trans"], trans_t[..., None, :]], -2)
    root = descriptor.root_motion(roots, trans, fps)[..., -1, :]
    gamma = jnp.concatenate([pose, vel, acc, root], -1)
    h, offsets = step(params, carry["h"], gamma, beta)
    return {"h": h, "pose": pose, "vel": vel, "root": roots[..., 1:, :, :], "trans": trans[..., 1:, :]}, offsets


def _frame_inputs(params: dict, n: int | None, seed: int = 0):
    """theta_t, trans_t, beta, gamma_t for n avatars (None = one, unbatched)."""
    k = (params["pose_ae"]["pose_norm"]["mean"].shape[0]) // 9 + 1
    b = params["regressor"]["norm"]["beta"]["mean"].shape[0]
    d = params["regressor"]["norm"]["gamma"]["mean"].shape[0]
    rng = np.random.default_rng(seed)
    shape = () if n is None else (n,)
    theta = jnp.asarray(0.3 * rng.normal(size=shape + (k, 3)), jnp.float32)
    trans = jnp.asarray(rng.normal(size=shape + (3,)), jnp.float32)
    beta = jnp.asarray(rng.normal(size=shape + (b,)), jnp.float32)
    gamma = jnp.asarray(rng.normal(size=shape + (d,)), jnp.float32)
    return theta, trans, beta, gamma


def _closed_stream(params: dict):
    """stream_frame with the params baked into the executable: no 80-leaf argument to flatten per call."""
    def frame(carry, theta_t, trans_t, beta):
        return stream_frame(params, carry, theta_t, trans_t, beta)

    return frame


def bench_inference(params: dict, *, rounds: int = 30, avatars=(1, 16, 256), frames_per_call: int = FRAMES_PER_CALL,
                    variants: bool = True, progress: Callable[[str], None] = print) -> dict:
    """Per-frame latency of one avatar (split like the paper), variants, batched frames/s, memory, limits.

    All alternatives of one question are timed together by `interleaved` (rounds x 10 calls each), so
    their ratios hold even while other processes load the machine.
    """
    import jsoft
    from jsoft.models import pose_ae, regressor, soft_ae

    # What a user runs: the decoder folded for inference (`jsoft.for_inference`); `raw` is the file's tree.
    raw, params = params, jsoft.for_inference(params)
    out: dict[str, Any] = {}
    theta, trans, beta, gamma = _frame_inputs(params, None)
    h0 = jsoft.init_state(params)
    sp = params["soft_ae"]
    carry = stream_init(params)

    # What is timed, compiled first (compile times and XLA's buffer sizes are reported too).
    enc, enc_s, enc_xla = compile_fn(pose_ae.encode_pose, params["pose_ae"], theta)
    reg, reg_s, reg_xla = compile_fn(regressor.step, params["regressor"], h0, gamma, beta)
    z = reg(params["regressor"], h0, gamma, beta)[1]
    dec, dec_s, dec_xla = compile_fn(soft_ae.decode, sp, z)
    api, api_s, step_xla = compile_fn(jsoft.step, params, h0, gamma, beta)
    frame, frame_s, frame_xla = compile_fn(stream_frame, params, carry, theta, trans, beta)
    empty = jax.jit(lambda s: s)
    tree_only = jax.jit(lambda p, s: s)

    thunks = {
        "whole_frame": streaming(lambda c: frame(params, c, theta, trans, beta), carry),
        "jsoft_step": streaming(lambda s: api(params, s, gamma, beta), h0),
        "pose_encoder": blocking(enc, params["pose_ae"], theta),
        "regressor": blocking(reg, params["regressor"], h0, gamma, beta),
        "decoder": blocking(dec, sp, z),
        "empty_call": blocking(empty, h0),
        "param_tree_call": blocking(tree_only, params, h0),
    }
    if variants:
        # Params baked into the executable as constants: nothing to flatten and check per call.
        baked = jax.jit(_closed_stream(params))
        donated = jax.jit(_closed_stream(params), donate_argnums=0)
        thunks["baked_params"] = streaming(lambda c: baked(c, theta, trans, beta), carry)
        thunks["baked_params_donated_carry"] = streaming(lambda c: donated(c, theta, trans, beta), stream_init(params))
        # Waiting only every 10th frame: dispatch of frame t+1 overlaps the computation of frame t.
        thunks["whole_frame_async"] = streaming(lambda c: frame(params, c, theta, trans, beta), carry, block_every=10)
        for name in ("bfloat16", "float16"):
            low = soft_ae.for_inference(raw["soft_ae"], jnp.dtype(name))
            thunks[f"decoder_{name}"] = blocking(jax.jit(soft_ae.decode), low, z)
            f_low = jax.jit(_closed_stream({**params, "soft_ae": low}))
            thunks[f"baked_params_{name}"] = streaming(lambda c, f=f_low: f(c, theta, trans, beta), carry)
        # The trained tree as saved (scale, bias and mean applied after the big matmul).
        thunks["decoder_unfolded"] = blocking(jax.jit(soft_ae.decode), raw["soft_ae"], z)
        f_raw = jax.jit(stream_frame)
        thunks["whole_frame_unfolded"] = streaming(lambda c: f_raw(raw, c, theta, trans, beta), carry)
    t = interleaved(thunks, rounds=rounds, calls=10, baseline="whole_frame")
    progress(f"  parts: encoder {t['pose_encoder']['median_ms']:.3f} ms, regressor {t['regressor']['median_ms']:.3f} ms,"
             f" decoder {t['decoder']['median_ms']:.3f} ms; jsoft.step {t['jsoft_step']['median_ms']:.3f} ms; whole "
             f"frame {t['whole_frame']['median_ms']:.3f} ms (min {t['whole_frame']['min_ms']:.3f}, CPU "
             f"{t['whole_frame']['cpu_ms']:.3f})")
    if variants:
        line = ", ".join(f"{k} x{v['ratio']:.2f}" for k, v in t.items() if k.startswith(("baked", "whole_frame_")))
        progress(f"  variants vs whole frame: {line}")

    whole = t["whole_frame"]
    best_name, best = "whole_frame", whole
    for name, v in t.items():
        if name.startswith("baked_params") and not name.endswith(("float16", "bfloat16")) \
                and v["median_ms"] < best["median_ms"]:
            best_name, best = name, v
    step = target(whole["median_ms"], TARGETS["step_ms"], "lower", "ms")
    step.update({"min_ms": whole["min_ms"], "cpu_ms": whole["cpu_ms"],
                 "pose_encoder_ms": t["pose_encoder"]["median_ms"], "regressor_ms": t["regressor"]["median_ms"],
                 "decoder_ms": t["decoder"]["median_ms"], "jsoft_step_ms": t["jsoft_step"]["median_ms"],
                 "measured": "stream_frame (pose encoder + causal descriptor + jsoft.step) jitted as one call, "
                             "params as an argument, float32, waiting for every frame",
                 "best_float32_variant": {"name": best_name, "ms": best["median_ms"], "min_ms": best["min_ms"],
                                          "cpu_ms": best["cpu_ms"], "met": bool(best["median_ms"] <= TARGETS["step_ms"])},
                 "paper_gtx1080_ms": PAPER_MS})
    out["step_ms"] = step
    out["timings"] = t
    out["compile_s"] = {"pose_encoder": enc_s, "regressor": reg_s, "decoder": dec_s, "jsoft_step": api_s,
                        "whole_frame": frame_s}

    # Many avatars: jsoft.apply on (N, T, D) (gamma given: no pose encoder), and whole streaming frames.
    fps_map, detail, apply_xla = {}, {}, {}
    for n in avatars:
        t_len = max(1, frames_per_call // n)
        th_n, tr_n, beta_n, _ = _frame_inputs(params, n, seed=n)
        g_n = jnp.asarray(np.random.default_rng(n).normal(size=(n, t_len, gamma.shape[-1])), jnp.float32)
        app, app_s, apply_xla[str(n)] = compile_fn(jsoft.apply, params, g_n, beta_n)
        fr_n = jax.jit(_closed_stream(params))
        th = {"apply": blocking(app, params, g_n, beta_n, frames=n * t_len),
              "stream_frame": streaming(fr_n, stream_init(params, (n,)), th_n, tr_n, beta_n, frames=n)}
        if variants:
            p16 = jsoft.for_inference(raw, jnp.bfloat16)
            th["apply_bfloat16"] = blocking(jax.jit(jsoft.apply), p16, g_n, beta_n, frames=n * t_len)
            f16 = jax.jit(_closed_stream(p16))
            th["stream_frame_bfloat16"] = streaming(f16, stream_init(params, (n,)), th_n, tr_n, beta_n, frames=n)
            th["apply_unfolded"] = blocking(jax.jit(jsoft.apply), raw, g_n, beta_n, frames=n * t_len)
        calls = max(1, min(10, 2048 // (n * t_len)))
        r = interleaved(th, rounds=max(5, rounds // 3), calls=calls, baseline="apply")
        rate = {k: 1e3 / v["median_ms"] for k, v in r.items()}
        goal = TARGETS["batched_frames_per_s"] if n == max(avatars) and n > 1 else None
        fps_map[str(n)] = target(rate["apply"], goal, "higher", "avatar-frames/s")
        fps_map[str(n)].update({"frames_per_call": t_len, "cpu_frames_per_s": 1e3 / r["apply"]["cpu_ms"],
                                "best_frames_per_s": 1e3 / r["apply"]["min_ms"],
                                **{f"{k}_frames_per_s": v for k, v in rate.items() if k != "apply"}})
        detail[str(n)] = {**r, "T": t_len, "compile_s": app_s}
        progress(f"  {n} avatar(s): " + ", ".join(f"{k} {v:,.0f}" for k, v in rate.items())
                 + f" frames/s (apply T = {t_len})")
    out["frames_per_s"] = fps_map
    out["batched"] = detail

    # Limits: what bounds the one-avatar frame and the decoder.
    w = sp["decoder"]["folded"]
    p_dim, d_out = int(w.shape[0]), int(w.shape[1])
    mv = interleaved({"matvec": blocking(jax.jit(lambda y, w: y @ w), jnp.ones((p_dim,)), w)}, rounds=rounds)["matvec"]
    mv_flops, mv_bytes = 2.0 * p_dim * d_out, 4.0 * (p_dim * d_out + p_dim + d_out)
    big_n = max(avatars)
    zb = jnp.ones((big_n, z.shape[-1]), jnp.float32)
    dec_b = interleaved({"decoder": blocking(jax.jit(soft_ae.decode), sp, zb, frames=big_n)},
                        rounds=max(5, rounds // 3), calls=2)["decoder"]
    dec_flops = dec_xla.get("flops") or mv_flops
    large_t = max(16, 4096 // big_n)
    g_big = jnp.zeros((big_n, large_t, gamma.shape[-1]), jnp.float32)
    b_big = jnp.zeros((big_n, beta.shape[-1]), jnp.float32)
    large = time_with_faults(jax.jit(jsoft.apply), params, g_big, b_big, repeats=3)
    large.update({"avatars": big_n, "T": large_t, "output_mb": big_n * large_t * d_out * 4 / 1e6,
                  "frames_per_s": big_n * large_t * 1e3 / large["wall_ms"]})
    used = [params["pose_ae"]["pose_norm"], params["pose_ae"]["e_pose"], params["regressor"], sp["norm"], sp["decoder"]]
    frame_mb = sum(np.size(x) * np.dtype(x.dtype).itemsize for x in jax.tree_util.tree_leaves(used)) / 1e6
    out["limits"] = {
        "dispatch_floor_ms": t["empty_call"]["median_ms"],
        "param_tree_argument_ms": t["param_tree_call"]["median_ms"] - t["empty_call"]["median_ms"],
        "param_leaves": len(jax.tree_util.tree_leaves(params)),
        "frame_weights": {"mb": frame_mb, "gb_per_s": frame_mb / whole["median_ms"],
                          "gb_per_s_best": frame_mb / whole["min_ms"],
                          "note": "weights one whole frame reads (pose encoder, regressor, decoder), each once: "
                                  "one avatar streams them all from cache or memory every frame"},
        "decoder_matvec": {"shape": [p_dim, d_out], "ms": mv["median_ms"], "min_ms": mv["min_ms"], "flops": mv_flops,
                           "bytes": mv_bytes, "gflop_per_s": mv_flops / mv["median_ms"] / 1e6,
                           "gb_per_s": mv_bytes / mv["median_ms"] / 1e6, "gb_per_s_best": mv_bytes / mv["min_ms"] / 1e6,
                           "note": "one frame reads the whole P x 3V weight once: 2 flops per 4 bytes, bandwidth-bound"},
        "decoder_one_frame": {"ms": t["decoder"]["median_ms"], "xla_flops": dec_flops,
                              "xla_bytes": dec_xla.get("bytes_accessed")},
        "decoder_batched": {"frames": big_n, "ms_per_frame": dec_b["median_ms"],
                            "gflop_per_s": dec_flops / dec_b["median_ms"] / 1e6,
                            "output_gb_per_s": d_out * 4 / dec_b["median_ms"] / 1e6,
                            "note": "weights reused across frames: compute- and output-write-bound"},
        "large_call": large,
    }
    out["memory"] = {"peak_rss_mb": peak_rss_mb(),
                     "xla": {"pose_encoder": enc_xla, "regressor": reg_xla, "decoder": dec_xla, "jsoft_step": step_xla,
                             "whole_frame": frame_xla, **{f"apply_{k}": v for k, v in apply_xla.items()}}}
    lim = out["limits"]
    progress(f"  limits: empty call {lim['dispatch_floor_ms'] * 1e3:.0f} us, param tree +"
             f"{lim['param_tree_argument_ms'] * 1e3:.0f} us; frame reads {frame_mb:.1f} MB of weights "
             f"({lim['frame_weights']['gb_per_s']:.1f} GB/s); decoder matvec {lim['decoder_matvec']['gb_per_s']:.1f} GB/s; "
             f"batched decoder {lim['decoder_batched']['gflop_per_s']:.0f} GFLOP/s; one {large['output_mb']:.0f} MB call "
             f"{large['wall_ms']:.0f} ms (user {large['user_ms']:.0f}, sys {large['sys_ms']:.0f}, "
             f"{large['page_faults']} page faults)")
    return out


# ---------------------------------------------------------------------------------------------
# XLA options

def bench_flags(params: dict, flag_sets: dict[str, dict] | None = None, *, rounds: int = 20, avatars: int = 256,
                progress: Callable[[str], None] = print) -> dict:
    """The same calls compiled with each set of XLA CPU options, timed interleaved in this process.

    Options go through `compile(compiler_options=...)` (the per-executable form of XLA_FLAGS), so all
    sets are compared under the same load. Timed: the whole one-avatar frame, the decoder for one frame,
    and `apply` for `avatars` avatars with float32 and bfloat16 decoder weights. Returns
    {"sets": {name: options}, "frame": {...}, "decoder": {...}, "apply": {...}, "apply_bfloat16": {...}}
    where each entry maps a set to `summarize` + "ratio" against "default".
    """
    import jsoft
    from jsoft.models import soft_ae

    raw, params = params, jsoft.for_inference(params)
    flag_sets = FLAG_SETS if flag_sets is None else flag_sets
    theta, trans, beta, gamma = _frame_inputs(params, None)
    carry = stream_init(params)
    z = jnp.zeros((soft_ae.latent_dim(params["soft_ae"]),), jnp.float32)
    p16 = jsoft.for_inference(raw, jnp.bfloat16)
    t_len = max(1, FRAMES_PER_CALL // avatars)
    _, _, beta_n, _ = _frame_inputs(params, avatars, seed=avatars)
    g_n = jnp.zeros((avatars, t_len, gamma.shape[-1]), jnp.float32)
    cases = {"frame": {}, "decoder": {}, "apply": {}, "apply_bfloat16": {}}
    errors = {}
    for name, opts in flag_sets.items():
        try:
            fr = jax.jit(stream_frame).lower(params, carry, theta, trans, beta).compile(compiler_options=opts)
            dc = jax.jit(soft_ae.decode).lower(params["soft_ae"], z).compile(compiler_options=opts)
            ap = jax.jit(jsoft.apply).lower(params, g_n, beta_n).compile(compiler_options=opts)
            ap16 = jax.jit(jsoft.apply).lower(p16, g_n, beta_n).compile(compiler_options=opts)
        except Exception as err:  # noqa: BLE001 - an option this XLA does not know: report it, go on
            errors[name] = f"{type(err).__name__}: {str(err).splitlines()[0][:200]}"
            continue
        cases["frame"][name] = streaming(lambda c, f=fr: f(params, c, theta, trans, beta), carry)
        cases["decoder"][name] = blocking(dc, params["soft_ae"], z)
        cases["apply"][name] = blocking(ap, params, g_n, beta_n, frames=avatars * t_len)
        cases["apply_bfloat16"][name] = blocking(ap16, p16, g_n, beta_n, frames=avatars * t_len)
    out: dict[str, Any] = {"sets": flag_sets, "errors": errors, "avatars": avatars, "frames_per_call": t_len}
    if "default" not in cases["frame"]:
        return out
    for case, thunks in cases.items():
        one = case in ("frame", "decoder")
        out[case] = interleaved(thunks, rounds=rounds if one else max(5, rounds // 3), calls=10 if one else 2,
                                baseline="default")
        progress(f"  flags, {case}: " + ", ".join(f"{k} x{v['ratio']:.2f}" for k, v in out[case].items()))
    return out


# ---------------------------------------------------------------------------------------------
# fitting and simulation (their benchmark functions live with their code)

def _jsonable(x):
    """A JSON-safe copy: numpy scalars and arrays to Python, other objects to their repr."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.generic,)):
        return x.item()
    if isinstance(x, (np.ndarray, jax.Array)):
        return np.asarray(x).tolist() if np.size(x) <= 64 else f"array{list(np.shape(x))}"
    if x is None or isinstance(x, (bool, int, float, str)):
        return x
    return repr(x)


def _external(module_name: str, kwargs: dict, goal: float, progress: Callable[[str], None]) -> dict:
    """Call `<module>.benchmark(**kwargs)`; "missing" if it does not exist yet, "error: ..." if it fails."""
    import importlib

    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        return {"status": f"missing ({err})", "frames_per_s": target(None, goal, "higher", "frames/s")}
    fn = getattr(module, "benchmark", None)
    if fn is not None and not callable(fn):
        fn = getattr(fn, "benchmark", None)
    if fn is None:
        return {"status": "missing", "frames_per_s": target(None, goal, "higher", "frames/s")}
    t0 = time.perf_counter()
    try:
        r = fn(**kwargs)
    except Exception as err:  # noqa: BLE001 - another engineer's code in progress: report, do not crash the suite
        progress(f"  {module_name}.benchmark failed: {type(err).__name__}: {err}")
        return {"status": f"error: {type(err).__name__}: {str(err)[:300]}",
                "frames_per_s": target(None, goal, "higher", "frames/s")}
    out = {"status": "ok", "frames_per_s": target(r.get("frames_per_s"), goal, "higher", "frames/s"),
           "compile_s": r.get("compile_s"), "wall_s": time.perf_counter() - t0, "called_with": kwargs,
           "detail": _jsonable(r)}
    return out


def run_external(module_name: str, kwargs: dict, goal: float, *, timeout_s: float = 240.0,
                 progress: Callable[[str], None] = print) -> dict:
    """`_external` in a child process with a time limit: another engineer's benchmark can be slow or
    unfinished, and its memory should not count in this process's peak RSS."""
    root = str(Path(__file__).resolve().parents[1])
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


def bench_fit(frames: int = 128, *, timeout_s: float = 240.0, progress: Callable[[str], None] = print) -> dict:
    """`jsoft.fit.benchmark(frames=...)`: fitted frames per second (target >= 50) and compile time."""
    return run_external("jsoft.fit", {"frames": frames}, TARGETS["fit_frames_per_s"], timeout_s=timeout_s,
                        progress=progress)


def bench_sim(frames: int = 120, sequences: int = 4, repeats: int = 1, *, timeout_s: float = 180.0,
              progress: Callable[[str], None] = print) -> dict:
    """`jsoft.sim.benchmark(...)`: simulated frames per second, all sequences together (target >= 250)."""
    kwargs = {"frames": frames, "sequences": sequences, "repeats": repeats, "verbose": False}
    return run_external("jsoft.sim", kwargs, TARGETS["sim_frames_per_s"], timeout_s=timeout_s, progress=progress)


# ---------------------------------------------------------------------------------------------
# training

def _time_fit(loss_fn, params, batch, batch_size: int, steps: int, desc: str) -> dict:
    """Steps of `jsoft.train.fit` on one device-resident batch fed `steps` + 1 times; the first compiles.

    The per-step time is measured between the loop's callbacks (which run after each step's results
    reach the host), so it covers the whole loop: dispatch, step, device_get, bookkeeping.
    """
    from jsoft import train

    config = train.TrainConfig(epochs=1, batch_size=batch_size, learning_rate=1e-4, checkpoint_every=0, shuffle=False)
    stamps: list[float] = []

    def data(epoch, key):
        return (batch for _ in range(steps + 1))

    def callback(step, params, record):
        stamps.append(time.perf_counter())

    t0 = time.perf_counter()
    _, hist = train.fit(loss_fn, params, data, config, steps_per_epoch=steps + 1, callback=callback,
                        progress=False, desc=desc)
    wall = time.perf_counter() - t0
    per_step = np.diff(stamps)
    med = float(np.median(per_step)) if len(per_step) else float("nan")
    return {"steps_per_s": 1.0 / med, "samples_per_s": batch_size / med, "step_ms": 1e3 * med,
            "loop_steps_per_s": hist.get("steps_per_s"), "loop_samples_per_s": hist.get("samples_per_s"),
            "compile_s": hist.get("compile_s"), "batch": batch_size, "timed_steps": len(per_step), "wall_s": wall}


def bench_train(params: dict, body, *, steps: int = 8, ae_batch: int = 256, pose_batch: int = 256,
                regress_batch: int = 16, window: int = 240, stages=("ae", "pose", "regress"),
                progress: Callable[[str], None] = print) -> dict:
    """Steps and samples per second of `jsoft.train.fit` with the real losses on synthetic batches.

    ae: (ae_batch, V, 3) offsets with per-sample rest bodies; pose: pose features and mesh-basis
    coefficients; regress: regress_batch windows of `window` frames (a sample = a window).
    """
    from jsoft.models import pose_ae, regressor, soft_ae

    rng = np.random.default_rng(0)
    s = model_summary(params)
    v, b = s["vertices"], int(params["regressor"]["norm"]["beta"]["mean"].shape[0])
    out = {}
    if "ae" in stages:
        sp = params["soft_ae"]
        cfg = soft_ae.SoftAEConfig(latent=s["soft_latent"], pca_dim=int(sp["norm"]["scale"].shape[0]),
                                   hidden=int(next(iter(sp["decoder"]["res"].values()))["dense1"]["w"].shape[1])
                                   if sp["decoder"]["res"] else 1,
                                   units=len(sp["decoder"]["res"]))
        loss = partial(soft_ae.loss, config=cfg, faces=jnp.asarray(body.faces))
        rest = jnp.asarray(body.template)[None] + 0.01 * jnp.asarray(rng.normal(size=(ae_batch, 1, 3)), jnp.float32)
        batch = {"delta": 0.01 * jnp.asarray(rng.normal(size=(ae_batch, v, 3)), jnp.float32), "rest": rest}
        out["ae"] = _time_fit(loss, sp, batch, ae_batch, steps, "bench ae")
        progress(f"  ae: {out['ae']['steps_per_s']:.2f} steps/s ({out['ae']['samples_per_s']:,.0f} samples/s), "
                 f"compile {out['ae']['compile_s']:.1f} s")
    if "pose" in stages and "pose_ae" in params:
        pp = params["pose_ae"]
        cfg = pose_ae.PoseAEConfig(latent=s["pose_latent"], hidden=int(pp["e_pose"]["inp"]["w"].shape[1]),
                                   residual_units=len(pp["e_pose"]["res"]),
                                   mesh_pcs=int(pp["mesh_basis"]["basis"].shape[1]))
        feat_dim = pp["pose_norm"]["mean"].shape[0]
        batch = {"feat": jnp.asarray(0.1 * rng.normal(size=(pose_batch, feat_dim)), jnp.float32),
                 "coef": jnp.asarray(rng.normal(size=(pose_batch, cfg.mesh_pcs)), jnp.float32)}
        out["pose"] = _time_fit(partial(pose_ae.loss, config=cfg), pp, batch, pose_batch, steps, "bench pose")
        progress(f"  pose: {out['pose']['steps_per_s']:.2f} steps/s ({out['pose']['samples_per_s']:,.0f} samples/s), "
                 f"compile {out['pose']['compile_s']:.1f} s")
    if "regress" in stages:
        rp = params["regressor"]
        d = s["gamma_dim"]
        batch = {"gamma": jnp.asarray(rng.normal(size=(regress_batch, window, d)), jnp.float32),
                 "beta": jnp.asarray(rng.normal(size=(regress_batch, b)), jnp.float32),
                 "z": jnp.asarray(rng.normal(size=(regress_batch, window, s["soft_latent"])), jnp.float32),
                 "mask": jnp.ones((regress_batch, window), jnp.float32)}
        out["regress"] = _time_fit(partial(regressor.loss, config=regressor.RegressorConfig(hidden=s["gru_hidden"])),
                                   rp, batch, regress_batch, steps, "bench regress")
        out["regress"]["window"] = window
        out["regress"]["frames_per_s"] = out["regress"]["samples_per_s"] * window
        progress(f"  regress: {out['regress']['steps_per_s']:.2f} steps/s ({out['regress']['samples_per_s']:,.1f} "
                 f"windows/s = {out['regress']['frames_per_s']:,.0f} frames/s), "
                 f"compile {out['regress']['compile_s']:.1f} s")
    return out


# ---------------------------------------------------------------------------------------------
# body model

def bench_body(body, *, batch: int = 256, rounds: int = 20, progress: Callable[[str], None] = print) -> dict:
    """skin and unskin (jitted, body as an argument) for one frame and for `batch` frames, ms per frame."""
    from jsoft.body import skin, unskin

    rng = np.random.default_rng(0)
    k, b = body.num_joints, body.num_betas
    beta = jnp.asarray(0.5 * rng.normal(size=b), jnp.float32)
    sk, un = jax.jit(skin), jax.jit(unskin)
    thunks = {}
    for label, n in (("single", None), ("batched", batch)):
        shape = () if n is None else (n,)
        theta = jnp.asarray(0.3 * rng.normal(size=shape + (k, 3)), jnp.float32)
        trans = jnp.asarray(rng.normal(size=shape + (3,)), jnp.float32)
        verts = sk(body, beta, theta, trans)
        thunks[f"skin_{label}"] = blocking(sk, body, beta, theta, trans, frames=n or 1)
        thunks[f"unskin_{label}"] = blocking(un, body, beta, theta, trans, verts, frames=n or 1)
    t = interleaved(thunks, rounds=rounds, calls=4)
    out: dict[str, Any] = {"vertices": body.num_vertices, "joints": k, "batch": batch, "timings": t}
    for key in ("skin", "unskin"):
        out[f"{key}_ms"] = {"single": t[f"{key}_single"]["median_ms"], "batched": t[f"{key}_batched"]["median_ms"]}
    progress(f"  skin {out['skin_ms']['single']:.3f} ms single, {out['skin_ms']['batched']:.4f} ms/frame x{batch}; "
             f"unskin {out['unskin_ms']['single']:.3f} ms single, {out['unskin_ms']['batched']:.4f} ms/frame x{batch}")
    return out


# ---------------------------------------------------------------------------------------------
# the suite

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
    sections: tuple = ("inference", "fit", "sim", "train", "body")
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


SECTIONS = ("inference", "fit", "sim", "train", "body")


def load_model(run: str | os.PathLike | None, body, sizes: ModelSizes = ModelSizes(),
               progress: Callable[[str], None] = print) -> tuple[dict, dict]:
    """(params, description): RUN/model.msgpack when it exists, else a model built by `build_model`."""
    import jsoft

    if run is not None:
        path = Path(run) / "model.msgpack" if Path(run).is_dir() else Path(run)
        if path.is_file():
            params, meta = jsoft.load(path)
            return params, {"source": os.fspath(path), "trained": meta.get("trained", True)}
        progress(f"  no model at {path}: building an untrained one")
    t0 = time.perf_counter()
    params = build_model(body, sizes)
    return params, {"source": "built (real init functions, untrained)", "sizes": sizes._asdict(),
                    "build_s": time.perf_counter() - t0}


def run_suite(run: str | os.PathLike | None = None, config: SuiteConfig = SuiteConfig(), *, body=None,
              progress: Callable[[str], None] = print) -> dict:
    """Every section of `config.sections`; returns the bench.json object (see the module docstring)."""
    import jsoft

    t_start = time.perf_counter()
    body = jsoft.body.default() if body is None else body
    results: dict[str, Any] = {"format": FORMAT, "machine": machine_info(), "load_average": {"before": load_average()},
                               "config": {k: (v._asdict() if hasattr(v, "_asdict") else v)
                                          for k, v in config._asdict().items()},
                               "targets": {**TARGETS}}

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
    for name in SECTIONS:
        if name not in config.sections and name in ("fit", "sim"):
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
    return _jsonable(results)


def _print_external(name: str, r: dict, progress) -> None:
    fps = r["frames_per_s"]["value"]
    if fps is None:
        progress(f"  {name}: {r['status']}")
    else:
        progress(f"  {name}: {fps:,.1f} frames/s, compile {r.get('compile_s') or 0:.1f} s")


# ---------------------------------------------------------------------------------------------
# the table

def _fmt(x, digits: int = 3) -> str:
    if x is None:
        return "-"
    if isinstance(x, str):
        return x
    if abs(x) >= 1000:
        return f"{x:,.0f}"
    if abs(x) >= 100:
        return f"{x:.0f}"
    if abs(x) >= 10:
        return f"{x:.1f}"
    return f"{x:.{digits}g}"


def _met(t: dict | None) -> str:
    if not t or t.get("met") is None:
        return "-"
    return "yes" if t["met"] else "**no**"


def markdown_table(results: dict) -> str:
    """The README table: each measured number beside its target, and the machine it ran on."""
    rows = []

    def row(what, value, goal="-", met="-", note=""):
        rows.append(f"| {what} | {value} | {goal} | {met} | {note} |")

    inf = results.get("inference")
    if inf:
        s, t = inf["step_ms"], inf["timings"]
        row("inference, one avatar: ms/frame (pose encoder + GRU + decoder, float32)", _fmt(s["value"]),
            f"<= {s['target']}", _met(s), f"min {_fmt(s['min_ms'])}, CPU time {_fmt(s['cpu_ms'])}; paper (GTX 1080) 4.8")
        row("&nbsp;&nbsp;pose encoder / regressor / decoder, ms (each its own call)", " / ".join(
            _fmt(s[k]) for k in ("pose_encoder_ms", "regressor_ms", "decoder_ms")), "-", "-", "paper 0.6 / 1.9 / 2.3")
        row("&nbsp;&nbsp;`jsoft.step` (GRU + decoder, gamma given), ms", _fmt(s["jsoft_step_ms"]))
        b = s.get("best_float32_variant")
        if b and b["name"] != "whole_frame":
            row(f"&nbsp;&nbsp;best float32 variant: {b['name']}, ms", _fmt(b["ms"]), f"<= {s['target']}",
                "yes" if b["met"] else "**no**", f"min {_fmt(b['min_ms'])}, CPU time {_fmt(b['cpu_ms'])}")
        for name in ("baked_params", "baked_params_donated_carry", "whole_frame_async", "whole_frame_unfolded",
                     "baked_params_bfloat16", "baked_params_float16", "decoder_unfolded", "decoder_bfloat16",
                     "decoder_float16"):
            v = t.get(name)
            if v and name.startswith("decoder"):  # ratios are to the whole frame: rescale to the decoder's
                row(f"&nbsp;&nbsp;variant {name}, ms", _fmt(v["median_ms"]), "-", "-",
                    f"x{v['ratio'] / t['decoder']['ratio']:.2f} of the float32 decoder's time, same rounds")
            elif v:
                row(f"&nbsp;&nbsp;variant {name}, ms", _fmt(v["median_ms"]), "-", "-",
                    f"x{v['ratio']:.2f} of the whole frame's time, same rounds")
        for n, r in inf["frames_per_s"].items():
            note = [f"T = {r['frames_per_call']} frames per call", f"CPU-time rate {_fmt(r['cpu_frames_per_s'])}"]
            for key, label in (("apply_bfloat16_frames_per_s", "bfloat16 decoder"),
                               ("stream_frame_frames_per_s", "whole streaming frames"),
                               ("stream_frame_bfloat16_frames_per_s", "whole frames, bfloat16"),
                               ("apply_unfolded_frames_per_s", "decoder not folded")):
                if r.get(key):
                    note.append(f"{label} {_fmt(r[key])}")
            goal = f">= {_fmt(r['target'])}" if r.get("target") else "-"
            row(f"inference, `apply` with {n} avatar(s): avatar-frames/s", _fmt(r["value"]), goal, _met(r), "; ".join(note))
        lim = inf.get("limits", {})
        if lim:
            fw, mv, db, lg = lim["frame_weights"], lim["decoder_matvec"], lim["decoder_batched"], lim["large_call"]
            row("limit: empty jitted call / passing the param tree, ms", f"{_fmt(lim['dispatch_floor_ms'])} / "
                f"{_fmt(lim['param_tree_argument_ms'])}", "-", "-", f"{lim['param_leaves']} param leaves")
            row("limit: weights read per one-avatar frame", f"{_fmt(fw['mb'])} MB", "-", "-",
                f"{_fmt(fw['gb_per_s'])} GB/s at the median, {_fmt(fw['gb_per_s_best'])} at the best frame")
            row(f"limit: decoder last layer for one frame ({mv['shape'][0]} x {mv['shape'][1]})", f"{_fmt(mv['ms'])} ms",
                "-", "-", f"{_fmt(mv['gb_per_s'])} GB/s ({_fmt(mv['gb_per_s_best'])} best), "
                f"{_fmt(mv['gflop_per_s'])} GFLOP/s")
            row(f"limit: decoder for {db['frames']} frames at once", f"{_fmt(db['ms_per_frame'], 2)} ms/frame", "-", "-",
                f"{_fmt(db['gflop_per_s'])} GFLOP/s, {_fmt(db['output_gb_per_s'])} GB/s written")
            row(f"limit: one `apply` call of {lg['avatars']} x {lg['T']} frames ({_fmt(lg['output_mb'])} MB out)",
                f"{_fmt(lg['frames_per_s'])} frames/s", "-", "-",
                f"user {_fmt(lg['user_ms'])} / system {_fmt(lg['sys_ms'])} ms, {lg['page_faults']:,} page faults")
        mem = inf.get("memory", {})
        if mem:
            st = mem.get("xla", {}).get("whole_frame", {})
            big = max(inf["frames_per_s"], key=int)
            ap = mem.get("xla", {}).get(f"apply_{big}", {})
            row("memory: peak RSS after inference, MB", _fmt(mem["peak_rss_mb"]), "-", "-",
                f"XLA buffers, whole frame: args {_fmt(st.get('argument_mb'))} / temp {_fmt(st.get('temp_mb'))} MB; "
                f"apply x{big}: out {_fmt(ap.get('output_mb'))} / temp {_fmt(ap.get('temp_mb'))} MB")
        fl = inf.get("flags")
        if fl and "frame" in fl:
            for name in fl["frame"]:
                ratios = " / ".join(f"x{fl[c][name]['ratio']:.2f}" for c in ("frame", "decoder", "apply", "apply_bfloat16"))
                opts = ", ".join(f"{k}={v!r}" for k, v in fl["sets"][name].items()) or "none"
                row(f"XLA options `{name}`: frame / decoder / apply x{fl['avatars']} / same bf16, time ratio", ratios,
                    "-", "-", f"`{opts}`")
        for name, err in (fl or {}).get("errors", {}).items():
            row(f"XLA options `{name}`", "error", "-", "-", err[:80])
    for name, label in (("fit", "fitting"), ("sim", "simulation")):
        r = results.get(name)
        if r:
            t = r["frames_per_s"]
            value = _fmt(t["value"]) if t["value"] is not None else r["status"]
            note = f"compile {_fmt(r.get('compile_s'))} s" if r.get("compile_s") is not None else ""
            if r.get("called_with"):
                note += (", " if note else "") + ", ".join(f"{k}={v}" for k, v in r["called_with"].items()
                                                           if k != "verbose")
            row(f"{label}: frames/s", value, f">= {_fmt(t['target'])}", _met(t), note)
    for stage, r in (results.get("train") or {}).items():
        extra = f", {_fmt(r['frames_per_s'])} frames/s" if "frames_per_s" in r else ""
        row(f"training `{stage}`: steps/s (samples/s)", f"{_fmt(r['steps_per_s'])} ({_fmt(r['samples_per_s'])})", "-",
            "-", f"batch {r['batch']}{extra}, compile {_fmt(r['compile_s'])} s")
    bd = results.get("body")
    if bd:
        for key in ("skin_ms", "unskin_ms"):
            row(f"body: `{key[:-3]}`, ms/frame, one frame / {bd['batch']} at once",
                f"{_fmt(bd[key]['single'])} / {_fmt(bd[key]['batched'], 2)}", "-", "-", f"V = {bd['vertices']}")
    m = results.get("machine", {})
    la = results.get("load_average", {})
    head = "| measure | value | target | met | note |\n|---|---|---|---|---|"
    foot = (f"\n\nMachine: {m.get('cpu')}, {m.get('cores_usable')} cores, {m.get('memory_gb')} GB, "
            f"{m.get('backend')} backend, jax {m.get('jax')} / jaxlib {m.get('jaxlib')}, "
            f"XLA_FLAGS `{m.get('xla_flags') or 'none'}`; 1-minute load average {_fmt(la.get('before'))} before, "
            f"{_fmt(la.get('after'))} after (above {m.get('cores_usable')} means other processes shared the CPU and the "
            f"times are pessimistic). Medians over interleaved rounds; suite wall time {_fmt(results.get('wall_s'))} s.")
    return head + "\n" + "\n".join(rows) + foot


def write_results(results: dict, path: str | os.PathLike) -> tuple[Path, Path]:
    """bench.json at `path` and the Markdown table beside it (same stem, .md); atomic writes."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    md = path.with_suffix(".md")
    # The numbers first: a table that fails to render must not lose a ten-minute measurement.
    for p, text in ((path, lambda: json.dumps(results, indent=2)), (md, lambda: markdown_table(results) + "\n")):
        tmp = p.with_name(f".{p.name}.tmp-{os.getpid()}")
        tmp.write_text(text())
        os.replace(tmp, p)
    return path, md


if __name__ == "__main__":  # the suite's child processes (the suite itself: python -m experiments.run bench)
    if len(sys.argv) == 5 and sys.argv[1] == "external":
        print(json.dumps(_jsonable(_external(sys.argv[2], json.loads(sys.argv[3]), float(sys.argv[4]),
                                             progress=lambda msg: print(msg, file=sys.stderr)))))
    else:
        print("usage: python -m jsoft.bench external MODULE KWARGS_JSON TARGET", file=sys.stderr)
        sys.exit(2)
