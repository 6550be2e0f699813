"""eval: reproduce SoftSMPL's evaluation (baselines, ablations, speed vs shape, runtime) and write report.md."""
from __future__ import annotations

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

DEFAULTS = {
    "eval": {
        "variants": ["raw_theta", "theta_bar", "transfer", "theta_bar_transfer", "gru_only", "full"],
        "dyna_latent": 50,
        "beta1": [-2.5, -2.0, -1.5, -1.0, -0.5, 0.0, 0.5],
        "speed_sequences": 2,  # test sequences for the speed-vs-beta[1] curve
        "speed_frames": 300,  # frames of each (the simulator adds its own burn-in)
        "render_clips": ["01_01", "09_10"],  # new motion + new subject renders (Figure 8)
        "render_frames": 4,
        "gif_frames": 90,
        "runtime_rounds": 20,  # interleaved rounds of 10 calls for the runtime profile
    }
}

# Regressor switches of each ablation over the run's regress config: the pose input and motion transfer
# (Figure 7), and the paper's regressor without our autoregressive path. "full" is the run's own model
# (model.msgpack); a variant whose switches are the config's reuses it instead of training a copy.
VARIANTS = {
    "raw_theta": {"raw_theta": True, "transfer": False},
    "theta_bar": {"raw_theta": False, "transfer": False},
    "transfer": {"raw_theta": True, "transfer": True},
    "theta_bar_transfer": {"raw_theta": False, "transfer": True},
    "gru_only": {"ar_order": 0},
    "full": {},
}
FPS = 60.0  # the models' rate (jsoft.api.MODEL_FPS): renders are resampled to it


def check_config(cfg: dict) -> str | None:
    unknown = [v for v in cfg["eval"]["variants"] if v not in VARIANTS]
    if unknown:
        return f"'eval.variants' has unknown {unknown} (expected some of {list(VARIANTS)})"
    return None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from experiments.common import add_stage_arguments

    add_stage_arguments(parser)


# ---------------------------------------------------------------------------------------------------
# Figures and renders


def plot_speed(curves: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6))
    styles = {"truth": ("k", "-", "simulator truth"), "full": ("#d6278e", "-", "full (ours)"),
              "transfer": ("#2a9d8f", "--", "motion transfer only"), "theta_bar": ("#e9c46a", "--", "theta_bar only"),
              "theta_bar_transfer": ("#f4a261", "--", "theta_bar + transfer"),
              "gru_only": ("#9b5de5", ":", "GRU only (paper's regressor)"),
              "raw_theta": ("#8d99ae", ":", "raw theta"), "dyna": ("#1d3557", "-.", "Dyna-style baseline")}
    for key, (c, ls, label) in styles.items():
        if key in curves:
            ax.plot(curves["beta1"], curves[key], color=c, linestyle=ls, marker="o", ms=3, label=label)
    ax.set_xlabel("beta[1] (negative = heavier)")
    ax.set_ylabel("mean vertex speed of offsets (mm/s)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    from jsoft.viz.render import save_figure

    save_figure(path, fig, dpi=130)
    plt.close(fig)


def render_clips(model_params, body, clips, frames: int, gif_frames: int, out: Path, mocap=None) -> dict:
    """Figure-8 style frames (new motion, new subject) and a GIF of a heavy and a thin body running."""
    from jsoft import api, motion
    from jsoft.body import skin
    from jsoft.motion import load_bvh, resample, retarget
    from jsoft.viz.render import colormap, render, save_gif, save_png, tile

    shapes = {"heavy (beta1 = -2)": -2.0, "thin (beta1 = +0.5)": 0.5}
    files = {motion.clip_name(p): p for p in motion.clip_files(motion.clips_folder(mocap))}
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
            theta, trans, fps = retarget(load_bvh(files[clip]), body, beta)
            theta, trans = resample(theta, trans, fps, FPS)
            theta, trans = theta[:600], trans[:600]
            off = np.asarray(jax.jit(api.apply)(model_params, api.descriptor(model_params, jnp.asarray(theta),
                                                                              jnp.asarray(trans), FPS), jnp.asarray(beta)))
            mag = np.linalg.norm(off, axis=-1) * 1000
            posed = np.asarray(jax.jit(lambda th, tr, o: skin(body, jnp.asarray(beta), th, tr, o))(theta, trans, off))
            # Frames with the most soft-tissue motion, spread over the clip.
            speed = np.linalg.norm(np.diff(off, axis=0), axis=-1).mean(1)
            picks = sorted(np.argsort(speed)[::-1][: frames * 8:8][:frames]) if len(speed) > frames else range(len(posed))
            for f in picks:
                images.append(render(posed[f] - np.array([trans[f][0], 0, trans[f][2]]), faces,
                                     colors=colormap(mag[f], 0.0, 10.0), size=(240, 300)))
                labels.append(f"beta1 {b1:+.1f}, t = {f / FPS:.2f} s")
            strips[label] = (posed, mag, trans)
        save_png(out / f"{clip}_colormap.png", tile(images, cols=frames, labels=labels,
                                                    title=f"{clip}: offset magnitude, 0 (dark) to 10 mm (yellow)"))
        written[clip] = f"renders/{clip}_colormap.png"
        if clip.startswith("09"):
            gif = []
            n = min(gif_frames, min(len(v[0]) for v in strips.values()))
            for f in range(n):
                row = [render(p[f] - np.array([tr[f][0], 0, tr[f][2]]), faces, colors=colormap(m[f], 0.0, 10.0),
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


def write_report(run: Path, metrics: dict, renders: dict, claims: list[str]) -> None:
    from jsoft.files import write_text

    ev = metrics["eval"]
    lines = [f"# jsoft evaluation report: run `{run.name}`", "",
             "Everything below is measured on this run's held-out data against the simulator's known truth "
             "(see `metrics.json` for the numbers in machine-readable form).", "", "## Claims", ""]
    lines += [f"- {c}" for c in claims] + [""]
    lines += ["## Errors on held-out data (mean per-vertex, mm)", "",
              "`new_motion`: training subjects, motions they never performed; `new_body`: test subjects; "
              "`new_both`: test subjects performing motions no training subject performed.", "",
              "Models: `zero` plain skinning; `dyna` the Dyna-style AR(2) baseline; `full` this run's model (its "
              "`regress` config; a variant with the same switches is that model); the others retrain it with: "
              "`raw_theta` raw joint rotations instead of theta_bar, no motion transfer; `theta_bar` theta_bar, no "
              "transfer; `transfer` raw rotations with transfer; `theta_bar_transfer` theta_bar with transfer (the "
              "paper's recipe); `gru_only` without the linear autoregressive path (the paper's regressor).", ""]
    splits = sorted({r["split"] for r in ev["errors"]})
    models = list(dict.fromkeys(r["model"] for r in ev["errors"]))
    rows = []
    for m in models:
        row = {"model": m}
        for s in splits:
            hit = [r for r in ev["errors"] if r["model"] == m and r["split"] == s]
            row[f"{s} offsets"] = hit[0]["offsets_mm"] if hit else "-"
            row[f"{s} vertices"] = hit[0]["vertices_mm"] if hit else "-"
        rows.append(row)
    lines += [_table(rows, ["model"] + [f"{s} {k}" for s in splits for k in ("offsets", "vertices")]), ""]
    if "ae" in metrics:
        lines += ["## Soft-tissue subspace: autoencoder vs PCA (Table 1)", "",
                  _table(metrics["ae"]["table"], ["method", "dim"] + [k for k in metrics["ae"]["table"][0] if k.endswith("_mm")]),
                  "", "![AE vs PCA](figures/ae_vs_pca.png)", ""]
    lines += ["## Generalisation to new shapes (Figure 7)", "",
              "Mean vertex speed of the offsets (mm/s) as beta[1] goes from heavy to thin, averaged over "
              f"{len(ev['speed_sequences'])} test sequences ({', '.join(ev['speed_sequences'])}).", "",
              _table([{"beta1": b, **{k: ev["speed_vs_beta1"][k][i] for k in ev["speed_vs_beta1"] if k != "beta1"}}
                      for i, b in enumerate(ev["speed_vs_beta1"]["beta1"])],
                     ["beta1"] + [k for k in ev["speed_vs_beta1"] if k != "beta1"], "{:.1f}"), "",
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
    if "dyna" in ev:
        lines += ["## Dyna-style baseline", "", f"Ridge weight {ev['dyna']['ridge']} chosen on free-running rollouts "
                  f"(rollout error on training sequences {ev['dyna']['rollout_mm']:.2f} mm).", ""]
    write_text(run / "report.md", "\n".join(lines))


def claims_of(errors, curves) -> list[str]:
    out = []

    def err(model, split):
        hit = [r for r in errors if r["model"] == model and r["split"] == split]
        return hit[0]["offsets_mm"] if hit else None

    for split in ("new_motion", "new_body", "new_both"):
        f, z, d = err("full", split), err("zero", split), err("dyna", split)
        if f is None:
            continue
        verdict = "reproduced" if (z is None or f < z) and (d is None or f < d) else "NOT reproduced"
        out.append(f"{split}: full model {f:.2f} mm vs zero offsets {z:.2f} mm and Dyna-style {d:.2f} mm: {verdict}.")
    for m in ("full", "dyna", "truth"):
        if m in curves:
            c = np.asarray(curves[m])
            mono = bool(np.all(np.diff(c) <= 1e-6))
            out.append(f"speed vs beta[1], {m}: {c[0]:.1f} mm/s at beta1 = {curves['beta1'][0]} to {c[-1]:.1f} mm/s at "
                       f"{curves['beta1'][-1]} (range ratio {c.max() / max(c.min(), 1e-9):.2f}), "
                       f"{'monotone' if mono else 'not monotone'}.")
    if "full" in curves and "dyna" in curves:
        span = {m: max(curves[m]) - min(curves[m]) for m in ("full", "dyna", "truth") if m in curves}
        ratio = {m: max(curves[m]) / max(min(curves[m]), 1e-9) for m in span}
        truth = f", simulator truth {span['truth']:.1f} mm/s (x{ratio['truth']:.2f})" if "truth" in span else ""
        out.append(f"range of speeds (max - min, and max / min): full {span['full']:.1f} mm/s (x{ratio['full']:.2f}) "
                   f"vs Dyna-style {span['dyna']:.1f} mm/s (x{ratio['dyna']:.2f}){truth}: "
                   f"{'wider' if span['full'] > span['dyna'] else 'NOT wider'} in mm/s, "
                   f"{'wider' if ratio['full'] > ratio['dyna'] else 'NOT wider'} as a ratio.")
        if span["full"] <= span["dyna"]:
            out.append("(The Dyna-style baseline's coefficients are linear in the simulator's own fatness variable "
                       "phi, which sets the simulated tissue's thickness and frequencies, so its "
                       "range follows the simulator's rather than being attenuated as in the paper; compare each "
                       "range with the truth's.)")
    return out


def run(args: argparse.Namespace) -> int:
    import platform

    from experiments.common import Timer, load_body, read_metrics, require, setup, train_regressor_variant, update_metrics
    from jsoft import api, distributed
    from jsoft.data import names
    from jsoft.data.sequences import sequence_records
    from jsoft.data.store import read_splits
    from jsoft.evaluation import dyna_model, errors_table, regressor_model, runtime_profile, speed_curves, zero_model

    cfg, run_dir = setup(args, "eval")
    for path, stage in (("data/splits.json", "data"), ("fit/summary.json", "fit"), ("soft_ae.msgpack", "ae"),
                        ("pose_ae.msgpack", "pose"), ("model.msgpack", "regress")):
        require(run_dir, [path], stage)
    if (run_dir / "report.md").exists() and "eval" in read_metrics(run_dir) and not args.force:
        print(f"eval: {run_dir / 'report.md'} exists (use --force to redo)")
        return 0
    e = cfg["eval"]
    body = load_body(cfg)
    splits = read_splits(run_dir)
    groups = names.test_groups(splits)
    timings = {}
    # Ablations share the per-sequence descriptors and the transferred sequences with the full model.
    models = {"zero": zero_model(body)}
    with Timer() as t:
        dyna, dyna_report = dyna_model(run_dir, body, splits["sequences"]["train"], e["dyna_latent"], cfg["seed"])
    models["dyna"] = dyna
    timings["dyna_fit_s"] = t.s
    records, transfer_redone = None, False
    for variant in e["variants"]:
        same = all(cfg["regress"][k] == v for k, v in VARIANTS[variant].items())
        path = run_dir / "model.msgpack" if same else run_dir / "ablations" / variant / "model.msgpack"
        if not path.exists() or args.force and not same:
            if records is None:
                soft, _ = api.load(run_dir / "soft_ae.msgpack")
                pose, _ = api.load(run_dir / "pose_ae.msgpack")
                records = sequence_records(run_dir, splits["sequences"]["train"], body, soft, pose,
                                           cfg["regress"]["mirror"])
            print(f"eval: training ablation '{variant}'", flush=True)
            with Timer() as t:
                train_regressor_variant(run_dir, cfg, body, VARIANTS[variant], path.parent, force=args.force,
                                        records=records, redo_transfer=args.force and not transfer_redone)
            transfer_redone |= args.force and dict(cfg["regress"], **VARIANTS[variant])["transfer"]
            timings[f"{variant}_train_s"] = t.s
        params, _ = api.load(path)
        models[variant] = regressor_model(params)
    if not distributed.is_main():  # the variants are trained on every process; one evaluates and writes
        return 0
    with Timer() as t:
        errors = errors_table(run_dir, body, models, groups)
    timings["errors_s"] = t.s
    speed_names = (groups["new_body"] + groups["new_both"] + groups["new_motion"])[: e["speed_sequences"]]
    with Timer() as t:
        curves = speed_curves(run_dir, body, {k: v for k, v in models.items() if k != "zero"}, speed_names,
                              e["beta1"], e["speed_frames"])
    timings["speed_s"] = t.s
    full, _ = api.load(run_dir / "model.msgpack")
    runtime = runtime_profile(full, e["runtime_rounds"])
    runtime["machine"] = f"{platform.processor() or platform.machine()}, {__import__('os').cpu_count()} cores"
    (run_dir / "figures").mkdir(exist_ok=True)
    (run_dir / "renders").mkdir(exist_ok=True)
    plot_speed(curves, run_dir / "figures" / "speed_vs_beta1.png")
    with Timer() as t:
        renders = render_clips(full, body, e["render_clips"], e["render_frames"], e["gif_frames"], run_dir / "renders",
                               cfg["data"]["mocap"])
    timings["render_s"] = t.s
    part = {"errors": errors, "speed_vs_beta1": curves, "speed_sequences": speed_names, "runtime_ms": runtime,
            "dyna": dyna_report, "groups": {k: len(v) for k, v in groups.items()}, "timings": timings}
    metrics = update_metrics(run_dir, "eval", part)
    claims = claims_of(errors, curves)
    write_report(run_dir, metrics, renders, claims)
    print("\n".join(["eval:"] + claims))
    return 0
