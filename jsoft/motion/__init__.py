"""Motion input: BVH and AMASS readers, retargeting onto a body's rig, resampling by time, filtering, mirroring.

    clip = load_bvh("09_10.bvh")                                # BVHMotion, metres, Y up, 120 fps
    theta, trans, fps = retarget(clip, jsoft.body.default())    # (T, K, 3), (T, 3), 120.0
    theta, trans = resample(theta, trans, fps, 60)              # the pipeline's 60 fps
    theta_m, trans_m = mirror(theta, trans, body)               # left-right augmentation

Everything leaves this package in the pipeline's conventions (metres, Y up, +Z forward, the body's
axis-angle joint rotations); what was converted is recorded in each result's `meta`.
"""
from jsoft.motion.amass import (
    PELVIS_APPROX,
    SMPLMotion,
    amass_files,
    load_amass,
    load_amass_folder,
    to_smpl24,
    z_up_to_y_up,
)
from jsoft.motion.bvh import CMU_UNIT, BVHMotion, forward_kinematics, global_transforms, load_bvh
from jsoft.motion.mirror import mirror, mirror_joint_map
from jsoft.motion.resample import (
    PIPELINE_FPS,
    interpolate,
    lowpass,
    lowpass_rotations,
    resample,
    resample_times,
)
from jsoft.motion.retarget import Retargeted, is_synthetic_tpose, retarget, retarget_bvh, retarget_smpl


def load(path, **kwargs):
    """A BVH (`.bvh`) or AMASS (`.npz`) file, by extension: `load_bvh` or `load_amass` with kwargs."""
    from pathlib import Path

    from jsoft.errors import InputError

    name = Path(path).name.lower()
    if name.endswith((".bvh", ".bvh.gz")):  # the shipped clips are gzipped
        return load_bvh(path, **kwargs)
    if name.endswith(".npz"):
        return load_amass(path, **kwargs)
    raise InputError(path, f"unknown motion file type {Path(path).suffix.lower()!r}", ".bvh, .bvh.gz or an AMASS .npz")


__all__ = [
    "BVHMotion", "SMPLMotion", "Retargeted", "load", "load_bvh", "load_amass", "load_amass_folder", "amass_files",
    "forward_kinematics", "global_transforms", "retarget", "retarget_bvh", "retarget_smpl", "is_synthetic_tpose",
    "resample", "resample_times", "interpolate", "lowpass", "lowpass_rotations", "mirror", "mirror_joint_map",
    "to_smpl24", "z_up_to_y_up", "CMU_UNIT", "PELVIS_APPROX", "PIPELINE_FPS",
]
