"""Sequence names, in one place: '<subject>_<motion>' with motion = '<clip>[-mirror]'.

    split("a03_09_10-mirror")   -> ("a03", "09_10-mirror")
    clip_of("09_10-mirror")     -> "09_10";  is_mirror("09_10-mirror") -> True
    join("a03", mirrored("09_10")) -> "a03_09_10-mirror"
    test_groups(splits)         -> {"new_motion": [...], "new_body": [...], "new_both": [...]}
    test_groups(splits, "validation")   the same groups of the validation part

The subject is everything before the first '_' (Dyna's '50004_jiggle_on_toes' parses the same way);
CMU clip ids contain '_' themselves, so a name is never split further than once.
"""
from __future__ import annotations

import re

SEP = "_"
MIRROR = "-mirror"
_NAME = re.compile(r"^(?P<subject>[^_]+)_(?P<motion>.+)$")


def split(name: str) -> tuple[str, str]:
    """'50004_jiggle_on_toes' -> ('50004', 'jiggle_on_toes'); ValueError when there is no '_'."""
    m = _NAME.match(str(name))
    if not m:
        raise ValueError(f"{name!r} is not '<subject>_<motion>'")
    return m["subject"], m["motion"]


def subject_of(name: str) -> str:
    """The subject part of a sequence name."""
    return split(name)[0]


def motion_of(name: str) -> str:
    """The motion part of a sequence name (mirror suffix kept)."""
    return split(name)[1]


def join(subject: str, motion: str) -> str:
    """('a03', '09_10') -> 'a03_09_10'."""
    if SEP in subject or not subject or not motion:
        raise ValueError(f"cannot name a sequence from subject {subject!r} and motion {motion!r}")
    return f"{subject}{SEP}{motion}"


def is_mirror(motion_or_name: str) -> bool:
    """True for a mirrored motion ('09_10-mirror') or a sequence of one."""
    return str(motion_or_name).endswith(MIRROR)


def mirrored(motion_or_name: str) -> str:
    """The mirror's name: '09_10' -> '09_10-mirror' (a mirrored name is refused: mirroring twice is the original)."""
    if is_mirror(motion_or_name):
        raise ValueError(f"{motion_or_name!r} is already a mirror")
    return f"{motion_or_name}{MIRROR}"


def clip_of(motion: str) -> str:
    """The clip a motion is made from: its mirror suffix dropped ('09_10-mirror' -> '09_10')."""
    return str(motion).removesuffix(MIRROR)


def test_groups(splits: dict, part: str = "test") -> dict[str, list[str]]:
    """Sequences of a held-out part ("test" or "validation") by what is new in them: the motion (a
    training subject), the body, or both. A splits file without the part gives empty groups."""
    train_subjects = set(splits["subjects"]["train"])
    train_motions = {motion_of(n) for n in splits["sequences"]["train"]}
    groups = {"new_motion": [], "new_body": [], "new_both": []}
    for name in splits["sequences"].get(part, []):
        subject, motion = split(name)
        if subject in train_subjects:
            groups["new_motion"].append(name)
        else:
            groups["new_body" if motion in train_motions else "new_both"].append(name)
    return groups


def held_out_clips(splits: dict) -> set[str]:
    """Clips that no training sequence performs, of the test and validation parts (a new body on a
    training motion shares its clip)."""
    seqs = splits.get("sequences", {})
    clips = lambda names: {clip_of(motion_of(n)) for n in names}
    return clips(seqs.get("test", []) + seqs.get("validation", [])) - clips(seqs.get("train", []))
