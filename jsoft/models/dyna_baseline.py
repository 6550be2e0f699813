"""A Dyna-style baseline (after Pons-Moll et al. 2015): a linear, second-order autoregressive model of
soft-tissue offsets in a PCA subspace, with fat-dependent coefficients.

    z_t = A1(phi) z_{t-1} + A2(phi) z_{t-2} + B(phi) x_t + c(phi),    M(phi) = M0 + phi M1
z: PCA coefficients of the offsets; x_t: root velocity and acceleration in the root frame and joint
angular velocities and accelerations; phi: the body's standardised fatness. Fitted by ridge least
squares with teacher forcing (true z_{t-1}, z_{t-2}); the ridge weight is chosen on free-running
rollouts (the model feeds itself, as at test time), and candidate models whose AR part is unstable for
any phi in the training range are rejected.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jsoft.body.rotations import aa_to_matrix, matrix_to_aa
from jsoft.chunks import framewise, pad_rows
from jsoft.models import pca as pca_lib


def motion_inputs(theta, trans, fps: float):
    """x_t (T, 6 + 6K): root velocity/acceleration in the root frame, joint angular velocity/acceleration.

    theta (T, K, 3) axis-angle, trans (T, 3) metres. Angular velocities come from the relative rotation
    of consecutive frames (rad/s, in each joint's parent frame), so they have no wrap-around at pi.
    """
    theta = np.asarray(theta, np.float32)
    trans = np.asarray(trans, np.float32)
    rot = framewise(aa_to_matrix, theta, chunk=1024)  # one compile for every length (eager: ~50 per clip)
    vel = np.gradient(trans, 1.0 / fps, axis=0)
    acc = np.gradient(vel, 1.0 / fps, axis=0)
    root_t = np.swapaxes(rot[:, 0], -1, -2)
    lin = np.concatenate([np.einsum("tij,tj->ti", root_t, vel), np.einsum("tij,tj->ti", root_t, acc)], 1)
    rel = np.swapaxes(rot[:-1], -1, -2) @ rot[1:]
    w = framewise(matrix_to_aa, rel, chunk=1024) * fps  # (T-1, K, 3)
    w = np.concatenate([w[:1], w], 0)
    dw = np.gradient(w, 1.0 / fps, axis=0)
    return np.concatenate([lin, w.reshape(len(w), -1), dw.reshape(len(dw), -1)], 1).astype(np.float32)


def _features(z1, z2, x, phi):
    """Design rows [z_{t-1}, z_{t-2}, x_t, 1] and the same times phi: (..., 2 (2L + X + 1))."""
    base = np.concatenate([z1, z2, x, np.ones(x.shape[:-1] + (1,), x.dtype)], -1)
    return np.concatenate([base, base * phi[..., None]], -1)


def _unpack(w, latent, nx):
    """Weights (2 (2L + X + 1), L) -> {"A1","A2","B","c"} each with a [0] and a phi-slope [1] part."""
    n = 2 * latent + nx + 1
    out = {}
    for i, part in enumerate((w[:n], w[n:])):
        out[f"A1_{i}"] = part[:latent].T
        out[f"A2_{i}"] = part[latent:2 * latent].T
        out[f"B_{i}"] = part[2 * latent:2 * latent + nx].T
        out[f"c_{i}"] = part[-1]
    return out


def ar_spectral_radius(a) -> float:
    """Largest |eigenvalue| of the companion matrix of z_t = sum_k A_k z_{t-k}, a (order, L, L): < 1 is stable."""
    a = np.asarray(a, np.float64)
    order, n = a.shape[0], a.shape[1]
    comp = np.zeros((order * n, order * n))
    comp[:n] = np.concatenate(list(a), 1)
    comp[n:, :-n] = np.eye((order - 1) * n)
    return float(np.max(np.abs(np.linalg.eigvals(comp))))


def spectral_radius(params, phi: float) -> float:
    """Largest |eigenvalue| of the AR companion matrix [[A1, A2], [I, 0]] at fatness phi."""
    a1 = np.asarray(params["A1_0"]) + phi * np.asarray(params["A1_1"])
    a2 = np.asarray(params["A2_0"]) + phi * np.asarray(params["A2_1"])
    return ar_spectral_radius(np.stack([a1, a2]))


def rollout_codes(params, x, phi, z_init=None):
    """Free-running rollout: x (T, X), phi scalar -> z (T, L); z_{-1} = z_{-2} = z_init (PCA mean code 0)."""
    m = lambda k: params[f"{k}_0"] + phi * params[f"{k}_1"]  # noqa: E731
    a1, a2, b, c = m("A1"), m("A2"), m("B"), m("c")
    latent = a1.shape[0]
    z0 = jnp.zeros(latent) if z_init is None else z_init
    # Causal, so padding the end changes no earlier code: one compile per 256-frame length class.
    t = int(np.shape(x)[0])
    return _scan_codes(a1, a2, b, c, jnp.asarray(pad_rows(np.asarray(x), -(-t // 256) * 256)), z0)[:t]


@jax.jit
def _scan_codes(a1, a2, b, c, x, z0):
    def step(carry, xt):
        z1, z2 = carry
        z = a1 @ z1 + a2 @ z2 + b @ xt + c
        return (z, z1), z

    return jax.lax.scan(step, (z0, z0), x)[1]


def predict(params, theta, trans, fps: float, phi: float):
    """Offsets (T, V, 3) for one sequence from its motion and the body's fatness."""
    x = (motion_inputs(theta, trans, fps) - np.asarray(params["x_mean"])) / np.asarray(params["x_std"])
    ar = {k: jnp.asarray(v) for k, v in params.items() if k[:2] in ("A1", "A2") or k[0] in "Bc"}
    z = rollout_codes(ar, jnp.asarray(x), float(phi))
    return pca_lib.decode(params["pca"], z).reshape(len(x), -1, 3)


def fit(sequences, latent: int = 50, ridges=(1e-2, 1e-1, 1.0, 10.0, 100.0), fps: float = 60.0,
        max_radius: float = 0.999, key=None):
    """Fit on sequences = [{"offsets" (T, V, 3), "theta" (T, K, 3), "trans" (T, 3), "phi" float}, ...].

    Returns (params, report) with the chosen ridge weight, the rollout error (mm) of each candidate and
    the AR spectral radius at the extremes of the training phi range.
    """
    offsets = np.concatenate([np.asarray(s["offsets"], np.float32).reshape(len(s["offsets"]), -1) for s in sequences])
    pca = pca_lib.fit(jnp.asarray(offsets), latent, key=key)
    xs = [motion_inputs(s["theta"], s["trans"], fps) for s in sequences]
    x_all = np.concatenate(xs)
    x_mean, x_std = x_all.mean(0), x_all.std(0) + 1e-3
    rows, targets = [], []
    codes = []
    for s, x in zip(sequences, xs):
        z = np.asarray(pca_lib.encode(pca, jnp.asarray(np.asarray(s["offsets"], np.float32).reshape(len(x), -1))))
        codes.append(z)
        xn = (x - x_mean) / x_std
        phi = np.full(len(x) - 2, float(s["phi"]), np.float32)
        rows.append(_features(z[1:-1], z[:-2], xn[2:], phi))
        targets.append(z[2:])
    f = np.concatenate(rows).astype(np.float64)
    y = np.concatenate(targets).astype(np.float64)
    gram, rhs = f.T @ f, f.T @ y
    scale = np.trace(gram) / len(gram)
    phis = [float(s["phi"]) for s in sequences]
    report = {"candidates": []}
    best = None
    for lam in ridges:
        w = np.linalg.solve(gram + lam * scale * np.eye(len(gram)), rhs)
        ar = _unpack(w.astype(np.float32), latent, x_all.shape[1])
        radius = max(spectral_radius(ar, p) for p in (min(phis), max(phis)))
        errs = []
        if radius < max_radius:
            arj = {k: jnp.asarray(v) for k, v in ar.items()}
            for s, x, z in zip(sequences, xs, codes):
                zr = rollout_codes(arj, jnp.asarray((x - x_mean) / x_std), float(s["phi"]))
                rec = np.asarray(pca_lib.decode(pca, zr)).reshape(len(x), -1, 3)
                errs.append(np.mean(np.linalg.norm(rec - np.asarray(s["offsets"]), axis=-1)) * 1000)
        err = float(np.mean(errs)) if errs else float("inf")
        report["candidates"].append({"ridge": lam, "rollout_mm": err, "spectral_radius": radius})
        if best is None or err < best[0]:
            best = (err, lam, ar)
    err, lam, ar = best
    if not np.isfinite(err):
        raise FloatingPointError("every ridge weight gave an unstable AR model; widen `ridges`")
    report.update({"ridge": lam, "rollout_mm": err, "phi_range": [min(phis), max(phis)]})
    params = {**{k: jnp.asarray(v) for k, v in ar.items()}, "pca": pca,
              "x_mean": jnp.asarray(x_mean), "x_std": jnp.asarray(x_std)}
    return params, report
