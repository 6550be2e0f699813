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
import math
import os
from typing import Any

import msgpack
import numpy as np

from jsoft.errors import InputError
from jsoft.files import read_bytes, to_jsonable, write_bytes

FORMAT = "jsoft.checkpoint"
VERSION = 1
_HEADER_KEY = "__jsoft__"
_EXT_NDARRAY = 1  # flax.serialization._MsgpackExtType.ndarray
_EXT_NPSCALAR = 3  # flax.serialization._MsgpackExtType.npscalar
_EXPECTED = "a jsoft checkpoint written by jsoft.checkpoint.save"


# ---------------------------------------------------------------------------------------------
# encoding

def _meta(meta) -> Any:
    try:
        return to_jsonable(dict(meta or {}), str_keys=False)
    except TypeError as err:
        raise TypeError(f"checkpoint meta: {err}") from None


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
    body = b"".join([_pack("meta"), _pack(_meta(meta)),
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
    return loads(read_bytes(path, _EXPECTED), path)
