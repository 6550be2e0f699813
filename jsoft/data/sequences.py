"""Per-sequence training records for the soft-tissue regressor, their left-right mirrors, and training windows.

    records = sequence_records(run, names, body, soft_params, pose_params, mirror=True)
    data = windows(with_gamma(records, raw_theta=False), length=240, warmup=30, stride=240)

A record is one fitted sequence (or its mirror) as the regressor sees it: both pose descriptors (so
the theta_bar and raw-theta variants share one pass over the fits), the subject's beta, the soft-tissue
codes z = E_soft(offsets) and a frame mask that drops the frames the fit flagged.
"""
from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jsoft.data import names as seqnames

RECORD_ARRAYS = ("gamma_bar", "gamma_raw", "beta", "z", "mask")  # a record's arrays; its other fields are plain


def save_records(path, records: list[dict], key) -> None:
    """Records (their RECORD_ARRAYS and plain fields) as one .npz, atomically, with `key` (JSON: what they
    were computed from) for `load_records` to check."""
    from jsoft.files import save_npz

    arrays = {f"{i}_{a}": r[a] for i, r in enumerate(records) for a in RECORD_ARRAYS}
    info = [{f: v for f, v in r.items() if f not in RECORD_ARRAYS and not isinstance(v, np.ndarray)} for r in records]
    arrays["meta"] = np.asarray(json.dumps({"key": key, "records": info}))
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    save_npz(path, arrays, compressed=False)


def load_records(path, key) -> list[dict] | None:
    """The records `save_records` wrote to path under the same key; None when there are none."""
    from jsoft.files import read_npz

    if not Path(path).exists():
        return None
    d = read_npz(path, "sequence records written by jsoft.data.sequences.save_records")
    meta = json.loads(str(d["meta"]))
    if not isinstance(meta, dict) or meta.get("key") != key:
        return None
    return [{**info, **{a: d[f"{i}_{a}"] for a in RECORD_ARRAYS}} for i, info in enumerate(meta["records"])]


def mirror_offsets(offsets, mirror_vertices):
    """Rest-space offsets (T, V, 3) of the left-right mirrored performance: F Delta[mirror(i)], F = diag(-1, 1, 1)."""
    return offsets[:, mirror_vertices] * np.array([-1.0, 1.0, 1.0], offsets.dtype)


def _mirror_motion_name(motion: str) -> str:
    """The motion a mirrored copy performs: '09_10' -> '09_10-mirror', '09_10-mirror' -> '09_10'."""
    return seqnames.clip_of(motion) if seqnames.is_mirror(motion) else seqnames.mirrored(motion)


def sequence_records(run, names, body, soft_params, pose_params, mirror: bool, fps: float | None = None) -> list[dict]:
    """Per fitted sequence (and, with `mirror`, its mirrored copy right after it): {"name", "subject",
    "motion", "mirror" (True for a copy made here by mirroring the fit), "gamma_bar" (T, D), "gamma_raw"
    (T, D'), "beta" (B,), "z" (T, L), "mask" (T,)}.

    A copy's motion is the mirrored motion ('09_10' <-> '09_10-mirror'), which may also be a captured
    sequence of the run: "mirror" tells them apart. Descriptors at `fps` (default: the models' rate).
    """
    from jsoft import api
    from jsoft.data.store import read_fit
    from jsoft.models import soft_ae
    from jsoft.motion import mirror as mirror_motion

    fps = api.MODEL_FPS if fps is None else fps
    desc_bar = jax.jit(lambda th, tr: api.descriptor({"pose_ae": pose_params}, th, tr, fps))
    desc_raw = jax.jit(lambda th, tr: api.descriptor({}, th, tr, fps))
    enc = jax.jit(lambda o: soft_ae.encode(soft_params, o))
    out = []
    for name in names:
        fit = read_fit(run, name)
        keep = ~fit["flagged"].astype(bool)
        subject, motion = seqnames.split(name)
        variants = [(motion, False, fit["theta"], fit["trans"], fit["offsets"])]
        if mirror:
            th_m, tr_m = mirror_motion(fit["theta"], fit["trans"], body, fit["beta"])
            variants.append((_mirror_motion_name(motion), True, th_m, tr_m,
                             mirror_offsets(fit["offsets"], np.asarray(body.mirror_vertices))))
        for m, is_copy, th, tr, off in variants:
            th, tr = jnp.asarray(th, jnp.float32), jnp.asarray(tr, jnp.float32)
            out.append({"name": seqnames.join(subject, m), "subject": subject, "motion": m, "mirror": is_copy,
                        "gamma_bar": np.asarray(desc_bar(th, tr)), "gamma_raw": np.asarray(desc_raw(th, tr)),
                        "beta": np.asarray(fit["beta"], np.float32), "z": np.asarray(enc(jnp.asarray(off, jnp.float32))),
                        "mask": keep.astype(np.float32)})
    return out


def with_gamma(records, raw_theta: bool) -> list[dict]:
    """The records with the variant's descriptor under "gamma"."""
    key = "gamma_raw" if raw_theta else "gamma_bar"
    return [dict(r, gamma=r[key]) for r in records]


def windows(records, length: int, warmup: int, stride: int) -> dict:
    """Training windows over sequences: gamma (N, W, D), beta (N, B), z (N, W, L), mask (N, W).

    A window that starts mid-sequence begins with a zero GRU state, unlike inference; its first `warmup`
    frames are left out of the loss so the model learns from frames whose state has settled. Windows that
    start at frame 0 keep every frame. Short sequences and tails are zero-padded with mask 0.
    """
    g, b, z, m = [], [], [], []
    for r in records:
        t = len(r["gamma"])
        starts = list(range(0, max(t - length, 0) + 1, stride))
        if starts[-1] + length < t:
            starts.append(t - length)
        for s in starts:
            sl = slice(s, min(s + length, t))
            n = sl.stop - sl.start
            pad = lambda a: np.concatenate([a[sl], np.zeros((length - n,) + a.shape[1:], a.dtype)])  # noqa: E731
            mask = pad(r["mask"])
            if s > 0:
                mask[:warmup] = 0.0
            g.append(pad(r["gamma"]))
            z.append(pad(r["z"]))
            m.append(mask)
            b.append(r["beta"])
    return {"gamma": np.stack(g).astype(np.float32), "beta": np.stack(b).astype(np.float32),
            "z": np.stack(z).astype(np.float32), "mask": np.stack(m).astype(np.float32)}
