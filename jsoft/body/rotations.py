"""Rotation conversions: axis-angle, rotation matrices, Euler angles, and the 6D representation.

All functions are pure jax.numpy, batched over leading dimensions, and safe under jit / vmap / grad.
Axis-angle vectors are (..., 3) with the angle (radians) as the norm; matrices are (..., 3, 3) and act
on column vectors (x' = R x).
"""
from __future__ import annotations

import jax.numpy as jnp

_EPS = 1e-8


def skew(v):
    """(..., 3) -> (..., 3, 3) cross-product matrix [v]_x."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack([jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2)


def aa_to_matrix(aa):
    """Rodrigues' formula, (..., 3) -> (..., 3, 3).

    The coefficients sin(t)/t and (1 - cos t)/t^2 switch to their Taylor series near t = 0, so the
    value is exact there and the gradient stays finite (a plain division by |aa| gives NaN gradients).
    """
    t2 = jnp.sum(aa * aa, axis=-1)
    small = t2 < 1e-6
    t2s = jnp.where(small, 1.0, t2)
    t = jnp.sqrt(t2s)
    a = jnp.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, jnp.sin(t) / t)
    b = jnp.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - jnp.cos(t)) / t2s)
    k = skew(aa)
    eye = jnp.eye(3, dtype=aa.dtype)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def matrix_to_aa(r):
    """(..., 3, 3) -> (..., 3) axis-angle with angle in [0, pi].

    Uses the quaternion route (Shepperd's choice of the largest component), which stays accurate near
    pi where the skew-part formula loses the axis.
    """
    return quat_to_aa(matrix_to_quat(r))


def matrix_to_quat(r):
    """(..., 3, 3) -> (..., 4) unit quaternion (w, x, y, z) with w >= 0."""
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    tr = m00 + m11 + m22
    # Four candidate formulas, each well conditioned when its component is the largest.
    cands = jnp.stack(
        [
            jnp.stack([1 + tr, r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1),
            jnp.stack([r[..., 2, 1] - r[..., 1, 2], 1 + m00 - m11 - m22, r[..., 0, 1] + r[..., 1, 0], r[..., 0, 2] + r[..., 2, 0]], -1),
            jnp.stack([r[..., 0, 2] - r[..., 2, 0], r[..., 0, 1] + r[..., 1, 0], 1 - m00 + m11 - m22, r[..., 1, 2] + r[..., 2, 1]], -1),
            jnp.stack([r[..., 1, 0] - r[..., 0, 1], r[..., 0, 2] + r[..., 2, 0], r[..., 1, 2] + r[..., 2, 1], 1 - m00 - m11 + m22], -1),
        ],
        -2,
    )
    diag = jnp.stack([tr, m00, m11, m22], -1)
    best = jnp.argmax(diag, axis=-1)
    q = jnp.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    return jnp.where(q[..., :1] < 0, -q, q)


def quat_to_aa(q):
    """(..., 4) quaternion (w, x, y, z) -> (..., 3) axis-angle, angle in [0, pi]."""
    q = jnp.where(q[..., :1] < 0, -q, q)
    w = q[..., 0]
    v = q[..., 1:]
    s2 = jnp.sum(v * v, axis=-1)
    small = s2 < 1e-12
    s = jnp.sqrt(jnp.where(small, 1.0, s2))
    angle = 2.0 * jnp.arctan2(s, w)
    # Near the identity angle/s -> 2/w (Taylor), which keeps the gradient finite.
    scale = jnp.where(small, 2.0 / jnp.maximum(w, _EPS), angle / s)
    return v * scale[..., None]


def aa_to_quat(aa):
    """(..., 3) axis-angle -> (..., 4) quaternion (w, x, y, z)."""
    t2 = jnp.sum(aa * aa, axis=-1)
    small = t2 < 1e-8
    t = jnp.sqrt(jnp.where(small, 1.0, t2))
    half_sinc = jnp.where(small, 0.5 - t2 / 48.0, jnp.sin(0.5 * t) / t)
    w = jnp.where(small, 1.0 - t2 / 8.0, jnp.cos(0.5 * t))
    return jnp.concatenate([w[..., None], aa * half_sinc[..., None]], -1)


def quat_to_matrix(q):
    """(..., 4) quaternion (w, x, y, z), any norm -> (..., 3, 3)."""
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def quat_slerp(q0, q1, t):
    """Spherical interpolation of unit quaternions (..., 4) at fraction t (...,), shortest path."""
    dot = jnp.sum(q0 * q1, axis=-1)
    q1 = jnp.where(dot[..., None] < 0, -q1, q1)
    dot = jnp.abs(dot)
    close = dot > 0.9995
    omega = jnp.arccos(jnp.clip(dot, -1.0, 1.0))
    so = jnp.sin(jnp.where(close, 1.0, omega))
    a = jnp.where(close, 1.0 - t, jnp.sin((1.0 - t) * omega) / so)
    b = jnp.where(close, t, jnp.sin(t * omega) / so)
    q = a[..., None] * q0 + b[..., None] * q1
    return q / jnp.linalg.norm(q, axis=-1, keepdims=True)


def axis_rotation(axis: str, angle):
    """Elementary rotation about 'X', 'Y' or 'Z' by angle (...,) radians -> (..., 3, 3)."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    o, i = jnp.zeros_like(angle), jnp.ones_like(angle)
    if axis == "X":
        rows = [[i, o, o], [o, c, -s], [o, s, c]]
    elif axis == "Y":
        rows = [[c, o, s], [o, i, o], [-s, o, c]]
    elif axis == "Z":
        rows = [[c, -s, o], [s, c, o], [o, o, i]]
    else:
        raise ValueError(f"unknown rotation axis {axis!r} (expected X, Y or Z)")
    return jnp.stack([jnp.stack(r, -1) for r in rows], -2)


EULER_ORDERS = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")


def euler_to_matrix(angles, order: str = "XYZ"):
    """Intrinsic Euler angles (..., 3) in radians -> (..., 3, 3), R = R_order[0] @ R_order[1] @ R_order[2].

    angles[..., i] is the angle about axis order[i]. This is the BVH convention: channels listed as
    "Zrotation Yrotation Xrotation" give order "ZYX", R = Rz Ry Rx. (MakeHuman's pose files use
    R = Rz Ry Rx for angles stored as X, Y, Z: call with the angles reordered to (z, y, x) and "ZYX".)
    """
    order = order.upper()
    if order not in EULER_ORDERS:
        raise ValueError(f"unknown Euler order {order!r} (expected one of {', '.join(EULER_ORDERS)})")
    r = axis_rotation(order[0], angles[..., 0])
    r = r @ axis_rotation(order[1], angles[..., 1])
    return r @ axis_rotation(order[2], angles[..., 2])


def matrix_to_euler(r, order: str = "XYZ"):
    """Inverse of `euler_to_matrix`: (..., 3, 3) -> (..., 3) angles for axes order[0], order[1], order[2].

    The middle angle is in [-pi/2, pi/2]; at gimbal lock the split between the outer two is arbitrary.
    """
    order = order.upper()
    if order not in EULER_ORDERS:
        raise ValueError(f"unknown Euler order {order!r} (expected one of {', '.join(EULER_ORDERS)})")
    i, j, k = ("XYZ".index(a) for a in order)
    # Sign of the permutation (i, j, k): +1 for cyclic orders (XYZ, YZX, ZXY).
    sign = 1.0 if (j - i) % 3 == 1 else -1.0
    mid = jnp.arcsin(jnp.clip(sign * r[..., i, k], -1.0, 1.0))
    first = jnp.arctan2(-sign * r[..., j, k], r[..., k, k])
    last = jnp.arctan2(-sign * r[..., i, j], r[..., i, i])
    return jnp.stack([first, mid, last], -1)


def matrix_to_6d(r):
    """(..., 3, 3) -> (..., 6): the first two columns (Zhou et al. 2019), a continuous representation."""
    return jnp.concatenate([r[..., :, 0], r[..., :, 1]], -1)


def sixd_to_matrix(d6):
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt on the two stored columns."""
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = a1 / jnp.linalg.norm(a1, axis=-1, keepdims=True)
    a2 = a2 - jnp.sum(b1 * a2, -1, keepdims=True) * b1
    b2 = a2 / jnp.linalg.norm(a2, axis=-1, keepdims=True)
    b3 = jnp.cross(b1, b2)
    return jnp.stack([b1, b2, b3], -1)


def geodesic_angle(r1, r2):
    """Angle (radians) of r1^T r2, (..., 3, 3) x2 -> (...,)."""
    tr = jnp.einsum("...ij,...ij->...", r1, r2)
    return jnp.arccos(jnp.clip((tr - 1.0) / 2.0, -1.0, 1.0))
