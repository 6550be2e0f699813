"""Reading and writing body model files.

Formats:
  * the official SMPL `.pkl` (Python-2 pickles holding chumpy `Ch` objects and a scipy.sparse csc
    J_regressor), read WITHOUT chumpy or scipy: a restricted unpickler maps those classes to small
    stand-ins that keep the raw arrays;
  * SMPL `.npz` (smplx / human_body_prior layout: dense J_regressor, kintree_table);
  * jsoft's own body `.npz` (`format` = "jsoft-body-1"), written by `save`.
Every problem raises `InputError` naming the file; nothing is returned half-loaded.
"""
from __future__ import annotations

import io as _io
import json
import os
import pickle

import numpy as np

from jsoft.body.model import Body, make_meta, to_numpy
from jsoft.errors import InputError, describe
from jsoft.files import read_bytes, read_npz, save_npz

FORMAT = "jsoft-body-1"
SMPL_JOINT_NAMES = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2", "left_ankle",
    "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar", "right_collar", "head",
    "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
    "left_hand", "right_hand",
)
# Largest dense joint regressor we build from a sparse one (SMPL-X: 55 x 10475 = 0.6 M entries). A damaged
# shape field must give an error, not a many-gigabyte allocation.
_MAX_DENSE = 50_000_000
# Old key names accepted by the official SMPL loader.
_ALIASES = {"default_v": "v_template", "template_v": "v_template", "joint_regressor": "J_regressor",
            "blendshapes": "posedirs", "joints": "J"}


# ---------------------------------------------------------------------------------------------------
# Pickle stand-ins


class _ChumpyStandIn:
    """Replaces chumpy.ch.Ch (and its subclasses): keeps the wrapped array from the pickled state."""

    def __setstate__(self, state):
        self.state = state

    def array(self):
        # A loop, not recursion: a damaged pickle can make an object wrap itself.
        obj = self
        for _ in range(32):
            state = getattr(obj, "state", None)
            state = state if isinstance(state, dict) else {}
            key = next((k for k in ("x", "a", "r") if k in state), None)
            if key is None:
                break
            if not isinstance(state[key], _ChumpyStandIn):
                return np.asarray(state[key])
            obj = state[key]
        raise ValueError("a chumpy object without an 'x' array")


class _SparseStandIn:
    """Replaces scipy.sparse csc/csr/coo matrices: keeps data/indices/indptr/shape, densifies on demand."""

    def __init__(self, *args, **kwargs):
        self.state = {}

    def __setstate__(self, state):
        self.state = state if isinstance(state, dict) else {}

    def array(self, name):
        st = self.state
        shape = tuple(int(s) for s in st.get("_shape", st.get("shape", ())))
        if len(shape) != 2 or min(shape) < 0 or shape[0] * shape[1] > _MAX_DENSE:
            raise ValueError(f"sparse {name} has shape {shape}, not a 2-D matrix of a body model's size")
        data = np.asarray(st["data"], np.float64)
        if "indptr" in st:
            indices, indptr = np.asarray(st["indices"]).astype(np.int64), np.asarray(st["indptr"]).astype(np.int64)
            csr = self._kind == "csr"
            major, minor = (shape[0], shape[1]) if csr else (shape[1], shape[0])
            # Negative indices would wrap around silently in numpy: check the whole layout first.
            if (indptr.shape != (major + 1,) or indptr[0] != 0 or np.any(np.diff(indptr) < 0)
                    or indptr[-1] != len(data) or indices.shape != data.shape
                    or (len(indices) and (indices.min() < 0 or indices.max() >= minor))):
                raise ValueError(f"sparse {name} has inconsistent data/indices/indptr for shape {shape}")
            out = np.zeros(shape)
            for k in range(len(indptr) - 1):
                lo, hi = int(indptr[k]), int(indptr[k + 1])
                if csr:
                    out[k, indices[lo:hi]] = data[lo:hi]
                else:
                    out[indices[lo:hi], k] = data[lo:hi]
            return out
        if "row" in st and "col" in st:
            row, col = np.asarray(st["row"]).astype(np.int64), np.asarray(st["col"]).astype(np.int64)
            if (row.shape != data.shape or col.shape != data.shape
                    or (len(row) and (row.min() < 0 or row.max() >= shape[0] or col.min() < 0 or col.max() >= shape[1]))):
                raise ValueError(f"sparse {name} has row/col indices outside its shape {shape}")
            out = np.zeros(shape)
            np.add.at(out, (row, col), data)
            return out
        raise ValueError(f"sparse {name} has an unknown layout")


def _sparse_class(kind: str):
    return type(f"_{kind}StandIn", (_SparseStandIn,), {"_kind": kind})


class _SmplUnpickler(pickle.Unpickler):
    """Only numpy, builtins and the chumpy/scipy stand-ins may be constructed: an SMPL file is data."""

    _SAFE_NUMPY = {("numpy", "ndarray"), ("numpy", "dtype"), ("numpy.core.multiarray", "_reconstruct"),
                   ("numpy._core.multiarray", "_reconstruct"), ("numpy.core.multiarray", "scalar"),
                   ("numpy._core.multiarray", "scalar"), ("numpy", "float64"), ("numpy", "int64")}

    def find_class(self, module, name):
        if module.startswith("chumpy"):
            return _ChumpyStandIn
        if module.startswith("scipy.sparse"):
            kind = "csr" if "csr" in name else "coo" if "coo" in name else "csc"
            return _sparse_class(kind)
        if (module, name) in self._SAFE_NUMPY:
            return super().find_class(module, name)
        if module in ("copy_reg", "copyreg") and name == "_reconstructor":
            import copyreg

            return copyreg._reconstructor
        if module == "_codecs" and name == "encode":  # how protocol 2 stores bytes written by Python 3
            import _codecs

            return _codecs.encode
        if module in ("__builtin__", "builtins") and name in ("object", "set", "frozenset", "slice", "complex", "bytearray"):
            import builtins

            return getattr(builtins, name)
        raise pickle.UnpicklingError(f"refusing to load {module}.{name} from a model file")


def _plain(value, name):
    """A pickled value as a plain ndarray/str: chumpy -> array, sparse -> dense, bytes/0-d -> str."""
    if isinstance(value, _ChumpyStandIn):
        return value.array()
    if isinstance(value, _SparseStandIn):
        return value.array(name)
    if isinstance(value, bytes):
        return value.decode("latin1")
    if isinstance(value, np.ndarray) and value.dtype.kind in "SU" and value.ndim == 0:
        v = value.item()
        return v.decode("latin1") if isinstance(v, bytes) else v
    return value


# ---------------------------------------------------------------------------------------------------
# Validation


def _check(path, cond, problem, expected=None):
    if not cond:
        raise InputError(path, problem, expected)


def _array(path, d, key, ndim=None, dtype=np.float32):
    if key not in d:
        raise InputError(path, f"missing key '{key}'", "a body model with " + ", ".join(sorted(d)) + f" and '{key}'")
    try:
        a = np.asarray(d[key])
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
    return body


# ---------------------------------------------------------------------------------------------------
# Readers


def _from_smpl_dict(d: dict, path, source: str) -> Body:
    d = {_ALIASES.get(k, k): v for k, v in d.items()}
    d = {k: _plain(v, k) for k, v in d.items()}
    template = _array(path, d, "v_template", 2)
    v = template.shape[0]
    faces = _array(path, d, "f", 2, None).astype(np.int64)
    shapedirs = _array(path, d, "shapedirs", 3)
    kintree = _array(path, d, "kintree_table", 2, None).astype(np.int64)
    _check(path, kintree.shape[0] == 2, f"kintree_table has shape {kintree.shape}", "(2, K)")
    parents = kintree[0].copy()
    # The root's parent is stored as uint32(-1) = 4294967295 (or -1 after conversions).
    parents[(parents >= kintree.shape[1]) | (parents < 0)] = -1
    order = kintree[1]
    _check(path, np.array_equal(order, np.arange(len(order))), "kintree_table row 1 is not 0..K-1")
    k = len(parents)
    reg = _array(path, d, "J_regressor", 2, np.float64)
    _check(path, reg.shape == (k, v), f"J_regressor {reg.shape} vs {k} joints and {v} vertices", f"({k}, {v})")
    weights = _array(path, d, "weights", 2)
    posedirs = _array(path, d, "posedirs", 3) if "posedirs" in d else np.zeros((v, 3, 9 * (k - 1)), np.float32)
    with np.errstate(over="ignore", invalid="ignore"):  # overflow -> inf, refused by validate()
        j_template = (reg @ template.astype(np.float64)).astype(np.float32)
        j_shapedirs = np.einsum("kv,vcb->kcb", reg, shapedirs.astype(np.float64)).astype(np.float32)
    mirror = None
    if "vert_sym_idxs" in d:
        m = np.asarray(d["vert_sym_idxs"]).astype(np.int32)
        if m.shape == (v,) and m.min() >= 0 and m.max() < v and np.all(m[m] == np.arange(v)):
            mirror = m
    names = SMPL_JOINT_NAMES if k == 24 else tuple(f"joint_{j}" for j in range(k))
    mirror_joints = None
    if k == 24:
        mj = [names.index(n.replace("left_", "@").replace("right_", "left_").replace("@", "right_")) for n in names]
        mirror_joints = np.asarray(mj, np.int32)
    info = {"source": source, "units": "m", "up": "+y", "forward": "+z", "file": os.path.basename(os.fspath(path))}
    for key in ("bs_style", "bs_type", "gender"):
        if isinstance(d.get(key), str):
            info[key] = d[key]
    info["zero_posedirs"] = not bool(np.any(posedirs))
    body = Body(
        template=template, faces=faces.astype(np.int32), shapedirs=shapedirs, posedirs=posedirs,
        j_template=j_template, j_shapedirs=j_shapedirs, weights=weights, mirror_vertices=mirror,
        mirror_joints=mirror_joints, tpose=None, parents=tuple(int(p) for p in parents),
        joint_names=names, meta=make_meta(info),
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
    raw = read_bytes(path, "an SMPL .pkl")
    try:
        d = _SmplUnpickler(_io.BytesIO(raw), encoding="latin1").load()
    except MemoryError:
        raise InputError(path, "not a readable SMPL pickle (it asks for more memory than there is)") from None
    except Exception as err:  # noqa: BLE001 - the restricted unpickler builds only numpy/builtin objects,
        # so whatever fails while decoding (opcode, numpy state, codec, recursion) is a damaged file.
        raise InputError(path, f"not a readable SMPL pickle ({describe(err)})") from None
    if not isinstance(d, dict):
        raise InputError(path, f"the pickle holds a {type(d).__name__}", "a dict of SMPL model arrays")
    return _converted(_from_smpl_dict, d, path, "smpl-pkl")


def _load_npz(path) -> Body:
    d = read_npz(path, "an SMPL .npz or a jsoft body .npz")
    if "format" in d:
        fmt = str(d["format"])
        _check(path, fmt == FORMAT, f"unknown body format '{fmt[:40]}'", FORMAT)
        return _converted(_from_jsoft_dict, d, path)
    if "v_template" in d:
        return _converted(_from_smpl_dict, d, path, "smpl-npz")
    raise InputError(path, "unknown body file layout (no 'format' and no 'v_template' key)",
                     "a jsoft body .npz or an SMPL .npz")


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
    for key, dtype in (("mirror_vertices", np.int32), ("mirror_joints", np.int32), ("tpose", np.float32)):
        optional[key] = _array(path, d, key, None, dtype) if key in d else None
    info["zero_posedirs"] = not bool(np.any(arrays["posedirs"]))
    body = Body(faces=faces, parents=parents, joint_names=names, meta=make_meta(info), **arrays, **optional)
    return validate(body, path)


def load(path) -> Body:
    """Read a body model: SMPL .pkl, SMPL .npz (smplx / human_body_prior layout) or a jsoft body .npz."""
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
    if body.tpose is not None:
        out["tpose"] = body.tpose.astype(np.float32)
    save_npz(path, out)
