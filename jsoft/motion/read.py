"""Read any motion file: `load` picks the reader by file name, `read_motion` puts the motion on a body.

    clip = load("09_10.bvh.gz")                             # BVHMotion (or SMPLMotion for an AMASS .npz)
    theta, trans = read_motion(find_clip("09_10"), body)    # (T, K, 3), (T, 3) on body's rig at 60 fps
    r = retarget(load_for_body("01_01_poses.npz", body), body, beta)   # the same, before resampling
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from jsoft.errors import InputError
from jsoft.files import read_npz
from jsoft.motion.amass import body_family, compatible_shapes, load_amass
from jsoft.motion.bvh import load_bvh
from jsoft.motion.resample import PIPELINE_FPS, resample
from jsoft.motion.retarget import retarget
from jsoft.motion.sources import is_bvh


def load(path, **kwargs):
    """A BVH (`.bvh`, `.bvh.gz`) or AMASS (`.npz`) file, by name: `load_bvh` or `load_amass` with kwargs."""
    if is_bvh(path):
        return load_bvh(path, **kwargs)
    if Path(path).name.lower().endswith(".npz"):
        return load_amass(path, **kwargs)
    raise InputError(path, f"unknown motion file type {Path(path).suffix.lower()!r}", ".bvh, .bvh.gz or an AMASS .npz")


def load_for_body(path, body):
    """A BVH or AMASS file read for playing on `body` (then `retarget(motion, body, beta)`): an AMASS
    sequence takes its pelvis pivot from the body when they share a shape space (an SMPL / SMPL+H body
    for an SMPL+H sequence), else the approximate pelvis (any other body: retargeting needs only the
    posed pelvis, and is exact up to a constant shift of a few cm along the floor)."""
    if is_bvh(path):
        return load_bvh(path)
    seq = load_amass(path)
    return load_amass(path, body=body) if compatible_shapes(seq.family, body_family(body)) else seq


def read_motion(path, body, beta=None, fps: float = PIPELINE_FPS, max_frames: int | None = None):
    """theta (T, K, 3), trans (T, 3) metres at `fps` on `body`'s rig, from a motion file.

    Accepts a BVH file (.bvh or .bvh.gz) or an AMASS sequence .npz of any SMPL family (both retargeted
    with `retarget`, at shape `beta`, default the mean: onto any body, the default CMU-rig one included), or a .npz of an already retargeted motion with arrays theta
    (T, K, 3), trans (T, 3) and fps (). Other rates are resampled by time; `max_frames` keeps the first frames.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such motion file", "a .bvh, .bvh.gz or .npz file")
    if is_bvh(path):
        theta, trans, src_fps = retarget(load_bvh(path), body, beta)
    elif path.suffix.lower() == ".npz":
        arrays = read_npz(path, "a motion .npz", keys=("theta", "trans", "fps"))  # not an AMASS file's arrays
        if len(arrays) == 3:
            theta, trans, src_fps = arrays["theta"], arrays["trans"], float(arrays["fps"])
        else:
            theta, trans, src_fps = retarget(load_for_body(path, body), body, beta)
    else:
        raise InputError(path, f"unknown motion format {path.suffix!r}", "a BVH file (.bvh, .bvh.gz) or an AMASS .npz")
    theta = np.asarray(theta, np.float32)
    trans = np.asarray(trans, np.float32)
    if theta.ndim != 3 or theta.shape[1:] != (body.num_joints, 3) or trans.shape != (len(theta), 3):
        raise InputError(path, f"motion of shapes theta {theta.shape}, trans {trans.shape}",
                         f"theta (T, {body.num_joints}, 3) and trans (T, 3) for this body")
    if len(theta) == 0:
        raise InputError(path, "the motion has no frames", "at least one frame")
    if abs(float(src_fps) - fps) > 1e-6:
        theta, trans = resample(theta, trans, float(src_fps), fps)
    if max_frames is not None:
        theta, trans = theta[:max_frames], trans[:max_frames]
    return np.asarray(theta, np.float32), np.asarray(trans, np.float32)
