"""data: simulate the 4D soft-tissue dataset (subjects x CMU motions) and write it in the Dyna layout."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from experiments.common import SIM_FPS, engine_config, simulator

DEFAULTS = {
    "data": {
        # Subjects: beta[0] ~ stature (short bodies look female, tall ones male), beta[1] ~ fat (negative =
        # heavier); the other components are drawn from N(0, 0.5^2) with the run seed. Training spans the
        # heavy and thin extremes, test includes the heaviest (docs/measurements/data.md). splits.json
        # records each subject's fatness phi and breast score (0 flat chest .. 1 female).
        "train_subjects": [[-1.0, -2.0], [1.0, -1.4], [-0.6, -0.8], [0.8, -0.3], [-1.2, 0.2], [1.2, 0.5],
                           [-0.3, 0.9], [0.4, 2.5]],
        "test_subjects": [[-0.8, -2.5], [0.9, -1.0], [-0.4, 0.4], [1.1, 1.6]],
        # Validation (what every tuned choice is selected on, never tested on): bodies of its own ('c00'..)
        # and `validation_motions` training clips that no test sequence performs, moved out of training.
        "validation_subjects": [[0.3, -1.8], [-0.9, 1.2]],
        "validation_motions": 2,
        "other_beta_std": 0.5,
        "clips": [],  # clip names (default: every clip of the mocap folder)
        "mocap": None,  # folder of BVH clips or AMASS .npz sequences (subfolders too; default: the shipped CMU clips)
        "mirrors": True,  # mirrored clips are motions of their own
        "held_out_motions": ["09_10", "01_01", "02_04", "07_12"],  # never performed by a training subject
        "motions_per_train_subject": 0,  # 0: share the training motions out round-robin (Dyna-like scarcity)
        "all_motions": False,  # true: every training subject performs every training motion
        "test_body_train_motions": 2,  # training motions each test subject performs (new body, known motion)
        "test_body_new_motions": 2,  # held-out motions each test subject performs (new body and motion)
        "new_motion_subjects": 2,  # training subjects that perform each held-out motion (new motion)
        "max_frames": 480,  # frames per sequence at 60 fps (clips are cut to this length)
        # Upper arms and thighs swung outwards where the retargeted pose sinks them more than this into the
        # torso / the other thigh (jsoft.motion.clearance: clips of slim subjects on wider bodies); 0 = off.
        "clearance_mm": 5.0,
        "burn_in": 30,  # lead-in frames the simulator adds before frame 0 and drops (no clip frame is lost)
        "substeps": 6,
        "batch": 16,  # sequences simulated together (the volume engine: 1.27x per frame over 8, measured)
        "renders": 3,  # frames rendered for the heaviest and the thinnest subject
    },
    "sim": {
        # The soft-tissue engine: "membrane" (jsoft.sim, the surface model; data.substeps applies) or
        # "volume" (jsoft.sim.volume, tetrahedral flesh; docs/measurements/volume.md), the default.
        "model": "volume",
        # VolumeConfig fields to override for the volume engine, e.g. {substeps: 4, iterations: 20}
        # (fps and burn_in come from the data section).
        "volume": {},
    },
}
FPS = SIM_FPS
MODELS = ("membrane", "volume")
# Per-sequence simulator statistics stored beside each truth file, per engine.
TRUTH_STATS = {"membrane": ("strain_limit_fraction", "contact_fraction"),
               "volume": ("inverted_tet_frames", "skinning_inverted_tet_frames", "peak_displacement_m")}


def check_config(cfg: dict) -> str | None:
    d = cfg["data"]
    if d["validation_motions"] < 0:
        return f"'data.validation_motions' = {d['validation_motions']} (expected 0 or more)"
    for key in ("train_subjects", "test_subjects", "validation_subjects"):
        if (not d[key] and key != "validation_subjects") or any(not isinstance(b, list) or not b or len(b) > 16 for b in d[key]):
            return f"'data.{key}' must be a non-empty list of beta lists (1 to 16 values each)"
    for key in ("max_frames", "substeps", "batch"):
        if d[key] < 1:
            return f"'data.{key}' = {d[key]} (expected at least 1)"
    return _check_sim(cfg["sim"])


def _check_sim(sim: dict) -> str | None:
    if sim["model"] not in MODELS:
        return f"'sim.model' = {sim['model']!r} (expected one of: {', '.join(MODELS)})"
    if not sim["volume"]:
        return None
    import dataclasses

    from jsoft.sim.volume import VolumeConfig

    fields = {f.name: f.default for f in dataclasses.fields(VolumeConfig) if f.name not in ("fps", "burn_in")}
    for key, value in sim["volume"].items():
        if key not in fields:
            return f"unknown key 'sim.volume.{key}' (expected one of: {', '.join(sorted(fields))}; fps and burn_in " \
                   "come from the data section)"
        default = fields[key]
        ok = (isinstance(value, bool) if isinstance(default, bool) else
              isinstance(value, int) and not isinstance(value, bool) if isinstance(default, int) else
              isinstance(value, (int, float)) and not isinstance(value, bool))
        if not ok:
            return f"'sim.volume.{key}' = {value!r} (expected a {type(default).__name__} like {default!r})"
    return None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from experiments.common import add_stage_arguments

    add_stage_arguments(parser)
    parser.add_argument("--validate", action="store_true", help="also write validation.json and plots")


def subject_betas(d: dict, num_betas: int, seed: int) -> dict:
    """{subject name: beta (B,)}; train subjects 'a00'.., test 'b00'.., validation 'c00'.. (drawn last, so
    the train and test bodies do not depend on the validation ones)."""
    rng = np.random.default_rng(seed)
    out = {}
    for prefix, key in (("a", "train_subjects"), ("b", "test_subjects"), ("c", "validation_subjects")):
        for i, given in enumerate(d[key]):
            beta = (rng.normal(size=num_betas) * d["other_beta_std"]).astype(np.float32)
            beta[: len(given)] = given
            out[f"{prefix}{i:02d}"] = beta
    return out


def plan(d: dict, subjects: dict, clips: list[str]) -> dict:
    """Which subject performs which motion, and the train / validation / test splits. Motion names: clip
    ids, and their mirrors (`jsoft.data.names.mirrored`); sequence names '<subject>_<motion>'.

    The test split is planned first, exactly as without validation (its numbers stay comparable); the
    validation clips are then `validation_motions` training clips that no test sequence performs, spread
    over the sorted candidates, and leave training with their mirrors. Validation repeats the test
    design on its own bodies and clips: training subjects on validation clips (new motion), validation
    subjects on training motions (new body) and on validation clips (new both)."""
    from jsoft.data import names

    motions = clips + ([names.mirrored(c) for c in clips] if d["mirrors"] else [])
    held = {m for m in motions if names.clip_of(m) in set(d["held_out_motions"])}
    train_motions = [m for m in motions if m not in held]
    held_motions = [m for m in motions if m in held and not names.is_mirror(m)]
    train_subj = [s for s in subjects if s.startswith("a")]
    test_subj = [s for s in subjects if s.startswith("b")]
    val_subj = [s for s in subjects if s.startswith("c")]
    plain = [m for m in train_motions if not names.is_mirror(m)]
    test = _group_pairs(d, train_subj, test_subj, held_motions, plain)
    used = {names.clip_of(m) for _, m in test}
    free = [m for m in plain if m not in used]
    n_val = min(d["validation_motions"], max(len(free) - 1, 0))  # one free clip stays in training
    val_clips = [free[int(i)] for i in np.linspace(0, len(free) - 1, n_val).round()] if n_val else []
    train_motions = [m for m in train_motions if names.clip_of(m) not in set(val_clips)]
    pairs = {"train": [], "validation": [], "test": test}
    if d["all_motions"]:
        pairs["train"] = [(s, m) for s in train_subj for m in train_motions]
    else:
        per = d["motions_per_train_subject"] or -(-len(train_motions) // len(train_subj))
        for i, m in enumerate(train_motions):
            for k in range(max(1, per * len(train_subj) // len(train_motions))):
                pairs["train"].append((train_subj[(i + k) % len(train_subj)], m))
    if val_clips or val_subj:
        pairs["validation"] = _group_pairs(d, train_subj, val_subj, val_clips,
                                           [m for m in train_motions if not names.is_mirror(m)])
    pairs = {k: sorted(set(v)) for k, v in pairs.items()}
    val_motions = sorted(m for m in motions if names.clip_of(m) in set(val_clips))
    return {"subjects": {"train": train_subj, "validation": val_subj, "test": test_subj},
            "sequences": {k: [names.join(s, m) for s, m in v] for k, v in pairs.items()},
            "motions": {"train": train_motions, "validation": val_motions, "held_out": sorted(held)}}


def _group_pairs(d: dict, train_subj, new_subj, new_motions, known_motions) -> list[tuple[str, str]]:
    """(subject, motion) pairs of one held-out split: training subjects on its new motions, its new
    subjects on known motions and on its new motions."""
    pairs = []
    for j, m in enumerate(new_motions):  # new motion, known bodies
        for k in range(d["new_motion_subjects"]):
            pairs.append((train_subj[(j * 3 + k) % len(train_subj)], m))
    for j, s in enumerate(new_subj):  # new bodies: known motions, then new motions
        for k in range(d["test_body_train_motions"]):
            pairs.append((s, known_motions[(j * 5 + k * 7) % len(known_motions)]))
        for k in range(d["test_body_new_motions"]):
            if new_motions:
                pairs.append((s, new_motions[(j + k) % len(new_motions)]))
    return pairs


def motion_of(clip_path, body, beta, mirror: bool, d: dict):
    """theta, trans of a clip retargeted onto this body (at its shape) at 60 fps: (T, K, 3), (T, 3),
    T <= max_frames, the limbs cleared of the body (`clear_limbs`, data.clearance_mm). The simulator adds its own burn-in before frame 0 (a point reflection of the motion),
    so every frame of a clip is kept, even for the 1 s running clips."""
    from jsoft.motion import load_for_body, resample, retarget
    from jsoft.motion import mirror as mirror_motion
    from jsoft.motion.clearance import clear_limbs

    theta, trans, fps = retarget(load_for_body(clip_path, body), body, beta)
    theta, trans = resample(theta, trans, fps, FPS)
    if mirror:
        theta, trans = mirror_motion(theta, trans, body, beta)
    n = d["max_frames"]
    theta, trans = theta[:n], trans[:n]
    if d["clearance_mm"] > 0:
        theta, _ = clear_limbs(body, beta, theta, trans, FPS, allowance=d["clearance_mm"] / 1000.0)
    return np.asarray(theta, np.float32), np.asarray(trans, np.float32)


def render_subject(body, name, beta, verts, offsets, n: int, out: Path):
    from jsoft.viz.render import colormap, render, save_png, tile

    mag = np.linalg.norm(offsets, axis=-1) * 1000
    speed = np.linalg.norm(np.diff(offsets, axis=0), axis=-1).mean(1)
    picks = sorted(np.argsort(speed)[::-1][: n * 10: 10][:n]) if len(speed) >= n else list(range(len(verts)))
    faces = np.asarray(body.faces)
    images, labels = [], []
    for f in picks:
        centre = verts[f].mean(0) * np.array([1, 0, 1])
        for view in ("front", "side"):
            images.append(render(verts[f] - centre, faces, colors=colormap(mag[f], 0.0, 30.0), view=view, size=(220, 300)))
            labels.append(f"{name} t={f / FPS:.2f}s")
    save_png(out, tile(images, cols=2 * len(picks), labels=labels))


def _complete(h5: Path, names: list[str]) -> bool:
    """Whether the Dyna-layout file exists and holds every planned sequence."""
    from jsoft.data.dyna import DynaFile
    from jsoft.errors import InputError

    if not h5.exists():
        return False
    try:
        with DynaFile(h5) as f:
            return set(names) <= set(f.names)
    except InputError:
        return False


def run(args: argparse.Namespace) -> int:
    from experiments.common import Timer, load_body, setup, update_metrics
    from jsoft import motion
    from jsoft.data.store import read_splits
    from jsoft.body.regions import breast_prominence, breast_score, fatness, paint

    cfg, run_dir = setup(args, "data")
    d = cfg["data"]
    out = run_dir / "data"
    h5 = out / "dyna.h5"
    body = load_body(cfg)
    folder = motion.clips_folder(d["mocap"], motion.CLIP_SUFFIXES)
    files = {motion.clip_name(p): p for p in motion.motion_files(folder, d["clips"] or None)}
    subjects = subject_betas(d, body.num_betas, cfg["seed"])
    splits = plan(d, subjects, sorted(files))
    regions = paint(body)
    splits["betas"] = {s: b.tolist() for s, b in subjects.items()}
    splits["fatness"] = {s: float(fatness(body, b)) for s, b in subjects.items()}
    splits["breast_score"] = {s: float(breast_score(breast_prominence(body, b, regions))) for s, b in subjects.items()}
    splits["fps"] = FPS
    model = cfg["sim"]["model"]
    config = engine_config(cfg)
    # Sequences an earlier run of this plan lost to a blow-up are not in its dataset (--force retries them).
    failed = read_splits(run_dir).get("failed", {}) if (out / "splits.json").exists() and not args.force else {}
    splits["sequences"] = {k: [n for n in v if n not in failed] for k, v in splits["sequences"].items()}
    names = [n for part in ("train", "validation", "test") for n in splits["sequences"][part]]
    done_before = _complete(h5, names) and (out / "splits.json").exists() and not args.force
    if done_before and read_splits(run_dir).get("sequences") != splits["sequences"]:
        from jsoft.errors import ConfigError

        raise ConfigError(args.config, f"{out} holds a dataset made with another plan of subjects and motions",
                          "the same data settings, or --force to regenerate it")
    summary = {}
    if done_before:
        print(f"data: {h5} is complete (use --force to regenerate)")
        if not args.validate:
            return 0
        from experiments.common import read_metrics

        summary = dict(read_metrics(run_dir).get("data", {}))
    else:
        summary = _simulate(args, cfg, run_dir, body, files, subjects, splits, names, config, regions)
        if summary is None:  # another process of a multi-host run: its sequences are written, process 0 merges
            return 0
    if args.validate:
        from experiments.data_validation import validate_dataset  # the simulator's own dataset report

        with Timer() as t_val:
            # config: the engine's own (SimConfig or VolumeConfig); volume data gets fem.md's targets
            summary["validation"] = validate_dataset(run_dir, body, splits, config=config, model=model)
        summary["validate_s"] = t_val.s
        fat = summary["validation"]["fat_ratio"]
        print(f"data: validation in {t_val.s:.0f} s -> {out / 'validation.json'}; "
              f"fat ratio {'n/a' if fat is None else f'{fat:.1f}'}, linearity residual "
              f"{summary['validation']['linearity_residual']:.2f}, all targets met: {summary['validation']['all_ok']}")
    update_metrics(run_dir, "data", summary)
    return 0


def _simulate(args, cfg, run_dir, body, files, subjects, splits, names, config, regions) -> dict | None:
    """Simulate the sequences that are not on disk yet, then assemble dyna.h5 (streamed, atomic).

    A sequence the volume engine blows up on is left out (named with its frame in the log, in
    splits.json's "failed" and in the summary); the others are kept, and splits["sequences"] loses it.
    Offsets that are not finite are never written. None on every process but 0 of a multi-host run
    (process 0 assembles and summarises)."""
    import jax

    from experiments.common import Timer
    from jsoft import distributed
    from jsoft.data import names as seqnames
    from jsoft.data.dyna import DynaFile, write_dyna
    from jsoft.data.store import read_truth, write_splits, write_truth
    from jsoft.errors import NumericalError
    from jsoft.files import read_npz, save_npz, write_text
    from jsoft.progress import progress_bar
    from jsoft.sim import Chunk, Job

    d = cfg["data"]
    out = run_dir / "data"
    h5 = out / "dyna.h5"
    parts = out / "parts"
    parts.mkdir(parents=True, exist_ok=True)
    # Several processes: each simulates its round-robin share of the sequences (chosen from the plan, not
    # from what is on disk, which the others are changing) over its own devices; process 0 assembles.
    mine = distributed.process_shard(names)
    # A part is written (atomically) after its truth file, so an existing part means a finished sequence.
    todo = [n for n in mine if args.force or not (parts / f"{n}.npz").exists()]
    devices = distributed.local_mesh(distributed.mesh_from_config(cfg))
    model = cfg["sim"]["model"]
    jobs, frames_total = [], 0
    bar = progress_bar(len(todo), "motions", unit="sequence")  # retargeting and limb clearance, ~1 s each
    for n in todo:
        subject, motion = seqnames.split(n)
        theta, trans = motion_of(files[seqnames.clip_of(motion)], body, subjects[subject], seqnames.is_mirror(motion), d)
        jobs.append(Job(n, subjects[subject], theta, trans))
        frames_total += len(theta)
        bar.update()
    bar.close()
    heavy = min(subjects, key=lambda s: subjects[s][1])
    thin = max(subjects, key=lambda s: subjects[s][1])
    renders = {}
    pending: dict[int, list] = {}
    stats_all, failed = {}, {}
    offset_sum, offset_count = 0.0, 0  # |Delta| summed over every vertex-frame of the written truth, m
    # Every planned shape, not only this call's: the same volume layout in every process and on a resume.
    engine = simulator(cfg, body, list(subjects.values()), regions, devices)
    # The volume engine runs on one device, and a blow-up ends only its own sequence.
    events = engine.stream(jobs, keep_going=True) if model == "volume" else engine.stream(jobs)
    bar = progress_bar(frames_total, "simulate", unit="frame")
    with Timer() as t_sim:
        for ev in events:
            if isinstance(ev, Chunk):
                pending.setdefault(ev.job, []).append(ev)
                bar.update(len(ev.vertices))
                continue
            job = jobs[ev.job]
            chunks = sorted(pending.pop(ev.job, []), key=lambda c: c.start)
            verts = np.concatenate([c.vertices for c in chunks]) if chunks else None
            offs = np.concatenate([c.offsets for c in chunks]) if chunks else None
            problem = ev.stats.get("error")
            if problem is None and not (np.isfinite(offs).all() and np.isfinite(verts).all()):
                problem = f"sequence {job.name}: non-finite simulated offsets or vertices ({model} engine)"
            if problem is not None:
                failed[job.name] = problem
                print(f"data: {problem}; sequence {job.name} is left out of the dataset, the others are kept")
                continue
            write_truth(run_dir, job.name, job.beta, job.theta, job.trans, offs,
                        **{k: ev.stats[k] for k in TRUTH_STATS[model]})
            save_npz(parts / f"{job.name}.npz", {"vertices": verts}, compressed=False)
            stats_all[job.name] = ev.stats
            offset_sum += float(np.linalg.norm(offs, axis=-1).sum())
            offset_count += offs.shape[0] * offs.shape[1]
            subject, motion = seqnames.split(job.name)
            if subject in (heavy, thin) and subject not in renders and motion.startswith("09"):
                (run_dir / "renders").mkdir(exist_ok=True)
                path = run_dir / "renders" / f"data_{subject}.png"
                render_subject(body, f"{subject} b1={subjects[subject][1]:+.1f}", job.beta, verts, offs, d["renders"], path)
                renders[subject] = str(path.relative_to(run_dir))
    bar.close()
    t_simulate = t_sim.s
    if jax.process_count() > 1:
        merged = _merge_processes(parts, {"stats": stats_all, "renders": renders, "frames": frames_total,
                                          "simulate_s": t_sim.s, "failed": failed, "offset_sum": offset_sum,
                                          "offset_count": offset_count})
        if merged is None:
            return None
        stats_all, renders, failed = merged["stats"], merged["renders"], merged["failed"]
        frames_total, t_simulate = merged["frames"], merged["simulate_s"]
        offset_sum, offset_count = merged["offset_sum"], merged["offset_count"]
    if failed:
        if len(failed) == len(names):
            raise NumericalError(f"data: every one of the {len(names)} sequences blew up ({model} engine); first: "
                                 f"{next(iter(failed.values()))}")
        names[:] = [n for n in names if n not in failed]
        splits["sequences"] = {k: [n for n in v if n not in failed] for k, v in splits["sequences"].items()}
        splits["failed"] = failed
    with Timer() as t_write:
        write_dyna(h5, {n: (lambda n=n: read_npz(parts / f"{n}.npz")["vertices"]) for n in names}, body.faces)
        write_splits(run_dir, splits)
    for n in names:  # dyna.h5 now holds them: the parts were only there to resume an interrupted run
        (parts / f"{n}.npz").unlink(missing_ok=True)
    for n in names:  # sequences an interrupted earlier call simulated count too
        if n not in stats_all:
            offs = read_truth(run_dir, n)["offsets"]
            offset_sum += float(np.linalg.norm(offs, axis=-1).sum())
            offset_count += offs.shape[0] * offs.shape[1]
    frames = {"train": 0, "validation": 0, "test": 0}
    with DynaFile(h5) as f:
        for k in frames:
            frames[k] = int(sum(f.num_frames(n) for n in splits["sequences"][k]))
    strain = [s["strain_limit_fraction"] for s in stats_all.values() if "strain_limit_fraction" in s]
    summary = {"model": model, "frames": frames["train"] + frames["test"], "frames_split": frames,
               "subjects": splits["subjects"], "sequences": splits["sequences"],
               "simulate_s": t_simulate, "simulated_frames": frames_total, "substeps": config.substeps,
               "frames_per_s": frames_total / max(t_simulate, 1e-9), "write_s": t_write.s, "renders": renders,
               # whole-body mean |Delta| of the truth, pooled over every vertex-frame of every written sequence
               "truth_offset_mm": 1000.0 * offset_sum / max(offset_count, 1),
               "strain_limit_fraction": float(np.mean(strain)) if strain else None, "failed": failed}
    if model == "volume":
        summary["inverted_tet_frames"] = int(sum(s["inverted_tet_frames"] for s in stats_all.values()))
    write_text(out / "summary.json", json.dumps({k: v for k, v in summary.items() if k != "sequences"}, indent=2))
    print(f"data: {summary['frames']} frames in {len(names)} sequences ({frames_total} simulated in {t_simulate:.0f} s, "
          f"{summary['frames_per_s']:.0f} frames/s, {model} engine, mean |Delta| {summary['truth_offset_mm']:.2f} mm"
          + (f"; {len(failed)} left out after a blow-up" if failed else "") + ")")
    return summary


def _merge_processes(parts: Path, mine: dict) -> dict | None:
    """Multi-host: write this process's stats, wait for all, and (process 0 only) return them merged:
    stats and renders of every sequence, frames summed, simulate_s the slowest process's. None elsewhere."""
    import jax

    from jsoft import distributed
    from jsoft.files import write_text

    write_text(parts / f"process_{jax.process_index()}.json", json.dumps(mine))
    distributed.barrier("jsoft.data:simulated")
    if not distributed.is_main():
        return None
    merged = {"stats": {}, "renders": {}, "frames": 0, "simulate_s": 0.0, "failed": {}, "offset_sum": 0.0,
              "offset_count": 0}
    for p in range(jax.process_count()):
        path = parts / f"process_{p}.json"
        got = json.loads(path.read_text())
        path.unlink()
        merged["stats"].update(got["stats"])
        merged["renders"].update(got["renders"])
        merged["failed"].update(got["failed"])
        merged["frames"] += got["frames"]
        merged["offset_sum"] += got["offset_sum"]
        merged["offset_count"] += got["offset_count"]
        merged["simulate_s"] = max(merged["simulate_s"], got["simulate_s"])
    return merged
