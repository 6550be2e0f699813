"""Checkpoint files of a training run: step_N.msgpack in a folder, the newest loaded to resume, checked
against the run it resumes (same tree, shapes, dtypes and settings)."""
from __future__ import annotations

import os
import re
import warnings
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jsoft import checkpoint
from jsoft.errors import ConfigError, InputError
from jsoft.train.config import RESUME_FREE, TrainConfig

_CKPT_RE = re.compile(r"^step_(\d+)\.msgpack$")
# What `files.write_bytes` names its temp file while writing step_N.msgpack (see remove_stale_temps).
_TEMP_RE = re.compile(r"^\.step_\d+\.msgpack\..+\.tmp$")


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


def remove_stale_temps(ckpt_dir: str | os.PathLike) -> None:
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


def discard_checkpoints(ckpt_dir: str | os.PathLike) -> None:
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


def flatten_state(opt_state: Any) -> dict:
    leaves = jax.tree_util.tree_leaves(opt_state)
    return {f"{i:05d}": leaf for i, leaf in enumerate(leaves)}


def restore_state(template: Any, stored: dict, path: str) -> Any:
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


def check_params_match(params: Any, stored: Any, path: str) -> Any:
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


def check_resume_config(config: TrainConfig, stored: dict, path: str) -> None:
    # msgpack gives lists for tuples; a field newer than the checkpoint was at its default then.
    plain = lambda v: [plain(x) for x in v] if isinstance(v, (list, tuple)) else v  # noqa: E731
    was = {k: plain(stored.get(k, TrainConfig._field_defaults[k])) for k in config._fields}
    diffs = [f"{k}={was[k]!r} (now {v!r})" for k, v in config._asdict().items()
             if k not in RESUME_FREE and was[k] != plain(v)]
    moving = config.schedule != "constant" and config.decay_steps is None
    if moving and stored.get("epochs") != config.epochs:
        diffs.append(f"epochs={stored.get('epochs')!r} (now {config.epochs!r}; the {config.schedule} schedule "
                     "spans the whole run)")
    if diffs:
        raise ConfigError(path, "checkpoint was written with a different training config: " + ", ".join(diffs),
                          "the same config to resume, or a new checkpoint folder / resume=False")
