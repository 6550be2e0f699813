"""Body-body contact of the volume model: the skin of one part kept out of another part's skin (thigh /
thigh, upper arm / torso: the parts of `regions.contact_parts`; breast / torso and belly / thigh with
`VolumeConfig.tissue_contact`: `regions.tissue_contact_parts`; the validation measures all four), as a
position projection after every global solve, before `pd.project`'s constraints.

Per frame, from the skinned pose (`frame_partners`): each probe vertex i of a directed pair (part A into
part B) takes the nearest B vertex j and B's skinned vertex normal n_j there; the pair is active where
|x^_i - x^_j| < gate. Per iteration (`push`): where the penetration p = -(x_i - x_j) . n_j exceeds the
pair's allowance a_ij, i moves by (p - a_ij) s_i n_j, s_i = f_i / (f_i + f_j) with f = 1 for a simulated
node, 0 for a kinematic one (and 1 - pin for a crease-pinned one). The rest pose touches nowhere, so
whatever the plane test reads there (a concave junction: the top of the shoulder, the fold under a
breast, a heavy belly over the groin) is geometry, not contact. Two ways to say so (`pairs_of`): the
default bars such a pair (an infinite allowance: it is never a partner), judged on the mean shape's
rest pose; `VolumeConfig.contact_allowance` lets it act beyond its plane depth in the shape's own rest
pose (a candidate: docs/measurements/volume.md, ninth round). Every pair probes both ways, so
with both nodes simulated each moves half the gap, as the probe of its own direction; a node only ever
moves as a probe (no scatter to partners, which XLA's CPU scatter made slow). `pd.project` acts after
this, so flesh compresses at most half-way to its inner surface and stays within its reach: contact
deeper than the two tissue layers can take (skinning that sinks bone into bone) is left, and measured.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from jsoft.body import hostmath
from jsoft.body.geometry import vertex_normals
from jsoft.body.regions import contact_parts, paint, tissue_contact_parts


class Pairs(NamedTuple):
    """A body's contact candidates (jnp): skin (V,) solver index of every skin vertex; faces (F, 3) the skin
    mesh; probe, surface: per directed pair, (P,) / (Q,) skin vertex indices of the probing part and of
    the surface it is kept out of; allow: per directed pair, (P, Q) each (probe, surface vertex) pair's
    allowance, m, inf where barred (`pairs_of`), or (P, Q, N) one per sequence of a batch (`stack`)."""

    skin: jnp.ndarray
    faces: jnp.ndarray
    probe: tuple
    surface: tuple
    allow: tuple


def pairs_of(body, skin, rest=None, gate: float = 0.08, tissue: bool = False, allowance: bool = False,
             regions=None) -> Pairs:
    """The thigh / thigh and upper arm / torso pairs of `body` (and with tissue the breast / torso and
    belly / thigh pairs, `regions.tissue_contact_parts`), both ways, probes without the seam between the
    parts and surfaces with it (`checks.contact_depths` says why); skin (V,) solver indices; rest (V, 3)
    the rest skin the plane test is read on (default: the body's template). A pair within the gate that
    the test finds behind the plane there is barred, or with allowance allowed that depth; regions: the
    painting the tissue pairs come from (default `regions.paint(body)`)."""
    rest = np.asarray(body.template if rest is None else rest, np.float64)
    normals = hostmath.vertex_normals(rest, body.faces)
    probe, surface, allow = [], [], []
    apart, full = contact_parts(body), contact_parts(body, 0)
    if tissue:
        regions = paint(body) if regions is None else regions  # painted once for both seam settings
        apart = {**apart, **tissue_contact_parts(body, regions=regions)}
        full = {**full, **tissue_contact_parts(body, 0, regions)}
    for name, (a, b) in apart.items():
        for p, q in ((a, full[name][1]), (b, full[name][0])):
            ip, iq = np.flatnonzero(p), np.flatnonzero(q)
            d = rest[ip][:, None] - rest[iq][None]
            depth = -np.einsum("pqc,qc->pq", d, normals[iq])
            probe.append(jnp.asarray(ip.astype(np.int32)))
            surface.append(jnp.asarray(iq.astype(np.int32)))
            rest_depth = np.where(np.linalg.norm(d, axis=-1) < gate, np.maximum(depth, 0.0), 0.0)
            allow.append(jnp.asarray(rest_depth if allowance else np.where(rest_depth > 0, np.inf, 0.0), jnp.float32))
    return Pairs(jnp.asarray(np.asarray(skin, np.int32)), jnp.asarray(np.asarray(body.faces, np.int32)),
                 tuple(probe), tuple(surface), tuple(allow))


def stack(pairs) -> Pairs:
    """One Pairs for a batch whose sequence j has pairs[j] (one body, other shapes): allowances (P, Q, N),
    or pairs[0] where they are all the same (the default's bars, read on the mean shape)."""
    if all(np.array_equal(a, b) for p in pairs[1:] for a, b in zip(p.allow, pairs[0].allow)):
        return pairs[0]
    return pairs[0]._replace(allow=tuple(jnp.stack(a, -1) for a in zip(*(p.allow for p in pairs))))


def frame_partners(pairs: Pairs, xh, gate: float = 0.08) -> tuple:  # gate: as `pairs_of`'s
    """Per directed pair (partner (P, N) solver index, normal (P, N, 3) unit, active (P, N) bool, allowance
    (P, N) m) from the skinned nodes xh (n, 3, N) in solver order."""
    skin = jnp.moveaxis(xh[pairs.skin], -1, 0)  # (N, V, 3)
    normals = vertex_normals(skin, pairs.faces)
    col = jnp.arange(skin.shape[0])[None]
    out = []
    for probe, surface, allow in zip(pairs.probe, pairs.surface, pairs.allow):
        a, b = skin[:, probe], skin[:, surface]  # (N, P, 3), (N, Q, 3)
        d2 = sum((a[:, :, None, c] - b[:, None, :, c]) ** 2 for c in range(3))  # (N, P, Q), exact differences
        barred = jnp.isinf(allow)[None] if allow.ndim == 2 else jnp.moveaxis(jnp.isinf(allow), -1, 0)
        d2 = jnp.where(barred, jnp.inf, d2)
        k = jnp.argmin(d2, axis=2).T  # (P, N)
        near = jnp.min(d2, axis=2).T
        row = jnp.arange(len(probe))[:, None]
        a_k = allow[row, k] if allow.ndim == 2 else allow[row, k, col]
        j = surface[k]  # skin vertex of the partner
        out.append((pairs.skin[j], normals[col, j], near < gate * gate, a_k))
    return tuple(out)


def push(x, xk, pairs: Pairs, partners: tuple, pin=None):
    """The free nodes x (n_f, 3, N) moved out of the other parts (kinematic nodes xk (n_k, 3, N) fixed);
    pin (n_f, N): `pd.project`'s crease pin (a pinned node leaves the move to its partner)."""
    nf, n = x.shape[0], x.shape[-1]
    movable = jnp.ones((nf + 1, n), x.dtype) if pin is None else jnp.concatenate([1.0 - pin, jnp.ones((1, n))])
    x_all = jnp.concatenate([x, xk])
    col = jnp.arange(n)[None]
    for probe, (partner, normal, active, allow) in zip(pairs.probe, partners):
        i = pairs.skin[probe]  # (P,) static: each skin node probes in one directed pair at most
        xi = jnp.moveaxis(x_all[i], 1, 2)  # (P, N, 3)
        depth = -jnp.sum((xi - x_all[partner, :, col]) * normal, -1) - allow
        depth = jnp.where(active, jnp.maximum(depth, 0.0), 0.0)
        fi, fj = (movable[jnp.minimum(k, nf), col] * (k < nf) for k in (i[:, None], partner))
        move = (depth * fi / jnp.maximum(fi + fj, 1e-6))[..., None] * normal  # (P, N, 3)
        x = x.at[jnp.where(i < nf, i, nf)].add(jnp.moveaxis(move, 2, 1), mode="drop")
    return x
