"""One generic training loop for every stage (ae, pose, regress).

    result = fit(loss_fn, params, data, TrainConfig(epochs=10, batch_size=256, learning_rate=1e-4),
                 ckpt_dir=run / "logs" / "ae_ckpt", validate=val_fn)
    params, history = result

`loss_fn(params, batch, key) -> (loss, aux)` is the user's pure loss; `aux` is a dict of scalar loss
terms (recorded per step, and named when one turns non-finite). The loop builds one jit-compiled
step from it (value_and_grad + optax Adam), feeds it batches and takes care of checkpoints,
resume, validation, progress and numerical guards.

Determinism: the data order of epoch e is a pure function of (seed, e) and the step key of step s of
(seed, s), so a run resumed from any checkpoint ends with the same parameters as an uninterrupted
one, and the same seed gives the same numbers.

Data parallel: `fit(..., mesh=jsoft.distributed.data_mesh(n))` splits every batch over the mesh's
"data" axis in `_place` and replicates params and optimiser state; the step is the same function, jit
with replicated outputs, so the compiler inserts the gradient all-reduce. The numbers are those of
one device up to float summation order (the batch mean is reduced in pieces). Without a mesh (or with
one device) nothing of this runs: the one-device path is unchanged. With several processes
(`jsoft.distributed.initialize`) every process runs the same loop on the same seed-determined batches,
holds only its devices' shards, and only process 0 writes checkpoints.
"""
from __future__ import annotations

import math
import os
import re
import time
import warnings
from itertools import islice
from typing import Any, Callable, Iterable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jsoft import checkpoint, distributed
from jsoft.progress import progress_bar
from jsoft.errors import ConfigError, InputError, NumericalError

LossFn = Callable[[Any, Any, jax.Array], "tuple[jax.Array, dict[str, jax.Array]]"]
_SCHEDULES = ("constant", "cosine", "linear", "exponential")
_CKPT_RE = re.compile(r"^step_(\d+)\.msgpack$")
# What `files.write_bytes` names its temp file while writing step_N.msgpack (see _remove_stale_temps).
_TEMP_RE = re.compile(r"^\.step_\d+\.msgpack\..+\.tmp$")


class TrainConfig(NamedTuple):
    """Hyper-parameters of a training run (hashable; stored in every checkpoint's meta).

    schedule: "constant" | "cosine" | "linear" | "exponential", after `warmup_steps` of linear
    warm-up from 0. cosine and linear end at learning_rate * final_lr_scale after `decay_steps`
    (default: all steps of the run); exponential multiplies the rate by final_lr_scale every
    `decay_steps`. clip_norm clips the global gradient norm; weight_decay > 0 switches to AdamW.
    checkpoint_every / validate_every are in steps (0 = only at the end).
    """

    epochs: int = 1
    batch_size: int = 32
    learning_rate: float = 1e-3
    schedule: str = "constant"
    warmup_steps: int = 0
    decay_steps: int | None = None
    final_lr_scale: float = 0.0
    clip_norm: float | None = None
    weight_decay: float = 0.0
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    seed: int = 0
    shuffle: bool = True
    drop_last: bool = True
    checkpoint_every: int = 1000
    keep_checkpoints: int = 2
    validate_every: int = 0


# Fields that may change between a run and its resumption without changing its numbers.
_RESUME_FREE = {"epochs", "checkpoint_every", "keep_checkpoints", "validate_every"}


def check_config(config: TrainConfig, where: str | None = None) -> None:
    """Raise ConfigError naming the first field with a wrong type or an impossible value."""
    def bad(field, why, expected):
        raise ConfigError(where, f"training.{field} = {getattr(config, field)!r} {why}", expected)

    for field in ("epochs", "batch_size", "warmup_steps", "seed", "checkpoint_every", "keep_checkpoints",
                  "validate_every"):
        v = getattr(config, field)
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            bad(field, f"is a {type(v).__name__}", "an integer")
    for field in ("learning_rate", "final_lr_scale", "weight_decay", "b1", "b2", "eps"):
        v = getattr(config, field)
        if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
            hint = " (YAML reads 1e-3 as a string; write 1.0e-3)" if isinstance(v, str) else ""
            bad(field, f"is a {type(v).__name__}{hint}", "a number")
    for field in ("shuffle", "drop_last"):
        if not isinstance(getattr(config, field), bool):
            bad(field, "is not a boolean", "true or false")
    if config.epochs < 0:
        bad("epochs", "is negative", "epochs >= 0")
    if config.batch_size < 1:
        bad("batch_size", "is not positive", "batch_size >= 1")
    if not config.learning_rate > 0:
        bad("learning_rate", "is not positive", "learning_rate > 0")
    if config.schedule not in _SCHEDULES:
        bad("schedule", "is unknown", "one of " + ", ".join(_SCHEDULES))
    if config.warmup_steps < 0:
        bad("warmup_steps", "is negative", ">= 0")
    if config.decay_steps is not None and (not isinstance(config.decay_steps, (int, np.integer))
                                           or config.decay_steps < 1):
        bad("decay_steps", "is not a positive integer", "null or an integer >= 1")
    if config.clip_norm is not None and (isinstance(config.clip_norm, (bool, str)) or not config.clip_norm > 0):
        bad("clip_norm", "is not positive", "null or a number > 0")
    if config.weight_decay < 0 or config.final_lr_scale < 0:
        bad("weight_decay" if config.weight_decay < 0 else "final_lr_scale", "is negative", ">= 0")
    if not (0 <= config.b1 < 1 and 0 <= config.b2 < 1):
        bad("b1" if not 0 <= config.b1 < 1 else "b2", "is outside [0, 1)", "0 <= b < 1")
    if not config.eps > 0:
        bad("eps", "is not positive", "eps > 0")
    if config.checkpoint_every < 0 or config.validate_every < 0:
        bad("checkpoint_every" if config.checkpoint_every < 0 else "validate_every", "is negative", ">= 0")
    if config.keep_checkpoints < 1:
        bad("keep_checkpoints", "is less than 1", ">= 1")


class TrainResult(NamedTuple):
    """What `fit` returns: unpack as `params, history = fit(...)`."""

    params: Any
    history: dict


# ---------------------------------------------------------------------------------------------
# optimiser

def make_schedule(config: TrainConfig, total_steps: int | None) -> optax.Schedule:
    """The learning-rate schedule of `config` for a run of `total_steps` optimiser steps."""
    lr = float(config.learning_rate)
    decay = config.decay_steps
    if decay is None and config.schedule != "constant":
        if total_steps is None:
            raise ConfigError(None, f"training.schedule = {config.schedule!r} needs the run length",
                              "training.decay_steps, or steps_per_epoch for a batch function")
        decay = max(total_steps - config.warmup_steps, 1)
    if config.schedule == "constant":
        main = optax.constant_schedule(lr)
    elif config.schedule == "cosine":
        main = optax.cosine_decay_schedule(lr, decay, alpha=config.final_lr_scale)
    elif config.schedule == "linear":
        main = optax.linear_schedule(lr, lr * config.final_lr_scale, decay)
    else:
        main = optax.exponential_decay(lr, decay, config.final_lr_scale)
    if config.warmup_steps:
        return optax.join_schedules([optax.linear_schedule(0.0, lr, config.warmup_steps), main],
                                    [config.warmup_steps])
    return main


def make_optimizer(config: TrainConfig, total_steps: int | None = None) -> optax.GradientTransformation:
    """Adam (AdamW when weight_decay > 0) on the schedule, after optional global-norm clipping.

    Runs on the raveled parameter vector (`optax.flatten`); the state's arrays are flat too.
    """
    lr = make_schedule(config, total_steps)
    if config.weight_decay > 0:
        opt = optax.adamw(lr, config.b1, config.b2, config.eps, weight_decay=config.weight_decay)
    else:
        opt = optax.adam(lr, config.b1, config.b2, config.eps)
    if config.clip_norm is not None:
        opt = optax.chain(optax.clip_by_global_norm(float(config.clip_norm)), opt)
    # One flat vector instead of one small update per leaf: the same numbers (Adam is elementwise),
    # less compile time and a faster step for models made of many small layers (docs/measurements/models.md).
    return optax.flatten(opt)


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
    multi-device `mesh` every output is replicated (the batch comes in sharded, see `_place`): the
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
               "weight_decay", "b1", "b2", "eps")


def _get_step(loss_fn: LossFn, config: TrainConfig, total: int | None, optimizer, mesh=None) -> Callable:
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


def _place(batch: Any, mesh=None) -> Any:
    """Move one batch onto the device(s) the step runs on.

    The single entry point of data into the step: one device takes the batch whole; a multi-device
    mesh gets every leaf split along its sample axis over "data" (the size must divide evenly).
    """
    if distributed.is_sharded(mesh):
        return distributed.shard_batch(batch, mesh)
    return jax.device_put(batch)


# ---------------------------------------------------------------------------------------------
# data

def _dataset_size(data: Any) -> int:
    leaves = jax.tree_util.tree_leaves(data)
    if not leaves:
        raise ConfigError(None, "the training dataset is empty", "a pytree of arrays with a leading sample axis")
    sizes = {np.shape(x)[0] if np.ndim(x) else None for x in leaves}
    if len(sizes) != 1 or None in sizes:
        raise ConfigError(None, f"dataset arrays have different leading sizes {sorted(map(str, sizes))}",
                          "one sample axis of the same length on every array")
    return sizes.pop()


def _array_batches(data: Any, n: int, config: TrainConfig, key: jax.Array) -> Iterable[Any]:
    """The batches of one epoch of an array dataset, in the order fixed by `key`."""
    order = np.asarray(jax.random.permutation(key, n)) if config.shuffle else np.arange(n)
    bs = config.batch_size
    stop = (n // bs) * bs if config.drop_last else n
    for start in range(0, stop, bs):
        idx = order[start:start + bs]
        yield jax.tree_util.tree_map(lambda a: a[idx], data)


def _batch_size_of(batch: Any) -> int:
    leaves = jax.tree_util.tree_leaves(batch)
    return int(np.shape(leaves[0])[0]) if leaves and np.ndim(leaves[0]) else 1


# ---------------------------------------------------------------------------------------------
# checkpoints

def checkpoint_path(ckpt_dir: str | os.PathLike, step: int) -> str:
    """Where `fit` writes the checkpoint of `step` inside `ckpt_dir`."""
    return os.path.join(os.fspath(ckpt_dir), f"step_{step:09d}.msgpack")


def list_checkpoints(ckpt_dir: str | os.PathLike) -> list[tuple[int, str]]:
    """(step, path) of the training checkpoints in `ckpt_dir`, newest first."""
    try:
        names = os.listdir(ckpt_dir)
    except FileNotFoundError:
        return []
    found = [(int(m.group(1)), os.path.join(ckpt_dir, name)) for name in names if (m := _CKPT_RE.match(name))]
    return sorted(found, reverse=True)


def load_latest(ckpt_dir: str | os.PathLike) -> tuple[dict, dict, str] | None:
    """(tree, meta, path) of the newest readable checkpoint in `ckpt_dir`, or None if there is none.

    An unreadable newest file (it should not happen: writes are atomic) is skipped with a warning
    and the one before it is used.
    """
    for _, path in list_checkpoints(ckpt_dir):
        try:
            tree, meta = checkpoint.load(path)
        except InputError as err:
            warnings.warn(f"skipping unreadable checkpoint: {err}", stacklevel=2)
            continue
        if meta.get("kind") == "train_state":
            return tree, meta, path
    return None


def _remove_stale_temps(ckpt_dir: str | os.PathLike) -> None:
    """Delete half-written checkpoint temp files left by a run that was killed while saving.

    They are never read (the rename that would publish them never happened) but would pile up in the
    folder, one per kill. One run per checkpoint folder is the rule, so none can be in use now.
    """
    try:
        names = os.listdir(ckpt_dir)
    except FileNotFoundError:
        return
    for name in names:
        if _TEMP_RE.match(name):
            try:
                os.unlink(os.path.join(ckpt_dir, name))
            except FileNotFoundError:
                pass


def _discard_checkpoints(ckpt_dir: str | os.PathLike) -> None:
    """Delete the checkpoints of the run that `resume=False` is redoing.

    Left in place they would outrank the new run's checkpoints (rotation keeps the highest steps, so
    the new ones would be deleted as soon as written), and a later resume would silently continue the
    old run, trained on whatever data it had then.
    """
    for _, path in list_checkpoints(ckpt_dir):
        try:
            os.unlink(path)
        except FileNotFoundError:
            pass


def _flatten_state(opt_state: Any) -> dict:
    leaves = jax.tree_util.tree_leaves(opt_state)
    return {f"{i:05d}": leaf for i, leaf in enumerate(leaves)}


def _restore_state(template: Any, stored: dict, path: str) -> Any:
    leaves, treedef = jax.tree_util.tree_flatten(template)
    if len(stored) != len(leaves):
        raise InputError(path, f"optimiser state has {len(stored)} arrays, this optimiser {len(leaves)}",
                         "a checkpoint written with the same optimiser settings")
    out = []
    for i, leaf in enumerate(leaves):
        got = stored[f"{i:05d}"]
        if np.shape(got) != np.shape(leaf):
            raise InputError(path, f"optimiser state array {i} has shape {np.shape(got)}",
                             f"shape {np.shape(leaf)}")
        out.append(jnp.asarray(got, dtype=jnp.result_type(leaf)))
    return jax.tree_util.tree_unflatten(treedef, out)


def _check_params_match(params: Any, stored: Any, path: str) -> Any:
    """The stored params, checked to have the same tree and shapes as the model's fresh params."""
    ref, treedef = jax.tree_util.tree_flatten_with_path(params)
    got_leaves, got_def = jax.tree_util.tree_flatten(stored)
    if got_def != jax.tree_util.tree_structure(params):
        raise InputError(path, "checkpoint parameters have a different tree than the model",
                         "a checkpoint of the same model configuration")
    out = []
    for (kp, leaf), got in zip(ref, got_leaves):
        if np.shape(got) != np.shape(leaf) or _dtype(got) != _dtype(leaf):
            name = jax.tree_util.keystr(kp)
            raise InputError(path, f"parameter {name} is {_dtype(got)}{list(np.shape(got))}",
                             f"{_dtype(leaf)}{list(np.shape(leaf))}")
        out.append(jnp.asarray(got))
    return jax.tree_util.tree_unflatten(treedef, out)


def _dtype(x: Any) -> np.dtype:
    # x.dtype, not np.result_type(x): numpy deprecates reading a dtype off an array-like (JAX arrays).
    return np.dtype(x.dtype) if hasattr(x, "dtype") else np.asarray(x).dtype


def _check_resume_config(config: TrainConfig, stored: dict, path: str) -> None:
    diffs = [f"{k}={stored.get(k)!r} (now {v!r})" for k, v in config._asdict().items()
             if k not in _RESUME_FREE and stored.get(k) != v]
    moving = config.schedule != "constant" and config.decay_steps is None
    if moving and stored.get("epochs") != config.epochs:
        diffs.append(f"epochs={stored.get('epochs')!r} (now {config.epochs!r}; the {config.schedule} schedule "
                     "spans the whole run)")
    if diffs:
        raise ConfigError(path, "checkpoint was written with a different training config: " + ", ".join(diffs),
                          "the same config to resume, or a new checkpoint folder / resume=False")


# ---------------------------------------------------------------------------------------------
# the loop

class _History:
    """Per-step records, kept as lists and stored in checkpoints as arrays."""

    def __init__(self):
        self.loss: list[float] = []
        self.epoch: list[int] = []
        self.grad_norm: list[float] = []
        self.terms: dict[str, list[float]] = {}
        self.val: list[dict] = []

    def append(self, epoch: int, loss: float, terms: dict, grad_norm: float) -> None:
        self.loss.append(loss)
        self.epoch.append(epoch)
        self.grad_norm.append(grad_norm)
        for name, value in terms.items():
            self.terms.setdefault(name, []).append(value)

    def tree(self, steps: int) -> dict:
        return {"loss": np.asarray(self.loss[:steps], np.float32), "epoch": np.asarray(self.epoch[:steps], np.int32),
                "grad_norm": np.asarray(self.grad_norm[:steps], np.float32),
                "terms": {k: np.asarray(v[:steps], np.float32) for k, v in self.terms.items()}}

    @classmethod
    def from_tree(cls, tree: dict, val: list) -> "_History":
        h = cls()
        h.loss = [float(x) for x in tree["loss"]]
        h.epoch = [int(x) for x in tree["epoch"]]
        h.grad_norm = [float(x) for x in tree["grad_norm"]]
        h.terms = {k: [float(x) for x in v] for k, v in tree["terms"].items()}
        h.val = list(val)
        return h

    def epoch_loss(self) -> list[float]:
        sums: dict[int, list[float]] = {}
        for e, loss in zip(self.epoch, self.loss):
            sums.setdefault(e, []).append(loss)
        return [float(np.mean(sums[e])) for e in sorted(sums)]


def _as_float_dict(d: Any, what: str) -> dict[str, float]:
    if d is None:
        return {}
    if not isinstance(d, dict):
        raise ConfigError(None, f"{what} returned a {type(d).__name__}", "a dict of scalar terms")
    return {str(k): float(np.mean(np.asarray(v))) for k, v in d.items()}


def _numerical_error(step: int, epoch: int, loss: float, terms: dict, leaf_ok: Any, params: Any,
                     last_ckpt: str | None) -> NumericalError:
    bad_terms = [k for k, v in terms.items() if not math.isfinite(v)]
    if bad_terms:
        term = bad_terms[0]
        what = f"loss term {term!r} = {terms[term]}"
    elif not math.isfinite(loss):
        term, what = "loss", f"loss = {loss}"
    else:
        flags = jax.device_get(leaf_ok)
        bad = [jax.tree_util.keystr(kp) for kp, ok in jax.tree_util.tree_flatten_with_path(flags)[0] if not ok]
        term = "gradient"
        what = f"gradient of {', '.join(bad[:3]) or 'the parameters'}{' ...' if len(bad) > 3 else ''} (loss = {loss})"
    where = f"last good checkpoint {last_ckpt}" if last_ckpt else "no checkpoint was written yet"
    err = NumericalError(f"non-finite {what} at step {step} (epoch {epoch}); training stopped, {where}")
    err.step, err.term, err.checkpoint, err.params = step, term, last_ckpt, params
    return err


def fit(loss_fn: LossFn, params: Any, data: Any, config: TrainConfig = TrainConfig(), *,
        ckpt_dir: str | os.PathLike | None = None, resume: bool = True,
        validate: Callable[[Any], dict] | None = None,
        callback: Callable[[int, Any, dict], bool | None] | None = None,
        steps_per_epoch: int | None = None, stop_after: int | None = None,
        progress: bool | None = None, desc: str = "train", mesh=None) -> TrainResult:
    """Train `params` to minimise `loss_fn` with Adam; returns TrainResult(params, history).

    loss_fn(params, batch, key) -> (loss, aux): pure and jit-able; `key` is fresh every step (for
        dropout); `aux` a dict of scalar terms.
    params: the initial parameter pytree (the model's init); when resuming, the checkpoint's params
        replace it after a check that tree and shapes match.
    data: either a pytree of arrays with a common leading sample axis (shuffled per epoch by keys
        from `config.seed`, batched by `config.batch_size`), or a function `data(epoch, key)` that
        returns an iterable of batches; it must be a pure function of its arguments for resume and
        reproducibility to hold. `steps_per_epoch` tells the loop its length (for the progress bar
        and decaying schedules).
    ckpt_dir: folder of checkpoints (params, optimiser state, step, rng, history) written every
        `config.checkpoint_every` steps, at the end, on KeyboardInterrupt and when stopping early;
        with `resume` the newest one is loaded and training continues from its step (a finished
        run returns at once); with resume=False the folder's old checkpoints are deleted first.
    validate(params) -> dict of floats, called every `config.validate_every` steps and at the end.
    callback(step, params, record) after every step; returning True stops the run (checkpointed).
    stop_after: stop after this global step (checkpointed), e.g. to split a run in sessions.
    progress: progress on stderr; None = a live tqdm bar on a terminal, otherwise (a log file) a line every 30 s.
    mesh: a `jax.sharding.Mesh` with a "data" axis (`jsoft.distributed.data_mesh`): with more than one
        device, data-parallel training (batch_size a multiple of the device count; with several
        processes only process 0 writes checkpoints). None: one device.

    history: loss / epoch / grad_norm per step (index i = step i + 1), terms {name: per step},
    epoch_loss per epoch, val [{"step", ...}], step, steps_per_s and samples_per_s (this session,
    first compiled step excluded), compile_s, wall_s, resumed_from, stopped ("done", "stop_after",
    "callback").

    Raises NumericalError at the first non-finite loss, term or gradient, naming the step and the
    term; params are not updated by that step and no checkpoint is written for it.
    """
    t_start = time.perf_counter()
    check_config(config)
    sharded = distributed.is_sharded(mesh)
    if sharded:
        distributed.check_divisible(config.batch_size, mesh, "training.batch_size")
    # Several processes share one checkpoint folder: only process 0 writes or deletes in it.
    writer = ckpt_dir is not None and distributed.is_main()
    root = jax.random.key(config.seed)
    data_key, step_key = jax.random.split(root)

    if callable(data):
        n_samples = None
        spe = steps_per_epoch
        batches_of = lambda epoch: data(epoch, jax.random.fold_in(data_key, epoch))  # noqa: E731
    else:
        n_samples = _dataset_size(data)
        spe = n_samples // config.batch_size if config.drop_last else -(-n_samples // config.batch_size)
        if spe == 0:
            raise ConfigError(None, f"dataset has {n_samples} samples, fewer than training.batch_size = "
                              f"{config.batch_size}", "batch_size <= number of samples (or drop_last: false)")
        batches_of = lambda epoch: _array_batches(data, n_samples, config,  # noqa: E731
                                                  jax.random.fold_in(data_key, epoch))
    total = None if spe is None else spe * config.epochs
    optimizer = make_optimizer(config, total)
    opt_state = optimizer.init(params)

    step, epoch, in_epoch = 0, 0, 0
    history = _History()
    resumed_from = None
    last_ckpt = None
    if writer:
        _remove_stale_temps(ckpt_dir)
        if not resume:
            _discard_checkpoints(ckpt_dir)
    if ckpt_dir is not None:
        distributed.barrier("jsoft.train.fit:checkpoints")  # nobody reads a folder process 0 is clearing
    if ckpt_dir is not None and resume:
        found = load_latest(ckpt_dir)
        if found is not None:
            tree, meta, last_ckpt = found
            _check_resume_config(config, meta.get("config", {}), last_ckpt)
            params = _check_params_match(params, tree["params"], last_ckpt)
            opt_state = _restore_state(opt_state, tree["opt_state"], last_ckpt)
            step, epoch, in_epoch = int(meta["step"]), int(meta["epoch"]), int(meta["in_epoch"])
            history = _History.from_tree(tree["history"], meta.get("val", []))
            resumed_from = step
    if sharded:
        if not config.drop_last and n_samples is not None:
            distributed.check_divisible(n_samples % config.batch_size or config.batch_size, mesh,
                                        "the last batch (drop_last: false)")
        params, opt_state = distributed.replicate((params, opt_state), mesh)
        step_key = distributed.replicate(step_key, mesh)

    def save(stopped: str | None = None) -> None:
        nonlocal last_ckpt
        if not writer:
            return
        path = checkpoint_path(ckpt_dir, step)
        tree = {"params": params, "opt_state": _flatten_state(opt_state), "history": history.tree(step),
                "rng": np.asarray(jax.random.key_data(root))}
        meta = {"kind": "train_state", "step": step, "epoch": epoch, "in_epoch": in_epoch,
                "config": config._asdict(), "val": history.val, "stopped": stopped}
        checkpoint.save(path, jax.device_get(tree), meta)
        last_ckpt = path
        for _, old in list_checkpoints(ckpt_dir)[config.keep_checkpoints:]:
            try:
                os.unlink(old)
            except FileNotFoundError:
                pass

    def run_validation() -> None:
        if validate is not None and not (history.val and history.val[-1]["step"] == step):
            history.val.append({"step": step, **_as_float_dict(validate(params), "validate")})

    train_fn = _get_step(loss_fn, config, total, optimizer, mesh)
    bar = progress_bar(total, desc, initial=step, show=True if progress is None else progress)
    stopped = "done"
    session_steps, session_samples, step_time, compile_s = 0, 0, 0.0, 0.0
    try:
        while epoch < config.epochs and stopped == "done":
            for batch in islice(batches_of(epoch), in_epoch, None):
                if stop_after is not None and step >= stop_after:
                    stopped = "stop_after"
                    break
                t0 = time.perf_counter()
                i = distributed.replicate(np.int32(step), mesh) if sharded else jnp.int32(step)
                out = train_fn(params, opt_state, _place(batch, mesh), step_key, i)
                new_params, new_state, loss, aux, ok, leaf_ok, gnorm = out
                loss, aux, ok, gnorm = jax.device_get((loss, aux, ok, gnorm))
                dt = time.perf_counter() - t0
                terms = _as_float_dict(aux, "loss_fn aux")
                if not ok:
                    raise _numerical_error(step + 1, epoch, float(loss), terms, leaf_ok, params, last_ckpt)
                if session_steps == 0:
                    compile_s = dt
                else:
                    step_time += dt
                    session_samples += _batch_size_of(batch)
                session_steps += 1
                history.append(epoch, float(loss), terms, float(gnorm))
                params, opt_state, step, in_epoch = new_params, new_state, step + 1, in_epoch + 1
                bar.update(1)
                if step % 10 == 0 or step == total:
                    bar.set_postfix(loss=f"{float(loss):.4g}", epoch=epoch, refresh=False)
                if config.validate_every and step % config.validate_every == 0:
                    run_validation()
                if config.checkpoint_every and step % config.checkpoint_every == 0:
                    save()
                if callback is not None and callback(step, params, {"loss": float(loss), **terms}):
                    stopped = "callback"
                    break
            else:
                epoch, in_epoch = epoch + 1, 0
    except KeyboardInterrupt:
        save("interrupted")
        raise
    finally:
        bar.close()
    if stopped == "done":
        run_validation()
    save(stopped)  # always: the final state (and its validation) must be on disk, even if step % every == 0
    timed = max(session_steps - 1, 0)
    hist = {"loss": history.loss, "epoch": history.epoch, "grad_norm": history.grad_norm,
            "terms": history.terms, "epoch_loss": history.epoch_loss(), "val": history.val,
            "step": step, "steps_per_s": timed / step_time if step_time > 0 else None,
            "samples_per_s": session_samples / step_time if step_time > 0 else None,
            "compile_s": compile_s, "wall_s": time.perf_counter() - t_start,
            "resumed_from": resumed_from, "stopped": stopped}
    if sharded:  # hand back plain host arrays: the callers' own jits then run on one device, in any process
        params = jax.tree.map(lambda x: np.asarray(x.addressable_data(0)), params)
    return TrainResult(params, hist)
