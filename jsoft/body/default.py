"""The embedded default body: a CC0 parametric human built from the MakeHuman / MPFB2 assets.

`default()` loads `assets/default.npz` (written by `jsoft.body.build`, committed, about 0.7 MB) once per
process. The body: 3,436 vertices, watertight and exactly left-right symmetric (mirror maps stored),
metres, Y up, +Z forward, soles at y = 0; 16 whitened shape components (beta ~ N(0, I) over sampled
adults; beta[0] ~ stature, beta[1] ~ -(volume / stature^2), i.e. negative = heavier); the 31-joint
CMU-MB rig with CMU BVH joint names; rest pose is an A-pose and `tpose` holds the local rotations that
take it to a T-pose. Licence and attribution: assets/LICENSE.md.
"""
from __future__ import annotations

import functools
from pathlib import Path

from jsoft.body.io import load
from jsoft.body.model import Body
from jsoft.errors import InputError

PATH = Path(__file__).resolve().parent / "assets" / "default.npz"


@functools.lru_cache(maxsize=1)
def default() -> Body:
    """The embedded default body (cached: later calls return the same object)."""
    if not PATH.is_file():
        raise InputError(PATH, "the embedded default body file is missing",
                         "a jsoft install with its assets, or rebuild it: python -m experiments.run body")
    return load(PATH)
