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


# Frequency bands (Hz) of the spectrum comparison: the slow follow-through, the tissue's own jiggle, and
# the fast part the simulator's stiffest tissue reaches.
BANDS = ((0.0, 2.0), (2.0, 6.0), (6.0, 15.0))
SOFT_MM = 1.0  # a vertex is soft tissue when its truth offset is larger than this on average (mm)


def soft_mask(truth_offsets, threshold_mm: float = SOFT_MM) -> np.ndarray:
    """(V,) bool: vertices whose truth offsets (T, V, 3) average more than threshold_mm in magnitude."""
    return 1000.0 * np.linalg.norm(np.asarray(truth_offsets, np.float64), axis=-1).mean(0) > threshold_mm


def band_power(offsets, fps: float, mask=None, bands=BANDS) -> list[float]:
    """Power of offsets (T, V, 3) (over a (V,) mask) in each band [lo, hi) Hz, summed over vertices and axes."""
    from jsoft.sim.signals import spectrum

    o = np.asarray(offsets, np.float64)
    if mask is not None:
        o = o[:, np.asarray(mask, bool)]
    freqs, power = spectrum(o.reshape(len(o), -1), fps)
    total = power.sum(-1)
    return [float(total[(freqs >= lo) & (freqs < hi)].sum()) for lo, hi in bands]


def target_measures(target, mask, fps: float) -> dict:
    """What `sequence_metrics` needs of a target (T, V, 3) alone, so that the predictions of several models
    of one target compute it once: the soft vertices, the summed soft truth magnitude (mm), the mean soft
    vertex speed and the soft-region power per band."""
    t = np.asarray(target, np.float64)
    mask = np.asarray(mask, bool)
    soft = mask if mask.any() else np.ones_like(mask)
    return {"soft": soft, "magnitude_mm": max(1000.0 * np.linalg.norm(t[:, soft], axis=-1).sum(), 1e-12),
            "speed_mm_s": offset_speed_mm_s(t, fps, soft), "power": band_power(t, fps, soft)}


def sequence_metrics(pred, target, mask, labels, region_names, fps: float,
                     reference: dict | None = None) -> dict[str, float]:
    """Every per-sequence measure of the evaluation for one prediction (T, V, 3) against its target.

    mean_mm: whole-body mean vertex error; soft_mm / soft_p95_mm: mean and 95th percentile over the soft
    vertices (mask (V,)); p95_<region>_mm: 95th percentile of the errors of each region's vertices
    (labels (V,) indices into region_names); relative: summed soft error / summed soft truth magnitude;
    speed_error_mm_s: |mean soft vertex speed of pred - of target|; power_<lo>-<hi>hz: soft-region power of
    pred / of target in each of BANDS (1 = the truth's power). reference: `target_measures` of the same
    target and mask, when already computed.
    """
    p, t = np.asarray(pred, np.float64), np.asarray(target, np.float64)
    ref = reference or target_measures(t, mask, fps)
    soft = ref["soft"]
    err = 1000.0 * np.linalg.norm(p - t, axis=-1)  # (T, V) mm
    out = {"mean_mm": float(err.mean()), "soft_mm": float(err[:, soft].mean()),
           "soft_p95_mm": float(np.percentile(err[:, soft], 95)),
           "relative": float(err[:, soft].sum() / ref["magnitude_mm"]),
           "speed_error_mm_s": abs(offset_speed_mm_s(p, fps, soft) - ref["speed_mm_s"])}
    labels = np.asarray(labels)
    for r, name in enumerate(region_names):
        if (labels == r).any():
            out[f"p95_{name}_mm"] = float(np.percentile(err[:, labels == r], 95))
    for (lo, hi), pp, tp in zip(BANDS, band_power(p, fps, soft), ref["power"]):
        out[f"power_{lo:g}-{hi:g}hz"] = pp / max(tp, 1e-30)
    return out
