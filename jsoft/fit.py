"""Levenberg-Marquardt fitting of shape and pose to registered 4D meshes, and offset extraction.

SoftSMPL Sec. 4.2: for each mesh S_t of a sequence solve argmin_{beta, theta} ||S - M(beta, theta)|| (Eq. 4),
beta on the first frame(s) and then theta (and the root translation) per frame with beta fixed, and take
the soft-tissue part Delta_t = W^-1(S_t, theta_t) - T - Bp(theta_t) - Bs(beta) (Eq. 3).

    res = fit_sequence(body, meshes)            # meshes (T, V, 3) metres, any placement and heading
    res.beta, res.theta, res.trans, res.offsets, res.residual_mm, res.status, res.flagged

The pipeline of `fit_sequence`:
1. Closed-form start (`kabsch_start`): a weighted Kabsch fit of each joint's rigid motion from the
   vertices it skins; local rotations follow down the tree. Global alignment comes with it, so a mesh
   may sit anywhere in space with any heading (upside down too).
2. Shape: LM over (beta, pose, translation) of the first frame (the paper's choice); with
   `shape_frames` > 1, then rounds of poses of all shape frames / beta over all of them.
3. Pose: LM over (pose, translation) per frame with beta fixed, each frame warm-started from a
   constant-velocity extrapolation of the last two solutions inside one `lax.scan` per chunk of frames.
4. Full-mesh residual and offsets (Eq. 3, `jsoft.body.offsets_from_mesh`) with the exact weights.
5. Check: frames whose solve failed, or whose residual is non-finite or far above the sequence median,
   are retried from three other starts; what still fails is flagged (never silently NaN).

What made it fast (default body: 3436 vertices, 31 joints; 2 shared CPU cores; details in the report
of issue 6): ~280 ms per frame naive -> ~18 ms per frame (~57 frames/s).
- An analytic pose Jacobian (`jax.custom_jvp` of the posed vertices): rotating joint k by omega turns
  every point its subtree carries about the posed joint p_k, so d x_i = sum_k (G_k omega_k) x (S_ik -
  c_ik p_k), S_ik the skinning-weighted sum of those points; pose correctives are differentiated in
  closed form too. 14x cheaper than forward-mode autodiff (which pushes 96 tangents through LBS), and
  flattened to one (3N, 3K) matrix because lineax materialises it by pushing unit tangents through the
  JVP (a plain matmul is ~2.5x faster than the 4-D contraction).
- The unknown is a delta from the warm start, R_k = R0_k exp(delta_k), in mrad and mm, and the residual
  is in micrometres: optimistix' trust region starts at damping 1 in these units, small next to J^T J,
  so steps are Gauss-Newton steps at once (with mm residuals a warm-started frame took ~12 steps, ~4 now).
- A trust region whose ratio test tolerates the float32 rounding of the loss (`_TrustRegion`), and
  frames moved to their centroid before the solve: near the optimum the plain test rejected the final,
  tiny step over and over (~10 wasted Jacobians per frame).
- A stratified subset of 512 vertices in the pose solve (the cost is ~3N x 96^2 per step; 1024 halved
  the speed for no accuracy gain) and sparse skinning weights (a gather of the <= 7 nonzero weights).
- Measured strategy choice: warm-started scan 57 frames/s (5.6 steps); independent closed-form starts
  (`strategy="kabsch"`, frames one after another) as fast but 6.8 steps; chunks vmapped from the
  previous chunk's last frame 6.6 frames/s (19 steps: far starts, and a vmapped LM runs every lane for
  the slowest lane's steps and both branches of its accept test).

Units: bodies and meshes in metres; inside the solver, micrometres (residuals) and milliradians /
millimetres (unknowns); residuals are reported in mm. Only optimistix' `LevenbergMarquardt` with
`lx.Normal(lx.Cholesky())` is used (pinned set: jax 0.10.2, equinox 0.13.8, lineax 0.1.1, optimistix 0.1.0).
"""
from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from jsoft.body import lbs
from jsoft.body.geometry import vertex_normals
from jsoft.body.model import Body
from jsoft.body.rotations import aa_to_matrix, matrix_to_aa, skew
from jsoft.errors import InputError, NumericalError

# ---------------------------------------------------------------------------------------------------
# Options and results


@dataclasses.dataclass(frozen=True)
class FitOptions:
    """Knobs of `fit_sequence` (the `fit` section of a run config has the same keys).

    pose_vertices     how many vertices enter the pose solve (stratified by dominant joint); 0 = all
    shape_frames      how many frames (evenly spread over the sequence, first included) fix beta: the
                      first frame with its pose (the paper), then shape_rounds rounds of poses of all
                      shape frames / beta over all of them (shape_rounds)
    strategy          "scan": each frame warm-started from the last solutions (lax.scan; the default);
                      "kabsch": each frame from its own closed-form start (frames independent);
                      "chunk": frames vmapped in chunks, each started from the previous chunk's last frame
    chunk             frames per compiled call (and per progress update)
    max_steps         LM steps per frame (pose); shape_max_steps for the shape solve
    atol, rtol        LM termination: every residual must change by less than atol + rtol |r| micrometres
                      and every unknown by less than atol mrad / mm in the last accepted step
    weight_tol        skinning weights below this are dropped in the solve only (sparse gathers); the
                      reported residual and offsets always use the exact weights
    pose_prior        weight (um per mrad) of a pull of every joint toward its start (the previous frame in
                      "scan"): temporal smoothing, biased toward the start; measured no help against soft
                      tissue on simulated data (it drags the joints the tissue moves), so 0 = off
    extrapolate       "scan": start each frame from the previous one moved on by this fraction of the last
                      frame-to-frame change (constant-velocity guess; 0 = the previous frame as it is)
    flag_factor       a frame is suspect when its residual exceeds flag_factor x the sequence median ...
    flag_floor_mm     ... and the median by at least this much (noise-free fits have tiny medians)
    retry             retry suspect frames from other starts before flagging them
    """

    pose_vertices: int = 512
    shape_frames: int = 1
    strategy: str = "scan"
    chunk: int = 64
    max_steps: int = 30
    shape_max_steps: int = 100
    atol: float = 1.0
    rtol: float = 1e-2
    weight_tol: float = 1e-5
    shape_rounds: int = 2
    pose_prior: float = 0.0
    extrapolate: float = 1.0
    flag_factor: float = 5.0
    flag_floor_mm: float = 5.0
    retry: bool = True

    def __post_init__(self):
        if self.strategy not in ("scan", "kabsch", "chunk"):
            raise ValueError(f"unknown fit strategy {self.strategy!r} (expected scan, kabsch or chunk)")
        if self.chunk < 1 or self.max_steps < 2 or self.shape_max_steps < 2 or self.shape_frames < 1 or self.shape_rounds < 0:
            raise ValueError("fit options: chunk >= 1, max_steps >= 2, shape_max_steps >= 2, shape_frames >= 1, "
                             "shape_rounds >= 0 expected")
        if self.atol <= 0 or self.rtol < 0 or self.pose_prior < 0 or self.flag_factor < 1 or self.flag_floor_mm < 0:
            raise ValueError("fit options: atol > 0, rtol >= 0, pose_prior >= 0, flag_factor >= 1, flag_floor_mm >= 0 expected")


@dataclasses.dataclass
class FitResult:
    """What `fit_sequence` found for one sequence of T frames (NumPy arrays).

    beta (B,), theta (T, K, 3) axis-angle local rotations, trans (T, 3) metres, offsets (T, V, 3) metres
    (rest-space Delta of Eq. 3; zeros on frames whose mesh is not finite), residual_mm (T,) mean vertex
    distance |S - M(beta, theta)| in mm (NaN where the mesh is not finite), status (T,) int32 per frame
    (CONVERGED 0; MAX_STEPS 1: LM stopped at max_steps, accepted when the residual is normal; FAILED 2),
    steps (T,) int LM steps (retries included), retried (T,) bool, flagged (T,) bool (still failing after
    the retries, or no finite mesh: do not train on these frames), shape_steps, shape_status, timing
    (seconds) and the options used.
    """

    beta: np.ndarray
    theta: np.ndarray
    trans: np.ndarray
    offsets: np.ndarray
    residual_mm: np.ndarray
    status: np.ndarray
    steps: np.ndarray
    retried: np.ndarray
    flagged: np.ndarray
    shape_steps: int
    shape_status: int
    timing: dict
    options: FitOptions

    @property
    def failed_frames(self) -> int:
        return int(self.flagged.sum())

    @property
    def converged(self) -> np.ndarray:
        return self.status == CONVERGED

    def arrays(self) -> dict:
        """The per-sequence arrays as a flat dict (what the fit stage stores)."""
        return {k: getattr(self, k) for k in
                ("beta", "theta", "trans", "offsets", "residual_mm", "status", "steps", "retried", "flagged")}


# ---------------------------------------------------------------------------------------------------
# The rig restricted to the fitted vertices


@dataclasses.dataclass(frozen=True)
class Rig:
    """A body restricted to N fitted vertices, with sparse skinning weights (S per vertex).

    template (N, 3), shapedirs (N, 3, B), posedirs (N, 3, P) (P = 0 without pose correctives),
    w_idx (N, S) int32 joint ids, w_val (N, S) weights (rows sum to 1), weights (N, K) the same dense,
    j_template (K, 3), j_shapedirs (K, 3, B), subtree (K, K) with subtree[k, j] = 1 when joint j is k or
    below k (so rotating k moves j), vweight (N,) the weight of each vertex's residual. Static: parents.
    """

    template: jax.Array
    shapedirs: jax.Array
    posedirs: jax.Array
    w_idx: jax.Array
    w_val: jax.Array
    weights: jax.Array
    j_template: jax.Array
    j_shapedirs: jax.Array
    subtree: jax.Array
    vweight: jax.Array
    parents: tuple[int, ...] = ()


jax.tree_util.register_dataclass(
    Rig, data_fields=["template", "shapedirs", "posedirs", "w_idx", "w_val", "weights", "j_template",
                      "j_shapedirs", "subtree", "vweight"], meta_fields=["parents"])


def subtree_matrix(parents: tuple[int, ...]) -> np.ndarray:
    """(K, K) float32: [k, j] = 1 when j == k or j descends from k."""
    k = len(parents)
    d = np.eye(k, dtype=np.float32)
    for j in range(k):  # parents[j] < j, so d[:, parents[j]] is complete when j is reached
        p = parents[j]
        if p >= 0:
            d[:, j] = np.maximum(d[:, j], d[:, p])
    return d


def select_vertices(body: Body, n: int, min_per_joint: int = 8) -> np.ndarray:
    """Indices of about n vertices for the pose solve: per dominant joint, a share proportional to its
    vertex count (at least `min_per_joint` where it has them, so every joint's rotation stays observable),
    spread over its region by farthest-point sampling. n <= 0 or n >= V gives all vertices."""
    w = np.asarray(body.weights)
    v = w.shape[0]
    if n <= 0 or n >= v:
        return np.arange(v)
    pts = np.asarray(body.template, np.float64)
    dom = np.argmax(w, axis=1)
    chosen = []
    for j in range(w.shape[1]):
        ids = np.flatnonzero(dom == j)
        if len(ids) == 0:
            continue
        m = min(len(ids), max(min_per_joint, round(n * len(ids) / v)))
        chosen.append(ids[_farthest_points(pts[ids], m)])
    return np.sort(np.concatenate(chosen))


def _farthest_points(p: np.ndarray, m: int) -> np.ndarray:
    """Greedy farthest-point sample of m rows of p (M, 3), starting next to the centroid."""
    first = int(np.argmin(np.linalg.norm(p - p.mean(0), axis=1)))
    out = [first]
    d = np.linalg.norm(p - p[first], axis=1)
    for _ in range(m - 1):
        i = int(np.argmax(d))
        out.append(i)
        d = np.minimum(d, np.linalg.norm(p - p[i], axis=1))
    return np.asarray(out)


def make_rig(body: Body, vertices: np.ndarray | None = None, weight_tol: float = 1e-5,
             vertex_weights: np.ndarray | None = None) -> Rig:
    """The solve's view of `body` on the given vertex ids (all by default), host-side, once per body.
    vertex_weights (V,): per-vertex residual weights of the solves (default 1)."""
    idx = np.arange(body.num_vertices) if vertices is None else np.asarray(vertices)
    vw = np.ones(body.num_vertices, np.float32) if vertex_weights is None else np.asarray(vertex_weights, np.float32)
    if vw.shape != (body.num_vertices,) or not np.all(np.isfinite(vw)) or np.any(vw < 0) or not np.any(vw[idx] > 0):
        raise InputError(None, f"vertex weights of shape {vw.shape}", f"({body.num_vertices},) finite, >= 0, not all 0")
    w = np.asarray(body.weights, np.float32)[idx]
    # Sparse weights: keep the S largest per vertex, S = the most weights above weight_tol any vertex has.
    s = max(1, int((w > weight_tol).sum(1).max()))
    order = np.argsort(-w, axis=1)[:, :s]
    val = np.take_along_axis(w, order, 1)
    val = np.where(val > weight_tol, val, 0.0)
    val = val / val.sum(1, keepdims=True)
    dense = np.zeros_like(w)
    np.put_along_axis(dense, order, val, 1)
    has_pd = lbs.has_pose_correctives(body)
    pd = np.asarray(body.posedirs, np.float32)[idx] if has_pd else np.zeros((len(idx), 3, 0), np.float32)
    return Rig(
        template=jnp.asarray(np.asarray(body.template, np.float32)[idx]),
        shapedirs=jnp.asarray(np.asarray(body.shapedirs, np.float32)[idx]),
        posedirs=jnp.asarray(pd), w_idx=jnp.asarray(order.astype(np.int32)), w_val=jnp.asarray(val.astype(np.float32)),
        weights=jnp.asarray(dense), j_template=jnp.asarray(np.asarray(body.j_template, np.float32)),
        j_shapedirs=jnp.asarray(np.asarray(body.j_shapedirs, np.float32)),
        subtree=jnp.asarray(subtree_matrix(tuple(body.parents))), vweight=jnp.asarray(vw[idx]),
        parents=tuple(int(p) for p in body.parents),
    )


# ---------------------------------------------------------------------------------------------------
# Pure model pieces (metres)


def _rest(rig: Rig, beta):
    """T + Bs(beta) on the rig's vertices (N, 3) and J(beta) (K, 3)."""
    return (rig.template + jnp.einsum("vcb,b->vc", rig.shapedirs, beta),
            rig.j_template + jnp.einsum("kcb,b->kc", rig.j_shapedirs, beta))


def _posed_points(rig: Rig, rest, joints, rot, trans):
    """Posed vertices from local rotation matrices.

    rest (N, 3) shaped rest vertices (no Bp yet), joints (K, 3), rot (K, 3, 3) local, trans (3,).
    Returns (x (N, 3), per-weight points x_is = G_j v_i + b_j (N, S, 3), G (K, 3, 3), posed joints (K, 3),
    Bp-corrected rest vertices (N, 3)).
    """
    g, p = lbs.forward_kinematics(rig.parents, rot, joints)
    b = p - jnp.einsum("kij,kj->ki", g, joints) + trans
    v = rest
    if rig.posedirs.shape[-1] > 0:
        v = v + jnp.einsum("vcp,p->vc", rig.posedirs, lbs.pose_feature(rot))
    x_is = jnp.einsum("vsij,vj->vsi", g[rig.w_idx], v) + b[rig.w_idx]
    x = jnp.einsum("vs,vsi->vi", rig.w_val, x_is)
    return x, x_is, g, p + trans, v


def _right_jacobian(phi):
    """SO(3) right Jacobian (K, 3) -> (K, 3, 3): d(R0 exp(phi)) = R0 exp(phi) [Jr(phi) dphi]_x."""
    t2 = jnp.sum(phi * phi, -1)
    small = t2 < 1e-6
    t2s = jnp.where(small, 1.0, t2)
    t = jnp.sqrt(t2s)
    a = jnp.where(small, 0.5 - t2 / 24.0, (1.0 - jnp.cos(t)) / t2s)
    b = jnp.where(small, 1.0 / 6.0 - t2 / 120.0, (t - jnp.sin(t)) / (t2s * t))
    k = skew(phi)
    return jnp.eye(3, dtype=phi.dtype) - a[..., None, None] * k + b[..., None, None] * (k @ k)


# The so(3) generators L_d = [e_d]_x, (3, 3, 3).
_GENERATORS = np.array([[[0, 0, 0], [0, 0, -1], [0, 1, 0]], [[0, 0, 1], [0, 0, 0], [-1, 0, 0]],
                        [[0, -1, 0], [1, 0, 0], [0, 0, 0]]], np.float32)


def _pose_jacobian(rig: Rig, x_is, g, p, v, rot):
    """d x / d omega (N, 3, K, 3), omega_k the local angular increment of joint k (dR_k = R_k [omega_k]_x).

    Rotating joint k by omega_k turns the points its subtree carries about the posed joint p_k, by the
    world-frame angle G_k omega_k: dx_i = sum_k (G_k omega_k) x (S_ik - c_ik p_k), S_ik = sum over the
    weights of vertex i on joints below k of w_is x_is, c_ik the sum of those weights. With pose
    correctives, the rest vertex moves too: dv_i = posedirs_i d ravel(R_k - I), carried by A_i = sum w G.
    """
    d = rig.subtree[:, rig.w_idx]  # (K, N, S): does weight s of vertex i ride on joint k?
    wd = rig.w_val[None] * d
    s = jnp.einsum("kvs,vsi->vki", wd, x_is)  # (N, K, 3)
    c = jnp.sum(wd, -1).T  # (N, K)
    lever = s - c[..., None] * p[None]
    jac = -jnp.einsum("vkab,kbc->vakc", skew(lever), g)
    if rig.posedirs.shape[-1] > 0:
        k1 = rot.shape[0] - 1
        pd = rig.posedirs.reshape(rig.posedirs.shape[0], 3, k1, 3, 3)
        dfeat = jnp.einsum("kab,dbc->kdac", rot[1:], _GENERATORS)  # d(R_k - I)/d omega_d = R_k L_d
        dv = jnp.einsum("vckab,kdab->vckd", pd, dfeat)  # (N, 3, K-1, 3)
        a_v = jnp.einsum("vs,vsij->vij", rig.w_val, g[rig.w_idx])
        jac = jac.at[:, :, 1:, :].add(jnp.einsum("vij,vjkd->vikd", a_v, dv))
    return jac


RES = 1e6  # solver residual units per metre (micrometres)
Y_ROT = 1e-3  # radians per unit of the rotation unknowns (mrad)
Y_TRANS = 1e-3  # metres per unit of the translation unknowns (mm)


def _apply_delta(rot0, trans0, y):
    """y = (delta (K, 3) mrad, dtrans (3,) mm) -> (rot (K, 3, 3), trans (3,) m)."""
    return rot0 @ aa_to_matrix(y[0] * Y_ROT), trans0 + y[1] * Y_TRANS


@jax.custom_jvp
def _posed_res(y, rig: Rig, rest, joints, rot0, trans0):
    """Posed rig vertices in micrometres (N, 3) at the delta y; its JVP is the analytic one (`_pose_jacobian`).
    Only y is ever differentiated: the tangents of the other arguments are ignored."""
    rot, trans = _apply_delta(rot0, trans0, y)
    return _posed_points(rig, rest, joints, rot, trans)[0] * RES


@_posed_res.defjvp
def _posed_res_jvp(primals, tangents):
    y, rig, rest, joints, rot0, trans0 = primals
    ddelta, dtrans = tangents[0]
    rot, trans = _apply_delta(rot0, trans0, y)
    x, x_is, g, p, v = _posed_points(rig, rest, joints, rot, trans)
    jac = _pose_jacobian(rig, x_is, g, p, v, rot) * (RES * Y_ROT)  # m / rad -> um / mrad
    # Fold the exponential map's right Jacobian in and flatten to one (3N, 3K) matrix: lineax
    # materialises the Jacobian by pushing the 3K + 3 unit tangents through this map, and a plain 2-D
    # matmul is ~2.5x faster on CPU than the same contraction as a 4-D einsum.
    jac = jnp.einsum("vakc,kcd->vakd", jac, _right_jacobian(y[0] * Y_ROT)).reshape(x.size, -1)
    dx = (jac @ ddelta.reshape(-1)).reshape(x.shape) + dtrans * (RES * Y_TRANS)
    return x * RES, dx


def _pose_residual(y, args):
    """LM residual of the per-frame pose solve: ((N, 3) um data term, (K, 3) prior term).

    args = (rig, rest, joints, rot0, trans0, target um, prior). The prior term, prior * delta (um per
    mrad), ties each joint to its start (the previous frame); FitOptions.pose_prior.
    """
    rig, rest, joints, rot0, trans0, target, prior = args
    return (_posed_res(y, rig, rest, joints, rot0, trans0) - target) * rig.vweight[:, None], jnp.asarray(prior)[..., None] * y[0]


def _pose_residual_autodiff(y, args):
    """The same residual without the custom JVP (the reference the analytic Jacobian is tested against)."""
    rig, rest, joints, rot0, trans0, target, prior = args
    rot, trans = _apply_delta(rot0, trans0, y)
    return (_posed_points(rig, rest, joints, rot, trans)[0] * RES - target) * rig.vweight[:, None], jnp.asarray(prior)[..., None] * y[0]


def _shape_residual(y, args):
    """LM residual of the shape solve over F frames, (F, N, 3) um.

    y = (beta (B,), delta (F, K, 3) mrad, dtrans (F, 3) mm); args = (rig, rot0 (F, K, 3, 3), trans0 (F, 3),
    target (F, N, 3) um). Plain autodiff: it runs once per sequence.
    """
    beta, delta, dtrans = y
    rig, rot0, trans0, target = args
    rest, joints = _rest(rig, beta)

    def one(r0, t0, d, dt):
        rot, trans = _apply_delta(r0, t0, (d, dt))
        return _posed_points(rig, rest, joints, rot, trans)[0] * RES

    return (jax.vmap(one)(rot0, trans0, delta, dtrans) - target) * rig.vweight[:, None]


def _beta_residual(beta, args):
    """LM residual of a shape-only solve with F poses held fixed, (F, N, 3) um: args = (rig, rot (F, K, 3, 3),
    trans (F, 3), target (F, N, 3) um)."""
    rig, rot, trans, target = args
    rest, joints = _rest(rig, beta)
    x = jax.vmap(lambda r, t: _posed_points(rig, rest, joints, r, t)[0] * RES)(rot, trans)
    return (x - target) * rig.vweight[:, None]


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
    rotation. The root's rotation and position give the global alignment; a degenerate root falls back to
    a Kabsch fit of the whole mesh.
    """
    rest, joints = _rest(rig, beta)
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


# ---------------------------------------------------------------------------------------------------
# Jitted drivers (one compile per body structure, subset size and chunk length)


CONVERGED, MAX_STEPS, FAILED = 0, 1, 2  # per-frame solver status codes


def _status(result):
    """optimistix RESULTS -> CONVERGED, MAX_STEPS (stopped at max_steps: on soft-tissue data LM can crawl
    along a nearly flat valley, e.g. the two short neck bones trading angle, while the vertices no longer
    move) or FAILED (anything else), int32."""
    # optimistix reports its own step limit as nonlinear_max_steps_reached (max_steps_reached is lineax's).
    at_limit = (result == optx.RESULTS.nonlinear_max_steps_reached) | (result == optx.RESULTS.max_steps_reached)
    return jnp.where(result == optx.RESULTS.successful, CONVERGED, jnp.where(at_limit, MAX_STEPS, FAILED)).astype(jnp.int32)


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
    sol = optx.least_squares(_pose_residual, solver, y0, args=args, max_steps=max_steps, throw=False)
    rot, trans = _apply_delta(rot0, trans0, sol.value)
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
    rest, joints = _rest(rig, beta)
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
    rest, joints = _rest(rig, beta)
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


@jax.jit
def kabsch_starts(rig: Rig, beta, targets):
    """`kabsch_start` for F meshes: targets (F, N, 3) -> (rot (F, K, 3, 3), trans (F, 3))."""
    return jax.vmap(lambda x: kabsch_start(rig, beta, x))(targets)


@partial(jax.jit, static_argnames=("max_steps", "atol", "rtol"))
def solve_shape(rig: Rig, rot0, trans0, targets, *, max_steps=100, atol=1.0, rtol=1e-2):
    """Joint LM over beta and F frames' poses: rot0 (F, K, 3, 3), trans0 (F, 3), targets (F, N, 3) m
    -> (beta (B,), rot (F, K, 3, 3), trans (F, 3), status, steps)."""
    f, k = rot0.shape[:2]
    dt = rot0.dtype
    c = jnp.mean(targets, 1)  # each frame at its centroid (float32 rounding, see _one_pose)
    y0 = (jnp.zeros((rig.shapedirs.shape[-1],), dt), jnp.zeros((f, k, 3), dt), jnp.zeros((f, 3), dt))
    sol = optx.least_squares(_shape_residual, _solver(atol, rtol), y0,
                             args=(rig, rot0, trans0 - c, (targets - c[:, None]) * RES), max_steps=max_steps, throw=False)
    beta, delta, dtrans = sol.value
    rot, trans = jax.vmap(lambda r, t, d, e: _apply_delta(r, t, (d, e)))(rot0, trans0, delta, dtrans)
    return beta, rot, trans, _status(sol.result), sol.stats["num_steps"]


@partial(jax.jit, static_argnames=("max_steps", "atol", "rtol"))
def solve_beta(rig: Rig, beta0, rot, trans, targets, *, max_steps=100, atol=1.0, rtol=1e-2):
    """LM over beta alone with F poses fixed: rot (F, K, 3, 3), trans (F, 3), targets (F, N, 3) m
    -> (beta, status, steps). Each frame is moved to its centroid first (float32 rounding)."""
    c = jnp.mean(targets, 1)
    sol = optx.least_squares(_beta_residual, _solver(atol, rtol), beta0,
                             args=(rig, rot, trans - c, (targets - c[:, None]) * RES), max_steps=max_steps, throw=False)
    return sol.value, _status(sol.result), sol.stats["num_steps"]


@jax.jit
def frame_outputs(body: Body, beta, theta, trans, meshes):
    """Full-mesh residual and offsets: theta (F, K, 3), trans (F, 3), meshes (F, V, 3) m
    -> (residual_mm (F,) mean vertex distance, offsets (F, V, 3) Eq. 3)."""
    posed = lbs.skin(body, beta, theta, trans)
    res = jnp.mean(jnp.linalg.norm(posed - meshes, axis=-1), -1) * 1e3
    return res, lbs.offsets_from_mesh(body, beta, theta, trans, meshes)


def soft_weights(body: Body, soft: float) -> np.ndarray:
    """Per-vertex solve weights (V,): 1 on stiff regions, `soft` on soft-tissue regions (blended at their
    borders), from the simulator's region painting of the body's rig. With soft < 1 the pose follows the
    bony, kinematic parts and absorbs less of the soft tissue into theta; soft = 1 is plain Eq. 4. A rig
    the painter does not know gets uniform weights."""
    from jsoft.sim.regions import paint

    try:
        reg = paint(body)
    except InputError:
        return np.ones(body.num_vertices, np.float32)
    stiff = reg.weights[:, reg.index("stiff")]
    return (soft + (1.0 - soft) * stiff).astype(np.float32)


# ---------------------------------------------------------------------------------------------------
# The sequence fit


def check_meshes(body: Body, meshes, name: str | None = None) -> np.ndarray:
    """meshes (T, V, 3) or (V, 3) as float32 (T, V, 3); InputError when they do not fit the body."""
    m = np.asarray(meshes, dtype=np.float32)
    if m.ndim == 2:
        m = m[None]
    if m.ndim != 3 or m.shape[-1] != 3:
        raise InputError(name, f"meshes have shape {m.shape}", "(frames, vertices, 3)")
    if m.shape[1] != body.num_vertices:
        raise InputError(name, f"meshes have {m.shape[1]} vertices but the body has {body.num_vertices}",
                         "registered meshes with the body's topology")
    if m.shape[0] == 0:
        raise InputError(name, "no frames")
    return m


def _chunks(n: int, size: int):
    for a in range(0, n, size):
        yield a, min(n, a + size)


def _pad(x, n):
    """Pad the leading axis of x to n by repeating its last entry (so every call has one compiled shape)."""
    if x.shape[0] == n:
        return x
    return np.concatenate([x, np.repeat(x[-1:], n - x.shape[0], 0)], 0)


def fit_sequence(body: Body, meshes, *, beta=None, options: FitOptions | None = None,
                 progress: Callable[[int], None] | None = None, name: str | None = None,
                 vertex_weights: np.ndarray | None = None, rig: Rig | None = None,
                 vertices: np.ndarray | None = None) -> FitResult:
    """Fit beta, theta and trans to registered meshes (T, V, 3) (metres; any placement and heading) and
    extract the rest-space soft-tissue offsets (Eq. 3).

    beta: give it to keep the shape fixed (only poses are fitted). progress(n) is called with the number
    of frames just finished. name labels errors (e.g. the sequence's file and key). vertex_weights (V,):
    weights of the vertices' residuals in the solves (e.g. `soft_weights`; default 1, plain Eq. 4).
    rig/vertices: a prepared `make_rig` (reuse it across sequences of one body) and its vertex ids.
    """
    opt = options or FitOptions()
    meshes = check_meshes(body, meshes, name)
    n_frames = meshes.shape[0]
    t_start = time.perf_counter()
    if rig is None:
        vertices = select_vertices(body, opt.pose_vertices)
        rig = make_rig(body, vertices, opt.weight_tol, vertex_weights)
    elif vertices is None:
        raise ValueError("fit_sequence: pass the vertex ids of a prepared rig")
    kw = {"atol": opt.atol, "rtol": opt.rtol}
    finite = np.isfinite(meshes).all(axis=(1, 2))
    if not finite.any():
        raise InputError(name, "no frame has finite vertex positions")
    targets = meshes[:, vertices]

    prior = jnp.float32(opt.pose_prior)

    # Shape (and pose) on the first frame(s) with finite meshes, evenly spread.
    good_ids = np.flatnonzero(finite)
    pick = good_ids[np.unique(np.linspace(0, len(good_ids) - 1, min(opt.shape_frames, len(good_ids))).round().astype(int))]
    beta0 = jnp.zeros((body.num_betas,), jnp.float32) if beta is None else jnp.asarray(beta, jnp.float32)
    tgt_s = jnp.asarray(targets[pick])
    rot_s, trans_s = kabsch_starts(rig, beta0, tgt_s)
    shape_status, shape_steps = CONVERGED, 0
    if beta is None:
        # Beta and pose jointly on the first frame (the paper's choice) ...
        beta_fit, r1, t1, st, n = solve_shape(rig, rot_s[:1], trans_s[:1], tgt_s[:1], max_steps=opt.shape_max_steps, **kw)
        shape_status, shape_steps = int(st), int(n)
        rot_s, trans_s = rot_s.at[0].set(r1[0]), trans_s.at[0].set(t1[0])
        # ... then, with several shape frames, alternate poses of all of them and beta over all of them:
        # soft tissue frozen into any one frame then averages out of beta.
        for _ in range(opt.shape_rounds if len(pick) > 1 else 0):
            rot_s, trans_s, _, _ = solve_poses(rig, beta_fit, rot_s, trans_s, tgt_s, prior, max_steps=opt.max_steps, **kw)
            beta_fit, st, n = solve_beta(rig, beta_fit, rot_s, trans_s, tgt_s, max_steps=opt.shape_max_steps, **kw)
            shape_status, shape_steps = max(shape_status, int(st)), shape_steps + int(n)
    else:
        beta_fit = beta0
    if not np.all(np.isfinite(np.asarray(beta_fit))):
        raise NumericalError(f"{name or 'fit'}: the shape solve returned a non-finite beta (frames {pick.tolist()})")
    t_shape = time.perf_counter()

    # Pose per frame.
    k = body.num_joints
    rot = np.zeros((n_frames, k, 3, 3), np.float32)
    trans = np.zeros((n_frames, 3), np.float32)
    status = np.full(n_frames, FAILED, np.int32)
    steps = np.zeros(n_frames, np.int32)
    start = (rot_s[0], trans_s[0], rot_s[0], trans_s[0])  # scan: last two good solutions
    chunk = min(opt.chunk, n_frames)
    for a, b in _chunks(n_frames, chunk):
        tgt = jnp.asarray(_pad(targets[a:b], chunk))
        ok = jnp.asarray(_pad(finite[a:b], chunk))
        if opt.strategy == "scan":
            out, start = solve_poses_scan(rig, beta_fit, start, tgt, ok, prior, opt.extrapolate,
                                          max_steps=opt.max_steps, **kw)
        else:
            if opt.strategy == "kabsch":
                r0, t0 = kabsch_starts(rig, beta_fit, jnp.where(ok[:, None, None], tgt, targets[pick[0]]))
            else:  # "chunk": every frame of the chunk starts from the previous chunk's last good frame
                r0 = jnp.broadcast_to(start[0], (chunk,) + start[0].shape)
                t0 = jnp.broadcast_to(start[1], (chunk, 3))
            out = solve_poses(rig, beta_fit, r0, t0, jnp.where(ok[:, None, None], tgt, 0.0), prior,
                              max_steps=opt.max_steps, vectorize=opt.strategy == "chunk", **kw)
        r, t, st, n = (np.asarray(o)[: b - a] for o in out)
        rot[a:b], trans[a:b], status[a:b], steps[a:b] = r, t, np.where(finite[a:b], st, FAILED), n
        if opt.strategy != "scan":
            good = np.flatnonzero(finite[a:b] & np.isfinite(r).all(axis=(1, 2, 3)) & np.isfinite(t).all(1))
            if len(good):
                start = (jnp.asarray(r[good[-1]]), jnp.asarray(t[good[-1]])) * 2
        if progress is not None:
            progress(b - a)
    t_pose = time.perf_counter()

    theta = np.array(matrix_to_aa(jnp.asarray(rot)))
    residual, offsets = _outputs(body, beta_fit, theta, trans, meshes, chunk)
    retried = np.zeros(n_frames, bool)
    suspect = _suspects(residual, status, finite, opt)
    if opt.retry and suspect.any():
        retried = suspect.copy()
        _retry(body, rig, beta_fit, meshes, targets, suspect, rot, theta, trans, residual, offsets, status, steps,
               prior, opt)
        suspect = _suspects(residual, status, finite, opt)
    # Frames with no usable mesh: the pose of the nearest good frame, zero offsets, NaN residual, flagged.
    theta, trans = _fill_missing(theta, trans, finite)
    offsets[~finite] = 0.0
    residual[~finite] = np.nan
    t_end = time.perf_counter()
    return FitResult(
        beta=np.asarray(beta_fit), theta=theta.astype(np.float32), trans=trans.astype(np.float32),
        offsets=offsets.astype(np.float32), residual_mm=residual.astype(np.float32), status=status,
        steps=steps, retried=retried, flagged=suspect | ~finite, shape_steps=shape_steps, shape_status=shape_status,
        timing={"shape_s": t_shape - t_start, "pose_s": t_pose - t_shape, "check_s": t_end - t_pose,
                "total_s": t_end - t_start},
        options=opt,
    )


def fit_sequences(body: Body, sequences, *, devices=None, rig: Rig | None = None,
                  vertices: np.ndarray | None = None, options: FitOptions | None = None,
                  names: list[str] | None = None, on_done: Callable[[int, FitResult, float], None] | None = None,
                  progress: Callable[[int], None] | None = None) -> list[FitResult]:
    """`fit_sequence` of each of several sequences, spread over `devices` (a list, or a Mesh).

    sequences: meshes (T_i, V, 3), or functions returning them (read when a device takes the sequence).
    Sequence i is fitted on device i % n by one host thread per device (`jsoft.distributed.map_on_devices`),
    with the body and rig copied to each device once: the same program on the same kind of device, so the
    results equal a one-device fit, and the devices run at once. on_done(i, result, seconds) is called as
    each one finishes (from its worker thread; e.g. to write it). devices=None: one after another.
    """
    from jsoft import distributed

    opt = options or FitOptions()
    if rig is None:
        vertices = select_vertices(body, opt.pose_vertices)
        rig = make_rig(body, vertices, opt.weight_tol)
    devs = distributed.local_devices(devices) if hasattr(devices, "devices") else list(devices or [])
    on = {d: (jax.device_put(body, d), jax.device_put(rig, d)) for d in devs}

    def one(i, dev):
        seq = sequences[i]
        meshes = seq() if callable(seq) else seq
        b, r = on[dev] if dev is not None else (body, rig)
        t0 = time.perf_counter()
        res = fit_sequence(b, meshes, options=opt, rig=r, vertices=vertices, progress=progress,
                           name=names[i] if names else None)
        if on_done is not None:
            on_done(i, res, time.perf_counter() - t0)
        return res

    if not devs:
        return [one(i, None) for i in range(len(sequences))]
    return distributed.map_on_devices(one, list(range(len(sequences))), devs)


def _outputs(body, beta, theta, trans, meshes, chunk):
    """Full-mesh residual (T,) and offsets (T, V, 3) in chunks of one compiled size."""
    n = meshes.shape[0]
    res = np.zeros(n, np.float32)
    off = np.zeros(meshes.shape, np.float32)  # writable: retries overwrite frames in place
    for a, b in _chunks(n, chunk):
        r, o = frame_outputs(body, beta, jnp.asarray(_pad(theta[a:b], chunk)), jnp.asarray(_pad(trans[a:b], chunk)),
                             jnp.asarray(_pad(meshes[a:b], chunk)))
        res[a:b], off[a:b] = np.asarray(r)[: b - a], np.asarray(o)[: b - a]
    return res, off


def _suspects(residual, status, finite, opt: FitOptions) -> np.ndarray:
    """Frames to distrust: the solve failed (not merely stopped at max_steps), the residual is not finite,
    or it is far above the sequence median."""
    ok = finite & np.isfinite(residual)
    med = float(np.median(residual[ok])) if ok.any() else 0.0
    far = residual > max(opt.flag_factor * med, med + opt.flag_floor_mm)
    return finite & ((status == FAILED) | ~np.isfinite(residual) | far)


def _retry(body, rig, beta, meshes, targets, suspect, rot, theta, trans, residual, offsets, status, steps, prior,
           opt: FitOptions, chunk: int = 8):
    """Re-solve suspect frames from three other starts (their own closed-form start, the frame two back,
    the rest pose aligned by the root's Kabsch fit) and keep the best finite result. Updates in place.
    Few frames fail, so the calls are small and run the frames one after another."""
    ids = np.flatnonzero(suspect)
    kw = {"max_steps": opt.max_steps, "atol": opt.atol, "rtol": opt.rtol}
    r_k, t_k = (np.asarray(x) for x in kabsch_starts(rig, beta, jnp.asarray(targets[ids])))
    back = np.maximum(ids - 2, 0)
    rest_rot = np.broadcast_to(np.eye(3, dtype=np.float32), r_k.shape).copy()
    rest_rot[:, 0] = r_k[:, 0]
    for r0, t0 in [(r_k, t_k), (rot[back], trans[back]), (rest_rot, t_k)]:
        for a, b in _chunks(len(ids), chunk):
            sel = ids[a:b]
            r, t, st, n = (np.asarray(o)[: b - a] for o in solve_poses(
                rig, beta, jnp.asarray(_pad(r0[a:b], chunk)), jnp.asarray(_pad(t0[a:b], chunk)),
                jnp.asarray(_pad(targets[sel], chunk)), prior, **kw))
            th = np.asarray(matrix_to_aa(jnp.asarray(r)))
            res, off = _outputs(body, beta, th, t, meshes[sel], chunk)
            steps[sel] += n
            better = np.isfinite(res) & (~np.isfinite(residual[sel]) | (res < residual[sel]))
            for i in np.flatnonzero(better):
                f = sel[i]
                rot[f], theta[f], trans[f], residual[f], offsets[f], status[f] = r[i], th[i], t[i], res[i], off[i], st[i]


def _fill_missing(theta, trans, finite):
    """Copy the nearest earlier (else later) good frame's pose into frames without a finite mesh."""
    theta, trans = theta.copy(), trans.copy()
    good = np.flatnonzero(finite)
    for f in np.flatnonzero(~finite):
        src = good[good < f][-1] if (good < f).any() else good[0]
        theta[f], trans[f] = theta[src], trans[src]
    return theta, trans


# ---------------------------------------------------------------------------------------------------
# Synthetic sequences, accuracy against a known truth, and the speed benchmark


def synthetic_sequence(body: Body, frames: int = 120, *, seed: int = 0, fps: float = 60.0, amplitude: float = 0.35,
                       offsets_mm: float = 0.0, noise_mm: float = 0.0, beta_scale: float = 1.0,
                       bump_radius: float = 0.05) -> dict:
    """Meshes of a known, smooth motion: LBS(T + Bs(beta) + Bp(theta) + offsets) + Gaussian noise.

    Joint angles are sums of slow sinusoids (0.3-1.5 Hz, up to `amplitude` rad); the root carries an
    arbitrary fixed orientation (any heading, tilted) plus a slow turn, and the body sits metres away
    from the origin. Offsets (peak `offsets_mm`) are six Gaussian bulges (`bump_radius` m) along the rest
    normals, oscillating at 2-5 Hz. Returns numpy arrays: meshes (T, V, 3), beta, theta (T, K, 3),
    trans (T, 3), offsets (T, V, 3).
    """
    rng = np.random.default_rng(seed)
    k, v = body.num_joints, body.num_vertices
    t = np.arange(frames) / fps
    freq = rng.uniform(0.3, 1.5, (1, k, 3))
    phase = rng.uniform(0, 2 * np.pi, (1, k, 3))
    amp = amplitude * rng.uniform(0.2, 1.0, (1, k, 3))
    theta = amp * np.sin(2 * np.pi * freq * t[:, None, None] + phase)
    tilt = aa_to_matrix(jnp.asarray(rng.normal(size=3) * 1.2, jnp.float32))
    turn = aa_to_matrix(jnp.asarray(np.stack([np.zeros_like(t), 0.8 * t, np.zeros_like(t)], 1), jnp.float32))
    theta[:, 0] = np.asarray(matrix_to_aa(tilt @ turn @ aa_to_matrix(jnp.asarray(0.3 * theta[:, 0], jnp.float32))))
    trans = np.asarray(rng.uniform(-3, 3, 3)) + np.stack([0.3 * np.sin(t), 0.05 * np.abs(np.sin(3 * t)), 0.2 * t], 1)
    beta = rng.normal(size=body.num_betas) * beta_scale
    offsets = np.zeros((frames, v, 3))
    if offsets_mm > 0:
        # Bulges along the surface normal (tissue moving in and out, not sliding: a sliding patch is
        # mostly a rigid motion the rig would explain), each wobbling at its own 2-5 Hz.
        rest = np.asarray(body.template, np.float64)
        normals = np.asarray(vertex_normals(jnp.asarray(body.template), np.asarray(body.faces)), np.float64)
        for _ in range(6):
            centre = rest[rng.integers(v)]
            bump = np.exp(-np.sum((rest - centre) ** 2, 1) / (2 * bump_radius ** 2))
            wave = np.sin(2 * np.pi * rng.uniform(2, 5) * t + rng.uniform(0, 2 * np.pi))
            offsets += wave[:, None, None] * bump[None, :, None] * normals[None]
        offsets *= offsets_mm * 1e-3 / max(np.linalg.norm(offsets, axis=-1).max(), 1e-12)
    f32 = lambda a: np.asarray(a, np.float32)
    meshes = np.asarray(jax.jit(lbs.skin)(body, f32(beta), f32(theta), f32(trans), f32(offsets)))
    if noise_mm > 0:
        meshes = meshes + rng.normal(size=meshes.shape) * noise_mm * 1e-3
    return {"meshes": f32(meshes), "beta": f32(beta), "theta": f32(theta), "trans": f32(trans), "offsets": f32(offsets)}


@partial(jax.jit, static_argnames=("with_beta",))
def rig_jacobian(body: Body, beta, theta, trans, with_beta: bool = False):
    """d skin / d (local rotation increments, trans[, beta]) at one pose: (V * 3, 3K + 3 [+ B]) metres per
    radian / metre. Its column space is the part of a world-space displacement a pose (and shape) change
    can explain."""
    rot0 = aa_to_matrix(jnp.asarray(theta, jnp.float32))

    def f(y):
        d, tr, b = y
        return lbs.skin(body, b, matrix_to_aa(rot0 @ aa_to_matrix(d)), trans + tr).reshape(-1)

    y0 = (jnp.zeros_like(rot0[..., 0]), jnp.zeros((3,), jnp.float32), jnp.asarray(beta, jnp.float32))
    jd, jt, jb_ = jax.jacfwd(f)(y0)
    cols = [jd.reshape(jd.shape[0], -1), jt] + ([jb_] if with_beta else [])
    return jnp.concatenate(cols, 1)


@partial(jax.jit, static_argnames=("with_beta",))
def project_out_rig(body: Body, beta, theta, trans, offsets, with_beta: bool = False):
    """The part of rest-space offsets (V, 3) whose skinned displacement no pose (and, with_beta, shape)
    change can explain: u = A Delta, u_perp = u - J J^+ u, Delta_perp = A^-1 u_perp. Also returns the
    fraction of |u|^2 that lies in the rig's span."""
    a_v, _ = lbs.vertex_transforms(body, beta, theta, trans)
    u = jnp.einsum("vij,vj->vi", a_v, offsets).reshape(-1)
    jac = rig_jacobian(body, beta, theta, trans, with_beta)
    coef, *_ = jnp.linalg.lstsq(jac, u)
    inside = jac @ coef
    u_perp = (u - inside).reshape(-1, 3)
    frac = jnp.sum(inside ** 2) / jnp.maximum(jnp.sum(u ** 2), 1e-30)
    return jnp.einsum("vij,vj->vi", lbs.inverse3(a_v), u_perp), frac


def regions_by_joint(body: Body) -> dict:
    """Vertex ids grouped by dominant skinning joint: {joint name: ids}."""
    dom = np.argmax(np.asarray(body.weights), 1)
    return {body.joint_names[j]: np.flatnonzero(dom == j) for j in range(body.num_joints) if (dom == j).any()}


def evaluate(body: Body, result: FitResult, truth: dict, *, span_frames: int = 8) -> dict:
    """Accuracy of a fit against the truth (a dict with beta, theta (T, K, 3), trans (T, 3) and optionally
    offsets (T, V, 3)), over the frames that are not flagged. Lengths in mm, angles in degrees.

    offset_error_mm_mean is the mean |Delta_fit - Delta_true| over vertices and frames; absorbed_fraction
    is sum |Delta_fit - Delta_true|^2 / sum |Delta_true|^2 (on noise-free meshes: the share of the
    offsets' energy that the fitted pose took away); rig_span_fraction is its linear prediction: the
    share of the skinned offsets' energy in the span of the rig's pose Jacobian at the true pose, on
    `span_frames` evenly spaced frames.
    """
    keep = ~result.flagged
    if not keep.any():
        return {"frames": 0, "flagged_frames": int(result.flagged.sum())}
    out = {"frames": int(keep.sum()), "flagged_frames": int(result.flagged.sum()),
           "residual_mm_mean": float(np.nanmean(result.residual_mm[keep])),
           "beta_error_mean": float(np.mean(np.abs(result.beta - truth["beta"]))),
           "beta_error_max": float(np.max(np.abs(result.beta - truth["beta"])))}
    r_fit = aa_to_matrix(jnp.asarray(result.theta[keep]))
    r_true = aa_to_matrix(jnp.asarray(truth["theta"][keep], jnp.float32))
    ang = np.degrees(np.asarray(geodesic(r_fit, r_true)))  # (T, K)
    out["joint_angle_error_deg_mean"] = float(ang[:, 1:].mean()) if ang.shape[1] > 1 else 0.0
    out["root_angle_error_deg_mean"] = float(ang[:, 0].mean())
    out["trans_error_mm_mean"] = float(np.linalg.norm(result.trans[keep] - truth["trans"][keep], axis=-1).mean() * 1e3)
    if truth.get("offsets") is not None:
        d_true = np.asarray(truth["offsets"], np.float32)[keep]
        err = result.offsets[keep] - d_true
        out["offset_true_mm_mean"] = float(np.linalg.norm(d_true, axis=-1).mean() * 1e3)
        out["offset_error_mm_mean"] = float(np.linalg.norm(err, axis=-1).mean() * 1e3)
        out["offset_error_mm_p99"] = float(np.percentile(np.linalg.norm(err, axis=-1), 99) * 1e3)
        energy = float(np.sum(d_true.astype(np.float64) ** 2))
        out["absorbed_fraction"] = float(np.sum(err.astype(np.float64) ** 2) / energy) if energy > 0 else 0.0
        if energy > 0 and span_frames > 0:
            ids = np.flatnonzero(keep)[np.unique(np.linspace(0, keep.sum() - 1, min(span_frames, keep.sum())).round().astype(int))]
            fr = [float(project_out_rig(body, jnp.asarray(truth["beta"]), jnp.asarray(truth["theta"][i]),
                                        jnp.asarray(truth["trans"][i]), jnp.asarray(truth["offsets"][i]))[1]) for i in ids]
            out["rig_span_fraction"] = float(np.mean(fr))
        regions = {}
        for name, ids in regions_by_joint(body).items():
            regions[name] = {"vertices": len(ids),
                             "offset_true_mm": float(np.linalg.norm(d_true[:, ids], axis=-1).mean() * 1e3),
                             "offset_error_mm": float(np.linalg.norm(err[:, ids], axis=-1).mean() * 1e3)}
        out["regions"] = regions
    return out


def geodesic(r1, r2):
    """Rotation angle of r1^T r2 (..., 3, 3) -> (...,), radians."""
    tr = jnp.einsum("...ij,...ij->...", r1, r2)
    return jnp.arccos(jnp.clip((tr - 1.0) / 2.0, -1.0, 1.0))


def benchmark(body: Body | None = None, frames: int = 256, *, options: FitOptions | None = None, seed: int = 0,
              noise_mm: float = 1.0, offsets_mm: float = 20.0, soft_weight: float = 1.0) -> dict:
    """Frames fitted per second on `body` (default: the embedded default body), after compilation.

    Fits one synthetic sequence (1 mm noise, 20 mm soft bulges) twice: the first call's extra time is the
    compile time, the second gives the throughput (shape solve, pose solves, full-mesh residual and
    offsets, checks: everything `fit_sequence` does). soft_weight < 1 weights soft-region vertices as the
    fit stage does. Not a test: timings depend on the machine and its load.
    """
    if body is None:
        from jsoft.body import default

        body = default()
    opt = options or FitOptions()
    seq = synthetic_sequence(body, frames, seed=seed, noise_mm=noise_mm, offsets_mm=offsets_mm)
    weights = soft_weights(body, soft_weight) if soft_weight < 1.0 else None
    t0 = time.perf_counter()
    fit_sequence(body, seq["meshes"], options=opt, vertex_weights=weights)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = fit_sequence(body, seq["meshes"], options=opt, vertex_weights=weights)
    second = time.perf_counter() - t0
    acc = evaluate(body, res, seq, span_frames=0)
    return {"frames": frames, "frames_per_s": frames / second, "ms_per_frame": 1e3 * second / frames,
            "compile_s": max(first - second, 0.0), "steps_mean": float(res.steps.mean()),
            "timing": res.timing, "residual_mm_mean": acc["residual_mm_mean"],
            "joint_angle_error_deg_mean": acc["joint_angle_error_deg_mean"],
            "offset_error_mm_mean": acc.get("offset_error_mm_mean"), "failed_frames": res.failed_frames,
            "vertices": body.num_vertices, "joints": body.num_joints, "options": dataclasses.asdict(opt)}
