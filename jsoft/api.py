"""The small public surface: descriptor, apply, step, stream_step, animate, for_inference, save, load, and
the sizes a caller needs (num_betas, num_vertices).

A trained model is one plain param tree,
    {"pose_ae": E_pose/E_mesh/D_mesh params (absent for the raw-theta ablation),
     "regressor": GRU regressor params (normalisation statistics inside),
     "soft_ae": E_soft/D_soft params},
and a small metadata dict (fps the model was trained at, sizes, provenance) saved beside it by `save`.
Everything `apply` needs is in the params, so JAX users can compose `jsoft.apply(params, gamma, beta)`
inside their own jitted code.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jsoft import checkpoint
from jsoft.body import Body, skin
from jsoft.errors import InputError
from jsoft.models import descriptor as _descriptor
from jsoft.models import regressor, soft_ae

MODEL_FORMAT = "jsoft-model-1"
MODEL_FPS = 60.0


def descriptor(params, theta, trans, fps: float = MODEL_FPS):
    """Motion descriptor gamma (..., T, D) of theta (..., T, K, 3), trans (..., T, 3) metres at `fps`.

    Uses the model's pose encoder (or the raw pose feature when the model has none: the ablation).
    The model runs at 60 fps: resample other rates first (`jsoft.motion.resample`).
    """
    pose = params.get("pose_ae")
    return _descriptor.descriptor(pose, theta, trans, fps, raw_theta=pose is None)


def apply(params, gamma, beta):
    """Soft-tissue offsets (..., T, V, 3) in rest space for gamma (..., T, D) and beta (..., B).

    GRU state zero at t = 0; leading dims are avatars and broadcast between gamma and beta.
    """
    z, _ = regressor.apply(params["regressor"], gamma, beta)
    return soft_ae.decode(params["soft_ae"], z)


def for_inference(params, dtype=jnp.float32):
    """The model with its decoder folded for inference (`soft_ae.for_inference`): same offsets, faster.

    `apply`, `step` and `animate` accept either form; training code needs the unfolded params.
    """
    return {**params, "soft_ae": soft_ae.for_inference(params["soft_ae"], dtype)}


def num_betas(params) -> int:
    """How many shape parameters the model reads: a longer beta is cut to its first num_betas entries."""
    return regressor.num_betas(params["regressor"])


def num_vertices(params) -> int:
    """V of the offsets (..., V, 3) the model returns."""
    return soft_ae.num_vertices(params["soft_ae"])


def init_state(params, batch_shape=()):
    """Zero GRU state (*batch_shape, H) for `step`: the start of a sequence."""
    return jnp.zeros(tuple(batch_shape) + (regressor.state_size(params["regressor"]),), jnp.float32)


def step(params, state, gamma_t, beta):
    """Streaming form of `apply`: (state (..., H), gamma_t (..., D), beta (..., B)) -> (state, offsets (..., V, 3)).

    Starting from `init_state` and feeding gamma frame by frame gives the same numbers as `apply`.
    """
    state, z = regressor.step(params["regressor"], state, gamma_t, beta)
    return state, soft_ae.decode(params["soft_ae"], z)


def stream_init(params, batch_shape=()):
    """Carry (a dict of arrays with leading dims batch_shape) of `stream_step` before a sequence's first frame."""
    pose_size = _descriptor.pose_size(regressor.gamma_size(params["regressor"]))
    return {"state": init_state(params, batch_shape), "motion": _descriptor.causal_init(pose_size, batch_shape)}


def stream_step(params, carry, theta_t, trans_t, beta, fps: float = MODEL_FPS):
    """Streaming from poses: carry, theta_t (..., K, 3), trans_t (..., 3) m, beta (..., B) -> (carry, offsets (..., V, 3)).

    The causal descriptor (`jsoft.models.descriptor.causal_step`, which sees no future frame) then `step`.
    Its derivative terms are backward differences where `descriptor` takes central ones, so the offsets
    differ from `apply(params, descriptor(...), beta)` (the terms and frames: `causal_step`); `apply` on
    the causal descriptors gives the same numbers.
    """
    pose = params.get("pose_ae")
    motion, gamma = _descriptor.causal_step(pose, carry["motion"], theta_t, trans_t, fps, raw_theta=pose is None)
    state, offsets = step(params, carry["state"], gamma, beta)
    return {"state": state, "motion": motion}, offsets


def compile_stream(params, fps: float = MODEL_FPS, *, donate_carry: bool = False):
    """`stream_step` jitted with the weights inside the executable: frame(carry, theta_t, trans_t, beta) ->
    (carry, offsets_t), the same numbers as `stream_step(params, ...)`.

    For a game loop: the ~80-leaf param tree is not flattened and checked on every call, which on a CPU
    is about half the time of one avatar's frame (docs/measurements/bench.md). Pass `for_inference(params)`
    for the folded decoder. `donate_carry` lets XLA reuse the carry's buffers (do not read a carry after
    passing it in). Compiles on the first call for each input shape.
    """
    def frame(carry, theta_t, trans_t, beta):
        return stream_step(params, carry, theta_t, trans_t, beta, fps)

    return jax.jit(frame, donate_argnums=(0,) if donate_carry else ())


def animate(params, body: Body, beta, theta, trans, fps: float = MODEL_FPS):
    """Posed vertices (T, V, 3) with soft tissue: skin(body, beta, theta, trans, apply(...)).

    theta (T, K, 3), trans (T, 3) at `fps`; other rates are resampled to the model's 60 fps and the
    offsets interpolated back to the input frame times.
    """
    theta = jnp.asarray(theta, jnp.float32)
    trans = jnp.asarray(trans, jnp.float32)
    beta = jnp.asarray(beta, jnp.float32)
    if abs(float(fps) - MODEL_FPS) > 1e-6:
        from jsoft.motion import resample

        th60, tr60 = resample(theta, trans, fps, MODEL_FPS)
        off60 = apply(params, descriptor(params, th60, tr60, MODEL_FPS), beta)
        t_in = np.arange(theta.shape[0]) / float(fps)
        t60 = np.arange(off60.shape[0]) / MODEL_FPS
        idx = np.clip(np.searchsorted(t60, t_in, side="right") - 1, 0, len(t60) - 1)
        nxt = np.minimum(idx + 1, len(t60) - 1)
        w = np.clip((t_in - t60[idx]) * MODEL_FPS, 0.0, 1.0)[:, None, None]
        offsets = off60[idx] * (1 - w) + off60[nxt] * w
    else:
        offsets = apply(params, descriptor(params, theta, trans, fps), beta)
    return skin(body, beta, theta, trans, offsets)


def save(path, params, meta=None) -> None:
    """Write a model (or any param tree) as msgpack with its metadata, atomically."""
    meta = dict(meta or {})
    meta.setdefault("format", MODEL_FORMAT)
    checkpoint.save(path, jax.tree_util.tree_map(np.asarray, params), meta)


def load(path):
    """Read a model written by `save`: (params, meta). Params come back as jax arrays."""
    params, meta = checkpoint.load(path)
    if meta.get("format") == MODEL_FORMAT:
        for key in ("regressor", "soft_ae"):
            if key not in params:
                raise InputError(path, f"model file has no '{key}' params", "a model.msgpack written by `regress`")
    _check_finite_params(params, path)
    return jax.tree_util.tree_map(jnp.asarray, params), meta


def _check_finite_params(params, path) -> None:
    """Training stops at the first non-finite step and never saves it, so a NaN in a saved model means
    the file came from elsewhere or was edited: say so at load time, not as NaN offsets much later."""
    for key_path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        a = np.asarray(leaf)
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            raise InputError(path, f"parameter {jax.tree_util.keystr(key_path)} holds non-finite values",
                             "finite parameters (a model saved by a finished training run)")
