"""Left-right mirroring of pose sequences (data augmentation), through the body's x = 0 plane.

With M = diag(-1, 1, 1), a mirrored pose has every joint take the reflected rotation of its mirror
joint, R'_j = M R_m(j) M. Because theta are rotations in world-aligned rest frames (the SMPL
convention) the reflection acts on each local rotation alone: for axis-angle, M R(a) M = R(-M a), i.e.
(x, y, z) -> (x, -y, -z). The root translation is reflected so that the posed pelvis J0 + trans lands
on M (J0 + trans): trans' = M trans + (M J0 - J0), which is x -> -x for a body whose pelvis sits on
the plane (J0.x = 0). On a symmetric body, skinning the mirrored pose gives the mirrored mesh:
skin(mirror(theta, trans))[i] = M skin(theta, trans)[mirror_vertices[i]].
"""
from __future__ import annotations

import numpy as np

from jsoft.body.model import mirror_joint_map

_FLIP_AA = np.array([1.0, -1.0, -1.0])
_FLIP_X = np.array([-1.0, 1.0, 1.0])


def _joint_map(body, mirror_joints):
    if mirror_joints is not None:
        return np.asarray(mirror_joints, np.int64)
    if body is not None and getattr(body, "mirror_joints", None) is not None:
        return np.asarray(body.mirror_joints, np.int64)
    if body is not None:
        return mirror_joint_map(body.joint_names).astype(np.int64)
    raise ValueError("mirror needs a body (with mirror_joints or joint names) or an explicit mirror_joints map")


def mirror(theta, trans, body=None, beta=None, *, mirror_joints=None, pelvis=None):
    """Mirror a pose sequence left-right.

    theta (..., K, 3) axis-angle local rotations, trans (..., 3) or None.
    body: gives mirror_joints (or joint names to derive them) and the pelvis J0 at shape beta
      (default: mean shape); mirror_joints / pelvis (3,) override those.
    Returns (theta', trans'); mirroring twice gives back the input.
    """
    perm = _joint_map(body, mirror_joints)
    theta = np.asarray(theta)
    if not np.array_equal(perm[perm], np.arange(len(perm))):
        raise ValueError("mirror_joints must be an involution (the mirror of a joint's mirror is itself)")
    theta_m = (theta[..., perm, :] * _FLIP_AA).astype(theta.dtype)
    if trans is None:
        return theta_m, None
    trans = np.asarray(trans)
    if pelvis is None and body is not None:
        from jsoft.body.lbs import joints

        b = np.zeros(body.num_betas, np.float32) if beta is None else np.asarray(beta, np.float32)
        pelvis = np.asarray(joints(body, b)[0], np.float64)
    j0 = np.zeros(3) if pelvis is None else np.asarray(pelvis, np.float64)
    trans_m = (trans * _FLIP_X + (j0 * _FLIP_X - j0)).astype(trans.dtype)
    return theta_m, trans_m
