"""The trained default model that ships inside the package: soft tissue without training first.

    params, meta = jsoft.pretrained()      # the model `all` trains on the default config, as jsoft.load gives it
    meta["provenance"]                      # its config, data engine and sizes, commit, held-out scores

The file (`jsoft/models/assets/default-model.msgpack`) is written from a finished run by

    python -m jsoft.shipped runs/default

Only what inference reads is kept (`inference_part`: no pose mesh branches, no soft-tissue encoder). Its weights are stored in float16 with one float32 scale per output column (half the bytes of float32;
float16 alone would flush the decoder's ~1e-5 m weights to subnormals) and come back as float32; the
offset difference this storage makes is measured when the file is written and kept in its meta
(`storage.max_offset_error_mm`, beside the largest offset `storage.max_offset_mm`).
"""
from __future__ import annotations

import argparse
import datetime
import json
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np

ASSET = Path(__file__).parent / "models" / "assets" / "default-model.msgpack"
_SCALED = "__float16_scaled__"
# What inference reads of each network (the rest only trains them): the descriptor reads E_pose and the
# pose statistics, not E_mesh / D_mesh / the mesh basis; apply decodes codes, never encodes offsets.
INFERENCE_KEYS = {"pose_ae": ("e_pose", "pose_norm", "coef_scale"), "soft_ae": ("decoder", "norm")}
MIN_SIZE = 4096  # smaller leaves (biases, statistics) stay float32: they are a few kB in all


def pack(params) -> dict:
    """Param tree with every float32 leaf of >= MIN_SIZE entries as {marker: float16 w / s, "scale": s (..., 1, N)}."""
    def one(a):
        a = np.asarray(a)
        if a.dtype != np.float32 or a.size < MIN_SIZE or a.ndim < 2:
            return a
        scale = np.maximum(np.abs(a).max(axis=-2, keepdims=True), np.finfo(np.float32).tiny)
        return {_SCALED: (a / scale).astype(np.float16), "scale": scale.astype(np.float32)}

    return jax.tree_util.tree_map(one, params)


def unpack(tree) -> dict:
    """The float32 param tree of `pack`'s output."""
    if isinstance(tree, dict):
        if _SCALED in tree:
            return np.asarray(tree[_SCALED], np.float32) * np.asarray(tree["scale"], np.float32)
        return {k: unpack(v) for k, v in tree.items()}
    return tree


def inference_part(params) -> dict:
    """The model without what only training reads (`INFERENCE_KEYS`): the same offsets, 7.7 + 4.6 MB less."""
    return {net: ({k: v for k, v in part.items() if k in INFERENCE_KEYS[net]} if net in INFERENCE_KEYS else part)
            for net, part in params.items()}


def pretrained(path: str | Path | None = None):
    """(params, meta) of the shipped default model (or of a file `write` made): params as float32 jax arrays
    in the layout `jsoft.apply`, `jsoft.stream_step` and the exports take; meta as `jsoft.load` gives it,
    plus "provenance" and "storage"."""
    import jax.numpy as jnp

    from jsoft import checkpoint
    from jsoft.api import _check_finite_params
    from jsoft.errors import InputError

    path = Path(path or ASSET)
    if not path.is_file():
        raise InputError(path, "no shipped model file", "reinstall jsoft, or write one: python -m jsoft.shipped runs/default")
    stored, meta = checkpoint.load(path)
    if not isinstance(meta.get("storage"), dict) or meta["storage"].get("kind") != "float16-scaled":
        raise InputError(path, "not a pretrained-model file", "a file written by python -m jsoft.shipped RUN")
    params = unpack(stored)
    missing = [k for k in ("regressor", "soft_ae") if k not in params]
    if missing:
        raise InputError(path, f"pretrained model has no {missing} params", "a file written by python -m jsoft.shipped RUN")
    _check_finite_params(params, path)
    return jax.tree_util.tree_map(jnp.asarray, params), meta


def storage_error_mm(params, stored, body, clip: str = "09_10", frames: int = 300) -> tuple[float, float]:
    """(largest offset difference, largest offset) in mm between the float32 model and its stored form on a
    shipped clip (mean shape and beta[1] = -2, the heaviest test body's fat)."""
    import jax.numpy as jnp

    from jsoft import api, motion

    files = {motion.clip_name(p): p for p in motion.motion_files(motion.clips_folder(None, motion.CLIP_SUFFIXES))}
    theta, trans, fps = motion.retarget(motion.load_for_body(files[clip], body), body, np.zeros(body.num_betas, np.float32))
    theta, trans = motion.resample(theta, trans, fps, api.MODEL_FPS)
    theta, trans = jnp.asarray(theta[:frames]), jnp.asarray(trans[:frames])
    worst, top = 0.0, 0.0
    run = jax.jit(lambda p, beta: api.apply(p, api.descriptor(p, theta, trans, api.MODEL_FPS), beta))
    back = jax.tree_util.tree_map(jnp.asarray, unpack(stored))
    for b1 in (0.0, -2.0):
        beta = jnp.zeros(api.num_betas(params)).at[1].set(b1)
        a, b = np.asarray(run(params, beta)), np.asarray(run(back, beta))
        worst = max(worst, float(np.abs(a - b).max()) * 1000.0)
        top = max(top, float(np.linalg.norm(a, axis=-1).max()) * 1000.0)
    return worst, top


def write(run: str | Path, out: str | Path = ASSET) -> dict:
    """Pack RUN/model.msgpack with its provenance (config, data engine and size, commit, held-out scores
    under both protocols) into `out`; returns the meta written."""
    import yaml

    from jsoft import api, checkpoint
    from jsoft.body import default
    from jsoft.errors import InputError

    run = Path(run)
    params, meta = api.load(run / "model.msgpack")
    metrics_path = run / "metrics.json"
    metrics = json.loads(metrics_path.read_text()) if metrics_path.is_file() else {}
    cfg = yaml.safe_load((run / "config.yaml").read_text()) if (run / "config.yaml").is_file() else {}
    if cfg.get("body", "default") != "default":
        raise InputError(run, f"trained on body {cfg.get('body')!r}", "a run on the embedded default body (the shipped model's)")
    params = inference_part(params)
    stored = pack(jax.tree_util.tree_map(np.asarray, params))
    error, largest = storage_error_mm(params, stored, default())
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).parent, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        commit = None
    data = metrics.get("data", {})
    counts = {k: len(v) if isinstance(v, list) else v for k, v in (data.get("sequences") or {}).items()}
    scores = {name: {m: v.get("all", {}).get("mean") for m, v in part.get("models", {}).items() if m in ("ours", "zero")}
              for name, part in metrics.get("eval", {}).get("protocols", {}).items()}
    meta = {**meta, "model_format": meta.get("format"), "format": "jsoft-pretrained-1",
            "storage": {"kind": "float16-scaled", "min_size": MIN_SIZE,
                        "max_offset_error_mm": error, "max_offset_mm": largest},
            "provenance": {"run": run.name, "commit": commit, "written": datetime.date.today().isoformat(),
                           "config": cfg, "data": {"engine": data.get("model", "membrane"),
                                                   "sequences": counts, "frames": data.get("frames"),
                                                   "truth_offset_mm": data.get("truth_offset_mm")},
                           "eval_all_mm": scores, "seeds": metrics.get("eval", {}).get("seeds"),
                           "regenerate": "python -m experiments.run all --config experiments/configs/default.yaml "
                                         "&& python -m jsoft.shipped runs/default"}}
    checkpoint.save(out, stored, meta)
    return meta


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m jsoft.shipped", description=write.__doc__)
    parser.add_argument("run", help="finished run folder (model.msgpack, config.yaml, metrics.json)")
    parser.add_argument("--out", default=str(ASSET), help="file to write (default: the package's shipped model)")
    args = parser.parse_args(argv)
    meta = write(args.run, args.out)
    size = Path(args.out).stat().st_size / 1e6
    st = meta["storage"]
    print(f"{args.out}: {size:.1f} MB; float16 storage changes the offsets by at most {st['max_offset_error_mm']:.4f} mm "
          f"(largest offset {st['max_offset_mm']:.1f} mm)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
