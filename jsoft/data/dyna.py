"""Dyna-layout HDF5 files: one dataset '<subject>_<sequence>' of shape (V, 3, T) float32 per sequence,
plus 'faces' (F, 3), as in the licensed `dyna_female.h5` / `dyna_male.h5` and DFAUST's
`registrations_f.hdf5` / `registrations_m.hdf5` (the same layout, the same ten subjects).

The same reader serves the real files and the simulated data the default pipeline writes, so every
later stage treats both alike. Vertices are metres; frames are 60 fps (Dyna's capture rate).

    with DynaFile("dyna_female.h5") as f:     # or a folder: every Dyna-layout file in it, merged
        f.names                                # ['50004_hips', '50004_jiggle_on_toes', ...] sorted
        f.read("50004_hips")                   # (T, V, 3) float32, one sequence at a time

File names seen in the wild for the same layout (docs/formats.md, section 3) are all accepted, and any other
`dyna*.h5` / `dyna*.hdf5` or `registrations*.h5` / `.hdf5`: dyna_female.h5, dyna_male.h5,
dyna_dataset_f.h5, dyna_dataset_m.h5, dyna_female.hdf5, dyna_male.hdf5, dyna_female_zip.h5,
dyna_female_small.h5, DFAUST's registrations_f.hdf5 / registrations_m.hdf5, and our dyna.h5. Sequence
names are '<subject>_<sequence>' in both releases ('50004_chicken_wings'; DFAUST adds `personal_move`
and `running_on_spot_bugfix`). Missing (subject, sequence) pairs are normal (the releases lack several)
and are simply absent from `names`.
A damaged or mismatched file raises `InputError` with one line naming the file (never h5py's
KeyError / RuntimeError / OSError).
"""
from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from jsoft.data import names as seqnames
from jsoft.errors import InputError, describe

# File names seen in the wild for the same layout; any of them is accepted.
DYNA_NAMES = ("dyna_female.h5", "dyna_male.h5", "dyna_dataset_f.h5", "dyna_dataset_m.h5", "dyna_female.hdf5",
              "dyna_male.hdf5", "dyna_female_zip.h5", "dyna_female_small.h5", "dyna.h5")
DFAUST_NAMES = ("registrations_f.hdf5", "registrations_m.hdf5")
# A folder is searched for these (the names above, any other dyna*.h5 / dyna*.hdf5, registrations*.h5 / .hdf5).
DYNA_FILE_PATTERN = re.compile(r"^(dyna|registrations)[\w\-.]*\.(h5|hdf5)$", re.IGNORECASE)
# The release's subjects and sequence names (docs/formats.md, section 3): female ids first.
DYNA_FEMALE = ("50004", "50020", "50021", "50022", "50025")
DYNA_MALE = ("50002", "50007", "50009", "50026", "50027")
DYNA_SEQUENCES = ("hips", "knees", "light_hopping_stiff", "light_hopping_loose", "jiggle_on_toes", "one_leg_loose",
                  "shake_arms", "chicken_wings", "punching", "shake_shoulders", "shake_hips", "jumping_jacks",
                  "one_leg_jump", "running_on_spot")
# DFAUST's registrations: the same subjects (50002 ... 50027) and motions, two more motions.
DFAUST_SUBJECTS = tuple(sorted(DYNA_FEMALE + DYNA_MALE))
DFAUST_SEQUENCES = DYNA_SEQUENCES + ("personal_move", "running_on_spot_bugfix")
# What h5py and the HDF5 library raise on damaged files, depending on where the damage sits.
_H5_ERRORS = (OSError, KeyError, RuntimeError, ValueError, TypeError, AttributeError, IndexError)


def _h5py():
    import h5py

    return h5py


def _is_name(key: str) -> bool:
    """True for a '<subject>_<sequence>' key (`jsoft.data.names.split` parses it)."""
    try:
        seqnames.split(key)
    except ValueError:
        return False
    return True


def find_dyna_files(folder) -> list[Path]:
    """The Dyna-layout files of a folder (any accepted name), sorted."""
    folder = Path(folder)
    return sorted(p for p in folder.iterdir() if p.is_file() and DYNA_FILE_PATTERN.match(p.name))


class DynaFile:
    """Read-only access to a Dyna-layout file, or to every such file of a folder merged into one view
    (the release splits its subjects over a female and a male file); sequences are read one at a time
    (memory stays flat).

        with DynaFile(path) as f:
            f.names             # ['50004_jiggle_on_toes', ...] (sorted; 'faces' excluded)
            f.read(name)        # (T, V, 3) float32 metres
    Attributes: path (str: the file or folder given), paths (the files), faces (F, 3) int32,
    num_vertices, subjects, sequences_of(subject), num_frames(name), `name in f`.
    """

    def __init__(self, path):
        self.path = os.fspath(path)
        p = Path(self.path)
        if p.is_dir():
            self.paths = find_dyna_files(p)
            if not self.paths:
                raise InputError(self.path, "holds no Dyna-layout file",
                                 "dyna_female.h5 / dyna_male.h5 (or .hdf5, dyna_dataset_f.h5, ...), DFAUST's "
                                 "registrations_f.hdf5 / registrations_m.hdf5, or dyna.h5")
        elif p.exists():
            self.paths = [p]
        else:
            raise InputError(self.path, "no such file", "a Dyna-layout .h5 (one dataset per <subject>_<sequence>)")
        self._files = []
        self._where: dict[str, int] = {}
        self.faces = None
        try:
            for i, fp in enumerate(self.paths):
                self._open(i, fp)
        except BaseException:
            self.close()
            raise
        self.names = sorted(self._where)
        self.num_vertices = int(self.faces.max()) + 1 if self.faces is not None and self.faces.size else 0

    def _open(self, i: int, fp: Path) -> None:
        h5py = _h5py()
        where = os.fspath(fp)
        try:
            f = h5py.File(fp, "r")
        except _H5_ERRORS as err:
            raise InputError(where, f"not a readable HDF5 file ({describe(err)})") from None
        self._files.append(f)
        try:
            if "faces" not in f:
                raise InputError(where, "no 'faces' dataset", "a Dyna-layout file with 'faces' (F, 3)")
            ds = f["faces"]
            if not isinstance(ds, h5py.Dataset) or ds.ndim != 2 or ds.shape[1] != 3:
                raise InputError(where, f"'faces' is not an (F, 3) dataset (got {getattr(ds, 'shape', type(ds).__name__)})",
                                 "faces (F, 3), 0-based vertex ids")
            faces = np.asarray(ds[()])
            # A damaged name table can hand back bytes (or worse) instead of str: skip what is not a name.
            keys = [k for k in f.keys() if isinstance(k, str)]
        except InputError:
            raise
        except _H5_ERRORS as err:
            raise InputError(where, f"damaged HDF5 file ({describe(err)})") from None
        if not np.issubdtype(faces.dtype, np.number) or (faces.size and (not np.all(np.isfinite(faces)) or faces.min() < 0)):
            raise InputError(where, "'faces' holds negative, non-finite or non-numeric vertex ids", "0-based vertex ids")
        faces = faces.astype(np.int64).astype(np.int32)
        if self.faces is not None and not np.array_equal(faces, self.faces):
            raise InputError(where, f"its 'faces' differ from those of {self.paths[0]}", "one mesh topology in a folder")
        self.faces = faces
        for k in keys:
            if k == "faces" or not _is_name(k):
                continue
            if k in self._where:
                raise InputError(where, f"sequence '{k}' is also in {self.paths[self._where[k]]}", "each sequence in one file")
            self._where[k] = i

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        for f in self._files:
            try:
                f.close()
            except Exception:  # noqa: BLE001 - closing a damaged file must not hide the first error
                pass
        self._files = []

    def __contains__(self, name: str) -> bool:
        return name in self._where

    @property
    def subjects(self) -> list[str]:
        return sorted({seqnames.subject_of(n) for n in self.names})

    def sequences_of(self, subject: str) -> list[str]:
        return [n for n in self.names if seqnames.subject_of(n) == subject]

    def _dataset(self, name: str):
        if name not in self._where:
            raise InputError(self.path, f"no sequence '{name}'",
                             f"one of {len(self.names)} sequences, e.g. {self.names[:3]}")
        i = self._where[name]
        where = os.fspath(self.paths[i])
        h5py = _h5py()
        try:
            ds = self._files[i][name]
        except _H5_ERRORS as err:
            raise InputError(where, f"sequence '{name}' is unreadable ({describe(err)})") from None
        if not isinstance(ds, h5py.Dataset):
            raise InputError(where, f"'{name}' is a {type(ds).__name__}, not a dataset", "a (V, 3, T) dataset")
        if ds.ndim != 3 or ds.shape[1] != 3:
            raise InputError(where, f"sequence '{name}' has shape {ds.shape}", "(V, 3, T)")
        if self.num_vertices and ds.shape[0] < self.num_vertices:
            raise InputError(where, f"sequence '{name}' has {ds.shape[0]} vertices but 'faces' uses {self.num_vertices}",
                             "(V, 3, T) with V covering every face")
        return where, ds

    def num_frames(self, name: str) -> int:
        return int(self._dataset(name)[1].shape[-1])

    def read(self, name: str, frames: slice | None = None) -> np.ndarray:
        """(T, V, 3) float32 vertices of sequence `name` (optionally a slice of frames)."""
        where, ds = self._dataset(name)
        try:
            data = ds[()] if frames is None else ds[:, :, frames]
        except _H5_ERRORS as err:
            raise InputError(where, f"sequence '{name}' is unreadable ({describe(err)})") from None
        if not np.issubdtype(np.asarray(data).dtype, np.number):
            raise InputError(where, f"sequence '{name}' is not numeric (dtype {np.asarray(data).dtype})", "float vertices")
        v = np.ascontiguousarray(np.transpose(data, (2, 0, 1)), dtype=np.float32)
        if not np.all(np.isfinite(v)):
            bad = int(np.argwhere(~np.isfinite(v).all(axis=(1, 2)))[0, 0])
            raise InputError(where, f"sequence '{name}' has non-finite vertices (first at frame {bad})")
        return v


def write_dyna(path, sequences, faces) -> None:
    """Write sequences {name: (T, V, 3) array or a callable returning it} and faces (F, 3) in the Dyna layout.

    Values may be callables so that a caller can stream sequences from disk one at a time. The file is
    written under a temporary name and renamed when complete: an interrupted write leaves no file.
    Datasets are gzip-1 compressed with the shuffle filter (readable by h5py and MATLAB's h5read alike).
    """
    h5py = _h5py()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with h5py.File(tmp, "w") as f:
            f.create_dataset("faces", data=np.asarray(faces, np.int32))
            for name, verts in sequences.items():
                if not _is_name(name) or name == "faces":
                    raise ValueError(f"sequence name {name!r} is not '<subject>_<sequence>'")
                v = np.asarray(verts() if callable(verts) else verts, np.float32)
                if v.ndim != 3 or v.shape[-1] != 3:
                    raise ValueError(f"sequence {name!r} has shape {v.shape}, expected (T, V, 3)")
                f.create_dataset(name, data=np.transpose(v, (1, 2, 0)), chunks=True, compression="gzip",
                                 compression_opts=1, shuffle=True)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
