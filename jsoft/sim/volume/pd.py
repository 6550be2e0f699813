"""Projective Dynamics (Bouaziz et al. 2014) for the flesh layer: one implicit-Euler step, batched.

Per step of length h, with free node positions x, velocities v and the kinematic nodes already moved to
their new positions (docs/measurements/volume.md):

    minimise  1/(2 h^2) |x+ - y|_M^2 + sum_t w_t / 2 |F_t(x+) - P_t(F_t(x+))|^2,   y = x + h v + h^2 a_ext

by local / global alternation. Local: per tet the deformation gradient F = Ds Dm^-1 is projected onto
  - rotations (corotational / ARAP shear term, w = 2 mu V): the rotation of F's polar decomposition, by
    scaled Newton iterations X <- (g X + X^-T / g) / 2 at the start and then warm-started rotation
    refinements on unit quaternions (no SVD, no trig; they stay proper rotations when a tet inverts);
  - unit volume (near-incompressibility, w = lambda V / gamma): F J^-gamma with J = det F (per tet: on a
    prism layer this locks, two tets per degree of freedom; `average` uses J averaged over the tet's
    nodes instead, F-bar, which is not a projection and blew up). gamma = 1/3 is the projection onto
    det = 1; a larger gamma over-relaxes it (a smaller weight in the global matrix for the same stiffness:
    the volume modes converge in fewer iterations). With the scaling target F J^-gamma, 2/3 made thin,
    stiff tets oscillate with a factor near -1 and blow up; with the conservative target
    (`volume_energy`) it is stable (docs/measurements/volume.md);
  - each region's volume (`pressure`): a pressure per region and sequence, a Lagrange multiplier
    updated after every global solve (`region_pressure`), whose force joins the volume targets.
Global: (M (1 + alpha h) / h^2 + L + beta / h D) x+ = rhs, L = sum_t w_t G_t^T G_t and D = L (or the shear
weights' part, `Params.shear_damping`), a constant matrix per body shape (its sparse rows for a few CG
iterations, or its dense inverse as one matmul for all sequences). Damping is Rayleigh-style (alpha M +
beta D) on the velocity RELATIVE to the skinned motion (`vhat`), so a body that moves rigidly with its
skeleton is not dragged. BDF2 (`Params.bdf2`) is the same step at 2 h / 3 from extrapolated x and v.
Optional Chebyshev acceleration of the iterations (Wang 2015). Layout: nodes (n, 3, N), tet matrices (T, 3, 3, N), sequences LAST (contiguous gathers).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jsoft.sim.volume.system import System


class Params(NamedTuple):
    """Static solver settings (hashable). h: step, s; iterations: local/global passes per step; alpha
    (1/s), beta (s): Rayleigh coefficients; gamma: volume-projection exponent; chebyshev: spectral radius
    estimate rho for the acceleration (0 = off), started after `delay` plain iterations; polar: rotation
    refinement steps per local step (warm-started, `extract_rotation`); average: the volume term uses det F
    averaged over the tet's nodes (F-bar, no locking, but not a projection: it blew up on the default body,
    docs/measurements/volume.md), else the tet's own det F; limit: the contact and reach constraints of
    `project` also as PD energy terms, weight limit x m / h^2 per free node (0 = only the clamps after the
    solve, which do not converge where they bind), the clamps then at slack x their bounds (a safety net);
    cg: the global step by this many Jacobi-preconditioned conjugate-gradient iterations on the sparse
    matrix, warm-started from the current iterate (0 = the dense inverse). The matrix is dominated by its
    mass term M / h^2, so its inverse decays ~6x per mesh hop and a few iterations suffice; their cost
    grows with the free nodes, the dense inverse's with their square. bdf2: the second-order backward
    differentiation formula instead of implicit Euler (`step`); its numerical damping is third order in
    h instead of first, so the jiggle depends far less on the step (implicit Euler damps a 5 Hz mode at
    h = 1/60 s with zeta ~0.26 of its own, more than the Rayleigh term); shear_damping: the stiffness
    damping beta acts through the shear weights' matrix alone instead of L (whose volume weights, 13.5x
    the shear weights at Poisson 0.45, resist shear too: through L the default's beta over-damps the
    body's shear modes, measured in docs/measurements/volume.md); restart: with bdf2, a node that the
    constraints moved in the step (`project` or `pre`) leaves it with implicit Euler's velocity (x+ - x) / h
    and a history restarted at that velocity (BDF2's two-step velocity across the kink of a projection
    damps the motion and does not converge in h; measured in docs/measurements/volume.md); volume_energy:
    the volume term's target is F - gamma (J - 1) cof F (J clipped to [0.2, 5]), so its force lambda V (J - 1)
    dJ/dF is the gradient of lambda V (J - 1)^2 / 2, instead of the scaling F J^-gamma, which is not the
    closest point on det = 1: its force is no energy's gradient where a tet shears (F not a scaled rotation)
    and can feed a motion energy (same force to first order at rest); pressure: each region's volume held at
    its rest value by a pressure per region and sequence (a Lagrange multiplier, `region_pressure`), updated
    every iteration by this relaxation of the Uzawa step (0 = off): the per-tet term alone is a penalty that
    PD's few iterations leave soft, and a region of a one-layer shell loses volume wherever its skin moves
    in."""

    h: float
    iterations: int = 10
    alpha: float = 0.0
    beta: float = 0.0
    gamma: float = 1.0 / 3.0
    chebyshev: float = 0.0
    delay: int = 2
    polar: int = 2
    average: bool = False
    limit: float = 0.0
    slack: float = 1.5
    cg: int = 0
    bdf2: bool = False
    shear_damping: bool = False
    restart: bool = False
    volume_energy: bool = False
    pressure: float = 0.0

    @property
    def h_solve(self) -> float:
        """The step length of the minimisation: h for implicit Euler, 2 h / 3 for BDF2."""
        return self.h * (2.0 / 3.0 if self.bdf2 else 1.0)


# ---------------------------------------------------------------------------------------------------
# Batched 3x3 algebra, (T, 3, 3, N) with rows m[:, i]


def _cross(a, b):
    """Cross products of (T, 3, N) vectors."""
    a0, a1, a2 = a[:, 0], a[:, 1], a[:, 2]
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    return jnp.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=1)


def det3(m):
    """(T, 3, 3, N) -> (T, N)."""
    return jnp.sum(m[:, 0] * _cross(m[:, 1], m[:, 2]), axis=1)


def cofactor(m):
    """(T, 3, 3, N): det(m) m^-T, rows are cross products of the other two rows."""
    return _array(_cof(_rows(m)))


def polar_rotation(f, iterations: int = 5):
    """The rotation R of F = R S (T, 3, 3, N) by Frobenius-scaled Newton iterations X <- (g X + X^-T / g) / 2.

    Quadratic convergence from X = F for any F with det F > 0; an inverted F converges to a reflection
    (callers count det F <= 0 as inverted)."""
    x = f
    for _ in range(iterations):
        c = cofactor(x)
        d = jnp.sum(x[:, 0] * c[:, 0], axis=1)  # det
        d = jnp.where(jnp.abs(d) > 1e-20, d, 1e-20)
        inv_t = c / d[:, None, None]  # X^-T
        g = jnp.sqrt(jnp.sqrt(jnp.sum(inv_t * inv_t, axis=(1, 2)) / jnp.maximum(jnp.sum(x * x, axis=(1, 2)), 1e-30)))
        x = 0.5 * (g[:, None, None] * x + inv_t / g[:, None, None])
    return x


def _rows(m):
    """(T, 3, 3, N) -> nested lists m[i][j] of (T, N) arrays (3x3 algebra is written out on components:
    XLA on CPU fuses those into a few loops, where stacks over length-3 axes ran ~5x slower, measured).
    Lists pass through."""
    if isinstance(m, list):
        return m
    return [[m[:, i, j] for j in range(3)] for i in range(3)]


def _array(m):
    return jnp.stack([jnp.stack(row, 1) for row in m], 1)


def _cof(m):
    """Rows of det(m) m^-T from rows m[i][j] (`_rows`): row a is the cross product of rows a + 1 and a + 2."""
    return [[m[(a + 1) % 3][(b + 1) % 3] * m[(a + 2) % 3][(b + 2) % 3]
             - m[(a + 1) % 3][(b + 2) % 3] * m[(a + 2) % 3][(b + 1) % 3] for b in range(3)] for a in range(3)]


def _det(m):
    return (m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]))


def fence(tree, live):
    """`tree` unchanged, but materialised: XLA's CPU fusion evaluates a fused producer once for every element
    of every consumer, so a chain that feeds 9 (or 12) component arrays was computed 9 (12) times over
    (measured: the rotation refinement and the targets were 80 % of an iteration). A conditional's operands
    and results are buffers. `live`: any traced boolean (both branches return `tree`; a constant one would be
    folded away with the conditional); None: no fence."""
    if live is None:
        return tree
    # Two branches XLA cannot prove equal before fusion (identical ones are merged and the fence is gone).
    return jax.lax.cond(live, lambda t: t, lambda t: jax.tree.map(lambda a: a * 1.0, t), tree)


def quat_rows(p):
    """Rows m[i][j] (lists of (T, N) arrays) of the rotation of unit quaternions p = [w, x, y, z]."""
    w, x, y, z = p
    return [[1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
            [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
            [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)]]


def rotation_matrix(p):
    """(T, 4, N) unit quaternions -> (T, 3, 3, N) rotations."""
    return _array(quat_rows([p[:, i] for i in range(4)]))


def matrix_quat(r):
    """(T, 3, 3, N) proper rotations -> (T, 4, N) unit quaternions (w >= 0 not enforced). Shepperd's rule:
    each case divides by its own diagonal root, used where that root is the largest (never a small divisor)."""
    m = _rows(r)
    tr = m[0][0] + m[1][1] + m[2][2]
    cases = []
    for k, root in enumerate([1.0 + tr, 1.0 + m[0][0] - m[1][1] - m[2][2], 1.0 - m[0][0] + m[1][1] - m[2][2],
                              1.0 - m[0][0] - m[1][1] + m[2][2]]):
        big = 0.5 * jnp.sqrt(jnp.maximum(root, 1e-12))  # the component that case k solves for
        inv = 0.25 / big
        sym = {(0, 1): m[2][1] - m[1][2], (0, 2): m[0][2] - m[2][0], (0, 3): m[1][0] - m[0][1],
               (1, 2): m[0][1] + m[1][0], (1, 3): m[0][2] + m[2][0], (2, 3): m[1][2] + m[2][1]}  # 4 p_a p_b
        cases.append([big if a == k else sym[(min(a, k), max(a, k))] * inv for a in range(4)])
    diag = jnp.stack([tr, m[0][0], m[1][1], m[2][2]])
    pick = jnp.argmax(diag, axis=0)
    return jnp.stack([sum(jnp.where(pick == k, cases[k][a], 0.0) for k in range(4)) for a in range(4)], 1)


def _qmul(a, b):
    """Hamilton product a b of quaternion component lists (the rotation of a after the rotation of b)."""
    return [a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
            a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
            a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
            a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0]]


def _refine(f, p, iterations: int, live=None):
    """Component form of `extract_rotation`: F rows f[i][j], quaternion components p (`fence`d per step
    when live is given)."""
    for _ in range(iterations):
        r = quat_rows(p)
        # omega = sum over columns i of r_i x f_i, divided by |sum_i r_i . f_i|
        o = [sum(r[(c + 1) % 3][i] * f[(c + 2) % 3][i] - r[(c + 2) % 3][i] * f[(c + 1) % 3][i] for i in range(3))
             for c in range(3)]
        dot = jnp.abs(sum(r[c][i] * f[c][i] for c in range(3) for i in range(3)))
        inv = 0.5 / (dot + 1e-9)
        half = fence([oc * inv for oc in o], live)  # omega / 2
        # Turn by (1, omega / 2), normalised: the angle 2 atan(|omega| / 2) about omega (|omega| to third
        # order, below pi for any omega: no trig, and a huge omega of a nearly flat tet cannot overshoot).
        p = _qmul([1.0] + half, p)
        norm = jax.lax.rsqrt(p[0] * p[0] + p[1] * p[1] + p[2] * p[2] + p[3] * p[3])
        p = fence([pc * norm for pc in p], live)
    return p


def extract_rotation(f, p, iterations: int = 2):
    """Refine rotation guesses p (T, 4, N), unit quaternions, towards the rotation of F (T, 3, 3, N)
    (Mueller et al. 2016).

    Each step turns p about omega = sum_i r_i x f_i / |sum_i r_i . f_i| (columns of R(p) and F): p stays a
    proper rotation for any F, inverted ones included (where the Newton polar decomposition would converge
    to a reflection), and a warm start from the previous step's rotation needs one or two steps. Quaternions:
    4 components carried instead of 9 (the local step is memory-bound)."""
    return jnp.stack(_refine(_rows(f), [p[:, i] for i in range(4)], iterations), 1)


def start_rotation(f, polar: int = 5, refine: int = 20):
    """(T, 4, N) a first rotation per tet: the Newton polar rotation where det F > 0, else refined from
    identity."""
    r = polar_rotation(f, polar)
    eye = jnp.broadcast_to(jnp.eye(3, dtype=f.dtype)[None, :, :, None], f.shape)
    return extract_rotation(f, matrix_quat(jnp.where((det3(f) > 0)[:, None, None], r, eye)), refine)


def deformation(xc, grad):
    """F (T, 3, 3, N) from corner positions xc (T, 4, 3, N) and gradients (T, 4, 3, S): F = sum_c x_c g_c^T."""
    return sum(xc[:, c, :, None, :] * grad[:, c, None] for c in range(4))


def node_forces(sys: System, q):
    """G^T q summed per free node: q (T, 3, 3, N) or nested lists -> (n_f, 3, N); corner force q g_c,
    gathered through the node-to-corner table (no scatter)."""
    q = _rows(q)
    g = [[sys.grad[:, c, j] for j in range(3)] for c in range(4)]
    per = jnp.stack([jnp.stack([q[i][0] * g[c][0] + q[i][1] * g[c][1] + q[i][2] * g[c][2] for i in range(3)], 1)
                     for c in range(4)], 1)  # (T, 4, 3, N)
    flat = per.reshape((-1,) + per.shape[2:])
    take = lambda e: flat.at[sys.corners[:, e]].get(mode="fill", fill_value=0.0)  # noqa: E731 (padding 4T: 0)
    out = take(0)
    for e in range(1, sys.corners.shape[1]):
        out = out + take(e)
    return out


def node_average(sys: System, per_tet):
    """Rest-volume-weighted mean over each node's tets: (T, N) -> (n, N)."""
    pad = jnp.concatenate([per_tet, jnp.zeros((1,) + per_tet.shape[1:], per_tet.dtype)])
    return jnp.sum(sys.node_w * pad[sys.node_tets], axis=1)


def matvec(sys: System, x):
    """K x for x (n_f, 3, N) from the sparse rows (one gather of the neighbours)."""
    near = x.at[sys.k_nbr].get(mode="fill", fill_value=0.0)  # (n_f, D, 3, N)
    return sys.k_diag[:, None] * x + jnp.sum(sys.k_off[:, :, None] * near, axis=1)


def conjugate_gradient(sys: System, rhs, x0, iterations: int):
    """K x = rhs by `iterations` Jacobi-preconditioned CG steps from x0, every (component, sequence)
    column its own system: (n_f, 3, N) -> (n_f, 3, N)."""
    inv_d = (1.0 / sys.k_diag)[:, None]
    x = x0
    r = rhs - matvec(sys, x)
    z = inv_d * r
    p = z
    rz = jnp.sum(r * z, axis=0)
    tiny = jnp.finfo(rhs.dtype).tiny
    for _ in range(iterations):
        kp = matvec(sys, p)
        a = rz / jnp.maximum(jnp.sum(p * kp, axis=0), tiny)
        x = x + a * p
        r = r - a * kp
        z = inv_d * r
        rz_new = jnp.sum(r * z, axis=0)
        p = z + (rz_new / jnp.maximum(rz, tiny)) * p
        rz = rz_new
    return x


def _solve(sys: System, rhs, x0=None, cg: int = 0):
    if cg:
        return conjugate_gradient(sys, rhs, rhs * 0.0 if x0 is None else x0, cg)
    n, c, k = rhs.shape
    if sys.k_inv.shape[0] != n:
        raise ValueError("the dense solve needs one shape per batch and its inverse (params.cg = 0 when built)")
    return (sys.k_inv @ rhs.reshape(n, c * k)).reshape(n, c, k)


def region_volumes(sys: System, j):
    """(G, N) region volumes from det F (T, N)."""
    return jax.ops.segment_sum(sys.volume * j, sys.group, num_segments=sys.group_volume.shape[0])


def region_pressure(sys: System, par: Params, j, pressure):
    """The regions' pressures (G, N) after one relaxed Newton (Uzawa) step towards V_g = V_g at rest:
    P + par.pressure S^-1 (V_rest - V(x)), S = A^T K^-1 A at rest (`System.schur_inv`), which is how far the
    next global solve moves V for a change of P (that solve's right-hand side gains P_g dV_g / dx)."""
    miss = sys.group_volume - region_volumes(sys, j)  # (G, N)
    return pressure + par.pressure * jnp.sum(sys.schur_inv * miss[None], axis=1)


def local_targets(sys: System, par: Params, x_all, r, live=None, pressure=None, update: bool = True):
    """Per-tet weighted targets w_s R + w_v P_vol (rows, lists of (T, N)), det F (T, N), the rotations R
    at x_all (4 quaternion components (T, N)), from the guess r (the same form), and the regions'
    pressures (G, N) (None when pressure is None), updated at x_all (`region_pressure`) if `update`, whose
    force P_g dV_g / dx = G^T (P_g V_t cof F) joins the targets. Where J (or, with par.average, J~) is below 0.2
    (a tet crushed or inverted, e.g. by the skinning of a sharply bent joint) the volume target is R too.
    live: a traced True to `fence` the intermediate results (inside the solver's loop)."""
    xc = x_all[sys.tets]  # (T, 4, 3, N)
    g = [[sys.grad[:, c, j] for j in range(3)] for c in range(4)]
    f = fence([[sum(xc[:, c, i] * g[c][j] for c in range(4)) for j in range(3)] for i in range(3)], live)
    p = _refine(f, r, par.polar, live)
    j = _det(f)
    j_bar = jnp.mean(node_average(sys, j)[sys.tets], axis=1) if par.average else j  # (T, N)
    rr = quat_rows(p)  # a few products per entry from the fenced quaternion
    ws, wv = sys.w_shear, sys.w_volume
    push = 0.0  # the pressure's coefficient of cof F per tet
    if pressure is not None:
        pressure = region_pressure(sys, par, j, pressure) if update else pressure
        push = pressure[sys.group] * sys.volume
    if par.volume_energy:  # F - gamma g(J) cof F, g = clip(J, 0.2, 5) - 1: the force is lambda V g(J) dJ/dF
        c, j_bar = fence((wv * par.gamma * (jnp.clip(j_bar, 0.2, 5.0) - 1.0) - push, j_bar), live)
        cof = _cof(f)
        q = [[ws * rr[a][b] + wv * f[a][b] - c * cof[a][b] for b in range(3)] for a in range(3)]
        return q, j, p, pressure
    scale, j_bar = fence((jnp.clip(j_bar, 0.2, 5.0) ** (-par.gamma), j_bar), live)
    ok = j_bar > 0.2
    q = [[ws * rr[a][b] + wv * jnp.where(ok, f[a][b] * scale, rr[a][b]) for b in range(3)] for a in range(3)]
    if pressure is not None:
        push, cof = fence(push, live), _cof(f)
        q = [[q[a][b] + push * cof[a][b] for b in range(3)] for a in range(3)]
    return q, j, p, pressure


def project(x, hold, slack: float = 1.0, pin: bool = True):
    """The position constraints after a global solve, hold = (x^ (n_f, 3, N) skinned positions, pin (n_f, N)
    in [0, 1], reach (n_f, S) m, normal (n_f, 3, N) unit skinned normals, depth (n_f, N) m), in this order:
    inner-body contact d.n >= -depth / 2 for d = x - x^ (a node may sink at most half-way to the inner
    surface it hangs on: the bone / muscle under the fat); the strain limit |d| <= reach (about one tissue
    depth); the pin x <- x^ + (1 - pin) d (1 = kinematic this step: the node sits on a tet that the
    skinning itself crushes). slack scales the contact and reach bounds; pin False leaves the pin out."""
    if hold is None:
        return x
    target, weight, reach, normal, depth = hold
    d = x - target
    dn = jnp.sum(d * normal, axis=1)
    d = d + normal * jnp.maximum(-0.5 * slack * depth - dn, 0.0)[:, None, :]
    norm = jnp.sqrt(jnp.sum(d * d, axis=1, keepdims=True))
    d = d * jnp.minimum(1.0, slack * reach[:, None] / jnp.maximum(norm, 1e-12))
    return target + d * (1.0 - weight[:, None, :]) if pin else target + d


def side_planes(sys: System, xk, xhat, margin: float):
    """The bases of the single-free tets (`system.single_free_tets`) at the kinematic nodes xk (n_k, 3, N),
    built once per step: unit normals (B + 1, 3, N) towards the free node (a zero row last, the slots'
    padding), and the floor (B, N), n . x >= floor, that keeps the node at least margin x the height its
    skinned place xhat (n_f, 3, N) has above the base (none where that is below it)."""
    p = xk[sys.side_base]  # (B, 3, 3, N)
    n = _cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]) * sys.side_sign[:, None, None]
    n = n * jax.lax.rsqrt(jnp.maximum(jnp.sum(n * n, axis=1, keepdims=True), 1e-30))
    base = jnp.sum(n * p[:, 0], axis=1)
    floor = base + margin * jnp.maximum(jnp.sum(n * xhat[sys.side_node], axis=1) - base, 0.0)
    return jnp.concatenate([n, jnp.zeros_like(n[:1])]), floor


def side_bound(sys: System, x, planes):
    """The free nodes x (n_f, 3, N) moved up to the floor of their most violated single-free tet
    (`side_planes`): a node crossing the base of a tet whose other nodes are kinematic inverts it."""
    n, floor = planes
    need = jnp.maximum(floor - jnp.sum(n[:-1] * x[sys.side_node], axis=1), 0.0)  # (B, N)
    pad = jnp.concatenate([need, jnp.zeros_like(need[:1])])
    k = jnp.argmax(pad[sys.side_slots], axis=1)  # (n_f, N) the slot of the largest need
    tet = jnp.take_along_axis(sys.side_slots, k, axis=1)  # (n_f, N)
    col = jnp.arange(x.shape[-1])[None]
    return x + jnp.moveaxis(n[tet, :, col], -1, 1) * pad[tet, col][:, None, :]  # n[tet, :, col]: (n_f, N, 3)


RESTART_TOL = 1e-6  # m: a constraint that moved a node by more than this restarts its BDF2 history


def start_history(x, v, h: float):
    """(x_old, v_old) of a history at constant velocity, one step h before (x, v): BDF2's first step."""
    return x - h * v, v


def step(sys: System, par: Params, x, v, xk, xk_new, vhat, a_ext, r, hold=None, past=None, pre=None,
         pressure=None):
    """One implicit step (implicit Euler, or BDF2 with par.bdf2) of every sequence.

    x, v (n_f, 3, N) free positions / velocities; xk, xk_new (n_k, 3, N) kinematic positions at the start
    and end of the step; vhat (n_f, 3, N) skinned velocity of the free nodes (the damping's reference);
    a_ext (n_f, 3, N) external acceleration (gravity); r (T, 4, N) the tets' rotations (unit quaternions,
    the warm start);
    hold: None or the position constraints of `project`, applied after every global solve; past: with
    par.bdf2, the previous step's (x, v) (None: `start_history`); pre: None or a projection of the free
    nodes applied after every global solve before `project` (body-body contact, `contact.push`);
    pressure: the regions' pressures (G, N) at the end of the previous step (the warm start; None: zero).
    Returns (x+, v+, det F (T, N) at x+, rotations, the history to pass as the next step's `past`, the
    pressures; with par.pressure 0 the `pressure` given, unchanged).

    BDF2 is the same minimisation with x, v replaced by (4 x - x_old) / 3, (4 v - v_old) / 3 and h by
    2 h / 3 (then v+ = (x+ - (4 x - x_old) / 3) / (2 h / 3)), so the constant matrix is built for 2 h / 3.
    """
    h = par.h_solve
    x_now, v_now = x, v
    if par.bdf2:
        x_old, v_old = start_history(x, v, par.h) if past is None else past
        x, v = (4.0 * x - x_old) / 3.0, (4.0 * v - v_old) / 3.0
    m = sys.mass[:, None]
    w = (sys.w_shear + sys.w_volume)[:, None, None]
    # The kinematic nodes' part of (L + beta / h D) x+ moves to the right-hand side; stiffness damping
    # adds beta D (x / h + vhat) over all nodes (vhat of a kinematic node is its own velocity); D = L, or
    # the shear weights' matrix with par.shear_damping.
    x_kin = jnp.concatenate([jnp.zeros_like(x), xk_new])
    d_kin = deformation(x_kin[sys.tets], sys.grad)
    const = -w * d_kin
    if par.beta:
        ref = jnp.concatenate([x / h + vhat, xk / h + (xk_new - xk) / h])
        w_damp = sys.w_shear[:, None, None] if par.shear_damping else w
        const = const + par.beta * w_damp * (deformation(ref[sys.tets], sys.grad) - d_kin / h)
    y = x + h * v + h * h * a_ext
    # G^T is linear: the constant part's node forces join the right-hand side once per step.
    b = m * y / (h * h) + par.alpha * m * (x / h + vhat) + node_forces(sys, const)

    rho = par.chebyshev

    live = jnp.any(jnp.isfinite(v[:1]))  # the `fence` predicate: traced, its value does not matter (n_f = 0 too)

    def local(xf, rot, prs, update=True):  # the weighted targets' node forces G^T q
        q, _, rot, prs = local_targets(sys, par, jnp.concatenate([xf, xk_new]), rot, live, prs, update)
        return node_forces(sys, q), rot, prs

    w_limit = par.limit * m / (h * h)

    def solve(k, xf, x_prev, omega, force, last=False):  # the global step, the constraints, Chebyshev; last:
        # also which nodes the constraints moved (the restart's mask, (n_f, 1, N)), else None
        rhs = b + force
        if par.limit and hold is not None:  # the limits' PD term: pull towards the projection of the iterate
            rhs = rhs + w_limit * project(xf, hold, pin=False)
        free = _solve(sys, rhs, xf, par.cg)
        x_hat = project(free if pre is None else pre(free), hold, par.slack if par.limit and hold is not None else 1.0)
        moved = jnp.sum((x_hat - free) ** 2, axis=1, keepdims=True) > RESTART_TOL ** 2 if last else None
        if rho > 0:
            omega = jnp.where(k < par.delay, 1.0, jnp.where(k == par.delay, 2.0 / (2.0 - rho * rho),
                                                            4.0 / (4.0 - rho * rho * omega)))
            x_hat = omega * (x_hat - x_prev) + x_prev
        return x_hat, omega, moved

    # The local step's node forces travel in the loop carry (local step at the END of an iteration, the
    # global step at the start of the next): a carry is a materialised buffer (n_f, 3, N). The targets q are
    # never materialised: the per-corner force concatenation computes them from the fenced F, rotations and
    # volume scale, a few products each (unfenced, XLA recomputed the whole local step per corner and
    # component; fenced, each of q's 9 components was one more pass over memory).
    def body(k, carry):
        xf, x_prev, omega, rot, force, prs = carry
        x_next, omega, _ = solve(k, xf, x_prev, omega, force)
        force, rot, prs = local(x_next, rot, prs)
        return x_next, xf, omega, rot, force, prs

    prs = None
    if par.pressure:
        prs = jnp.zeros(sys.group_volume.shape[:1] + x.shape[-1:], x.dtype) if pressure is None else pressure
    # The pressures are updated at the solves' iterates only: the prediction y (inertia and h^2 a_ext ahead)
    # is no candidate solution (docs/measurements/volume.md, fifteenth round).
    f0, rot0, p0 = local(y, [r[:, i] for i in range(4)], prs, update=False)
    xf, x_prev, omega, r, force, prs = jax.lax.fori_loop(0, par.iterations - 1, body,
                                                         (y, y, jnp.ones((), x.dtype), rot0, f0, p0))
    x_new, _, moved = solve(par.iterations - 1, xf, x_prev, omega, force, last=par.bdf2 and par.restart)
    j = det3(deformation(jnp.concatenate([x_new, xk_new])[sys.tets], sys.grad))
    v_new = (x_new - x) / h
    history = (x_now, v_now)
    if par.bdf2 and par.restart and (hold is not None or pre is not None):
        v_new = jnp.where(moved, (x_new - x_now) / par.h, v_new)
        history = (jnp.where(moved, x_new - par.h * v_new, x_now), jnp.where(moved, v_new, v_now))
    return x_new, v_new, j, jnp.stack(r, 1), history, prs if par.pressure else pressure
