"""pose: train the multi-modal pose autoencoder that deshapes poses (theta_bar = E_pose(theta))."""
from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

DEFAULTS = {
    "pose": {
        "latent": 10,
        "hidden": 256,
        "residual_units": 2,
        "mesh_pcs": 128,
        "epochs": 20,
        "batch_size": 256,
        "learning_rate": 1.0e-3,
        "mocap": None,  # folder of BVH clips or AMASS .npz sequences (default: the shipped CMU clips)
        "stride": 1,  # keep every n-th frame of the native-rate clips (1 = all)
        "basis_poses": 4000,  # poses used to fit the mesh PCA basis
        "figure_frames": 4,
    }
}


def check_config(cfg: dict) -> str | None:
    p = cfg["pose"]
    for key in ("latent", "hidden", "mesh_pcs", "epochs", "batch_size", "stride", "basis_poses"):
        if p[key] < 1:
            return f"'pose.{key}' = {p[key]} (expected at least 1)"
    return None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from experiments.common import add_stage_arguments

    add_stage_arguments(parser)


def test_clip_names(run) -> set[str]:
    """Clip ids of the run's held-out motions (from data/splits.json), which pose training must not see.

    A test sequence of a new body on a training motion shares its clip with training sequences, so only
    clips that no training sequence performs are held out (`jsoft.data.names.held_out_clips`).
    """
    from jsoft.data.names import held_out_clips
    from jsoft.data.store import read_splits

    if not (run / "data" / "splits.json").exists():
        return set()
    return held_out_clips(read_splits(run))


def collect_poses(body, files, stride: int, exclude: set[str], progress=True):
    """theta (N, K, 3) of every clip and its mirror at the native rate, skipping excluded clip ids."""
    from jsoft.motion import clip_name, load_for_body, mirror, retarget
    from jsoft.progress import progress_bar

    train, held, used = [], [], []
    bar = progress_bar(len(files), "poses", unit="clip", show=progress)
    for path in files:
        bar.update()
        clip = clip_name(path)
        theta, _, _ = retarget(load_for_body(path, body), body)
        theta = np.asarray(theta, np.float32)[::stride]
        both = np.concatenate([theta, mirror(theta, None, body)[0]])
        if clip in exclude:
            held.append(both)
        else:
            train.append(both)
            used.append(clip)
    bar.close()
    return (np.concatenate(train), np.concatenate(held) if held else None, used)


def _coefficients(params, body, theta, chunk=2048):
    from jsoft.models import pose_ae

    fn = jax.jit(lambda t: pose_ae.to_coefficients(params, pose_ae.mesh_at_mean_shape(body, t)))
    return np.concatenate([np.asarray(fn(jnp.asarray(theta[i:i + chunk]))) for i in range(0, len(theta), chunk)])


def evaluate(params, body, theta, chunk=2048) -> dict:
    """Mean vertex error (mm) of D_mesh(E_pose(theta)) and D_mesh(E_mesh(M)) against M(theta, 0)."""
    from jsoft.models import pose_ae

    @jax.jit
    def errs(t):
        truth = pose_ae.mesh_at_mean_shape(body, t)
        via_pose = pose_ae.decode_mesh(params, pose_ae.encode_pose(params, t))
        via_mesh = pose_ae.decode_mesh(params, pose_ae.encode_mesh(params, truth))
        d = lambda a: jnp.sum(jnp.mean(jnp.linalg.norm(a - truth, axis=-1), -1))  # noqa: E731
        return d(via_pose), d(via_mesh)

    tot = np.zeros(2)
    for i in range(0, len(theta), chunk):
        tot += np.asarray(errs(jnp.asarray(theta[i:i + chunk])))
    tot = 1000.0 * tot / len(theta)
    return {"mesh_error_mm": float(tot[0]), "mesh_branch_error_mm": float(tot[1]), "poses": int(len(theta))}


def figure(params, body, theta, path, frames: int) -> None:
    """Input poses (top) and their normalised poses D_mesh(E_pose(theta)) (bottom), like SoftSMPL Fig. 5."""
    from jsoft.models import pose_ae
    from jsoft.viz.render import render, save_png, tile

    idx = np.linspace(0, len(theta) - 1, frames).astype(int)
    t = jnp.asarray(theta[idx])
    truth = np.asarray(pose_ae.mesh_at_mean_shape(body, t))
    rec = np.asarray(pose_ae.decode_mesh(params, pose_ae.encode_pose(params, t)))
    faces = np.asarray(body.faces)
    images = [render(v, faces, size=(256, 320)) for v in truth] + [render(v, faces, size=(256, 320)) for v in rec]
    labels = [f"input pose {i}" for i in idx] + ["normalised (E_pose -> D_mesh)"] * len(idx)
    save_png(path, tile(images, cols=len(idx), labels=labels))


def run(args: argparse.Namespace) -> int:
    from experiments.common import Timer, load_body, setup, update_metrics
    from jsoft import motion
    from jsoft import api, distributed
    from jsoft.models import pose_ae
    from jsoft.train import TrainConfig, fit

    cfg, run_dir = setup(args, "pose")
    out = run_dir / "pose_ae.msgpack"
    if out.exists() and not args.force:
        print(f"pose: {out} exists (use --force to retrain)")
        return 0
    p = cfg["pose"]
    body = load_body(cfg)
    config = pose_ae.PoseAEConfig(latent=p["latent"], hidden=p["hidden"], residual_units=p["residual_units"],
                                  mesh_pcs=p["mesh_pcs"])
    exclude = test_clip_names(run_dir)
    with Timer() as t_collect:
        files = motion.motion_files(motion.clips_folder(p["mocap"], motion.CLIP_SUFFIXES))
        theta, held, used = collect_poses(body, files, p["stride"], exclude)
    if held is None:  # no data split yet: hold out every 10th second-long block
        block = (np.arange(len(theta)) // 120) % 10 == 9
        theta, held = theta[~block], theta[block]
    key = jax.random.key(cfg["seed"])
    k_basis, k_init = jax.random.split(key)
    pick = np.asarray(jax.random.choice(k_basis, len(theta), (min(p["basis_poses"], len(theta)),), replace=False))
    params = pose_ae.init(k_init, config, body, theta[np.sort(pick)])
    with Timer() as t_prep:
        data = {"feat": np.asarray(pose_ae.pose_input(jnp.asarray(theta))), "coef": _coefficients(params, body, theta)}
    tc = TrainConfig(epochs=p["epochs"], batch_size=min(p["batch_size"], len(theta)), learning_rate=p["learning_rate"],
                     seed=cfg["seed"], checkpoint_every=500)
    with Timer() as t_train:
        params, history = fit(pose_ae.loss, params, data, tc,
                              ckpt_dir=run_dir / "logs" / "pose_ckpt", resume=not args.force, desc="pose",
                              mesh=distributed.mesh_from_config(cfg))
    if not distributed.is_main():  # every process trained the same replicated params; one writes them
        return 0
    result = evaluate(params, body, held)
    result.update({"train_poses": int(len(theta)), "clips": used, "excluded_clips": sorted(exclude),
                   "train_s": t_train.s, "prepare_s": t_collect.s + t_prep.s,
                   "steps_per_s": history.get("steps_per_s"), "final_loss": float(history["loss"][-1]) if history["loss"] else None})
    api.save(out, params, {"format": "jsoft-pose-ae-1", "config": config._asdict(), "fps_source": 120.0})
    (run_dir / "figures").mkdir(exist_ok=True)
    figure(params, body, held, run_dir / "figures" / "pose_normalisation.png", p["figure_frames"])
    update_metrics(run_dir, "pose", result)
    print(f"pose: mesh error {result['mesh_error_mm']:.1f} mm on {result['poses']} held-out poses "
          f"({result['train_poses']} training poses, {t_train.s:.0f} s)")
    return 0
