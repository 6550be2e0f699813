"""Numpy-in, numpy-out rotation conversions for the motion readers, on `jsoft.chunks.framewise`
(one compile whatever the clip length)."""
from __future__ import annotations

import numpy as np

from jsoft.chunks import framewise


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
