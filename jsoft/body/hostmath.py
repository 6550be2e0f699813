"""Host-side float64 NumPy body maths: the twins of `jsoft.body.lbs` for code that runs once per shape
or per clip (region painting, the simulator's motion preprocessing, the body builder, retargeting).

Eager JAX would compile every small op for every new batch size, and the simulator's second
differences of joint transforms must not lose digits, so these stay in float64 NumPy. Conventions are
those of `jsoft.body.lbs`: local rotations in world-aligned joint frames, parents before children,
the root pivots about its rest joint J_0, the posed pelvis is J_0 + trans. Units: metres, radians.
"""
from __future__ import annotations

import numpy as np


def rodrigues(aa) -> np.ndarray:
    """Axis-angle (..., 3) -> rotation matrices (..., 3, 3), float64 (series near 0)."""
    aa = np.asarray(aa, np.float64)
    t2 = np.sum(aa * aa, -1)[..., None, None]
    small = t2 < 1e-8
    t = np.sqrt(np.where(small, 1.0, t2))
    a = np.where(small, 1.0 - t2 / 6.0, np.sin(t) / t)
    b = np.where(small, 0.5 - t2 / 24.0, (1.0 - np.cos(t)) / np.where(small, 1.0, t2))
    x, y, z = aa[..., 0], aa[..., 1], aa[..., 2]
    o = np.zeros_like(x)
    k = np.stack([np.stack([o, -z, y], -1), np.stack([z, o, -x], -1), np.stack([-y, x, o], -1)], -2)
    return np.eye(3) + a * k + b * (k @ k)


def shaped(body, beta) -> np.ndarray:
    """Rest vertices T + Bs(beta): beta (B,) -> (V, 3), or (N, B) -> (N, V, 3)."""
    beta = np.asarray(beta, np.float64)
    dirs = np.asarray(body.shapedirs, np.float64)
    return np.asarray(body.template, np.float64) + np.einsum("vcb,...b->...vc", dirs, beta)


def joints(body, beta) -> np.ndarray:
    """Rest joints J(beta) (K, 3) of one shape beta (B,)."""
    return np.asarray(body.j_template, np.float64) + np.einsum("kcb,b->kc", np.asarray(body.j_shapedirs, np.float64),
                                                               np.asarray(beta, np.float64))


def forward_kinematics(parents, rot, rest) -> tuple[np.ndarray, np.ndarray]:
    """Global rotations G (..., K, 3, 3) and joint positions P (..., K, 3) from local rotations rot
    (..., K, 3, 3) and rest joints rest (K, 3); the root sits at its rest joint (no translation)."""
    rot = np.asarray(rot, np.float64)
    g = np.empty_like(rot)
    p = np.empty(rot.shape[:-2] + (3,))
    for j, par in enumerate(parents):  # parents come first, so one pass suffices
        if par < 0:
            g[..., j, :, :], p[..., j, :] = rot[..., j, :, :], rest[j]
        else:
            g[..., j, :, :] = g[..., par, :, :] @ rot[..., j, :, :]
            p[..., j, :] = p[..., par, :] + g[..., par, :, :] @ (rest[j] - rest[par])
    return g, p


def joint_affines(body, beta, theta, trans) -> tuple[np.ndarray, np.ndarray]:
    """Per-joint skinning transforms x = G v + t of every frame: theta (T, K, 3), trans (T, 3) ->
    G (T, K, 3, 3), t (T, K, 3); the maths of `jsoft.body.lbs.joint_transforms`."""
    rest = joints(body, beta)
    g, p = forward_kinematics(body.parents, rodrigues(theta), rest)
    t = p - np.einsum("tkij,kj->tki", g, rest) + np.asarray(trans, np.float64)[:, None, :]
    return g, t


def face_normals(vertices, faces, normalize: bool = True) -> np.ndarray:
    """Face normals (F, 3) of one counter-clockwise mesh (V, 3): unit (outward), or 2 x area long."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30) if normalize else n


def vertex_normals(vertices, faces) -> np.ndarray:
    """Area-weighted unit vertex normals (V, 3) of one mesh (V, 3)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces)
    fn = face_normals(v, f, normalize=False)
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def volume(vertices, faces) -> np.ndarray:
    """Enclosed volume (...,) of closed, outward-oriented meshes (..., V, 3) (divergence theorem)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces)
    a, b, c = v[..., f[:, 0], :], v[..., f[:, 1], :], v[..., f[:, 2], :]
    return np.einsum("...fi,...fi->...f", a, np.cross(b, c)).sum(-1) / 6.0


def fat_proxy(vertices, faces) -> np.ndarray:
    """Volume / stature^2 (...,) of rest meshes (..., V, 3) in kg/m^2 at 1 kg/L: a BMI-like number that
    does not grow with height (Y up)."""
    v = np.asarray(vertices, np.float64)
    height = v[..., 1].max(-1) - v[..., 1].min(-1)
    return 1000.0 * volume(v, faces) / height ** 2
