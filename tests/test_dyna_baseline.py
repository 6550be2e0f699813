import numpy as np

from jsoft.models import dyna_baseline as DB


def _system(phi, theta, trans, fps, basis, latent=3):
    """Offsets from a known damped oscillator per code whose frequency falls as phi rises."""
    x = DB.motion_inputs(theta, trans, fps)
    drive = x[:, :3] @ np.array([[0.002, 0, 0], [0, 0.002, 0], [0, 0, 0.002]])[:, :latent]
    z = np.zeros((len(x), latent))
    r, w = 0.95, 0.5 - 0.1 * phi
    a1, a2 = 2 * r * np.cos(w), -r * r
    for t in range(2, len(x)):
        z[t] = a1 * z[t - 1] + a2 * z[t - 2] + drive[t]
    return (z @ basis).reshape(len(x), -1, 3).astype(np.float32)


def test_recovers_a_linear_fat_dependent_ar2_system():
    rng = np.random.default_rng(0)
    fps, t, k, v = 60.0, 200, 4, 30
    basis = np.linalg.qr(rng.normal(size=(v * 3, 3)))[0].T
    seqs = []
    for i, phi in enumerate([-1.0, 0.0, 1.0, 0.5]):
        time = np.arange(t) / fps
        theta = np.zeros((t, k, 3), np.float32)
        theta[:, 1:, 0] = 0.5 * np.sin(2 * np.pi * (1 + i * 0.3) * time)[:, None]
        trans = np.stack([np.sin(3 * time + i), 0.1 * np.sin(7 * time), 2.0 * time], 1).astype(np.float32)
        seqs.append({"offsets": _system(phi, theta, trans, fps, basis), "theta": theta, "trans": trans, "phi": phi})
    params, report = DB.fit(seqs[:3], latent=3, ridges=(1e-8, 1e-4, 1e-1), fps=fps)
    assert report["ridge"] < 1e-1  # the exact system needs almost no regularisation
    for phi in (-1.0, 1.0):
        assert DB.spectral_radius(params, phi) < 1.0
    held = seqs[3]  # unseen phi and motion: the fat-dependent coefficients interpolate
    pred = np.asarray(DB.predict(params, held["theta"], held["trans"], fps, held["phi"]))
    err = np.mean(np.linalg.norm(pred - held["offsets"], axis=-1))
    scale = np.mean(np.linalg.norm(held["offsets"], axis=-1))
    assert err < 0.1 * scale
