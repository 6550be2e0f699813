"""regress: train the recurrent soft-tissue regressor (with motion transfer and mirroring) and write model.msgpack."""
from __future__ import annotations

import argparse
import json
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

DEFAULTS = {
    "regress": {
        "hidden": 128,  # GRU width (the paper gives none; a step costs 0.65x that of 256 here)
        "epochs": 40,  # more overfit the default run's 96 sequences: 100 / 400 epochs gave 1.74 / 1.82 mm on new
                       # motions (GRU alone, 1.69 at 40); with the AR path 100 gave 1.67 against 1.60 at 40
        "batch_size": 16,  # windows per batch
        "learning_rate": 1.0e-3,
        "window": 240,  # frames per training window (4 s at 60 fps)
        "warmup": 30,  # frames at a window's start (mid-sequence) left out of the loss while the state settles
        "stride": 240,  # step between window starts (the last window of a sequence ends at its end)
        "raw_theta": False,  # ablation: raw joint rotations instead of theta_bar
        # Motion transfer across subjects (SoftSMPL Sec. 5.2). Off: with the AR path it made every held-out
        # split of the default run worse (new motion / new body / both, truth inputs, mm: 1.55 / 1.27 / 1.52
        # without; 1.64 / 1.31 / 1.57 with; 1.59 / 1.29 / 1.53 with 2 per subject and linear subject models;
        # 1.60 / 1.28 / 1.55 with the synthetic frames' loss weighted 0.25). For the GRU alone it helped new
        # motions and hurt new bodies (1.69 / 1.35 / 1.65 without, 1.64 / 1.43 / 1.61 with).
        "transfer": False,
        "mirror": True,  # left-right mirrored copies of every training sequence
        # Each subject-specific regressor R_B (motion transfer) sees only its subject's ~20 windows: small
        # batches and many epochs, or it is undertrained (40 one-batch epochs made transfer hurt: held-out
        # 1.80 mm, no better than zero offsets, against 1.53 mm without transfer).
        "subject_epochs": 100,
        "subject_batch_size": 4,
        "clip_norm": 1.0,
        # Shape parameters the regressor reads (the first k; None = all). With 8 training bodies all 16
        # identify each subject, and the regressor memorises them: held-out error 1.80 mm (= zero offsets)
        # after 1800 steps with 16, 1.50 mm with 2 (no transfer; new bodies 1.31 vs 1.80 mm).
        "betas": 2,
        # Transferred motions per subject (None = every one it did not perform: 42 here, and 672 synthetic
        # sequences beside 96 captured ones made the held-out error 1.90 mm, worse than zero offsets; 6 gave
        # 1.44 mm against 1.47 mm without transfer).
        "transfer_per_subject": 6,
        # Past codes the linear autoregressive path reads (0: the paper's GRU alone). The GRU alone smooths
        # the jiggle away (mean offset speed a third of the truth's) and lost to the Dyna-style AR(2)
        # baseline; with the path (ridge-initialised, trained with the GRU) 2 / 4 / 6 past codes gave
        # 1.60 / 1.55 / 1.55 mm on new motions (Dyna-style 1.59, GRU alone 1.69).
        "ar_order": 4,
    }
}

FPS = 60.0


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


# ---------------------------------------------------------------------------------------------------
# Sequences


def mirror_offsets(offsets, mirror_vertices):
    """Rest-space offsets (T, V, 3) of the left-right mirrored performance: F Delta[mirror(i)], F = diag(-1, 1, 1)."""
    return offsets[:, mirror_vertices] * np.array([-1.0, 1.0, 1.0], offsets.dtype)


def sequence_records(run: Path, names, body, soft_params, pose_params, mirror: bool):
    """Per training sequence (and its mirror): {"name", "subject", "motion", "gamma_bar" (T, D), "gamma_raw"
    (T, D'), "beta" (B,), "z" (T, L), "mask" (T,)}: both descriptors, so every variant shares one pass."""
    from jsoft import api
    from jsoft.data.store import read_fit
    from jsoft.models import soft_ae
    from jsoft.motion import mirror as mirror_motion

    desc_bar = jax.jit(lambda th, tr: api.descriptor({"pose_ae": pose_params}, th, tr, FPS))
    desc_raw = jax.jit(lambda th, tr: api.descriptor({}, th, tr, FPS))
    enc = jax.jit(lambda o: soft_ae.encode(soft_params, o))
    out = []
    for name in names:
        fit = read_fit(run, name)
        keep = ~fit["flagged"].astype(bool)
        variants = [("", fit["theta"], fit["trans"], fit["offsets"])]
        if mirror:
            th_m, tr_m = mirror_motion(fit["theta"], fit["trans"], body, fit["beta"])
            variants.append(("~mirror", th_m, tr_m, mirror_offsets(fit["offsets"], np.asarray(body.mirror_vertices))))
        subject, motion = split_name(name)
        for tag, th, tr, off in variants:
            th, tr = jnp.asarray(th, jnp.float32), jnp.asarray(tr, jnp.float32)
            out.append({"name": name + tag, "subject": subject, "motion": motion + tag,
                        "gamma_bar": np.asarray(desc_bar(th, tr)), "gamma_raw": np.asarray(desc_raw(th, tr)),
                        "beta": np.asarray(fit["beta"], np.float32), "z": np.asarray(enc(jnp.asarray(off, jnp.float32))),
                        "mask": keep.astype(np.float32)})
    return out


def with_gamma(records, raw_theta: bool):
    """The records with the variant's descriptor under "gamma"."""
    key = "gamma_raw" if raw_theta else "gamma_bar"
    return [dict(r, gamma=r[key]) for r in records]


def split_name(name: str) -> tuple[str, str]:
    """'<subject>_<motion>' -> (subject, motion): subjects are the part before the first underscore."""
    subject, _, motion = name.partition("_")
    return subject, motion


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


# ---------------------------------------------------------------------------------------------------
# Training


def train(records, rcfg: dict, seed: int, ckpt_dir: Path | None, epochs: int | None = None, desc: str = "regress",
          resume: bool = True, mesh=None, batch_size: int | None = None):
    """Fit one regressor on records; returns (params, history)."""
    from jsoft.models import regressor
    from jsoft.train import TrainConfig, fit

    data = windows(records, rcfg["window"], rcfg["warmup"], rcfg["stride"])
    if rcfg["betas"]:
        data["beta"] = data["beta"][:, : rcfg["betas"]]
    config = regressor.RegressorConfig(hidden=rcfg["hidden"], ar_order=rcfg["ar_order"])
    key = jax.random.key(seed)
    # Normalisation statistics from valid frames only (padding would pull the means to zero).
    valid = data["mask"] > 0
    params = regressor.init(key, config, data["gamma"][valid][None], data["beta"], data["z"][valid][None])
    if config.ar_order:
        params, _ = regressor.init_autoregression(params, data)
    tc = TrainConfig(epochs=epochs or rcfg["epochs"], batch_size=min(batch_size or rcfg["batch_size"], len(data["gamma"])),
                     learning_rate=rcfg["learning_rate"], clip_norm=rcfg["clip_norm"], seed=seed,
                     schedule="cosine", final_lr_scale=0.1, checkpoint_every=500)
    return fit(partial(regressor.loss, config=config), params, data, tc, ckpt_dir=ckpt_dir, resume=resume, desc=desc,
               mesh=mesh)


def predict_codes(params, gamma, beta):
    from jsoft.models import regressor

    z, _ = jax.jit(regressor.apply)(params, jnp.asarray(gamma), jnp.asarray(beta))
    return np.asarray(z)


def transfer(records, rcfg: dict, seed: int, ckpt_root: Path | None, resume: bool = True):
    """Motion transfer: subject B performing every other subject's motions, predicted by R_B.

    For each training subject B a subject-specific regressor R_B (on theta_bar descriptors) is trained on
    B's own sequences; it then maps the descriptor of each motion that B never performed (captured on
    another subject A) to B's soft-tissue codes. The new sequences pair A's motion with B's shape, so the
    final regressor cannot tie a shape to one subject's motion style. Returns records with both
    descriptors of A's motion, B's beta and the predicted codes.
    """
    subjects = sorted({r["subject"] for r in records})
    bar = with_gamma(records, raw_theta=False)
    new = []
    for k, b in enumerate(subjects):
        own = [r for r in bar if r["subject"] == b]
        own_motions = {r["motion"] for r in own}
        done = set(own_motions)
        params, _ = train(own, rcfg, seed + 1000 + k, None if ckpt_root is None else ckpt_root / f"R_{b}",
                          epochs=rcfg["subject_epochs"], desc=f"R_{b}", resume=resume,
                          batch_size=rcfg["subject_batch_size"])
        beta_b = own[0]["beta"]
        others = [r for r in bar if r["subject"] != b]
        cap = rcfg["transfer_per_subject"] or len(others)
        if rcfg["transfer_per_subject"]:  # a seeded subset: synthetic data must not drown the captured
            order = np.random.default_rng(seed + 2000 + k).permutation(len(others))
            others = [others[i] for i in order]
        for r in others:
            if r["motion"] in done:
                continue
            if len(done) - len(own_motions) >= cap:
                break
            done.add(r["motion"])
            z = predict_codes(params, r["gamma"][None], beta_b[None])[0]
            new.append({"name": f"{b}_{r['motion']}~from_{r['subject']}", "subject": b, "motion": r["motion"],
                        "gamma_bar": r["gamma_bar"], "gamma_raw": r["gamma_raw"], "beta": beta_b, "z": z,
                        "mask": r["mask"]})
    return new


def cached_transfer(records, rcfg: dict, seed: int, folder: Path, resume: bool = True):
    """`transfer`, stored in folder/transferred-<settings hash>.npz so every variant of a run that trains its
    subject regressors the same way reuses the same sequences (and variants that differ keep theirs)."""
    import hashlib

    from jsoft.files import read_npz, save_npz

    keys = ("gamma_bar", "gamma_raw", "beta", "z", "mask")
    # What the transferred sequences depend on besides the records.
    settings = {k: rcfg[k] for k in ("hidden", "window", "warmup", "stride", "learning_rate", "clip_norm", "betas",
                                         "subject_epochs", "subject_batch_size", "transfer_per_subject", "ar_order")}
    settings["seed"] = seed
    path = folder / f"transferred-{hashlib.sha1(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:10]}.npz"
    if resume and path.exists():
        d = read_npz(path, "transferred sequences written by the regress stage")
        meta = json.loads(str(d["meta"]))
        if isinstance(meta, dict) and meta.get("settings") == settings:
            return [{"name": m["name"], "subject": m["subject"], "motion": m["motion"],
                     **{k: d[f"{i}_{k}"] for k in keys}} for i, m in enumerate(meta["sequences"])]
    new = transfer(records, rcfg, seed, folder, resume=False)
    arrays = {f"{i}_{k}": r[k] for i, r in enumerate(new) for k in keys}
    arrays["meta"] = np.asarray(json.dumps({"settings": settings, "sequences": [
        {k: r[k] for k in ("name", "subject", "motion")} for r in new]}))
    folder.mkdir(parents=True, exist_ok=True)
    save_npz(path, arrays)
    return new


def assemble(soft_params, pose_params, reg_params, raw_theta: bool) -> dict:
    model = {"regressor": reg_params, "soft_ae": soft_params}
    if not raw_theta:
        model["pose_ae"] = pose_params
    return model


def train_variant(run: Path, cfg: dict, body, overrides: dict | None = None, out_dir: Path | None = None,
                  force: bool = False, records=None, redo_transfer: bool | None = None) -> dict:
    """Train one regressor variant (the full model, or an ablation via overrides) and write its model file.

    force retrains from scratch; the transferred sequences are redone too unless redo_transfer is False
    (variants of one eval run share them)."""
    from experiments.common import Timer
    from jsoft import api, distributed
    from jsoft.data.store import read_splits

    rcfg = dict(cfg["regress"], **(overrides or {}))
    out_dir = Path(out_dir or run)
    out_dir.mkdir(parents=True, exist_ok=True)
    soft_params, soft_meta = api.load(run / "soft_ae.msgpack")
    pose_params, _ = api.load(run / "pose_ae.msgpack")
    with Timer() as t_prep:
        if records is None:
            records = sequence_records(run, read_splits(run)["sequences"]["train"], body, soft_params, pose_params,
                                       rcfg["mirror"])
        if not rcfg["mirror"]:
            records = [r for r in records if not r["name"].endswith("~mirror")]
    with Timer() as t_transfer:
        extra = cached_transfer(records, rcfg, cfg["seed"], run / "logs" / f"transfer{'' if rcfg['mirror'] else '_nomirror'}",
                                resume=not (force if redo_transfer is None else redo_transfer)) if rcfg["transfer"] else []
    with Timer() as t_train:
        params, history = train(with_gamma(records + extra, rcfg["raw_theta"]), rcfg, cfg["seed"],
                                out_dir / "logs" / "regress_ckpt", resume=not force,
                                mesh=distributed.mesh_from_config(cfg))
    if not distributed.is_main():  # every process trained the same replicated params; one writes them
        return {}
    api.save(out_dir / "regressor.msgpack", params, {"format": "jsoft-regressor-1", "config": rcfg})
    model = assemble(soft_params, pose_params, params, rcfg["raw_theta"])
    meta = {"fps": FPS, "raw_theta": rcfg["raw_theta"], "transfer": rcfg["transfer"], "mirror": rcfg["mirror"],
            "soft_ae": soft_meta.get("config"), "regress": rcfg, "body": body.info.get("name"),
            "num_betas": body.num_betas, "num_vertices": body.num_vertices}
    api.save(out_dir / "model.msgpack", model, meta)
    return {"train_s": t_train.s, "transfer_s": t_transfer.s, "prepare_s": t_prep.s,
            "sequences": len(records), "transferred_sequences": len(extra),
            "steps_per_s": history.get("steps_per_s"),
            "final_loss": float(history["loss"][-1]) if history["loss"] else None}


def evaluate(run: Path, model, body, names) -> dict:
    """Mean offset error (mm) against the simulator's truth on sequences `names`, and for zero offsets."""
    from jsoft import api
    from jsoft.data.store import read_fit, read_truth
    from jsoft.metrics import vertex_error_mm

    ours, zero = [], []
    for name in names:
        truth = read_truth(run, name)
        fit = read_fit(run, name)
        gamma = api.descriptor(model, jnp.asarray(fit["theta"]), jnp.asarray(fit["trans"]), FPS)
        pred = np.asarray(jax.jit(api.apply)(model, gamma, jnp.asarray(fit["beta"])))
        ours.append(vertex_error_mm(pred, truth["offsets"]))
        zero.append(vertex_error_mm(np.zeros_like(truth["offsets"]), truth["offsets"]))
    return {"offsets_mm": float(np.mean(ours)) if ours else None, "zero_mm": float(np.mean(zero)) if zero else None,
            "sequences": len(names)}


def run(args: argparse.Namespace) -> int:
    from experiments.common import load_body, require, setup, update_metrics
    from jsoft import api
    from jsoft.data.store import read_splits

    cfg, run_dir = setup(args, "regress")
    require(run_dir, ["data/splits.json"], "data")
    require(run_dir, ["fit/summary.json"], "fit")
    require(run_dir, ["soft_ae.msgpack"], "ae")
    require(run_dir, ["pose_ae.msgpack"], "pose")
    if (run_dir / "model.msgpack").exists() and not args.force:
        print(f"regress: {run_dir / 'model.msgpack'} exists (use --force to retrain)")
        return 0
    body = load_body(cfg)
    report = train_variant(run_dir, cfg, body, force=args.force)
    if not report:  # not the main process
        return 0
    model, _ = api.load(run_dir / "model.msgpack")
    splits = read_splits(run_dir)
    report["held_out"] = evaluate(run_dir, model, body, splits["sequences"]["test"])
    update_metrics(run_dir, "regress", report)
    print(f"regress: held-out offsets {report['held_out']['offsets_mm']:.2f} mm (zero offsets "
          f"{report['held_out']['zero_mm']:.2f} mm), trained in {report['train_s']:.0f} s")
    return 0
