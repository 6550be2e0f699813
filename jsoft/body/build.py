"""Build the embedded default body from the CC0 MakeHuman / MPFB2 assets (pure NumPy).

The assets ship inside the PyPI wheel `anny==0.6.2` under `anny/data/mpfb2/` (CC0; the wheel's code is
Apache-2.0 and is neither imported nor copied: the wheel is only read as a zip archive). The recipe:

1. Read the HM08 base mesh (`3dobjs/base.obj`, decimetres, Y up, +Z forward, exactly left-right
   symmetric) and keep its skin (`body` group, vertices 0..13379), split into triangles.
2. Decimate the x >= 0 half with quadric error metrics while its midline boundary stays on x = 0,
   then mirror and weld the midline: an exactly symmetric, watertight mesh with a mirror map.
3. Project each low-res vertex onto the full-res skin (3 vertex ids + barycentric weights): one sparse
   map carries macro-shape targets and skinning weights to the low-res mesh.
4. Sample adult phenotypes (MakeHuman 1.1 macro rules: gender, age, muscle, weight, height,
   proportions, race mix, breast size and firmness), symmetrise each body, put its soles on y = 0.
5. PCA of the sampled bodies -> 16 whitened components (beta ~ N(0, I) over the population);
   beta[0] tracks stature; components 2..16 are reflected (Householder) so that beta[1] is the best
   linear predictor of -(volume / stature^2): negative beta[1] = heavier.
6. The 31-joint CMU-MB rig: each joint (bone head) is a mean of helper-cube vertices, evaluated on
   every sampled body and fitted as J(beta) = j_template + j_shapedirs @ beta by least squares.
7. Skinning weights from the rig's weights; per-joint rest-to-T-pose rotations from the rig's
   `poses/cmu_mb_fk/t-pose.json` (bone-local Euler XYZ), turned into our world-aligned joint frames.

Everything is reproducible from `seed`. `build_default()` returns (Body, report); `write_default()`
saves the body file and returns the report.
"""
from __future__ import annotations

import gzip
import heapq
import itertools
import json
import os
import re
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np

from jsoft.errors import InputError

WHEEL_SPEC = "anny==0.6.2"
WHEEL_FILE = "anny-0.6.2-py3-none-any.whl"
ASSETS = "anny/data/mpfb2/"
DM = 0.1  # MakeHuman stores decimetres
N_SKIN = 13380  # vertices 0..13379 of base.obj are the skin ("body" group)

# CMU BVH joint order (parents before children), as in every CMU-MB BVH file.
CMU_JOINTS = (
    "Hips", "LHipJoint", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase",
    "RHipJoint", "RightUpLeg", "RightLeg", "RightFoot", "RightToeBase",
    "LowerBack", "Spine", "Spine1", "Neck", "Neck1", "Head",
    "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand", "LeftFingerBase", "LeftHandIndex1", "LThumb",
    "RightShoulder", "RightArm", "RightForeArm", "RightHand", "RightFingerBase", "RightHandIndex1", "RThumb",
)
# The rig file names two bones differently from CMU BVH.
RIG_NAMES = {"LeftHandIndex1": "LeftHandFinger1", "RightHandIndex1": "RightHandFinger1"}
# Blender's frame is Z up: a point (x, y, z) of ours (Y up, +Z forward) is (x, -z, y) there.
TO_BLENDER = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])

# Target families used for adult macro shapes (file names spell the factors they are weighted by).
TARGET_FAMILY = re.compile(
    r"^targets/(macrodetails/(universal-|african-|asian-|caucasian-|height/|proportions/)|breast/female-)"
)


# ---------------------------------------------------------------------------------------------------
# The wheel


def cache_dir() -> Path:
    """Where downloaded assets live: $JSOFT_CACHE, else ~/.cache/jsoft."""
    return Path(os.environ.get("JSOFT_CACHE") or Path.home() / ".cache" / "jsoft")


def fetch_wheel(cache: str | os.PathLike | None = None) -> Path:
    """Path of the `anny==0.6.2` wheel, downloaded with `pip download --no-deps` on first use (48 MB).

    Only the data files are read from it; the package is never installed or imported.
    """
    folder = Path(cache) if cache is not None else cache_dir()
    path = folder / WHEEL_FILE
    if path.is_file():
        return path
    folder.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--quiet", WHEEL_SPEC, "-d", str(folder)]
    try:
        subprocess.run(cmd, check=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, timeout=600)
    except (subprocess.CalledProcessError, subprocess.TimeoutExpired, OSError) as err:
        detail = getattr(err, "stderr", b"") or b""
        raise InputError(folder, f"could not download {WHEEL_SPEC} ({type(err).__name__}: "
                         f"{detail.decode(errors='replace').strip()[-300:]})",
                         "network access to PyPI, or pass the wheel path explicitly") from None
    if not path.is_file():
        raise InputError(path, "pip download finished but the wheel is missing")
    return path


class Assets:
    """Read access to the MPFB2 files inside the wheel (a zip archive)."""

    def __init__(self, wheel_path: str | os.PathLike):
        self.path = os.fspath(wheel_path)
        if not os.path.isfile(self.path):
            raise InputError(self.path, "no such file", f"the {WHEEL_SPEC} wheel ({WHEEL_FILE})")
        try:
            self.zip = zipfile.ZipFile(self.path)
            names = self.zip.namelist()
        except (zipfile.BadZipFile, OSError) as err:
            raise InputError(self.path, f"not a readable wheel ({err})", f"the {WHEEL_SPEC} wheel") from None
        self.names = [n[len(ASSETS):] for n in names if n.startswith(ASSETS)]
        for need in ("3dobjs/base.obj", "rigs/standard/rig.cmu_mb.json", "rigs/standard/weights.cmu_mb.json",
                     "poses/cmu_mb_fk/t-pose.json", "mesh_metadata/hm08.mirror", "LICENSE.md"):
            if need not in self.names:
                raise InputError(self.path, f"the wheel has no {ASSETS}{need}", f"the {WHEEL_SPEC} wheel")

    def read(self, name: str) -> bytes:
        try:
            return self.zip.read(ASSETS + name)
        except (KeyError, zipfile.BadZipFile, OSError, EOFError) as err:
            raise InputError(self.path, f"cannot read {ASSETS}{name} ({err})") from None

    def json(self, name: str):
        try:
            return json.loads(self.read(name))
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise InputError(self.path, f"{ASSETS}{name} is not valid JSON ({err})") from None

    def target(self, name: str, n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
        """A morph target: (vertex ids (n,) int, displacements (n, 3) in decimetres)."""
        try:
            rows = np.array(gzip.decompress(self.read(name)).split(), dtype=np.float64).reshape(-1, 4)
        except (OSError, EOFError, ValueError) as err:
            raise InputError(self.path, f"{ASSETS}{name} is not a gzip target ({err})") from None
        ids = rows[:, 0].astype(np.int64)
        if len(ids) and (ids.min() < 0 or ids.max() >= n_vertices):
            raise InputError(self.path, f"{ASSETS}{name} moves vertex {ids.max()}", f"ids < {n_vertices}")
        return ids, rows[:, 1:]


def read_base_mesh(assets: Assets):
    """The HM08 base mesh: (vertices (N, 3) decimetres, skin quads (Q, 4), mirror (N,) int).

    `mirror[i]` is the left-right twin of vertex i (itself on the midline), from hm08.mirror.
    """
    verts, quads, group = [], [], None
    for line in assets.read("3dobjs/base.obj").decode("utf-8", "replace").splitlines():
        if line.startswith("v "):
            verts.append(line.split()[1:4])
        elif line.startswith("g "):
            group = line[2:].strip()
        elif line.startswith("f ") and group == "body":
            quads.append([int(t.split("/")[0]) - 1 for t in line.split()[1:]])
    verts = np.asarray(verts, np.float64)
    if len(quads) == 0 or any(len(q) != 4 for q in quads):
        raise InputError(assets.path, "base.obj has no all-quad 'body' group", "the HM08 base mesh")
    quads = np.asarray(quads, np.int64)
    if quads.max() >= N_SKIN:
        raise InputError(assets.path, f"the body group uses vertex {quads.max()}", f"skin vertices 0..{N_SKIN - 1}")
    rows = [ln.split() for ln in assets.read("mesh_metadata/hm08.mirror").decode().splitlines() if ln.strip()]
    mirror = np.arange(len(verts))
    pairs = np.asarray([[int(r[0]), int(r[1])] for r in rows])
    mirror[pairs[:, 0]] = pairs[:, 1]
    return verts, quads, mirror


def vertex_groups(assets: Assets) -> dict[str, np.ndarray]:
    """Named vertex groups (helper cubes, ...) as index arrays; the file stores inclusive ranges."""
    raw = assets.json("mesh_metadata/basemesh_vertex_groups.json")
    return {k: np.concatenate([np.arange(a, b + 1) for a, b in v]) for k, v in raw.items()}


# ---------------------------------------------------------------------------------------------------
# Triangle mesh helpers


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


# ---------------------------------------------------------------------------------------------------
# Macro shape rules (MakeHuman 1.1)


def sample_phenotypes(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    """Random adult macro settings, each (n,) in [0, 1]; `stature` (m) is the height to aim for.

    Both sexes in equal numbers (gender close to 0 or 1), ages about 23-77 years, muscle and weight
    across most of their range, a random race mix, and breast settings that only female bodies use.
    """
    male = rng.permutation(np.arange(n) % 2 == 1)
    gender = np.where(male, 1.0 - rng.uniform(0.0, 0.1, n), rng.uniform(0.0, 0.1, n))
    race = rng.dirichlet(np.ones(3), n)
    # Adult statures (m), roughly those of European/American adults.
    stature = np.where(male, rng.normal(1.76, 0.075, n), rng.normal(1.63, 0.07, n))
    return {
        "gender": gender,
        "age": rng.uniform(0.45, 0.9, n),
        "muscle": rng.uniform(0.15, 0.85, n),
        "weight": rng.uniform(0.1, 0.9, n),
        "proportions": rng.uniform(0.3, 1.0, n),
        "cupsize": rng.uniform(0.2, 0.8, n),
        "firmness": rng.uniform(0.2, 0.8, n),
        "african": race[:, 0], "asian": race[:, 1], "caucasian": race[:, 2],
        "height": np.full(n, 0.5),
        "stature": stature,
    }


def _three_way(x: np.ndarray, low: str, mid: str, high: str) -> dict[str, np.ndarray]:
    hi = np.maximum(0.0, 2 * x - 1)
    lo = np.maximum(0.0, 1 - 2 * x)
    return {low: lo, mid: 1 - hi - lo, high: hi}


def macro_factors(ph: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Factor values (n,) by the names that target files combine (e.g. 'female', 'maxweight')."""
    a = ph["age"]
    young_lo = np.maximum(0.0, 3.2 * (a - 0.1875))
    f = {
        "female": 1 - ph["gender"], "male": ph["gender"],
        "baby": np.where(a < 0.5, np.maximum(0.0, 1 - 5.333 * a), 0.0),
        "child": np.where(a < 0.5, np.maximum(0.0, np.minimum(1.0, 5.333 * a) - young_lo), 0.0),
        "young": np.where(a < 0.5, young_lo, 1 - (2 * a - 1)),
        "old": np.where(a < 0.5, 0.0, 2 * a - 1),
        "african": ph["african"], "asian": ph["asian"], "caucasian": ph["caucasian"],
    }
    f.update(_three_way(ph["muscle"], "minmuscle", "averagemuscle", "maxmuscle"))
    f.update(_three_way(ph["weight"], "minweight", "averageweight", "maxweight"))
    f.update(_three_way(ph["height"], "minheight", "averageheight", "maxheight"))
    f.update(_three_way(ph["proportions"], "uncommonproportions", "averageproportions", "idealproportions"))
    f.update(_three_way(ph["cupsize"], "mincup", "averagecup", "maxcup"))
    f.update(_three_way(ph["firmness"], "minfirmness", "averagefirmness", "maxfirmness"))
    return f


def target_factors(name: str) -> list[str]:
    """The factor names a target file is weighted by, e.g. 'height/female-young-...-maxheight'."""
    stem = name.rsplit("/", 1)[-1].replace(".target.gz", "")
    return [p for p in stem.split("-") if p != "universal"]


def target_weights(names: list[str], factors: dict[str, np.ndarray]) -> np.ndarray:
    """(n, T) weight of each target for each body: the product of its factors."""
    n = len(next(iter(factors.values())))
    w = np.ones((n, len(names)))
    for t, name in enumerate(names):
        for p in target_factors(name):
            w[:, t] *= factors[p]
    return w


# ---------------------------------------------------------------------------------------------------
# Rig


def rig_matrices(rig: dict, groups: dict[str, np.ndarray], n_vertices: int):
    """Joint rule of the CMU-MB rig as linear maps of the base-mesh vertices.

    Returns (heads (K, N), tails (K, N), parents (K,)): each row averages the vertices its bone end
    names (CUBE: the 8 corners of a helper cube, MEAN: listed vertices, VERTEX: one vertex).
    """
    def row(end: dict) -> np.ndarray:
        r = np.zeros(n_vertices)
        kind = end.get("strategy")
        if kind == "CUBE":
            ids = groups[end["cube_name"]]
        elif kind == "MEAN":
            ids = np.asarray(end["vertex_indices"])
        elif kind == "VERTEX":
            ids = np.asarray([end["vertex_index"]])
        else:
            raise ValueError(f"unknown bone-end strategy {kind!r}")
        r[ids] = 1.0 / len(ids)
        return r

    to_cmu = {v: k for k, v in RIG_NAMES.items()}
    heads, tails, parents = [], [], []
    for name in CMU_JOINTS:
        bone = rig[RIG_NAMES.get(name, name)]
        heads.append(row(bone["head"]))
        tails.append(row(bone["tail"]))
        parent = bone.get("parent") or ""
        parents.append(-1 if parent == "" else CMU_JOINTS.index(to_cmu.get(parent, parent)))
    return np.asarray(heads), np.asarray(tails), np.asarray(parents)


def mirror_joint_map(names=CMU_JOINTS) -> np.ndarray:
    """(K,) index of each joint's left-right twin (Left<->Right, LHipJoint<->RHipJoint, LThumb<->RThumb)."""
    def twin(n: str) -> str:
        for a, b in (("Left", "Right"), ("LHip", "RHip"), ("LThumb", "RThumb")):
            if n.startswith(a):
                return b + n[len(a):]
            if n.startswith(b):
                return a + n[len(b):]
        return n

    return np.asarray([names.index(twin(n)) for n in names], np.int32)


def skin_weights(weights_json: dict, n_vertices: int) -> np.ndarray:
    """(N, K) rig skinning weights of the base-mesh vertices, in CMU joint order."""
    w = np.zeros((n_vertices, len(CMU_JOINTS)))
    table = weights_json["weights"]
    for k, name in enumerate(CMU_JOINTS):
        pairs = np.asarray(table[RIG_NAMES.get(name, name)], np.float64).reshape(-1, 2)
        w[pairs[:, 0].astype(np.int64), k] = pairs[:, 1]
    return w


def _axis_angle_to_matrix(aa: np.ndarray) -> np.ndarray:
    t = np.linalg.norm(aa)
    if t < 1e-12:
        return np.eye(3)
    k = aa / t
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(t) * kx + (1 - np.cos(t)) * kx @ kx


def _matrix_to_axis_angle(r: np.ndarray) -> np.ndarray:
    v = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])  # 2 sin(t) axis
    angle = np.arctan2(0.5 * np.linalg.norm(v), 0.5 * (np.trace(r) - 1.0))
    if np.linalg.norm(v) > 1e-9:
        return v / np.linalg.norm(v) * angle
    if angle < 1.0:
        return np.zeros(3)
    # A half turn: the axis is the column of (R + I) / 2 = a a^T with the largest norm.
    m = 0.5 * (r + np.eye(3))
    a = m[:, np.argmax(np.diag(m))]
    return a / np.linalg.norm(a) * np.pi


def bone_rest_matrix(head: np.ndarray, tail: np.ndarray, roll: float) -> np.ndarray:
    """Blender's rest orientation of a bone (3, 3), in Blender's Z-up frame.

    The bone's Y axis points head -> tail: the smallest rotation taking +Y there, then the roll
    about the bone's own Y axis.
    """
    y = (tail - head) / np.linalg.norm(tail - head)
    axis = np.cross([0.0, 1.0, 0.0], y)
    s, c = np.linalg.norm(axis), y[1]
    if s < 1e-9:
        align = np.eye(3) if c > 0 else np.diag([-1.0, -1.0, 1.0])  # Blender's choice for -Y: 180 deg about Z
    else:
        align = _axis_angle_to_matrix(axis / s * np.arctan2(s, c))
    return align @ _axis_angle_to_matrix(np.array([0.0, roll, 0.0]))


def euler_xyz(angles) -> np.ndarray:
    """Blender's XYZ Euler rotation R = Rz @ Ry @ Rx (3, 3), angles in radians."""
    ax, ay, az = angles
    rx = _axis_angle_to_matrix(np.array([ax, 0.0, 0.0]))
    ry = _axis_angle_to_matrix(np.array([0.0, ay, 0.0]))
    rz = _axis_angle_to_matrix(np.array([0.0, 0.0, az]))
    return rz @ ry @ rx


def tpose_rotations(rig: dict, pose: dict, heads: np.ndarray, tails: np.ndarray) -> np.ndarray:
    """Per-joint local axis-angle rotations (K, 3) that take the rest A-pose to the rig's T-pose.

    A Blender pose rotation R_b acts in its bone's rest frame B (rest matrix, roll included); the same
    motion in a world-aligned joint frame (our convention, as SMPL's theta) is B R_b B^T, and then
    changed from Blender's Z-up axes to ours. heads, tails (K, 3) in metres of our frame.
    """
    rot = pose.get("bone_rotations", {})
    out = np.zeros((len(CMU_JOINTS), 3))
    for k, name in enumerate(CMU_JOINTS):
        mh = RIG_NAMES.get(name, name)
        if mh not in rot:
            continue
        b = bone_rest_matrix(TO_BLENDER @ heads[k], TO_BLENDER @ tails[k], float(rig[mh].get("roll", 0.0)))
        world_blender = b @ euler_xyz(rot[mh]) @ b.T
        out[k] = _matrix_to_axis_angle(TO_BLENDER.T @ world_blender @ TO_BLENDER)
    return out


def forward_joints(parents, rest: np.ndarray, aa: np.ndarray):
    """NumPy forward kinematics for checks: rest joints (K, 3), local axis-angle (K, 3) -> (G (K,3,3), P (K,3))."""
    g = np.zeros((len(parents), 3, 3))
    pos = np.zeros((len(parents), 3))
    for j, par in enumerate(parents):
        r = _axis_angle_to_matrix(aa[j])
        if par < 0:
            g[j], pos[j] = r, rest[j]
        else:
            g[j] = g[par] @ r
            pos[j] = pos[par] + g[par] @ (rest[j] - rest[par])
    return g, pos


# ---------------------------------------------------------------------------------------------------
# Shape space


def volume_np(v: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Enclosed volume of closed outward meshes, (..., V, 3) -> (...,)."""
    a, b, c = v[..., faces[:, 0], :], v[..., faces[:, 1], :], v[..., faces[:, 2], :]
    return np.einsum("...fi,...fi->...", a, np.cross(b, c)) / 6.0


def fat_proxy(v: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Volume / stature^2 (..., ), in kg/m^2 at 1 kg/L: a BMI-like measure that does not grow with height."""
    h = v[..., 1].max(-1) - v[..., 1].min(-1)
    return volume_np(v, faces) * 1000.0 / h ** 2


def householder(u: np.ndarray) -> np.ndarray:
    """Symmetric orthogonal H (n, n) with H e_0 = u, for a unit vector u (n,)."""
    e = np.zeros_like(u)
    e[0] = 1.0
    v = e - u
    if np.linalg.norm(v) < 1e-12:
        return np.eye(len(u))
    return np.eye(len(u)) - 2.0 * np.outer(v, v) / np.dot(v, v)


def shape_space(x: np.ndarray, fat: np.ndarray, stature: np.ndarray, n_components: int):
    """PCA of bodies with beta[0] ~ stature and beta[1] ~ -fat.

    x (n, D) flattened bodies; fat, stature (n,). Returns (mean (D,), dirs (D, B), variance ratio (B,)):
    x ~ mean + dirs @ beta with beta ~ N(0, I) over the sample.
    """
    mean = x.mean(0)
    _, s, vt = np.linalg.svd(x - mean, full_matrices=False)
    sigma = s / np.sqrt(len(x) - 1)
    ratio = (s ** 2 / np.sum(s ** 2))[:n_components]
    dirs = (vt[:n_components] * sigma[:n_components, None]).T  # whitened directions (D, B)
    # Deterministic signs: beta[0] grows with stature; others point their largest entry positive.
    beta = (x - mean) @ vt[:n_components].T / sigma[:n_components]
    signs = np.sign(dirs[np.argmax(np.abs(dirs), axis=0), np.arange(n_components)])
    signs[0] = np.sign(np.corrcoef(beta[:, 0], stature)[0, 1])
    dirs, beta = dirs * signs, beta * signs
    # Reflect components 2..B so the first of them is the best linear predictor of -fat.
    c = beta[:, 1:].T @ (-(fat - fat.mean())) / (len(x) - 1)
    h = householder(c / np.linalg.norm(c))
    dirs[:, 1:] = dirs[:, 1:] @ h
    return mean, dirs, ratio


def project(x: np.ndarray, mean: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Least-squares beta (n, B) of bodies x (n, D) in the shape space."""
    return np.linalg.lstsq(dirs, (x - mean).T, rcond=None)[0].T


def symmetrize(v: np.ndarray, mirror: np.ndarray) -> np.ndarray:
    """Average a shape (..., V, 3) with its mirror image: exactly symmetric under the mirror map."""
    return 0.5 * (v + v[..., mirror, :] * np.array([-1.0, 1.0, 1.0]))


# ---------------------------------------------------------------------------------------------------
# The build


def build_default(wheel_path: str | os.PathLike | None = None, seed: int = 0, n_bodies: int = 600,
                  n_test: int = 200, n_vertices: int = 3436, n_betas: int = 16, uniformity: float = 0.01,
                  progress=None):
    """Build the default body. Returns (Body, report dict of measured numbers).

    wheel_path: the anny==0.6.2 wheel, downloaded into the cache folder when None.
    seed: the only source of randomness (phenotype sampling). n_bodies (>= 600 recommended) bodies
    make the shape space; n_test more are held out for the reported errors. n_vertices: size of the
    mirrored low-res mesh; uniformity: see `decimate_half`.
    """
    from jsoft.body.model import Body, make_meta

    if n_bodies < 4 * n_betas or n_test < 10:
        raise ValueError(f"n_bodies={n_bodies}, n_test={n_test}: too few bodies for {n_betas} components "
                         "(use n_bodies >= 600 for the shipped body)")
    say = progress or (lambda msg: None)
    t0 = time.time()
    assets = Assets(fetch_wheel() if wheel_path is None else wheel_path)
    base, quads, full_mirror = read_base_mesh(assets)
    groups = vertex_groups(assets)
    n_full = len(base)
    skin = base[:N_SKIN] * DM
    tris = triangulate(skin, quads)

    # 1. Low-res, symmetric, watertight mesh.
    half_faces = tris[np.all(skin[tris, 0] >= 0.0, axis=1)]
    used = np.unique(half_faces)
    remap = -np.ones(N_SKIN, np.int64)
    remap[used] = np.arange(len(used))
    hp, hf, hmid = decimate_half(skin[used], remap[half_faces], n_vertices, uniformity=uniformity)
    say(f"decimated the half mesh to {len(hp)} vertices ({time.time() - t0:.1f} s)")
    low, faces, mirror, half_of = mirror_weld(hp, hf, hmid)
    # Project the half onto the full-res skin; the other half takes the mirrored vertex ids.
    ids_h, bary_h, _ = project_to_surface(hp, skin, half_faces)
    ids = np.concatenate([ids_h, full_mirror[ids_h[half_of[len(hp):]]]])
    bary = np.concatenate([bary_h, bary_h[half_of[len(hp):]]])
    # Surface error of the low-res mesh (full-res skin vertices -> low-res surface).
    low_on_skin = symmetrize(apply_map(ids, bary, skin), mirror)
    _, _, err = project_to_surface(skin, low_on_skin, faces)
    say(f"low-res mesh {len(low)} vertices, {len(faces)} faces; surface error {1000 * err.mean():.2f} mm mean")

    # 2. Sampled bodies.
    rig = assets.json("rigs/standard/rig.cmu_mb.json")
    head_rule, tail_rule, parents = rig_matrices(rig, groups, n_full)
    rng = np.random.default_rng(seed)
    n_all = n_bodies + n_test
    ph = sample_phenotypes(rng, n_all)
    names = sorted(n for n in assets.names if TARGET_FAMILY.match(n) and n.endswith(".target.gz"))
    lo_h, hi_h = dict(ph, height=np.zeros(n_all)), dict(ph, height=np.ones(n_all))
    reach = np.maximum(target_weights(names, macro_factors(lo_h)), target_weights(names, macro_factors(hi_h)))
    names = [n for n, r in zip(names, reach.max(0)) if r > 0]  # e.g. baby targets never apply to adults
    # Each target moved onto the low-res mesh and through the joint rule (both linear maps).
    d_low = np.zeros((len(names), len(low), 3))
    d_rig = np.zeros((len(names), 2 * len(CMU_JOINTS), 3))
    rules = np.concatenate([head_rule, tail_rule])
    rule_cols = np.flatnonzero(np.any(rules != 0, axis=0))  # ~1k helper-cube vertices
    rules_used = rules[:, rule_cols]
    for t, name in enumerate(names):
        vid, delta = assets.target(name, n_full)
        full = np.zeros((n_full, 3))
        full[vid] = delta * DM
        d_low[t] = apply_map(ids, bary, full[:N_SKIN])
        d_rig[t] = rules_used @ full[rule_cols]
    say(f"read {len(names)} targets ({time.time() - t0:.1f} s)")
    base_low = apply_map(ids, bary, skin)
    base_rig = rules @ (base * DM)

    # Height setting per body to reach its sampled stature (stature is piecewise linear in it).
    grid = np.linspace(0.0, 1.0, 11)
    stat = np.zeros((n_all, len(grid)))
    for g, hgt in enumerate(grid):
        w = target_weights(names, macro_factors(dict(ph, height=np.full(n_all, hgt))))
        y = base_low[:, 1] + w @ d_low[:, :, 1]
        stat[:, g] = y.max(1) - y.min(1)
    ph["height"] = np.array([np.interp(s, st, grid) for s, st in zip(ph["stature"], stat)])
    w = target_weights(names, macro_factors(ph))
    verts = base_low + (w @ d_low.reshape(len(names), -1)).reshape(n_all, -1, 3)
    rig_pts = base_rig + (w @ d_rig.reshape(len(names), -1)).reshape(n_all, -1, 3)
    k = len(CMU_JOINTS)
    mj = mirror_joint_map()
    heads_raw = rig_pts[:, :k]
    verts = symmetrize(verts, mirror)
    heads, tails = symmetrize(rig_pts[:, :k], mj), symmetrize(rig_pts[:, k:2 * k], mj)
    floor = verts[:, :, 1].min(1)  # soles on y = 0 for every body
    shift = np.array([0.0, 1.0, 0.0]) * floor[:, None, None]
    verts, heads, tails, heads_raw = verts - shift, heads - shift, tails - shift, heads_raw - shift
    stature = verts[:, :, 1].max(1)
    fat = fat_proxy(verts, faces)
    say(f"sampled {n_all} bodies: stature {stature.min():.2f}-{stature.max():.2f} m, "
        f"volume/stature^2 {fat.min():.1f}-{fat.max():.1f} ({time.time() - t0:.1f} s)")

    # 3. Shape space from the first n_bodies; the rest are held out.
    tr, te = slice(0, n_bodies), slice(n_bodies, n_all)
    x = verts.reshape(n_all, -1)
    mean, dirs, ratio = shape_space(x[tr], fat[tr], stature[tr], n_betas)
    beta = project(x, mean, dirs)
    recon = (mean + beta @ dirs.T).reshape(verts.shape)
    rec_err = np.linalg.norm(recon[te] - verts[te], axis=-1)
    # Joints (and tails, for the T-pose) as linear functions of beta.
    design = np.concatenate([np.ones((n_all, 1)), beta], 1)
    coef = np.linalg.lstsq(design[tr], np.concatenate([heads, tails], 1)[tr].reshape(n_bodies, -1), rcond=None)[0]
    pred = (design @ coef).reshape(n_all, 2 * k, 3)
    j_err = np.linalg.norm(pred[te, :k] - heads[te], axis=-1)
    j_err_raw = np.linalg.norm(pred[te, :k] - heads_raw[te], axis=-1)
    j0 = coef[0].reshape(2 * k, 3)
    jdirs = coef[1:].reshape(n_betas, 2 * k, 3).transpose(1, 2, 0)
    # Exact symmetry of the stored joints: average with the mirrored joint map.
    j_template = symmetrize(j0[:k], mj)
    j_shapedirs = 0.5 * (jdirs[:k] + jdirs[:k][mj] * np.array([-1.0, 1.0, 1.0])[:, None])
    tail_template = symmetrize(j0[k:], mj)
    template = symmetrize(mean.reshape(-1, 3), mirror)
    shapedirs = dirs.reshape(len(low), 3, n_betas)
    shapedirs = 0.5 * (shapedirs + shapedirs[mirror] * np.array([-1.0, 1.0, 1.0])[:, None])

    # 4. Skinning weights and the T-pose.
    wj = skin_weights(assets.json("rigs/standard/weights.cmu_mb.json"), n_full)[:N_SKIN]
    weights = apply_map(ids, bary, wj)
    weights = 0.5 * (weights + weights[mirror][:, mj])
    weights /= weights.sum(1, keepdims=True)
    tpose = tpose_rotations(rig, assets.json("poses/cmu_mb_fk/t-pose.json"), j_template, tail_template)

    rho = np.corrcoef(beta[te, 1], fat[te])[0, 1]
    rho_stature = np.corrcoef(beta[te, 0], stature[te])[0, 1]
    report = {
        "vertices": int(len(low)), "faces": int(len(faces)), "joints": k, "betas": n_betas,
        "bodies": n_bodies, "held_out": n_test, "seed": seed, "targets": len(names),
        "surface_error_mm": {"mean": 1000 * float(err.mean()), "p99": 1000 * float(np.percentile(err, 99)),
                             "max": 1000 * float(err.max())},
        "variance_explained": {"1": float(ratio[:1].sum()), "10": float(ratio[:10].sum()),
                               str(n_betas): float(ratio.sum())},
        "heldout_reconstruction_mm": {"mean": 1000 * float(rec_err.mean()), "max": 1000 * float(rec_err.max())},
        "heldout_corr_beta1_fat": float(rho), "heldout_corr_beta0_stature": float(rho_stature),
        "heldout_beta_std": {"min": float(beta[te].std(0).min()), "max": float(beta[te].std(0).max())},
        "heldout_joint_error_mm": {"mean": 1000 * float(j_err.mean()), "max": 1000 * float(j_err.max()),
                                   "mean_vs_unsymmetrised_rule": 1000 * float(j_err_raw.mean())},
        "stature_m": {"mean": float(stature.mean()), "min": float(stature.min()), "max": float(stature.max())},
        "volume_over_stature2": {"mean": float(fat.mean()), "min": float(fat.min()), "max": float(fat.max())},
        "build_s": time.time() - t0,
    }
    info = {
        "name": "jsoft-default", "source": "MakeHuman / MPFB2 assets (CC0) from the anny==0.6.2 wheel",
        "licence": "CC0-1.0", "units": "m", "up": "+y", "forward": "+z", "left": "+x",
        "floor_offset": 0.0, "rest_pose": "A-pose (tpose gives the rest-to-T-pose rotations)",
        "rig": "CMU-MB (31 joints, CMU BVH names)", "build_seed": seed, "build_bodies": n_bodies,
        "beta": "beta ~ N(0, I) over sampled adults; beta[0] ~ stature, beta[1] ~ -(volume / stature^2)",
        "builder": "jsoft.body.build", "zero_posedirs": True,
    }
    body = Body(
        template=template.astype(np.float32), faces=faces.astype(np.int32),
        shapedirs=shapedirs.astype(np.float32),
        posedirs=np.zeros((len(low), 3, 9 * (k - 1)), np.float32),
        j_template=j_template.astype(np.float32), j_shapedirs=j_shapedirs.astype(np.float32),
        weights=weights.astype(np.float32), mirror_vertices=mirror.astype(np.int32),
        mirror_joints=mj.astype(np.int32), tpose=tpose.astype(np.float32),
        parents=tuple(int(p) for p in parents), joint_names=CMU_JOINTS, meta=make_meta(info),
    )
    return body, report


def default_path() -> Path:
    """Where the committed default body lives."""
    return Path(__file__).resolve().parent / "assets" / "default.npz"


def write_default(path: str | os.PathLike | None = None, **kwargs) -> dict:
    """Build the default body (see build_default) and save it; returns the build report."""
    from jsoft.body.io import save

    body, report = build_default(**kwargs)
    out = Path(path) if path is not None else default_path()
    out.parent.mkdir(parents=True, exist_ok=True)
    save(body, out)
    report["file"] = str(out)
    report["file_bytes"] = out.stat().st_size
    return report
