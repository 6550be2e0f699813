"""Signal metrics of soft-tissue displacements (pure NumPy; metres, frames at `fps` Hz).

  fit_damped_oscillation   frequency (Hz) and damping ratio of a free decay (AR(2) / Prony fit)
  peak_decrement           the same from successive peaks (a cross-check that needs no model)
  spectrum, band_fraction  averaged, Hann-windowed power spectrum; band energy fractions
  decay_time_constant      exponential envelope time constant (s) of a decaying signal
  ar2_residual             the Dyna-style linearity index: AR(2) + motion inputs, fitted in-sample
  ar2_residual_fast        the same on a vertex subset with a randomized PCA (whole datasets)
  motion_features          the inputs of that AR(2): root velocity / acceleration in the root frame,
                           joint angular velocities / accelerations
  region_stats             per-region displacement statistics (mean, p99, max) in mm
"""
from __future__ import annotations

import numpy as np

# ---------------------------------------------------------------------------------------------------
# Oscillations


def fit_damped_oscillation(x, fps: float) -> tuple[float, float]:
    """Natural frequency (Hz) and damping ratio of a free decay x (T,), by an AR(2) least-squares fit.

    A sampled damped sinusoid obeys x_t = 2 r cos(theta) x_{t-1} - r^2 x_{t-2} exactly, with
    r = exp(-zeta w dt) and theta = w sqrt(1 - zeta^2) dt; the fit recovers r and theta.
    Returns (nan, nan) when the fitted poles are not an oscillation.
    """
    x = np.asarray(x, np.float64)
    X = np.stack([x[1:-1], x[:-2]], 1)
    c1, c2 = np.linalg.lstsq(X, x[2:], rcond=None)[0]
    r2 = -c2
    if r2 <= 0:
        return float("nan"), float("nan")
    r = np.sqrt(r2)
    cos_t = c1 / (2 * r)
    if abs(cos_t) >= 1:
        return float("nan"), float("nan")
    theta = np.arccos(cos_t)
    dt = 1.0 / fps
    sigma = -np.log(r) / dt  # zeta w
    wd = theta / dt  # w sqrt(1 - zeta^2)
    w = np.hypot(sigma, wd)
    return float(w / (2 * np.pi)), float(sigma / w)


def peak_decrement(x, fps: float) -> tuple[float, float]:
    """Frequency (Hz, from the mean spacing of same-sign peaks) and damping ratio (log decrement)."""
    x = np.asarray(x, np.float64)
    i = np.where((x[1:-1] > x[:-2]) & (x[1:-1] >= x[2:]) & (x[1:-1] > 0))[0] + 1
    if len(i) < 2:
        return float("nan"), float("nan")
    period = np.mean(np.diff(i)) / fps
    delta = np.mean(np.log(x[i[:-1]] / x[i[1:]]))
    zeta = delta / np.sqrt(4 * np.pi ** 2 + delta ** 2)
    return float(1.0 / period / np.sqrt(max(1 - zeta ** 2, 1e-9))), float(zeta)


def spectrum(x, fps: float, segment: int = 128) -> tuple[np.ndarray, np.ndarray]:
    """Averaged Hann-windowed power spectrum of x (T, ...) along time: (freqs (F,), power (F, ...)).

    Segments of `segment` frames overlap by half (Welch); a shorter signal is one segment.
    """
    x = np.asarray(x, np.float64)
    x = x - x.mean(0)
    n = min(segment, len(x))
    win = np.hanning(n).reshape((-1,) + (1,) * (x.ndim - 1))
    starts = range(0, max(len(x) - n, 0) + 1, max(n // 2, 1))
    p = sum(np.abs(np.fft.rfft(x[s:s + n] * win, axis=0)) ** 2 for s in starts) / len(starts)
    return np.fft.rfftfreq(n, 1.0 / fps), p


def band_fraction(freqs, power, lo: float = 15.0, hi: float | None = None) -> float:
    """Fraction of the total power (summed over trailing axes) in [lo, hi) Hz."""
    total = power.reshape(len(freqs), -1).sum(1)
    sel = (freqs >= lo) & (freqs < (np.inf if hi is None else hi))
    return float(total[sel].sum() / max(total.sum(), 1e-30))


def decay_time_constant(x, fps: float, window: int = 6) -> float:
    """Time constant (s) of the exponential envelope of a decaying signal x (T,) or (T, D).

    The envelope is the RMS over sliding windows of `window` frames (about one period of a 5-10 Hz
    oscillation); log(envelope) is fitted by a line until the envelope falls to 5 % of its start.
    """
    x = np.asarray(x, np.float64)
    e2 = (x ** 2).reshape(len(x), -1).sum(1)
    env = np.sqrt(np.convolve(e2, np.ones(window) / window, mode="valid"))
    if len(env) < 3 or env[0] <= 0:
        return float("nan")
    below = np.where(env < 0.05 * env[0])[0]
    end = int(below[0]) if len(below) else len(env)
    end = max(end, 3)
    t = np.arange(end) / fps
    slope = np.polyfit(t, np.log(np.maximum(env[:end], 1e-12)), 1)[0]
    return float(-1.0 / slope) if slope < 0 else float("inf")


# ---------------------------------------------------------------------------------------------------
# Linearity index (the Dyna-style AR(2) baseline, fitted in-sample)


def motion_features(theta, trans, fps: float) -> np.ndarray:
    """Dyna's AR inputs x_t (T, 6 + 6K): root velocity and acceleration in the root frame, and joint
    angular velocities and accelerations (finite differences of the axis-angle vectors)."""
    from jsoft.motion._batch import aa_to_matrix  # NumPy-side Rodrigues

    theta = np.asarray(theta, np.float64)
    trans = np.asarray(trans, np.float64)
    rot = np.asarray(aa_to_matrix(theta[:, 0]), np.float64)  # (T, 3, 3) root orientation
    vel = np.gradient(trans, 1.0 / fps, axis=0)
    acc = np.gradient(vel, 1.0 / fps, axis=0)
    local = lambda a: np.einsum("tji,tj->ti", rot, a)
    w = np.gradient(theta.reshape(len(theta), -1), 1.0 / fps, axis=0)
    dw = np.gradient(w, 1.0 / fps, axis=0)
    return np.concatenate([local(vel), local(acc), w, dw], 1)


def ar2_residual(sequences, inputs, components: int = 32, ridge: float = 1e-3, phis=None) -> dict:
    """In-sample AR(2) residual of offset sequences: the linearity index.

    sequences: list of (T_i, V, 3) offsets (one body); inputs: list of (T_i, D) motion features.
    Offsets are reduced to a PCA subspace z_t (as Dyna does); z_t = A1 z_{t-1} + A2 z_{t-2} + B x_t + c
    is fitted by ridge least squares with teacher forcing over all sequences together. With `phis` (one
    fatness per sequence) every coefficient is linear in phi, M(phi) = M0 + phi M1: Dyna's single model
    for all bodies. Returns
    {"residual": RMS(z - z_hat) / RMS(z), "residual_innovation": RMS(z - z_hat) / RMS(z_t - 2z_{t-1} + z_{t-2}),
     "components", "explained"} where "explained" is the PCA variance fraction kept.
    """
    flat = [np.asarray(s, np.float64).reshape(len(s), -1) for s in sequences]
    allx = np.concatenate(flat)
    mean = allx.mean(0)
    _, s, vt = np.linalg.svd(allx - mean, full_matrices=False)
    k = min(components, len(s))
    basis = vt[:k]
    explained = float((s[:k] ** 2).sum() / max((s ** 2).sum(), 1e-30))
    rows, targets, innov = [], [], []
    for f, x in zip(flat, inputs):
        z = (f - mean) @ basis.T
        x = np.asarray(x, np.float64)
        if len(z) < 3:
            continue
        row = np.concatenate([z[1:-1], z[:-2], x[2:], np.ones((len(z) - 2, 1))], 1)
        rows.append(row if phis is None else np.concatenate([row, phis[len(rows)] * row], 1))
        targets.append(z[2:])
        innov.append(z[2:] - 2 * z[1:-1] + z[:-2])
    a = np.concatenate(rows)
    y = np.concatenate(targets)
    scale = np.maximum(a.std(0), 1e-12)
    scale[-1] = 1.0
    an = a / scale
    coef = np.linalg.solve(an.T @ an + ridge * len(an) * np.eye(an.shape[1]), an.T @ y)
    res = y - an @ coef
    rms = lambda q: float(np.sqrt(np.mean(q ** 2)))
    # Free-running rollout of the same fitted model on the same sequences (in-sample, no teacher forcing),
    # started from the two true first frames: how the baseline is used when it predicts from motion alone.
    coef_raw = coef / scale[:, None]
    kz = y.shape[1]
    width = coef_raw.shape[0] if phis is None else coef_raw.shape[0] // 2
    errs, sig = [], []
    for i, (f, x) in enumerate(zip(flat, inputs)):
        z = (f - mean) @ basis.T
        x = np.asarray(x, np.float64)
        if len(z) < 3:
            continue
        c = coef_raw if phis is None else coef_raw[:width] + phis[i] * coef_raw[width:]
        a1, a2, b = c[:kz], c[kz:2 * kz], c[2 * kz:]
        zh = np.zeros_like(z)
        zh[:2] = z[:2]
        drive = np.concatenate([x, np.ones((len(x), 1))], 1) @ b
        with np.errstate(over="ignore", invalid="ignore"):
            for t in range(2, len(z)):
                zh[t] = zh[t - 1] @ a1 + zh[t - 2] @ a2 + drive[t]
        errs.append(z[2:] - zh[2:])
        sig.append(z[2:])
    free = rms(np.concatenate(errs)) / max(rms(np.concatenate(sig)), 1e-30) if errs else float("nan")
    return {"residual": rms(res) / max(rms(y), 1e-30),
            "residual_innovation": rms(res) / max(rms(np.concatenate(innov)), 1e-30),
            "residual_free_running": float(free) if np.isfinite(free) else float("inf"),
            "components": int(k), "explained": explained}


def _randomized_basis(x, k: int, seed: int = 0, iters: int = 2):
    """Top-k right singular vectors (k, D) of x (N, D) by a randomized range finder (fast for big D)."""
    rng = np.random.default_rng(seed)
    q = x @ rng.normal(size=(x.shape[1], min(k + 10, x.shape[1])))
    for _ in range(iters):
        q, _ = np.linalg.qr(q)
        q = x @ (x.T @ q)
    q, _ = np.linalg.qr(q)
    _, _, vt = np.linalg.svd(q.T @ x, full_matrices=False)
    return vt[:k]


def ar2_residual_fast(sequences, inputs, soft_mask, components: int = 32, ridge: float = 1e-3, phis=None) -> dict:
    """`ar2_residual` on the soft vertices only, with a randomized PCA (the kinematic ones are exactly 0)."""
    seqs = [np.asarray(s, np.float32)[:, soft_mask].reshape(len(s), -1) for s in sequences]
    allx = np.concatenate(seqs)
    mean = allx.mean(0)
    basis = _randomized_basis(allx - mean, components)
    zs = [(s - mean) @ basis.T for s in seqs]
    tot = float(((allx - mean) ** 2).sum())
    kept = float(sum((z ** 2).sum() for z in zs))
    out = ar2_residual([z[:, :, None] for z in zs], inputs, components=components, ridge=ridge, phis=phis)
    out["explained"] = kept / max(tot, 1e-30)
    return out


# ---------------------------------------------------------------------------------------------------
# Magnitudes


def region_stats(magnitude_mm, regions, names=None) -> dict:
    """Per-region statistics of |u| or |Delta| in mm: magnitude_mm (T, V) -> {region: {mean, p99, max}}."""
    m = np.asarray(magnitude_mm, np.float64)
    out = {}
    for name in names or regions.names:
        sel = regions.mask(name)
        if not sel.any():
            continue
        vals = m[:, sel]
        out[name] = {"mean": float(vals.mean()), "p99": float(np.percentile(vals, 99)), "max": float(vals.max())}
    return out
