"""A tiny but real training run through `jsoft.train.fit`, for the kill-and-resume tests.

    python tests/resumable_run.py CKPT_DIR OUT.npz [--pace S] [--hold-at-end] [--nan-at STEP] [--sigterm]

A one-hidden-layer network (jsoft.nn dense units) regresses a fixed smooth function; the data and
the init are pure functions of fixed seeds, so every process trains the same numbers. The final
params go to OUT.npz (atomically) and a JSON line with the history's summary goes to stdout.

--pace S        sleep S seconds after every step (the parent gets time to kill us mid-run)
--hold-at-end   block at the last step instead of finishing, so a kill can never come too late
--nan-at STEP   feed a NaN target to that step (the numerical guard must stop there)
--sigterm       install the CLI's signal handlers (SIGTERM -> checkpoint and exit, like Ctrl-C)
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jsoft import nn, train  # noqa: E402

N, D, H, BS = 96, 3, 16, 16  # 6 steps per epoch
CONFIG = train.TrainConfig(epochs=6, batch_size=BS, learning_rate=0.02, schedule="cosine", seed=11,
                           checkpoint_every=2, keep_checkpoints=3, clip_norm=5.0)


def dataset():
    """x (N, D), y (N, 1): a smooth function of three inputs."""
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, (N, D)).astype(np.float32)
    y = (np.sin(2 * x[:, :1]) + x[:, 1:2] * x[:, 2:3]).astype(np.float32)
    return {"x": x, "y": y}


def init_params():
    k1, k2 = jax.random.split(jax.random.key(5))
    return {"hidden": nn.init_dense(k1, D, H), "out": nn.init_dense(k2, H, 1, scale=0.5)}


def loss_fn(params, batch, key):
    h = jnp.tanh(nn.apply_dense(params["hidden"], batch["x"]))
    pred = nn.apply_dense(params["out"], h)
    mse = jnp.mean(jnp.square(pred - batch["y"]))
    l2 = 1e-4 * sum(jnp.sum(jnp.square(p["w"])) for p in params.values())
    return mse + l2, {"mse": mse, "l2": l2}


def batches_with_nan(nan_at: int):
    """A batch function (pure in epoch and key) whose global step `nan_at` (1-based) has a NaN target."""
    data = dataset()
    spe = N // BS

    def batches(epoch, key):
        order = np.asarray(jax.random.permutation(key, N))
        for i in range(spe):
            idx = order[i * BS:(i + 1) * BS]
            batch = {"x": data["x"][idx], "y": data["y"][idx].copy()}
            if epoch * spe + i + 1 == nan_at:
                batch["y"][0] = np.nan
            yield batch

    return batches, spe


def run(ckpt_dir=None, pace: float = 0.0, hold_at_end: bool = False, nan_at: int | None = None):
    """Train; returns TrainResult. The callback only waits: it never changes the numbers."""
    total = CONFIG.epochs * (N // BS)

    def callback(step, params, record):
        if pace:
            time.sleep(pace)
        if hold_at_end and step == total:
            while True:  # the parent's SIGKILL ends this
                time.sleep(0.1)

    if nan_at is None:
        data, spe = dataset(), None
    else:
        data, spe = batches_with_nan(nan_at)
    return train.fit(loss_fn, init_params(), data, CONFIG, ckpt_dir=ckpt_dir, callback=callback,
                     steps_per_epoch=spe, progress=False)


def flatten(params) -> dict:
    """{"hidden/w": array, ...}: the params as flat named arrays, for an .npz."""
    return {"/".join(str(k.key) for k in path): np.asarray(v)
            for path, v in jax.tree_util.tree_flatten_with_path(params)[0]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("ckpt_dir")
    parser.add_argument("out")
    parser.add_argument("--pace", type=float, default=0.0)
    parser.add_argument("--hold-at-end", action="store_true")
    parser.add_argument("--nan-at", type=int, default=None)
    parser.add_argument("--sigterm", action="store_true")
    args = parser.parse_args(argv)
    if args.sigterm:
        from experiments.run import install_signal_handlers

        install_signal_handlers()
    from jsoft.errors import JsoftError
    from jsoft.files import save_npz

    try:
        params, hist = run(args.ckpt_dir, args.pace, args.hold_at_end, args.nan_at)
    except JsoftError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: rerun the same command to resume", file=sys.stderr)
        return 130
    save_npz(args.out, flatten(params))
    print(json.dumps({"step": hist["step"], "resumed_from": hist["resumed_from"], "stopped": hist["stopped"],
                      "final_loss": hist["loss"][-1] if hist["loss"] else None}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
