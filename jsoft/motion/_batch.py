"""Run jitted per-frame maths on clips of any length without recompiling for every length.

Eager jax.numpy compiles each primitive for each new shape (clips of 28 different lengths cost
seconds), and even jitting once per power-of-two length class costs a compile per class. Here the
frame axis is cut into fixed-size chunks (the last one padded), so each function compiles once.
"""
from __future__ import annotations

import functools

import jax
import numpy as np


@functools.lru_cache(maxsize=None)
def _jitted(fn, static):
    return jax.jit(functools.partial(fn, **dict(static)))


def framewise(fn, *arrays, chunk: int = 16384, **static):
    """fn(*arrays, **static) where every array's axis 0 is independent rows (frames); numpy outputs.

    Rows are processed `chunk` at a time; padding repeats the last row (valid rotations, no NaNs).
    `static` must be hashable (tuples, str, numbers).
    """
    n = int(np.shape(arrays[0])[0])
    arrays = [np.asarray(a) for a in arrays]
    for a in arrays:
        if a.shape[0] != n:
            raise ValueError(f"row counts differ: {a.shape[0]} vs {n}")
    f = _jitted(fn, tuple(sorted(static.items())))
    if n == 0:
        out = f(*[np.zeros((1,) + a.shape[1:], a.dtype) for a in arrays])
        return jax.tree_util.tree_map(lambda x: np.asarray(x)[:0], out)
    size = int(chunk)  # always the same shape: one compile, whatever the clip length
    pieces = []
    for start in range(0, n, size):
        part = [a[start:start + size] for a in arrays]
        m = part[0].shape[0]
        if m < size:
            part = [np.concatenate([p, np.repeat(p[-1:], size - m, axis=0)], axis=0) for p in part]
        out = f(*part)
        pieces.append(jax.tree_util.tree_map(lambda x, m=m: np.asarray(x)[:m], out))
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, axis=0), *pieces)


def _rows(fn, x, tail_in: int, tail_out: tuple[int, ...], **static):
    """Apply a row-wise rotation function to (..., *tail_in) numpy data, one compile for all shapes."""
    x = np.asarray(x, np.float32)
    lead = x.shape[: x.ndim - tail_in]
    flat = x.reshape((-1,) + x.shape[x.ndim - tail_in:])
    return framewise(fn, flat, **static).reshape(lead + tail_out)


def aa_to_matrix(aa) -> np.ndarray:
    """(..., 3) axis-angle -> (..., 3, 3), numpy in and out (jsoft.body.rotations underneath)."""
    from jsoft.body import rotations

    return _rows(rotations.aa_to_matrix, aa, 1, (3, 3))


def matrix_to_aa(r) -> np.ndarray:
    """(..., 3, 3) -> (..., 3) axis-angle, numpy in and out."""
    from jsoft.body import rotations

    return _rows(rotations.matrix_to_aa, r, 2, (3,))


def aa_to_quat(aa) -> np.ndarray:
    """(..., 3) -> (..., 4) quaternion (w, x, y, z), numpy in and out."""
    from jsoft.body import rotations

    return _rows(rotations.aa_to_quat, aa, 1, (4,))


def quat_to_aa(q) -> np.ndarray:
    """(..., 4) -> (..., 3), numpy in and out."""
    from jsoft.body import rotations

    return _rows(rotations.quat_to_aa, q, 1, (3,))
