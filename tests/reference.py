"""Independent NumPy reference implementations used by the tests (joint-by-joint, 4x4 matrices)."""
import numpy as np


def rodrigues(aa):
    aa = np.asarray(aa, np.float64)
    t = np.linalg.norm(aa)
    if t < 1e-12:
        return np.eye(3)
    k = aa / t
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(t) * kx + (1 - np.cos(t)) * kx @ kx


def lbs_reference(template, shapedirs, posedirs, j_regressor_or_joints, parents, weights, beta, theta, trans):
    """Textbook SMPL: shape, joints, pose correctives, recursive 4x4 chain, blend, translate."""
    v = template + shapedirs @ beta
    if j_regressor_or_joints.ndim == 2 and j_regressor_or_joints.shape[1] == len(template):
        joints = j_regressor_or_joints @ v
    else:
        joints = j_regressor_or_joints
    rots = [rodrigues(t) for t in theta]
    feat = np.concatenate([(r - np.eye(3)).ravel() for r in rots[1:]])
    v = v + posedirs @ feat
    world = []
    for j, p in enumerate(parents):
        local = np.eye(4)
        local[:3, :3] = rots[j]
        local[:3, 3] = joints[j] - (joints[p] if p >= 0 else 0)
        world.append(local if p < 0 else world[p] @ local)
    skinning = []
    for j in range(len(parents)):
        m = world[j].copy()
        m[:3, 3] -= m[:3, :3] @ joints[j]
        skinning.append(m)
    skinning = np.stack(skinning)
    blended = np.einsum("vk,kij->vij", weights, skinning)
    vh = np.concatenate([v, np.ones((len(v), 1))], 1)
    return np.einsum("vij,vj->vi", blended, vh)[:, :3] + trans
