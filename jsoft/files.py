"""File helpers shared by the readers and writers: one-line errors in, atomic writes out.

    arrays = read_npz(path, "an AMASS sequence")     # dict of arrays, or InputError naming the file
    save_npz(path, arrays)                            # temp file + rename: never half-written
    write_text(path, text)

Reading: a damaged archive can fail anywhere inside numpy/zipfile/zlib (BadZipFile, zlib.error,
a tokenizer error in the .npy header, NotImplementedError for an odd zip version, ...). Which one
is an accident of where the damage sits, so every failure while *decoding the container* becomes
one InputError; what the arrays mean is checked by each reader afterwards.
"""
from __future__ import annotations

import io
import os

import numpy as np

from jsoft.checkpoint import write_bytes
from jsoft.errors import InputError, describe

__all__ = ["read_bytes", "read_npz", "save_npz", "write_bytes", "write_text"]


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
