"""Controlled simulations and measures of the volume engine against fem.md's targets 1-7
(docs/measurements/volume_validation.md). The engine-agnostic ones stay in `jsoft.sim.checks`: galilean and
stop_decay run a `VolumeSimulator` as it is, fat_sweep through `Batched` (it needs `simulate_many`).

  skinned               host-side LBS of a motion (the volume engine's own skinning), (T, V, 3)
  bend_forward          theta of a still body bent forward at the spine joints
  root_bump             a still body lifted once by a raised-cosine vertical bump of the root
  gravity_sag           bend forward and hold: the rest-space sag per region, and the still body's drift
  free_decay_spectrum   dominant frequency per soft region after the root bump
  convergence           offsets with 2x iterations and 2x substeps against the configured run
  penetration_depth     how deep points sit behind a part of a closed surface (the contact measure)
  winding_number        inside / outside of a closed mesh (confirms penetration_depth's local test)
  contact_depths        penetration depths between the parts of `regions.contact_parts` on posed meshes
"""
from __future__ import annotations

import numpy as np

from jsoft.body import hostmath
from jsoft.body import regions as R
from jsoft.body.geometry import incidence
from jsoft.sim.core import GRAVITY
from jsoft.sim.signals import fit_damped_oscillation
from jsoft.sim.simulator import Job, collect
from jsoft.sim.volume.simulate import VolumeSimulator


class Batched:
    """A VolumeSimulator with the membrane simulator's `simulate_many` (jsoft.sim.checks.fat_sweep uses it);
    everything else is the wrapped simulator's."""

    def __init__(self, sim: VolumeSimulator):
        self.sim = sim

    def __getattr__(self, name):
        return getattr(self.sim, name)

    def simulate_many(self, jobs):
        return collect(self.sim.stream(jobs), len(jobs), self.sim.body.num_vertices)


def skinned(body, beta, theta, trans) -> np.ndarray:
    """LBS of every frame, float64 host maths: theta (T, K, 3), trans (T, 3) -> (T, V, 3)."""
    g, t = hostmath.joint_affines(body, beta, theta, trans)
    w = np.asarray(body.weights, np.float64)
    a = np.einsum("vk,tkij->tvij", w, g)
    return np.einsum("tvij,vj->tvi", a, hostmath.shaped(body, beta)) + np.einsum("vk,tki->tvi", w, t)


def spine_joints(body) -> list[int]:
    """The joints between pelvis and neck (LowerBack, Spine, Spine1 on the CMU rig)."""
    parts = R.joint_parts(body.joint_names)
    return [k for k, p in enumerate(parts) if p in ("spine_low", "spine_mid", "chest")]


def bend_forward(body, frames: int, degrees: float = 90.0) -> tuple[np.ndarray, np.ndarray]:
    """A still body bent forward by `degrees` in total, shared equally by the spine joints: theta, trans.

    Joint frames are world-aligned at rest (Y up, +Z forward), so a positive turn about +x tips the
    upper body towards +z."""
    theta = np.zeros((frames, body.num_joints, 3), np.float32)
    joints = spine_joints(body)
    theta[:, joints, 0] = np.radians(degrees) / len(joints)
    return theta, np.zeros((frames, 3), np.float32)


def root_bump(body, frames: int, start: int, height: float = 0.04, duration: float = 0.12,
              fps: float = 60.0) -> tuple[np.ndarray, np.ndarray]:
    """Rest pose, standing still, lifted once by height (1 - cos(2 pi t / duration)) / 2 from frame `start`."""
    t = (np.arange(frames) - start) / fps
    lift = np.where((t >= 0) & (t <= duration), 0.5 * height * (1.0 - np.cos(2 * np.pi * t / duration)), 0.0)
    trans = np.zeros((frames, 3), np.float32)
    trans[:, 1] = lift
    return np.zeros((frames, body.num_joints, 3), np.float32), trans


def _simulated(sim) -> np.ndarray:
    """(V,) bool: skin vertices the engine simulates (the others are kinematic, Delta = 0 exactly)."""
    return np.asarray(sim.layout.free[: sim.body.num_vertices], bool)


def gravity_sag(sim, degrees: float = 90.0, frames: int = 180, settle: int = 120, regions=("belly", "breasts")) -> dict:
    """Bend the mean body forward, hold it still, and compare with the still rest pose (fem.md targets 1, 4).

    Per region (its simulated vertices), from Delta_bent - Delta_rest averaged over the frames after `settle`:
    "sag_mm" its mean length, "max_mm" its largest, "mean_mm" its mean (3,), and "direction_cos", the cosine
    between that mean and the mean rest-space load A^-1 g - g (the engine's gravity term g - A g in the bent
    pose, pulled back by the skinning A). "drift_mm": max |u_t - u_last| over the frames after `settle` (a
    settled still body stays still), with "drift_p99_mm" (99th percentile over vertices of each one's max) and
    "drift_vertices" (how many move more than 0.1 mm); "rest_max_mm": max |Delta| of the still rest pose
    over every frame."""
    body = sim.body
    beta = np.zeros(body.num_betas, np.float32)
    theta, trans = bend_forward(body, frames, degrees)
    rest_theta = np.zeros_like(theta)
    bent = sim.simulate_one(Job("bend_forward", beta, theta, trans)).offsets
    rest = sim.simulate_one(Job("rest_still", beta, rest_theta, trans)).offsets
    g, _ = hostmath.joint_affines(body, beta, theta[:1], trans[:1])
    a = np.einsum("vk,kij->vij", np.asarray(body.weights, np.float64), g[0])
    grav = np.asarray(GRAVITY, np.float64)
    load = np.linalg.solve(a, np.broadcast_to(grav, (len(a), 3))[..., None])[..., 0] - grav  # rest space
    change = (bent[settle:].astype(np.float64) - rest[settle:]).mean(0)
    u = np.einsum("vij,tvj->tvi", a, bent[settle:].astype(np.float64))  # world-space offsets of the held pose
    drift = 1000.0 * np.linalg.norm(u - u[-1], axis=-1).max(0)  # (V,) mm
    free = _simulated(sim)
    out = {"degrees": float(degrees), "frames": int(frames), "settle": int(settle),
           "drift_mm": float(drift.max()), "drift_p99_mm": float(np.percentile(drift, 99)),
           "drift_vertices": int((drift > 0.1).sum()), "drift_worst": [int(i) for i in np.argsort(drift)[::-1][:5]],
           "rest_max_mm": 1000.0 * float(np.linalg.norm(rest, axis=-1).max()), "regions": {}}
    for name in regions:
        sel = sim.regions.mask(name) & free if name in sim.regions.names else np.zeros(len(free), bool)
        if not sel.any():
            nan = float("nan")
            out["regions"][name] = {"sag_mm": nan, "mean_mm": [nan] * 3, "direction_cos": nan, "max_mm": nan,
                                    "vertices": 0}
            continue
        m, d = change[sel].mean(0), load[sel].mean(0)
        out["regions"][name] = {"sag_mm": 1000.0 * float(np.linalg.norm(change[sel], axis=-1).mean()),
                                "mean_mm": (1000.0 * m).tolist(),
                                "direction_cos": float(m @ d / max(np.linalg.norm(m) * np.linalg.norm(d), 1e-30)),
                                "max_mm": 1000.0 * float(np.linalg.norm(change[sel], axis=-1).max()),
                                "vertices": int(sel.sum())}
    return out


def peak_frequency(x, fps: float, low: float = 0.5, pad: int = 8) -> float:
    """Frequency (Hz) of the largest peak above `low` of the power of a free decay x (T, ...), summed over the
    trailing axes (each vertex's own power: no phase cancellation); zero-padded `pad` x for a finer grid.
    No taper: a decay is its own window, and a Hann window would weigh its start (the oscillation, gone
    in ~0.5 s at the engine's damping) down against the slow tail (measured: every region read 0.54 Hz)."""
    x = np.asarray(x, np.float64)
    x = (x - x.mean(0)).reshape(len(x), -1)
    n = pad * len(x)
    p = (np.abs(np.fft.rfft(x, n=n, axis=0)) ** 2).sum(1)
    f = np.fft.rfftfreq(n, 1.0 / fps)
    p[f < low] = 0.0
    return float(f[int(np.argmax(p))]) if p.max() > 0 else float("nan")


def free_decay_spectrum(sim, height: float = 0.04, duration: float = 0.12, window: float = 2.1) -> dict:
    """Dominant free-decay frequency per soft region of the mean body (fem.md target 7; volume.md's probe).

    The still rest pose is lifted by a `height` raised-cosine bump of the root over `duration` s, starting
    after the lead-in (the lead-in mirrors the clip's first frames, so it stays still); each region's
    simulated vertices' vertical offsets over the `window` s after the bump give "freq_hz" (`peak_frequency`)
    and, as a cross-check, "ar2_hz" / "zeta" (an AR(2) fit of the region's mean signal)."""
    body, fps = sim.body, sim.config.fps
    start = sim.config.burn_in + 5
    end = start + int(round(duration * fps)) + 1
    frames = end + int(round(window * fps))
    theta, trans = root_bump(body, frames, start, height, duration, fps)
    off = sim.simulate_one(Job("root_bump", np.zeros(body.num_betas, np.float32), theta, trans)).offsets
    seg = off[end:, :, 1].astype(np.float64)
    free = _simulated(sim)
    out = {}
    for name in sim.regions.names:
        sel = sim.regions.mask(name) & free
        if name == R.STIFF or sel.sum() < 3:
            continue
        f_ar, zeta = fit_damped_oscillation(seg[:, sel].mean(1), fps)
        out[name] = {"freq_hz": peak_frequency(seg[:, sel], fps), "ar2_hz": f_ar, "zeta": zeta,
                     "vertices": int(sel.sum()), "peak_mm": 1000.0 * float(np.abs(seg[:, sel]).max())}
    return out


def convergence(sim, job: Job, base=None) -> dict:
    """RMS(a - b) / RMS(b) of `job`'s offsets between sim's config (a) and 2x iterations / 2x substeps (b),
    each in a batch of one with sim's regions and layout (the same free nodes). base: sim's own result of
    `job` if already simulated. Returns {"iterations", "substeps"} relative RMS, the RMS differences in mm
    and the base run's stats."""
    cfg = sim.config
    base = sim.simulate_one(job) if base is None else base
    rms = lambda q: float(np.sqrt(np.mean(np.asarray(q, np.float64) ** 2)))  # noqa: E731
    out = {"config": {"iterations": cfg.iterations, "substeps": cfg.substeps}, "frames": int(len(base.offsets)),
           "base_stats": base.stats}
    for key, finer in (("iterations", cfg.replace(iterations=2 * cfg.iterations)),
                       ("substeps", cfg.replace(substeps=2 * cfg.substeps))):
        other = VolumeSimulator(sim.body, finer, batch=1, regions=sim.regions)
        other.layout = sim.layout  # sim's free nodes (made valid for its betas), not the mean shape's alone
        b = other.simulate_one(job).offsets
        out[key] = rms(base.offsets - b) / max(rms(b), 1e-30)
        out[f"{key}_rms_diff_mm"] = 1000.0 * rms(base.offsets - b)
    return out


# ---------------------------------------------------------------------------------------------------
# Contact: penetration depth between body parts


def winding_number(points, verts, faces, chunk: int = 16) -> np.ndarray:
    """Generalised winding number (P,) of a closed outward mesh at points (P, 3): the faces' solid angles
    / 4 pi (Van Oosterom & Strackee). 0 outside, 1 inside, 1/2 on the surface itself; a point of a surface
    that has passed through another part of it reads 3/2 (faces through the point add nothing). float32:
    only the sign of the sum's distance from 1/2 matters here."""
    points = np.asarray(points, np.float32)
    tri = np.asarray(verts, np.float32)[np.asarray(faces)]  # (F, 3, 3)
    dot = lambda p, q: np.einsum("pfi,pfi->pf", p, q)  # noqa: E731
    out = np.empty(len(points))
    for s in range(0, len(points), chunk):
        r = tri[None] - points[s:s + chunk, None, None]  # (p, F, 3 corners, 3)
        a, b, c = r[:, :, 0], r[:, :, 1], r[:, :, 2]
        la, lb, lc = (np.sqrt(dot(q, q)) for q in (a, b, c))
        den = la * lb * lc + dot(a, b) * lc + dot(a, c) * lb + dot(b, c) * la
        out[s:s + chunk] = np.arctan2(dot(a, np.cross(b, c)), den).sum(1, dtype=np.float64) / (2.0 * np.pi)
    return out


def _local_depth(points, verts, faces, part, radius, table, normals) -> np.ndarray:
    """`penetration_depth`'s plane test alone (candidates, not confirmed inside)."""
    from scipy.spatial import cKDTree

    ids = np.flatnonzero(part)
    dist, k = cKDTree(verts[ids]).query(points)
    y = ids[k]
    around = table[y]  # corner positions around y, padded with 3F
    n = normals[np.where(around < faces.size, around // 3, 0)]  # (P, D, 3)
    side = np.einsum("pdc,pc->pd", n, points - verts[y])
    side = np.where(around < faces.size, side, -np.inf)
    return np.where(dist <= radius, np.maximum(-side.max(1), 0.0), 0.0)


def penetration_depth(points, verts, faces, part, radius: float = 0.08, table=None, normals=None) -> np.ndarray:
    """How deep each point sits inside the closed surface (verts (V, 3), faces (F, 3)) near its part `part`
    (V,) bool: (P,) depths >= 0, metres.

    For a point x, y is the nearest vertex of the part; if |x - y| <= radius and x lies behind the plane of
    every face around y, its depth is the distance to the nearest of those planes, -max_f n_f . (x - y)
    (exact for a point over a face of a convex patch, a little less where the patch is finely curved). A
    point on the surface has depth 0 (it lies on a face around its nearest vertex), so the seam between two
    parts reads 0. That plane test is local: a point outside but behind a concave patch (an armpit) would
    pass it, so a candidate counts only where the whole mesh's winding number says it is inside (> 3/4:
    `winding_number`); penetrations deeper than `radius` are missed. table, normals: `incidence(faces.ravel(),
    V)` and the unit face normals of verts, when the caller has them."""
    points, verts, faces = np.asarray(points, np.float64), np.asarray(verts, np.float64), np.asarray(faces)
    table = incidence(faces.ravel(), len(verts)) if table is None else table
    normals = hostmath.face_normals(verts, faces) if normals is None else normals
    depth = _local_depth(points, verts, faces, part, radius, table, normals)
    hit = np.flatnonzero(depth > 0)
    if len(hit):
        depth[hit[winding_number(points[hit], verts, faces) <= 0.75]] = 0.0
    return depth


def _deepest(points, verts, faces, part, radius, table, normals, chunk: int = 16) -> float:
    """max(penetration_depth(...)) with the winding number of the deepest candidates only (cheap)."""
    depth = _local_depth(points, verts, faces, part, radius, table, normals)
    order = np.argsort(depth)[::-1][: int((depth > 0).sum())]
    for s in range(0, len(order), chunk):
        inside = winding_number(points[order[s:s + chunk]], verts, faces) > 0.75
        if inside.any():
            return float(depth[order[s:s + chunk]][inside].max())
    return 0.0


def contact_depths(verts, faces, parts: dict, surfaces: dict | None = None, radius: float = 0.08) -> dict:
    """{pair: (T,) deepest penetration per frame, m} of posed meshes verts (T, V, 3): each part's vertices
    (`regions.contact_parts`, seams left out) inside the other's surface (both ways, the larger). surfaces:
    the same pairs with the seams kept (`contact_parts(body, 0)`; default: parts). A surface without its
    seam is wrong where the parts meet: beside the armpit the torso's side wall is within the seam rings,
    and an arm against that wall reads as deep as the torso's front or back wall behind it."""
    faces = np.asarray(faces)
    surfaces = parts if surfaces is None else surfaces
    table = incidence(faces.ravel(), np.shape(verts)[1])
    out = {name: np.zeros(len(verts)) for name in parts}
    for t, v in enumerate(np.asarray(verts, np.float64)):
        normals = hostmath.face_normals(v, faces)
        for name, (a, b) in parts.items():
            sa, sb = surfaces[name]
            out[name][t] = max(_deepest(v[a], v, faces, sb, radius, table, normals),
                               _deepest(v[b], v, faces, sa, radius, table, normals))
    return out
