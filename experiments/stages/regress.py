"""regress: train the recurrent soft-tissue regressor (with motion transfer and mirroring) and write model.msgpack."""
from __future__ import annotations

import argparse

DEFAULTS = {
    "regress": {
        "hidden": 128,  # GRU width (the paper gives none)
        "epochs": 40,  # passes over the training windows (more overfit: docs/measurements/regress.md)
        "batch_size": 16,  # windows per batch
        "learning_rate": 1.0e-3,
        "window": 240,  # frames per training window (4 s at 60 fps)
        "warmup": 30,  # frames at a window's start (mid-sequence) left out of the loss while the state settles
        "stride": 240,  # step between window starts (the last window of a sequence ends at its end)
        "raw_theta": False,  # ablation: raw joint rotations instead of theta_bar
        "transfer": False,  # motion transfer across subjects (SoftSMPL Sec. 5.2; off: measured worse with the AR path)
        "mirror": True,  # left-right mirrored copies of every training sequence
        # Training of each subject-specific regressor R_B of motion transfer, which sees only its subject's
        # windows: small batches and many epochs, or it is undertrained.
        "subject_epochs": 100,
        "subject_batch_size": 4,
        "clip_norm": 1.0,
        # Shape parameters the regressor reads (the first k; None = all): with few training bodies all of
        # them identify each subject and the regressor memorises them.
        "betas": 2,
        "transfer_per_subject": 6,  # transferred motions per subject (None = every one it did not perform)
        "ar_order": 4,  # past codes the linear autoregressive path reads (0: the paper's GRU alone)
        # Adam's rate on that path, relative to learning_rate: it starts from its least-squares fit, and at the
        # full rate every one of its coefficients moves by the rate in the first steps at once.
        "ar_learning_rate_scale": 0.1,
    }
}


def check_config(cfg: dict) -> str | None:
    r = cfg["regress"]
    for key in ("hidden", "epochs", "batch_size", "window", "stride", "subject_epochs", "subject_batch_size"):
        if r[key] < 1:
            return f"'regress.{key}' = {r[key]} (expected at least 1)"
    if r["ar_order"] < 0:
        return f"'regress.ar_order' = {r['ar_order']} (expected 0, the paper's GRU alone, or a number of past codes)"
    for key in ("betas", "transfer_per_subject"):
        if r[key] is not None and (not isinstance(r[key], int) or isinstance(r[key], bool) or r[key] < 1):
            return f"'regress.{key}' = {r[key]!r} (expected a positive integer or null)"
    if not 0 <= r["warmup"] < r["window"]:
        return f"'regress.warmup' = {r['warmup']} (expected 0 <= warmup < window = {r['window']})"
    return None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from experiments.common import add_stage_arguments

    add_stage_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from experiments.common import load_body, require, setup, train_regressor_variant, update_metrics
    from jsoft.data.store import read_splits
    from jsoft.evaluation import regressor_model, selection_score, zero_model
    from jsoft import api

    cfg, run_dir = setup(args, "regress")
    require(run_dir, ["data/splits.json"], "data")
    require(run_dir, ["fit/summary.json"], "fit")
    require(run_dir, ["soft_ae.msgpack"], "ae")
    require(run_dir, ["pose_ae.msgpack"], "pose")
    if (run_dir / "model.msgpack").exists() and not args.force:
        print(f"regress: {run_dir / 'model.msgpack'} exists (use --force to retrain)")
        return 0
    body = load_body(cfg)
    report = train_regressor_variant(run_dir, cfg, body, force=args.force, curves=True)
    if not report:  # not the main process
        return 0
    # Scored on validation, never on test: test numbers are the eval stage's, once the choices are frozen.
    val = read_splits(run_dir)["sequences"]["validation"]
    model, _ = api.load(run_dir / "model.msgpack")
    report["validation"] = {"offsets_mm": selection_score(run_dir, body, regressor_model(model), val),
                            "zero_mm": selection_score(run_dir, body, zero_model(body), val), "sequences": len(val)}
    update_metrics(run_dir, "regress", report)
    v = report["validation"]
    print(f"regress: trained in {report['train_s']:.0f} s; " + (
        f"validation offsets {v['offsets_mm']:.2f} mm (zero offsets {v['zero_mm']:.2f} mm, fitted protocol)"
        if val else "no validation sequences"))
    return 0
