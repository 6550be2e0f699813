import numpy as np

from jsoft import metrics
from jsoft.sim import signals


def test_errors_and_speed_by_hand():
    a = np.zeros((2, 3, 3))
    b = a.copy()
    b[..., 0] = 0.003  # every vertex 3 mm off
    assert abs(metrics.vertex_error_mm(a, b) - 3.0) < 1e-9
    t = np.arange(61) / 60.0
    o = np.zeros((61, 2, 3))
    o[:, :, 1] = 0.01 * t[:, None]  # 10 mm/s straight up
    assert abs(metrics.offset_speed_mm_s(o, 60.0) - 10.0) < 1e-9


def test_spectrum_peak_at_oscillation_frequency():
    fps = 60.0
    t = np.arange(600) / fps
    f, p = signals.spectrum(np.sin(2 * np.pi * 4.0 * t)[:, None], fps)
    assert abs(f[np.argmax(p)] - 4.0) <= (f[1] - f[0]) / 2  # the nearest frequency bin


def test_soft_mask_band_power_and_sequence_metrics_by_hand():
    fps = 60.0
    t = np.arange(240) / fps
    truth = np.zeros((240, 3, 3))
    truth[:, 0, 1] = 0.004 * np.sin(2 * np.pi * 4.0 * t)  # vertex 0 jiggles at 4 Hz, 4 mm amplitude
    truth[:, 1, 1] = 0.0005  # vertex 1 sits still at 0.5 mm: not soft
    mask = metrics.soft_mask(truth)
    assert mask.tolist() == [True, False, False]
    power = metrics.band_power(truth, fps, mask)
    assert power[1] > 100 * (power[0] + power[2])  # the 2-6 Hz band holds it
    half = truth * 0.5
    m = metrics.sequence_metrics(half, truth, mask, np.array([0, 1, 1]), ("belly", "stiff"), fps)
    assert abs(m["relative"] - 0.5) < 1e-9  # half the motion missed everywhere
    assert abs(m["power_2-6hz"] - 0.25) < 1e-9  # power goes with the square of the amplitude
    assert abs(m["soft_mm"] - 0.5 * 1000 * np.abs(truth[:, 0, 1]).mean()) < 1e-9
    assert abs(m["speed_error_mm_s"] - 0.5 * metrics.offset_speed_mm_s(truth, fps, mask)) < 1e-9
    assert m["p95_stiff_mm"] < 0.3 and m["p95_belly_mm"] > 1.5
    assert m["mean_mm"] < m["soft_mm"]  # the still vertices dilute the whole-body mean
