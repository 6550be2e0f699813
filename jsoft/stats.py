"""Bootstrap intervals over test sequences and seeds, and paired differences between models.

    values = errors (S seeds, N sequences); weights = frames (N,)
    mean, (lo, hi) = bootstrap_ci(values, weights)            # 95 % percentile interval
    diff, (lo, hi) = bootstrap_ci(values_a - values_b, weights)   # paired: the same resamples for both

Each bootstrap round draws N sequences and S seeds with replacement and takes the weighted mean of the
drawn (seed, sequence) cells; a model with one seed (a baseline without a random start) broadcasts over
the other's seeds before the subtraction, so a paired difference keeps the pairing by sequence.
"""
from __future__ import annotations

import numpy as np


def weighted_mean(values, weights=None) -> float:
    """Mean of values (S, N) over seeds and sequences, sequences weighted by weights (N,) (default equal)."""
    v = np.atleast_2d(np.asarray(values, np.float64))
    w = np.ones(v.shape[1]) if weights is None else np.asarray(weights, np.float64)
    return float((v * w).sum() / (v.shape[0] * w.sum()))


def bootstrap_ci(values, weights=None, rounds: int = 2000, level: float = 0.95, seed: int = 0):
    """(weighted mean, (lo, hi)) of values (S, N) or (N,): percentile bootstrap over sequences and seeds."""
    v = np.atleast_2d(np.asarray(values, np.float64))
    s, n = v.shape
    w = np.ones(n) if weights is None else np.asarray(weights, np.float64)
    rng = np.random.default_rng(seed)
    seq_counts = rng.multinomial(n, np.full(n, 1.0 / n), size=rounds) * w  # (R, N) weighted draw counts
    seed_counts = rng.multinomial(s, np.full(s, 1.0 / s), size=rounds)  # (R, S)
    stats = ((seed_counts @ v) * seq_counts).sum(1) / (s * seq_counts.sum(1))
    tail = 100.0 * (1.0 - level) / 2.0
    lo, hi = np.percentile(stats, [tail, 100.0 - tail])
    return weighted_mean(v, w), (float(lo), float(hi))


def paired(a, b):
    """a - b of two (S, N) or (1, N) value arrays on the same sequences, a single seed broadcast."""
    a, b = np.atleast_2d(np.asarray(a, np.float64)), np.atleast_2d(np.asarray(b, np.float64))
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"paired values need the same sequences: {a.shape} vs {b.shape}")
    return a - b
