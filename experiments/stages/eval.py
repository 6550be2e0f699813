"""eval: reproduce SoftSMPL's evaluation (baselines, ablations, speed vs shape, runtime) and write report.md."""
from __future__ import annotations

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jsoft.api import MODEL_FPS as FPS  # the models' rate: renders are resampled to it

DEFAULTS = {
    "eval": {
        "variants": ["paper", "paper_ar", "ours", "ours_transfer", "ours_raw_theta"],
        "paper_epochs": 100,  # the paper's regressor as published trains 100 epochs (batch 10)
        "dyna_latent": 50,
        "beta1": [-2.5, -2.0, -1.5, -1.0, -0.5, 0.0, 0.5],
        "speed_sequences": 4,  # test sequences for the speed-vs-beta[1] curve
        "speed_frames": 300,  # frames of each (the simulator adds its own burn-in)
        "render_clips": ["01_01", "09_10"],  # new motion + new subject renders (Figure 8)
        "render_frames": 4,
        "gif_frames": 90,
        "runtime_rounds": 20,  # interleaved rounds of 10 calls for the runtime profile
        "workers": 2,  # regressor rows trained side by side in this many processes (1: one after another)
    }
}

# Regressor rows over the run's regress config. "paper" is SoftSMPL's regressor as published (GRU alone,
# theta_bar, motion transfer, batch 10, eval.paper_epochs epochs); each other row adds or removes one of
# our changes. "ours" is the run's own model (model.msgpack); a row whose settings are the config's
# reuses it instead of training a copy.
VARIANTS = {
    "paper": {"ar_order": 0, "raw_theta": False, "transfer": True, "batch_size": 10},
    "paper_ar": {"raw_theta": False, "transfer": True, "batch_size": 10},
    "ours": {},
    "ours_transfer": {"transfer": True},
    "ours_raw_theta": {"raw_theta": True},
}
LABELS = {
    "zero": "plain skinning (zero offsets)",
    "dyna_phi": "Dyna-style AR(2), coefficients linear in phi: READS THE SIMULATOR'S fatness variable",
    "dyna_beta": "Dyna-style AR(2), coefficients linear in beta[1] (no simulator variable)",
    "paper": "the paper's regressor as published: GRU alone, theta_bar, motion transfer, batch 10",
    "paper_ar": "the paper's regressor + our linear autoregressive path",
    "ours": "ours: this run's regress config",
    "ours_transfer": "ours + motion transfer",
    "ours_raw_theta": "ours with raw theta instead of theta_bar",
}

DEFAULT_AR_ORDER = 4  # the AR path of "paper_ar" when the run's own model has none


def variant_settings(cfg: dict, variant: str) -> dict:
    """The overrides of a row over the run's regress settings (the paper's epochs and AR order resolved)."""
    out = dict(VARIANTS[variant])
    if variant.startswith("paper"):
        out["epochs"] = cfg["eval"]["paper_epochs"]
    if variant == "paper_ar":
        out["ar_order"] = cfg["regress"]["ar_order"] or DEFAULT_AR_ORDER
    return out


def check_config(cfg: dict) -> str | None:
    unknown = [v for v in cfg["eval"]["variants"] if v not in VARIANTS]
    if unknown:
        return f"'eval.variants' has unknown {unknown} (expected some of {list(VARIANTS)})"
    if cfg["eval"]["workers"] < 1:
        return f"'eval.workers' = {cfg['eval']['workers']} (expected at least 1)"
    if cfg["eval"]["paper_epochs"] < 1:
        return f"'eval.paper_epochs' = {cfg['eval']['paper_epochs']} (expected at least 1)"
    return None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from experiments.common import add_stage_arguments

    add_stage_arguments(parser)
    parser.add_argument("--seeds", type=int, default=None,
                        help="seeds of every regressor row (default: the autoencoder seeds the ae stage trained)")


# ---------------------------------------------------------------------------------------------------
# Figures and renders


def plot_speed(curves: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6))
    styles = {"truth": ("k", "-", "simulator truth"), "ours": ("#d6278e", "-", "ours"),
              "ours_transfer": ("#2a9d8f", "--", "ours + transfer"), "ours_raw_theta": ("#8d99ae", ":", "ours, raw theta"),
              "paper": ("#9b5de5", ":", "paper's regressor"), "paper_ar": ("#f4a261", "--", "paper + AR path"),
              "dyna_phi": ("#1d3557", "-.", "Dyna-style (phi)"), "dyna_beta": ("#457b9d", ":", "Dyna-style (beta)")}
    for key, (c, ls, label) in styles.items():
        if key in curves:
            ax.plot(curves["beta1"], curves[key], color=c, linestyle=ls, marker="o", ms=3, label=label)
            if key in ("truth", "ours"):  # the two the claim compares
                lo, hi = np.asarray(curves["ci95"][key]).T
                ax.fill_between(curves["beta1"], lo, hi, color=c, alpha=0.15, lw=0)
    ax.set_xlabel("beta[1] (negative = heavier)")
    ax.set_ylabel("mean vertex speed of offsets (mm/s)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    from jsoft.viz.render import save_figure

    save_figure(path, fig, dpi=130)
    plt.close(fig)


def curve_figure(curves: dict, path: Path, title: str, floor_label: str) -> None:
    """Train and validation error vs step per model (curves {label: {"step", "train_mm", "validation_mm",
    "floor_mm"}}), the floor line (PCA of the same size; zero offsets) dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 3.6))
    for i, (label, c) in enumerate(curves.items()):
        ax.plot(c["step"], c["train_mm"], "-", color=f"C{i}", alpha=0.6, label=f"{label} train")
        ax.plot(c["step"], c["validation_mm"], "o-", ms=3, color=f"C{i}", label=f"{label} validation")
        if c.get("floor_mm") is not None:
            ax.axhline(c["floor_mm"], color=f"C{i}", linestyle="--", lw=1, label=f"{label} {floor_label}")
    ax.set_xlabel("training step")
    ax.set_ylabel("mean vertex error (mm)")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    from jsoft.viz.render import save_figure

    save_figure(path, fig, dpi=120)
    plt.close(fig)


RENDER_MM = 30.0  # top of the renders' colour scale (issue 20: jiggle of real 4D data reaches tens of mm)


def render_clips(model_params, body, clips, frames: int, gif_frames: int, out: Path, mocap=None,
                 vmax_mm: float = RENDER_MM, clearance_mm: float = 0.0) -> dict:
    """Figure-8 style frames (new motion, new subject) and a GIF of a heavy and a thin body running, offset
    magnitude coloured from 0 to vmax_mm; clearance_mm: the data stage's limb clearance (`clear_limbs`)."""
    from jsoft import api, motion
    from jsoft.body import skin
    from jsoft.motion import load_for_body, resample, retarget
    from jsoft.viz.render import colormap, render, save_gif, save_png, tile

    shapes = {"heavy (beta1 = -2)": -2.0, "thin (beta1 = +0.5)": 0.5}
    files = {motion.clip_name(p): p for p in motion.motion_files(motion.clips_folder(mocap, motion.CLIP_SUFFIXES))}
    written = {}
    faces = np.asarray(body.faces)
    for clip in clips:
        if clip not in files:
            continue
        images, labels = [], []
        strips = {}
        for label, b1 in shapes.items():
            beta = np.zeros(body.num_betas, np.float32)
            beta[1] = b1
            theta, trans, fps = retarget(load_for_body(files[clip], body), body, beta)
            theta, trans = resample(theta, trans, fps, FPS)
            theta, trans = theta[:600], trans[:600]
            if clearance_mm > 0:
                theta, _ = motion.clear_limbs(body, beta, theta, trans, FPS, allowance=clearance_mm / 1000.0)
            off = np.asarray(jax.jit(api.apply)(model_params, api.descriptor(model_params, jnp.asarray(theta),
                                                                              jnp.asarray(trans), FPS), jnp.asarray(beta)))
            mag = np.linalg.norm(off, axis=-1) * 1000
            posed = np.asarray(jax.jit(lambda th, tr, o: skin(body, jnp.asarray(beta), th, tr, o))(theta, trans, off))
            # Frames with the most soft-tissue motion, spread over the clip.
            speed = np.linalg.norm(np.diff(off, axis=0), axis=-1).mean(1)
            picks = sorted(np.argsort(speed)[::-1][: frames * 8:8][:frames]) if len(speed) > frames else range(len(posed))
            for f in picks:
                images.append(render(posed[f] - np.array([trans[f][0], 0, trans[f][2]]), faces,
                                     colors=colormap(mag[f], 0.0, vmax_mm), size=(240, 300)))
                labels.append(f"beta1 {b1:+.1f}, t = {f / FPS:.2f} s")
            strips[label] = (posed, mag, trans)
        save_png(out / f"{clip}_colormap.png", tile(images, cols=frames, labels=labels,
                                                    title=f"{clip}: offset magnitude, 0 (dark) to {vmax_mm:g} mm (yellow)"))
        written[clip] = f"renders/{clip}_colormap.png"
        if clip.startswith("09"):
            gif = []
            n = min(gif_frames, min(len(v[0]) for v in strips.values()))
            for f in range(n):
                row = [render(p[f] - np.array([tr[f][0], 0, tr[f][2]]), faces, colors=colormap(m[f], 0.0, vmax_mm),
                              view="side", size=(200, 260)) for p, m, tr in strips.values()]
                gif.append(np.concatenate(row, axis=1))
            save_gif(out / f"{clip}_heavy_thin.gif", gif, 30.0)
            written[f"{clip}_gif"] = f"renders/{clip}_heavy_thin.gif"
    return written


# ---------------------------------------------------------------------------------------------------
# Report


def _table(rows, cols, fmt="{:.2f}") -> str:
    head = "| " + " | ".join(cols) + " |\n|" + "---|" * len(cols) + "\n"
    body = ""
    for r in rows:
        body += "| " + " | ".join(fmt.format(r[c]) if isinstance(r[c], float) else str(r[c]) for c in cols) + " |\n"
    return head + body


def _ci(c: dict) -> str:
    return f"{c['mean']:.2f} [{c['ci95'][0]:.2f}, {c['ci95'][1]:.2f}]"


def _speed_rows(curves: dict) -> list[dict]:
    models = [k for k in curves if k not in ("beta1", "ci95")]
    ci = curves["ci95"]
    return [{"beta1": f"{b:+.1f}", **{m: f"{curves[m][i]:.1f} [{ci[m][i][0]:.1f}, {ci[m][i][1]:.1f}]" for m in models}}
            for i, b in enumerate(curves["beta1"])]


def ae_section(ae: dict) -> list[str]:
    """Table 1: reconstruction error of held-out offsets per subspace size, with intervals, and the paired AE - PCA
    differences."""
    groups = [k[:-3] for k in ae["table"][0] if k.endswith("_mm")]
    rows = [{"method": r["method"], "dim": r["dim"], "seeds": r.get("seeds", 1),
             **{g: _ci({"mean": r[f"{g}_mm"], "ci95": r[f"{g}_ci95"]}) if f"{g}_ci95" in r else r[f"{g}_mm"] for g in groups}}
            for r in ae["table"]]
    lines = ["## Soft-tissue subspace: autoencoder vs PCA (Table 1)", "",
             "Mean vertex error (mm) of the fitted offsets of the test sequences, reconstructed through each subspace, "
             "mean [95 % bootstrap interval over test sequences and seeds]; PCA is deterministic (one seed).", "",
             _table(rows, ["method", "dim", "seeds"] + groups), ""]
    if ae.get("comparisons"):
        lines += ["AE - PCA, paired over the same sequences (mm; a win where the interval lies below zero): "
                  + "; ".join(f"{c['dim']} `{c['group']}` {c['difference']:+.3f} [{c['ci95'][0]:+.3f}, {c['ci95'][1]:+.3f}]"
                              + (" win" if c["win"] else "") for c in ae["comparisons"]) + ".", ""]
    return lines + ["![AE vs PCA](figures/ae_vs_pca.png)", ""]


GROUPS = ("new_motion", "new_body", "new_both", "all")
MEASURES = {"soft_mm": "soft mm", "soft_p95_mm": "soft p95 mm", "relative": "relative", "speed_error_mm_s": "speed err mm/s",
            "power_0-2hz": "power 0-2 Hz", "power_2-6hz": "power 2-6 Hz", "power_6-15hz": "power 6-15 Hz"}


def protocol_section(name: str, what: str, summary: dict) -> list[str]:
    """The report's tables of one protocol: whole-body and soft means with intervals, the other measures,
    per-region p95, and the wins."""
    models = summary["models"]
    groups = [g for g in GROUPS if any(g in v for v in models.values())]
    lines = [f"## Protocol `{name}`: {what}", "",
             "Whole-body mean vertex error of the offsets, mm, mean [95 % bootstrap interval over test sequences "
             "and seeds]:", ""]
    rows = [{"model": m, **{g: _ci(v[g]) if g in v else "-" for g in groups}} for m, v in models.items()]
    lines += [_table(rows, ["model"] + groups), "", "Soft region (vertices whose truth moves more than 1 mm on average):", ""]
    rows = [{"model": m, **{g: _ci(v[g]["measures"]["soft_mm"]) if g in v else "-" for g in groups}} for m, v in models.items()]
    lines += [_table(rows, ["model"] + groups), ""]
    for g in groups:
        rows = [{"model": m, **{label: v[g]["measures"][k]["mean"] for k, label in MEASURES.items()}}
                for m, v in models.items() if g in v]
        lines += [f"Other measures, `{g}` (relative: soft error / truth magnitude; speed err: |mean soft vertex speed "
                  "- truth's|; power: predicted / truth power of the soft region in the band, 1 = the truth's):", "",
                  _table(rows, ["model"] + list(MEASURES.values())), ""]
    regions = sorted({k for v in models.values() for k in v["all"]["measures"] if k.startswith("p95_")})
    rows = [{"model": m, **{r[4:-3]: v["all"]["measures"].get(r, {"mean": float("nan")})["mean"] for r in regions}}
            for m, v in models.items()]
    lines += ["95th percentile of the per-vertex error by region, mm (all test sequences):", "",
              _table(rows, ["model"] + [r[4:-3] for r in regions], "{:.1f}"), ""]
    from jsoft.evaluation import MIN_WIN_SEQUENCES

    lines += [f"Wins ({len(summary['wins'])}): `better > worse` (mm, paired 95 % interval), called only where the "
              f"paired interval excludes zero, in groups of at least {MIN_WIN_SEQUENCES} sequences:", ""]
    for g in groups:
        for k in ("mean_mm", "soft_mm"):
            hits = [w for w in summary["wins"] if w["group"] == g and w["measure"] == k]
            if hits:
                lines.append(f"- {g}, {k}: " + "; ".join(
                    f"`{w['better']} > {w['worse']}` {-w['difference']:.2f} [{-w['ci95'][1]:.2f}, {-w['ci95'][0]:.2f}]"
                    for w in hits))
    if not summary["wins"]:
        lines.append("- none")
    return lines + [""]


def write_report(run: Path, metrics: dict, renders: dict, claims: list[str]) -> None:
    from jsoft.evaluation import PROTOCOLS
    from jsoft.files import write_text

    ev = metrics["eval"]
    sp = ev["splits"]
    lines = [f"# jsoft evaluation report: run `{run.name}`", "",
             f"Test sequences only, scored once after every choice was frozen on validation; {ev['seeds']} seed(s) "
             "of every regressor row and of the autoencoder they decode with (data, fit and pose encoder shared). "
             "Every error is a mean with its 95 % bootstrap interval over test sequences and seeds "
             "(`jsoft.stats`); a difference is a win only when its paired interval excludes zero. "
             "`metrics.json` holds every number.", "",
             "Splits (`data/splits.json`), by subject and by motion: " + "; ".join(
                 f"{k}: {v['sequences']} sequences, {v['subjects']} subjects" for k, v in sp.items()) + ". "
             "Test groups: `new_motion` training subjects on motions no training subject performed; `new_body` "
             "test subjects on training motions; `new_both` test subjects on held-out motions.", "",
             "## Models", ""]
    lines += [f"- `{m}`: {LABELS[m]}" + (f" ({ev['paper_epochs']} epochs)" if m.startswith("paper") else "")
              for m in ev["protocols"]["fitted"]["models"]]
    lines += [f"- left out, its training diverged: `{name}`: {error}" for name, error in ev.get("failed_rows", {}).items()]
    lines += ["", "## Claims", ""]
    lines += [f"- {c}" for c in claims] + [""]
    for name, what in PROTOCOLS.items():
        lines += protocol_section(name, what, ev["protocols"][name])
    if ev.get("sweeps"):
        lines += ["## Sweeps (validation only)", "", "`python -m experiments.run sweep` records "
                  "(`sweeps/<name>.json`); score: validation mean vertex error, fitted protocol.", ""]
        lines += [f"- `{s['name']}`: best {s['best']['overrides']} at {s['best']['validation_mm']:.3f} mm; "
                  + ", ".join(f"{v['overrides']}: {v['validation_mm']:.3f}" for v in s["variants"]) for s in ev["sweeps"]]
        lines += [""]
    else:
        lines += ["## Sweeps (validation only)", "", "This run folder has no sweep records: `sweep` is tuning and not "
                  "part of `all` (`python -m experiments.run sweep --config ... --grid regress.ar_order=0,2,4` "
                  "writes `sweeps/<name>.json`; run before `eval`, they are listed here). The default config's "
                  "settings were selected by the sweeps whose records are in the repository's "
                  "`docs/measurements/sweeps/`.", ""]
    curves = [f for f in ("ae_curves.png", "regress_curves.png") if (run / "figures" / f).exists()]
    if curves:
        lines += ["## Training convergence", "", "Train and validation vertex error against the training step (seed 0). "
                  "Autoencoders: reconstruction error of the fitted offsets, dashed the PCA subspace of the same size "
                  "on validation. Regressor: error of its decoded codes against the autoencoder's decoding of the "
                  "fit's codes, dashed zero offsets on validation.", ""] + [f"![{f}](figures/{f})" for f in curves] + [""]
        for label, c in {**metrics.get("ae", {}).get("curves", {}), **metrics.get("regress", {}).get("curves", {})}.items():
            if len(c["validation_mm"]) >= 2:
                best = int(np.argmin(c["validation_mm"]))
                lines += [f"- {label}: validation {c['validation_mm'][-1]:.2f} mm at the last step {c['step'][-1]}, "
                          f"best {c['validation_mm'][best]:.2f} mm at step {c['step'][best]}"
                          + (f" (floor line {c['floor_mm']:.2f} mm)" if c.get("floor_mm") is not None else "")]
        lines += [""]
    if "ae" in metrics:
        lines += ae_section(metrics["ae"])
    lines += ["## Generalisation to new shapes (Figure 7)", "",
              "Mean vertex speed of the offsets (mm/s) as beta[1] goes from heavy to thin, averaged over "
              f"{len(ev['speed_sequences'])} test sequences ({', '.join(ev['speed_sequences'])}) and every seed, "
              "mean [95 % bootstrap interval over sequences and seeds].", "",
              _table(_speed_rows(ev["speed_vs_beta1"]), ["beta1"] + [k for k in ev["speed_vs_beta1"] if k not in ("beta1", "ci95")]),
              "",
              "![speed vs beta1](figures/speed_vs_beta1.png)", ""]
    if "pose" in metrics:
        lines += ["## Deshaped pose space (Figure 5)", "",
                  f"D_mesh(E_pose(theta)) reproduces held-out poses to {metrics['pose']['mesh_error_mm']:.1f} mm "
                  "mean vertex error while dropping subject-specific detail.", "",
                  "![pose normalisation](figures/pose_normalisation.png)", ""]
    lines += ["## New motion and new subject on mocap (Figure 8)", ""]
    for key, path in renders.items():
        lines += [f"![{key}]({path})", ""]
    rt = ev["runtime_ms"]
    lines += ["## Runtime per frame (ms)", "",
              f"On {rt.get('device', 'cpu')} ({rt.get('machine', '')}), after compilation, medians of interleaved "
              "repeats (`jsoft.bench`); the paper reports 0.6 / 1.9 / 2.3 = 4.8 ms on a GTX 1080 with TensorRT. "
              "`whole frame` is one jitted call of pose encoder, causal descriptor, GRU and decoder for one "
              "streaming avatar.", "",
              _table([rt], [k for k in ("pose_encoder", "regressor", "decoder", "total", "whole_frame") if k in rt],
                     "{:.3f}"), ""]
    if rt.get("frames_per_s"):
        lines += ["Many avatars at once (`jsoft.apply`), avatar-frames per second: "
                  + ", ".join(f"{n}: {v:,.0f}" for n, v in rt["frames_per_s"].items()) + ".", ""]
    for key in ("dyna_phi", "dyna_beta"):
        if key in ev.get("dyna", {}):
            d = ev["dyna"][key]
            lines += [f"`{key}`: ridge weight {d['ridge']} chosen on free-running rollouts of training sequences "
                      f"(rollout error {d['rollout_mm']:.2f} mm).", ""]
    write_text(run / "report.md", "\n".join(lines))


def claims_of(summary: dict, curves: dict) -> list[str]:
    """The headline comparisons under the paper's protocol, each with its interval and verdict, and Figure 7's."""
    from jsoft.evaluation import MIN_WIN_SEQUENCES

    out = []
    models, wins = summary["models"], {(w["group"], w["measure"], w["better"], w["worse"]) for w in summary["wins"]}
    for g in GROUPS:
        if "ours" not in models or g not in models["ours"]:
            continue
        for other in ("paper", "dyna_phi", "dyna_beta", "zero"):
            if other not in models or g not in models[other]:
                continue
            for k in ("mean_mm", "soft_mm"):
                a, b = models["ours"][g]["measures"][k], models[other][g]["measures"][k]
                verdict = ("win" if (g, k, "ours", other) in wins else "loss" if (g, k, other, "ours") in wins
                           else "no significant difference" if models["ours"][g]["sequences"] >= MIN_WIN_SEQUENCES
                           else f"not called ({models['ours'][g]['sequences']} sequence)")
                out.append(f"fitted protocol, {g}, {k}: ours {_ci(a)} vs {other} {_ci(b)}: {verdict}.")
    for m in ("ours", "dyna_phi", "truth"):
        if m in curves:
            c, ci = np.asarray(curves[m]), curves["ci95"][m]
            at = lambda i: f"{c[i]:.1f} [{ci[i][0]:.1f}, {ci[i][1]:.1f}]"  # noqa: E731
            apart = "do not overlap" if ci[0][0] > ci[-1][1] or ci[-1][0] > ci[0][1] else "overlap"
            mono = bool(np.all(np.diff(c) <= 1e-6))
            out.append(f"speed vs beta[1], {m}: {at(0)} mm/s at beta1 = {curves['beta1'][0]} to {at(-1)} mm/s at "
                       f"{curves['beta1'][-1]} (range ratio {c.max() / max(c.min(), 1e-9):.2f}), means "
                       f"{'monotone' if mono else 'not monotone'}; the end points' intervals {apart}.")
    return out


def run(args: argparse.Namespace) -> int:
    import glob
    import json
    import os
    import platform

    from experiments.common import (Timer, load_body, read_metrics, require, seed_dir, setup, simulator, train_rows,
                                    update_metrics)
    from jsoft import api, distributed
    from jsoft.data import names
    from jsoft.data.store import read_splits
    from jsoft.errors import StageOrderError
    from jsoft.evaluation import PROTOCOLS, dyna_model, regressor_model, runtime_profile, score, speed_curves, summarise, zero_model

    cfg, run_dir = setup(args, "eval")
    for path, stage in (("data/splits.json", "data"), ("fit/summary.json", "fit"), ("soft_ae.msgpack", "ae"),
                        ("pose_ae.msgpack", "pose"), ("model.msgpack", "regress")):
        require(run_dir, [path], stage)
    if (run_dir / "report.md").exists() and "eval" in read_metrics(run_dir) and not args.force:
        print(f"eval: {run_dir / 'report.md'} exists (use --force to redo)")
        return 0
    e = cfg["eval"]
    seeds = args.seeds or read_metrics(run_dir).get("ae", {}).get("seeds", 1)
    for k in range(1, seeds):
        if not (seed_dir(run_dir, k) / "soft_ae.msgpack").exists():
            raise StageOrderError(f"{run_dir}: no autoencoder of seed {k}; run `python -m experiments.run ae --seeds {seeds}` first")
    body = load_body(cfg)
    splits = read_splits(run_dir)
    groups = names.test_groups(splits)
    timings = {}
    models, dyna_reports = {"zero": [zero_model(body)]}, {}
    for shape in ("phi", "beta"):
        print(f"eval: fitting the Dyna-style baseline on {shape}", flush=True)
        with Timer() as t:
            fn, dyna_reports[f"dyna_{shape}"] = dyna_model(run_dir, body, splits["sequences"]["train"], e["dyna_latent"],
                                                           cfg["seed"], shape)
        models[f"dyna_{shape}"] = [fn]
        timings[f"dyna_{shape}_fit_s"] = t.s
    models.update({v: [] for v in e["variants"]})
    paths, rows = {}, []
    for k in range(seeds):
        for variant in e["variants"]:
            over = variant_settings(cfg, variant)
            same = all(cfg["regress"][key] == v for key, v in over.items())
            folder = seed_dir(run_dir, k)
            paths[variant, k] = path = folder / "model.msgpack" if same else folder / "ablations" / variant / "model.msgpack"
            if not path.exists() or args.force and not (same and k == 0):
                rows.append({"name": f"{variant}_seed{k}", "overrides": over, "out_dir": path.parent, "k": k})
    print("eval: ", end="")
    timings.update(train_rows(run_dir, cfg, rows, args.force, e["workers"]))
    failed = timings.pop("failed", {})
    for variant in e["variants"]:
        if not all(paths[variant, k].exists() for k in range(seeds)):  # its training diverged: left out
            del models[variant]
    for k in range(seeds):
        for variant in [v for v in e["variants"] if v in models]:
            params, _ = api.load(paths[variant, k])
            models[variant].append(regressor_model(params))
    if not distributed.is_main():  # the variants are trained on every process; one evaluates and writes
        return 0
    protocols = {}
    for protocol in PROTOCOLS:
        with Timer() as t:
            scores = score(run_dir, body, models, splits["sequences"]["test"], protocol)
            protocols[protocol] = summarise(scores, groups, cfg["seed"])
        timings[f"score_{protocol}_s"] = t.s
    speed_names = (groups["new_body"] + groups["new_both"] + groups["new_motion"])[: e["speed_sequences"]]
    print(f"eval: speed vs beta[1] ({len(e['beta1'])} shapes x {len(speed_names)} sequences simulated)", flush=True)
    with Timer() as t:
        curves = speed_curves(run_dir, body, {k: v for k, v in models.items() if k != "zero"}, speed_names,
                              e["beta1"], e["speed_frames"], seed=cfg["seed"],
                              simulator=lambda betas: simulator(cfg, body, betas))
    timings["speed_s"] = t.s
    full, _ = api.load(run_dir / "model.msgpack")
    print("eval: runtime profile", flush=True)
    runtime = runtime_profile(full, e["runtime_rounds"])
    runtime["machine"] = f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores"
    (run_dir / "figures").mkdir(exist_ok=True)
    (run_dir / "renders").mkdir(exist_ok=True)
    plot_speed(curves, run_dir / "figures" / "speed_vs_beta1.png")
    before = read_metrics(run_dir)
    for stage, name, title, floor in (("ae", "ae_curves.png", "soft-tissue autoencoders", "PCA, validation"),
                                      ("regress", "regress_curves.png", "regressor (this run's model)", "zero offsets")):
        if before.get(stage, {}).get("curves"):
            curve_figure(before[stage]["curves"], run_dir / "figures" / name, title, floor)
    print("eval: renders", flush=True)
    with Timer() as t:
        renders = render_clips(full, body, e["render_clips"], e["render_frames"], e["gif_frames"], run_dir / "renders",
                               cfg["data"]["mocap"], clearance_mm=cfg["data"]["clearance_mm"])
    timings["render_s"] = t.s
    sweeps = [json.loads(Path(p).read_text()) for p in sorted(glob.glob(str(run_dir / "sweeps" / "*.json")))]
    split_counts = {part: {"sequences": len(splits["sequences"][part]), "subjects": len(splits["subjects"].get(part, []))}
                    for part in ("train", "validation", "test")}
    part = {"seeds": seeds, "protocols": protocols, "labels": {m: LABELS[m] for m in models},
            "paper_epochs": e["paper_epochs"], "splits": split_counts,
            "sweeps": [{k: s[k] for k in ("name", "best", "variants")} for s in sweeps],
            "speed_vs_beta1": curves, "speed_sequences": speed_names, "runtime_ms": runtime,
            "dyna": dyna_reports, "groups": {k: len(v) for k, v in groups.items()}, "timings": timings,
            "failed_rows": failed}
    metrics = update_metrics(run_dir, "eval", part)
    claims = claims_of(protocols["fitted"], curves)
    write_report(run_dir, metrics, renders, claims)
    print("\n".join(["eval:"] + claims))
    return 0
