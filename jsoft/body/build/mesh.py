"""Triangle-mesh operations of the build (NumPy): triangulate, decimate a half mesh, mirror and weld it,
project points onto a surface and carry values across by barycentric maps."""
from __future__ import annotations

import heapq
import itertools

import numpy as np


def triangulate(vertices: np.ndarray, quads: np.ndarray) -> np.ndarray:
    """(Q, 4) quads -> (2Q, 3) triangles, each quad cut along its shorter diagonal (keeps orientation)."""
    v = vertices[quads]
    d02 = np.linalg.norm(v[:, 0] - v[:, 2], axis=1)
    d13 = np.linalg.norm(v[:, 1] - v[:, 3], axis=1)
    cut02 = (d02 <= d13)[:, None]
    t1 = np.where(cut02, quads[:, [0, 1, 2]], quads[:, [0, 1, 3]])
    t2 = np.where(cut02, quads[:, [0, 2, 3]], quads[:, [1, 2, 3]])
    return np.concatenate([t1, t2])


def boundary_edges(faces: np.ndarray) -> np.ndarray:
    """Edges used by exactly one triangle, (E, 2) sorted vertex pairs."""
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    uniq, count = np.unique(e, axis=0, return_counts=True)
    return uniq[count == 1]


def _plane_quadrics(p: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted face-plane quadrics accumulated on vertices, (N, 4, 4)."""
    a, b, c = p[faces[:, 0]], p[faces[:, 1]], p[faces[:, 2]]
    n = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(n, axis=1)
    n = n / np.maximum(2 * area, 1e-20)[:, None]
    plane = np.concatenate([n, -np.sum(n * a, axis=1, keepdims=True)], axis=1)
    k = area[:, None, None] * plane[:, :, None] * plane[:, None, :]
    q = np.zeros((len(p), 4, 4))
    for j in range(3):
        np.add.at(q, faces[:, j], k)
    return q


def decimate_half(points: np.ndarray, faces: np.ndarray, target_full: int, boundary_weight: float = 10.0,
                  uniformity: float = 0.0):
    """Quadric-error edge collapse of a half mesh whose boundary lies on the plane x = 0.

    points (N, 3), faces (F, 3) of the x >= 0 half. Boundary vertices stay on x = 0 and only collapse
    along boundary edges, so mirroring the result and welding the boundary gives a closed surface.
    Collapses stop once the mirrored mesh would have at most `target_full` vertices. `uniformity`
    (dimensionless: quadric costs are area x distance^2, m^4) adds uniformity * edge_length^4 to each
    collapse cost, trading a little surface accuracy
    for evener triangles (fewer vertices spent on ears and fingers, more on the soft body).
    Returns (points (n, 3), faces (f, 3), on_midline (n,) bool), compacted.
    """
    p = points.astype(np.float64).copy()
    faces = [list(map(int, f)) for f in faces]
    n = len(p)
    on_mid = np.zeros(n, bool)
    bedges = boundary_edges(np.asarray(faces))
    on_mid[bedges.ravel()] = True
    if np.abs(p[on_mid, 0]).max() > 1e-9:
        raise ValueError("the half mesh has a boundary off the x = 0 plane")
    quad = _plane_quadrics(p, np.asarray(faces))
    # Keep the midline profile (nose, chin, navel): planes through each boundary edge, normal in y-z.
    e = p[bedges[:, 1]] - p[bedges[:, 0]]
    m = np.cross(e, [1.0, 0.0, 0.0])
    length2 = np.sum(e * e, axis=1)
    m /= np.maximum(np.linalg.norm(m, axis=1), 1e-20)[:, None]
    plane = np.concatenate([m, -np.sum(m * p[bedges[:, 0]], axis=1, keepdims=True)], axis=1)
    k = boundary_weight * length2[:, None, None] * plane[:, :, None] * plane[:, None, :]
    for j in range(2):
        np.add.at(quad, bedges[:, j], k)

    vf = [set() for _ in range(n)]
    for fi, f in enumerate(faces):
        for v in f:
            vf[v].add(fi)
    nbr = [set() for _ in range(n)]
    for a, b, c in faces:
        nbr[a] |= {b, c}
        nbr[b] |= {a, c}
        nbr[c] |= {a, b}
    alive_f = np.ones(len(faces), bool)
    alive_v = np.ones(n, bool)
    stamp = np.zeros(n, np.int64)
    n_half, n_mid = n, int(on_mid.sum())
    tick = itertools.count()  # tie-breaker so heap entries never compare their position arrays

    def placement(a: int, b: int):
        """(cost, position) of collapsing edge a-b, or None when the collapse is not allowed."""
        if on_mid[a] and on_mid[b] and len(vf[a] & vf[b]) != 1:
            return None  # an interior chord between two midline vertices would pinch the surface
        q = quad[a] + quad[b]
        cands = [p[a], p[b], 0.5 * (p[a] + p[b])]
        if on_mid[a] or on_mid[b]:
            try:
                yz = np.linalg.solve(q[1:3, 1:3], -q[1:3, 3])
                cands.append(np.array([0.0, yz[0], yz[1]]))
            except np.linalg.LinAlgError:
                pass
            cands = [np.array([0.0, c[1], c[2]]) for c in cands]
        else:
            try:
                if abs(np.linalg.det(q[:3, :3])) > 1e-12:
                    cands.append(np.linalg.solve(q[:3, :3], -q[:3, 3]))
            except np.linalg.LinAlgError:
                pass
        reach = np.linalg.norm(p[a] - p[b])
        best = None
        for c in cands:
            if np.linalg.norm(c - 0.5 * (p[a] + p[b])) > reach:
                continue  # an "optimum" far off the edge is a near-singular quadric, not a good vertex
            h = np.append(c, 1.0)
            cost = float(h @ q @ h) + uniformity * reach ** 4
            if best is None or cost < best[0]:
                best = (cost, c)
        return best

    def push(heap, a: int, b: int):
        if a > b:
            a, b = b, a
        got = placement(a, b)
        if got is not None:
            heapq.heappush(heap, (max(got[0], 0.0), next(tick), a, b, int(stamp[a]), int(stamp[b]), got[1]))

    def collapse_ok(a: int, b: int, c: np.ndarray) -> bool:
        shared = vf[a] & vf[b]
        apex = {v for fi in shared for v in faces[fi]} - {a, b}
        if (nbr[a] & nbr[b]) != apex:
            return False  # the link condition: otherwise the surface folds onto itself
        moved = list((vf[a] | vf[b]) - shared)
        if not moved:
            return True
        tri = np.asarray([faces[fi] for fi in moved])
        old = p[tri]
        new = np.where(np.isin(tri, (a, b))[..., None], c, old)
        n0 = np.cross(old[:, 1] - old[:, 0], old[:, 2] - old[:, 0])
        n1 = np.cross(new[:, 1] - new[:, 0], new[:, 2] - new[:, 0])
        l0, l1 = np.linalg.norm(n0, axis=1), np.linalg.norm(n1, axis=1)
        if np.any(l1 < 1e-14) or np.any(np.sum(n0 * n1, axis=1) < 0.3 * l0 * l1):
            return False  # a flipped or degenerate triangle
        e2 = np.sum((new - np.roll(new, 1, axis=1)) ** 2, axis=(1, 2))
        return bool(np.all(2 * np.sqrt(3) * l1 / e2 >= 0.08))  # no slivers: bad for later simulation

    heap: list = []
    for a in range(n):
        for b in nbr[a]:
            if a < b:
                push(heap, a, b)
    while heap and 2 * n_half - n_mid > target_full:
        cost, _, a, b, sa, sb, c = heapq.heappop(heap)
        if not (alive_v[a] and alive_v[b]) or stamp[a] != sa or stamp[b] != sb or b not in nbr[a]:
            continue
        if not collapse_ok(a, b, c):
            continue
        # Keep a, remove b.
        shared = vf[a] & vf[b]
        for fi in shared:
            alive_f[fi] = False
            for v in faces[fi]:
                vf[v].discard(fi)
        for fi in vf[b]:
            faces[fi] = [a if v == b else v for v in faces[fi]]
            vf[a].add(fi)
        for v in nbr[b]:
            nbr[v].discard(b)
            if v != a:
                nbr[v].add(a)
                nbr[a].add(v)
        nbr[a].discard(b)
        if on_mid[a] and on_mid[b]:
            n_mid -= 1
        on_mid[a] = on_mid[a] or on_mid[b]
        p[a], quad[a] = c, quad[a] + quad[b]
        alive_v[b] = False
        n_half -= 1
        stamp[a] += 1  # only edges at a changed cost; the others are re-checked when popped
        for v in nbr[a]:
            push(heap, a, v)
    keep = np.flatnonzero(alive_v)
    remap = -np.ones(n, np.int64)
    remap[keep] = np.arange(len(keep))
    out_faces = remap[np.asarray([faces[i] for i in np.flatnonzero(alive_f)])]
    return p[keep], out_faces, on_mid[keep]


def mirror_weld(points: np.ndarray, faces: np.ndarray, on_mid: np.ndarray):
    """Mirror a half mesh across x = 0 and weld its midline.

    Returns (points (V, 3), faces (F, 3), mirror (V,) int, half (V,) int): vertex i mirrors to
    mirror[i]; half[i] is the half-mesh vertex it came from.
    """
    h = len(points)
    off = np.flatnonzero(~on_mid)
    twin = np.arange(h)
    twin[off] = h + np.arange(len(off))
    flipped = points[off] * np.array([-1.0, 1.0, 1.0])
    all_points = np.concatenate([points, flipped])
    all_points[np.flatnonzero(on_mid), 0] = 0.0
    all_faces = np.concatenate([faces, twin[faces][:, [0, 2, 1]]])  # a mirror flips orientation
    mirror = np.concatenate([twin, off])
    half = np.concatenate([np.arange(h), off])
    return all_points, all_faces, mirror, half


def closest_on_triangles(q: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray):
    """Closest points of triangles (a, b, c) to points q, all (..., 3) -> (points, barycentric (..., 3)).

    Region tests of the Voronoi regions of a triangle's vertices, edges and face (Ericson, 2005).
    """
    ab, ac, ap = b - a, c - a, q - a
    d1, d2 = np.sum(ab * ap, -1), np.sum(ac * ap, -1)
    bp = q - b
    d3, d4 = np.sum(ab * bp, -1), np.sum(ac * bp, -1)
    cp = q - c
    d5, d6 = np.sum(ab * cp, -1), np.sum(ac * cp, -1)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    denom = np.where(np.abs(va + vb + vc) < 1e-30, 1e-30, va + vb + vc)
    v, w = vb / denom, vc / denom  # interior
    bary = np.stack([1 - v - w, v, w], -1)
    with np.errstate(divide="ignore", invalid="ignore"):  # only the selected regions' values are used
        t_ab = d1 / (d1 - d3)
        t_ac = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
    zero = np.zeros_like(t_ab)
    # The regions are disjoint, so the order of the replacements only matters on their borders.
    regions = [
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), np.stack([1 - t_ab, t_ab, zero], -1)),  # edge ab
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), np.stack([1 - t_ac, zero, t_ac], -1)),  # edge ac
        ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), np.stack([zero, 1 - t_bc, t_bc], -1)),  # edge bc
        ((d1 <= 0) & (d2 <= 0), np.array([1.0, 0.0, 0.0])),  # vertex a
        ((d3 >= 0) & (d4 <= d3), np.array([0.0, 1.0, 0.0])),  # vertex b
        ((d6 >= 0) & (d5 <= d6), np.array([0.0, 0.0, 1.0])),  # vertex c
    ]
    for mask, val in regions:
        bary = np.where(mask[..., None], val, bary)
    pts = bary[..., :1] * a + bary[..., 1:2] * b + bary[..., 2:] * c
    return pts, bary


def project_to_surface(points: np.ndarray, verts: np.ndarray, faces: np.ndarray, k: int = 8, chunk: int = 512):
    """Nearest surface point of a triangle mesh for each point.

    points (P, 3); mesh verts (N, 3), faces (F, 3). Candidates are the triangles around the k nearest
    mesh vertices (enough for points that lie on or very near the surface).
    Returns (vertex ids (P, 3), barycentric (P, 3), distance (P,)).
    """
    # Padded vertex -> triangle table.
    inc = np.concatenate([np.stack([faces[:, j], np.arange(len(faces))], 1) for j in range(3)])
    inc = inc[np.argsort(inc[:, 0], kind="stable")]
    count = np.bincount(inc[:, 0], minlength=len(verts))
    start = np.concatenate([[0], np.cumsum(count)[:-1]])
    table = np.full((len(verts), count.max()), -1, np.int64)
    for j in range(count.max()):
        has = count > j
        table[has, j] = inc[start[has] + j, 1]
    ids = np.zeros((len(points), 3), np.int64)
    bary = np.zeros((len(points), 3))
    dist = np.zeros(len(points))
    for s in range(0, len(points), chunk):
        q = points[s:s + chunk]
        d2 = np.sum(q * q, 1)[:, None] - 2 * q @ verts.T + np.sum(verts * verts, 1)[None]
        near = np.argpartition(d2, k, axis=1)[:, :k]
        cand = table[near].reshape(len(q), -1)  # (P, k * degree), -1 = padding
        tri = faces[np.maximum(cand, 0)]
        pts, bc = closest_on_triangles(q[:, None], verts[tri[..., 0]], verts[tri[..., 1]], verts[tri[..., 2]])
        d = np.linalg.norm(pts - q[:, None], axis=-1)
        d[cand < 0] = np.inf
        best = np.argmin(d, axis=1)
        r = np.arange(len(q))
        ids[s:s + chunk] = tri[r, best]
        bary[s:s + chunk] = bc[r, best]
        dist[s:s + chunk] = d[r, best]
    return ids, bary, dist


def apply_map(ids: np.ndarray, bary: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Barycentric transfer: values (..., N, C) on the full mesh -> (..., P, C) on the low-res mesh."""
    return sum(bary[:, k, None] * values[..., ids[:, k], :] for k in range(3))
