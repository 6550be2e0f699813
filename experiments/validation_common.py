"""What the membrane and the volume validation reports share (`experiments.data_validation`,
`experiments.volume_validation`): a value judged against its (low, high) target, and the motion category of
a sequence of the shipped CMU clips."""
from __future__ import annotations

import numpy as np

from jsoft.data import names as seqnames


def within(bounds, value) -> bool:
    """Whether a finite `value` lies inside bounds (low, high); None = an open side."""
    lo, hi = bounds
    v = float(value)
    return bool(np.isfinite(v) and (lo is None or v >= lo) and (hi is None or v <= hi))


def judge(bounds, value) -> dict:
    """{"value", "target", "ok"}: one target's entry in a report."""
    return {"value": float(value), "target": list(bounds), "ok": within(bounds, value)}


# Categories of the shipped CMU clips (their descriptions in jsoft/motion/clips/README.md).
WALK_CLIPS = ("02_01", "02_02", "07_01", "07_04", "07_12", "09_12")
RUN_CLIPS = ("02_03", "09_01", "09_02", "09_05", "09_06", "09_09", "09_10", "09_11")


def motion_category(sequence: str) -> str:
    """'walk', 'run' or 'other' for a sequence name '<subject>_<clip>[-mirror]'."""
    clip = seqnames.clip_of(seqnames.motion_of(sequence))
    return "walk" if clip in WALK_CLIPS else "run" if clip in RUN_CLIPS else "other"
