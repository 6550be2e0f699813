"""Mesh geometry on (..., V, 3) vertex arrays: normals, volume, stature, neighbourhoods."""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def face_normals(vertices, faces, normalize: bool = True):
    """(..., V, 3), (F, 3) -> (..., F, 3) face normals (unit length unless normalize=False: then 2 x area)."""
    v0 = vertices[..., faces[:, 0], :]
    n = jnp.cross(vertices[..., faces[:, 1], :] - v0, vertices[..., faces[:, 2], :] - v0)
    if not normalize:
        return n
    return n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), 1e-12)


def vertex_normals(vertices, faces):
    """(..., V, 3) -> (..., V, 3) area-weighted unit vertex normals."""
    fn = face_normals(vertices, faces, normalize=False)
    v = vertices.shape[-2]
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
