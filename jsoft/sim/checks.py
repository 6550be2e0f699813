"""Controlled simulations that check a simulator against its design (they run `Simulator`).

  step_motion            a body at rest that starts translating at a constant velocity
  free_decay_by_region   measured frequency and damping of every region against its design
  fat_sweep              the same motions on bodies of fatness -2 .. +2 (`beta_for_fatness`)
  stop_decay             envelope time constant after the body freezes mid-motion
  substep_convergence    offsets with S and 2S substeps
  galilean               |u| under constant-velocity translation (should be ~0)
"""
from __future__ import annotations

import itertools

import numpy as np

from jsoft.body import hostmath
from jsoft.body import regions as R
from jsoft.body.lbs import shaped, skin
from jsoft.sim.signals import decay_time_constant, fit_damped_oscillation
from jsoft.sim.simulator import Job, Simulator


def step_motion(body, frames: int, step_frame: int, velocity) -> tuple[np.ndarray, np.ndarray]:
    """A body at rest that starts translating at `velocity` (3,) m/s at `step_frame`: theta, trans."""
    theta = np.zeros((frames, body.num_joints, 3), np.float32)
    trans = np.zeros((frames, 3), np.float32)
    t = np.arange(frames - step_frame) / 60.0
    trans[step_frame:] = t[:, None] * np.asarray(velocity, np.float32)
    return theta, trans


def free_decay_by_region(sim, beta=None, params=None, speed: float = 0.1, frames: int = 150, step: int = 40,
                         settle: int = 6, interior: float = 0.9) -> dict:
    """Free decay of every region after a sudden small velocity step, against its design.

    A body at rest starts moving at `speed` m/s along x, y or z (three sequences in one batch); each
    region is read in the push direction most aligned with its mean rest normal, as the mean normal
    displacement of its interior vertices (region weight >= `interior`, normal within 35 deg of the
    push). The step is smoothed only lightly (sim.config is used with smooth_hz = (25, 29)), so the decay
    is free from `settle` frames after the step on. Returns {region: {"freq_hz", "zeta", "design_freq_hz",
    "design_zeta", "freq_rel_err", "zeta_abs_err", "vertices"}}.
    """
    body = sim.body
    beta = np.zeros(body.num_betas, np.float32) if beta is None else np.asarray(beta, np.float32)
    params = sim.tissue(beta) if params is None else params
    cfg = sim.config.replace(smooth_hz=(25.0, 29.0), burn_in=0)
    runner = Simulator(body, cfg, batch=3, regions=sim.regions)
    dirs = np.eye(3)
    jobs = []
    for k in range(3):
        theta, trans = step_motion(body, frames, step, speed * dirs[k])
        jobs.append(Job(f"step_{'xyz'[k]}", beta, theta, trans, params))
    out = runner.simulate_many(jobs)

    normals = hostmath.vertex_normals(np.asarray(shaped(body, beta)), body.faces)
    res = {}
    regions = sim.regions
    for name in regions.names:
        if name == R.STIFF:
            continue
        sel = (regions.weights[:, regions.index(name)] >= interior) & (np.asarray(params.soft) > 0)
        if sel.sum() < 3:
            continue
        mean_n = normals[sel].mean(0)
        k = int(np.argmax(np.abs(mean_n)))
        sign = np.sign(mean_n[k])
        sel = sel & (sign * normals[:, k] > np.cos(np.radians(35)))
        if sel.sum() < 1:
            continue
        theta, trans = step_motion(body, frames, step, speed * dirs[k])
        xhat = np.asarray(skin(body, beta, theta, trans))
        u = out[k].vertices - xhat
        sig = np.einsum("tvc,vc->tv", u[:, sel], normals[sel])
        seg = sig[step + settle: step + settle + 60]
        # Fit each vertex and take medians: averaging vertices first would read their small phase
        # differences as extra damping.
        fits = np.array([fit_damped_oscillation(seg[:, i], cfg.fps) for i in range(seg.shape[1])])
        f, z = (float(np.nanmedian(fits[:, 0])), float(np.nanmedian(fits[:, 1])))
        f_design = float(np.exp(np.mean(np.log(np.asarray(params.freq)[sel]))))
        z_design = float(np.mean(np.asarray(params.zeta)[sel]))
        res[name] = {"freq_hz": f, "zeta": z, "design_freq_hz": f_design, "design_zeta": z_design,
                     "freq_rel_err": abs(f - f_design) / f_design, "zeta_abs_err": abs(z - z_design),
                     "vertices": int(sel.sum())}
    return res


def beta_for_fatness(body, phi_target: float, stats=None, axis: int = 1, span: float = 5.0) -> np.ndarray:
    """A beta (zeros except beta[axis]) whose fatness phi is phi_target (linear interpolation on a grid)."""
    grid = np.linspace(-span, span, 41).astype(np.float32)
    betas = np.zeros((len(grid), body.num_betas), np.float32)
    betas[:, axis] = grid
    phi = np.asarray(R.fatness(body, betas, stats))
    order = np.argsort(phi)
    b = np.zeros(body.num_betas, np.float32)
    b[axis] = float(np.interp(phi_target, phi[order], grid[order]))
    return b


def fat_sweep(sim, motions: dict, stats=None, phis=(-2.0, -1.0, 0.0, 1.0, 2.0)) -> dict:
    """Mean |Delta| (mm) and mean offset speed (mm/s) of the same motions on bodies of fatness phi.

    motions: {name: (theta, trans)}. Shapes vary beta[1] only (the fat axis of the default body).
    Returns per-phi numbers, ratio_mean_offset / ratio_speed (phi = +2 over phi = -2), monotonic, and
    `_renders` (frames of the first motion on the heaviest and thinnest body).
    """
    body = sim.body
    betas = [beta_for_fatness(body, p, stats) for p in phis]
    jobs, keys = [], []
    for i, beta in enumerate(betas):
        for m, (th, tr) in motions.items():
            jobs.append(Job(f"fat_sweep_phi{phis[i]:+.0f}_{m}", beta, th, tr))
            keys.append((i, m))
    res = sim.simulate_many(jobs)
    rows = []
    for i, p in enumerate(phis):
        mags, speeds = [], []
        for j, (k, m) in enumerate(keys):
            if k != i:
                continue
            off = res[j].offsets
            mags.append(1000 * float(np.linalg.norm(off, axis=-1).mean()))
            speeds.append(1000 * float(np.linalg.norm(np.diff(off, axis=0), axis=-1).mean() * sim.config.fps))
        rows.append({"phi": p, "beta1": float(betas[i][1]), "mean_offset_mm": float(np.mean(mags)),
                     "mean_speed_mm_s": float(np.mean(speeds))})
    lo, hi = rows[0], rows[-1]
    first = next(iter(motions))
    renders = {}
    for label, i in (("thin", 0), ("heavy", len(phis) - 1)):
        j = keys.index((i, first))
        renders[label] = (betas[i], res[j].vertices, res[j].offsets, phis[i])
    mono = all(b["mean_offset_mm"] > a["mean_offset_mm"] and b["mean_speed_mm_s"] > a["mean_speed_mm_s"]
               for a, b in itertools.pairwise(rows))
    return {"rows": rows, "ratio_mean_offset": hi["mean_offset_mm"] / max(lo["mean_offset_mm"], 1e-12),
            "ratio_speed": hi["mean_speed_mm_s"] / max(lo["mean_speed_mm_s"], 1e-12), "monotonic": bool(mono),
            "_renders": renders}


def stop_decay(sim, theta, trans, stop: int | None = None, hold: int = 90, beta=None) -> dict:
    """Envelope time constant (s) of the soft tissue after the body freezes mid-motion.

    The motion plays until frame `stop` (default: its middle) and then holds that pose and position for
    `hold` frames; the decay is read from 6 frames after the stop on (the smoothed deceleration is over).
    """
    body = sim.body
    theta = np.asarray(theta, np.float32)
    trans = np.asarray(trans, np.float32)
    stop = len(theta) // 2 if stop is None else int(stop)
    th = np.concatenate([theta[:stop + 1], np.repeat(theta[stop:stop + 1], hold, 0)])
    tr = np.concatenate([trans[:stop + 1], np.repeat(trans[stop:stop + 1], hold, 0)])
    beta = np.zeros(body.num_betas, np.float32) if beta is None else beta
    verts = sim.simulate_one(Job("stop_decay", beta, th, tr)).vertices

    u = verts - np.asarray(skin(body, beta, th, tr))
    reg = sim.regions
    start = stop + 6
    out = {"stop_frame": int(stop)}
    soft = reg.label != reg.index(R.STIFF)
    seg = u[start:, soft].reshape(len(u) - start, -1)
    out["soft_time_constant_s"] = decay_time_constant(seg, sim.config.fps)
    out["regions"] = {}
    for name in reg.names:
        if name == R.STIFF or not reg.mask(name).any():
            continue
        out["regions"][name] = decay_time_constant(u[start:, reg.mask(name)].reshape(len(u) - start, -1), sim.config.fps)
    env = np.sqrt((u[:, soft] ** 2).sum(-1).mean(-1))
    out["envelope_mm"] = (1000 * env).tolist()
    return out


def substep_convergence(body, config, theta, trans, beta=None, regions=None) -> dict:
    """RMS difference of the offsets simulated with S and 2S substeps, relative to the 2S result."""
    beta = np.zeros(body.num_betas, np.float32) if beta is None else beta
    job = Job("substeps", beta, theta, trans)
    a = Simulator(body, config, batch=1, regions=regions).simulate_one(job).offsets
    b = Simulator(body, config.replace(substeps=2 * config.substeps), batch=1, regions=regions).simulate_one(job).offsets
    rms = lambda q: float(np.sqrt(np.mean(np.asarray(q, np.float64) ** 2)))
    return {"substeps": [config.substeps, 2 * config.substeps], "rel_rms": rms(a - b) / max(rms(b), 1e-30),
            "rms_diff_mm": 1000 * rms(a - b)}


def galilean(sim, frames: int = 120, velocity=(1.5, 0.0, 2.0)) -> float:
    """Max |u| (mm) over the sequence when the body translates at constant velocity (should be ~0)."""
    body = sim.body
    beta = np.zeros(body.num_betas, np.float32)
    theta = np.zeros((frames, body.num_joints, 3), np.float32)
    trans = (np.arange(frames)[:, None] / sim.config.fps * np.asarray(velocity)).astype(np.float32)
    verts = sim.simulate_one(Job("galilean", beta, theta, trans)).vertices
    return 1000.0 * float(np.abs(verts - np.asarray(skin(body, beta, theta, trans))).max())
