"""The demo's model rate: frames per second of the viewer's frame function for one avatar, no browser.

    python -m experiments.run demo --bench 600     # or: benchmark(params, body, clip, frames=600)
"""
from __future__ import annotations

import time

import numpy as np


def benchmark(params, body, clip, frames: int = 600, beta=None) -> dict:
    """Model evaluation rate of one avatar on a `jsoft.viz.viewer.Clip`: `frames` calls of the viewer's
    jitted frame function (stream step + skinning) after the one its Player makes on start, each timed
    with its result ready. Returns fps from the median and the mean time."""
    from jsoft.viz.viewer import Player

    player = Player(params, body, [clip], beta)
    player.set_playing(False)
    times = []
    for _ in range(frames):
        t0 = time.perf_counter()
        player.advance()
        times.append(time.perf_counter() - t0)
    times = np.asarray(times)
    return {"frames": int(frames), "vertices": body.num_vertices, "ms_median": 1e3 * float(np.median(times)),
            "ms_mean": 1e3 * float(times.mean()), "ms_p99": 1e3 * float(np.percentile(times, 99)),
            "fps_median": float(1.0 / np.median(times)), "fps_mean": float(1.0 / times.mean())}
