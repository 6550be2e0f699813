"""Per-sequence files of a run folder, each written atomically so an interrupted stage redoes only what
is missing:

    data/splits.json             subjects and sequences of the train / validation / test splits, each subject's beta
    data/truth/<name>.npz        simulator truth (beta, theta, trans, offsets): used only for scoring
    fit/<name>.npz               fitted beta, theta, trans, extracted offsets, per-frame residual and flags

Offsets are stored as float16 millimetres (0.03 mm resolution up to 64 mm, 0.06 mm to 128 mm): half the
size of float32 metres, far below the errors being measured. Readers return float32 metres.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from jsoft.errors import InputError
from jsoft.files import read_npz, save_npz, write_text


def _offsets_out(offsets):
    return (np.asarray(offsets, np.float32) * 1000.0).astype(np.float16)


def _offsets_in(stored):
    return np.asarray(stored, np.float32) / 1000.0


def write_truth(run, name: str, beta, theta, trans, offsets, **extra) -> None:
    path = Path(run) / "data" / "truth" / f"{name}.npz"
    path.parent.mkdir(parents=True, exist_ok=True)
    save_npz(path, {"beta": np.asarray(beta, np.float32), "theta": np.asarray(theta, np.float32),
                    "trans": np.asarray(trans, np.float32), "offsets_mm": _offsets_out(offsets),
                    **{k: np.asarray(v) for k, v in extra.items()}})


def read_truth(run, name: str) -> dict:
    """{"beta" (B,), "theta" (T, K, 3), "trans" (T, 3), "offsets" (T, V, 3) metres, ...extras}."""
    path = Path(run) / "data" / "truth" / f"{name}.npz"
    d = read_npz(path, "a ground-truth sequence written by the data stage")
    if "offsets_mm" not in d:
        raise InputError(path, "no 'offsets_mm' array", "a ground-truth sequence written by the data stage")
    d["offsets"] = _offsets_in(d.pop("offsets_mm"))
    return d


def fit_path(run, name: str) -> Path:
    return Path(run) / "fit" / f"{name}.npz"


def write_fit(run, name: str, arrays: dict) -> None:
    """Store a fit (FitResult.arrays()); offsets go to float16 mm."""
    path = fit_path(run, name)
    path.parent.mkdir(parents=True, exist_ok=True)
    out = {k: np.asarray(v) for k, v in arrays.items() if k != "offsets"}
    out["offsets_mm"] = _offsets_out(arrays["offsets"])
    save_npz(path, out)


def read_fit(run, name: str) -> dict:
    """{"beta", "theta", "trans", "offsets" (T, V, 3) metres, "residual_mm", "flagged", ...}."""
    path = fit_path(run, name)
    d = read_npz(path, "a fitted sequence written by the fit stage")
    for key in ("beta", "theta", "trans", "offsets_mm"):
        if key not in d:
            raise InputError(path, f"no '{key}' array", "a fitted sequence written by the fit stage")
    d["offsets"] = _offsets_in(d.pop("offsets_mm"))
    d.setdefault("flagged", np.zeros(len(d["theta"]), bool))
    return d


def write_splits(run, splits: dict) -> None:
    path = Path(run) / "data" / "splits.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text(path, json.dumps(splits, indent=2))


def read_splits(run) -> dict:
    """{"subjects": {"train": [...], "validation": [...], "test": [...]}, "sequences": {...the same parts}, ...}.

    "validation" may be missing (splits written before it existed, or by hand): it reads as empty."""
    path = Path(run) / "data" / "splits.json"
    if not path.exists():
        raise InputError(path, "no such file", "data/splits.json written by the data stage")
    try:
        splits = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise InputError(path, f"not valid JSON ({err})") from None
    for part in ("subjects", "sequences"):
        if not isinstance(splits.get(part), dict) or not {"train", "test"} <= set(splits[part]):
            raise InputError(path, f"no '{part}' with 'train' and 'test' lists", "a splits file written by the data stage")
        splits[part].setdefault("validation", [])
    return splits
