"""Limb clearance of retargeted motion: upper arms and thighs swung outwards, frame by frame, by the
smallest angle that keeps each out of the torso / the other thigh beyond `allowance`.

Retargeting copies the captured bones' directions (`retarget`), so a clip captured on a slim subject
whose arms brush the flanks sinks the arms of a wider body several centimetres into its torso (measured
on the default dataset: median 39 mm over the sequences, up to 69 mm, every body; heavy bodies' thighs
up to 44 mm). No flesh model can undo that (the volume model's contact compresses each side at most
half-way to its inner surface): real people of that shape hold their arms and legs further out.

The measure is a capsule around the limb's bone (rest radius profile along the bone: the median
distance of the part's rest vertices, in 8 bins; its first 30 %, where limb and torso meet, left out) against the skinned vertices of the other part
(`regions.contact_parts`, with the seam): overlap = max over those vertices of r(s) - |q - bone(s)|. Per frame the
angle is found by bisection, about the forward axis of the limb joint's parent (abduction): an arm
alone against the fixed torso; the two thighs by half the angle each (the other thigh's vertices
turn rigidly with their hip). The angle is then held over `hold` seconds (a running maximum) and
smoothed (a Gaussian of sigma `hold` / 4), so the correction has no kinks for the simulator's inertia.
"""
from __future__ import annotations

import numpy as np

from jsoft.body import hostmath
from jsoft.body.regions import contact_parts, joint_parts
from jsoft.motion._batch import matrix_to_aa

_BINS = 8
_ROOT = 0.3  # of the bone's length from its joint


def _axis_rotation(axis, angle) -> np.ndarray:
    """(T, 3) unit axes, (T,) angles -> (T, 3, 3)."""
    return hostmath.rodrigues(np.asarray(axis) * np.asarray(angle)[:, None])


def _turn(points, pivot, rot):
    """points (T, P, 3) turned by rot (T, 3, 3) about pivot (T, 3)."""
    return (points - pivot[:, None]) @ np.swapaxes(rot, -1, -2) + pivot[:, None]


def _overlap(w, d, radius, w2=None) -> np.ndarray:
    """(T,) max over points of r(s) - their distance to a bone, from w (T, P, 3) the points minus the bone's
    start and d (T, 3) the bone; radius (_BINS,); w2 (T, P): |w|^2 when the caller has it. Points nearest
    the bone's first `_ROOT` part are left out: there limb and torso meet (the armpit)."""
    dd = np.maximum(np.sum(d * d, -1), 1e-12)[:, None]
    wd = (w @ d[..., None])[..., 0]
    s = np.minimum(wd / dd, 1.0)
    w2 = np.einsum("tpc,tpc->tp", w, w) if w2 is None else w2
    dist = np.sqrt(np.maximum(w2 - 2.0 * s * wd + s * s * dd, 0.0))
    r = np.interp(s, (np.arange(_BINS) + 0.5) / _BINS, radius)
    return np.where(s >= _ROOT, r - dist, -np.inf).max(1, initial=-np.inf)


def _profile(rest_vertices, p0, p1) -> np.ndarray:
    """(_BINS,) median distance of rest vertices (P, 3) to the bone p0 -> p1 per bin of s."""
    d = p1 - p0
    s = np.clip((rest_vertices - p0) @ d / (d @ d), 0.0, 1.0)
    dist = np.linalg.norm(rest_vertices - (p0 + s[:, None] * d), axis=1)
    k = np.minimum((s * _BINS).astype(int), _BINS - 1)
    out = np.array([np.median(dist[k == b]) if (k == b).any() else np.nan for b in range(_BINS)])
    good = np.isfinite(out)
    return np.interp(np.arange(_BINS), np.flatnonzero(good), out[good]) if good.any() else np.zeros(_BINS)


def _bisect(overlap, count: int, allowance: float, max_angle: float, steps: int = 10) -> np.ndarray:
    """(count,) the smallest angle in [0, max_angle] with overlap(angle) <= allowance (max_angle if none)."""
    bad0 = overlap(np.zeros(count)) > allowance
    lo, hi = np.zeros(count), np.where(bad0, max_angle, 0.0)
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        bad = overlap(mid) > allowance
        lo, hi = np.where(bad, mid, lo), np.where(bad, hi, mid)
    return np.where(bad0, hi, 0.0)


def _limbs(body, part: str, child_part: str, rest_joints) -> dict:
    """{"left" / "right": (joint, child joint)} of a part (by the rest joint's side)."""
    parts, parents = joint_parts(body.joint_names), list(body.parents)
    out = {}
    for k, name in enumerate(parts):
        kids = [c for c, par in enumerate(parents) if par == k and parts[c] == child_part]
        if name == part and kids:
            out["left" if rest_joints[k, 0] > 0 else "right"] = (k, kids[0])
    return out


def clear_limbs(body, beta, theta, trans, fps: float, allowance: float = 0.005, max_deg: float = 35.0,
                hold: float = 0.25) -> tuple[np.ndarray, dict]:
    """theta (T, K, 3) with the upper arms and thighs abducted where their capsules sink more than
    `allowance` (m) into the torso / the other thigh (the module docstring), and meta {limb: largest
    angle, degrees; "frames": fraction of frames changed}. trans (T, 3); the other joints are unchanged."""
    from scipy.ndimage import gaussian_filter1d, maximum_filter1d

    theta, trans = np.asarray(theta, np.float64), np.asarray(trans, np.float64)
    t = len(theta)
    beta = np.zeros(body.num_betas) if beta is None else np.asarray(beta, np.float64)
    rest_j, rest_v = hostmath.joints(body, beta), hostmath.shaped(body, beta)
    rot = hostmath.rodrigues(theta)
    g, tk = hostmath.joint_affines(body, beta, theta, trans)  # x = G v + t per joint
    p = tk + np.einsum("tkij,kj->tki", g, rest_j)  # the posed joints (a joint's own rest point maps there)
    weights = np.asarray(body.weights, np.float64)

    def skinned(m):  # (T, P, 3) LBS of the vertices in mask m: blended affines (one matmul), applied
        aff = (weights[m] @ np.concatenate([g.reshape(t, -1, 9), tk], -1).transpose(1, 0, 2).reshape(len(g[0]), -1))
        aff = aff.reshape(-1, t, 12).transpose(1, 0, 2)
        return np.einsum("tpij,pj->tpi", aff[..., :9].reshape(t, -1, 3, 3), rest_v[m]) + aff[..., 9:]

    forward = lambda k: g[:, body.parents[k]] @ np.array([0.0, 0.0, 1.0])  # noqa: E731
    sign = {"left": 1.0, "right": -1.0}  # +angle about +Z swings a left limb towards +X, outwards
    masks, full, left = contact_parts(body), contact_parts(body, 0), np.asarray(body.template)[:, 0] > 0
    turns: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # joint -> (axis (T, 3), signed angle (T,))
    meta: dict = {"allowance_mm": 1000.0 * allowance}
    span = max(int(round(hold * fps)), 1)

    def smooth(a):
        return np.maximum(gaussian_filter1d(maximum_filter1d(a, size=span, mode="nearest"), span / 4.0,
                                            mode="nearest"), 0.0)

    arms = _limbs(body, "upper_arm", "forearm", rest_j)
    if "arm_torso" in masks:
        torso = skinned(full["arm_torso"][1])
        for side, (k, c) in arms.items():
            own = masks["arm_torso"][0] & (left if side == "left" else ~left)
            radius, axis = _profile(rest_v[own], rest_j[k], rest_j[c]), forward(k)
            w = torso - p[:, k][:, None]  # the torso from the shoulder: fixed while the arm turns
            w2 = np.einsum("tpc,tpc->tp", w, w)
            bone = p[:, c] - p[:, k]

            def arm_overlap(a, w=w, w2=w2, bone=bone, axis=axis, radius=radius, s=sign[side]):
                return _overlap(w, np.einsum("tij,tj->ti", _axis_rotation(axis, s * a), bone), radius, w2)

            a = smooth(_bisect(arm_overlap, t, allowance, np.deg2rad(max_deg)))
            turns[k] = (axis, sign[side] * a)
            meta[f"{side}_arm_deg"] = float(np.rad2deg(a.max(initial=0.0)))
    legs = _limbs(body, "thigh", "shin", rest_j)
    if "thighs" in masks and set(legs) == {"left", "right"}:
        (kl, cl), (kr, cr) = legs["left"], legs["right"]
        pts = {"left": skinned(full["thighs"][0]), "right": skinned(full["thighs"][1])}
        radius = {"left": _profile(rest_v[masks["thighs"][0]], rest_j[kl], rest_j[cl]),
                  "right": _profile(rest_v[masks["thighs"][1]], rest_j[kr], rest_j[cr])}
        axes = {"left": forward(kl), "right": forward(kr)}

        def thigh_overlap(a):
            rl, rr = _axis_rotation(axes["left"], 0.5 * a), _axis_rotation(axes["right"], -0.5 * a)
            ql, qr = _turn(pts["left"], p[:, kl], rl), _turn(pts["right"], p[:, kr], rr)
            bl = np.einsum("tij,tj->ti", rl, p[:, cl] - p[:, kl])
            br = np.einsum("tij,tj->ti", rr, p[:, cr] - p[:, kr])
            return np.maximum(_overlap(ql - p[:, kr][:, None], br, radius["right"]),
                              _overlap(qr - p[:, kl][:, None], bl, radius["left"]))

        a = smooth(_bisect(thigh_overlap, t, allowance, np.deg2rad(max_deg)))
        turns[kl], turns[kr] = (axes["left"], 0.5 * a), (axes["right"], -0.5 * a)
        meta["thighs_deg"] = float(np.rad2deg(a.max(initial=0.0)))
    out = theta.copy()
    changed = np.zeros(t, bool)
    for k, (axis, a) in turns.items():
        hit = np.abs(a) > 1e-6
        if not hit.any():
            continue
        gp = g[hit, body.parents[k]]
        local = np.swapaxes(gp, -1, -2) @ _axis_rotation(axis[hit], a[hit]) @ gp @ rot[hit, k]
        out[hit, k] = matrix_to_aa(local)
        changed |= hit
    meta["frames"] = float(changed.mean()) if t else 0.0
    return out.astype(np.float32), meta
