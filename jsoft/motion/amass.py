"""AMASS sequence `.npz` files (SMPL+H G `*_poses.npz`, SMPL-X G moshpp `*_stageii.npz`, plain SMPL), Y up.

    seq = load_amass("01_01_poses.npz")             # SMPLMotion: theta (T, 52, 3) SMPL+H, trans, Y up
    seq = load_amass("walk_stageii.npz", fps=120)   # an SMPL-X sequence (T, 55, 3), its rate overridden
    seqs, bad = load_amass_folder("CMU/01", on_error="skip")   # shape-only files skipped, bad files listed

The layouts and where each fact was checked are in docs/formats.md, section 2. A sequence keeps the
joints of its own model family (`family`: "smpl" 24, "smplh" 52, "smplx" 55, in smplx's joint order);
`to_family` converts between families by joint name and `jsoft.motion.retarget` puts it on any body.
The arrays are read through `jsoft.files.open_npz`: only the keys used, never unpickling (moshpp's
`markers_latent_vids` and other object keys are skipped and listed in `meta["skipped_keys"]`).

Axes: AMASS worlds are Z up (the floor is the XY plane). We are Y up, so every frame is turned by
C = Rx(-90 deg), which maps (x, y, z) -> (x, z, -y). The root rotation pivots about the pelvis joint
J0 (posed root = J0 + trans), not the origin, so turning the posed body by C means
    R_root' = C R_root,    trans' = C (J0 + trans) - J0,
with J0 the pelvis of the sequence's own model at its betas. Pass that body (`body=`, same family) or
the pelvis itself (`pelvis=`); without either an approximate mean pelvis, PELVIS_APPROX, is used and
`meta["pivot"]` says so. `SMPLMotion.pelvis` is the J0 used: the posed pelvis is pelvis + trans.
"""
from __future__ import annotations

import dataclasses
import os
import sys
from pathlib import Path

import numpy as np

from jsoft.body.io import SMPL_JOINT_NAMES, SMPLH_JOINT_NAMES, SMPLX_JOINT_NAMES
from jsoft.errors import InputError
from jsoft.files import open_npz
from jsoft.motion.sources import clip_name, npz_motion_files

# Rough pelvis position J0 (m) of SMPL's mean shapes in SMPL's own frame; only used when the caller
# gives neither a body nor a pelvis. Rounded, approximate: pass the real one for exact results.
PELVIS_APPROX = (0.0, -0.24, 0.028)
Z_UP_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # Rx(-90 deg)

FAMILY_JOINTS = {"smpl": SMPL_JOINT_NAMES, "smplh": SMPLH_JOINT_NAMES, "smplx": SMPLX_JOINT_NAMES}
FAMILY_NAMES = {"smpl": "SMPL", "smplh": "SMPL+H", "smplx": "SMPL-X"}
# Flat `poses` width -> family, and the split keys each family's poses are made of, in order.
POSE_WIDTHS = {72: "smpl", 156: "smplh", 165: "smplx"}
SPLIT_KEYS = {"smpl": (("root_orient", 1), ("pose_body", 21), ("pose_hand", 2)),
              "smplh": (("root_orient", 1), ("pose_body", 21), ("pose_hand", 30)),
              "smplx": (("root_orient", 1), ("pose_body", 21), ("pose_jaw", 1), ("pose_eye", 2), ("pose_hand", 30))}
# Stored rates known to be wrong, corrected on read: (sub-dataset folder, frame-rate key, stored rate)
# -> rate. Each entry and its evidence is in docs/formats.md ("Frame rates"); `fps=` overrides all.
FPS_CORRECTIONS = {("TotalCapture", "mocap_frame_rate", 120.0): 60.0}


def family_parents(family: str) -> tuple[int, ...]:
    """The kinematic tree of an SMPL-family model (smplx's order): body, then jaw / eyes, then 2 x 15 fingers."""
    body = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19)
    if family == "smpl":
        return body + (20, 21)
    parents = list(body) + ([15, 15, 15] if family == "smplx" else [])
    for wrist in (20, 21):
        for _ in range(5):  # index, middle, pinky, ring, thumb: three joints each, in a chain
            parents += [wrist, len(parents), len(parents) + 1]
    return tuple(parents)


def compatible_shapes(a: str | None, b: str | None) -> bool:
    """True when two families share a shape space: SMPL and SMPL+H do (AMASS notebook 03), SMPL-X only itself."""
    return a is not None and b is not None and (a == b or "smplx" not in (a, b))


def body_family(body) -> str | None:
    """"smpl" / "smplh" / "smplx" for a body of the SMPL family (its info or its joint names), else None."""
    model = body.info.get("model")
    if model in FAMILY_JOINTS and body.num_joints == len(FAMILY_JOINTS[model]):
        return model
    return next((f for f, names in FAMILY_JOINTS.items() if tuple(body.joint_names) == names), None)


@dataclasses.dataclass(frozen=True)
class SMPLMotion:
    """A pose sequence of an SMPL-family model, metres, Y up.

    theta (T, K, 3)  axis-angle local rotations in the family's joint order (K = 24 / 52 / 55)
    trans (T, 3)     root translation: posed pelvis = pelvis + trans
    pelvis (3,)      the J0 the translation is relative to (see the module docstring)
    betas (B,)       the sequence's shape coefficients in its family's shape space (all stored)
    dmpls (T, D)     DMPL soft-tissue coefficients when the file has them, else None
    family           "smpl" | "smplh" | "smplx"; gender "male" | "female" | "neutral" | ... as stored
    fps              frames per second (stored, corrected or overridden: meta["fps_from"] says which)
    meta             source file, keys read and skipped, conversions done, JSON-able
    """

    name: str
    path: str
    theta: np.ndarray
    trans: np.ndarray
    betas: np.ndarray
    gender: str
    fps: float
    meta: dict
    family: str = "smpl"
    pelvis: np.ndarray = dataclasses.field(default_factory=lambda: np.asarray(PELVIS_APPROX, np.float32))
    dmpls: np.ndarray | None = None

    @property
    def num_frames(self) -> int:
        return int(self.theta.shape[0])

    @property
    def joint_names(self) -> tuple[str, ...]:
        return FAMILY_JOINTS[self.family]


def _scalar(path, data, key):
    value = data[key]
    if value.shape not in ((), (1,)):
        raise InputError(path, f"{key} has shape {value.shape}", "a scalar")
    value = value.reshape(()).item()
    return value.decode("utf-8", "replace") if isinstance(value, bytes) else value


def _numbers(path, data, key, expected: str) -> np.ndarray:
    """data[key] as float64, or InputError when it holds text or other non-numbers."""
    value = np.asarray(data[key])
    if value.dtype.kind not in "biuf":
        raise InputError(path, f"'{key}' holds {value.dtype} values", expected)
    return value.astype(np.float64)


def _text(path, data, key, default: str) -> str:
    return str(_scalar(path, data, key)).strip().lower() if key in data else default


def _subset(path) -> str | None:
    """The AMASS sub-dataset a file belongs to: the folder name above the subject folder ('TotalCapture')."""
    parts = Path(path).resolve().parts
    return parts[-3] if len(parts) >= 3 else None


def _fps(path, data, override) -> tuple[float, dict]:
    """(frames per second, how it was chosen) from `override`, the stored key and FPS_CORRECTIONS."""
    if override is not None:
        fps = float(override)
        if not np.isfinite(fps) or fps <= 0:
            raise ValueError(f"fps={override!r} (expected a positive frame rate)")
        return fps, {"fps_from": "given by the caller (fps=)"}
    for key in ("mocap_framerate", "mocap_frame_rate"):
        if key in data:
            try:
                fps = float(_scalar(path, data, key))
            except (TypeError, ValueError):
                raise InputError(path, f"{key} is not a number") from None
            if not np.isfinite(fps) or fps <= 0:
                raise InputError(path, f"{key} = {fps}", "a positive frame rate")
            fixed = FPS_CORRECTIONS.get((_subset(path), key, fps))
            if fixed is not None:
                return fixed, {"fps_key": key, "fps_stored": fps, "fps_from": f"corrected from {fps:g} (FPS_CORRECTIONS)"}
            return fps, {"fps_key": key, "fps_from": f"stored in '{key}'"}
    raise InputError(path, "no frame rate", "a 'mocap_framerate' or 'mocap_frame_rate' entry, or pass fps=")


def _family(path, data) -> tuple[str, str]:
    """(family, what told it): `surface_model_type` when stored, else the width of `poses` / the split keys."""
    stored = _text(path, data, "surface_model_type", "")
    if stored:
        norm = stored.replace("+", "").replace("-", "").replace("_", "")
        family = next((f for f in ("smplx", "smplh", "smpl") if norm.startswith(f)), None)
        if family is None:
            raise InputError(path, f"surface_model_type {stored!r}", "an SMPL, SMPL+H or SMPL-X sequence")
        return family, "surface_model_type"
    if "poses" in data:
        shape = data["poses"].shape
        if len(shape) != 2 or shape[1] not in POSE_WIDTHS:
            raise InputError(path, f"poses has shape {shape}", "(T, 156) SMPL+H, (T, 165) SMPL-X or (T, 72) SMPL")
        return POSE_WIDTHS[shape[1]], "width of poses"
    if "pose_jaw" in data or "pose_eye" in data:
        return "smplx", "split pose keys"
    hand = data["pose_hand"].shape[-1] if "pose_hand" in data else 90
    return ("smpl" if hand == 6 else "smplh"), "split pose keys"


def _poses(path, data, family: str) -> tuple[np.ndarray, str]:
    """(T, K * 3) pose vectors in the family's joint order, from `poses` or from the split keys."""
    width = 3 * len(FAMILY_JOINTS[family])
    if "poses" in data:
        poses = _numbers(path, data, "poses", f"a numeric (T, {width}) array")
        if poses.ndim != 2 or poses.shape[1] != width:
            raise InputError(path, f"poses has shape {poses.shape}", f"(T, {width}) for an {FAMILY_NAMES[family]} sequence")
        return poses, "poses"
    parts = []
    for key, joints in SPLIT_KEYS[family]:
        if key not in data:
            if key in ("pose_jaw", "pose_eye", "pose_hand"):  # optional parts of the pose: zero (rest)
                parts.append(None)
                continue
            raise InputError(path, f"no 'poses' and no '{key}'",
                             "an AMASS sequence with poses, or root_orient / pose_body / ... arrays")
        part = _numbers(path, data, key, f"a numeric (T, {3 * joints}) array")
        if part.ndim != 2 or part.shape[1] != 3 * joints:
            raise InputError(path, f"{key} has shape {part.shape}", f"(T, {3 * joints})")
        parts.append(part)
    t = next(len(p) for p in parts if p is not None)
    if any(p is not None and len(p) != t for p in parts):
        raise InputError(path, "the split pose arrays have different frame counts", "one row per frame in each")
    full = [np.zeros((t, 3 * j)) if p is None else p for p, (_, j) in zip(parts, SPLIT_KEYS[family])]
    return np.concatenate(full, axis=1), "+".join(k for (k, _), p in zip(SPLIT_KEYS[family], parts) if p is not None)


def to_family(theta: np.ndarray, source: str, target: str, hands: str = "index1") -> tuple[np.ndarray, str]:
    """(T, K_source, 3) poses -> (T, K_target, 3) by joint name, and a note of what was done.

    Joints of the target that the source lacks are zero (rest): SMPL+H / SMPL-X fingers from SMPL, SMPL-X's
    jaw and eyes. SMPL's hand joints (22, 23) from a family with fingers: each hand's first index-finger
    joint (hands="index1", as VIBE's amass_utils does) or zero ("zeros", human_body_prior's default).
    """
    if hands not in ("index1", "zeros"):
        raise ValueError(f"hands={hands!r} (expected 'index1' or 'zeros')")
    src, dst = FAMILY_JOINTS[source], FAMILY_JOINTS[target]
    index = {n: i for i, n in enumerate(src)}
    if source != "smpl" and hands == "index1":
        index.update(left_hand=index["left_index1"], right_hand=index["right_index1"])
    theta = np.asarray(theta)
    out = np.zeros(theta.shape[:-2] + (len(dst), 3), theta.dtype)
    for k, n in enumerate(dst):
        if n in index:
            out[..., k, :] = theta[..., index[n], :]
    missing = [n for n in dst if n not in index]
    dropped = [n for n in src if n not in dst and not (target == "smpl" and hands == "index1" and n in ("left_index1", "right_index1"))]
    note = f"{FAMILY_NAMES[source]} -> {FAMILY_NAMES[target]} by joint name"
    if target == "smpl" and source != "smpl":
        note += f"; hands: {hands}"
    if missing:
        note += f"; {len(missing)} joints at rest ({', '.join(missing[:3])}{', ...' if len(missing) > 3 else ''})"
    if dropped:
        note += f"; {len(dropped)} joints dropped"
    return out, note


def to_smpl24(poses: np.ndarray, hands: str = "index1", path=None) -> np.ndarray:
    """(T, 156 | 165 | 72) AMASS pose vectors -> (T, 24, 3) SMPL axis-angle (see `to_family`)."""
    poses = np.asarray(poses, np.float64)
    if poses.ndim != 2 or poses.shape[1] not in POSE_WIDTHS:
        raise InputError(path, f"poses has shape {poses.shape}", "(T, 156) SMPL+H, (T, 165) SMPL-X or (T, 72) SMPL")
    return to_family(poses.reshape(len(poses), -1, 3), POSE_WIDTHS[poses.shape[1]], "smpl", hands)[0]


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


def _pivot(path, family: str, betas: np.ndarray, body, pelvis) -> tuple[np.ndarray, str]:
    """The pelvis J0 the sequence's trans is relative to, and how it was found."""
    if pelvis is not None:
        return np.asarray(pelvis, np.float64).reshape(3), "given pelvis"
    if body is None:
        return np.asarray(PELVIS_APPROX, np.float64), "approximate SMPL mean pelvis (no body given)"
    theirs = body_family(body)
    if not compatible_shapes(family, theirs):
        raise InputError(path, f"an {FAMILY_NAMES[family]} sequence cannot take its pelvis from "
                         f"{'an ' + FAMILY_NAMES[theirs] if theirs else 'a non-SMPL'} body "
                         f"({body.info.get('name', body.num_joints)}): its betas are in {FAMILY_NAMES[family]}'s shape space",
                         f"body= an {FAMILY_NAMES[family]} model, or pelvis=, or neither (an approximate pelvis)")
    return joints_at(body, betas)[0], "J0 of the given body at the sequence's betas"


def joints_at(body, betas) -> np.ndarray:
    """(K, 3) float64 rest joints of `body` at a sequence's betas (cut or zero-padded to the body's count)."""
    from jsoft.body.lbs import joints

    b = np.zeros(body.num_betas, np.float32)
    n = min(len(betas), body.num_betas)
    b[:n] = np.asarray(betas)[:n]
    return np.asarray(joints(body, b), np.float64)


def load_amass(path: str | os.PathLike, body=None, pelvis=None, fps: float | None = None, z_up: bool = True) -> SMPLMotion:
    """Read one AMASS sequence `.npz` (SMPL, SMPL+H or SMPL-X) as a Y-up SMPLMotion of its own family.

    body: a body of the sequence's family (SMPL+H and SMPL share shapes) whose J0 at the sequence's
      betas is the pivot (exact); pelvis: (3,) the pivot directly; neither: PELVIS_APPROX (in meta).
    fps: the frame rate to use instead of the stored one (and FPS_CORRECTIONS).
    z_up: False for a file already in Y up (nothing is turned).
    """
    path = os.fspath(path)
    with open_npz(path, "an AMASS sequence .npz") as data:
        if "trans" not in data or not ({"poses", "root_orient"} & set(data.keys)):
            shape_only = "betas" in data and "trans" not in data
            extra = " (a shape-only file such as shape.npz or *_stagei.npz, not a sequence)" if shape_only else ""
            raise InputError(path, f"no poses and trans{extra}", "an AMASS sequence with poses (or root_orient, ...) and trans")
        family, family_from = _family(path, data)
        poses, pose_keys = _poses(path, data, family)
        if len(poses) == 0:
            raise InputError(path, "the sequence has no frames", "poses with T >= 1 rows")
        trans = _numbers(path, data, "trans", "a numeric (T, 3) array")
        if trans.shape != (len(poses), 3):
            raise InputError(path, f"trans has shape {trans.shape}", f"({len(poses)}, 3) to match poses")
        betas = _numbers(path, data, "betas", "numeric shape coefficients").reshape(-1) if "betas" in data else np.zeros(0)
        dmpls = _numbers(path, data, "dmpls", "numeric (T, 8) DMPL coefficients") if "dmpls" in data else None
        if dmpls is not None and (dmpls.ndim != 2 or len(dmpls) != len(poses)):
            raise InputError(path, f"dmpls has shape {dmpls.shape}", f"({len(poses)}, D) to match poses")
        rate, fps_meta = _fps(path, data, fps)
        gender = _text(path, data, "gender", "neutral")
        skipped = list(data.skipped)
    # float32 is what leaves the reader: values that only fit float64 are as bad as NaN.
    for what, a in (("poses", poses), ("trans", trans), ("betas", betas), ("dmpls", dmpls)):
        with np.errstate(over="ignore"):  # an overflow to inf is the finding, not a warning
            bad = a is not None and not np.all(np.isfinite(a.astype(np.float32)))
        if bad:
            raise InputError(path, f"non-finite values in {what}", "finite numbers")
    theta = poses.reshape(len(poses), -1, 3)
    j0, how = _pivot(path, family, betas, body, pelvis)
    meta = {"source": path, "surface_model_type": family, "family_from": family_from, "pose_keys": pose_keys,
            "betas_stored": int(len(betas)), "dmpls": None if dmpls is None else int(dmpls.shape[1]),
            "skipped_keys": skipped, "pivot": how, "pelvis": [float(x) for x in j0], **fps_meta}
    if z_up:
        root, trans = z_up_to_y_up(theta[:, 0], trans, j0)
        theta = theta.copy()
        theta[:, 0] = root
        meta["axes"] = "Z up -> Y up: Rx(-90 deg) about the pelvis"
    else:
        meta["axes"] = "kept as stored (Y up)"
    return SMPLMotion(name=clip_name(path), path=path, theta=theta.astype(np.float32), trans=trans.astype(np.float32),
                      betas=betas.astype(np.float32), gender=gender, fps=rate, meta=meta, family=family,
                      pelvis=j0.astype(np.float32), dmpls=None if dmpls is None else dmpls.astype(np.float32))


def amass_files(folder: str | os.PathLike) -> list[Path]:
    """The sequence files under folder (recursively), sorted: `*.npz` except the shape-only ones
    (`shape.npz`, moshpp's `*_stagei.npz` and `{female,male,neutral}_stagei.npz`)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, "not a folder", "a folder of AMASS .npz sequences")
    return npz_motion_files(folder)


def load_amass_folder(folder: str | os.PathLike, on_error: str = "raise", **kwargs):
    """Every sequence under folder (see `amass_files`), each read with `load_amass(path, **kwargs)`.

    on_error="raise": the first bad file raises its InputError, and a list of SMPLMotion is returned.
    on_error="skip": each bad file is reported on stderr and skipped; returns (motions, [(path, error line)]).
    """
    if on_error not in ("raise", "skip"):
        raise ValueError(f"on_error={on_error!r} (expected 'raise' or 'skip')")
    if on_error == "raise":
        return [load_amass(p, **kwargs) for p in amass_files(folder)]
    motions, bad = [], []
    for p in amass_files(folder):
        try:
            motions.append(load_amass(p, **kwargs))
        except InputError as err:
            bad.append((str(p), str(err)))
            print(f"amass: skipped {err}", file=sys.stderr)
    return motions, bad
