"""Linear blend skinning and its inverse, as pure functions of a `Body`.

Conventions: theta (..., K, 3) are axis-angle LOCAL joint rotations, root first, each acting in the
world-aligned rest frame of its joint (as in SMPL); trans (..., 3) is added after skinning, so the root
rotation pivots about the root joint J_0, not the origin. Leading dimensions are frames or avatars and
broadcast; beta is (B,) or (..., B).
"""
from __future__ import annotations

import jax.numpy as jnp

from jsoft.body.model import Body, kinematic_levels
from jsoft.body.rotations import aa_to_matrix


def shaped(body: Body, beta):
    """Rest vertices at shape beta: T + Bs(beta), (..., V, 3)."""
    return body.template + jnp.einsum("vcb,...b->...vc", body.shapedirs, beta)


def joints(body: Body, beta):
    """Rest joint positions J(beta), (..., K, 3)."""
    return body.j_template + jnp.einsum("kcb,...b->...kc", body.j_shapedirs, beta)


def pose_feature(rot):
    """SMPL's pose-corrective input: ravel(R_j - I) of the non-root joints, (..., K, 3, 3) -> (..., 9(K-1))."""
    eye = jnp.eye(3, dtype=rot.dtype)
    return (rot[..., 1:, :, :] - eye).reshape(rot.shape[:-3] + (-1,))


def has_pose_correctives(body: Body) -> bool:
    """False when the body's posedirs are known to be zero (a static fact recorded at load time)."""
    return body.posedirs.shape[-1] > 0 and not body.info.get("zero_posedirs", False)


def pose_blend(body: Body, rot):
    """Bp(theta) (..., V, 3) from local rotation matrices (..., K, 3, 3); zeros when the body has none."""
    if not has_pose_correctives(body):
        return jnp.zeros(rot.shape[:-3] + body.template.shape, body.template.dtype)
    return jnp.einsum("vcp,...p->...vc", body.posedirs, pose_feature(rot))


def forward_kinematics(parents: tuple[int, ...], rot, rest_joints):
    """Global joint rotations and positions from local rotations.

    rot (..., K, 3, 3) local rotations, rest_joints (..., K, 3) rest positions.
    Returns (G (..., K, 3, 3) global rotations, P (..., K, 3) posed joint positions, root at J_0).
    One level of the tree is composed per step: parents are gathered from the levels already done.
    """
    levels = kinematic_levels(tuple(parents))
    batch = jnp.broadcast_shapes(rot.shape[:-3], rest_joints.shape[:-2])
    rot = jnp.broadcast_to(rot, batch + rot.shape[-3:])
    rest_joints = jnp.broadcast_to(rest_joints, batch + rest_joints.shape[-2:])
    order = [j for level in levels for j in level]
    pos = {j: i for i, j in enumerate(order)}
    g_done = rot[..., levels[0], :, :]
    p_done = rest_joints[..., levels[0], :]
    for level in levels[1:]:
        idx = list(level)
        par = [parents[j] for j in idx]
        ppos = [pos[p] for p in par]
        g_par = g_done[..., ppos, :, :]
        bone = rest_joints[..., idx, :] - rest_joints[..., par, :]
        g_new = g_par @ rot[..., idx, :, :]
        p_new = p_done[..., ppos, :] + jnp.einsum("...ij,...j->...i", g_par, bone)
        g_done = jnp.concatenate([g_done, g_new], axis=-3)
        p_done = jnp.concatenate([p_done, p_new], axis=-2)
    back = [pos[j] for j in range(len(parents))]
    return g_done[..., back, :, :], p_done[..., back, :]


def joint_transforms(body: Body, beta, theta, trans):
    """Per-joint affine skinning transforms x = A_j v + b_j.

    Returns (A (..., K, 3, 3), b (..., K, 3), posed joints (..., K, 3)), trans included.
    """
    rot = aa_to_matrix(theta)
    g, p = forward_kinematics(body.parents, rot, joints(body, beta))
    trans = jnp.asarray(trans)[..., None, :]
    b = p - jnp.einsum("...kij,...kj->...ki", g, joints(body, beta)) + trans
    return g, b, p + trans


def vertex_transforms(body: Body, beta, theta, trans):
    """Blended per-vertex affine transforms: A_i = sum_j w_ij A_j (..., V, 3, 3), b_i (..., V, 3)."""
    g, b, _ = joint_transforms(body, beta, theta, trans)
    a_v = jnp.einsum("vk,...kij->...vij", body.weights, g)
    b_v = jnp.einsum("vk,...ki->...vi", body.weights, b)
    return a_v, b_v


def rest_vertices(body: Body, beta, theta, offsets=None):
    """The unposed mesh T + Bs(beta) + Bp(theta) + offsets, (..., V, 3)."""
    rest = shaped(body, beta) + pose_blend(body, aa_to_matrix(theta))
    return rest if offsets is None else rest + offsets


def skin(body: Body, beta, theta, trans, offsets=None):
    """M(beta, theta) with optional rest-space soft-tissue offsets, (..., V, 3)."""
    a_v, b_v = vertex_transforms(body, beta, theta, trans)
    return jnp.einsum("...vij,...vj->...vi", a_v, rest_vertices(body, beta, theta, offsets)) + b_v


def inverse3(a):
    """Closed-form inverse of (..., 3, 3) matrices by the adjugate (much faster than a generic solve on CPU)."""
    c0 = jnp.cross(a[..., 1, :], a[..., 2, :])
    c1 = jnp.cross(a[..., 2, :], a[..., 0, :])
    c2 = jnp.cross(a[..., 0, :], a[..., 1, :])
    det = jnp.sum(a[..., 0, :] * c0, axis=-1)
    return jnp.stack([c0, c1, c2], axis=-1) / det[..., None, None]


def unskin(body: Body, beta, theta, trans, vertices):
    """Inverse LBS: the rest-space position of each posed vertex, (..., V, 3).

    Each vertex's blended transform A_i v + b_i is inverted on its own (Eq. 3 of SoftSMPL), so
    unskin(skin(v)) = v wherever A_i is invertible. Soft-tissue offsets are then
    unskin(...) - rest_vertices(body, beta, theta).
    """
    a_v, b_v = vertex_transforms(body, beta, theta, trans)
    return jnp.einsum("...vij,...vj->...vi", inverse3(a_v), vertices - b_v)


def offsets_from_mesh(body: Body, beta, theta, trans, vertices):
    """Delta = W^-1(S, theta) - T - Bs(beta) - Bp(theta), (..., V, 3) (SoftSMPL Eq. 3)."""
    return unskin(body, beta, theta, trans, vertices) - rest_vertices(body, beta, theta)
