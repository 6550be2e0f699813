"""Reading SMPL-family `.pkl` model files without chumpy or scipy, and without running code.

The official files are Python-2 pickles (protocol 0 or 2) of a dict holding numpy arrays, chumpy `Ch`
objects and scipy.sparse matrices; converted files are Python-3 pickles up to protocol 5. A restricted
unpickler builds numpy arrays and a few builtins, maps chumpy and scipy.sparse classes to stand-ins
that keep the raw pickled state, and turns every other global into an inert `_Refused` stand-in that
is never called. `plain` converts one stored value to an ndarray / str when a reader uses it, so a key
the body does not use can hold anything. See docs/model-files.md.
"""
from __future__ import annotations

import functools
import io as _io
import pickle

import numpy as np

from jsoft.errors import InputError, describe
from jsoft.files import read_bytes

# Largest dense matrix we build from a sparse one (SMPL-X's J_regressor: 55 x 10475 = 0.6 M entries). A
# damaged shape field must give an error, not a many-gigabyte allocation.
_MAX_DENSE = 50_000_000
_CLEAN_CHUMPY = ("convert it once where chumpy is installed: load the pickle and re-save every chumpy value "
                 "as np.array(value), e.g. with smplx's tools/clean_ch.py")
SKIPPED = object()  # a stored value that is never decoded (an .npz object array): `plain` refuses it


class _ChumpyStandIn:
    """Replaces a chumpy class: keeps the pickled state; only a plain `chumpy.ch.Ch` holds an array ('x')."""

    _what = "chumpy.ch.Ch"

    def __setstate__(self, state):
        self.state = state

    def array(self, name, path):
        # A loop, not recursion: a damaged pickle can make an object wrap itself.
        obj = self
        for _ in range(32):
            if obj._what != "chumpy.ch.Ch":
                raise InputError(path, f"'{name}' is a chumpy expression ({obj._what}), not a stored array",
                                 f"plain arrays: {_CLEAN_CHUMPY}")
            state = getattr(obj, "state", None)
            x = state.get("x") if isinstance(state, dict) else None
            if not isinstance(x, _ChumpyStandIn):
                if x is None:
                    break
                return np.asarray(x)
            obj = x
        raise ValueError(f"chumpy {name} has no 'x' array")


@functools.lru_cache(maxsize=None)
def _chumpy_class(what: str):
    return type("_ChumpyStandIn", (_ChumpyStandIn,), {"_what": what})


class _Refused:
    """Stands in for any other class or function a pickle names: never called, only recorded.

    An unused key may hold anything (the reader ignores it); a used key holding one is refused.
    """

    _what = "?"

    def __init__(self, *args, **kwargs):
        pass

    def __setstate__(self, state):
        pass

    def __setitem__(self, key, value):  # SETITEMS / APPENDS on a stand-in built by REDUCE
        pass

    def append(self, value):
        pass

    def extend(self, values):
        pass


@functools.lru_cache(maxsize=None)
def _refused_class(what: str):
    return type("_Refused", (_Refused,), {"_what": what})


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


def _reconstruct(subtype, shape, dtype):
    """numpy's ndarray unpickling entry point, limited to ndarray (a stand-in subtype becomes ndarray)."""
    ok = isinstance(subtype, type) and issubclass(subtype, np.ndarray)
    return np.ndarray.__new__(subtype if ok else np.ndarray, shape, dtype)


def _frombuffer(buf, dtype, shape, order):
    """numpy's protocol-5 ndarray entry point (numpy._core.numeric._frombuffer), numbers only."""
    dtype = np.dtype(dtype)
    if dtype.hasobject:
        raise pickle.UnpicklingError("an object array inside a model file")
    return np.frombuffer(buf, dtype=dtype).reshape(shape, order=order)


class _SmplUnpickler(pickle.Unpickler):
    """Only numpy arrays, builtins and the chumpy/scipy stand-ins are constructed: an SMPL file is data.

    Python 2 names (numpy.core, copy_reg, __builtin__) and numpy 2 names (numpy._core) are both
    accepted. Any other global becomes a `_Refused` stand-in: harmless where the key is unused,
    refused by name where the body needs it.
    """

    _SAFE_NUMPY = {("numpy", "ndarray"), ("numpy", "dtype"), ("numpy", "float64"), ("numpy", "int64"),
                   ("numpy", "float32"), ("numpy", "int32"), ("numpy.core.multiarray", "scalar"),
                   ("numpy._core.multiarray", "scalar")}

    def find_class(self, module, name):
        if module.startswith("chumpy"):
            return _chumpy_class(f"{module}.{name}")
        if module.startswith("scipy.sparse"):
            kind = "csr" if "csr" in name else "coo" if "coo" in name else "csc"
            return _sparse_class(kind)
        if (module, name) in self._SAFE_NUMPY:
            return super().find_class(module, name)
        if module in ("numpy.core.multiarray", "numpy._core.multiarray") and name == "_reconstruct":
            return _reconstruct
        if module in ("numpy.core.numeric", "numpy._core.numeric") and name == "_frombuffer":
            return _frombuffer
        if module in ("copy_reg", "copyreg") and name == "_reconstructor":
            import copyreg

            return copyreg._reconstructor
        if module == "_codecs" and name == "encode":  # how protocol 2 stores bytes written by Python 3
            import _codecs

            return _codecs.encode
        if module in ("__builtin__", "builtins") and name in ("object", "set", "frozenset", "slice", "complex", "bytearray"):
            import builtins

            return getattr(builtins, name)
        return _refused_class(f"{module}.{name}")


def plain(value, name, path):
    """A stored value as a plain ndarray/str: chumpy -> array, sparse -> dense, bytes/0-d -> str."""
    if value is SKIPPED:
        raise InputError(path, f"'{name}' is stored as an object array (a pickled Python object), which is never unpickled",
                         f"'{name}' as a plain numeric array")
    if isinstance(value, _Refused):
        raise InputError(path, f"'{name}' is a {value._what} object: refusing to load {value._what} from a model file",
                         "numpy arrays")
    if isinstance(value, _ChumpyStandIn):
        return value.array(name, path)
    if isinstance(value, _SparseStandIn):
        return value.array(name)
    if isinstance(value, bytes):
        return value.decode("latin1")
    if isinstance(value, np.ndarray) and value.dtype.kind in "SU" and value.ndim == 0:
        v = value.item()
        return v.decode("latin1") if isinstance(v, bytes) else v
    return value


def read_pickle(path) -> dict:
    """The dict an SMPL-family .pkl holds, values as stored (stand-ins included: see `plain`)."""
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
    return d
