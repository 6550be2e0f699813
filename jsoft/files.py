"""File helpers shared by the readers and writers: one-line errors in, atomic writes out.

    arrays = read_npz(path, "an AMASS sequence")     # dict of arrays, or InputError naming the file
    save_npz(path, arrays)                            # temp file + rename: never half-written
    write_text(path, text)
    write_json(path, {"mm": np.float32(2.5), "cfg": config})   # numpy, NamedTuples -> JSON
    write_bytes(path, data)                           # the atomic write every writer above uses

Reading: a damaged archive can fail anywhere inside numpy/zipfile/zlib (BadZipFile, zlib.error,
a tokenizer error in the .npy header, NotImplementedError for an odd zip version, ...). Which one
is an accident of where the damage sits, so every failure while *decoding the container* becomes
one InputError; what the arrays mean is checked by each reader afterwards.
"""
from __future__ import annotations

import io
import json
import os
import tempfile
from collections.abc import Callable
from typing import Any

import numpy as np

from jsoft.errors import InputError, describe

__all__ = ["read_bytes", "read_npz", "save_npz", "to_jsonable", "write_bytes", "write_json", "write_text"]


def read_bytes(path: str | os.PathLike, expected: str | None = None, limit: int = -1) -> bytes:
    """The file's bytes (the first `limit` when given), or InputError for a missing, folder or unreadable path."""
    try:
        with open(path, "rb") as f:
            return f.read(limit)
    except FileNotFoundError:
        raise InputError(path, "cannot read: no such file", expected) from None
    except IsADirectoryError:
        raise InputError(path, "cannot read: it is a folder", expected) from None
    except OSError as err:
        raise InputError(path, f"cannot read ({err.strerror or describe(err)})", expected) from None


def read_npz(path: str | os.PathLike, expected: str | None = None) -> dict[str, np.ndarray]:
    """Every array of an .npz archive (object arrays refused: a data file must not run code)."""
    if read_bytes(path, expected, limit=2) != b"PK":
        raise InputError(path, "not a readable .npz archive (no zip signature)", expected)
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except MemoryError:
        raise InputError(path, "an array header asks for more memory than there is (corrupt file?)", expected) from None
    except Exception as err:  # noqa: BLE001 - see the module docstring: any decode failure is a bad file
        raise InputError(path, f"damaged .npz archive ({describe(err)})", expected) from None


def save_npz(path: str | os.PathLike, arrays: dict, compressed: bool = True) -> None:
    """Write arrays as .npz atomically (built in memory, then `write_bytes`: temp file, fsync, rename)."""
    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    write_bytes(path, buf.getvalue())


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write UTF-8 text atomically."""
    write_bytes(path, text.encode("utf-8"))


def write_json(path: str | os.PathLike, obj: Any, *, indent: int | None = 2) -> None:
    """Write `obj` as JSON atomically (`to_jsonable` first: numpy, JAX and NamedTuples become JSON)."""
    text = json.dumps(to_jsonable(obj), indent=indent)
    write_bytes(path, (text + "\n").encode("utf-8"))


def to_jsonable(obj: Any, *, where: str = "", str_keys: bool = True, default: Callable[[Any], Any] | None = None) -> Any:
    """A copy in plain JSON types: NamedTuples -> dicts, tuples -> lists, numpy / JAX scalars and arrays ->
    numbers and lists. Dict keys become str (`str_keys=False`: a non-str key is a TypeError). Anything else
    goes through `default` (e.g. `repr`), or is a TypeError naming where it sits in `obj`."""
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
                if not str_keys:
                    raise TypeError(f"key {where}/{k!r} is not a string")
                k = str(k)
            out[k] = to_jsonable(v, where=f"{where}/{k}", str_keys=str_keys, default=default)
        return out
    if isinstance(obj, tuple) and hasattr(obj, "_asdict"):
        return to_jsonable(obj._asdict(), where=where, str_keys=str_keys, default=default)
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v, where=f"{where}[{i}]", str_keys=str_keys, default=default) for i, v in enumerate(obj)]
    if isinstance(obj, np.generic) or (hasattr(obj, "__array__") and not isinstance(obj, bytes)):
        return np.asarray(obj).tolist()
    if default is not None:
        return default(obj)
    raise TypeError(f"value at {where or '/'} ({type(obj).__name__}) is not JSON-able")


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


