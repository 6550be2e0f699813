"""Training settings: `TrainConfig`, its checks, the learning-rate schedule and the optax optimiser."""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import numpy as np
import optax

from jsoft.errors import ConfigError

_SCHEDULES = ("constant", "cosine", "linear", "exponential")


class TrainConfig(NamedTuple):
    """Hyper-parameters of a training run (hashable; stored in every checkpoint's meta).

    schedule: "constant" | "cosine" | "linear" | "exponential", after `warmup_steps` of linear
    warm-up from 0. cosine and linear end at learning_rate * final_lr_scale after `decay_steps`
    (default: all steps of the run); exponential multiplies the rate by final_lr_scale every
    `decay_steps`. clip_norm clips the global gradient norm; weight_decay > 0 switches to AdamW.
    lr_scales: ((top-level param key, factor), ...) multiplies the updates of those params' subtrees, e.g.
    (("ar", 0.1),) for a linear path fitted by least squares that training should only refine.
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
    lr_scales: tuple = ()


# Fields that may change between a run and its resumption without changing its numbers.
RESUME_FREE = {"epochs", "checkpoint_every", "keep_checkpoints", "validate_every"}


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
    if not isinstance(config.lr_scales, tuple) or not all(
            isinstance(p, tuple) and len(p) == 2 and isinstance(p[0], str) and not isinstance(p[1], (bool, str))
            and isinstance(p[1], (int, float, np.floating, np.integer)) and p[1] >= 0 for p in config.lr_scales):
        bad("lr_scales", "is not a tuple of (param key, factor >= 0) pairs", '(("ar", 0.1),) or ()')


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
    opt = optax.flatten(opt)
    for key, factor in config.lr_scales:
        # Adam's steps do not depend on the gradient's scale, so a group's rate is set on its updates.
        opt = optax.chain(opt, optax.masked(optax.scale(float(factor)), _mask_of(key)))
    return opt


def _mask_of(key: str):
    """params -> the same tree with True on the leaves under top-level `key` (a missing key: all False)."""
    def mask(params):
        return {k: jax.tree_util.tree_map(lambda _: k == key, v) for k, v in params.items()}
    return mask
