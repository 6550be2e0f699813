"""The multi-modal pose autoencoder that "deshapes" poses (SoftSMPL Section 5.1).

Two encoders and one decoder share a small latent space (10 in the paper):
    E_pose: joint rotations theta -> z,   E_mesh: skinned mesh M(theta, 0) -> z,   D_mesh: z -> mesh,
trained with  L = ||M - D_mesh(E_mesh(M))|| + ||M - D_mesh(E_pose(theta))||,  M = M(theta, 0) the body
skinned at mean shape with the root rotation and translation removed. The mesh branch weights poses by
how many vertices they move (raising an arm counts more than bending a wrist), and the small latent
keeps the overall pose while dropping subject-specific articulation. theta_bar = E_pose(theta) is the
pose part of the motion descriptor.

Meshes enter and leave the networks as coefficients in an orthonormal PCA basis of M(theta, 0) over the
training poses. Because the basis is orthonormal, the squared vertex error equals the squared
coefficient error plus a constant (the part outside the basis), so training in coefficient space
optimises exactly the vertex loss at a fraction of the cost (V * 3 ~ 10k inputs become ~128).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jsoft import nn
from jsoft.body import Body, skin
from jsoft.body.lbs import pose_feature
from jsoft.body.rotations import aa_to_matrix


ACTIVATION = "elu"  # fixed, so the params alone define the forward pass (no config at apply time)


class PoseAEConfig(NamedTuple):
    """Sizes of the pose autoencoder, used by `init` only: the forward pass reads them from the param shapes."""

    latent: int = 10
    hidden: int = 256
    residual_units: int = 2
    mesh_pcs: int = 128


def root_free(theta):
    """theta (..., K, 3) with the root rotation zeroed: the descriptor carries root motion separately."""
    return theta.at[..., 0, :].set(0.0)


def pose_input(theta):
    """Network input for E_pose: ravel(R_j - I) of the non-root joints, (..., K, 3) -> (..., 9(K-1)).

    Rotation matrices rather than axis-angle: continuous everywhere (no wrap at pi) and linear in small
    rotations.
    """
    return pose_feature(aa_to_matrix(theta))


def mesh_at_mean_shape(body: Body, theta):
    """M(theta, 0): (..., K, 3) -> (..., V, 3), root rotation and translation removed."""
    zeros_beta = jnp.zeros(body.num_betas, body.template.dtype)
    return skin(body, zeros_beta, root_free(theta), jnp.zeros(theta.shape[:-2] + (3,), theta.dtype))


def fit_mesh_basis(meshes, n: int):
    """Orthonormal PCA basis of meshes (N, V, 3): {"mean": (V*3,), "basis": (V*3, n)} (NumPy, float64 SVD)."""
    x = np.asarray(meshes, np.float64).reshape(len(meshes), -1)
    mean = x.mean(0)
    _, _, vt = np.linalg.svd(x - mean, full_matrices=False)
    n = min(n, vt.shape[0])
    return {"mean": jnp.asarray(mean, jnp.float32), "basis": jnp.asarray(vt[:n].T, jnp.float32)}


def to_coefficients(params, meshes):
    """(..., V, 3) -> (..., P) coordinates in the mesh basis."""
    flat = meshes.reshape(meshes.shape[:-2] + (-1,))
    return (flat - params["mesh_basis"]["mean"]) @ params["mesh_basis"]["basis"]


def from_coefficients(params, coef):
    """(..., P) -> (..., V, 3)."""
    flat = coef @ params["mesh_basis"]["basis"].T + params["mesh_basis"]["mean"]
    return flat.reshape(coef.shape[:-1] + (-1, 3))


def _init_mlp(key, d_in, d_out, config: PoseAEConfig):
    k1, k2, k3 = jax.random.split(key, 3)
    return {"inp": nn.init_dense(k1, d_in, config.hidden),
            "res": nn.init_residual_stack(k2, config.residual_units, config.hidden),
            "out": nn.init_dense(k3, config.hidden, d_out)}


def _apply_mlp(params, x):
    act = nn.activation(ACTIVATION)
    h = nn.apply_residual_stack(params["res"], nn.apply_dense(params["inp"], x), nn.ResidualConfig(ACTIVATION))
    return nn.apply_dense(params["out"], act(h))


def latent_size(params) -> int:
    """The latent size L of theta_bar."""
    return params["e_pose"]["out"]["w"].shape[-1]


def num_joints(params) -> int:
    """K of the poses the encoder reads (pose_input has 9 (K - 1) entries)."""
    return params["pose_norm"]["mean"].shape[-1] // 9 + 1


def init(key, config: PoseAEConfig, body: Body, train_theta) -> dict:
    """Params for poses like train_theta (N, K, 3): input normalisation and mesh basis from that data."""
    train_theta = jnp.asarray(train_theta, jnp.float32)
    feat = np.asarray(pose_input(train_theta))
    meshes = np.asarray(jax.jit(lambda t: mesh_at_mean_shape(body, t))(train_theta))
    basis = fit_mesh_basis(meshes, config.mesh_pcs)
    coef = (meshes.reshape(len(meshes), -1) - np.asarray(basis["mean"])) @ np.asarray(basis["basis"])
    d_feat, p = feat.shape[-1], basis["basis"].shape[1]
    kp, km, kd = jax.random.split(key, 3)
    return {
        # A floor on the scale (0.05 ~ 3 degrees) keeps nearly-constant, jittery joints (fingers, toes)
        # from being blown up to unit variance, which would make theta_bar rough in time.
        "pose_norm": {"mean": jnp.asarray(feat.mean(0)), "std": jnp.asarray(np.maximum(feat.std(0), 0.05))},
        "coef_scale": jnp.asarray(coef.std(0) + 1e-6, jnp.float32),
        "mesh_basis": basis,
        "e_pose": _init_mlp(kp, d_feat, config.latent, config),
        "e_mesh": _init_mlp(km, p, config.latent, config),
        "d_mesh": _init_mlp(kd, config.latent, p, config),
    }


def encode_pose_feature(params, feat):
    """E_pose on precomputed pose_input features (..., 9(K-1)) -> (..., latent)."""
    x = (feat - params["pose_norm"]["mean"]) / params["pose_norm"]["std"]
    return _apply_mlp(params["e_pose"], x)


def encode_pose(params, theta):
    """theta_bar = E_pose(theta): (..., K, 3) -> (..., latent). The root rotation is ignored."""
    return encode_pose_feature(params, pose_input(theta))


def encode_coef(params, coef):
    """E_mesh on mesh-basis coefficients (..., P) -> (..., latent)."""
    return _apply_mlp(params["e_mesh"], coef / params["coef_scale"])


def encode_mesh(params, meshes):
    """E_mesh: M(theta, 0) (..., V, 3) -> (..., latent)."""
    return encode_coef(params, to_coefficients(params, meshes))


def decode_coef(params, z):
    """D_mesh to mesh-basis coefficients: (..., latent) -> (..., P)."""
    return _apply_mlp(params["d_mesh"], z) * params["coef_scale"]


def decode_mesh(params, z):
    """D_mesh: (..., latent) -> (..., V, 3), the normalised ("deshaped") pose's mesh at mean shape."""
    return from_coefficients(params, decode_coef(params, z))


def loss(params, batch, key=None):
    """Sum of the two reconstruction terms, each a mean squared vertex error in cm^2.

    batch: {"feat": (N, 9(K-1)), "coef": (N, P)}. The squared error in the orthonormal basis equals
    the squared vertex error up to the constant out-of-basis part; dividing by V gives a per-vertex
    mean (10^4 turns m^2 into cm^2 so the loss is O(1)).
    """
    v = params["mesh_basis"]["mean"].shape[0] // 3
    coef = batch["coef"]
    via_mesh = decode_coef(params, encode_coef(params, coef))
    via_pose = decode_coef(params, encode_pose_feature(params, batch["feat"]))
    mesh_term = 1e4 * jnp.mean(jnp.sum((via_mesh - coef) ** 2, -1)) / v
    pose_term = 1e4 * jnp.mean(jnp.sum((via_pose - coef) ** 2, -1)) / v
    return mesh_term + pose_term, {"mesh": mesh_term, "pose": pose_term}


def mesh_error_mm(params, body: Body, theta):
    """Mean per-vertex distance (mm) between M(theta, 0) and D_mesh(E_pose(theta)), over (N, K, 3) poses."""
    truth = mesh_at_mean_shape(body, theta)
    rec = decode_mesh(params, encode_pose(params, theta))
    return 1000.0 * jnp.mean(jnp.linalg.norm(rec - truth, axis=-1))
