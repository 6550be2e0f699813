"""The training loop: `fit` (batches, the step, validation, checkpoints, resume, progress, numerical guards)."""
from __future__ import annotations

import math
import os
import time
from itertools import islice
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from jsoft import checkpoint, distributed
from jsoft.errors import ConfigError, NumericalError
from jsoft.progress import progress_bar
from jsoft.train.checkpoints import (check_params_match, check_resume_config, checkpoint_path, discard_checkpoints,
                                     flatten_state, list_checkpoints, load_latest, remove_stale_temps, restore_state)
from jsoft.train.config import TrainConfig, TrainResult, check_config, make_optimizer
from jsoft.train.step import LossFn, array_batches, batch_size_of, dataset_size, get_step, place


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
        n_samples = dataset_size(data)
        spe = n_samples // config.batch_size if config.drop_last else -(-n_samples // config.batch_size)
        if spe == 0:
            raise ConfigError(None, f"dataset has {n_samples} samples, fewer than training.batch_size = "
                              f"{config.batch_size}", "batch_size <= number of samples (or drop_last: false)")
        batches_of = lambda epoch: array_batches(data, n_samples, config,  # noqa: E731
                                                  jax.random.fold_in(data_key, epoch))
    total = None if spe is None else spe * config.epochs
    optimizer = make_optimizer(config, total)
    opt_state = optimizer.init(params)

    step, epoch, in_epoch = 0, 0, 0
    history = _History()
    resumed_from = None
    last_ckpt = None
    if writer:
        remove_stale_temps(ckpt_dir)
        if not resume:
            discard_checkpoints(ckpt_dir)
    if ckpt_dir is not None:
        distributed.barrier("jsoft.train.fit:checkpoints")  # nobody reads a folder process 0 is clearing
    if ckpt_dir is not None and resume:
        found = load_latest(ckpt_dir)
        if found is not None:
            tree, meta, last_ckpt = found
            check_resume_config(config, meta.get("config", {}), last_ckpt)
            params = check_params_match(params, tree["params"], last_ckpt)
            opt_state = restore_state(opt_state, tree["opt_state"], last_ckpt)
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
        tree = {"params": params, "opt_state": flatten_state(opt_state), "history": history.tree(step),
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

    train_fn = get_step(loss_fn, config, total, optimizer, mesh)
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
                out = train_fn(params, opt_state, place(batch, mesh), step_key, i)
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
                    session_samples += batch_size_of(batch)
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
