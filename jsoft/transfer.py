"""Training the soft-tissue regressor on sequence records, and motion transfer across subjects (SoftSMPL Sec. 5.2).

    params, history = train_regressor(records, settings, seed, ckpt_dir)      # records: jsoft.data.sequences
    extra = cached_transfer(records, settings, seed, folder)                   # synthetic sequences
    model = assemble(soft_params, pose_params, params, raw_theta=False)        # what jsoft.apply runs

`settings` is a plain dict with the regress stage's keys (docs/measurements/regress.md says what was
measured with them): hidden, ar_order, betas, window, warmup, stride, epochs, batch_size, learning_rate,
clip_norm, and for transfer subject_epochs, subject_batch_size, transfer_per_subject.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jsoft.data import names as seqnames
from jsoft.data.sequences import load_records, save_records, with_gamma, windows

# What the transferred sequences depend on besides the records (and the seed): a cache is valid for these.
TRANSFER_SETTINGS = ("hidden", "window", "warmup", "stride", "learning_rate", "clip_norm", "betas",
                     "subject_epochs", "subject_batch_size", "transfer_per_subject")


def _windows(records, settings: dict) -> dict:
    data = windows(records, settings["window"], settings["warmup"], settings["stride"])
    if settings["betas"]:
        data["beta"] = data["beta"][:, : settings["betas"]]
    return data


def curve_validation(soft_params, parts: dict, settings: dict, max_windows: int = 8):
    """validate(params) -> {"<part>_mm"}: mean vertex error (mm) of the decoded codes against the
    autoencoder's decoding of the fit's codes, over up to max_windows windows of each part's records (with
    "gamma"); and the same error of zero offsets per part (the line a curve must get below)."""
    from jsoft.models import regressor, soft_ae

    data = {k: {a: v[:max_windows] for a, v in _windows(r, settings).items()} for k, r in parts.items() if r}
    decode = jax.jit(lambda z: soft_ae.decode(soft_params, z))
    truth = {k: [np.asarray(decode(jnp.asarray(z))) for z in d["z"]] for k, d in data.items()}

    def err(k, offsets_of):
        m = data[k]["mask"]
        e = [np.linalg.norm(offsets_of(i) - truth[k][i], axis=-1).mean(-1) for i in range(len(m))]
        return float(1000.0 * (np.stack(e) * m).sum() / max(m.sum(), 1.0))

    def validate(params):
        z, _ = jax.jit(regressor.apply)(params, jnp.asarray(np.concatenate([d["gamma"] for d in data.values()])),
                                        jnp.asarray(np.concatenate([d["beta"] for d in data.values()])))
        out, start = {}, 0
        for k, d in data.items():
            zk = z[start:start + len(d["z"])]
            out[f"{k}_mm"] = err(k, lambda i, zk=zk: np.asarray(decode(zk[i])))
            start += len(d["z"])
        return out

    zero = {k: err(k, lambda i, k=k: np.zeros_like(truth[k][i])) for k in data}
    return validate, zero


def train_regressor(records, settings: dict, seed: int, ckpt_dir: Path | None, epochs: int | None = None,
                    desc: str = "regress", resume: bool = True, mesh=None, batch_size: int | None = None,
                    validate=None):
    """Fit one regressor on records (with "gamma"); returns (params, history). validate(params) -> dict
    (`curve_validation`) is recorded in history["val"] about 16 times."""
    from jsoft.models import regressor
    from jsoft.train import TrainConfig, fit

    data = _windows(records, settings)
    config = regressor.RegressorConfig(hidden=settings["hidden"], ar_order=settings["ar_order"])
    key = jax.random.key(seed)
    # Normalisation statistics from valid frames only (padding would pull the means to zero).
    valid = data["mask"] > 0
    params = regressor.init(key, config, data["gamma"][valid][None], data["beta"], data["z"][valid][None])
    if config.ar_order:
        params, _ = regressor.init_autoregression(params, data)
    epochs = epochs or settings["epochs"]
    batch = min(batch_size or settings["batch_size"], len(data["gamma"]))
    steps = epochs * (len(data["gamma"]) // batch)
    tc = TrainConfig(epochs=epochs, batch_size=batch,
                     learning_rate=settings["learning_rate"], clip_norm=settings["clip_norm"], seed=seed,
                     schedule="cosine", final_lr_scale=0.1, checkpoint_every=500,
                     validate_every=max(steps // 16, 1) if validate else 0,
                     lr_scales=(("ar", float(settings["ar_learning_rate_scale"])),) if config.ar_order else ())
    return fit(regressor.loss, params, data, tc, ckpt_dir=ckpt_dir, resume=resume, desc=desc, mesh=mesh,
               validate=validate)


def predict_codes(params, gamma, beta) -> np.ndarray:
    """Regressor codes z (N, T, L) of descriptors gamma (N, T, D) and shapes beta (N, B)."""
    from jsoft.models import regressor

    z, _ = jax.jit(regressor.apply)(params, jnp.asarray(gamma), jnp.asarray(beta))
    return np.asarray(z)


def transfer(records, settings: dict, seed: int, ckpt_root: Path | None, resume: bool = True) -> list[dict]:
    """Motion transfer: subject B performing every other subject's motions, predicted by R_B.

    For each training subject B a subject-specific regressor R_B (GRU alone, on theta_bar descriptors) is trained on
    B's own sequences; it then maps the descriptor of each motion that B never performed (captured on
    another subject A) to B's soft-tissue codes. The new sequences pair A's motion with B's shape, so the
    final regressor cannot tie a shape to one subject's motion style. Returns records with both
    descriptors of A's motion, B's beta and the predicted codes (no "mirror": they are never filtered).

    A motion is (its name, whether the record is a mirrored copy): a copy of B's '09_10' counts as B
    performing '09_10-mirror' only among copies, not against a captured '09_10-mirror' sequence.
    """
    subjects = sorted({r["subject"] for r in records})
    # R_B is the paper's regressor, the GRU alone, whatever the final model's AR order: on one subject's
    # 12-20 windows the AR path's least squares is unstable for ridge weights up to 1 at 3 of the default
    # run's 8 training subjects, and its training diverged (docs/measurements/regress.md).
    settings = {**settings, "ar_order": 0}
    bar = with_gamma(records, raw_theta=False)
    motion = lambda r: (r["motion"], r["mirror"])  # noqa: E731
    new = []
    for k, b in enumerate(subjects):
        own = [r for r in bar if r["subject"] == b]
        own_motions = {motion(r) for r in own}
        done = set(own_motions)
        params, _ = train_regressor(own, settings, seed + 1000 + k, None if ckpt_root is None else ckpt_root / f"R_{b}",
                                    epochs=settings["subject_epochs"], desc=f"R_{b}", resume=resume,
                                    batch_size=settings["subject_batch_size"])
        beta_b = own[0]["beta"]
        others = [r for r in bar if r["subject"] != b]
        cap = settings["transfer_per_subject"] or len(others)
        if settings["transfer_per_subject"]:  # a seeded subset: synthetic data must not drown the captured
            order = np.random.default_rng(seed + 2000 + k).permutation(len(others))
            others = [others[i] for i in order]
        for r in others:
            if motion(r) in done:
                continue
            if len(done) - len(own_motions) >= cap:
                break
            done.add(motion(r))
            z = predict_codes(params, r["gamma"][None], beta_b[None])[0]
            new.append({"name": f"{seqnames.join(b, r['motion'])}~from_{r['subject']}", "subject": b,
                        "motion": r["motion"], "gamma_bar": r["gamma_bar"], "gamma_raw": r["gamma_raw"],
                        "beta": beta_b, "z": z, "mask": r["mask"]})
    return new


def _cache_key(settings: dict, seed: int) -> dict:
    return {**{k: settings[k] for k in TRANSFER_SETTINGS}, "seed": seed}


def transfer_cache(settings: dict, seed: int, folder: Path) -> Path:
    """Where `cached_transfer` keeps the sequences of these settings and seed."""
    key = _cache_key(settings, seed)
    return Path(folder) / f"transferred-{hashlib.sha1(json.dumps(key, sort_keys=True).encode()).hexdigest()[:10]}.npz"


def recode(new: list[dict], from_params: dict, to_params: dict) -> list[dict]:
    """Transferred records re-expressed in another autoencoder's codes: z' = E'(D(z)). The transferred
    offsets D(z) are data; a seed with its own autoencoder reads them through its own encoder."""
    from jsoft.models import soft_ae

    fn = jax.jit(lambda z: soft_ae.encode(to_params, soft_ae.decode(from_params, z)))
    return [{**r, "z": np.asarray(fn(jnp.asarray(r["z"]))).astype(np.float32)} for r in new]


def cached_transfer(records, settings: dict, seed: int, folder: Path, resume: bool = True) -> list[dict]:
    """`transfer`, stored in folder/transferred-<settings hash>.npz so every variant of a run that trains its
    subject regressors the same way reuses the same sequences (and variants that differ keep theirs)."""
    key, path = _cache_key(settings, seed), transfer_cache(settings, seed, folder)
    new = load_records(path, key) if resume else None
    if new is None:
        new = transfer(records, settings, seed, folder, resume=False)
        save_records(path, new, key)
    return new


def assemble(soft_params, pose_params, reg_params, raw_theta: bool) -> dict:
    """The model jsoft.apply runs: regressor and soft-tissue decoder, and the pose encoder unless raw theta."""
    model = {"regressor": reg_params, "soft_ae": soft_params}
    if not raw_theta:
        model["pose_ae"] = pose_params
    return model
