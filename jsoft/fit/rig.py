"""The rig the solves see, and their residuals with the analytic pose Jacobian.

    rig = make_rig(body, select_vertices(body, 512), weight_tol=1e-5, vertex_weights=soft_weights(body, 0.1))

A `Rig` is the body restricted to the fitted vertices, with sparse skinning weights (a gather of the
<= 7 nonzero weights instead of a (N, K) matmul). The unknowns of every solve are deltas from a start,
R_k = R0_k exp(delta_k), in milliradians and millimetres, and the residuals are in micrometres
(`RES`, `Y_ROT`, `Y_TRANS`): optimistix' trust region starts at damping 1 in these units, small next to
J^T J, so its first steps are Gauss-Newton steps (docs/measurements/fit.md).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jsoft.body import lbs
from jsoft.body.model import Body
from jsoft.body.regions import paint
from jsoft.body.rotations import aa_to_matrix, skew
from jsoft.errors import InputError

RES = 1e6  # solver residual units per metre (micrometres)
Y_ROT = 1e-3  # radians per unit of the rotation unknowns (mrad)
Y_TRANS = 1e-3  # metres per unit of the translation unknowns (mm)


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


def soft_weights(body: Body, soft: float) -> np.ndarray:
    """Per-vertex solve weights (V,): 1 on stiff regions, `soft` on soft-tissue regions (blended at their
    borders), from the region painting of the body's rig (`jsoft.body.regions.paint`). With soft < 1 the
    pose follows the bony, kinematic parts and absorbs less of the soft tissue into theta; soft = 1 is
    plain Eq. 4. A rig the painter does not know gets uniform weights."""
    try:
        reg = paint(body)
    except InputError:
        return np.ones(body.num_vertices, np.float32)
    stiff = reg.weights[:, reg.index("stiff")]
    return (soft + (1.0 - soft) * stiff).astype(np.float32)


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


def rest_pose(rig: Rig, beta):
    """T + Bs(beta) on the rig's vertices (N, 3) and J(beta) (K, 3)."""
    return (rig.template + jnp.einsum("vcb,b->vc", rig.shapedirs, beta),
            rig.j_template + jnp.einsum("kcb,b->kc", rig.j_shapedirs, beta))


def posed_points(rig: Rig, rest, joints, rot, trans):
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
    14x cheaper than forward-mode autodiff, which pushes 3K + 3 tangents through LBS.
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


def apply_delta(rot0, trans0, y):
    """y = (delta (K, 3) mrad, dtrans (3,) mm) -> (rot (K, 3, 3), trans (3,) m)."""
    return rot0 @ aa_to_matrix(y[0] * Y_ROT), trans0 + y[1] * Y_TRANS


@jax.custom_jvp
def _posed_res(y, rig: Rig, rest, joints, rot0, trans0):
    """Posed rig vertices in micrometres (N, 3) at the delta y; its JVP is the analytic one (`_pose_jacobian`).
    Only y is ever differentiated: the tangents of the other arguments are ignored."""
    rot, trans = apply_delta(rot0, trans0, y)
    return posed_points(rig, rest, joints, rot, trans)[0] * RES


@_posed_res.defjvp
def _posed_res_jvp(primals, tangents):
    y, rig, rest, joints, rot0, trans0 = primals
    ddelta, dtrans = tangents[0]
    rot, trans = apply_delta(rot0, trans0, y)
    x, x_is, g, p, v = posed_points(rig, rest, joints, rot, trans)
    jac = _pose_jacobian(rig, x_is, g, p, v, rot) * (RES * Y_ROT)  # m / rad -> um / mrad
    # Fold the exponential map's right Jacobian in and flatten to one (3N, 3K) matrix: lineax
    # materialises the Jacobian by pushing the 3K + 3 unit tangents through this map, and a plain 2-D
    # matmul is ~2.5x faster on CPU than the same contraction as a 4-D einsum.
    jac = jnp.einsum("vakc,kcd->vakd", jac, _right_jacobian(y[0] * Y_ROT)).reshape(x.size, -1)
    dx = (jac @ ddelta.reshape(-1)).reshape(x.shape) + dtrans * (RES * Y_TRANS)
    return x * RES, dx


def pose_residual(y, args):
    """LM residual of the per-frame pose solve: ((N, 3) um data term, (K, 3) prior term).

    args = (rig, rest, joints, rot0, trans0, target um, prior). The prior term, prior * delta (um per
    mrad), ties each joint to its start (the previous frame); FitOptions.pose_prior.
    """
    rig, rest, joints, rot0, trans0, target, prior = args
    return (_posed_res(y, rig, rest, joints, rot0, trans0) - target) * rig.vweight[:, None], jnp.asarray(prior)[..., None] * y[0]


def pose_residual_autodiff(y, args):
    """The same residual without the custom JVP (the reference the analytic Jacobian is tested against)."""
    rig, rest, joints, rot0, trans0, target, prior = args
    rot, trans = apply_delta(rot0, trans0, y)
    return (posed_points(rig, rest, joints, rot, trans)[0] * RES - target) * rig.vweight[:, None], jnp.asarray(prior)[..., None] * y[0]


def shape_residual(y, args):
    """LM residual of the shape solve over F frames, (F, N, 3) um.

    y = (beta (B,), delta (F, K, 3) mrad, dtrans (F, 3) mm); args = (rig, rot0 (F, K, 3, 3), trans0 (F, 3),
    target (F, N, 3) um). Plain autodiff: it runs once per sequence.
    """
    beta, delta, dtrans = y
    rig, rot0, trans0, target = args
    rest, joints = rest_pose(rig, beta)

    def one(r0, t0, d, dt):
        rot, trans = apply_delta(r0, t0, (d, dt))
        return posed_points(rig, rest, joints, rot, trans)[0] * RES

    return (jax.vmap(one)(rot0, trans0, delta, dtrans) - target) * rig.vweight[:, None]


def beta_residual(beta, args):
    """LM residual of a shape-only solve with F poses held fixed, (F, N, 3) um: args = (rig, rot (F, K, 3, 3),
    trans (F, 3), target (F, N, 3) um)."""
    rig, rot, trans, target = args
    rest, joints = rest_pose(rig, beta)
    x = jax.vmap(lambda r, t: posed_points(rig, rest, joints, r, t)[0] * RES)(rot, trans)
    return (x - target) * rig.vweight[:, None]
