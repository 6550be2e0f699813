"""Checkpoints: msgpack param trees in the `flax.serialization` layout, with a metadata block.

A checkpoint file is ONE msgpack map, readable by `flax.serialization.msgpack_restore` and by plain
`msgpack` with an ext hook:

    {"__jsoft__": {"format": "jsoft.checkpoint", "version": 1, "sha256": "<hex>"},
     "meta":   {... JSON-able ...},      # format version, config, step, anything the writer wants
     "params": {... nested str-keyed dicts, arrays as msgpack ext type 1 ...}}

Arrays are ext type 1 whose payload is msgpack of (shape, dtype name, raw C-order bytes), as flax
writes them; numpy scalars written by flax (ext type 3) are read too. "sha256" is over the bytes of
the file after the header entry (the "meta" and "params" entries), so a truncated or byte-flipped
file is detected instead of loading silently wrong numbers. Files are written atomically (temp
file in the same folder, fsync, os.replace), so a crash leaves the previous file intact.

Leaves may be arrays (numpy, JAX, any dtype numpy knows, bfloat16 included), Python scalars,
strings, bytes or None; containers must be dicts with string keys. Loaded arrays are numpy arrays.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from typing import Any

import msgpack
import numpy as np

from jsoft.errors import InputError

FORMAT = "jsoft.checkpoint"
VERSION = 1
_HEADER_KEY = "__jsoft__"
_EXT_NDARRAY = 1  # flax.serialization._MsgpackExtType.ndarray
_EXT_NPSCALAR = 3  # flax.serialization._MsgpackExtType.npscalar
_EXPECTED = "a jsoft checkpoint written by jsoft.checkpoint.save"


# ---------------------------------------------------------------------------------------------
# atomic writes

def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write `data` to `path` atomically: readers see the old file or the new one, never a part.

    The bytes go to a temp file in the same folder (so the rename cannot cross file systems), are
    fsync'ed, then `os.replace`d over `path`; the folder is fsync'ed so the rename itself survives
    a power cut. On any error the temp file is removed and `path` is left as it was.
    """
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix="." + os.path.basename(path) + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        # mkstemp creates 0600; give the file the permissions a plain open() would have.
        mode = os.stat(path).st_mode & 0o777 if os.path.exists(path) else 0o644
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    _fsync_dir(folder)


def _fsync_dir(folder: str) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # e.g. Windows cannot open folders; the rename is still atomic there
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _plain(obj: Any) -> Any:
    """JSON-ready copy: NamedTuples -> dicts, tuples -> lists, numpy/JAX scalars and arrays -> numbers/lists."""
    if isinstance(obj, dict):
        return {k if isinstance(k, str) else str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, tuple) and hasattr(obj, "_asdict"):
        return _plain(obj._asdict())
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    if hasattr(obj, "__array__") and not isinstance(obj, (str, bytes)):
        return np.asarray(obj).tolist()
    return obj


def write_json(path: str | os.PathLike, obj: Any, *, indent: int | None = 2) -> None:
    """Write `obj` as JSON to `path` atomically; numpy/JAX scalars and arrays become numbers/lists,
    NamedTuples (configs) objects. Other non-JSON types raise TypeError before anything is written."""
    text = json.dumps(_plain(obj), indent=indent)
    write_bytes(path, (text + "\n").encode("utf-8"))


# ---------------------------------------------------------------------------------------------
# encoding

def _to_jsonable(obj: Any, where: str) -> Any:
    """Meta as plain JSON types (numpy scalars -> Python, tuples -> lists, NamedTuples -> dicts)."""
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj)
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            if not isinstance(k, str):
                raise TypeError(f"checkpoint meta key {where}/{k!r} is not a string")
            out[k] = _to_jsonable(v, f"{where}/{k}")
        return out
    if isinstance(obj, tuple) and hasattr(obj, "_asdict"):
        return _to_jsonable(obj._asdict(), where)
    if isinstance(obj, (list, tuple)):
        return [_to_jsonable(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, np.ndarray) and obj.ndim == 0:
        return _to_jsonable(obj.item(), where)
    raise TypeError(f"checkpoint meta value at {where or '/'} ({type(obj).__name__}) is not JSON-able")


def _encode_tree(tree: Any, where: str) -> Any:
    """Params as msgpack-native containers with arrays as ext type 1."""
    if isinstance(tree, dict):
        out = {}
        for k, v in tree.items():
            if not isinstance(k, str):
                raise TypeError(f"checkpoint param key {where}/{k!r} is not a string (only str-keyed dicts)")
            out[k] = _encode_tree(v, f"{where}/{k}")
        return out
    if tree is None or isinstance(tree, (bool, int, float, str, bytes)) and not isinstance(tree, np.generic):
        return tree
    if isinstance(tree, (list, tuple)):
        raise TypeError(f"checkpoint params at {where or '/'} are a {type(tree).__name__}; "
                        "use dicts keyed '0', '1', ... so the tree round-trips")
    try:
        arr = np.asarray(tree)
    except Exception as err:  # noqa: BLE001 - report what could not be stored
        raise TypeError(f"checkpoint param at {where or '/'} ({type(tree).__name__}) is not an array") from err
    if arr.dtype == object:
        raise TypeError(f"checkpoint param at {where or '/'} has dtype object")
    arr = arr if arr.flags.c_contiguous else arr.copy(order="C")  # ascontiguousarray would make 0-d 1-d
    payload = msgpack.packb((list(arr.shape), arr.dtype.name, arr.tobytes()), use_bin_type=True)
    return msgpack.ExtType(_EXT_NDARRAY, payload)


def _pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def dumps(params: Any, meta: dict | None = None) -> bytes:
    """The bytes of a checkpoint file (see the module docstring)."""
    body = b"".join([_pack("meta"), _pack(_to_jsonable(dict(meta or {}), "")),
                     _pack("params"), _pack(_encode_tree(params, ""))])
    header = {"format": FORMAT, "version": VERSION, "sha256": hashlib.sha256(body).hexdigest()}
    # A 3-entry map written by hand: header first, so its end (where the hashed bytes begin) is
    # found by a streaming parse without re-serialising anything.
    return b"\x83" + _pack(_HEADER_KEY) + _pack(header) + body


def save(path: str | os.PathLike, params: Any, meta: dict | None = None) -> None:
    """Write `params` (nested str-keyed dicts of arrays) and JSON-able `meta` to `path` atomically."""
    write_bytes(path, dumps(params, meta))


# ---------------------------------------------------------------------------------------------
# decoding

def _dtype(name: Any, path: str) -> np.dtype:
    if isinstance(name, bytes):
        name = name.decode("ascii", "replace")
    if not isinstance(name, str):
        raise InputError(path, f"array dtype is a {type(name).__name__}", "a dtype name")
    try:
        import ml_dtypes  # ships with jax; knows bfloat16, float8_*, int4

        dtype = np.dtype(getattr(ml_dtypes, name)) if hasattr(ml_dtypes, name) else np.dtype(name)
    except (TypeError, ValueError):
        raise InputError(path, f"unknown array dtype {name!r}", "a numpy dtype name") from None
    if dtype.hasobject or dtype.itemsize == 0:
        raise InputError(path, f"unsupported array dtype {name!r}", "a numeric dtype")
    return dtype


def _decode_array(data: bytes, path: str, where: str) -> np.ndarray:
    try:
        shape, name, buf = msgpack.unpackb(data, raw=False)
    except Exception:  # noqa: BLE001 - any parse failure of the payload is a corrupt file
        raise InputError(path, f"corrupt array at {where or '/'}", _EXPECTED) from None
    dtype = _dtype(name, path)
    if (not isinstance(shape, list) or not all(isinstance(s, int) and s >= 0 for s in shape)
            or not isinstance(buf, bytes)):
        raise InputError(path, f"corrupt array header at {where or '/'}", "(shape, dtype, bytes)")
    if math.prod(shape) * dtype.itemsize != len(buf):
        raise InputError(path, f"array at {where or '/'} has {len(buf)} bytes for shape {tuple(shape)} "
                         f"{dtype.name}", f"{math.prod(shape) * dtype.itemsize} bytes")
    return np.frombuffer(buf, dtype).reshape(shape).copy()


def _decode_tree(obj: Any, path: str, where: str = "") -> Any:
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            if not isinstance(k, str):
                raise InputError(path, f"non-string key {k!r} at {where or '/'}", "string keys")
            out[k] = _decode_tree(v, path, f"{where}/{k}")
        return out
    if isinstance(obj, msgpack.ExtType):
        if obj.code == _EXT_NDARRAY:
            return _decode_array(obj.data, path, where)
        if obj.code == _EXT_NPSCALAR:
            arr = _decode_array(obj.data, path, where)
            return arr.reshape(())[()] if arr.size == 1 else arr
        raise InputError(path, f"unknown msgpack ext type {obj.code} at {where or '/'}", "ext type 1 (ndarray)")
    if isinstance(obj, list):
        return [_decode_tree(v, path, f"{where}[{i}]") for i, v in enumerate(obj)]
    return obj


def loads(data: bytes, path: str | os.PathLike = "<bytes>") -> tuple[dict, dict]:
    """Parse checkpoint bytes -> (params, meta); InputError naming `path` if they are not one."""
    path = os.fspath(path)
    unpacker = msgpack.Unpacker(raw=False, strict_map_key=True, max_buffer_size=max(len(data), 1))
    unpacker.feed(data)
    try:
        n = unpacker.read_map_header()
        key = unpacker.unpack()
        header = unpacker.unpack()
        start = unpacker.tell()
    except Exception:  # noqa: BLE001 - msgpack raises many types for bad input
        raise InputError(path, "not a jsoft checkpoint (no readable msgpack header)", _EXPECTED) from None
    if key != _HEADER_KEY or not isinstance(header, dict) or header.get("format") != FORMAT:
        raise InputError(path, "not a jsoft checkpoint (missing the '__jsoft__' header)", _EXPECTED)
    version = header.get("version")
    if not isinstance(version, int) or version < 1:
        raise InputError(path, f"bad checkpoint format version {version!r}", f"an integer 1..{VERSION}")
    if version > VERSION:
        raise InputError(path, f"checkpoint format version {version} is newer than this jsoft reads",
                         f"version <= {VERSION}; upgrade jsoft")
    if n != 3:
        raise InputError(path, f"checkpoint map has {n} entries", "3 (__jsoft__, meta, params)")
    if hashlib.sha256(memoryview(data)[start:]).hexdigest() != header.get("sha256"):
        raise InputError(path, "checkpoint is truncated or corrupted (checksum mismatch)",
                         "the bytes jsoft.checkpoint.save wrote; re-create it or use an older checkpoint")
    try:
        rest = {}
        for _ in range(2):
            k = unpacker.unpack()
            rest[k] = unpacker.unpack()
    except Exception:  # noqa: BLE001
        raise InputError(path, "checkpoint body is unreadable", _EXPECTED) from None
    if set(rest) != {"meta", "params"}:
        raise InputError(path, f"checkpoint entries {sorted(map(str, rest))}", "meta and params")
    if not isinstance(rest["meta"], dict):
        raise InputError(path, "checkpoint meta is not a map", "a JSON-able dict")
    return _decode_tree(rest["params"], path), _decode_tree(rest["meta"], path)


def load(path: str | os.PathLike) -> tuple[dict, dict]:
    """Read a checkpoint -> (params, meta); params are numpy arrays in their stored dtypes.

    Raises InputError (one line: the file, what is wrong, what was expected) for a missing,
    truncated, corrupted or foreign file.
    """
    from jsoft.files import read_bytes

    return loads(read_bytes(path, _EXPECTED), path)
