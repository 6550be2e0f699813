"""The flesh of one body shape for the volume model: the static settings (`VolumeConfig`), the tet layer of a
shape and which of its nodes move (`Layout`, shared by every shape of a body: one compile), the material
and the per-shape solver arrays (`Shape`) that `jsoft.sim.volume.simulate` scans over.

Material from the tissue painting (`jsoft.sim.tissue`): a fat layer of thickness h as a shear layer has
its fundamental mode at f = c_s / (4 h), c_s = sqrt(mu / rho), so each soft vertex's design frequency f and
thickness h give mu = rho (4 h f)^2; lambda follows from Poisson's ratio. Units: metres, seconds, Pa.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jsoft.body import hostmath
from jsoft.body.regions import Regions
from jsoft.sim.tissue import TissueParams
from jsoft.sim.volume import contact, pd, system, tets


@dataclasses.dataclass(frozen=True)
class VolumeConfig:
    """Static settings (hashable: changing one recompiles).

    layers: prism layers between skin and inner surface; substeps, iterations: implicit-Euler steps per
    frame and PD iterations per step (7: the fewest within fem.md's convergence target; volume.md,
    fourteenth round); poisson: nu (lambda = 2 mu nu / (1 - 2 nu)); density kg/m^3;
    min_thickness: the flesh under stiff skin, m (kinematic there, but the tets keep the layer closed);
    fold: thickness <= fold x the local convex curvature radius; repair: at most this fraction of the soft
    vertices may be made kinematic because a tet under them is inverted or flat at rest (more is an
    InputError); mass_damping alpha 1/s (15: zeta 0.24 at 5 Hz),
    stiffness_damping beta s (0.005 through the shear weights, `shear_damping`: zeta 0.08 at 5 Hz, 0.47 at 30 Hz;
    with BDF2 it damps the ringing of the stiff modes, which made 2x iterations change the offsets 10-40 %;
    through the whole PD matrix it over-damped the shear modes, docs/measurements/volume.md):
    Rayleigh, on the velocity relative to the skinning; gamma, chebyshev, polar, average, pressure:
    see `pd.Params` (polar 1: one warm-started rotation refinement per local step, the convergence of 2
    and faster, volume.md sixteenth round; average = the F-bar volume term, which blew up on the
    default body: off; gamma 2/3 and pressure 0.5, the regions' volumes held by a pressure each: chosen
    on the validation's clips for fem.md's volume target at 7 iterations, volume.md fifteenth round);
    gravity: the world-frame term about the rest-pose sag; burn_in: lead-in frames (the
    motion's point reflection about frame 0, as in the surface model) dropped from the output; chunk:
    frames per compiled scan call; modulus_scale: multiplies mu = rho (4 h f)^2 (calibration: a one-layer
    region is not the infinite shear layer of that formula; 0.5 puts the measured free-decay frequencies,
    5-8 Hz at 1, inside fem.md's 1.5-6 Hz band); max_speed: |v| above this (m/s) or a non-finite value is
    a blow-up; reach: a free node stays within reach x its tissue depth of its skinned place
    (`pd.project`; 0 = off; with the old non-conservative volume target, volume_energy off, a reach above
    about 0.6 let the nodes in the folds drift, docs/measurements/volume.md twelfth round); crease: per
    frame (linear in between), the free nodes of a tet whose volume ratio under pure skinning falls below
    crease + 0.3 are pulled towards their skinned place, fully at crease (0 = off);
    contact: the inner-body contact constraint of `pd.project` (off: an ablation); limit: contact and reach
    also as PD energy terms of weight limit x m / h^2 (`pd.Params.limit`; 0 = clamps only); cg: the global
    step by this many conjugate-gradient iterations on the sparse matrix (`pd.Params.cg`; 0 = dense inverse);
    base_thickness (m), base_freq (Hz): the thin layer under the skin outside the painted regions and off
    head, hands and feet (`tissue.with_base_layer`; 0 = the painted regions only); integrator: "euler"
    (implicit Euler) or "bdf2" (`pd.Params.bdf2`); shear_damping, restart, volume_energy: `pd.Params`; body_contact:
    thigh / thigh and upper arm / torso contact (`jsoft.sim.volume.contact`); tissue_contact: breast / torso and
    belly / thigh contact too; contact_allowance: the rest pose's concave junctions act beyond their depth in
    each shape's own rest pose instead of being barred on the mean shape's (tissue_contact needs it: a heavy
    belly rests on the groin). Both are candidates, off by default (docs/measurements/volume.md).
    side_margin: a free node is kept at least this fraction of its skinned height above the base of each
    tet whose other three nodes are kinematic (`pd.side_bound`, after the body-body contact; 0 = off): 0.1
    took every such inversion away on the validation's clips (57-64 % of the engine's own) and moved the
    offsets 1.0-1.5 %, volume.md sixteenth round.
    """

    layers: int = 1
    substeps: int = 1
    iterations: int = 7
    fps: float = 60.0
    poisson: float = 0.45
    modulus_scale: float = 0.5
    density: float = 1000.0
    min_thickness: float = 0.004
    fold: float = 0.5
    repair: float = 0.02
    mass_damping: float = 15.0
    stiffness_damping: float = 0.005
    gamma: float = 2.0 / 3.0
    chebyshev: float = 0.8
    polar: int = 1
    average: bool = False
    gravity: bool = True
    burn_in: int = 30
    chunk: int = 60
    max_speed: float = 30.0
    reach: float = 1.0
    crease: float = 0.01
    contact: bool = True
    limit: float = 0.0
    cg: int = 5
    base_thickness: float = 0.010
    base_freq: float = 10.0
    integrator: str = "bdf2"
    shear_damping: bool = True
    body_contact: bool = True
    tissue_contact: bool = False
    contact_allowance: bool = False
    side_margin: float = 0.1
    restart: bool = True
    volume_energy: bool = True
    pressure: float = 0.5

    def __post_init__(self):
        if self.tissue_contact and not self.contact_allowance:
            raise ValueError("tissue_contact needs contact_allowance (the mean shape's bar pushes a heavy body "
                             "at rest)")
        if self.integrator not in ("euler", "bdf2"):
            raise ValueError(f"integrator {self.integrator!r}: use 'euler' or 'bdf2'")

    def replace(self, **kw) -> VolumeConfig:
        return dataclasses.replace(self, **kw)

    def params(self) -> pd.Params:
        return pd.Params(h=1.0 / (self.fps * self.substeps), iterations=self.iterations, alpha=self.mass_damping,
                         beta=self.stiffness_damping, gamma=self.gamma, chebyshev=self.chebyshev,
                         polar=self.polar, average=self.average, limit=self.limit, cg=self.cg,
                         bdf2=self.integrator == "bdf2", shear_damping=self.shear_damping, restart=self.restart,
                         volume_energy=self.volume_energy, pressure=self.pressure)


# ---------------------------------------------------------------------------------------------------
# Geometry and material of one shape


class Layout(NamedTuple):
    """Which nodes move, shared by every shape of a body (one compile): free (n,) bool per node of the
    flesh numbering; keep (T,) bool tets with a free node; order (n,) solver order (free first);
    repaired: soft vertices made kinematic because of a bad rest tet."""

    free: np.ndarray
    keep: np.ndarray
    order: np.ndarray
    repaired: int


class Shape(NamedTuple):
    """Per-shape arrays for the scan (jnp), S = 1 or one shape per sequence (`stack`, as in system.System):
    sys (system.System); rest (n, 3, S) rest nodes in solver order; weights (n, K) skinning weights of each
    node; skin (V,) solver index of each skin node; skin_free (V,) 1 where the skin vertex is simulated, 0
    where it is kinematic; reach (n_f, S) the free nodes' displacement limit, m (`VolumeConfig.reach`); inner (n_f,) the index among the kinematic nodes of the inner-surface
    node of each free node's vertex (the skinned normal and depth of the contact constraint); pairs: the
    body-body contact candidates (`contact.Pairs`; with contact_allowance, each shape its own)."""

    sys: system.System
    rest: jax.Array
    weights: jax.Array
    skin: jax.Array
    skin_free: jax.Array
    reach: jax.Array
    inner: jax.Array
    pairs: contact.Pairs


def thickness_of(params: TissueParams, config: VolumeConfig) -> np.ndarray:
    return np.maximum(np.asarray(params.thickness, np.float64), config.min_thickness)


def flesh_of(body, beta, params: TissueParams, config: VolumeConfig, name: str, rounds: int = 6) -> tets.Flesh:
    """The flesh of shape beta. Where a tet comes out inverted or flat at rest (the inward offset folds
    where neighbouring normals diverge, more so on heavy bodies with thicker tissue), the tissue under its
    vertices is thinned by 0.7x per round (not below min_thickness), so the shapes of a dataset share the
    mean shape's layout."""
    rest = hostmath.shaped(body, beta)
    normals = hostmath.vertex_normals(rest, body.faces)
    h = thickness_of(params, config)
    for _ in range(rounds):
        flesh = tets.build(rest, normals, body.faces, h, config.layers, config.fold, name)
        hit = np.zeros(len(h), bool)
        hit[flesh.vertex[flesh.tets[~(tets.quality(flesh) > 0.02)]]] = True
        hit &= flesh.thickness > config.min_thickness * 1.001
        if not hit.any():
            break
        h = np.where(hit, np.maximum(0.7 * flesh.thickness, config.min_thickness), h)
    return flesh


def layout(fleshes: Sequence[tets.Flesh], soft, config: VolumeConfig, name: str) -> Layout:
    """Free nodes (all but the inner layer, under soft vertices) and kept tets, one for every shape in
    `fleshes` (the same mesh at several betas). Soft vertices under a tet that is inverted or flat at rest
    in any of them become kinematic (at most `config.repair` of them, else InputError); creases are
    handled per step (`_pin`)."""
    soft = np.asarray(soft, bool).copy()
    n_soft = max(int(soft.sum()), 1)
    flesh = fleshes[0]
    low = np.min([tets.quality(f) for f in fleshes], axis=0)
    repaired = 0
    for _ in range(8):
        free = soft[flesh.vertex] & (flesh.layer < config.layers)
        keep = free[flesh.tets].any(1)
        bad = keep & ~(low > 0.02)
        if not bad.any():
            break
        hit = np.unique(flesh.vertex[flesh.tets[bad]])
        repaired += int(soft[hit].sum())
        soft[hit] = False
        if repaired > config.repair * n_soft:
            for f in fleshes:
                tets.check(f, keep, name)  # raises the one-line error naming the body and the fix
    order = np.concatenate([np.flatnonzero(free), np.flatnonzero(~free)]).astype(np.int32)
    return Layout(free, keep, order, repaired)


def lame(flesh: tets.Flesh, params: TissueParams, lay: Layout, config: VolumeConfig):
    """Per kept tet (mu, lambda), Pa: mu = rho (4 h f)^2 averaged over the tet's simulated skin vertices."""
    f = np.asarray(params.freq, np.float64)
    mu_v = config.modulus_scale * config.density * (4.0 * flesh.thickness * f) ** 2
    vs = flesh.vertex[flesh.tets[lay.keep]]  # (T, 4); a kept tet has at least one simulated vertex
    free = lay.free[vs]  # vertex i's skin node is node i
    mu = np.where(free, mu_v[vs], 0.0).sum(1) / free.sum(1)
    nu = config.poisson
    return mu, 2.0 * mu * nu / (1.0 - 2.0 * nu)


def shape_arrays(body, beta, params: TissueParams, lay: Layout, regions: Regions, config: VolumeConfig,
                 name: str) -> Shape:
    """The solver arrays of one shape (the dense global matrix is inverted here, once per shape)."""
    flesh = flesh_of(body, beta, params, config, name)
    tets.check(flesh, lay.keep, name)
    inv = np.empty_like(lay.order)
    inv[lay.order] = np.arange(len(lay.order), dtype=np.int32)
    kept = inv[flesh.tets[lay.keep]]
    mu, lam = lame(flesh, params, lay, config)
    group = np.asarray(regions.label)[flesh.vertex[flesh.tets[lay.keep, 0]]]
    sys = system.build_system(flesh.nodes[lay.order], kept, int(lay.free.sum()), mu, lam, config.density,
                          config.params(), group, len(regions.names))
    weights = np.asarray(body.weights, np.float32)[flesh.vertex[lay.order]]
    f32 = lambda a: jnp.asarray(np.asarray(a, np.float32))  # noqa: E731
    depth = flesh.thickness[flesh.vertex[lay.order[: int(lay.free.sum())]]]
    reach = config.reach * depth if config.reach > 0 else np.full(len(depth), 1e3)
    inner = inv[flesh.vertex[lay.order[: len(depth)]] + config.layers * body.num_vertices] - len(depth)
    return Shape(sys, f32(flesh.nodes[lay.order][..., None]), f32(weights), jnp.asarray(inv[: body.num_vertices]),
                 f32(lay.free[: body.num_vertices]), f32(reach[:, None]), jnp.asarray(inner.astype(np.int32)),
                 contact.pairs_of(body, inv[: body.num_vertices],
                                  flesh.nodes[: body.num_vertices] if config.contact_allowance else None,
                                  tissue=config.tissue_contact, allowance=config.contact_allowance,
                                  regions=regions))


def stack(shapes: Sequence[Shape]) -> Shape:
    """One Shape for a batch whose sequence j has shape shapes[j] (the same layout); a single distinct
    shape stays unstacked (S = 1, the dense solve still applies)."""
    if all(s is shapes[0] for s in shapes):
        return shapes[0]
    return shapes[0]._replace(sys=system.stack([s.sys for s in shapes]),
                              rest=jnp.concatenate([s.rest for s in shapes], -1),
                              reach=jnp.concatenate([s.reach for s in shapes], -1),
                              pairs=contact.stack([s.pairs for s in shapes]))
