"""Resampling pose sequences by time, and a zero-phase low-pass filter.

    theta60, trans60 = resample(theta, trans, fps_in=59.94)     # to the pipeline's 60 fps

Output frame k sits at time t_k = k / fps_out and reads the input at the fractional frame
u_k = t_k * fps_in (input frame i is at t = i / fps_in, both clocks starting at 0): rotations are
slerped between frames floor(u) and floor(u) + 1 on the shortest arc, translations linearly. No integer
strides anywhere, so 120, 100, 59.94 or 150 Hz sources all land on the right instants (integer
subsampling is off by 0.1 % at 59.94 Hz and cannot do 100 -> 60 at all). Where u_k is a whole number
(120 -> 60: u = 2k) the input frame is copied exactly. The last output frame is the last instant not
after the input's last frame.

`lowpass` is a linear-phase FIR (Blackman-windowed sinc) run over the time axis with odd-reflected
edges: symmetric taps mean zero phase lag (peaks stay where they are), and the taps sum to one so a
constant passes unchanged. NumPy only (no scipy at run time).
"""
from __future__ import annotations

import numpy as np

from jsoft.chunks import framewise
from jsoft.motion._batch import aa_to_quat, quat_to_aa

PIPELINE_FPS = 60.0


def output_times(num_frames: int, fps_in: float, fps_out: float) -> np.ndarray:
    """Times (s) of the output frames covering [0, (num_frames - 1) / fps_in]."""
    if num_frames <= 0:
        return np.zeros(0)
    # Round before flooring so that e.g. 241 frames at 120 fps give exactly 121 frames at 60.
    n_out = int(np.floor((num_frames - 1) * fps_out / fps_in + 1e-9)) + 1
    return np.arange(n_out, dtype=np.float64) / fps_out


def _slerp_rows(q0, q1, t):
    from jsoft.body.rotations import quat_slerp

    return quat_slerp(q0, q1, t)


def interpolate(theta, trans, frames):
    """Sample a sequence at fractional frame indices.

    theta (T, K, 3) axis-angle, trans (T, 3) or None, frames (N,) float in [0, T - 1].
    Returns (theta (N, K, 3), trans (N, 3) or None): slerp / linear between neighbouring frames;
    whole-number indices return the stored frame exactly.
    """
    theta = np.asarray(theta, np.float32)
    t_len, k = theta.shape[0], theta.shape[1]
    u = np.clip(np.asarray(frames, np.float64), 0.0, max(t_len - 1, 0))
    i0 = np.floor(u).astype(np.int64)
    frac = u - i0
    i1 = np.minimum(i0 + 1, t_len - 1)
    exact = frac == 0.0
    q = aa_to_quat(theta)  # (T, K, 4)
    n = len(u)
    q_out = framewise(_slerp_rows, q[i0].reshape(-1, 4), q[i1].reshape(-1, 4),
                      np.repeat(frac, k).astype(np.float32)).reshape(n, k, 4)
    theta_out = quat_to_aa(q_out)
    # Copy exact frames bit for bit: no round trip through quaternions where nothing is interpolated.
    theta_out[exact] = theta[i0[exact]]
    trans_out = None
    if trans is not None:
        tr = np.asarray(trans, np.float64)
        trans_out = (tr[i0] * (1.0 - frac)[:, None] + tr[i1] * frac[:, None]).astype(np.float32)
        trans_out[exact] = np.asarray(trans, np.float32)[i0[exact]]
    return theta_out, trans_out


def resample(theta, trans, fps_in: float, fps_out: float = PIPELINE_FPS):
    """Resample a pose sequence by time.

    theta (T, K, 3) axis-angle local rotations at fps_in, trans (T, 3) or None.
    Returns (theta (T', K, 3), trans (T', 3) or None) at fps_out, T' = floor((T - 1) fps_out / fps_in) + 1.
    """
    fps_in, fps_out = float(fps_in), float(fps_out)
    if not (fps_in > 0 and fps_out > 0):
        raise ValueError(f"frame rates must be positive (got {fps_in}, {fps_out})")
    theta = np.asarray(theta, np.float32)
    t_out = output_times(theta.shape[0], fps_in, fps_out)
    if theta.shape[0] == 0:
        return theta, (None if trans is None else np.asarray(trans, np.float32))
    u = t_out * fps_in
    near = np.round(u)
    u = np.where(np.abs(u - near) < 1e-7, near, u)  # float noise must not turn frame 2k into 2k - eps
    return interpolate(theta, trans, u)


def resample_times(theta, trans, times_in, times_out):
    """Resample samples taken at increasing times_in (T,) to times_out (N,), clamped to the covered span.

    The general form of `resample` (e.g. to bridge frames that were dropped from a clip).
    """
    times_in = np.asarray(times_in, np.float64)
    if np.any(np.diff(times_in) <= 0):
        raise ValueError("times_in must increase strictly")
    frames = np.interp(np.asarray(times_out, np.float64), times_in, np.arange(len(times_in), dtype=np.float64))
    return interpolate(theta, trans, frames)


# ---------------------------------------------------------------------------------------------------
# Filtering


def lowpass_taps(fps: float, cutoff_hz: float, num_taps: int | None = None) -> np.ndarray:
    """Blackman-windowed sinc low-pass taps (odd length, sum 1). Default length 6 fps / cutoff + 1."""
    if not (0 < cutoff_hz < 0.5 * fps):
        raise ValueError(f"cutoff {cutoff_hz} Hz must lie in (0, {0.5 * fps}) for {fps} fps")
    n = int(np.ceil(6.0 * fps / cutoff_hz)) if num_taps is None else int(num_taps)
    n += 1 - n % 2  # odd, so the kernel has a centre tap and no half-sample delay
    m = (n - 1) / 2
    k = np.arange(n) - m
    fc = cutoff_hz / fps
    h = 2 * fc * np.sinc(2 * fc * k) * np.blackman(n)
    return h / h.sum()


def lowpass(x, fps: float, cutoff_hz: float, axis: int = 0, num_taps: int | None = None) -> np.ndarray:
    """Zero-phase low-pass of x along `axis` (time), any trailing shape; numpy float64 out.

    Edges are extended by odd reflection (2 x_0 - x_k), which continues a linear trend, so the ends
    are not pulled toward zero or toward a flat line.
    """
    x = np.moveaxis(np.asarray(x, np.float64), axis, 0)
    if x.shape[0] < 2:
        return np.moveaxis(x.copy(), 0, axis)
    h = lowpass_taps(fps, cutoff_hz, num_taps)
    m = len(h) // 2
    pad = [(m, m)] + [(0, 0)] * (x.ndim - 1)
    xp = np.pad(x, pad, mode="reflect", reflect_type="odd")
    out = np.zeros_like(x)
    t = x.shape[0]
    for i, w in enumerate(h):  # a few hundred taps at most; each step is one vectorised multiply-add
        out += w * xp[i:i + t]
    return np.moveaxis(out, 0, axis)


def continuous_quats(q: np.ndarray) -> np.ndarray:
    """(T, ..., 4) quaternions with signs flipped so consecutive frames lie in the same hemisphere."""
    q = np.array(q, np.float64)
    if len(q) < 2:
        return q
    dots = np.sum(q[1:] * q[:-1], axis=-1)
    flips = np.cumsum(dots < 0, axis=0) % 2  # each sign change flips every later frame
    q[1:] *= np.where(flips == 1, -1.0, 1.0)[..., None]
    return q


def lowpass_rotations(theta, fps: float, cutoff_hz: float, num_taps: int | None = None) -> np.ndarray:
    """Zero-phase low-pass of axis-angle rotations (T, K, 3): filter sign-continuous quaternions, renormalise.

    Filtering quaternion components is close to filtering on the rotation manifold when neighbouring
    frames are near one another (the normal case at 60-120 fps).
    """
    q = continuous_quats(aa_to_quat(theta))
    qf = lowpass(q, fps, cutoff_hz, axis=0, num_taps=num_taps)
    qf /= np.linalg.norm(qf, axis=-1, keepdims=True)
    return quat_to_aa(qf)
