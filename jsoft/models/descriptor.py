"""The motion descriptor gamma (SoftSMPL Section 5): pose, its time derivatives, and root motion.

gamma_t = {theta_bar_t, d theta_bar/dt, d2 theta_bar/dt2, dX/dt, d2X/dt2, root spin, root up}, where
theta_bar = E_pose(theta) is the deshaped pose and X the root position in world space. Root velocity
and acceleration are expressed in the heading frame (world axes rotated about +Y by the root's yaw), so
running north and running east give the same descriptor. We add two small terms the paper leaves
implicit: the root's angular velocity (in the root frame) and the world up vector seen from the root,
because turning and leaning move soft tissue even when theta_bar does not change.

Derivatives are central differences with the true time step dt = 1 / fps (one-sided at the ends); with
`raw_theta=True` the pose part is the raw pose feature instead of theta_bar (the paper's ablation).
`causal_step` is the streaming form, which sees no future frame (see its docstring for how it differs).
"""
from __future__ import annotations

import jax.numpy as jnp

from jsoft.body.rotations import aa_to_matrix, axis_rotation, matrix_to_aa
from jsoft.models import pose_ae

ROOT_SIZE = 12  # root terms at the end of gamma: velocity, acceleration, spin, up (3 each)


def time_derivative(x, fps: float):
    """d/dt along axis -2 of x (..., T, D) by central differences (one-sided at both ends)."""
    dt = 1.0 / fps
    if x.shape[-2] < 2:
        return jnp.zeros_like(x)
    inner = (x[..., 2:, :] - x[..., :-2, :]) / (2 * dt)
    first = (x[..., 1:2, :] - x[..., :1, :]) / dt
    last = (x[..., -1:, :] - x[..., -2:-1, :]) / dt
    return jnp.concatenate([first, inner, last], axis=-2)


def heading(root_rot):
    """Yaw angle (...,) of root rotations (..., 3, 3): direction of the root's +Z projected on the floor."""
    fwd = root_rot[..., :, 2]
    return jnp.arctan2(fwd[..., 0], fwd[..., 2])


def root_motion(theta, trans, fps: float):
    """Heading-invariant root terms, theta (..., T, K, 3), trans (..., T, 3) metres -> (..., T, 12).

    [velocity (3), acceleration (3)] in the heading frame (m/s, m/s^2), angular velocity in the root
    frame (rad/s, 3), world up in the root frame (3).
    """
    rot = aa_to_matrix(theta[..., 0, :])  # (..., T, 3, 3)
    yaw = heading(rot)
    to_heading = jnp.swapaxes(axis_rotation("Y", yaw), -1, -2)  # world -> heading frame
    vel = time_derivative(trans, fps)
    acc = time_derivative(vel, fps)
    vel_h = jnp.einsum("...ij,...j->...i", to_heading, vel)
    acc_h = jnp.einsum("...ij,...j->...i", to_heading, acc)
    # Angular velocity from the relative rotation between neighbouring frames (central in time).
    rel = jnp.swapaxes(rot[..., :-1, :, :], -1, -2) @ rot[..., 1:, :, :]
    w = matrix_to_aa(rel) * fps  # (..., T-1, 3), root frame
    if w.shape[-2] == 0:
        spin = jnp.zeros(rot.shape[:-1])  # one frame: (..., 1, 3)
    else:
        spin = 0.5 * (jnp.concatenate([w[..., :1, :], w], -2) + jnp.concatenate([w, w[..., -1:, :]], -2))
    up = jnp.swapaxes(rot, -1, -2)[..., :, 1]  # R^T e_y
    return jnp.concatenate([vel_h, acc_h, spin, up], -1)


def descriptor(pose_params, theta, trans, fps: float, *, raw_theta: bool = False):
    """gamma (..., T, D) for theta (..., T, K, 3), trans (..., T, 3) at fps frames per second.

    D = 3 * L + 12 with L the pose latent size (or the raw pose-feature size with raw_theta).
    """
    if raw_theta:
        pose = pose_ae.pose_input(theta)
    else:
        pose = pose_ae.encode_pose(pose_params, theta)
    vel = time_derivative(pose, fps)
    acc = time_derivative(vel, fps)
    return jnp.concatenate([pose, vel, acc, root_motion(theta, trans, fps)], -1)


def pose_size(gamma_size: int) -> int:
    """L of a descriptor of size D = 3 L + 12."""
    return (gamma_size - ROOT_SIZE) // 3


def causal_init(pose_size: int, batch_shape=()) -> dict:
    """Carry of `causal_step` before a sequence's first frame: no frame seen yet."""
    bs = tuple(batch_shape)
    return {"seen": jnp.zeros(bs, jnp.int32), "pose": jnp.zeros(bs + (pose_size,)), "vel": jnp.zeros(bs + (pose_size,)),
            "root": jnp.zeros(bs + (2, 1, 3)), "trans": jnp.zeros(bs + (2, 3))}


def causal_step(pose_params, carry: dict, theta_t, trans_t, fps: float, *, raw_theta: bool = False):
    """(carry, theta_t (..., K, 3), trans_t (..., 3)) -> (carry, gamma_t (..., D)) from this and past frames only.

    Differs from `descriptor`, which needs the next frame, in the derivative terms; theta_bar and the up
    vector are the same at every frame. From the third frame on (t >= 2): every term equals the last frame
    of `descriptor` on the frames so far (backward differences), except the pose acceleration, which is
    the second backward difference (theta_bar_t - 2 theta_bar_{t-1} + theta_bar_{t-2}) / dt^2 (twice the
    offline last frame's). At t = 0 the derivatives are zero and at t = 1 the accelerations are: the frames
    before the first one are taken to repeat it (a body at rest), not read as zeros.
    """
    pose = pose_ae.pose_input(theta_t) if raw_theta else pose_ae.encode_pose(pose_params, theta_t)
    seen = carry["seen"]

    def known(n, x, fill, dims):
        """x where at least n frames were seen, else fill; x has `dims` axes after the batch ones."""
        return jnp.where(jnp.expand_dims(seen >= n, tuple(range(-dims, 0))), x, fill)

    vel = (pose - known(1, carry["pose"], pose, 1)) * fps
    acc = (vel - known(2, carry["vel"], vel, 1)) * fps
    root_t = theta_t[..., None, :1, :]  # (..., 1, 1, 3): the root only
    prev = known(1, carry["root"][..., 1:, :, :], root_t, 3)
    roots = jnp.concatenate([known(2, carry["root"][..., :1, :, :], prev, 3), prev, root_t], -3)
    prev = known(1, carry["trans"][..., 1:, :], trans_t[..., None, :], 2)
    trans = jnp.concatenate([known(2, carry["trans"][..., :1, :], prev, 2), prev, trans_t[..., None, :]], -2)
    root = root_motion(roots, trans, fps)[..., -1, :]
    root = jnp.concatenate([root[..., :3], known(2, root[..., 3:6], 0.0, 1), root[..., 6:]], -1)  # acceleration
    gamma = jnp.concatenate([pose, vel, acc, root], -1)
    seen = jnp.broadcast_to(jnp.minimum(seen + 1, 2), pose.shape[:-1])
    return {"seen": seen, "pose": pose, "vel": vel, "root": roots[..., 1:, :, :], "trans": trans[..., 1:, :]}, gamma
