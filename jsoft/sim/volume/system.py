"""The per-shape arrays of the Projective Dynamics solve (`jsoft.sim.volume.pd`), built once on the host:
shape-function gradients, PD weights, masses, the constant global matrix (its sparse rows, or its dense
inverse), the node-to-tet tables of the force assembly, and the regions' volume bookkeeping with the
pressure's Schur complement. `stack` puts several shapes of one mesh on the sequence axis.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg
import scipy.sparse
import scipy.sparse.linalg

from jsoft.body.geometry import incidence


class System(NamedTuple):
    """Per-shape solver arrays (jnp). Nodes are numbered free first (n_f of them); the arrays that depend on
    the shape end in a sequence axis S: 1 for one shape shared by the batch, N for one shape per sequence
    (`stack`); the topology is shared.

    tets (T, 4) int32; grad (T, 4, 3, S) shape-function gradients g_c (F = sum_c x_c g_c^T); w_shear,
    w_volume (T, S) PD weights; node_tets (n, D) tet ids of each node (padding T), node_w (n, D, S) their
    rest volume share (rows sum to 1); corners (n_f, E) positions in the flattened (T, 4) corner array
    (padding 4T); mass (n_f, S) kg; k_inv (n_f, n_f) inverse of the global matrix (one shape only; (0, 0)
    with params.cg); k_diag (n_f, S), k_nbr (n_f, D') free neighbours (padding n_f), k_off (n_f, D', S):
    the same matrix in sparse rows; volume (T, S) m^3; group (T,) int32 and group_volume (G, S) m^3 for
    per-region volume bookkeeping; schur_inv (G, G, S) the inverse of the regions' volume Schur complement
    A^T K^-1 A at rest (A: the free nodes' gradients of the region volumes; zero rows and columns for a
    region without free nodes), the pressure's Newton step (`region_pressure`); side_node (B,), side_base
    (B, 3) kinematic indices (solver index - n_f), side_sign (B,) +-1, side_slots (n_f, E') (padding B):
    the tets with a single free node, their base and its orientation towards the free node at rest, and
    each free node's such tets (`pd.side_bound`).
    """

    tets: jax.Array
    grad: jax.Array
    w_shear: jax.Array
    w_volume: jax.Array
    node_tets: jax.Array
    node_w: jax.Array
    corners: jax.Array
    mass: jax.Array
    k_inv: jax.Array
    k_diag: jax.Array
    k_nbr: jax.Array
    k_off: jax.Array
    volume: jax.Array
    group: jax.Array
    group_volume: jax.Array
    schur_inv: jax.Array
    side_node: jax.Array
    side_base: jax.Array
    side_sign: jax.Array
    side_slots: jax.Array


def gradients(rest_inv) -> np.ndarray:
    """(T, 3, 3) Dm^-1 -> (T, 4, 3) g_c: rows of Dm^-1 for corners 1..3, minus their sum for corner 0."""
    g = np.asarray(rest_inv)
    return np.concatenate([-g.sum(1, keepdims=True), g], axis=1)


def laplacian(tets, grad, weight, num_nodes: int) -> scipy.sparse.csr_matrix:
    """The scalar PD matrix L = sum_t w_t G_t^T G_t, (n, n) sparse: L_ab = sum_t w_t g_a . g_b."""
    gg = np.einsum("tai,tbi->tab", grad, grad) * np.asarray(weight)[:, None, None]
    rows = np.repeat(tets, 4, axis=1).ravel()
    cols = np.tile(tets, (1, 4)).ravel()
    return scipy.sparse.coo_matrix((gg.ravel(), (rows, cols)), shape=(num_nodes, num_nodes)).tocsr()


def build_system(rest_nodes, tets, num_free: int, mu, lam, density: float, params, group=None,
                 num_groups: int = 1) -> System:
    """Solver arrays of one shape: rest_nodes (n, 3) in solver order (free nodes first), tets (T, 4) of
    positive volume in that numbering, mu / lam (T,) Lame parameters, Pa; density kg/m^3; params the solver
    settings (`pd.Params`: the step, damping, gamma, cg, pressure decide the matrix and what is built)."""
    x = np.asarray(rest_nodes, np.float64)
    tets = np.asarray(tets, np.int32)
    n = len(x)
    dm = np.stack([x[tets[:, c]] - x[tets[:, 0]] for c in (1, 2, 3)], axis=-1)
    vol = np.linalg.det(dm) / 6.0
    grad = gradients(np.linalg.inv(dm))
    w_s = 2.0 * np.asarray(mu, np.float64) * vol
    w_v = np.asarray(lam, np.float64) * vol / params.gamma
    node_mass = np.bincount(tets.ravel(), np.repeat(density * vol / 4.0, 4), minlength=n)
    if (node_mass[:num_free] <= 0).any():
        raise ValueError("a free node belongs to no tet")
    h = params.h_solve
    lap = laplacian(tets, grad, w_s + w_v, n)[:num_free, :num_free]
    damp = laplacian(tets, grad, w_s, n)[:num_free, :num_free] if params.shear_damping else lap
    k = (lap + params.beta / h * damp
         + scipy.sparse.diags(node_mass[:num_free] * (1.0 + params.alpha * h + params.limit) / h ** 2)).tocsr()
    if params.cg or not num_free:  # the sparse solve needs no dense matrix
        k_inv = np.zeros((0, 0))
    else:
        k_inv = scipy.linalg.cho_solve(scipy.linalg.cho_factor(k.toarray()), np.eye(num_free))
    diag, nbr, off = sparse_rows(k, tets, num_free)
    flat = tets.ravel()
    corner_table = incidence(flat, n)  # positions in flat, padded with 4T
    node_tets = np.where(corner_table < len(flat), corner_table // 4, len(tets)).astype(np.int32)
    share = np.where(node_tets < len(tets), np.append(vol, 0.0)[node_tets], 0.0)
    node_w = share / np.maximum(share.sum(1, keepdims=True), 1e-30)
    group = np.zeros(len(tets), np.int32) if group is None else np.asarray(group, np.int32)
    # The pressure's step uses the converged response: the volume term's tangent stiffness is lambda V,
    # gamma x its PD weight, the rest of which the local step takes back over the iterations (with the PD
    # matrix's own, one solve ahead, the steps were too long and the regions rang: volume.md, fifteenth round).
    schur_inv = np.zeros((num_groups, num_groups))
    if params.pressure:
        k_t = k - laplacian(tets, grad, w_v * (1.0 - params.gamma), n)[:num_free, :num_free]
        schur_inv = volume_schur_inv(k_t, region_gradients(tets, grad, vol, group, num_groups, num_free))
    f32 = lambda a: jnp.asarray(np.asarray(a, np.float32)[..., None])  # noqa: E731 (the sequence axis, S = 1)
    side = [jnp.asarray(a) for a in single_free_tets(x, tets, num_free)]
    return System(jnp.asarray(tets), f32(grad), f32(w_s), f32(w_v), jnp.asarray(node_tets), f32(node_w),
                  jnp.asarray(corner_table[:num_free].astype(np.int32)), f32(node_mass[:num_free]),
                  jnp.asarray(np.asarray(k_inv, np.float32)), f32(diag), jnp.asarray(nbr), f32(off), f32(vol),
                  jnp.asarray(group), f32(np.bincount(group, vol, minlength=num_groups)), f32(schur_inv), *side)


def single_free_tets(x, tets, num_free: int):
    """The tets with one free node (the others kinematic), for `pd.side_bound`: node (B,), base (B, 3) as
    kinematic indices, sign (B,) +-1 so that the base's normal (b1 - b0) x (b2 - b0) points to the free
    node at rest (x (n, 3)), slots (n_f, E') each free node's such tets (padding B)."""
    free = tets < num_free
    pick = np.flatnonzero(free.sum(1) == 1)
    node = tets[pick][free[pick]].astype(np.int32)
    base = tets[pick][~free[pick]].reshape(len(pick), 3)
    p = x[base]
    sign = np.sign(np.einsum("bi,bi->b", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), x[node] - p[:, 0]))
    slots = incidence(node, num_free)  # positions in node, padded with B
    return node, (base - num_free).astype(np.int32), sign.astype(np.float32), slots.astype(np.int32)


def region_gradients(tets, grad, vol, group, num_groups: int, num_free: int) -> np.ndarray:
    """(n_f, 3, G) dV_g / dx of the free nodes at rest: sum over region g's tets of V_t g_c (F = I there)."""
    a = np.zeros((num_free, 3, num_groups))
    for c in range(4):
        node = tets[:, c]
        free = node < num_free
        np.add.at(a, (node[free], slice(None), group[free]), vol[free, None] * grad[free, c])
    return a


def volume_schur_inv(k, a) -> np.ndarray:
    """(G, G) the inverse of S = A^T K^-1 A over the regions that have free nodes (zero rows and columns
    elsewhere), k (n_f, n_f) sparse, a (n_f, 3, G) (`region_gradients`)."""
    num_free, _, num_groups = a.shape
    out = np.zeros((num_groups, num_groups))
    if not num_free:
        return out
    ka = scipy.sparse.linalg.splu(scipy.sparse.csc_matrix(k)).solve(a.reshape(num_free, -1))
    s = np.einsum("ig,ih->gh", a.reshape(-1, num_groups), ka.reshape(-1, num_groups))
    live = np.flatnonzero(np.diag(s) > 1e-12 * max(np.diag(s).max(), 1e-300))
    out[np.ix_(live, live)] = np.linalg.inv(s[np.ix_(live, live)])
    return out


SHARED = ("tets", "node_tets", "corners", "k_inv", "k_nbr", "group", "side_node", "side_base", "side_sign",
          "side_slots")  # System fields without a sequence axis


def stack(systems) -> System:
    """One System whose sequence axis holds the given shapes' (same topology), in order; the dense inverse
    is per shape, so a stack of several uses the sparse solve (params.cg)."""
    first = systems[0]
    out = {f: (getattr(first, f) if f in SHARED else jnp.concatenate([getattr(s, f) for s in systems], axis=-1))
           for f in System._fields}
    if len(systems) > 1:
        out["k_inv"] = jnp.zeros((0, 0), jnp.float32)
    return System(**out)


def sparse_rows(k: scipy.sparse.csr_matrix, tets, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The (n, n) matrix over the first n nodes as diagonal (n,), neighbour ids (n, D) (padding n) and
    entries (n, D); the neighbours are the nodes sharing a tet (the topology, so every shape of a mesh
    gets the same table, whatever its entries)."""
    rows = np.repeat(tets, 4, axis=1).ravel()
    cols = np.tile(tets, (1, 4)).ravel()
    pick = (rows < n) & (cols < n) & (rows != cols)
    pairs = np.unique(np.stack([rows[pick], cols[pick]], 1), axis=0)
    count = np.bincount(pairs[:, 0], minlength=n)
    width = max(int(count.max()) if len(pairs) else 0, 1)
    slot = np.arange(len(pairs)) - np.concatenate([[0], np.cumsum(count)[:-1]])[pairs[:, 0]]
    nbr = np.full((n, width), n, np.int32)
    off = np.zeros((n, width))
    nbr[pairs[:, 0], slot] = pairs[:, 1]
    off[pairs[:, 0], slot] = np.asarray(k[pairs[:, 0], pairs[:, 1]]).ravel()
    return k.diagonal()[:n], nbr, off
