"""The CMU-MB rig of the MPFB2 assets: joint rule as linear maps of the base mesh, skinning weights, and
the rest-to-T-pose rotations from Blender's bone frames into our world-aligned joint frames."""
from __future__ import annotations

import numpy as np

from jsoft.body import hostmath

# CMU BVH joint order (parents before children), as in every CMU-MB BVH file.
CMU_JOINTS = (
    "Hips", "LHipJoint", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase",
    "RHipJoint", "RightUpLeg", "RightLeg", "RightFoot", "RightToeBase",
    "LowerBack", "Spine", "Spine1", "Neck", "Neck1", "Head",
    "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand", "LeftFingerBase", "LeftHandIndex1", "LThumb",
    "RightShoulder", "RightArm", "RightForeArm", "RightHand", "RightFingerBase", "RightHandIndex1", "RThumb",
)
# The rig file names two bones differently from CMU BVH.
RIG_NAMES = {"LeftHandIndex1": "LeftHandFinger1", "RightHandIndex1": "RightHandFinger1"}
# Blender's frame is Z up: a point (x, y, z) of ours (Y up, +Z forward) is (x, -z, y) there.
TO_BLENDER = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def rig_matrices(rig: dict, groups: dict[str, np.ndarray], n_vertices: int):
    """Joint rule of the CMU-MB rig as linear maps of the base-mesh vertices.

    Returns (heads (K, N), tails (K, N), parents (K,)): each row averages the vertices its bone end
    names (CUBE: the 8 corners of a helper cube, MEAN: listed vertices, VERTEX: one vertex).
    """
    def row(end: dict) -> np.ndarray:
        r = np.zeros(n_vertices)
        kind = end.get("strategy")
        if kind == "CUBE":
            ids = groups[end["cube_name"]]
        elif kind == "MEAN":
            ids = np.asarray(end["vertex_indices"])
        elif kind == "VERTEX":
            ids = np.asarray([end["vertex_index"]])
        else:
            raise ValueError(f"unknown bone-end strategy {kind!r}")
        r[ids] = 1.0 / len(ids)
        return r

    to_cmu = {v: k for k, v in RIG_NAMES.items()}
    heads, tails, parents = [], [], []
    for name in CMU_JOINTS:
        bone = rig[RIG_NAMES.get(name, name)]
        heads.append(row(bone["head"]))
        tails.append(row(bone["tail"]))
        parent = bone.get("parent") or ""
        parents.append(-1 if parent == "" else CMU_JOINTS.index(to_cmu.get(parent, parent)))
    return np.asarray(heads), np.asarray(tails), np.asarray(parents)


def skin_weights(weights_json: dict, n_vertices: int) -> np.ndarray:
    """(N, K) rig skinning weights of the base-mesh vertices, in CMU joint order."""
    w = np.zeros((n_vertices, len(CMU_JOINTS)))
    table = weights_json["weights"]
    for k, name in enumerate(CMU_JOINTS):
        pairs = np.asarray(table[RIG_NAMES.get(name, name)], np.float64).reshape(-1, 2)
        w[pairs[:, 0].astype(np.int64), k] = pairs[:, 1]
    return w


def _matrix_to_axis_angle(r: np.ndarray) -> np.ndarray:
    v = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])  # 2 sin(t) axis
    angle = np.arctan2(0.5 * np.linalg.norm(v), 0.5 * (np.trace(r) - 1.0))
    if np.linalg.norm(v) > 1e-9:
        return v / np.linalg.norm(v) * angle
    if angle < 1.0:
        return np.zeros(3)
    # A half turn: the axis is the column of (R + I) / 2 = a a^T with the largest norm.
    m = 0.5 * (r + np.eye(3))
    a = m[:, np.argmax(np.diag(m))]
    return a / np.linalg.norm(a) * np.pi


def bone_rest_matrix(head: np.ndarray, tail: np.ndarray, roll: float) -> np.ndarray:
    """Blender's rest orientation of a bone (3, 3), in Blender's Z-up frame.

    The bone's Y axis points head -> tail: the smallest rotation taking +Y there, then the roll
    about the bone's own Y axis.
    """
    y = (tail - head) / np.linalg.norm(tail - head)
    axis = np.cross([0.0, 1.0, 0.0], y)
    s, c = np.linalg.norm(axis), y[1]
    if s < 1e-9:
        align = np.eye(3) if c > 0 else np.diag([-1.0, -1.0, 1.0])  # Blender's choice for -Y: 180 deg about Z
    else:
        align = hostmath.rodrigues(axis / s * np.arctan2(s, c))
    return align @ hostmath.rodrigues(np.array([0.0, roll, 0.0]))


def euler_xyz(angles) -> np.ndarray:
    """Blender's XYZ Euler rotation R = Rz @ Ry @ Rx (3, 3), angles in radians."""
    ax, ay, az = angles
    rx = hostmath.rodrigues(np.array([ax, 0.0, 0.0]))
    ry = hostmath.rodrigues(np.array([0.0, ay, 0.0]))
    rz = hostmath.rodrigues(np.array([0.0, 0.0, az]))
    return rz @ ry @ rx


def tpose_rotations(rig: dict, pose: dict, heads: np.ndarray, tails: np.ndarray) -> np.ndarray:
    """Per-joint local axis-angle rotations (K, 3) that take the rest A-pose to the rig's T-pose.

    A Blender pose rotation R_b acts in its bone's rest frame B (rest matrix, roll included); the same
    motion in a world-aligned joint frame (our convention, as SMPL's theta) is B R_b B^T, and then
    changed from Blender's Z-up axes to ours. heads, tails (K, 3) in metres of our frame.
    """
    rot = pose.get("bone_rotations", {})
    out = np.zeros((len(CMU_JOINTS), 3))
    for k, name in enumerate(CMU_JOINTS):
        mh = RIG_NAMES.get(name, name)
        if mh not in rot:
            continue
        b = bone_rest_matrix(TO_BLENDER @ heads[k], TO_BLENDER @ tails[k], float(rig[mh].get("roll", 0.0)))
        world_blender = b @ euler_xyz(rot[mh]) @ b.T
        out[k] = _matrix_to_axis_angle(TO_BLENDER.T @ world_blender @ TO_BLENDER)
    return out
