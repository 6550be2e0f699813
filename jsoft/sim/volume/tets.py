"""The tetrahedral flesh layer of one body shape: the skin, L layers of prisms, 3 tets per prism.

Built from the shaped rest mesh alone (docs/measurements/volume.md): each skin vertex v_i is moved inwards
along its area-weighted normal n_i by its tissue thickness h_i, giving L + 1 node layers
p_(l V + i) = v_i - (l / L) h_i n_i (l = 0 the skin, l = L the inner surface the flesh hangs on). Every face
and layer gives one prism, split into 3 tets by a rule on the vertex ids: with the face's ids sorted
a < b < c and primes on the inner layer, (a, b, c, a'), (b, c, a', b'), (c, a', b', c'). The side quad on an
edge (i, j) then always gets the diagonal from max(i, j) outside to min(i, j) inside, so the two prisms
that share it agree and the mesh is conforming without a mesher.

Before the layers are built, h_i is limited by the surface's curvature (an inward offset of a convex patch
of radius r folds at h = r): h_i <= fold x r_i, with r_i the smallest radius measured on its edges.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from jsoft.errors import InputError


class Flesh(NamedTuple):
    """The tet mesh of one shape (NumPy, float64 geometry).

    nodes (n, 3) rest positions, node l V + i of vertex i in layer l; tets (T, 4) int32 node ids with
    positive rest volume; vertex (n,) the skin vertex of each node (it inherits that vertex's skinning);
    layer (n,) 0 = skin .. L = inner surface; thickness (V,) h after the fold limit, m; clipped: vertices
    whose thickness the fold limit reduced; rest_inv (T, 3, 3) Dm^-1 (Dm = edge vectors as columns);
    volume (T,) rest volumes, m^3.
    """

    nodes: np.ndarray
    tets: np.ndarray
    vertex: np.ndarray
    layer: np.ndarray
    thickness: np.ndarray
    clipped: int
    rest_inv: np.ndarray
    volume: np.ndarray


def check_watertight(faces, name: str) -> None:
    """Raise InputError unless every edge has exactly two faces that traverse it in opposite directions."""
    f = np.asarray(faces, np.int64)
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    n = int(directed.max()) + 1
    key = directed[:, 0] * n + directed[:, 1]
    rev = directed[:, 1] * n + directed[:, 0]
    uniq, counts = np.unique(key, return_counts=True)
    open_or_flipped = (counts > 1).any() or not np.isin(rev, uniq).all()
    if open_or_flipped:
        raise InputError(None, f"body {name}: the skin is not a closed, consistently oriented surface "
                         "(an edge without its opposite half-edge), so no flesh layer can be built under it",
                         "a watertight body; close the holes or use the surface model (membrane)")


def fold_radius(vertices, normals, faces) -> np.ndarray:
    """(V,) the smallest convex curvature radius on each vertex's edges, m (inf where nothing is convex).

    On edge (i, j), kappa = (n_i - n_j).(v_i - v_j) / |v_i - v_j|^2 is the normal curvature along it
    (positive where the surface bends away from the outward normal, i.e. convex).
    """
    f = np.asarray(faces)
    e = np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1), axis=0)
    d = vertices[e[:, 0]] - vertices[e[:, 1]]
    dn = normals[e[:, 0]] - normals[e[:, 1]]
    kappa = np.einsum("ec,ec->e", dn, d) / np.maximum(np.einsum("ec,ec->e", d, d), 1e-18)
    k = np.zeros(len(vertices))
    np.maximum.at(k, e[:, 0], kappa)
    np.maximum.at(k, e[:, 1], kappa)
    return np.where(k > 0, 1.0 / np.maximum(k, 1e-12), np.inf)


def prism_tets(faces, num_vertices: int, layers: int) -> np.ndarray:
    """(3 F L, 4) int32 node ids of the split prisms (module docstring), orientation not yet fixed."""
    s = np.sort(np.asarray(faces, np.int64), axis=1)
    a, b, c = s[:, 0], s[:, 1], s[:, 2]
    out = []
    for l in range(layers):
        o, i = l * num_vertices, (l + 1) * num_vertices
        out += [np.stack([a + o, b + o, c + o, a + i], 1), np.stack([b + o, c + o, a + i, b + i], 1),
                np.stack([c + o, a + i, b + i, c + i], 1)]
    return np.concatenate(out).astype(np.int32)


def signed_volumes(nodes, tets) -> np.ndarray:
    """(T,) det[x1 - x0, x2 - x0, x3 - x0] / 6."""
    x = nodes[tets]
    return np.einsum("tc,tc->t", np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]), x[:, 3] - x[:, 0]) / 6.0


def build(vertices, normals, faces, thickness, layers: int = 1, fold: float = 0.5, name: str = "body") -> Flesh:
    """The flesh layer under a shaped rest skin.

    vertices (V, 3), normals (V, 3) outward unit normals, faces (F, 3) outward counter-clockwise,
    thickness (V,) h_i > 0 in metres; layers L >= 1; fold: h_i <= fold x (fold radius). The tets are
    oriented to positive volume by the rule's parity (not by their measured sign, which is checked later
    by `check`).
    """
    v = np.asarray(vertices, np.float64)
    n = np.asarray(normals, np.float64)
    if layers < 1:
        raise InputError(None, f"body {name}: {layers} flesh layers", "layers >= 1")
    check_watertight(faces, name)
    h0 = np.asarray(thickness, np.float64)
    h = np.minimum(h0, fold * fold_radius(v, n, faces))
    steps = np.arange(layers + 1, dtype=np.float64) / layers
    nodes = (v[None] - steps[:, None, None] * (h[:, None] * n)[None]).reshape(-1, 3)
    tets = prism_tets(faces, len(v), layers)
    # The outer face (a, b, c) of the first tet of a prism is the skin face itself when the sort was an
    # even permutation of (f0, f1, f2): then the apex a' lies inside, behind an outward face, and the
    # volume is negative. Odd permutations flip it. All three tets of a prism share the parity.
    f = np.asarray(faces, np.int64)
    order = np.argsort(f, axis=1)
    parity = np.array([1, -1, -1, 1, 1, -1])[[_perm_index(o) for o in order]]  # +1 even, -1 odd
    flip = np.tile(parity > 0, 3 * layers)
    tets[flip] = tets[flip][:, [1, 0, 2, 3]]
    x = nodes[tets]
    dm = np.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]], axis=-1)
    vol = np.linalg.det(dm) / 6.0
    safe = np.where(np.abs(vol)[:, None, None] > 1e-15, dm, np.eye(3))
    return Flesh(nodes, tets, np.tile(np.arange(len(v), dtype=np.int32), layers + 1),
                 np.repeat(np.arange(layers + 1, dtype=np.int32), len(v)), h, int((h < h0 - 1e-12).sum()),
                 np.linalg.inv(safe), vol)


_PERMS = [(0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)]


def _perm_index(order) -> int:
    return _PERMS.index(tuple(int(i) for i in order))


def quality(flesh: Flesh) -> np.ndarray:
    """(T,) 6 sqrt(2) V / l_rms^3: 1 for a regular tet, 0 for a flat one, negative when inverted."""
    x = flesh.nodes[flesh.tets]
    pairs = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    l2 = np.mean([np.sum((x[:, i] - x[:, j]) ** 2, -1) for i, j in pairs], axis=0)
    return 6.0 * np.sqrt(2.0) * flesh.volume / np.maximum(l2, 1e-30) ** 1.5


def check(flesh: Flesh, keep=None, name: str = "body", min_quality: float = 0.02) -> None:
    """Raise a one-line InputError when a kept tet is inverted or nearly flat at rest (keep (T,) bool)."""
    q = quality(flesh)
    keep = np.ones(len(q), bool) if keep is None else np.asarray(keep, bool)
    bad = keep & ~(q > min_quality)
    if bad.any():
        t = int(np.argmax(bad))
        vid = int(flesh.vertex[flesh.tets[t, 0]])
        kind = "inverted" if q[t] <= 0 else "degenerate"
        raise InputError(None, f"body {name}: {int(bad.sum())} of {int(keep.sum())} flesh tets are inverted or "
                         f"degenerate at rest (first: a {kind} tet under vertex {vid}, quality {q[t]:.3g})",
                         "fewer layers or thinner tissue (VolumeConfig.layers, min_thickness, fold)")
