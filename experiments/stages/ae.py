"""ae: train the PCA-initialised soft-tissue autoencoder and compare it with PCA (Table 1)."""
from __future__ import annotations

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

DEFAULTS = {
    "ae": {
        "latent": 50,  # the latent size the rest of the pipeline uses
        "sizes": [25, 50, 100],  # sizes compared with PCA (Table 1); the run's own size is always trained
        "hidden": 256,
        "units": 2,
        "pca_dim_factor": 2,  # P = factor x latent PCA directions around the nonlinear core
        "train_pca": True,
        "dropout": 0.1,
        # Weight of the normal term against the surface term (the paper's 1000 suits its data's balance of
        # the two, not ours: docs/measurements/ae.md).
        "lambda_norm": 1.0,
        "normal_frames": 32,  # L_norm on the first k frames of each shuffled batch (None: all; docs/measurements/ae.md)
        "epochs": 15,
        "batch_size": 256,
        "learning_rate": 1.0e-4,
        "frame_stride": 2,  # train on every n-th frame (neighbouring frames are nearly identical)
    }
}


def check_config(cfg: dict) -> str | None:
    a = cfg["ae"]
    for key in ("latent", "hidden", "epochs", "batch_size", "frame_stride", "pca_dim_factor"):
        if a[key] < 1:
            return f"'ae.{key}' = {a[key]} (expected at least 1)"
    if any((not isinstance(s, int)) or s < 1 for s in a["sizes"]):
        return f"'ae.sizes' = {a['sizes']} (expected positive integers)"
    return None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from experiments.common import add_stage_arguments

    add_stage_arguments(parser)
    parser.add_argument("--sizes", default=None, help="comma-separated latent sizes to compare with PCA, e.g. 25,50,100")
    parser.add_argument("--seeds", type=int, default=1,
                        help="seeds of the pipeline's autoencoder (ae.latent): seed k>0 goes to seeds/<k>/soft_ae.msgpack")


def split_test(splits: dict) -> dict:
    """Test sequences grouped by what is new in them: the motion (training subject) or the body (motion or not)."""
    from jsoft.data.names import subject_of

    train_subjects = set(splits["subjects"]["train"])
    out = {"new_motion": [], "new_body": []}
    for name in splits["sequences"]["test"]:
        out["new_motion" if subject_of(name) in train_subjects else "new_body"].append(name)
    return out


def load_offsets(run: Path, names, stride: int = 1):
    """Fitted offsets of sequences, stacked: (N, V, 3) float32 metres, subject index (N,), betas per subject,
    frames per sequence."""
    from jsoft.data.names import subject_of
    from jsoft.data.store import read_fit

    deltas, subj, betas, index = [], [], [], {}
    for name in names:
        fit = read_fit(run, name)
        keep = ~fit["flagged"].astype(bool)
        off = fit["offsets"][keep][::stride]
        s = subject_of(name)
        if s not in index:
            index[s] = len(betas)
            betas.append(np.asarray(fit["beta"], np.float32))
        deltas.append(off)
        subj.append(np.full(len(off), index[s], np.int32))
    return np.concatenate(deltas), np.concatenate(subj), np.stack(betas), np.array([len(d) for d in deltas])


def rest_of(body, betas):
    from jsoft.body import shaped

    return np.asarray(shaped(body, jnp.asarray(betas)))


def errors(reconstruct, deltas, rests, subj, faces, lengths=None, chunk: int = 512) -> dict:
    """Mean per-vertex error (mm) and mean normal error |1 - n.n'| of a reconstruction function; with the
    frames per sequence `lengths`, also "per_sequence_mm" (N,), each sequence's mean."""
    from jsoft.models.soft_ae import normal_error

    def per_frame(d, r):  # one batched reconstruction; the normal error per frame
        rec = reconstruct(d)
        return (jnp.mean(jnp.linalg.norm(rec - d, axis=-1), -1),
                jax.vmap(lambda *a: normal_error(*a, faces))(r, d, rec))

    fn = jax.jit(per_frame)
    mm, normal = [], []
    for i in range(0, len(deltas), chunk):
        e = fn(jnp.asarray(deltas[i:i + chunk]), jnp.asarray(rests[subj[i:i + chunk]]))
        mm.append(np.asarray(e[0], np.float64))
        normal.append(np.asarray(e[1], np.float64))
    mm, normal = np.concatenate(mm) * 1000.0, np.concatenate(normal)
    out = {"mm": float(mm.mean()), "normal": float(normal.mean())}
    if lengths is not None:
        out["per_sequence_mm"] = [float(x.mean()) for x in np.split(mm, np.cumsum(lengths)[:-1])]
    return out


def table_of(values: dict, frames: dict, sizes, seed: int, normals: dict | None = None) -> tuple[list[dict], list[dict]]:
    """Table 1 with intervals, and AE - PCA paired differences, from per-sequence errors.

    values {"pca_<dim>" | "ae_<dim>": {group: [[mm per sequence] per seed]}}, frames {group: [frames per
    sequence]}, normals (optional) {the same keys: {group: mean normal error |1 - n.n'|, seed 0}} -> (rows
    {"method", "dim", "seeds", "<group>_mm", "<group>_ci95", "<group>_normal"}, comparisons {"dim", "group",
    "difference", "ci95", "win"}): means and 95 % bootstrap intervals over test sequences and seeds
    (`jsoft.stats`); AE beats PCA only where the paired interval lies below zero.
    """
    from jsoft.stats import bootstrap_ci, paired

    rows, comparisons = [], []
    for dim in sizes:
        for method in ("pca", "ae"):
            v = values[f"{method}_{dim}"]
            row = {"method": method, "dim": dim, "seeds": len(next(iter(v.values())))}
            for g, per_seed in v.items():
                mean, ci = bootstrap_ci(per_seed, frames[g], seed=seed)
                row[f"{g}_mm"], row[f"{g}_ci95"] = mean, list(ci)
                if normals:
                    row[f"{g}_normal"] = normals[f"{method}_{dim}"][g]
            rows.append(row)
        for g in frames:
            diff, ci = bootstrap_ci(paired(values[f"ae_{dim}"][g], values[f"pca_{dim}"][g]), frames[g], seed=seed)
            comparisons.append({"dim": dim, "group": g, "difference": diff, "ci95": list(ci), "win": ci[1] < 0})
    return rows, comparisons


def train_ae(deltas, subj, rests, faces, a: dict, latent: int, seed: int, ckpt: Path | None, resume: bool, pca,
             mesh=None, curves: dict | None = None):
    """(params, config, history) of one autoencoder; with curves {"train": (d, s, r), "validation": (d, s, r)}
    (frames, subject index, rests) their mean vertex errors (mm) are recorded in history["val"] ~16 times."""
    from jsoft.models import soft_ae
    from jsoft.train import TrainConfig

    config = soft_ae.SoftAEConfig(latent=latent, pca_dim=a["pca_dim_factor"] * latent, hidden=a["hidden"],
                                  units=a["units"], dropout=a["dropout"], lambda_norm=a["lambda_norm"],
                                  normal_frames=a["normal_frames"],
                                  train_pca=a["train_pca"])
    batch = min(a["batch_size"], len(deltas))
    steps = a["epochs"] * (len(deltas) // batch)
    def validate(p):
        return {f"{k}_mm": soft_ae.mean_error_mm(p, d) for k, (d, _, _) in curves.items()}

    tc = TrainConfig(epochs=a["epochs"], batch_size=batch, learning_rate=a["learning_rate"],
                     seed=seed, checkpoint_every=1000, schedule="cosine", final_lr_scale=0.1,
                     validate_every=max(steps // 16, 1) if curves else 0)
    params, history = soft_ae.train(config, pca, deltas, subj, rests, faces, tc, seed, ckpt_dir=ckpt, resume=resume,
                                    desc=f"ae-{latent}", mesh=mesh, validate=validate if curves else None)
    return params, config, history


def figure(table, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), sharey=True)
    for ax, split in zip(axes, ("new_motion", "new_body")):
        for method, style in (("pca", "o--"), ("ae", "s-")):
            rows = sorted((r for r in table if r["method"] == method), key=lambda r: r["dim"])
            mean = np.array([r[f"{split}_mm"] for r in rows])
            ci = np.array([r[f"{split}_ci95"] for r in rows]).reshape(-1, 2)
            ax.errorbar([r["dim"] for r in rows], mean, yerr=np.abs(ci - mean[:, None]).T, fmt=style, capsize=3,
                        label=method.upper())
        ax.set_title({"new_motion": "held-out motions", "new_body": "held-out bodies"}[split])
        ax.set_xlabel("subspace size")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("mean vertex error (mm)")
    axes[0].legend()
    fig.tight_layout()
    from jsoft.viz.render import save_figure

    save_figure(path, fig, dpi=120)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    from experiments.common import Timer, load_body, require, seed_dir, setup
    from jsoft.data.store import read_splits

    cfg, run_dir = setup(args, "ae")
    require(run_dir, ["data/splits.json"], "data")
    require(run_dir, ["fit/summary.json"], "fit")
    out = run_dir / "soft_ae.msgpack"
    a = cfg["ae"]
    done = out.exists() and not args.force
    if done and all((seed_dir(run_dir, k) / "soft_ae.msgpack").exists() for k in range(1, args.seeds)):
        print(f"ae: {out} exists (use --force to retrain)")
        return 0
    body = load_body(cfg)
    faces = np.asarray(body.faces)
    splits = read_splits(run_dir)
    with Timer() as t_load:
        deltas, subj, betas, _ = load_offsets(run_dir, splits["sequences"]["train"], a["frame_stride"])
        rests = rest_of(body, betas)
        # What the size comparison scores on; the extra seeds alone need neither.
        tests, curves_data = _held_out(run_dir, body, splits, deltas, subj, rests, curves=not done)
    if not done:
        _compare(args, cfg, run_dir, body, faces, deltas, subj, rests, tests, curves_data, t_load.s)
    _extra_seeds(args, cfg, run_dir, faces, deltas, subj, rests, tests)
    return 0


def _held_out(run_dir, body, splits, deltas, subj, rests, curves: bool = True):
    """(tests {group: (frames, subject index, rests, frames per sequence)} of `split_test`, the convergence
    curves' data: ~1000 frames each of train and validation, None without validation sequences or curves)."""
    tests = {}
    for split, names in split_test(splits).items():
        if names:
            d, s, b, n = load_offsets(run_dir, names, 1)
            tests[split] = (d, s, rest_of(body, b), n)
    curves_data = None
    if curves and splits["sequences"]["validation"]:
        d, s, b, _ = load_offsets(run_dir, splits["sequences"]["validation"], 1)
        pick = lambda n: slice(None, None, max(n // 1000, 1))  # noqa: E731
        curves_data = {"train": (deltas[pick(len(deltas))], subj[pick(len(deltas))], rests),
                       "validation": (d[pick(len(d))], s[pick(len(d))], rest_of(body, b))}
    return tests, curves_data


def _pca(cfg, deltas, width):
    from jsoft.models import pca as pca_lib

    return pca_lib.fit(jnp.asarray(deltas.reshape(len(deltas), -1)), min(width, len(deltas) - 1),
                       key=jax.random.key(cfg["seed"]))


def _extra_seeds(args, cfg, run_dir, faces, deltas, subj, rests, tests) -> None:
    """Seeds 1..N-1 of the pipeline's autoencoder (`experiments.common.seed_dir`), scored on the test groups
    into Table 1's row of that size; metrics.json's ae.seeds."""
    from experiments.common import read_metrics, seed_dir, seed_of, update_metrics
    from jsoft import api, distributed
    from jsoft.models import soft_ae

    a = cfg["ae"]
    todo = [k for k in range(1, args.seeds) if args.force or not (seed_dir(run_dir, k) / "soft_ae.msgpack").exists()]
    pca_full = _pca(cfg, deltas, a["pca_dim_factor"] * max(sorted(set(a["sizes"]) | {a["latent"]}))) if todo else None
    for k in todo:
        folder = seed_dir(run_dir, k)
        params, config, _ = train_ae(deltas, subj, rests, faces, a, a["latent"], seed_of(cfg, k),
                                     folder / "logs" / f"ae_{a['latent']}_ckpt", not args.force, pca_full,
                                     distributed.mesh_from_config(cfg))
        if distributed.is_main():
            api.save(folder / "soft_ae.msgpack", params, {"format": "jsoft-soft-ae-1", "config": config._asdict()})
        print(f"ae: seed {k} of latent {a['latent']} -> {folder / 'soft_ae.msgpack'}")
    if not (distributed.is_main() and "values" in read_metrics(run_dir).get("ae", {})):
        return
    m = read_metrics(run_dir)["ae"]
    key = f"ae_{a['latent']}"
    per_seed = {g: v[:1] for g, v in m["values"][key].items()}
    for k in range(1, args.seeds):
        params, _ = api.load(seed_dir(run_dir, k) / "soft_ae.msgpack")
        for g, (d, s, r, n) in tests.items():
            per_seed[g].append(errors(lambda x, p=params: soft_ae.reconstruct(p, x), d, r, s, faces, n)["per_sequence_mm"])
    values = dict(m["values"], **{key: per_seed})
    table, comparisons = table_of(values, m["frames"], sorted({r["dim"] for r in m["table"]}), cfg["seed"], m["normals"])
    update_metrics(run_dir, "ae", dict(m, seeds=max(args.seeds, 1), values=values, table=table,
                                       comparisons=comparisons, ae_beats_pca_everywhere=all(c["win"] for c in comparisons)))


def _score(values: dict, normals: dict, key: str, reconstruct, tests, faces) -> None:
    """Seed 0's per-sequence errors of one reconstruction on every test group into values[key], its mean
    normal errors into normals[key] (`table_of`'s inputs)."""
    values[key], normals[key] = {}, {}
    for g, (d, s, r, n) in tests.items():
        e = errors(reconstruct, d, r, s, faces, n)
        values[key][g], normals[key][g] = [e["per_sequence_mm"]], e["normal"]


def _compare(args, cfg, run_dir, body, faces, deltas, subj, rests, tests, curves_data, load_s) -> None:
    """Table 1: each size's autoencoder against PCA on the test groups; the pipeline's size to soft_ae.msgpack."""
    from experiments.common import Timer, curve_of, update_metrics
    from jsoft import api, distributed
    from jsoft.models import pca as pca_lib
    from jsoft.models import soft_ae

    a = cfg["ae"]
    sizes = [int(s) for s in args.sizes.split(",")] if args.sizes else list(a["sizes"])
    sizes = sorted(set(sizes) | {a["latent"]})
    print(f"ae: {len(deltas)} training frames, test: " + ", ".join(f"{k} {len(v[0])}" for k, v in tests.items()))
    with Timer() as t_pca:
        pca_full = _pca(cfg, deltas, a["pca_dim_factor"] * max(sizes))
    values, normals, timings, kept, curves = {}, {}, {}, None, {}
    for latent in sizes:
        pca_l = pca_lib.truncate(pca_full, latent)
        rec_pca = lambda d, p=pca_l: pca_lib.reconstruct(p, d.reshape(d.shape[0], -1)).reshape(d.shape)  # noqa: E731
        _score(values, normals, f"pca_{latent}", rec_pca, tests, faces)
        with Timer() as t_train:
            params, config, history = train_ae(deltas, subj, rests, faces, a, latent, cfg["seed"],
                                               run_dir / "logs" / f"ae_{latent}_ckpt", not args.force, pca_full,
                                               distributed.mesh_from_config(cfg), curves_data)
        if curves_data:
            vd, vs, vr = curves_data["validation"]
            curves[f"AE {latent}"] = curve_of(history, errors(rec_pca, vd, vr, vs, faces)["mm"])
        rec_ae = lambda d, p=params: soft_ae.reconstruct(p, d)  # noqa: E731
        _score(values, normals, f"ae_{latent}", rec_ae, tests, faces)
        timings[str(latent)] = {"train_s": t_train.s, "steps_per_s": history.get("steps_per_s"),
                                "final_loss": float(history["loss"][-1]) if history["loss"] else None}
        mean = lambda v, g: np.average(v[0], weights=tests[g][3])  # noqa: E731  (frame-weighted, as Table 1)
        print(f"ae: latent {latent}: PCA " + ", ".join(f"{g} {mean(v, g):.2f}" for g, v in values[f"pca_{latent}"].items())
              + " | AE " + ", ".join(f"{g} {mean(v, g):.2f}" for g, v in values[f"ae_{latent}"].items())
              + f" mm ({t_train.s:.0f} s)")
        if distributed.is_main():
            api.save(run_dir / f"soft_ae_{latent}.msgpack", params, {"format": "jsoft-soft-ae-1", "config": config._asdict()})
        if latent == a["latent"]:
            kept = (params, config)
    params, config = kept
    if not distributed.is_main():  # every process trained the same replicated params; one writes them
        return
    api.save(run_dir / "soft_ae.msgpack", params, {"format": "jsoft-soft-ae-1", "config": config._asdict()})
    (run_dir / "figures").mkdir(exist_ok=True)
    frames = {g: [int(x) for x in t[3]] for g, t in tests.items()}
    table, comparisons = table_of(values, frames, sizes, cfg["seed"], normals)
    if tests:
        figure(table, run_dir / "figures" / "ae_vs_pca.png")
    update_metrics(run_dir, "ae", {"table": table, "values": values, "normals": normals, "frames": frames,
                                   "comparisons": comparisons,
                                   "latent": a["latent"], "ae_beats_pca_everywhere": all(c["win"] for c in comparisons),
                                   "train_frames": int(len(deltas)), "timings": timings, "curves": curves,
                                   "load_s": load_s, "pca_s": t_pca.s, "seeds": 1})
