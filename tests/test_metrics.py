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
