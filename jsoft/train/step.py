"""The jit-compiled train step built from a loss, batches of arrays, and their placement on a device mesh."""
from __future__ import annotations

from typing import Any, Callable, Iterable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jsoft import distributed
from jsoft.errors import ConfigError
from jsoft.train.config import TrainConfig

LossFn = Callable[[Any, Any, jax.Array], "tuple[jax.Array, dict[str, jax.Array]]"]


# ---------------------------------------------------------------------------------------------
# the step

def _all_finite(tree: Any) -> jax.Array:
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree)
              if jnp.issubdtype(jnp.result_type(x), jnp.inexact)]
    return jnp.stack(leaves).all() if leaves else jnp.asarray(True)


def _make_step(loss_fn: LossFn, optimizer: optax.GradientTransformation, mesh=None) -> Callable:
    """The jit-compiled update: (params, opt_state, batch, base_key, step) -> outputs.

    Returns (params', opt_state', loss, aux, ok, grad_finite_per_leaf, grad_norm). `ok` is False when
    the loss, a term or a gradient is non-finite; the caller then keeps the old params. With a
    multi-device `mesh` every output is replicated (the batch comes in sharded, see `place`): the
    compiler then reduces the gradients over the batch shards before the update.
    """
    def step(params, opt_state, batch, base_key, i):
        key = jax.random.fold_in(base_key, i)
        (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, batch, key)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        leaf_ok = jax.tree_util.tree_map(lambda g: jnp.all(jnp.isfinite(g)), grads)
        ok = jnp.isfinite(loss) & _all_finite(aux) & _all_finite(grads)
        return params, opt_state, loss, aux, ok, leaf_ok, optax.tree.norm(grads)

    if distributed.is_sharded(mesh):
        return jax.jit(step, out_shardings=distributed.replicated(mesh))
    return jax.jit(step)


_STEP_CACHE: dict = {}  # (loss_fn, optimiser settings, run length) -> compiled step; few entries
_OPT_FIELDS = ("learning_rate", "schedule", "warmup_steps", "decay_steps", "final_lr_scale", "clip_norm",
               "weight_decay", "b1", "b2", "eps", "lr_scales")


def get_step(loss_fn: LossFn, config: TrainConfig, total: int | None, optimizer, mesh=None) -> Callable:
    """The compiled step for this loss and optimiser, reused across `fit` calls (no recompiles when a
    stage trains several models with one loss function, or a run is resumed in the same process)."""
    mesh = mesh if distributed.is_sharded(mesh) else None
    try:
        spans_run = config.schedule != "constant" and config.decay_steps is None
        key = (loss_fn, tuple(getattr(config, f) for f in _OPT_FIELDS), total if spans_run else None)
        key = key if mesh is None else key + (mesh,)  # the one-device key stays what it was
        hash(key)
    except TypeError:
        return _make_step(loss_fn, optimizer, mesh)
    if key not in _STEP_CACHE:
        if len(_STEP_CACHE) >= 8:
            _STEP_CACHE.pop(next(iter(_STEP_CACHE)))
        _STEP_CACHE[key] = _make_step(loss_fn, optimizer, mesh)
    return _STEP_CACHE[key]


def place(batch: Any, mesh=None) -> Any:
    """Move one batch onto the device(s) the step runs on.

    The single entry point of data into the step: one device takes the batch whole; a multi-device
    mesh gets every leaf split along its sample axis over "data" (the size must divide evenly).
    """
    if distributed.is_sharded(mesh):
        return distributed.shard_batch(batch, mesh)
    return jax.device_put(batch)


# ---------------------------------------------------------------------------------------------
# data

def dataset_size(data: Any) -> int:
    leaves = jax.tree_util.tree_leaves(data)
    if not leaves:
        raise ConfigError(None, "the training dataset is empty", "a pytree of arrays with a leading sample axis")
    sizes = {np.shape(x)[0] if np.ndim(x) else None for x in leaves}
    if len(sizes) != 1 or None in sizes:
        raise ConfigError(None, f"dataset arrays have different leading sizes {sorted(map(str, sizes))}",
                          "one sample axis of the same length on every array")
    return sizes.pop()


def array_batches(data: Any, n: int, config: TrainConfig, key: jax.Array) -> Iterable[Any]:
    """The batches of one epoch of an array dataset, in the order fixed by `key`."""
    order = np.asarray(jax.random.permutation(key, n)) if config.shuffle else np.arange(n)
    bs = config.batch_size
    stop = (n // bs) * bs if config.drop_last else n
    for start in range(0, stop, bs):
        idx = order[start:start + bs]
        yield jax.tree_util.tree_map(lambda a: a[idx], data)


def batch_size_of(batch: Any) -> int:
    leaves = jax.tree_util.tree_leaves(batch)
    return int(np.shape(leaves[0])[0]) if leaves and np.ndim(leaves[0]) else 1
