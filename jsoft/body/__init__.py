"""Parametric body models: the `Body` pytree, rotations, skinning and its inverse, model files."""
from jsoft.body import rotations
from jsoft.body.geometry import face_normals, stature, vertex_normals, volume
from jsoft.body.io import load, save, validate
from jsoft.body.lbs import (
    forward_kinematics,
    joint_transforms,
    joints,
    offsets_from_mesh,
    pose_blend,
    pose_feature,
    rest_vertices,
    shaped,
    skin,
    unskin,
    vertex_transforms,
)
from jsoft.body.model import Body, kinematic_levels, make_meta
from jsoft.body.default import default  # noqa: E402  (after io: default.py reads files with it)


__all__ = [
    "Body", "default", "load", "save", "validate", "skin", "unskin", "shaped", "joints", "pose_feature",
    "pose_blend", "rest_vertices", "forward_kinematics", "joint_transforms", "vertex_transforms",
    "offsets_from_mesh", "face_normals", "vertex_normals", "volume", "stature", "kinematic_levels",
    "make_meta", "rotations",
]
