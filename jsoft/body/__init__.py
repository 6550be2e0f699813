"""Parametric body models: the `Body` pytree, rotations, skinning and its inverse, model files.

Submodules imported by name: `jsoft.body.regions` (anatomical regions painted from any rig, fatness and
breast scores), `jsoft.body.hostmath` (the float64 NumPy twins of `lbs` for host-side code) and
`jsoft.body.build` (how the embedded default body is made from the MakeHuman assets).
"""
from jsoft.body import rotations
from jsoft.body.default import default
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
from jsoft.body.model import Body, kinematic_levels, make_meta, with_expression

__all__ = [
    "Body", "default", "load", "save", "validate", "skin", "unskin", "shaped", "joints", "pose_feature",
    "pose_blend", "rest_vertices", "forward_kinematics", "joint_transforms", "vertex_transforms",
    "offsets_from_mesh", "face_normals", "vertex_normals", "volume", "stature", "kinematic_levels",
    "make_meta", "rotations", "with_expression",
]
