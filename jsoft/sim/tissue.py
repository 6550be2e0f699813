"""Per-vertex soft-tissue parameters of a shaped body: the simulator's design table on painted regions.

The simulator needs, per vertex, a natural frequency f (Hz), a damping ratio zeta and a tissue
thickness h (m); h sets the hardening onset d = 0.5 h, the inner-body contact depth c = 0.4 h and the
strain limit u_max = 1.5 h (`jsoft.sim.simulator`). They come from the anatomical regions of
`jsoft.body.regions` (everything outside them is stiff and kinematic), blended by the regions'
diffused weights. Per shape the fatness phi scales thickness and frequency: h = h0 clip(1 + k phi,
0.3, 2) with k = 0.35 for fat-bearing regions and 0.15 for muscle, f = f0 h0 / h clipped to 1.5-20 Hz;
the breast region blends between female-breast and male-chest parameters by the breast-prominence
score. How the table was chosen and measured: docs/measurements/sim.md. Units: metres, seconds, Hz.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from jsoft.body.regions import (
    PARTS,
    STIFF,
    PopulationStats,
    Regions,
    breast_prominence,
    breast_score,
    fat_proxy,
    joint_parts,
    paint,
    part_weights,
    population_stats,
)

# ---------------------------------------------------------------------------------------------------
# The design table (mean body), keyed by `jsoft.body.regions.SOFT_REGIONS`: f0 Hz, zeta, h0 m, fat coefficient.


class RegionDesign(NamedTuple):
    f0: float  # natural frequency of the tether, Hz
    zeta: float  # damping ratio
    h0: float  # tissue thickness at phi = 0, metres
    fat: float  # thickness gain per unit phi: 0.35 fat-bearing, 0.15 muscle


REGIONS: dict[str, RegionDesign] = {
    "breasts": RegionDesign(2.8, 0.12, 0.048, 0.35),  # female design; blended to "chest" by prominence
    "belly": RegionDesign(5.0, 0.15, 0.030, 0.35),
    "flanks": RegionDesign(5.5, 0.15, 0.025, 0.35),
    "buttocks": RegionDesign(5.5, 0.17, 0.035, 0.35),
    "thighs": RegionDesign(8.0, 0.21, 0.025, 0.35),
    "upper_arms": RegionDesign(6.0, 0.17, 0.0175, 0.35),
    "chest": RegionDesign(7.5, 0.22, 0.015, 0.15),  # male chest (front); also the muscle variant of breasts
    "upper_back": RegionDesign(7.5, 0.22, 0.015, 0.15),
    "cheeks": RegionDesign(8.5, 0.25, 0.010, 0.35),
    "calves": RegionDesign(10.0, 0.25, 0.0125, 0.15),
}
FREQ_RANGE_HZ = (1.5, 20.0)
THICKNESS_FACTOR_RANGE = (0.3, 2.0)


# ---------------------------------------------------------------------------------------------------
# Per-vertex parameters of one shape


class TissueParams(NamedTuple):
    """Per-vertex soft-tissue parameters of one shaped body, all (V,) float32 NumPy arrays.

    freq: natural frequency of the tether, Hz; zeta: damping ratio; thickness: tissue thickness h, m
    (0 on kinematic vertices); soft: 1 where the vertex is simulated, 0 where it is kinematic (Delta = 0).
    """

    freq: np.ndarray
    zeta: np.ndarray
    thickness: np.ndarray
    soft: np.ndarray


class ShapeInfo(NamedTuple):
    phi: float  # standardised fatness
    fat_proxy: float  # volume / stature^2
    breast: float  # breast-design blend weight in [0, 1]
    prominence: float  # metres


def tissue(body, beta=None, regions: Regions | None = None, *, stats: PopulationStats | None = None,
           phi: float | None = None, breast: float | None = None, soft_threshold: float = 0.2,
           full_weight: float = 0.75, min_thickness: float = 0.002,
           fat_scaling: bool = True) -> tuple[TissueParams, ShapeInfo]:
    """Per-vertex parameters of shape beta, with the shape scores they came from.

    phi / breast override the measured fatness and breast blend (ablations, tests); soft_threshold: a
    vertex whose blended soft weight is below it is kinematic (exactly Delta = 0), which keeps the stiff
    regions still; from full_weight on a vertex has its region's full thickness (between the two it thins
    and stiffens); tissue thinner than min_thickness (m) is kinematic too; fat_scaling=False uses the
    mean-body table for every shape.
    """
    regions = paint(body) if regions is None else regions
    beta = np.zeros(body.num_betas) if beta is None else np.asarray(beta, np.float64)
    proxy = float(fat_proxy(body, beta))
    stats = population_stats(body) if stats is None else stats
    phi_v = (proxy - stats.mean) / stats.std if phi is None else float(phi)
    prom = float(breast_prominence(body, beta, regions))
    b = float(breast_score(prom)) if breast is None else float(breast)

    names = [n for n in regions.names if n != STIFF]
    design = {n: REGIONS[n] for n in names}
    fb, fc = REGIONS["breasts"], REGIONS["chest"]
    design["breasts"] = RegionDesign(  # frequency and thickness blended geometrically, the rest linearly
        float(np.exp(b * np.log(fb.f0) + (1 - b) * np.log(fc.f0))), b * fb.zeta + (1 - b) * fc.zeta,
        float(np.exp(b * np.log(fb.h0) + (1 - b) * np.log(fc.h0))), b * fb.fat + (1 - b) * fc.fat)
    cols = [regions.index(n) for n in names]
    w = regions.weights[:, cols].astype(np.float64)  # (V, R-1) soft-region weights
    soft_w = w.sum(1)
    wn = w / np.maximum(soft_w, 1e-12)[:, None]
    f0 = np.array([design[n].f0 for n in names])
    z0 = np.array([design[n].zeta for n in names])
    h0 = np.array([design[n].h0 for n in names])
    k0 = np.array([design[n].fat for n in names])
    log_f = wn @ np.log(f0)
    zeta = wn @ z0
    h_design = np.exp(wn @ np.log(h0))
    k = wn @ k0
    factor = np.clip(1.0 + k * phi_v, *THICKNESS_FACTOR_RANGE) if fat_scaling else np.ones_like(k)
    # In the blend band at a region's border (soft weight below `full_weight`) the tissue thins out
    # towards the stiff side, and, as a shear layer (f ~ c_s / 4h), stiffens in proportion: amplitudes
    # then fall like h^2 while the strain limit falls like h, so the border neither binds the limit nor
    # shakes the stiff skin next to it. The interior keeps the table's frequency and damping.
    ramp = np.clip((soft_w - soft_threshold) / (full_weight - soft_threshold), 0.0, 1.0)
    thickness = h_design * factor * ramp
    # Tissue thinner than min_thickness is kinematic: its strain limit (1.5 h) would be smaller than the
    # motion the 20 Hz frequency cap still allows (about 1 mm at 1.5 g) and would bind all the time.
    soft = (soft_w >= soft_threshold) & (thickness >= min_thickness)
    thickness = np.where(soft, thickness, 0.0)
    freq = np.clip(np.exp(log_f) / (factor * np.maximum(ramp, 1e-3)), *FREQ_RANGE_HZ)
    params = TissueParams(freq.astype(np.float32), zeta.astype(np.float32), thickness.astype(np.float32),
                          soft.astype(np.float32))
    return params, ShapeInfo(float(phi_v), proxy, b, prom)


def with_base_layer(body, params: TissueParams, phi: float, thickness: float, freq: float,
                    bare: tuple[str, ...] = ("head", "hand", "foot"), fat: float = 0.15) -> TissueParams:
    """The painted parameters with a thin muscle-and-skin layer under every other vertex: where the painted
    tissue is thinner than `thickness` x clip(1 + fat phi, 0.3, 2) (m), that layer at `freq` Hz replaces it.
    Vertices skinned mostly (> 0.5) to a `bare` part (rig parts of `jsoft.body.regions`) keep the painting:
    the skin there lies on bone. Real flesh moves everywhere (real 4D data: every vertex), the painted
    regions alone leave two thirds of the body kinematic."""
    part_w = part_weights(body, joint_parts(body.joint_names))  # (V, P)
    on_bone = part_w[:, [PARTS.index(p) for p in bare]].sum(1) > 0.5
    h = thickness * float(np.clip(1.0 + fat * phi, *THICKNESS_FACTOR_RANGE))
    add = ~on_bone & (np.asarray(params.thickness) < h)
    return TissueParams(np.where(add, freq, params.freq).astype(np.float32), params.zeta,
                        np.where(add, h, params.thickness).astype(np.float32),
                        np.where(add, 1.0, params.soft).astype(np.float32))


def uniform_tissue(num_vertices: int, freq: float, zeta: float, thickness: float, soft=None) -> TissueParams:
    """The same parameters on every vertex (tests and free-decay checks); soft (V,) optional mask."""
    ones = np.ones(num_vertices, np.float32)
    s = ones if soft is None else np.asarray(soft, np.float32)
    return TissueParams(ones * freq, ones * zeta, ones * thickness * s, s)
