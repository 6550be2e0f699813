"""Reading and writing body model files (what is read from each: docs/model-files.md).

Formats:
  * the SMPL family's model files: SMPL (24 joints), SMPL+H (52: hands) and SMPL-X (55: jaw, eyes,
    hands), as `.pkl` (Python-2 or Python-3 pickles, protocols 0-5, holding chumpy `Ch` objects and
    scipy.sparse matrices) or `.npz` (smplx / human_body_prior / AMASS layout). Pickles are read WITHOUT
    chumpy or scipy and without running code (jsoft.body.smpl_pickle). `.npz` archives are read lazily, only the keys a
    body uses; object arrays are never unpickled (their names go to the body's `info["skipped_keys"]`);
  * jsoft's own body `.npz` (`format` = "jsoft-body-1"), written by `save`.
Every problem raises `InputError` naming the file; nothing is returned half-loaded.
"""
from __future__ import annotations

import json
import os
import re

import numpy as np

from jsoft.body.model import Body, make_meta, mirror_joint_map, to_numpy
from jsoft.body.smpl_pickle import SKIPPED, plain, read_pickle
from jsoft.errors import InputError, describe
from jsoft.files import open_npz, read_bytes, save_npz

FORMAT = "jsoft-body-1"
# Joint names and order as the smplx package names them (smplx/joint_names.py).
SMPL_JOINT_NAMES = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2", "left_ankle",
    "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar", "right_collar", "head",
    "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
    "left_hand", "right_hand",
)
_HAND_JOINT_NAMES = tuple(f"{side}_{finger}{i}" for side in ("left", "right")
                          for finger in ("index", "middle", "pinky", "ring", "thumb") for i in (1, 2, 3))
SMPLH_JOINT_NAMES = SMPL_JOINT_NAMES[:22] + _HAND_JOINT_NAMES
SMPLX_JOINT_NAMES = SMPL_JOINT_NAMES[:22] + ("jaw", "left_eye_smplhf", "right_eye_smplhf") + _HAND_JOINT_NAMES
# The model family is told by its joint count, as smplx / human_body_prior tell it.
FAMILIES = {24: ("smpl", SMPL_JOINT_NAMES), 52: ("smplh", SMPLH_JOINT_NAMES), 55: ("smplx", SMPLX_JOINT_NAMES)}
# Old key names accepted by the official SMPL loader.
_ALIASES = {"default_v": "v_template", "template_v": "v_template", "joint_regressor": "J_regressor",
            "blendshapes": "posedirs", "joints": "J"}
# The keys a body is built from (with their aliases): an .npz reader reads these and nothing else.
_SMPL_KEYS = ("v_template", "f", "shapedirs", "posedirs", "kintree_table", "J_regressor", "weights", "vert_sym_idxs",
              "bs_style", "bs_type", "gender", "hands_meanl", "hands_meanr", *_ALIASES)


# ---------------------------------------------------------------------------------------------------
# Validation


def _check(path, cond, problem, expected=None):
    if not cond:
        raise InputError(path, problem, expected)


def _array(path, d, key, ndim=None, dtype=np.float32):
    if key not in d:
        raise InputError(path, f"missing key '{key}'", "a body model with " + ", ".join(sorted(d)) + f" and '{key}'")
    value = plain(d[key], key, path)
    try:
        a = np.asarray(value)
        if dtype is not None:
            with np.errstate(over="ignore", invalid="ignore"):  # overflow becomes inf, refused just below
                a = a.astype(dtype)
    except (TypeError, ValueError) as err:
        raise InputError(path, f"key '{key}' is not a numeric array ({err})") from None
    if ndim is not None and a.ndim != ndim:
        raise InputError(path, f"'{key}' has shape {a.shape}", f"{ndim} dimensions")
    if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
        raise InputError(path, f"'{key}' holds non-finite values (NaN or inf)")
    return a


def validate(body: Body, path=None) -> Body:
    """Check that the body's arrays agree with each other; raise InputError naming both sides if not."""
    v = body.template.shape[0]
    k = len(body.parents)
    b = body.shapedirs.shape[-1]
    checks = [
        (body.template.shape == (v, 3), f"template has shape {body.template.shape}", "(V, 3)"),
        (body.faces.ndim == 2 and body.faces.shape[1] == 3, f"faces have shape {body.faces.shape}", "(F, 3)"),
        (body.shapedirs.shape[:2] == (v, 3), f"shapedirs {body.shapedirs.shape} vs template {body.template.shape}", "(V, 3, B)"),
        (body.posedirs.shape[:2] == (v, 3) and body.posedirs.shape[2] in (0, 9 * (k - 1)),
         f"posedirs {body.posedirs.shape} vs {v} vertices and {k} joints", f"({v}, 3, {9 * (k - 1)})"),
        (body.weights.shape == (v, k), f"weights {body.weights.shape} vs {v} vertices and {k} joints", f"({v}, {k})"),
        (body.j_template.shape == (k, 3), f"joints {body.j_template.shape} vs {k} parents", f"({k}, 3)"),
        (body.j_shapedirs.shape == (k, 3, b), f"joint shape directions {body.j_shapedirs.shape}", f"({k}, 3, {b})"),
        (len(body.joint_names) == k, f"{len(body.joint_names)} joint names for {k} joints", f"{k} names"),
        (body.faces.size == 0 or (int(body.faces.min()) >= 0 and int(body.faces.max()) < v),
         "faces index vertices out of range", f"indices in [0, {v})"),
        (all(-1 <= p < j for j, p in enumerate(body.parents)) and body.parents[:1] == (-1,),
         f"kinematic tree parents {list(body.parents)} are not ordered root-first", "parents[j] < j, root -1"),
    ]
    for ok, problem, expected in checks:
        if not ok:
            raise InputError(path, problem, expected)
    # The readers check each stored array, but derived ones (joints = J_regressor @ template) can still
    # overflow float32 when the stored numbers are huge.
    for name in ("template", "shapedirs", "posedirs", "weights", "j_template", "j_shapedirs"):
        _check(path, bool(np.all(np.isfinite(np.asarray(getattr(body, name))))), f"'{name}' holds non-finite values",
               "finite numbers of a human-sized body in metres")
    sums = np.asarray(body.weights).sum(axis=1)
    _check(path, np.allclose(sums, 1.0, atol=1e-3), f"skinning weights rows sum to {sums.min():.4f}..{sums.max():.4f}", "1")
    for name, n in (("mirror_vertices", v), ("mirror_joints", k)):
        m = getattr(body, name)
        if m is not None:
            m = np.asarray(m)
            _check(path, m.shape == (n,) and m.min() >= 0 and m.max() < n and np.all(m[m] == np.arange(n)),
                   f"{name} is not a left-right involution of {n} indices")
    if body.tpose is not None:
        _check(path, np.asarray(body.tpose).shape == (k, 3), f"tpose has shape {np.asarray(body.tpose).shape}", f"({k}, 3)")
    if (body.exprdirs is None) != (body.j_exprdirs is None):
        raise InputError(path, "expression blend shapes without their joint directions (or the reverse)")
    if body.exprdirs is not None:
        e = np.asarray(body.exprdirs).shape[-1]
        _check(path, np.asarray(body.exprdirs).shape == (v, 3, e) and np.asarray(body.j_exprdirs).shape == (k, 3, e),
               f"exprdirs {np.asarray(body.exprdirs).shape} / j_exprdirs {np.asarray(body.j_exprdirs).shape}",
               f"({v}, 3, E) / ({k}, 3, E)")
        _check(path, bool(np.all(np.isfinite(np.asarray(body.exprdirs)))), "'exprdirs' holds non-finite values")
    return body


# ---------------------------------------------------------------------------------------------------
# Readers


def shape_columns(family: str | None, n: int) -> tuple[slice, slice]:
    """(shape, expression) columns of an n-column shapedirs, split as smplx splits them.

    SMPL-X stores expression directions after the shape ones: 300 + 100 in the 2020 files (400
    columns), 10 + 10 in the first release (20 columns; smplx reads any file under 400 columns this
    way). SMPL and SMPL+H have no expression: every column is shape (SMPL v1.1: 300, AMASS SMPL+H: 16).
    """
    if family != "smplx":
        return slice(0, n), slice(n, n)
    if n >= 400:
        return slice(0, 300), slice(300, 400)
    return slice(0, min(n, 10)), slice(min(n, 10), min(n, 20))


def _text(d: dict, key: str, path) -> str | None:
    """d[key] as text (str, bytes or a 0-d string array), None when absent or anything else."""
    try:
        value = plain(d[key], key, path) if key in d else None
    except (InputError, ValueError):  # an unusable descriptive key is ignored, not an error
        return None
    return value if isinstance(value, str) else None


_GENDER_WORDS = {"f": "female", "female": "female", "m": "male", "male": "male", "neutral": "neutral"}


def _gender(d: dict, path) -> tuple[str, str] | None:
    """(gender, where it was read) from a `gender` key, else the file name, else its folder's name.

    Official names carry it: basicModel_f_lbs_..., basicmodel_m_lbs_..., SMPLX_NEUTRAL.npz,
    AMASS's smplh/female/model.npz.
    """
    word = (_text(d, "gender", path) or "").strip().lower()
    if word in ("female", "male", "neutral"):
        return word, "content"
    full = os.path.abspath(os.fspath(path))
    for where, text in (("file name", os.path.splitext(os.path.basename(full))[0]),
                        ("folder name", os.path.basename(os.path.dirname(full)))):
        found = {_GENDER_WORDS[t] for t in re.split(r"[^a-z]+", text.lower()) if t in _GENDER_WORDS}
        if len(found) == 1:
            return found.pop(), where
    return None


def _optional(path, d, key, ndim, dtype):
    """An optional array (`_array` rules), or None when absent or unusable: it never fails a load."""
    try:
        return _array(path, d, key, ndim, dtype) if key in d else None
    except InputError:
        return None


def _from_smpl_dict(d: dict, path, source: str, skipped: tuple[str, ...] = ()) -> Body:
    """A body from an SMPL-family model's raw values; only the keys a body uses are converted."""
    d = {**{_ALIASES[k]: v for k, v in d.items() if k in _ALIASES}, **d}  # a real key wins over its alias
    d.update({k: SKIPPED for k in skipped if k not in d})
    template = _array(path, d, "v_template", 2)
    v = template.shape[0]
    faces = _array(path, d, "f", 2, None).astype(np.int64)
    kintree = _array(path, d, "kintree_table", 2, None).astype(np.int64)
    _check(path, kintree.shape[0] == 2, f"kintree_table has shape {kintree.shape}", "(2, K)")
    k = kintree.shape[1]
    order = kintree[1]
    _check(path, np.array_equal(np.sort(order), np.arange(k)), "kintree_table row 1 is not a permutation of 0..K-1")
    parents = np.empty(k, np.int64)
    parents[order] = kintree[0]
    # The root's parent is stored as uint32(-1) = 4294967295 (or -1 after conversions).
    parents[(parents >= k) | (parents < 0)] = -1
    family, names = FAMILIES.get(k, (None, tuple(f"joint_{j}" for j in range(k))))
    stored = _array(path, d, "shapedirs", 3)
    shape, expression = shape_columns(family, stored.shape[-1])
    shapedirs = stored[..., shape]
    reg = _array(path, d, "J_regressor", 2, np.float64)
    _check(path, reg.shape == (k, v), f"J_regressor {reg.shape} vs {k} joints and {v} vertices", f"({k}, {v})")
    weights = _array(path, d, "weights", 2)
    posedirs = _array(path, d, "posedirs", 3) if "posedirs" in d else np.zeros((v, 3, 9 * (k - 1)), np.float32)
    with np.errstate(over="ignore", invalid="ignore"):  # overflow -> inf, refused by validate()
        j_template = (reg @ template.astype(np.float64)).astype(np.float32)
        j_shapedirs = np.einsum("kv,vcb->kcb", reg, shapedirs.astype(np.float64)).astype(np.float32)
    mirror = _optional(path, d, "vert_sym_idxs", 1, np.int32)
    if mirror is not None and not (mirror.shape == (v,) and mirror.min() >= 0 and mirror.max() < v
                                   and np.all(mirror[mirror] == np.arange(v))):
        mirror = None
    info = {"source": source, "units": "m", "up": "+y", "forward": "+z", "file": os.path.basename(os.fspath(path))}
    if family is not None:
        info["model"] = family
    for key in ("bs_style", "bs_type"):
        if _text(d, key, path) is not None:
            info[key] = _text(d, key, path)
    found = _gender(d, path)
    if found is not None:
        info["gender"], info["gender_from"] = found
    exprdirs = j_exprdirs = None
    if expression.stop > expression.start:  # SMPL-X: kept apart, zero unless `with_expression` folds one in
        exprdirs = stored[..., expression]
        with np.errstate(over="ignore", invalid="ignore"):
            j_exprdirs = np.einsum("kv,vce->kce", reg, exprdirs.astype(np.float64)).astype(np.float32)
        info["expression_components"] = expression.stop - expression.start
    for key, side in (("hands_meanl", "left"), ("hands_meanr", "right")):
        mean = _optional(path, d, key, 1, np.float32)
        if mean is not None and mean.shape == (45,):  # smplx adds it to the hand pose unless flat_hand_mean
            info[f"hands_mean_{side}"] = [float(x) for x in mean]
    if skipped:
        info["skipped_keys"] = sorted(skipped)
    info["zero_posedirs"] = not bool(np.any(posedirs))
    body = Body(
        template=template, faces=faces.astype(np.int32), shapedirs=shapedirs, posedirs=posedirs,
        j_template=j_template, j_shapedirs=j_shapedirs, weights=weights, mirror_vertices=mirror,
        mirror_joints=None if family is None else mirror_joint_map(names), tpose=None, exprdirs=exprdirs,
        j_exprdirs=j_exprdirs,
        parents=tuple(int(p) for p in parents), joint_names=names, meta=make_meta(info),
    )
    return validate(body, path)


def _converted(fn, d: dict, path, *args) -> Body:
    """fn(d, path, *args), with any numpy/conversion failure on damaged values as one InputError.

    The readers check what they can by name first; what is left (an object array where numbers
    belong, an int overflow, a broken sparse layout) surfaces as a library exception somewhere
    inside the conversion, and is a property of the file, not a bug.
    """
    try:
        return fn(d, path, *args)
    except InputError:
        raise
    except (ValueError, TypeError, KeyError, IndexError, AttributeError, OverflowError, MemoryError) as err:
        raise InputError(path, f"malformed body model ({describe(err)})") from None


def _load_pickle(path) -> Body:
    return _converted(_from_smpl_dict, read_pickle(path), path, "smpl-pkl")


def _load_npz(path) -> Body:
    with open_npz(path, "an SMPL-family model .npz or a jsoft body .npz") as z:
        names = set(z.keys) | set(z.skipped)
        if "format" in names:
            d, source = z.read(), None
        elif names & {"v_template", "default_v", "template_v"}:
            d, source = z.read(_SMPL_KEYS), "smpl-npz"
        else:
            raise InputError(path, "unknown body file layout (no 'format' and no 'v_template' key)",
                             "a jsoft body .npz or an SMPL / SMPL+H / SMPL-X model .npz")
        skipped = z.skipped
    if source is None:
        fmt = str(d["format"]) if "format" in d else "an object array"
        _check(path, fmt == FORMAT, f"unknown body format '{fmt[:40]}'", FORMAT)
        return _converted(_from_jsoft_dict, d, path)
    return _converted(_from_smpl_dict, d, path, source, skipped)


def _from_jsoft_dict(d: dict, path) -> Body:
    arrays = {key: _array(path, d, key) for key in ("template", "shapedirs", "posedirs", "j_template", "j_shapedirs", "weights")}
    faces = _array(path, d, "faces", 2, None).astype(np.int32)
    parents = tuple(int(p) for p in _array(path, d, "parents", 1, None))
    names = tuple(str(n) for n in d.get("joint_names", [f"joint_{j}" for j in range(len(parents))]))
    try:
        info = json.loads(str(d.get("meta_json", "{}")))
    except (json.JSONDecodeError, RecursionError) as err:
        raise InputError(path, f"meta_json is not valid JSON ({describe(err)})") from None
    _check(path, isinstance(info, dict), f"meta_json holds a {type(info).__name__}", "a JSON object")
    optional = {}
    for key, dtype in (("mirror_vertices", np.int32), ("mirror_joints", np.int32), ("tpose", np.float32),
                       ("exprdirs", np.float32), ("j_exprdirs", np.float32)):
        optional[key] = _array(path, d, key, None, dtype) if key in d else None
    info["zero_posedirs"] = not bool(np.any(arrays["posedirs"]))
    body = Body(faces=faces, parents=parents, joint_names=names, meta=make_meta(info), **arrays, **optional)
    return validate(body, path)


def load(path) -> Body:
    """Read a body model: an SMPL / SMPL+H / SMPL-X .pkl or .npz, or a jsoft body .npz.

    SMPL-family bodies get the family's joint names (24 / 52 / 55 joints, as smplx names them) and
    the shape blend shapes as betas (SMPL-X's expression ones are kept apart in `exprdirs`: zero
    expression unless `jsoft.body.with_expression` folds one in); `info` records
    the model, gender, skipped object keys and the expression size. See docs/model-files.md.
    """
    path = os.fspath(path)
    head = read_bytes(path, "a body model file (.pkl or .npz)", limit=4)
    if head[:2] == b"PK":
        return _load_npz(path)
    if head[:1] == b"\x80" or path.lower().endswith(".pkl"):
        return _load_pickle(path)
    raise InputError(path, "unknown body file format", "an SMPL .pkl (pickle) or a .npz archive")


def save(body: Body, path) -> None:
    """Write the body as a jsoft body .npz (atomically: a partial file never replaces a good one)."""
    body = to_numpy(body)
    info = body.info
    info.pop("zero_posedirs", None)
    out = {
        "format": np.asarray(FORMAT),
        "template": body.template.astype(np.float32),
        "faces": body.faces.astype(np.int32),
        "shapedirs": body.shapedirs.astype(np.float32),
        "posedirs": body.posedirs.astype(np.float32),
        "j_template": body.j_template.astype(np.float32),
        "j_shapedirs": body.j_shapedirs.astype(np.float32),
        "weights": body.weights.astype(np.float32),
        "parents": np.asarray(body.parents, np.int32),
        "joint_names": np.asarray(body.joint_names, dtype=str),
        "meta_json": np.asarray(json.dumps(info, sort_keys=True)),
    }
    for key in ("mirror_vertices", "mirror_joints"):
        if getattr(body, key) is not None:
            out[key] = getattr(body, key).astype(np.int32)
    for key in ("tpose", "exprdirs", "j_exprdirs"):
        if getattr(body, key) is not None:
            out[key] = getattr(body, key).astype(np.float32)
    save_npz(path, out)
