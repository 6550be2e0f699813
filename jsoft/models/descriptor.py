"""The motion descriptor gamma (SoftSMPL Section 5): pose, its time derivatives, and root motion.

gamma_t = {theta_bar_t, d theta_bar/dt, d2 theta_bar/dt2, dX/dt, d2X/dt2, root spin, root up}, where
theta_bar = E_pose(theta) is the deshaped pose and X the root position in world space. Root velocity
and acceleration are expressed in the heading frame (world axes rotated about +Y by the root's yaw), so
running north and running east give the same descriptor. We add two small terms the paper leaves
implicit: the root's angular velocity (in the root frame) and the world up vector seen from the root,
because turning and leaning move soft tissue even when theta_bar does not change.

Derivatives are central differences with the true time step dt = 1 / fps (one-sided at the ends); with
`raw_theta=True` the pose part is the raw pose feature instead of theta_bar (the paper's ablation).
"""
from __future__ import annotations

import jax.numpy as jnp

from jsoft.body.rotations import aa_to_matrix, axis_rotation, matrix_to_aa
from jsoft.models import pose_ae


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
        spin = jnp.zeros(rot.shape[:-2])
    else:
        spin = 0.5 * (jnp.concatenate([w[..., :1, :], w], -2) + jnp.concatenate([w, w[..., -1:, :]], -2))
    up = jnp.swapaxes(rot, -1, -2)[..., :, 1]  # R^T e_y
    return jnp.concatenate([vel_h, acc_h, spin, up], -1)


def descriptor(pose_params, theta, trans, fps: float, *, raw_theta: bool = False,
               config: pose_ae.PoseAEConfig = pose_ae.PoseAEConfig()):
    """gamma (..., T, D) for theta (..., T, K, 3), trans (..., T, 3) at fps frames per second.

    D = 3 * L + 12 with L the pose latent size (or the raw pose-feature size with raw_theta).
    """
    if raw_theta:
        pose = pose_ae.pose_input(theta)
    else:
        pose = pose_ae.encode_pose(pose_params, theta, config)
    vel = time_derivative(pose, fps)
    acc = time_derivative(vel, fps)
    return jnp.concatenate([pose, vel, acc, root_motion(theta, trans, fps)], -1)
