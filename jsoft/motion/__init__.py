"""Motion input: BVH and AMASS (SMPL / SMPL+H / SMPL-X) readers, retargeting between rigs, resampling by
time, filtering, mirroring, limb clearance (arms and thighs out of a wider body, `clear_limbs`).

    clip = load_bvh(find_clip("09_10"))                         # BVHMotion, metres, Y up, 120 fps
    theta, trans, fps = retarget(clip, jsoft.body.default())    # (T, K, 3), (T, 3), 120.0
    theta, trans = resample(theta, trans, fps, 60)              # the pipeline's 60 fps
    theta_m, trans_m = mirror(theta, trans, body)               # left-right augmentation

Everything leaves this package in the pipeline's conventions (metres, Y up, +Z forward, the body's
axis-angle joint rotations); what was converted is recorded in each result's `meta`. Clips are found
by name in `clips_folder()` ($JSOFT_MOCAP, else the 28 CMU clips shipped in jsoft/motion/clips, see
its README.md); file layouts are described in docs/formats.md.
"""
from jsoft.motion.amass import (
    FAMILY_JOINTS,
    FPS_CORRECTIONS,
    PELVIS_APPROX,
    SMPLMotion,
    amass_files,
    body_family,
    load_amass,
    load_amass_folder,
    to_family,
    to_smpl24,
    z_up_to_y_up,
)
from jsoft.motion.bvh import CMU_UNIT, BVHMotion, forward_kinematics, global_transforms, load_bvh
from jsoft.motion.clearance import clear_limbs
from jsoft.motion.mirror import mirror, mirror_joint_map
from jsoft.motion.resample import (
    PIPELINE_FPS,
    interpolate,
    lowpass,
    lowpass_rotations,
    resample,
    resample_times,
)
from jsoft.motion.read import load, load_for_body, read_motion
from jsoft.motion.retarget import Retargeted, is_synthetic_tpose, retarget, retarget_bvh, retarget_smpl
from jsoft.motion.sources import (
    BVH_SUFFIXES,
    CLIP_SUFFIXES,
    SHIPPED_CLIPS,
    clip_files,
    clip_name,
    clips_folder,
    find_clip,
    is_bvh,
    is_shape_only,
    motion_files,
)


__all__ = [
    "BVHMotion", "SMPLMotion", "Retargeted", "load", "load_bvh", "load_amass", "load_amass_folder", "amass_files",
    "forward_kinematics", "global_transforms", "retarget", "retarget_bvh", "retarget_smpl", "is_synthetic_tpose",
    "resample", "resample_times", "interpolate", "lowpass", "lowpass_rotations", "mirror", "mirror_joint_map",
    "to_smpl24", "to_family", "body_family", "z_up_to_y_up", "CMU_UNIT", "PELVIS_APPROX", "PIPELINE_FPS",
    "FAMILY_JOINTS", "FPS_CORRECTIONS", "SHIPPED_CLIPS", "BVH_SUFFIXES", "CLIP_SUFFIXES", "clip_name", "clip_files",
    "clips_folder", "find_clip", "is_bvh", "is_shape_only", "motion_files", "read_motion", "load_for_body",
    "clear_limbs",
]
