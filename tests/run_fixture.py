"""A small but complete run folder for stage tests, made without the simulator or the fitter.

Four subjects (three train, one test) of the default body perform short pieces of real CMU clips; their
"soft tissue" is a damped oscillation of the belly and chest driven by the root's vertical acceleration
(a stand-in with real dynamics), written both as truth and, with 0.5 mm noise, as the fit.
"""
import json
from pathlib import Path

import numpy as np
import yaml

from jsoft.body import default, joints
from jsoft.data.store import write_fit, write_splits, write_truth
from jsoft.motion import SHIPPED_CLIPS, load_bvh, resample, retarget

SUBJECTS = {"s0": ("02_01", "09_01"), "s1": ("09_02", "07_01"), "s2": ("02_03", "09_05"), "t0": ("09_06", "02_02")}


def _soft(body, theta, trans, fps, beta, rng):
    rest = np.asarray(default().template)
    j = np.asarray(joints(body, beta))
    # Soft region: vertices in front of the torso between the hips and the chest.
    torso = (rest[:, 1] > j[0, 1] - 0.05) & (rest[:, 1] < j[0, 1] + 0.45) & (rest[:, 2] > 0.02)
    acc = np.gradient(np.gradient(trans[:, 1], 1 / fps), 1 / fps)
    w, z = 2 * np.pi * (5.0 - 1.0 * beta[1]), 0.15
    x = np.zeros(len(acc))
    v = 0.0
    dt = 1 / fps
    for t in range(1, len(acc)):  # semi-implicit Euler of x'' = -acc - w^2 x - 2 z w x'
        v = (v + dt * (-acc[t] * 0.004 - w * w * x[t - 1])) / (1 + dt * 2 * z * w)
        x[t] = x[t - 1] + dt * v
    off = np.zeros((len(acc),) + rest.shape, np.float32)
    off[:, torso, 1] = x[:, None]
    off[:, torso, 2] = 0.5 * np.abs(x)[:, None]  # a nonlinear (rectified) part
    return off


def make_run(folder, frames: int = 48, seed: int = 0, extra_config: dict | None = None) -> Path:
    run = Path(folder)
    rng = np.random.default_rng(seed)
    body = default()
    names = {"train": [], "test": []}
    for k, (subject, clips) in enumerate(SUBJECTS.items()):
        beta = np.zeros(body.num_betas, np.float32)
        beta[:2] = rng.normal(size=2)
        for i, clip in enumerate(clips):
            theta, trans, fps = retarget(load_bvh(SHIPPED_CLIPS / f"{clip}.bvh.gz"), body, beta)
            theta, trans = resample(theta, trans, fps, 60.0)
            theta, trans = theta[:frames], trans[:frames]
            off = _soft(body, theta, trans, 60.0, beta, rng)
            name = f"{subject}_{clip}"
            write_truth(run, name, beta, theta, trans, off)
            write_fit(run, name, {"beta": beta + rng.normal(size=beta.shape).astype(np.float32) * 0.01,
                                  "theta": theta, "trans": trans,
                                  "offsets": off + rng.normal(size=off.shape).astype(np.float32) * 5e-4,
                                  "flagged": np.zeros(len(theta), bool)})
            test = subject.startswith("t") or i == 1 and subject == "s0"
            names["test" if test else "train"].append(name)
    write_splits(run, {"subjects": {"train": ["s0", "s1", "s2"], "test": ["t0"]}, "sequences": names})
    (run / "fit" / "summary.json").write_text(json.dumps({"sequences": len(names["train"]) + len(names["test"])}))
    cfg = {"name": run.name, "seed": seed, **(extra_config or {})}
    (run / "config.yaml").write_text(yaml.safe_dump(cfg))
    return run / "config.yaml"
