"""Body-model speed: `skin` and `unskin` for one frame and for a batch of frames."""
from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jsoft.bench.timing import blocking, interleaved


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
