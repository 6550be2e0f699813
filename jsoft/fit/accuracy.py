"""Synthetic sequences of a known truth, and the accuracy of a fit against it.

    seq = synthetic_sequence(body, 120, offsets_mm=8.0, noise_mm=1.0)   # meshes, beta, theta, trans, offsets
    acc = evaluate(body, fit_sequence(body, seq["meshes"]), seq)         # errors in mm and degrees

`project_out_rig` splits offsets into the part a pose (and shape) change could explain and the rest: the
part a fit of Eq. 4 cannot help absorbing into theta, and the linear prediction of `evaluate`'s
absorbed fraction.
"""
from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from jsoft.body import lbs
from jsoft.body.geometry import vertex_normals
from jsoft.body.model import Body
from jsoft.body.rotations import aa_to_matrix, geodesic_angle, matrix_to_aa
from jsoft.fit.driver import FitResult


def synthetic_sequence(body: Body, frames: int = 120, *, seed: int = 0, fps: float = 60.0, amplitude: float = 0.35,
                       offsets_mm: float = 0.0, noise_mm: float = 0.0, beta_scale: float = 1.0,
                       bump_radius: float = 0.05) -> dict:
    """Meshes of a known, smooth motion: LBS(T + Bs(beta) + Bp(theta) + offsets) + Gaussian noise.

    Joint angles are sums of slow sinusoids (0.3-1.5 Hz, up to `amplitude` rad); the root carries an
    arbitrary fixed orientation (any heading, tilted) plus a slow turn, and the body sits metres away
    from the origin. Offsets (peak `offsets_mm`) are six Gaussian bulges (`bump_radius` m) along the rest
    normals, oscillating at 2-5 Hz. Returns numpy arrays: meshes (T, V, 3), beta, theta (T, K, 3),
    trans (T, 3), offsets (T, V, 3).
    """
    rng = np.random.default_rng(seed)
    k, v = body.num_joints, body.num_vertices
    t = np.arange(frames) / fps
    freq = rng.uniform(0.3, 1.5, (1, k, 3))
    phase = rng.uniform(0, 2 * np.pi, (1, k, 3))
    amp = amplitude * rng.uniform(0.2, 1.0, (1, k, 3))
    theta = amp * np.sin(2 * np.pi * freq * t[:, None, None] + phase)
    tilt = aa_to_matrix(jnp.asarray(rng.normal(size=3) * 1.2, jnp.float32))
    turn = aa_to_matrix(jnp.asarray(np.stack([np.zeros_like(t), 0.8 * t, np.zeros_like(t)], 1), jnp.float32))
    theta[:, 0] = np.asarray(matrix_to_aa(tilt @ turn @ aa_to_matrix(jnp.asarray(0.3 * theta[:, 0], jnp.float32))))
    trans = np.asarray(rng.uniform(-3, 3, 3)) + np.stack([0.3 * np.sin(t), 0.05 * np.abs(np.sin(3 * t)), 0.2 * t], 1)
    beta = rng.normal(size=body.num_betas) * beta_scale
    offsets = np.zeros((frames, v, 3))
    if offsets_mm > 0:
        # Bulges along the surface normal (tissue moving in and out, not sliding: a sliding patch is
        # mostly a rigid motion the rig would explain), each wobbling at its own 2-5 Hz.
        rest = np.asarray(body.template, np.float64)
        normals = np.asarray(vertex_normals(jnp.asarray(body.template), np.asarray(body.faces)), np.float64)
        for _ in range(6):
            centre = rest[rng.integers(v)]
            bump = np.exp(-np.sum((rest - centre) ** 2, 1) / (2 * bump_radius ** 2))
            wave = np.sin(2 * np.pi * rng.uniform(2, 5) * t + rng.uniform(0, 2 * np.pi))
            offsets += wave[:, None, None] * bump[None, :, None] * normals[None]
        offsets *= offsets_mm * 1e-3 / max(np.linalg.norm(offsets, axis=-1).max(), 1e-12)
    f32 = lambda a: np.asarray(a, np.float32)
    meshes = np.asarray(jax.jit(lbs.skin)(body, f32(beta), f32(theta), f32(trans), f32(offsets)))
    if noise_mm > 0:
        meshes = meshes + rng.normal(size=meshes.shape) * noise_mm * 1e-3
    return {"meshes": f32(meshes), "beta": f32(beta), "theta": f32(theta), "trans": f32(trans), "offsets": f32(offsets)}


@partial(jax.jit, static_argnames=("with_beta",))
def rig_jacobian(body: Body, beta, theta, trans, with_beta: bool = False):
    """d skin / d (local rotation increments, trans[, beta]) at one pose: (V * 3, 3K + 3 [+ B]) metres per
    radian / metre. Its column space is the part of a world-space displacement a pose (and shape) change
    can explain."""
    rot0 = aa_to_matrix(jnp.asarray(theta, jnp.float32))

    def f(y):
        d, tr, b = y
        return lbs.skin(body, b, matrix_to_aa(rot0 @ aa_to_matrix(d)), trans + tr).reshape(-1)

    y0 = (jnp.zeros_like(rot0[..., 0]), jnp.zeros((3,), jnp.float32), jnp.asarray(beta, jnp.float32))
    jd, jt, jb_ = jax.jacfwd(f)(y0)
    cols = [jd.reshape(jd.shape[0], -1), jt] + ([jb_] if with_beta else [])
    return jnp.concatenate(cols, 1)


@partial(jax.jit, static_argnames=("with_beta",))
def project_out_rig(body: Body, beta, theta, trans, offsets, with_beta: bool = False):
    """The part of rest-space offsets (V, 3) whose skinned displacement no pose (and, with_beta, shape)
    change can explain: u = A Delta, u_perp = u - J J^+ u, Delta_perp = A^-1 u_perp. Also returns the
    fraction of |u|^2 that lies in the rig's span."""
    a_v, _ = lbs.vertex_transforms(body, beta, theta, trans)
    u = jnp.einsum("vij,vj->vi", a_v, offsets).reshape(-1)
    jac = rig_jacobian(body, beta, theta, trans, with_beta)
    coef, *_ = jnp.linalg.lstsq(jac, u)
    inside = jac @ coef
    u_perp = (u - inside).reshape(-1, 3)
    frac = jnp.sum(inside ** 2) / jnp.maximum(jnp.sum(u ** 2), 1e-30)
    return jnp.einsum("vij,vj->vi", lbs.inverse3(a_v), u_perp), frac


def regions_by_joint(body: Body) -> dict:
    """Vertex ids grouped by dominant skinning joint: {joint name: ids}."""
    dom = np.argmax(np.asarray(body.weights), 1)
    return {body.joint_names[j]: np.flatnonzero(dom == j) for j in range(body.num_joints) if (dom == j).any()}


def evaluate(body: Body, result: FitResult, truth: dict, *, span_frames: int = 8) -> dict:
    """Accuracy of a fit against the truth (a dict with beta, theta (T, K, 3), trans (T, 3) and optionally
    offsets (T, V, 3)), over the frames that are not flagged. Lengths in mm, angles in degrees.

    offset_error_mm_mean is the mean |Delta_fit - Delta_true| over vertices and frames; absorbed_fraction
    is sum |Delta_fit - Delta_true|^2 / sum |Delta_true|^2 (on noise-free meshes: the share of the
    offsets' energy that the fitted pose took away); rig_span_fraction is its linear prediction: the
    share of the skinned offsets' energy in the span of the rig's pose Jacobian at the true pose, on
    `span_frames` evenly spaced frames.
    """
    keep = ~result.flagged
    if not keep.any():
        return {"frames": 0, "flagged_frames": int(result.flagged.sum())}
    out = {"frames": int(keep.sum()), "flagged_frames": int(result.flagged.sum()),
           "residual_mm_mean": float(np.nanmean(result.residual_mm[keep])),
           "beta_error_mean": float(np.mean(np.abs(result.beta - truth["beta"]))),
           "beta_error_max": float(np.max(np.abs(result.beta - truth["beta"])))}
    r_fit = aa_to_matrix(jnp.asarray(result.theta[keep]))
    r_true = aa_to_matrix(jnp.asarray(truth["theta"][keep], jnp.float32))
    ang = np.degrees(np.asarray(geodesic_angle(r_fit, r_true)))  # (T, K)
    out["joint_angle_error_deg_mean"] = float(ang[:, 1:].mean()) if ang.shape[1] > 1 else 0.0
    out["root_angle_error_deg_mean"] = float(ang[:, 0].mean())
    out["trans_error_mm_mean"] = float(np.linalg.norm(result.trans[keep] - truth["trans"][keep], axis=-1).mean() * 1e3)
    if truth.get("offsets") is not None:
        d_true = np.asarray(truth["offsets"], np.float32)[keep]
        err = result.offsets[keep] - d_true
        out["offset_true_mm_mean"] = float(np.linalg.norm(d_true, axis=-1).mean() * 1e3)
        out["offset_error_mm_mean"] = float(np.linalg.norm(err, axis=-1).mean() * 1e3)
        out["offset_error_mm_p99"] = float(np.percentile(np.linalg.norm(err, axis=-1), 99) * 1e3)
        energy = float(np.sum(d_true.astype(np.float64) ** 2))
        out["absorbed_fraction"] = float(np.sum(err.astype(np.float64) ** 2) / energy) if energy > 0 else 0.0
        if energy > 0 and span_frames > 0:
            ids = np.flatnonzero(keep)[np.unique(np.linspace(0, keep.sum() - 1, min(span_frames, keep.sum())).round().astype(int))]
            fr = [float(project_out_rig(body, jnp.asarray(truth["beta"]), jnp.asarray(truth["theta"][i]),
                                        jnp.asarray(truth["trans"][i]), jnp.asarray(truth["offsets"][i]))[1]) for i in ids]
            out["rig_span_fraction"] = float(np.mean(fr))
        regions = {}
        for name, ids in regions_by_joint(body).items():
            regions[name] = {"vertices": len(ids),
                             "offset_true_mm": float(np.linalg.norm(d_true[:, ids], axis=-1).mean() * 1e3),
                             "offset_error_mm": float(np.linalg.norm(err[:, ids], axis=-1).mean() * 1e3)}
        out["regions"] = regions
    return out
