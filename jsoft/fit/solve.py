"""The Levenberg-Marquardt solves (shape, beta, poses) and their closed-form start, jitted.

    rot0, trans0 = kabsch_starts(rig, beta, targets)                          # (F, K, 3, 3), (F, 3)
    beta, rot, trans, status, steps = solve_shape(rig, rot0[:1], trans0[:1], targets[:1])
    (rot, trans, status, steps), last = solve_poses_scan(rig, beta, start, targets, valid)

One compile per body structure, subset size and chunk length. Only optimistix' `LevenbergMarquardt`
with `lx.Normal(lx.Cholesky())` is used (pinned set: jax 0.10.2, equinox 0.13.8, lineax 0.1.1,
optimistix 0.1.0), with a trust region that tolerates float32 rounding (`_TrustRegion`). Targets are
metres; inside, the residuals of `jsoft.fit.rig` (micrometres, unknowns in mrad and mm).
"""
from __future__ import annotations

from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx

from jsoft.body.rotations import aa_to_matrix, matrix_to_aa
from jsoft.fit.rig import RES, Rig, apply_delta, beta_residual, pose_residual, rest_pose, shape_residual

CONVERGED, MAX_STEPS, FAILED = 0, 1, 2  # per-frame solver status codes


class _TrustRegion(optx.ClassicalTrustRegion):
    """optimistix' classical trust region (the LM damping update), with a ratio test that tolerates the
    float32 rounding of the loss.

    Near the optimum the predicted reduction of a step falls below the rounding of 0.5 |r|^2 (~3e-6 of
    the loss with 1 mm noise; ~1 um^2 on noise-free meshes), so the plain test rejects the final, tiny
    step, shrinks the step size and tries again, ~10 wasted Jacobians per frame. Here a step whose loss
    change lies within that rounding band is accepted (step size kept), and LM's Cauchy test then stops.
    """

    rel_noise: float = 1e-5  # relative rounding of a float32 sum of squares (with margin)
    abs_noise: float = 1e-3  # per residual entry, um^2: rounding of the residuals themselves

    def step(self, first_step, y, y_eval, f_info, f_eval_info, state):
        y_diff = jax.tree_util.tree_map(lambda a, b: a - b, y_eval, y)
        predicted = self.predict_reduction(y_diff, f_info)  # negative
        f_min = f_info.as_min()
        f_diff = f_eval_info.as_min() - f_min
        n = sum(x.size for x in jax.tree_util.tree_leaves(f_info.residual))
        noise = self.rel_noise * jnp.abs(f_min) + self.abs_noise * n
        within = jnp.abs(f_diff) <= noise
        accept = (f_diff <= self.low_cutoff * predicted) | within | first_step
        good = (f_diff < self.high_cutoff * predicted) & (predicted < 0) & ~within & ~first_step
        mul = jnp.where(accept, jnp.where(good, self.high_constant, 1.0), self.low_constant)
        new_size = mul * state.step_size
        return new_size, accept, optx.RESULTS.successful, type(state)(step_size=new_size)


def _solver(atol: float, rtol: float):
    """optimistix LevenbergMarquardt with the rounding-tolerant trust region.

    lx.Normal(lx.Cholesky()) was ~2x faster than the default QR on a body-sized problem; max_norm makes
    atol a per-unknown (mrad, mm) and per-residual (um) bound.
    """
    lm = optx.LevenbergMarquardt(rtol=rtol, atol=atol, norm=optx.max_norm, linear_solver=lx.Normal(lx.Cholesky()))
    return eqx.tree_at(lambda s: s.search, lm, _TrustRegion())


def _status(result):
    """optimistix RESULTS -> CONVERGED, MAX_STEPS (stopped at max_steps: on soft-tissue data LM can crawl
    along a nearly flat valley, e.g. the two short neck bones trading angle, while the vertices no longer
    move) or FAILED (anything else), int32."""
    # optimistix reports its own step limit as nonlinear_max_steps_reached (max_steps_reached is lineax's).
    at_limit = (result == optx.RESULTS.nonlinear_max_steps_reached) | (result == optx.RESULTS.max_steps_reached)
    return jnp.where(result == optx.RESULTS.successful, CONVERGED, jnp.where(at_limit, MAX_STEPS, FAILED)).astype(jnp.int32)


# ---------------------------------------------------------------------------------------------------
# Closed-form start: per-joint weighted Kabsch


def _kabsch(wt, src, dst):
    """Weighted rigid fit dst ~ R src + t for each of K weight columns.

    wt (N, K), src (N, 3), dst (N, 3) -> (R (K, 3, 3), t (K, 3), reliable (K,) bool). A column is
    unreliable when it carries too little weight or its points are (nearly) collinear.
    """
    m = jnp.sum(wt, 0)
    ms = jnp.maximum(m, 1e-12)
    cs = jnp.einsum("vk,vi->ki", wt, src) / ms[:, None]
    cd = jnp.einsum("vk,vi->ki", wt, dst) / ms[:, None]
    h = jnp.einsum("vk,vi,vj->kij", wt, src, dst) - ms[:, None, None] * jnp.einsum("ki,kj->kij", cs, cd)
    u, sv, vt = jnp.linalg.svd(h)
    r = jnp.einsum("kji,klj->kil", vt, u)  # V U^T
    det = jnp.linalg.det(r)
    fix = jnp.stack([jnp.ones_like(det), jnp.ones_like(det), jnp.sign(det)], -1)
    r = jnp.einsum("kji,kj,klj->kil", vt, fix, u)
    reliable = (m > 3.0) & (sv[:, 1] > 1e-3 * jnp.maximum(sv[:, 0], 1e-20))
    return r, cd - jnp.einsum("kij,kj->ki", r, cs), reliable


def kabsch_start(rig: Rig, beta, target):
    """Closed-form pose start for one mesh: target (N, 3) metres -> (rot (K, 3, 3) local, trans (3,)).

    Each joint's global rotation is the Kabsch fit of the vertices it skins (weights squared, so that
    dominant vertices count most); a joint without enough well-spread vertices keeps its parent's
    rotation. The root's rotation and position give the global alignment (any placement and heading,
    upside down too); a degenerate root falls back to a Kabsch fit of the whole mesh.
    """
    rest, joints = rest_pose(rig, beta)
    r, t, ok = _kabsch(rig.weights ** 2, rest, target)
    r_all, t_all, _ = _kabsch(jnp.ones((rest.shape[0], 1), rest.dtype), rest, target)
    g = [jnp.where(ok[0], r[0], r_all[0])]
    t0 = jnp.where(ok[0], t[0], t_all[0])
    local = [g[0]]
    for j in range(1, len(rig.parents)):
        gp = g[rig.parents[j]]
        gj = jnp.where(ok[j], r[j], gp)
        g.append(gj)
        local.append(gp.T @ gj)
    trans = g[0] @ joints[0] + t0 - joints[0]  # posed root = R J0 + t; M's root sits at J0 + trans
    return jnp.stack(local), trans


@jax.jit
def kabsch_starts(rig: Rig, beta, targets):
    """`kabsch_start` for F meshes: targets (F, N, 3) -> (rot (F, K, 3, 3), trans (F, 3))."""
    return jax.vmap(lambda x: kabsch_start(rig, beta, x))(targets)


# ---------------------------------------------------------------------------------------------------
# Pose solves


def _one_pose(rig, rest, joints, rot0, trans0, target, prior, solver, max_steps):
    """One frame's LM pose solve, target (N, 3) metres -> (rot, trans, status, steps), status as `_status`.

    The frame is moved to its centroid first: float32 residuals of a mesh 3 m from the origin carry
    ~0.25 um of rounding, which is where LM's ratio test starts rejecting good steps. Never returns a
    whole Solution (it does not survive vmap: optimistix #38, #63).
    """
    c = jnp.mean(target, 0)
    k = rot0.shape[0]
    y0 = (jnp.zeros((k, 3), rot0.dtype), jnp.zeros((3,), rot0.dtype))
    args = (rig, rest, joints, rot0, trans0 - c, (target - c) * RES, prior)
    sol = optx.least_squares(pose_residual, solver, y0, args=args, max_steps=max_steps, throw=False)
    rot, trans = apply_delta(rot0, trans0, sol.value)
    return rot, trans, _status(sol.result), sol.stats["num_steps"]


@partial(jax.jit, static_argnames=("max_steps", "atol", "rtol", "vectorize"))
def solve_poses(rig: Rig, beta, rot0, trans0, targets, prior=0.0, *, max_steps=30, atol=1.0, rtol=1e-2,
                vectorize=False):
    """Independent pose solves of F frames: rot0 (F, K, 3, 3), trans0 (F, 3), targets (F, N, 3) m
    -> (rot (F, K, 3, 3), trans (F, 3), status (F,), steps (F,)).

    vectorize=False runs the frames one after another (lax.map); True vmaps them, which is slower on CPU:
    a vmapped LM loop runs every frame for as many steps as the slowest one and evaluates both branches
    of its accept/reject conditionals.
    """
    rest, joints = rest_pose(rig, beta)
    solver = _solver(atol, rtol)

    def one(inp):
        r, t, x = inp
        return _one_pose(rig, rest, joints, r, t, x, prior, solver, max_steps)

    if vectorize:
        return jax.vmap(one)((rot0, trans0, targets))
    return jax.lax.map(one, (rot0, trans0, targets))


def _extrapolate(r1, t1, r2, t2, factor):
    """Constant-velocity guess for the next frame from the last two: R1 exp(f log(R2^T R1)), t1 + f (t1 - t2)."""
    step = matrix_to_aa(jnp.einsum("kji,kjl->kil", r2, r1))
    return r1 @ aa_to_matrix(factor * step), t1 + factor * (t1 - t2)


@partial(jax.jit, static_argnames=("max_steps", "atol", "rtol"))
def solve_poses_scan(rig: Rig, beta, start, targets, valid, prior=0.0, extrapolate=1.0, *, max_steps=30, atol=1.0,
                     rtol=1e-2):
    """Sequential pose solves, each frame warm-started from the last good solutions.

    start = (rot (K, 3, 3), trans (3,)) of the last two good frames, latest first: (r1, t1, r2, t2) (the
    same twice at the start of a sequence). Each frame starts from their constant-velocity extrapolation
    (scaled by `extrapolate`; 0 = the previous frame itself). targets (F, N, 3) m; valid (F,) bool:
    frames whose mesh is not finite are not used and leave the warm start alone, and neither does a solve
    that came out non-finite. Returns (per-frame (rot, trans, status, steps), the final start); frames
    without a mesh get status FAILED and 0 steps.
    """
    rest, joints = rest_pose(rig, beta)
    solver = _solver(atol, rtol)

    def step(carry, inp):
        target, ok = inp
        r1, t1, r2, t2 = carry
        r0, t0 = _extrapolate(r1, t1, r2, t2, extrapolate)
        safe = jnp.where(ok, target, 0.0)
        rot, trans, status, steps = _one_pose(rig, rest, joints, r0, t0, safe, prior, solver, max_steps)
        good = ok & jnp.all(jnp.isfinite(rot)) & jnp.all(jnp.isfinite(trans))
        new = (jnp.where(good, rot, r1), jnp.where(good, trans, t1), jnp.where(good, r1, r2), jnp.where(good, t1, t2))
        return new, (rot, trans, jnp.where(ok, status, FAILED), jnp.where(ok, steps, 0))

    last, out = jax.lax.scan(step, start, (targets, valid))
    return out, last


# ---------------------------------------------------------------------------------------------------
# Shape solves


@partial(jax.jit, static_argnames=("max_steps", "atol", "rtol"))
def solve_shape(rig: Rig, rot0, trans0, targets, *, max_steps=100, atol=1.0, rtol=1e-2):
    """Joint LM over beta and F frames' poses: rot0 (F, K, 3, 3), trans0 (F, 3), targets (F, N, 3) m
    -> (beta (B,), rot (F, K, 3, 3), trans (F, 3), status, steps)."""
    f, k = rot0.shape[:2]
    dt = rot0.dtype
    c = jnp.mean(targets, 1)  # each frame at its centroid (float32 rounding, see _one_pose)
    y0 = (jnp.zeros((rig.shapedirs.shape[-1],), dt), jnp.zeros((f, k, 3), dt), jnp.zeros((f, 3), dt))
    sol = optx.least_squares(shape_residual, _solver(atol, rtol), y0,
                             args=(rig, rot0, trans0 - c, (targets - c[:, None]) * RES), max_steps=max_steps, throw=False)
    beta, delta, dtrans = sol.value
    rot, trans = jax.vmap(lambda r, t, d, e: apply_delta(r, t, (d, e)))(rot0, trans0, delta, dtrans)
    return beta, rot, trans, _status(sol.result), sol.stats["num_steps"]


@partial(jax.jit, static_argnames=("max_steps", "atol", "rtol"))
def solve_beta(rig: Rig, beta0, rot, trans, targets, *, max_steps=100, atol=1.0, rtol=1e-2):
    """LM over beta alone with F poses fixed: rot (F, K, 3, 3), trans (F, 3), targets (F, N, 3) m
    -> (beta, status, steps). Each frame is moved to its centroid first (float32 rounding)."""
    c = jnp.mean(targets, 1)
    sol = optx.least_squares(beta_residual, _solver(atol, rtol), beta0,
                             args=(rig, rot, trans - c, (targets - c[:, None]) * RES), max_steps=max_steps, throw=False)
    return sol.value, _status(sol.result), sol.stats["num_steps"]
