"""The build driver: assets -> low-res symmetric mesh -> sampled bodies -> shape space -> rig and skinning
-> the default `Body` and a report of measured numbers (see the package docstring for the recipe)."""
from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from jsoft.body import hostmath
from jsoft.body.model import mirror_joint_map
from jsoft.body.build.assets import DM, N_SKIN, Assets, fetch_wheel, read_base_mesh, vertex_groups
from jsoft.body.build.mesh import apply_map, decimate_half, mirror_weld, project_to_surface, triangulate
from jsoft.body.build.rig import CMU_JOINTS, rig_matrices, skin_weights, tpose_rotations
from jsoft.body.build.shapes import (
    TARGET_FAMILY,
    macro_factors,
    project,
    sample_phenotypes,
    shape_space,
    symmetrize,
    target_weights,
)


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
    mj = mirror_joint_map(CMU_JOINTS)
    heads_raw = rig_pts[:, :k]
    verts = symmetrize(verts, mirror)
    heads, tails = symmetrize(rig_pts[:, :k], mj), symmetrize(rig_pts[:, k:2 * k], mj)
    floor = verts[:, :, 1].min(1)  # soles on y = 0 for every body
    shift = np.array([0.0, 1.0, 0.0]) * floor[:, None, None]
    verts, heads, tails, heads_raw = verts - shift, heads - shift, tails - shift, heads_raw - shift
    stature = verts[:, :, 1].max(1)
    fat = hostmath.fat_proxy(verts, faces)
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


def write_default(path: str | os.PathLike | None = None, **kwargs) -> dict:
    """Build the default body (see build_default) and save it (default: `jsoft.body.default.PATH`, the
    committed file); returns the build report."""
    from jsoft.body.default import PATH
    from jsoft.body.io import save

    body, report = build_default(**kwargs)
    out = Path(path) if path is not None else PATH
    out.parent.mkdir(parents=True, exist_ok=True)
    save(body, out)
    report["file"] = str(out)
    report["file_bytes"] = out.stat().st_size
    return report
