"""The simulator's compiled core: one frame of S symplectic-Euler substeps for a batch of sequences, its
lax.scan over a chunk of frames, and the same split over a device mesh (shard_map).

Layout: everything is vertex-major with the batch of sequences LAST, u (V, 3, N), so that the neighbour
gathers move contiguous rows of 3N floats; neighbour sums use a padded fixed-degree table. The
equations, constraints and settings are those of `jsoft.sim.simulator` (its module docstring and
`SimConfig`); this module holds only what runs under jit. `cfg` is always a `SimConfig`, a static
(hashable) argument: changing it recompiles.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec as P

from jsoft.distributed import AXIS

GRAVITY = np.array([0.0, -9.81, 0.0])  # m/s^2, Y up


# ---------------------------------------------------------------------------------------------------
# Arrays the scan consumes


class BodyArrays(NamedTuple):
    """Shape-independent arrays of one body (shared by every sequence of a batch): skinning weights, the
    surface's neighbour graph, pose correctives.

    weights (V, K); nb (V, D) int32 neighbour ids (padding points at the vertex itself); real (V, D)
    1 on real neighbours, 0 on padding; inv_e2 (V, D) 1 / |e_ij|^2 (1/m^2, template edge lengths, 0 on
    padding); edge_len (V,) mean edge length, m; posedirs (V, 3, P), or (V, 3, 0) without correctives.
    """

    weights: jax.Array
    nb: jax.Array
    real: jax.Array
    inv_e2: jax.Array
    edge_len: jax.Array
    posedirs: jax.Array


class Shape(NamedTuple):
    """Per-sequence arrays (stacked with the sequence axis LAST inside the scan).

    rest (V, 3) shaped rest vertices T + Bs(beta); normals (V, 3) their rest normals;
    omega (V,) rad/s; damping (V,) 2 zeta omega, 1/s; inv_d2 (V,) 1/d^2, 1/m^2; contact (V,) c, m;
    umax (V,) m; soft (V,) 1 simulated / 0 kinematic; coupling (V,) omega^2 l_eff^2, m^2/s^2;
    lap_w (V, D), lap_sum (V,), avg_w (V, D): the mesh's Laplacian and neighbour-mean weights restricted
    to SOFT neighbours (a free boundary: the coupling does not pin a region's border to the kinematic
    skin around it, which would stiffen small regions and shift their frequencies).
    """

    rest: jax.Array
    normals: jax.Array
    omega: jax.Array
    damping: jax.Array
    inv_d2: jax.Array
    contact: jax.Array
    umax: jax.Array
    soft: jax.Array
    coupling: jax.Array
    lap_w: jax.Array
    lap_sum: jax.Array
    avg_w: jax.Array


class State(NamedTuple):
    """Scan carry: u, v, a_prev (V, 3, N); frame () int32; bad_frame, bad_vertex (N,) int32 (-1 = fine);
    strain_hits, contact_hits (N,) int32 vertex-frames where the constraint bound; peak (N,) max |u|, m."""

    u: jax.Array
    v: jax.Array
    a_prev: jax.Array
    frame: jax.Array
    bad_frame: jax.Array
    bad_vertex: jax.Array
    strain_hits: jax.Array
    contact_hits: jax.Array
    peak: jax.Array


# ---------------------------------------------------------------------------------------------------
# The compiled core (layout: vertex-major, sequences last)


# Small-vector algebra written out component by component: XLA on CPU runs reductions over a length-3
# axis far slower than the equivalent sums of strided slices (docs/measurements/sim.md).


def _dot(a, b):
    """(V, 3, N) . (V, 3, N) -> (V, 1, N)."""
    return jnp.sum(a * b, axis=1, keepdims=True)


def _matvec(m, x):
    """(V, 3, 3, N) @ (V, 3, N) -> (V, 3, N)."""
    return m[:, :, 0] * x[:, 0:1] + m[:, :, 1] * x[:, 1:2] + m[:, :, 2] * x[:, 2:3]


def _cross(a, b):
    """Cross products along axis 1 of (V, 3, N) arrays."""
    a0, a1, a2 = a[:, 0], a[:, 1], a[:, 2]
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    return jnp.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=1)


def _inverse_and_det(m):
    """Adjugate inverse and determinant of (V, 3, 3, N) matrices (rows m[:, i])."""
    r0, r1, r2 = m[:, 0], m[:, 1], m[:, 2]
    c0, c1, c2 = _cross(r1, r2), _cross(r2, r0), _cross(r0, r1)
    det = r0[:, 0] * c0[:, 0] + r0[:, 1] * c0[:, 1] + r0[:, 2] * c0[:, 2]  # (V, N)
    inv = jnp.stack([c0, c1, c2], axis=2) / jnp.where(jnp.abs(det) > 1e-12, det, 1e-12)[:, None, None, :]
    return inv, det


def _blend(weights, per_joint):
    """Skinning-weight blend of per-joint arrays (K, ..., N) -> (V, ..., N) as one matmul."""
    k = per_joint.shape[0]
    out = weights @ per_joint.reshape(k, -1)
    return out.reshape((weights.shape[0],) + per_joint.shape[1:])


def _frame(cfg, body_arrays: BodyArrays, shape: Shape, state: State, inputs):
    """Advance every sequence by one frame (S substeps); returns (state, (x, delta)) with (V, 3, N) outputs.

    Inside the substep loop each vector is kept as three (V, N) component arrays: XLA on CPU vectorises
    those cleanly, where (V, 3, N) arrays with length-3 reductions ran slower (docs/measurements/sim.md).
    """
    G, t, Ga, ta, pose = inputs  # (K, 3, 3, N), (K, 3, N), (K, 3, 3, N), (K, 3, N), (P, N)
    S = cfg.substeps
    h = 1.0 / (cfg.fps * S)
    A = _blend(body_arrays.weights, G)  # (V, 3, 3, N)
    b = _blend(body_arrays.weights, t)  # (V, 3, N)
    rest = shape.rest
    if body_arrays.posedirs.shape[-1]:
        rest = rest + jnp.einsum("vcp,pn->vcn", body_arrays.posedirs, pose)
    xhat = _matvec(A, rest) + b
    n = _matvec(A, shape.normals)
    n = n * jax.lax.rsqrt(jnp.maximum(_dot(n, n), 1e-12))
    # Inertial forcing: minus the second derivative of the smoothed skinned positions, exact in v_i.
    a_now = -(_matvec(_blend(body_arrays.weights, Ga), shape.rest) + _blend(body_arrays.weights, ta))
    if cfg.gravity:
        g = jnp.asarray(GRAVITY, jnp.float32)[None, :, None]
        a_now = a_now + g - _matvec(A, jnp.broadcast_to(g, a_now.shape))
    inv, det = _inverse_and_det(A)
    cond = jnp.clip((det - cfg.det_floor) / (cfg.det_full - cfg.det_floor), 0.0, 1.0)  # (V, N)

    w2 = shape.omega ** 2
    inv_d2, contact, soft = shape.inv_d2, shape.contact, shape.soft
    umax = shape.umax * cond
    kc = shape.coupling
    inv_denom = 1.0 / (1.0 + h * (shape.damping + cfg.neighbour_damping))
    lap_w, avg_w, nb = shape.lap_w, shape.avg_w, body_arrays.nb  # (V, D, N), (V, D, N), (V, D)
    lap_sum = shape.lap_sum
    gt = cfg.tangential_ratio if cfg.anisotropy else 1.0
    cc = cfg.neighbour_damping
    inv_h = 1.0 / h
    comps = lambda x: (x[:, 0], x[:, 1], x[:, 2])
    n0, n1, n2 = comps(n)
    ap0, ap1, ap2 = comps(state.a_prev)
    an0, an1, an2 = comps(a_now)
    # Per-frame quantities and the state are materialised once (optimization_barrier): XLA would
    # otherwise fuse them into every consumer and recompute them in each substep.
    (n0, n1, n2, ap0, ap1, ap2, an0, an1, an2, w2, umax, inv_denom) = jax.lax.optimization_barrier(
        (n0, n1, n2, ap0, ap1, ap2, an0, an1, an2, w2, umax, inv_denom))
    def substep(s, uv):
        """One symplectic-Euler substep of the stacked state uv = (u, u') (V, 6, N)."""
        alpha = (s.astype(jnp.float32) + 0.5) / S
        a0, a1, a2 = ap0 + alpha * (an0 - ap0), ap1 + alpha * (an1 - ap1), ap2 + alpha * (an2 - ap2)
        # One gather of the (u, u') rows per neighbour slot feeds both the Laplacian and the neighbour mean.
        acc = jnp.zeros_like(uv)
        for d in range(nb.shape[1]):
            g = uv[nb[:, d]]
            acc = acc + jnp.concatenate([lap_w[:, d, None, :] * g[:, :3], avg_w[:, d, None, :] * g[:, 3:]], axis=1)
        u0, u1, u2, v0, v1, v2 = (uv[:, c] for c in range(6))
        l0, l1, l2 = acc[:, 0] - lap_sum * u0, acc[:, 1] - lap_sum * u1, acc[:, 2] - lap_sum * u2
        un = u0 * n0 + u1 * n1 + u2 * n2
        k = w2 * (1.0 + (u0 * u0 + u1 * u1 + u2 * u2) * inv_d2)  # hardening tether stiffness
        kn = k * (1.0 - gt) * un
        # (P_n + g_t P_t) u = g_t u + (1 - g_t) (u.n) n; then the implicit-damping velocity update.
        v0 = (v0 + h * (a0 - k * gt * u0 - kn * n0 + kc * l0 + cc * acc[:, 3])) * inv_denom
        v1 = (v1 + h * (a1 - k * gt * u1 - kn * n1 + kc * l1 + cc * acc[:, 4])) * inv_denom
        v2 = (v2 + h * (a2 - k * gt * u2 - kn * n2 + kc * l2 + cc * acc[:, 5])) * inv_denom
        x0, x1, x2 = u0 + h * v0, u1 + h * v1, u2 + h * v2
        y0, y1, y2 = x0, x1, x2
        if cfg.contact:
            push = jnp.maximum(-contact - (x0 * n0 + x1 * n1 + x2 * n2), 0.0)
            y0, y1, y2 = y0 + push * n0, y1 + push * n1, y2 + push * n2
        scale = soft
        if cfg.strain_limit:
            scale = scale * jnp.minimum(1.0, umax * jax.lax.rsqrt(jnp.maximum(y0 * y0 + y1 * y1 + y2 * y2, 1e-18)))
        y0, y1, y2 = y0 * scale, y1 * scale, y2 * scale
        # The velocity follows the projection, so a constraint removes the motion it blocks.
        v0, v1, v2 = v0 + (y0 - x0) * inv_h, v1 + (y1 - x1) * inv_h, v2 + (y2 - x2) * inv_h
        return jnp.stack([y0, y1, y2, v0, v1, v2], axis=1)

    # A loop (not unrolled): its carry is materialised once per substep. Unrolled, XLA fused each state
    # component into all of its consumers and recomputed the substep chain several times.
    uv = jax.lax.fori_loop(0, S, substep, jnp.concatenate([state.u, state.v], axis=1))
    u, v = uv[:, :3], uv[:, 3:]
    u0, u1, u2, v0, v1, v2 = (uv[:, c] for c in range(6))
    # Constraint activity at the end of the frame (a projected vertex sits exactly on its constraint).
    un_end = u0 * n0 + u1 * n1 + u2 * n2
    r_end = jnp.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
    contact_bound = (un_end <= -contact * (1.0 - 1e-4)) if cfg.contact else jnp.zeros(soft.shape, bool)
    strain_bound = (r_end >= umax * (1.0 - 1e-4)) & (umax > 0) if cfg.strain_limit else jnp.zeros(soft.shape, bool)
    delta = _matvec(inv, u)
    x = xhat + u
    # Blow-up watch: the first frame with a non-finite value or an absurd speed, and where.
    speed2 = v0 * v0 + v1 * v1 + v2 * v2  # (V, N)
    finite = jnp.isfinite(speed2) & jnp.isfinite(u0 + u1 + u2)
    badness = jnp.where(finite, speed2, jnp.inf)
    worst = jnp.argmax(badness, axis=0).astype(jnp.int32)
    is_bad = jnp.max(badness, axis=0) > cfg.max_speed ** 2
    first = is_bad & (state.bad_frame < 0)
    live = soft > 0
    mag2 = jnp.where(finite, r_end * r_end, 0.0)
    new_state = State(
        u=u, v=v, a_prev=a_now, frame=state.frame + 1,
        bad_frame=jnp.where(first, state.frame, state.bad_frame),
        bad_vertex=jnp.where(first, worst, state.bad_vertex),
        strain_hits=state.strain_hits + jnp.sum(strain_bound & live, axis=0, dtype=jnp.int32),
        contact_hits=state.contact_hits + jnp.sum(contact_bound & live, axis=0, dtype=jnp.int32),
        peak=jnp.maximum(state.peak, jnp.sqrt(jnp.max(mag2, axis=0))),
    )
    return new_state, (x, delta)


def _scan_chunk(cfg, body_arrays: BodyArrays, shape: Shape, state: State, inputs):
    """lax.scan of `_frame` over one chunk: inputs with a leading frame axis; outputs (C, V, 3, N)."""
    return jax.lax.scan(lambda st, x: _frame(cfg, body_arrays, shape, st, x), state, inputs)


def _start_state(cfg, body_arrays: BodyArrays, shape: Shape, Ga0, ta0) -> State:
    a0 = -(_matvec(_blend(body_arrays.weights, Ga0), shape.rest) + _blend(body_arrays.weights, ta0))
    v_, _, n_ = shape.rest.shape
    z = jnp.zeros((v_, 3, n_), jnp.float32)
    zi = jnp.zeros((n_,), jnp.int32)
    return State(z, z, a0, jnp.zeros((), jnp.int32), zi - 1, zi - 1, zi, zi, jnp.zeros((n_,), jnp.float32))


run_chunk = functools.partial(jax.jit, static_argnames=("cfg",), donate_argnames=("state",))(_scan_chunk)
initial_state = functools.partial(jax.jit, static_argnames=("cfg",))(_start_state)


# Several devices: every sequence is independent, so the batch axis (LAST in every per-sequence array)
# is split over the mesh and each device runs the unchanged core on its own sequences (shard_map: no
# communication, no partitioner guesses about the (K, 3, 3, N) -> (K, 9N) reshapes of `_blend`).


def seq_spec(x) -> P:
    """Split the last (sequence) axis over "data"; scalars (the frame counter) are replicated."""
    return P(*([None] * (x.ndim - 1)), AXIS) if x.ndim else P()


@functools.lru_cache(maxsize=16)
def _on_mesh(fn, cfg, mesh, in_specs, out_specs, donate: tuple = ()):
    """jit(shard_map(fn(cfg, ...))) for one mesh and one set of specs (compiled once, like the core)."""
    mapped = jax.shard_map(functools.partial(fn, cfg), mesh=mesh, in_specs=in_specs, out_specs=out_specs)
    return jax.jit(mapped, donate_argnums=donate)


def _specs(tree):
    return jax.tree_util.tree_map(seq_spec, tree)


def initial_state_sharded(cfg, dev_mesh, body_arrays: BodyArrays, shape: Shape, Ga0, ta0) -> State:
    state = jax.eval_shape(functools.partial(_start_state, cfg), body_arrays, shape, Ga0, ta0)
    fn = _on_mesh(_start_state, cfg, dev_mesh, (P(), _specs(shape), seq_spec(Ga0), seq_spec(ta0)), _specs(state))
    return fn(body_arrays, shape, Ga0, ta0)


def run_chunk_sharded(cfg, dev_mesh, body_arrays: BodyArrays, shape: Shape, state: State, inputs):
    out_specs = (_specs(state), (P(None, None, None, AXIS),) * 2)  # (x, delta) (C, V, 3, N)
    fn = _on_mesh(_scan_chunk, cfg, dev_mesh, (P(), _specs(shape), _specs(state), _specs(inputs)), out_specs,
                  donate=(2,))
    return fn(body_arrays, shape, state, inputs)
