"""AMASS per-sequence `.npz` files: SMPL+H (or SMPL-X, or plain SMPL) poses -> SMPL's 24 joints, Y up.

    seq = load_amass("01_01_poses.npz", body=smpl_body)   # theta (T,24,3), trans (T,3), Y up
    seqs = load_amass_folder("CMU/01")                    # every sequence, shape.npz skipped

Facts handled (the layouts, and where each was checked: docs/formats.md, section 2): the frame rate
key is `mocap_framerate` (SMPL+H G) or `mocap_frame_rate` (SMPL-X G), float or int; `gender` is a str
or a bytes 0-d array; `poses` is (T, 156) SMPL+H = root 3 + body 63 + left hand 45 + right hand 45,
(T, 165) SMPL-X = root + body + jaw + 2 eyes + hands, or (T, 72) SMPL. SMPL's joints 22 and 23
(left/right hand) are taken from the first finger joint of each hand (SMPL+H joints 22 and 37,
"index1") or set to zero.

Axes: AMASS worlds are Z up (the floor is the XY plane). We are Y up, so every frame is turned by
C = Rx(-90 deg), which maps (x, y, z) -> (x, z, -y). SMPL's root rotation pivots about the pelvis
joint J0 (posed root = J0 + trans), not the origin, so turning the posed body by C means
    R_root' = C R_root,    trans' = C (J0 + trans) - J0,
with J0 the pelvis of the body with the sequence's betas. Pass that body (`body=`, its J0 is computed
at the sequence's betas) or the pelvis itself (`pelvis=`); without either an approximate SMPL mean
pelvis, PELVIS_APPROX, is used and `meta["pivot"]` says so (the error is then C d - d for the pelvis
difference d: a few mm to a cm for ordinary shapes).
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np

from jsoft.errors import InputError
from jsoft.files import read_npz
from jsoft.motion.sources import clip_name

# Rough pelvis position J0 (m) of SMPL's mean shapes in SMPL's own frame; only used when the caller
# gives neither a body nor a pelvis. Rounded, approximate: pass the real one for exact results.
PELVIS_APPROX = (0.0, -0.24, 0.028)
Z_UP_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # Rx(-90 deg)

# Where SMPL's left/right hand (joints 22, 23) come from: (start column of the left index1 joint,
# start column of the right index1 joint) per pose width.
_HAND_COLUMNS = {156: (66, 111), 165: (75, 120)}


@dataclasses.dataclass(frozen=True)
class SMPLMotion:
    """A pose sequence for a 24-joint SMPL body, metres, Y up.

    theta (T, 24, 3)  axis-angle local rotations, root first (SMPL's joint order)
    trans (T, 3)      root translation (posed pelvis = J0(betas) + trans)
    betas (B,)        the sequence's shape, first 10 of SMPL+H's 16 (compatible with SMPL's)
    gender            "male" | "female" | "neutral" | ... as stored
    fps               frames per second as stored in the file
    meta              source file, conversions done (axes, pivot, hands), JSON-able
    """

    name: str
    path: str
    theta: np.ndarray
    trans: np.ndarray
    betas: np.ndarray
    gender: str
    fps: float
    meta: dict

    @property
    def num_frames(self) -> int:
        return int(self.theta.shape[0])


def _scalar(path, data, key):
    value = data[key]
    if value.shape not in ((), (1,)):
        raise InputError(path, f"{key} has shape {value.shape}", "a scalar")
    return value.reshape(()).item()


def _numbers(path, data, key, expected: str) -> np.ndarray:
    """data[key] as float64, or InputError when it holds text or other non-numbers."""
    value = np.asarray(data[key])
    if value.dtype.kind not in "biuf":
        raise InputError(path, f"'{key}' holds {value.dtype} values", expected)
    return value.astype(np.float64)


def _gender(path, data) -> str:
    if "gender" not in data:
        return "neutral"
    g = _scalar(path, data, "gender")
    if isinstance(g, bytes):
        g = g.decode("utf-8", "replace")
    return str(g).strip().lower()


def _fps(path, data) -> tuple[float, str]:
    for key in ("mocap_framerate", "mocap_frame_rate"):
        if key in data:
            try:
                fps = float(_scalar(path, data, key))
            except (TypeError, ValueError):
                raise InputError(path, f"{key} is not a number") from None
            if not np.isfinite(fps) or fps <= 0:
                raise InputError(path, f"{key} = {fps}", "a positive frame rate")
            return fps, key
    raise InputError(path, "no frame rate", "a 'mocap_framerate' or 'mocap_frame_rate' entry")


def to_smpl24(poses: np.ndarray, hands: str = "index1", path=None) -> np.ndarray:
    """(T, 156 | 165 | 72) AMASS/SMPL pose vectors -> (T, 24, 3) SMPL axis-angle.

    hands: "index1" takes each hand's first index-finger joint as SMPL's hand joint, "zeros" leaves
    the hands straight. 72-wide poses are already SMPL and are only reshaped.
    """
    poses = np.asarray(poses, np.float64)
    if poses.ndim != 2:
        raise InputError(path, f"poses has shape {poses.shape}", "(T, 156), (T, 165) or (T, 72)")
    width = poses.shape[1]
    if width == 72:
        return poses.reshape(-1, 24, 3)
    if width not in _HAND_COLUMNS:
        raise InputError(path, f"poses has {width} columns", "156 (SMPL+H), 165 (SMPL-X) or 72 (SMPL)")
    body = poses[:, :66]
    if hands == "index1":
        left, right = _HAND_COLUMNS[width]
        hand = np.concatenate([poses[:, left:left + 3], poses[:, right:right + 3]], axis=1)
    elif hands == "zeros":
        hand = np.zeros((len(poses), 6))
    else:
        raise ValueError(f"hands={hands!r} (expected 'index1' or 'zeros')")
    return np.concatenate([body, hand], axis=1).reshape(-1, 24, 3)


def z_up_to_y_up(root_aa: np.ndarray, trans: np.ndarray, pelvis) -> tuple[np.ndarray, np.ndarray]:
    """Turn a Z-up SMPL sequence into Y up about the pelvis joint.

    root_aa (T, 3) root axis-angle, trans (T, 3), pelvis (3,) = J0 at the sequence's betas.
    Returns (root_aa', trans') with R' = C R and trans' = C (J0 + trans) - J0, C = Rx(-90 deg), so every
    posed vertex v becomes C v exactly.
    """
    from jsoft.motion._batch import aa_to_matrix, matrix_to_aa

    j0 = np.asarray(pelvis, np.float64).reshape(3)
    rot = aa_to_matrix(root_aa).astype(np.float64)
    new_aa = matrix_to_aa(Z_UP_TO_Y_UP @ rot).astype(np.float64)
    new_trans = (np.asarray(trans, np.float64) + j0) @ Z_UP_TO_Y_UP.T - j0
    return new_aa, new_trans


def load_amass(path: str | os.PathLike, body=None, pelvis=None, hands: str = "index1", num_betas: int = 10,
               z_up: bool = True) -> SMPLMotion:
    """Read one AMASS sequence `.npz` as a Y-up 24-joint SMPL motion.

    body: a 24-joint `jsoft.body.Body` whose J0 at the sequence's betas is the pivot (exact);
    pelvis: (3,) the pivot directly (overrides body); neither: PELVIS_APPROX (recorded in meta).
    hands: "index1" | "zeros" (see `to_smpl24`). num_betas: how many betas to keep (SMPL has 10).
    z_up: False for a file already in Y up (nothing is turned).
    """
    path = os.fspath(path)
    data = read_npz(path, "an AMASS sequence .npz")
    for key in ("poses", "trans"):
        if key not in data:
            extra = " (this looks like a subject's shape.npz, not a sequence)" if "betas" in data else ""
            raise InputError(path, f"no '{key}' array{extra}", "an AMASS sequence with poses and trans")
    theta = to_smpl24(_numbers(path, data, "poses", "a numeric (T, 156) array"), hands, path)
    if len(theta) == 0:
        raise InputError(path, "the sequence has no frames", "poses of shape (T, 156) with T >= 1")
    trans = _numbers(path, data, "trans", "a numeric (T, 3) array")
    if trans.shape != (len(theta), 3):
        raise InputError(path, f"trans has shape {trans.shape}", f"({len(theta)}, 3) to match poses")
    # float32 is what leaves the reader: values that only fit float64 are as bad as NaN.
    if not (np.all(np.isfinite(theta.astype(np.float32))) and np.all(np.isfinite(trans.astype(np.float32)))):
        raise InputError(path, "non-finite values in poses or trans", "finite numbers")
    betas = _numbers(path, data, "betas", "numeric shape coefficients") if "betas" in data else np.zeros(num_betas)
    betas = betas.reshape(-1)[:num_betas]
    if not np.all(np.isfinite(betas.astype(np.float32))):
        raise InputError(path, "non-finite values in betas", "finite numbers")
    fps, fps_key = _fps(path, data)
    gender = _gender(path, data)
    meta = {"source": path, "fps_key": fps_key, "hands": hands, "pose_columns": int(data["poses"].shape[1]),
            "betas_kept": int(len(betas))}
    if z_up:
        if pelvis is not None:
            j0, how = np.asarray(pelvis, np.float64).reshape(3), "given pelvis"
        elif body is not None:
            from jsoft.body.lbs import joints

            b = np.zeros(body.num_betas)
            n = min(len(betas), body.num_betas)
            b[:n] = betas[:n]
            j0, how = np.asarray(joints(body, b.astype(np.float32))[0], np.float64), "J0 of the given body at the sequence's betas"
        else:
            j0, how = np.asarray(PELVIS_APPROX), "approximate SMPL mean pelvis (no body given)"
        root, trans = z_up_to_y_up(theta[:, 0], trans, j0)
        theta = theta.copy()
        theta[:, 0] = root
        meta.update(axes="Z up -> Y up: Rx(-90 deg) about the pelvis", pivot=how, pelvis=[float(x) for x in j0])
    else:
        meta.update(axes="kept as stored (Y up)")
    return SMPLMotion(name=clip_name(path), path=path, theta=theta.astype(np.float32), trans=trans.astype(np.float32),
                      betas=betas.astype(np.float32), gender=gender, fps=fps, meta=meta)


def amass_files(folder: str | os.PathLike) -> list[Path]:
    """The sequence files under folder (recursively), sorted: `*.npz` except each subject's `shape.npz`."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, "not a folder", "a folder of AMASS .npz sequences")
    return sorted(p for p in folder.rglob("*.npz") if p.name != "shape.npz")


def load_amass_folder(folder: str | os.PathLike, **kwargs) -> list[SMPLMotion]:
    """Every sequence under folder (see `amass_files`), each read with `load_amass(path, **kwargs)`."""
    return [load_amass(p, **kwargs) for p in amass_files(folder)]
