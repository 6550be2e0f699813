import numpy as np
import pytest

from jsoft.motion import lowpass, lowpass_rotations, resample, resample_times
from jsoft.motion.resample import continuous_quats, lowpass_taps, output_times
from reference import rodrigues

OMEGA = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8]) * 2.5  # rad/s about a fixed axis


def _angle(a, b):
    """Geodesic angle (rad) between axis-angle rotations, float64, accurate near zero."""
    out = []
    for x, y in zip(a.reshape(-1, 3), b.reshape(-1, 3)):
        r = rodrigues(x).T @ rodrigues(y)
        s = np.linalg.norm(r - r.T) / np.sqrt(8)
        out.append(np.arctan2(s, (np.trace(r) - 1) / 2))
    return np.array(out)


def _spin(fps, seconds=2.0):
    """Constant angular velocity signal sampled at t = i / fps: a root turning and a joint turning slower."""
    t = np.arange(int(round(fps * seconds))) / fps
    theta = (t[:, None, None] * OMEGA * np.array([1.0, 0.3])[None, :, None]).astype(np.float32)
    trans = np.stack([t, 2 * t, -0.5 * t], 1)
    return t, theta, trans


@pytest.mark.parametrize("fps_in", [120.0, 100.0, 60000 / 1001, 59.94, 150.0, 60.0])
def test_resample_constant_angular_velocity_is_exact(fps_in):
    t, theta, trans = _spin(fps_in)
    th, tr = resample(theta, trans, fps_in, 60.0)
    t_out = np.arange(len(th)) / 60.0
    assert len(th) == int(np.floor((len(t) - 1) * 60.0 / fps_in + 1e-9)) + 1
    assert t_out[-1] <= t[-1] + 1e-12
    expect = t_out[:, None, None] * OMEGA * np.array([1.0, 0.3])[None, :, None]
    assert _angle(th, expect).max() < 2e-6  # float32 rounding only
    np.testing.assert_allclose(tr, np.stack([t_out, 2 * t_out, -0.5 * t_out], 1), atol=1e-6)


def test_120_to_60_copies_every_other_frame_bit_for_bit():
    _, theta, trans = _spin(120.0)
    th, tr = resample(theta, trans, 120.0, 60.0)
    np.testing.assert_array_equal(th, theta[::2])
    np.testing.assert_array_equal(tr, trans[::2].astype(np.float32))


def test_59_94_is_not_an_integer_stride():
    # At 59.94 -> 60 a stride of 1 would drift by one frame every 16.7 s; by time it must not.
    fps_in = 59.94
    n = int(fps_in * 20)
    x = np.arange(n, dtype=np.float64)[:, None] / fps_in  # translation = time itself
    _, tr = resample(np.zeros((n, 1, 3), np.float32), np.repeat(x, 3, 1), fps_in, 60.0)
    np.testing.assert_allclose(tr[:, 0], np.arange(len(tr)) / 60.0, atol=2e-6)
    assert len(tr) == len(output_times(n, fps_in, 60.0)) == int((n - 1) / fps_in * 60) + 1


def test_resample_times_bridges_a_gap():
    _, theta, trans = _spin(120.0, 0.5)
    keep = np.ones(len(theta), bool)
    keep[10:14] = False
    frames = np.arange(len(theta))
    th, tr = resample_times(theta[keep], trans[keep], frames[keep], frames)
    assert _angle(th, theta).max() < 2e-6
    np.testing.assert_allclose(tr, trans, atol=1e-6)
    with pytest.raises(ValueError):
        resample_times(theta, trans, np.zeros(len(theta)), frames)


def test_lowpass_is_zero_phase_unit_gain_and_attenuates():
    fps = 120.0
    t = np.arange(1200) / fps
    slow = np.sin(2 * np.pi * 1.0 * t)
    fast = np.sin(2 * np.pi * 25.0 * t)
    y = lowpass(np.stack([slow + 0.3 * fast, np.full_like(t, 3.0), 2 * t], 1), fps, cutoff_hz=6.0)
    inner = slice(120, -120)
    assert np.abs(y[inner, 0] - slow[inner]).max() < 2e-3  # passband kept, no delay (zero phase)
    np.testing.assert_allclose(y[:, 1], 3.0, atol=1e-12)  # constant exactly (taps sum to 1)
    np.testing.assert_allclose(y[:, 2], 2 * t, atol=1e-9)  # a ramp too, edges included (odd reflection)
    h = lowpass_taps(fps, 6.0)
    assert len(h) % 2 == 1 and np.allclose(h, h[::-1]) and h.sum() == pytest.approx(1.0)
    with pytest.raises(ValueError):
        lowpass_taps(fps, 70.0)


def test_lowpass_rotations_keeps_smooth_motion_and_handles_sign_flips():
    _, theta, _ = _spin(120.0)
    out = lowpass_rotations(theta, 120.0, 6.0)
    assert _angle(out[20:-20], theta[20:-20]).max() < 1e-3
    q = np.array([[1.0, 0, 0, 0], [-1.0, 0, 0, 0], [-0.99, 0.141, 0, 0]])
    c = continuous_quats(q)
    assert np.all(np.sum(c[1:] * c[:-1], -1) > 0)
