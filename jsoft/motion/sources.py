"""Where motion comes from: file types, clip names, folders of clips (the shipped CMU clips by default).

    folder = clips_folder()                      # $JSOFT_MOCAP, else jsoft/motion/clips (28 CMU .bvh.gz)
    files = clip_files(folder, ["09_10"])        # [.../09_10.bvh.gz]
    path = find_clip("09_10")                    # a file, or a clip name looked up in clips_folder()
    files = motion_files("AMASS/CMU")            # BVH clips and AMASS sequences (subfolders too)

A clip's name is its file name without `.bvh`, `.bvh.gz` or `.npz` ("09_10" for 09_10.bvh.gz): the
name the configs' `clips:` lists, the demo's `--clip` and the sequence names use. Gzipped BVH is read
wherever BVH is (the shipped clips are gzipped to keep the package small). Reading the files is
`jsoft.motion.read` (this module imports no reader, so the readers can use the names defined here).
"""
from __future__ import annotations

import os
import re
from pathlib import Path

from jsoft.errors import InputError

SHIPPED_CLIPS = Path(__file__).resolve().parent / "clips"
BVH_SUFFIXES = (".bvh", ".bvh.gz")
CLIP_SUFFIXES = BVH_SUFFIXES + (".npz",)  # .npz: an AMASS sequence or a retargeted theta / trans / fps
# AMASS files that hold a subject's shape only, no motion: SMPL+H G's shape.npz, moshpp's stage-i fits.
SHAPE_ONLY = re.compile(r"^(shape|.*_stagei)\.npz$", re.IGNORECASE)


def is_bvh(path) -> bool:
    return Path(path).name.lower().endswith(BVH_SUFFIXES)


def is_shape_only(path) -> bool:
    """True for AMASS's shape-only files: `shape.npz`, `*_stagei.npz` (moshpp; `*_stageii.npz` is a sequence)."""
    return bool(SHAPE_ONLY.match(Path(path).name))


def clip_name(path) -> str:
    """The file name without its motion suffix: '09_10' for 09_10.bvh.gz, 09_10.bvh or 09_10.npz."""
    name = Path(path).name
    for suffix in sorted(CLIP_SUFFIXES, key=len, reverse=True):  # .bvh.gz before .bvh
        if name.lower().endswith(suffix):
            return name[: -len(suffix)]
    return Path(path).stem


def clip_files(folder, names=None, suffixes=BVH_SUFFIXES) -> list[Path]:
    """The clip files directly in `folder`, sorted by name; with `names`, only those clips, in that order."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, "no such folder", "a folder of motion clips")
    files = sorted(p for p in folder.iterdir() if p.name.lower().endswith(tuple(suffixes)) and p.is_file())
    if not names:
        return files
    return _named(folder, {clip_name(p): p for p in files}, names, suffixes)


def _named(folder: Path, by_name: dict[str, Path], names, suffixes) -> list[Path]:
    """The files of `names` in that order, from {clip name: file}; InputError naming the missing ones."""
    missing = [n for n in names if n not in by_name]
    if missing:
        raise InputError(folder, f"no clip named {', '.join(missing)}",
                         f"names of {' / '.join(suffixes)} files in the folder, e.g. {', '.join(list(by_name)[:4])}")
    return [by_name[n] for n in names]


def npz_motion_files(folder: Path) -> list[Path]:
    """The `.npz` files anywhere below folder except AMASS's shape-only ones, sorted by path."""
    return sorted(p for p in Path(folder).rglob("*.npz") if p.is_file() and not is_shape_only(p))


def motion_files(folder, names=None) -> list[Path]:
    """The BVH clips directly in `folder` and the `.npz` motions anywhere below it (an AMASS dataset,
    subject folders included; shape-only files skipped), sorted by clip name; with `names`, only those.
    Two files with one clip name are refused (names identify sequences)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, "no such folder", "a folder of motion clips")
    by_name: dict[str, Path] = {}
    for p in clip_files(folder) + npz_motion_files(folder):
        name = clip_name(p)
        if name in by_name:
            raise InputError(p, f"clip name {name!r} is also {by_name[name]}", "one file per clip name")
        by_name[name] = p
    if not names:
        return [by_name[n] for n in sorted(by_name)]
    return _named(folder, by_name, names, CLIP_SUFFIXES)


def clips_folder(folder=None, suffixes=BVH_SUFFIXES) -> Path:
    """The folder of motion clips to use: `folder` (a config or command-line value), else $JSOFT_MOCAP,
    else the clips shipped in the package. A folder named by the caller or the environment must hold
    clips: InputError otherwise, never a silent fall-back to another folder."""
    if folder:
        where = Path(folder)
    elif os.environ.get("JSOFT_MOCAP"):
        where = Path(os.environ["JSOFT_MOCAP"])
        folder = f"$JSOFT_MOCAP={where}"
    else:
        return SHIPPED_CLIPS
    listed = motion_files(where) if ".npz" in suffixes else clip_files(where, suffixes=suffixes)  # raise for a missing folder
    if not listed:
        raise InputError(folder, f"no {' / '.join(suffixes)} clips in the folder",
                         f"a folder of motion clips (the shipped ones: {SHIPPED_CLIPS})")
    return where


def find_clip(clip, folder=None) -> Path:
    """A motion file: `clip` itself when it is a file, else the clip of that name in `clips_folder(folder)`."""
    path = Path(clip)
    if path.is_file():
        return path
    if path.parent == Path(".") and not path.suffix:  # a bare name such as "09_10"
        return motion_files(clips_folder(folder, CLIP_SUFFIXES), [str(clip)])[0]
    raise InputError(path, "no such motion file", "a .bvh, .bvh.gz or .npz file, or a clip name such as 09_10")
