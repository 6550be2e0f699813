"""XLA CPU option sets compared for inference, compiled side by side and timed interleaved."""
from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

import jsoft
from jsoft.bench.inference import FRAMES_PER_CALL
from jsoft.bench.model import frame_inputs
from jsoft.bench.timing import blocking, interleaved, streaming
from jsoft.models import soft_ae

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


def bench_flags(params: dict, flag_sets: dict[str, dict] | None = None, *, rounds: int = 20, avatars: int = 256,
                progress: Callable[[str], None] = print) -> dict:
    """The same calls compiled with each set of XLA CPU options, timed interleaved in this process.

    Options go through `compile(compiler_options=...)` (the per-executable form of XLA_FLAGS), so all
    sets are compared under the same load. Timed: the whole one-avatar frame, the decoder for one frame,
    and `apply` for `avatars` avatars with float32 and bfloat16 decoder weights. Returns
    {"sets": {name: options}, "frame": {...}, "decoder": {...}, "apply": {...}, "apply_bfloat16": {...}}
    where each entry maps a set to `summarize` + "ratio" against "default".
    """
    raw, params = params, jsoft.for_inference(params)
    flag_sets = FLAG_SETS if flag_sets is None else flag_sets
    theta, trans, beta, gamma = frame_inputs(params, None)
    carry = jsoft.stream_init(params)
    z = jnp.zeros((soft_ae.latent_size(params["soft_ae"]),), jnp.float32)
    p16 = jsoft.for_inference(raw, jnp.bfloat16)
    t_len = max(1, FRAMES_PER_CALL // avatars)
    _, _, beta_n, _ = frame_inputs(params, avatars, seed=avatars)
    g_n = jnp.zeros((avatars, t_len, gamma.shape[-1]), jnp.float32)
    cases = {"frame": {}, "decoder": {}, "apply": {}, "apply_bfloat16": {}}
    errors = {}
    for name, opts in flag_sets.items():
        try:
            fr = jax.jit(jsoft.stream_step).lower(params, carry, theta, trans, beta).compile(compiler_options=opts)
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
        progress(f"  flags: compiled {name}")
    out: dict[str, Any] = {"sets": flag_sets, "errors": errors, "avatars": avatars, "frames_per_call": t_len}
    if "default" not in cases["frame"]:
        return out
    for case, thunks in cases.items():
        one = case in ("frame", "decoder")
        out[case] = interleaved(thunks, rounds=rounds if one else max(5, rounds // 3), calls=10 if one else 2,
                                baseline="default")
        progress(f"  flags, {case}: " + ", ".join(f"{k} x{v['ratio']:.2f}" for k, v in out[case].items()))
    return out
