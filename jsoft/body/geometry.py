"""Mesh geometry on (..., V, 3) vertex arrays: normals, volume, stature, neighbourhoods."""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np


def incidence(flat: np.ndarray, num_vertices: int) -> np.ndarray:
    """(V, K) int32 table: for each vertex the positions in `flat` that hold it, padded with len(flat)."""
    order = np.argsort(flat, kind="stable")
    counts = np.bincount(flat, minlength=num_vertices)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    table = np.full((num_vertices, max(int(counts.max(initial=0)), 1)), len(flat), np.int32)
    for k in range(table.shape[1]):
        has = counts > k
        table[has, k] = order[start[has] + k]
    return table


def _cross(a, b, axis: int):
    a0, a1, a2 = (jnp.take(a, i, axis=axis) for i in range(3))
    b0, b1, b2 = (jnp.take(b, i, axis=axis) for i in range(3))
    return jnp.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis)


def _unit(n, axis: int):
    """n / |n| and 1 / |n| along `axis`; zero (with a zero, not NaN, gradient) where |n| ~ 0.

    max(|n|, eps) is not enough: the chain rule multiplies the floor's zero derivative by the
    root's infinite one, which gives NaN; both `where`s are needed. |n| = 2 x area, so faces below
    ~1e-12 m^2 count as degenerate.
    """
    sq = jnp.sum(n * n, axis=axis, keepdims=True)
    ok = sq > 1e-24
    r = jnp.where(ok, jax.lax.rsqrt(jnp.where(ok, sq, 1.0)), 0.0)
    return n * r, r


@functools.lru_cache(maxsize=8)
def _unit_normals_op(key: bytes, num_faces: int, num_vertices: int):
    """Unit face normals (V, 3, N) -> (F, 3, N) with a hand-written backward pass (per topology).

    Autodiff of the indexing gives a scatter-add, and of the slicing many unfused passes; on CPU
    that made the normal term of the autoencoder loss cost 7x the rest of a training step. Here the
    batch is the fast axis and the backward pass sums per-corner cotangents through a padded
    vertex-to-corner table, which is a gather. Reverse mode only (custom_vjp).
    """
    flat = np.frombuffer(key, np.int32)
    table = incidence(flat, num_vertices)

    def forward(xt):
        c = xt[flat].reshape((num_faces, 3) + xt.shape[1:])  # (F, corner, xyz, N)
        a, b = c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]
        u, r = _unit(_cross(a, b, 1), 1)
        return u, (a, b, u, r)

    @jax.custom_vjp
    def unit_normals(xt):
        return forward(xt)[0]

    def bwd(res, ct):
        a, b, u, r = res
        g = (ct - u * jnp.sum(u * ct, axis=1, keepdims=True)) * r  # through n / |n|
        ga, gb = _cross(b, g, 1), _cross(g, a, 1)  # through a x b
        corner = jnp.stack([-(ga + gb), ga, gb], 1).reshape((3 * num_faces,) + ct.shape[1:])
        pad = jnp.concatenate([corner, jnp.zeros((1,) + corner.shape[1:], corner.dtype)], 0)
        out = pad[table[:, 0]]
        for k in range(1, table.shape[1]):  # K gathers of (V, 3, N): no (V, K, 3, N) intermediate
            out = out + pad[table[:, k]]
        return (out,)

    unit_normals.defvjp(forward, bwd)
    return unit_normals


def face_normals(vertices, faces, normalize: bool = True):
    """(..., V, 3), (F, 3) -> (..., F, 3) face normals (unit length unless normalize=False: then 2 x area).

    A zero-area face gets a zero normal and a zero gradient. With concrete faces (NumPy, or a JAX
    array that is not traced) the unit normals have a fast hand-written backward pass
    (reverse-mode only); faces traced under jit use plain autodiff.
    """
    vertices = jnp.asarray(vertices)
    if normalize and not isinstance(faces, jax.core.Tracer):
        f = np.ascontiguousarray(np.asarray(faces), np.int32)
        lead = vertices.shape[:-2]
        xt = jnp.moveaxis(vertices.reshape((-1,) + vertices.shape[-2:]), 0, -1)  # (V, 3, N)
        u = _unit_normals_op(f.tobytes(), f.shape[0], vertices.shape[-2])(xt)
        return jnp.moveaxis(u, -1, 0).reshape(lead + u.shape[:2])
    v0 = vertices[..., faces[:, 0], :]
    n = jnp.cross(vertices[..., faces[:, 1], :] - v0, vertices[..., faces[:, 2], :] - v0)
    return _unit(n, -1)[0] if normalize else n


def vertex_normals(vertices, faces):
    """(..., V, 3) -> (..., V, 3) area-weighted unit vertex normals."""
    fn = face_normals(vertices, faces, normalize=False)
    n = jnp.zeros(vertices.shape, fn.dtype)
    for k in range(3):
        n = n.at[..., faces[:, k], :].add(fn)
    return n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), 1e-12)


def volume(vertices, faces):
    """Enclosed volume (..., ) in cubic units of a closed, outward-oriented mesh (divergence theorem)."""
    v0, v1, v2 = (vertices[..., faces[:, k], :] for k in range(3))
    return jnp.sum(jnp.einsum("...i,...i->...", v0, jnp.cross(v1, v2)), axis=-1) / 6.0


def stature(vertices, up: int = 1):
    """Height along the up axis (..., ): max - min vertex coordinate."""
    return jnp.max(vertices[..., up], axis=-1) - jnp.min(vertices[..., up], axis=-1)


def edges(faces) -> np.ndarray:
    """Unique undirected edges (E, 2) of a triangle mesh, each as (low, high) vertex ids."""
    f = np.asarray(faces)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


def neighbours(faces, num_vertices: int, max_degree: int | None = None):
    """Fixed-degree neighbour table for gathers: (idx (V, D) int32, mask (V, D) bool).

    Gathers on a padded table are much faster than scatters on CPU; padding slots point at the vertex
    itself and are masked out.
    """
    e = edges(faces)
    both = np.concatenate([e, e[:, ::-1]])
    both = both[np.argsort(both[:, 0], kind="stable")]
    counts = np.bincount(both[:, 0], minlength=num_vertices)
    d = int(counts.max()) if max_degree is None else max_degree
    idx = np.repeat(np.arange(num_vertices)[:, None], d, axis=1).astype(np.int32)
    mask = np.zeros((num_vertices, d), bool)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    for k in range(d):
        has = counts > k
        idx[has, k] = both[start[has] + k, 1]
        mask[has, k] = True
    return idx, mask
