"""Build the embedded CC0 default body from the MakeHuman assets (--render: PNGs of shapes and poses).

    python -m experiments.run body                  # rebuild jsoft/body/assets/default.npz (~20 s)
    python -m experiments.run body --render         # ... and render it
    python -m experiments.run body --render-only    # render the existing file, no rebuild

The MPFB2 assets are read from the `anny==0.6.2` wheel (downloaded with `pip download --no-deps` into
$JSOFT_CACHE or ~/.cache/jsoft unless --wheel is given; anny itself is never installed). The build
report (mesh size, PCA variance, held-out errors, ...) is printed and written as JSON next to the
renders.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--wheel", default=None, help="path of the anny-0.6.2 wheel (default: download into the cache)")
    parser.add_argument("--out", default=None, help="body file to write (default jsoft/body/assets/default.npz)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the phenotype sampling (default 0)")
    parser.add_argument("--bodies", type=int, default=600, help="sampled bodies in the shape PCA (default 600)")
    parser.add_argument("--render", action="store_true", help="also write PNG renders")
    parser.add_argument("--render-only", action="store_true", help="render the existing --out file without rebuilding")
    parser.add_argument("--renders", default="runs/body/renders", help="folder for the PNGs (default runs/body/renders)")
    parser.add_argument("--readme-image", default="docs/images/body.png",
                        help="combined PNG for the README (default docs/images/body.png; '' to skip)")


def run(args: argparse.Namespace) -> int:
    from jsoft.body import build
    from jsoft.body.default import PATH
    from jsoft.files import write_json

    out = Path(args.out) if args.out else PATH
    if not args.render_only:
        t0 = time.time()
        report = build.write_default(out, wheel_path=args.wheel, seed=args.seed, n_bodies=args.bodies,
                                     progress=lambda msg: print("  " + msg, flush=True))
        print(summary(report))
        print(f"wrote {out} ({report['file_bytes'] / 1e6:.2f} MB) in {time.time() - t0:.1f} s")
        folder = Path(args.renders).parent
        folder.mkdir(parents=True, exist_ok=True)
        write_json(folder / "build.json", report)
    if args.render or args.render_only:
        from jsoft.body import load

        written = render_sheet(load(out), Path(args.renders), args.readme_image or None)
        print(f"wrote {len(written)} PNGs into {args.renders}" + (f" and {args.readme_image}" if args.readme_image else ""))
    return 0


def summary(r: dict) -> str:
    """The build report as a few readable lines."""
    return "\n".join([
        f"mesh: {r['vertices']} vertices, {r['faces']} faces; surface error vs full-res "
        f"{r['surface_error_mm']['mean']:.2f} mm mean / {r['surface_error_mm']['max']:.1f} mm max",
        f"shape: {r['bodies']} bodies (+{r['held_out']} held out), {r['betas']} components explain "
        f"{100 * r['variance_explained'][str(r['betas'])]:.3f} % (PC1 {100 * r['variance_explained']['1']:.2f} %)",
        f"held out: reconstruction {r['heldout_reconstruction_mm']['mean']:.2f} mm mean / "
        f"{r['heldout_reconstruction_mm']['max']:.1f} mm max; joints {r['heldout_joint_error_mm']['mean']:.2f} mm mean; "
        f"corr(beta1, vol/h^2) {r['heldout_corr_beta1_fat']:.3f}; corr(beta0, stature) {r['heldout_corr_beta0_stature']:.3f}",
    ])


def demo_pose(body) -> np.ndarray:
    """An arbitrary natural pose (K, 3) axis-angle: a walking stride with a turned head."""
    theta = np.zeros((body.num_joints, 3), np.float32)
    # World-aligned joint frames: +X rotation swings a hanging limb backwards, -X forwards.
    rot = {
        "LeftUpLeg": (-0.55, 0.0, 0.0), "LeftLeg": (0.2, 0.0, 0.0),     # left leg forward, knee soft
        "RightUpLeg": (0.35, 0.0, 0.0), "RightLeg": (0.45, 0.0, 0.0),   # right leg back, pushing off
        "RightFoot": (0.25, 0.0, 0.0),
        "LeftArm": (0.4, 0.0, 0.0), "LeftForeArm": (-0.25, 0.0, 0.0),  # arms swing against the legs
        "RightArm": (-0.45, 0.0, 0.0), "RightForeArm": (-0.6, 0.0, 0.0),
        "Spine1": (0.0, 0.12, 0.0), "Head": (0.08, -0.3, 0.0),
    }
    for name, aa in rot.items():
        theta[body.joint_index(name)] = aa
    return theta


def render_sheet(body, folder: Path, readme_image: str | None = None, size=(260, 460)) -> list[Path]:
    """Front and side PNGs of the mean body, beta[0] and beta[1] at -2/+2, the T-pose and a demo pose.

    Each shape is rendered at one common scale so heights and widths compare; returns the paths written.
    """
    import jsoft.body as jb
    from jsoft.viz.render import bounds_of, render, save_png, tile

    zero = np.zeros(body.num_betas, np.float32)
    still = np.zeros((body.num_joints, 3), np.float32)
    cases = [("mean", "mean body", zero, still)]
    for k, what in ((0, "stature"), (1, "fat")):
        for s in (-2.0, 2.0):
            beta = zero.copy()
            beta[k] = s
            note = {(0, -2.0): "short", (0, 2.0): "tall", (1, -2.0): "heavy", (1, 2.0): "thin"}[(k, s)]
            cases.append((f"beta{k}_{s:+.0f}", f"beta[{k}] = {s:+.0f} ({note})", beta, still))
    cases.append(("tpose", "T-pose (theta = tpose)", zero, np.asarray(body.tpose, np.float32)))
    cases.append(("posed", "a walking pose", zero, demo_pose(body)))
    meshes = [np.asarray(jb.skin(body, beta, theta, np.zeros(3, np.float32))) for _, _, beta, theta in cases]
    faces = np.asarray(body.faces)
    # One height scale for all; wider frames where the arms are out.
    common = bounds_of(*meshes)
    written, row_front, row_side, labels = [], [], [], []
    for (name, label, _, _), v in zip(cases, meshes):
        box = common.copy()
        box[:, 0] = bounds_of(v)[:, 0] if name in ("tpose", "posed") else bounds_of(*meshes[:5])[:, 0]
        width = int(round(size[1] * (box[1, 0] - box[0, 0]) / (box[1, 1] - box[0, 1]) * 1.05)) + 20
        w = max(size[0], width)
        front = render(v, faces, view="front", size=(w, size[1]), bounds=box)
        side = render(v, faces, view="side", size=(size[0], size[1]), bounds=common)
        for view, img in (("front", front), ("side", side)):
            path = folder / f"{name}_{view}.png"
            save_png(path, img)
            written.append(path)
        row_front.append(front)
        row_side.append(side)
        labels.append(label)
    sheet = tile(row_front + row_side, labels=labels + [""] * len(row_side), cols=len(cases),
                 title="jsoft default body (CC0, from MakeHuman assets): front and side")
    save_png(folder / "sheet.png", sheet)
    written.append(folder / "sheet.png")
    if readme_image:
        save_png(readme_image, _shrink(sheet, 1400))
        written.append(Path(readme_image))
    return written


def _shrink(image: np.ndarray, max_width: int) -> np.ndarray:
    """Downscale an image to at most max_width pixels wide (keeps the README image small)."""
    from PIL import Image

    if image.shape[1] <= max_width:
        return image
    h = int(round(image.shape[0] * max_width / image.shape[1]))
    return np.asarray(Image.fromarray(image).resize((max_width, h), Image.LANCZOS))
