"""Dyna-layout HDF5 files: one dataset '<subject>_<sequence>' of shape (V, 3, T) float32 per sequence,
plus 'faces' (F, 3), as in the licensed `dyna_female.h5` / `dyna_male.h5` (and DFAUST's registrations).

The same reader serves the real files and the simulated data the default pipeline writes, so every
later stage treats both alike. Vertices are metres; frames are 60 fps (Dyna's capture rate).
"""
from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from jsoft.errors import InputError

# File names seen in the wild for the same layout; any of them is accepted.
DYNA_NAMES = ("dyna_female.h5", "dyna_male.h5", "dyna_dataset_f.h5", "dyna_dataset_m.h5", "dyna_female.hdf5",
              "dyna_male.hdf5", "dyna_female_zip.h5", "dyna_female_small.h5", "dyna.h5")
_NAME = re.compile(r"^(?P<subject>[^_]+)_(?P<sequence>.+)$")


def _h5py():
    import h5py

    return h5py


class DynaFile:
    """Read-only access to a Dyna-layout file; sequences are read one at a time (memory stays flat).

        with DynaFile(path) as f:
            f.names             # ['50004_jiggle_on_toes', ...] (sorted; 'faces' excluded)
            f.read(name)        # (T, V, 3) float32 metres
    """

    def __init__(self, path):
        self.path = os.fspath(path)
        if not os.path.exists(self.path):
            raise InputError(self.path, "no such file", "a Dyna-layout .h5 (one dataset per <subject>_<sequence>)")
        h5py = _h5py()
        try:
            self._f = h5py.File(self.path, "r")
        except (OSError, ValueError) as err:
            raise InputError(self.path, f"not a readable HDF5 file ({str(err).splitlines()[0]})") from None
        if "faces" not in self._f:
            self._f.close()
            raise InputError(self.path, "no 'faces' dataset", "a Dyna-layout file with 'faces' (F, 3)")
        try:
            self.faces = np.asarray(self._f["faces"][()], np.int64).astype(np.int32)
        except (OSError, ValueError, TypeError) as err:
            self._f.close()
            raise InputError(self.path, f"'faces' is unreadable ({err})") from None
        self.names = sorted(k for k in self._f.keys() if k != "faces" and _NAME.match(k))

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        self._f.close()

    def __contains__(self, name: str) -> bool:
        return name in self.names

    @property
    def subjects(self) -> list[str]:
        return sorted({_NAME.match(n)["subject"] for n in self.names})

    def sequences_of(self, subject: str) -> list[str]:
        return [n for n in self.names if _NAME.match(n)["subject"] == subject]

    def num_frames(self, name: str) -> int:
        return int(self._f[name].shape[-1])

    def read(self, name: str, frames: slice | None = None) -> np.ndarray:
        """(T, V, 3) float32 vertices of sequence `name` (optionally a slice of frames)."""
        if name not in self.names:
            raise InputError(self.path, f"no sequence '{name}'", f"one of {len(self.names)} sequences, e.g. {self.names[:3]}")
        ds = self._f[name]
        if ds.ndim != 3 or ds.shape[1] != 3:
            raise InputError(self.path, f"sequence '{name}' has shape {ds.shape}", "(V, 3, T)")
        try:
            data = ds[()] if frames is None else ds[:, :, frames]
        except (OSError, ValueError) as err:
            raise InputError(self.path, f"sequence '{name}' is unreadable ({err})") from None
        v = np.ascontiguousarray(np.transpose(data, (2, 0, 1)), dtype=np.float32)
        if not np.all(np.isfinite(v)):
            bad = int(np.argwhere(~np.isfinite(v).all(axis=(1, 2)))[0, 0])
            raise InputError(self.path, f"sequence '{name}' has non-finite vertices (first at frame {bad})")
        return v


def write_dyna(path, sequences, faces) -> None:
    """Write sequences {name: (T, V, 3) array or a callable returning it} and faces (F, 3) in the Dyna layout.

    Values may be callables so that a caller can stream sequences from disk one at a time. The file is
    written under a temporary name and renamed when complete: an interrupted write leaves no file.
    """
    h5py = _h5py()
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with h5py.File(tmp, "w") as f:
            f.create_dataset("faces", data=np.asarray(faces, np.int32))
            for name, verts in sequences.items():
                if not _NAME.match(name) or name == "faces":
                    raise ValueError(f"sequence name {name!r} is not '<subject>_<sequence>'")
                v = np.asarray(verts() if callable(verts) else verts, np.float32)
                f.create_dataset(name, data=np.transpose(v, (1, 2, 0)), chunks=True, compression="gzip",
                                 compression_opts=1, shuffle=True)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
