"""Error and motion measures used by every stage's evaluation. Inputs in metres, outputs as named."""
from __future__ import annotations

import numpy as np


def vertex_error_mm(pred, truth, mask=None) -> float:
    """Mean per-vertex Euclidean distance in mm between (..., V, 3) arrays (optionally over a (V,) mask)."""
    d = np.linalg.norm(np.asarray(pred, np.float64) - np.asarray(truth, np.float64), axis=-1)
    if mask is not None:
        d = d[..., np.asarray(mask, bool)]
    return float(1000.0 * d.mean())


def offset_speed_mm_s(offsets, fps: float, mask=None) -> float:
    """Mean vertex speed (mm/s) of rest-space offsets (T, V, 3): |Delta_t - Delta_{t-1}| * fps averaged.

    This is the measure of SoftSMPL's Figure 7 (generalisation to new shapes).
    """
    o = np.asarray(offsets, np.float64)
    if len(o) < 2:
        return 0.0
    s = np.linalg.norm(np.diff(o, axis=0), axis=-1) * fps
    if mask is not None:
        s = s[:, np.asarray(mask, bool)]
    return float(1000.0 * s.mean())
