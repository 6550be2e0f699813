"""Inference speed: one streaming avatar split like the paper, its variants, many avatars, the limits.

The one-avatar frame is `jsoft.stream_step` (pose encoder, causal descriptor, GRU regressor, decoder)
jitted as one call; its parts are timed each as its own call. Variants answer one question each: the
params baked into the executable, the carry donated, dispatch overlapping computation, bfloat16 and
float16 decoder weights, the decoder not folded (`jsoft.for_inference`), the baked frame as an AOT-compiled
object called directly, the decoder with the columns of vertices that never move pruned. The same frame
outside JAX (`peer`): onnxruntime with 1 and 2 threads, a PyTorch-eager twin, as ratios. Many avatars: `jsoft.apply`
on (N, T, D) and whole streaming frames. The limits say what bounds the frame: the dispatch floor,
passing the param tree, the weights one frame reads, the decoder's last layer, one large call.
"""
from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import jsoft
from jsoft.bench.machine import memory_bandwidth_gb_per_s, peak_rss_mb
from jsoft.bench.model import frame_inputs
from jsoft.bench.peer import peer_thunks
from jsoft.bench.targets import PAPER_MS, TARGETS, target
from jsoft.bench.timing import blocking, compile_fn, interleaved, streaming, time_with_faults
from jsoft.models import pose_ae, regressor, soft_ae

# glibc serves allocations above its mmap threshold (at most 32 MB on 64-bit) with fresh pages that the
# kernel zero-fills on first touch, on every call. Outputs are kept below it per call so that batched
# throughput measures the model, not page faults (the `large_call` measurement shows the difference).
FRAMES_PER_CALL = 512  # 512 x 3436 x 3 x 4 B = 21 MB of offsets per call at the default body


def pruned_decoder(sp: dict, tol: float = 1e-7):
    """(decode(z) (L,) -> (V, 3) with the columns of vertices that never move dropped, fraction dropped).

    A vertex never moves when its folded weight rows (all but the bias row) are below `tol` (metres per
    unit of the last hidden layer): its offset is the constant bias; the matmul reads only the other
    columns and adds them into it. The hidden layers are `soft_ae.decoder_features`.
    """
    folded = soft_ae.for_inference(sp)
    w = np.asarray(soft_ae.last_layer(folded))
    moves = np.repeat(np.abs(w[:-1].reshape(w.shape[0] - 1, -1, 3)).max((0, 2)) > tol, 3)
    cols, w_kept, bias = jnp.asarray(np.flatnonzero(moves)), jnp.asarray(w[:-1][:, moves]), jnp.asarray(w[-1])

    def decode(z):
        h = soft_ae.decoder_features(folded, z)
        return bias.at[cols].add(h @ w_kept).reshape(-1, 3)

    return decode, float(1.0 - moves.mean())


def bench_inference(params: dict, *, rounds: int = 30, avatars=(1, 16, 256), frames_per_call: int = FRAMES_PER_CALL,
                    variants: bool = True, progress: Callable[[str], None] = print) -> dict:
    """Per-frame latency of one avatar (split like the paper), variants, batched frames/s, memory, limits.

    All alternatives of one question are timed together by `interleaved` (rounds x 10 calls each), so
    their ratios hold even while other processes load the machine.
    """
    # What a user runs: the decoder folded for inference (`jsoft.for_inference`); `raw` is the file's tree.
    raw, params = params, jsoft.for_inference(params)
    out: dict[str, Any] = {}
    theta, trans, beta, gamma = frame_inputs(params, None)
    h0 = jsoft.init_state(params)
    sp = params["soft_ae"]
    carry = jsoft.stream_init(params)

    # What is timed, compiled first (compile times and XLA's buffer sizes are reported too).
    enc, enc_s, enc_xla = compile_fn(pose_ae.encode_pose, params["pose_ae"], theta)
    reg, reg_s, reg_xla = compile_fn(regressor.step, params["regressor"], h0, gamma, beta)
    z = reg(params["regressor"], h0, gamma, beta)[1]
    dec, dec_s, dec_xla = compile_fn(soft_ae.decode, sp, z)
    api, api_s, step_xla = compile_fn(jsoft.step, params, h0, gamma, beta)
    frame, frame_s, frame_xla = compile_fn(jsoft.stream_step, params, carry, theta, trans, beta)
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
        baked = jsoft.compile_stream(params)
        donated = jsoft.compile_stream(params, donate_carry=True)
        thunks["baked_params"] = streaming(lambda c: baked(c, theta, trans, beta), carry)
        thunks["baked_params_donated_carry"] = streaming(lambda c: donated(c, theta, trans, beta), jsoft.stream_init(params))
        # Waiting only every 10th frame: dispatch of frame t+1 overlaps the computation of frame t.
        thunks["whole_frame_async"] = streaming(lambda c: frame(params, c, theta, trans, beta), carry, block_every=10)
        for name in ("bfloat16", "float16"):
            low = soft_ae.for_inference(raw["soft_ae"], jnp.dtype(name))
            thunks[f"decoder_{name}"] = blocking(jax.jit(soft_ae.decode), low, z)
            f_low = jsoft.compile_stream({**params, "soft_ae": low})
            thunks[f"baked_params_{name}"] = streaming(lambda c, f=f_low: f(c, theta, trans, beta), carry)
        # The trained tree as saved (scale, bias and mean applied after the big matmul).
        thunks["decoder_unfolded"] = blocking(jax.jit(soft_ae.decode), raw["soft_ae"], z)
        f_raw = jax.jit(jsoft.stream_step)
        thunks["whole_frame_unfolded"] = streaming(lambda c: f_raw(raw, c, theta, trans, beta), carry)
        # The baked frame compiled ahead of time and called as an object: no jit cache lookup per call.
        aot = jsoft.compile_stream(params).lower(carry, theta, trans, beta).compile()
        thunks["compiled_object"] = streaming(lambda c: aot(c, theta, trans, beta), carry)
        pruned, pruned_fraction = pruned_decoder(raw["soft_ae"])
        thunks["decoder_pruned"] = blocking(jax.jit(pruned), z)
        thunks["decoder_baked"] = blocking(jax.jit(lambda z: soft_ae.decode(sp, z)), z)  # pruned's like for like
        pruned_mm = 1e3 * float(jnp.max(jnp.abs(jax.jit(pruned)(z) - dec(sp, z))))
    # The same frame outside JAX, interleaved with it: onnxruntime (1, 2 threads), PyTorch eager.
    peers, peer_skipped = peer_thunks(raw, {"theta": np.asarray(theta), "trans": np.asarray(trans),
                                            "beta": np.asarray(beta)}, progress)
    thunks.update(peers)
    progress(f"  compiled (whole frame {frame_s:.1f} s); timing {len(thunks)} calls interleaved, {rounds} rounds")
    t = interleaved(thunks, rounds=rounds, calls=10, baseline="whole_frame")
    progress(f"  parts: encoder {t['pose_encoder']['median_ms']:.3f} ms, regressor {t['regressor']['median_ms']:.3f} ms,"
             f" decoder {t['decoder']['median_ms']:.3f} ms; jsoft.step {t['jsoft_step']['median_ms']:.3f} ms; whole "
             f"frame {t['whole_frame']['median_ms']:.3f} ms (min {t['whole_frame']['min_ms']:.3f}, CPU "
             f"{t['whole_frame']['cpu_ms']:.3f})")
    if peers:
        progress("  outside JAX, ratio to the whole frame: " + ", ".join(f"{k} {t[k]['median_ms']:.3f} ms x{t[k]['ratio']:.2f}"
                                                                        for k in peers))
    if variants:
        line = ", ".join(f"{k} x{v['ratio']:.2f}" for k, v in t.items()
                         if k.startswith(("baked", "whole_frame_", "compiled_object", "decoder_pruned")))
        progress(f"  variants vs whole frame: {line}")

    whole = t["whole_frame"]
    best_name, best = "whole_frame", whole
    for name, v in t.items():
        if name.startswith(("baked_params", "compiled_object")) and not name.endswith(("float16", "bfloat16")) \
                and v["median_ms"] < best["median_ms"]:
            best_name, best = name, v
    step = target(whole["median_ms"], TARGETS["step_ms"], "lower", "ms")
    step.update({"min_ms": whole["min_ms"], "cpu_ms": whole["cpu_ms"],
                 "pose_encoder_ms": t["pose_encoder"]["median_ms"], "regressor_ms": t["regressor"]["median_ms"],
                 "decoder_ms": t["decoder"]["median_ms"], "jsoft_step_ms": t["jsoft_step"]["median_ms"],
                 "measured": "jsoft.stream_step (pose encoder + causal descriptor + jsoft.step) jitted as one call, "
                             "params as an argument, float32, waiting for every frame",
                 "best_float32_variant": {"name": best_name, "ms": best["median_ms"], "min_ms": best["min_ms"],
                                          "cpu_ms": best["cpu_ms"], "met": bool(best["median_ms"] <= TARGETS["step_ms"])},
                 "paper_gtx1080_ms": PAPER_MS})
    out["step_ms"] = step
    for name, keys in (("onnx", ("onnx_1_thread", "onnx_2_threads")), ("torch", ("torch_eager",))):
        got = [k for k in keys if k in t]
        out[name] = {"step_ms": t[got[0]]["median_ms"] if got else None,
                     "status": "measured" if got else peer_skipped.get(name, "skipped"),
                     **{k: {"ms": t[k]["median_ms"], "min_ms": t[k]["min_ms"], "ratio_to_jsoft": t[k]["ratio"],
                            "ratio_to_best_jsoft": t[k]["ratio"] / t[best_name]["ratio"]} for k in got}}
    if variants:
        out["pruning"] = {"fraction_of_vertices": pruned_fraction, "max_offset_difference_mm": pruned_mm,
                          "decoder_ms": t["decoder_pruned"]["median_ms"],
                          "unpruned_decoder_ms": t["decoder_baked"]["median_ms"],
                          "ratio": t["decoder_pruned"]["ratio"] / t["decoder_baked"]["ratio"],
                          "tol_m": 1e-7, "note": "columns whose folded weights (bias row aside) are below tol"}
    out["timings"] = t
    out["compile_s"] = {"pose_encoder": enc_s, "regressor": reg_s, "decoder": dec_s, "jsoft_step": api_s,
                        "whole_frame": frame_s}

    # Many avatars: jsoft.apply on (N, T, D) (gamma given: no pose encoder), and whole streaming frames.
    fps_map, detail, apply_xla = {}, {}, {}
    for n in avatars:
        t_len = max(1, frames_per_call // n)
        th_n, tr_n, beta_n, _ = frame_inputs(params, n, seed=n)
        g_n = jnp.asarray(np.random.default_rng(n).normal(size=(n, t_len, gamma.shape[-1])), jnp.float32)
        app, app_s, apply_xla[str(n)] = compile_fn(jsoft.apply, params, g_n, beta_n)
        fr_n = jsoft.compile_stream(params)
        th = {"apply": blocking(app, params, g_n, beta_n, frames=n * t_len),
              "stream_frame": streaming(fr_n, jsoft.stream_init(params, (n,)), th_n, tr_n, beta_n, frames=n)}
        if variants:
            p16 = jsoft.for_inference(raw, jnp.bfloat16)
            th["apply_bfloat16"] = blocking(jax.jit(jsoft.apply), p16, g_n, beta_n, frames=n * t_len)
            f16 = jsoft.compile_stream(p16)
            th["stream_frame_bfloat16"] = streaming(f16, jsoft.stream_init(params, (n,)), th_n, tr_n, beta_n, frames=n)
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
    w = soft_ae.last_layer(params["soft_ae"])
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
    # What the compiled frame reads per call: jit drops unused arguments, so XLA's argument buffers are the
    # weights the frame uses (pose encoder, regressor, decoder), the carry and the frame's inputs.
    frame_mb = frame_xla.get("argument_mb", float("nan"))
    bandwidth = memory_bandwidth_gb_per_s()
    out["limits"] = {
        "memory_gb_per_s": bandwidth,
        "frame_weights_ms_at_memory_bandwidth": frame_mb / bandwidth["median"],
        "dispatch_floor_ms": t["empty_call"]["median_ms"],
        "param_tree_argument_ms": t["param_tree_call"]["median_ms"] - t["empty_call"]["median_ms"],
        "param_leaves": len(jax.tree_util.tree_leaves(params)),
        "frame_weights": {"mb": frame_mb, "gb_per_s": frame_mb / whole["median_ms"],
                          "gb_per_s_best": frame_mb / whole["min_ms"],
                          "note": "XLA's argument buffers of the compiled whole frame (the weights it uses, the "
                                  "carry, the frame's inputs): one avatar streams them all from cache or memory "
                                  "every frame"},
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
    progress(f"  memory bandwidth {bandwidth['median']:.1f} GB/s (best {bandwidth['best']:.1f}): the frame's "
             f"{frame_mb:.1f} MB of weights take {lim['frame_weights_ms_at_memory_bandwidth']:.3f} ms from memory")
    progress(f"  limits: empty call {lim['dispatch_floor_ms'] * 1e3:.0f} us, param tree +"
             f"{lim['param_tree_argument_ms'] * 1e3:.0f} us; frame reads {frame_mb:.1f} MB of weights "
             f"({lim['frame_weights']['gb_per_s']:.1f} GB/s); decoder matvec {lim['decoder_matvec']['gb_per_s']:.1f} GB/s; "
             f"batched decoder {lim['decoder_batched']['gflop_per_s']:.0f} GFLOP/s; one {large['output_mb']:.0f} MB call "
             f"{large['wall_ms']:.0f} ms (user {large['user_ms']:.0f}, sys {large['sys_ms']:.0f}, "
             f"{large['page_faults']} page faults)")
    return out
