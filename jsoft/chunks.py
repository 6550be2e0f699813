"""Run per-row maths on arrays of any length in fixed-size chunks: one compile, bounded memory.

    out = chunked_map(jitted_fn, rows_a, rows_b, chunk=256)     # fn(a[i:i+256], b[i:i+256]) ...
    out = framewise(fn, rows, chunk=16384, order="xyz")          # jit + cache fn with static kwargs

Eager jax.numpy compiles each primitive for each new shape (clips of 28 different lengths cost
seconds), and even jitting once per power-of-two length class costs a compile per class. Here the
row axis is cut into chunks of one size, the last one padded by repeating its last row (valid
rotations, meshes and codes: no NaNs from zero padding), so each function compiles once.
"""
from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import numpy as np

__all__ = ["chunked_map", "framewise", "pad_rows"]


def pad_rows(x, n: int) -> np.ndarray:
    """x with axis 0 padded to n rows by repeating its last row (x itself when it has n already)."""
    x = np.asarray(x)
    m = x.shape[0]
    if m >= n:
        return x
    return np.concatenate([x, np.repeat(x[-1:], n - m, axis=0)], axis=0)


def chunked_map(fn: Callable, *arrays, chunk: int):
    """fn(*chunks) over axis 0 of `arrays`, `chunk` rows per call (the last padded); numpy outputs.

    `fn` should be jitted (it sees one shape, so it compiles once); it may return a pytree whose
    leaves all have the row axis first. Zero rows call fn once on one padding row to learn the
    output shapes."""
    arrays = [np.asarray(a) for a in arrays]
    n = int(arrays[0].shape[0])
    for a in arrays:
        if a.shape[0] != n:
            raise ValueError(f"row counts differ: {a.shape[0]} vs {n}")
    size = int(chunk)
    if size < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    if n == 0:
        out = fn(*[np.zeros((1,) + a.shape[1:], a.dtype) for a in arrays])
        return jax.tree_util.tree_map(lambda x: np.asarray(x)[:0], out)
    pieces = []
    for start in range(0, n, size):
        part = [a[start:start + size] for a in arrays]
        m = part[0].shape[0]
        out = fn(*[pad_rows(p, size) for p in part])
        pieces.append(jax.tree_util.tree_map(lambda x, m=m: np.asarray(x)[:m], out))
    # concatenate even one piece: callers get writable arrays, not read-only views of device buffers
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, axis=0), *pieces)


@functools.lru_cache(maxsize=None)
def _jitted(fn, static):
    return jax.jit(functools.partial(fn, **dict(static)))


def framewise(fn: Callable, *arrays, chunk: int = 16384, **static):
    """chunked_map of fn jitted with `static` keyword arguments (hashable: tuples, str, numbers).

    The jitted function is cached per (fn, static), so use it with module-level functions only."""
    return chunked_map(_jitted(fn, tuple(sorted(static.items()))), *arrays, chunk=chunk)
