"""A tiny synthetic articulated body for tests and quick experiments (no assets needed).

A closed, left-right symmetric "mannequin" surface (a UV sphere stretched into a torso-with-limbs
shape) with a 7-joint tree (pelvis, spine, head, two hips, two knees), smooth skinning weights from
distances to bones, random smooth shape directions and, optionally, pose correctives.
"""
from __future__ import annotations

import numpy as np

from jsoft.body.model import Body, make_meta

TOY_JOINTS = ("pelvis", "spine", "head", "left_hip", "left_knee", "right_hip", "right_knee")
TOY_PARENTS = (-1, 0, 1, 0, 3, 0, 5)
TOY_MIRROR_JOINTS = (0, 1, 2, 5, 6, 3, 4)


def _uv_sphere(n_lat: int, n_lon: int):
    """Closed UV sphere: vertices (V, 3) and outward counter-clockwise faces (F, 3)."""
    verts = [[0.0, 1.0, 0.0]]
    for i in range(1, n_lat):
        phi = np.pi * i / n_lat
        for j in range(n_lon):
            lam = 2 * np.pi * j / n_lon
            verts.append([np.sin(phi) * np.sin(lam), np.cos(phi), np.sin(phi) * np.cos(lam)])
    verts.append([0.0, -1.0, 0.0])
    verts = np.asarray(verts)
    faces = []
    ring = lambda i, j: 1 + (i - 1) * n_lon + (j % n_lon)  # noqa: E731
    for j in range(n_lon):
        faces.append([0, ring(1, j), ring(1, j + 1)])
    for i in range(1, n_lat - 1):
        for j in range(n_lon):
            a, b, c, d = ring(i, j), ring(i, j + 1), ring(i + 1, j), ring(i + 1, j + 1)
            faces += [[a, c, b], [b, c, d]]
    last = len(verts) - 1
    for j in range(n_lon):
        faces.append([last, ring(n_lat - 1, j + 1), ring(n_lat - 1, j)])
    return verts, np.asarray(faces, np.int32)


def toy_body(seed: int = 0, n_lat: int = 16, n_lon: int = 16, num_betas: int = 4, pose_correctives: bool = False) -> Body:
    """A small symmetric test body, about n_lat * n_lon vertices, metres, Y up, +Z forward."""
    rng = np.random.default_rng(seed)
    unit, faces = _uv_sphere(n_lat, n_lon)
    # Stretch into a 1.0 m tall, 0.4 m wide, 0.25 m deep body standing on y = 0.
    template = unit * np.array([0.2, 0.5, 0.125]) + np.array([0.0, 0.5, 0.0])
    joints = np.array([
        [0.0, 0.55, 0.0], [0.0, 0.75, 0.0], [0.0, 0.92, 0.0],
        [0.08, 0.5, 0.0], [0.09, 0.25, 0.0], [-0.08, 0.5, 0.0], [-0.09, 0.25, 0.0],
    ])
    # Weights: softmax of negative distance to each joint's bone (joint -> first child, or a stub).
    child = {0: 1, 1: 2, 3: 4, 5: 6}
    ends = np.array([joints[child[j]] if j in child else joints[j] + np.array([0, 0.1 if j == 2 else -0.2, 0]) for j in range(7)])
    d = np.zeros((len(template), 7))
    for j in range(7):
        a, b = joints[j], ends[j]
        t = np.clip(((template - a) @ (b - a)) / np.dot(b - a, b - a), 0, 1)
        d[:, j] = np.linalg.norm(template - (a + t[:, None] * (b - a)), axis=1)
    w = np.exp(-(d - d.min(1, keepdims=True)) / 0.03)
    weights = (w / w.sum(1, keepdims=True)).astype(np.float32)
    # Mirror map: vertex with x -> -x (the sphere's longitude grid is symmetric about lon = 0 and pi).
    mirror = np.array([np.argmin(np.linalg.norm(template - v * np.array([-1, 1, 1]), axis=1)) for v in template], np.int32)
    # Smooth, left-right symmetric shape directions: low-order polynomials of the unit sphere coordinates.
    basis = np.stack([unit[:, 1], unit[:, 0] ** 2, unit[:, 2], unit[:, 1] ** 2, unit[:, 2] * unit[:, 1], unit[:, 0] ** 2 * unit[:, 1]], 1)
    coef = rng.normal(size=(basis.shape[1], 3, num_betas)) * 0.02
    coef[:, 0, :] = 0.0  # x-displacement would break symmetry unless odd in x; keep shapes symmetric
    shapedirs = np.einsum("vp,pcb->vcb", basis, coef)
    shapedirs[:, 0, :] = unit[:, 0:1] * rng.normal(size=num_betas) * 0.02
    # Joints move with shape through a fixed regressor: the mean of each joint's nearest vertices.
    reg = np.zeros((7, len(template)))
    for j in range(7):
        near = np.argsort(np.linalg.norm(template - joints[j], axis=1))[:8]
        reg[j, near] = 1.0 / 8
    j_template = joints + (reg @ template - reg @ template)  # keep the designed joint positions
    j_shapedirs = np.einsum("kv,vcb->kcb", reg, shapedirs)
    k = len(TOY_PARENTS)
    posedirs = np.zeros((len(template), 3, 9 * (k - 1)))
    if pose_correctives:
        posedirs = rng.normal(size=posedirs.shape) * 0.002
    return Body(
        template=template.astype(np.float32), faces=faces, shapedirs=shapedirs.astype(np.float32),
        posedirs=posedirs.astype(np.float32), j_template=j_template.astype(np.float32),
        j_shapedirs=j_shapedirs.astype(np.float32), weights=weights, mirror_vertices=mirror,
        mirror_joints=np.asarray(TOY_MIRROR_JOINTS, np.int32), tpose=None, parents=TOY_PARENTS,
        joint_names=TOY_JOINTS,
        meta=make_meta({"name": "toy", "units": "m", "up": "+y", "forward": "+z", "zero_posedirs": not pose_correctives}),
    )
