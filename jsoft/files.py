"""File helpers shared by the readers and writers: one-line errors in, atomic writes out.

    arrays = read_npz(path, "an AMASS sequence")     # dict of arrays, or InputError naming the file
    with open_npz(path, "a model") as z:              # lazy: arrays read on demand, object arrays
        v = z["v_template"]; z.skipped                #   skipped (never unpickled) and listed
    save_npz(path, arrays)                            # temp file + rename: never half-written
    write_text(path, text)
    write_json(path, {"mm": np.float32(2.5), "cfg": config})   # numpy, NamedTuples -> JSON
    write_bytes(path, data)                           # the atomic write every writer above uses

Reading: a damaged archive can fail anywhere inside numpy/zipfile/zlib (BadZipFile, zlib.error,
a tokenizer error in the .npy header, NotImplementedError for an odd zip version, ...). Which one
is an accident of where the damage sits, so every failure while *decoding the container* becomes
one InputError; what the arrays mean is checked by each reader afterwards. Object arrays are
never unpickled (a data file must not run code): the .npz readers skip them and list them.
"""
from __future__ import annotations

import io
import json
import os
import tempfile
import zipfile
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from jsoft.errors import InputError, describe

__all__ = ["NpzArchive", "open_npz", "read_bytes", "read_npz", "save_npz", "to_jsonable", "write_bytes", "write_json", "write_text"]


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


def read_npz(path: str | os.PathLike, expected: str | None = None, keys: Iterable[str] | None = None) -> dict[str, np.ndarray]:
    """The arrays of an .npz archive by name: all of them, or only `keys` (names it lacks are left out).

    Object arrays (pickled Python objects) are never unpickled: they are left out too. Use `open_npz`
    to learn which keys were skipped, or to read a few arrays of a large archive one at a time.
    """
    with open_npz(path, expected) as z:
        return z.read(keys)


def open_npz(path: str | os.PathLike, expected: str | None = None) -> "NpzArchive":
    """Open an .npz archive lazily: `with open_npz(p, "an AMASS sequence") as z: poses = z["poses"]`.

    Opening reads only the zip directory and each member's small .npy header; an array is read when
    it is asked for. Any failure to decode the container is one InputError naming the file.
    """
    if read_bytes(path, expected, limit=2) != b"PK":
        raise InputError(path, "not a readable .npz archive (no zip signature)", expected)
    return NpzArchive(path, expected)


class NpzArchive:
    """An open .npz archive (see `open_npz`): a read-only mapping from key to array, read on demand.

        z.keys            tuple of the plain array keys, in archive order
        z.skipped         tuple of keys never read: object arrays (pickles) and non-.npy members
        key in z, z[key], z.get(key, default), z.read(keys=None) -> dict
    `z[key]` of a skipped key is an InputError that says why; of an absent key a KeyError.
    """

    def __init__(self, path: str | os.PathLike, expected: str | None = None):
        self.path, self._expected = os.fspath(path), expected
        self._zip = None
        self._decoding(self._open)

    def _open(self) -> None:
        self._zip = zipfile.ZipFile(self.path)
        members, skipped = {}, []
        for info in self._zip.infolist():
            key = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
            with self._zip.open(info) as f:
                dtype = _npy_dtype(f)
            if dtype is None or dtype.hasobject:
                skipped.append(key)
            else:
                members[key] = info
        self._members, self.keys, self.skipped = members, tuple(members), tuple(skipped)

    def _decoding(self, fn: Callable[[], Any]) -> Any:
        """fn(), with any failure while decoding the container as one InputError (see the module docstring)."""
        try:
            return fn()
        except InputError:
            raise
        except MemoryError:
            self.close()
            raise InputError(self.path, "an array header asks for more memory than there is (corrupt file?)", self._expected) from None
        except Exception as err:  # noqa: BLE001 - any decode failure is a bad file
            self.close()
            raise InputError(self.path, f"damaged .npz archive ({describe(err)})", self._expected) from None

    def __contains__(self, key: object) -> bool:
        return key in self._members

    def __getitem__(self, key: str) -> np.ndarray:
        if key in self.skipped:
            raise InputError(self.path, f"'{key}' is not a plain array (an object array or other member), which is never unpickled",
                             self._expected)
        info = self._members[key]  # KeyError for an absent key, as a mapping does

        def read():
            with self._zip.open(info) as f:
                return np.lib.format.read_array(f, allow_pickle=False)

        return self._decoding(read)

    def get(self, key: str, default: Any = None) -> Any:
        return self[key] if key in self._members else default

    def read(self, keys: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        """The arrays named in `keys` that the archive holds (all plain arrays when None)."""
        return {k: self[k] for k in (self.keys if keys is None else keys) if k in self._members}

    def close(self) -> None:
        if self._zip is not None:
            self._zip.close()
            self._zip = None

    def __enter__(self) -> "NpzArchive":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _npy_dtype(f) -> np.dtype | None:
    """The dtype in an .npy header (the stream is left after the header), or None for a non-.npy member."""
    if f.read(6) != b"\x93NUMPY":
        return None
    major, minor = f.read(2)
    # Format 3.0 differs from 2.0 only in the header's text encoding (utf-8 field names).
    read_header = np.lib.format.read_array_header_1_0 if major == 1 else np.lib.format.read_array_header_2_0
    if (major, minor) not in ((1, 0), (2, 0), (3, 0)):
        raise ValueError(f"unknown .npy format version {major}.{minor}")
    return read_header(f)[2]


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

