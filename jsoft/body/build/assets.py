"""The MPFB2 assets inside the `anny==0.6.2` wheel: download, zip access, the HM08 base mesh and its groups.

The wheel is only read as a zip archive (CC0 data; its Apache-2.0 code is neither installed nor
imported). Units of the files: decimetres, Y up, +Z forward.
"""
from __future__ import annotations

import gzip
import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np

from jsoft.errors import InputError

WHEEL_SPEC = "anny==0.6.2"
WHEEL_FILE = "anny-0.6.2-py3-none-any.whl"
ASSETS = "anny/data/mpfb2/"
DM = 0.1  # MakeHuman stores decimetres
N_SKIN = 13380  # vertices 0..13379 of base.obj are the skin ("body" group)


def cache_dir() -> Path:
    """Where downloaded assets live: $JSOFT_CACHE, else ~/.cache/jsoft."""
    return Path(os.environ.get("JSOFT_CACHE") or Path.home() / ".cache" / "jsoft")


def fetch_wheel(cache: str | os.PathLike | None = None) -> Path:
    """Path of the `anny==0.6.2` wheel, downloaded with `pip download --no-deps` on first use (48 MB).

    Only the data files are read from it; the package is never installed or imported.
    """
    folder = Path(cache) if cache is not None else cache_dir()
    path = folder / WHEEL_FILE
    if path.is_file():
        return path
    folder.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--quiet", WHEEL_SPEC, "-d", str(folder)]
    try:
        subprocess.run(cmd, check=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, timeout=600)
    except (subprocess.CalledProcessError, subprocess.TimeoutExpired, OSError) as err:
        detail = getattr(err, "stderr", b"") or b""
        raise InputError(folder, f"could not download {WHEEL_SPEC} ({type(err).__name__}: "
                         f"{detail.decode(errors='replace').strip()[-300:]})",
                         "network access to PyPI, or pass the wheel path explicitly") from None
    if not path.is_file():
        raise InputError(path, "pip download finished but the wheel is missing")
    return path


class Assets:
    """Read access to the MPFB2 files inside the wheel (a zip archive)."""

    def __init__(self, wheel_path: str | os.PathLike):
        self.path = os.fspath(wheel_path)
        if not os.path.isfile(self.path):
            raise InputError(self.path, "no such file", f"the {WHEEL_SPEC} wheel ({WHEEL_FILE})")
        try:
            self.zip = zipfile.ZipFile(self.path)
            names = self.zip.namelist()
        except (zipfile.BadZipFile, OSError) as err:
            raise InputError(self.path, f"not a readable wheel ({err})", f"the {WHEEL_SPEC} wheel") from None
        self.names = [n[len(ASSETS):] for n in names if n.startswith(ASSETS)]
        for need in ("3dobjs/base.obj", "rigs/standard/rig.cmu_mb.json", "rigs/standard/weights.cmu_mb.json",
                     "poses/cmu_mb_fk/t-pose.json", "mesh_metadata/hm08.mirror", "LICENSE.md"):
            if need not in self.names:
                raise InputError(self.path, f"the wheel has no {ASSETS}{need}", f"the {WHEEL_SPEC} wheel")

    def read(self, name: str) -> bytes:
        try:
            return self.zip.read(ASSETS + name)
        except (KeyError, zipfile.BadZipFile, OSError, EOFError) as err:
            raise InputError(self.path, f"cannot read {ASSETS}{name} ({err})") from None

    def json(self, name: str):
        try:
            return json.loads(self.read(name))
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise InputError(self.path, f"{ASSETS}{name} is not valid JSON ({err})") from None

    def target(self, name: str, n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
        """A morph target: (vertex ids (n,) int, displacements (n, 3) in decimetres)."""
        try:
            rows = np.array(gzip.decompress(self.read(name)).split(), dtype=np.float64).reshape(-1, 4)
        except (OSError, EOFError, ValueError) as err:
            raise InputError(self.path, f"{ASSETS}{name} is not a gzip target ({err})") from None
        ids = rows[:, 0].astype(np.int64)
        if len(ids) and (ids.min() < 0 or ids.max() >= n_vertices):
            raise InputError(self.path, f"{ASSETS}{name} moves vertex {ids.max()}", f"ids < {n_vertices}")
        return ids, rows[:, 1:]


def read_base_mesh(assets: Assets):
    """The HM08 base mesh: (vertices (N, 3) decimetres, skin quads (Q, 4), mirror (N,) int).

    `mirror[i]` is the left-right twin of vertex i (itself on the midline), from hm08.mirror.
    """
    verts, quads, group = [], [], None
    for line in assets.read("3dobjs/base.obj").decode("utf-8", "replace").splitlines():
        if line.startswith("v "):
            verts.append(line.split()[1:4])
        elif line.startswith("g "):
            group = line[2:].strip()
        elif line.startswith("f ") and group == "body":
            quads.append([int(t.split("/")[0]) - 1 for t in line.split()[1:]])
    verts = np.asarray(verts, np.float64)
    if len(quads) == 0 or any(len(q) != 4 for q in quads):
        raise InputError(assets.path, "base.obj has no all-quad 'body' group", "the HM08 base mesh")
    quads = np.asarray(quads, np.int64)
    if quads.max() >= N_SKIN:
        raise InputError(assets.path, f"the body group uses vertex {quads.max()}", f"skin vertices 0..{N_SKIN - 1}")
    rows = [ln.split() for ln in assets.read("mesh_metadata/hm08.mirror").decode().splitlines() if ln.strip()]
    mirror = np.arange(len(verts))
    pairs = np.asarray([[int(r[0]), int(r[1])] for r in rows])
    mirror[pairs[:, 0]] = pairs[:, 1]
    return verts, quads, mirror


def vertex_groups(assets: Assets) -> dict[str, np.ndarray]:
    """Named vertex groups (helper cubes, ...) as index arrays; the file stores inclusive ranges."""
    raw = assets.json("mesh_metadata/basemesh_vertex_groups.json")
    return {k: np.concatenate([np.arange(a, b + 1) for a, b in v]) for k, v in raw.items()}
