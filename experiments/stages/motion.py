"""Preview a motion clip (BVH or AMASS .npz) on the body: retarget, resample to 60 fps, render a PNG strip and GIF.

    python -m experiments.run motion --clip jsoft/motion/clips/09_10.bvh.gz --render --out runs/preview
    python -m experiments.run motion --clip 09_10       # a clip name: looked up in $JSOFT_MOCAP or the shipped clips

Writes to FOLDER (default runs/motion/<clip>): `motion.npz` (theta, trans, fps = 60, joint names, the
conversion record as JSON), `summary.json` (frames, duration, root speed, foot heights), and with
--render `strip.png` (evenly spaced frames, a side view looking across the direction of travel above
a front/back view) and `clip.gif` (the whole clip, camera following the pelvis). The body's left side
is tinted blue and its right side red, so a mirrored or backwards retarget is easy to spot.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--clip", required=True,
                        help="a .bvh / .bvh.gz clip, an AMASS .npz sequence, or a clip name such as 09_10"
                             " ($JSOFT_MOCAP or the clips shipped in jsoft/motion/clips)")
    parser.add_argument("--body", default="default", help="'default' (embedded CC0 body) or a body model file")
    parser.add_argument("--out", default=None, help="output folder (default runs/motion/<clip name>)")
    parser.add_argument("--render", action="store_true", help="also write strip.png and clip.gif")
    parser.add_argument("--fps", type=float, default=60.0, help="output frame rate (default %(default)s)")
    parser.add_argument("--frames", type=int, default=8, help="frames in the PNG strip (default %(default)s)")
    parser.add_argument("--gif-fps", type=float, default=15.0, help="GIF frame rate (default %(default)s)")
    parser.add_argument("--size", type=int, default=256, help="pixels per rendered view (default %(default)s)")
    parser.add_argument("--start", type=float, default=0.0, help="first second of the clip to preview")
    parser.add_argument("--seconds", type=float, default=None, help="preview length in seconds (default: all)")


def skin_frames(body, beta, theta, trans, chunk: int = 32) -> np.ndarray:
    """Posed vertices (T, V, 3) for many frames with one compiled skinning function (fixed-size chunks)."""
    import jax

    import jsoft.body as jb
    from jsoft.chunks import chunked_map

    f = jax.jit(lambda th, tr: jb.skin(body, beta, th, tr))
    return chunked_map(f, np.asarray(theta, np.float32), np.asarray(trans, np.float32), chunk=chunk)


def side_colors(body) -> np.ndarray:
    """(V, 3) clay colours tinted blue on the body's left (+x) side and red on its right."""
    names = body.joint_names
    w = np.asarray(body.weights, np.float64)
    left = np.array([n.startswith(("Left", "L")) and not n.startswith("Low") for n in names])
    right = np.array([n.startswith(("Right", "R")) for n in names])
    wl, wr = w[:, left].sum(1, keepdims=True), w[:, right].sum(1, keepdims=True)
    base = np.array([0.78, 0.78, 0.76])
    return np.clip(base * (1 - wl - wr) + np.array([0.45, 0.6, 0.95]) * wl + np.array([0.95, 0.5, 0.45]) * wr, 0, 1)


def floor_mesh(center_xz, half: float = 1.5, tile: float = 0.25):
    """A checkered floor at y = 0 around center_xz: (vertices, faces, colors), tiles of `tile` metres."""
    n = int(np.ceil(2 * half / tile))
    x0 = np.floor((center_xz[0] - half) / tile) * tile
    z0 = np.floor((center_xz[1] - half) / tile) * tile
    verts, faces, cols = [], [], []
    for i in range(n):
        for k in range(n):
            a, b = x0 + i * tile, z0 + k * tile
            base = len(verts)
            verts += [[a, 0, b], [a + tile, 0, b], [a + tile, 0, b + tile], [a, 0, b + tile]]
            faces += [[base, base + 2, base + 1], [base, base + 3, base + 2]]
            shade = 0.86 if (int(round(a / tile)) + int(round(b / tile))) % 2 else 0.95
            cols += [[shade, shade, shade]] * 4
    return np.asarray(verts), np.asarray(faces), np.asarray(cols)


def render_frame(vertices, faces, colors, root, yaw, size, pitch=12.0, half=1.1):
    """One view of the body over a floor, framed on a fixed-size box that follows the pelvis."""
    from jsoft.viz.render import render

    fv, ff, fc = floor_mesh((root[0], root[2]), half=half + 0.4)
    v = np.concatenate([vertices, fv])
    f = np.concatenate([faces, ff + len(vertices)])
    c = np.concatenate([colors, fc])
    bounds = np.array([[root[0] - half, -0.1, root[2] - half], [root[0] + half, 2.0, root[2] + half]])
    return render(v, f, c, view=(yaw, pitch), size=(size, size), bounds=bounds, margin=0.0)


def travel_yaw(trans) -> tuple[float, float]:
    """Camera yaws (degrees): one looking across the overall direction of travel (travel goes to the
    image's right), one looking at the body from where it is heading."""
    d = np.asarray(trans[-1] - trans[0], np.float64)
    heading = np.degrees(np.arctan2(d[0], d[2])) if np.hypot(d[0], d[2]) > 0.2 else 0.0
    # yaw 0 looks at the front (+Z side); looking from heading - 90 deg puts the travel to the right.
    return heading - 90.0, heading


def motion_summary(body, beta, theta, trans, fps, verts=None) -> dict:
    """Frames, duration, root speed (m/s) and per-frame lowest vertex (m) statistics."""
    speed = np.linalg.norm(np.diff(trans[:, [0, 2]], axis=0), axis=1) * fps if len(trans) > 1 else np.zeros(1)
    out = {"frames": int(len(theta)), "fps": float(fps), "duration_s": float((len(theta) - 1) / fps),
           "root_speed_mean_m_s": float(speed.mean()), "root_speed_max_m_s": float(speed.max()),
           "distance_m": float(np.linalg.norm((trans[-1] - trans[0])[[0, 2]]))}
    if verts is not None:
        low = verts[..., 1].min(-1)
        out.update(lowest_vertex_min_m=float(low.min()), lowest_vertex_p5_m=float(np.percentile(low, 5)),
                   lowest_vertex_median_m=float(np.median(low)))
    return out


def run(args: argparse.Namespace) -> int:
    import jsoft.body as jb
    from jsoft import motion as jm
    from jsoft.files import save_npz, to_jsonable, write_json

    clip = jm.find_clip(args.clip)
    body = jb.default() if args.body == "default" else jb.load(args.body)
    beta = np.zeros(body.num_betas, np.float32)
    # An AMASS sequence is turned Y up about the pelvis of a 24-joint SMPL body, when that is the body.
    src = jm.load_for_body(clip, body)
    r = jm.retarget(src, body)
    theta, trans = jm.resample(r.theta, r.trans, r.fps, args.fps)
    print(f"{jm.clip_name(clip)}: retargeted {len(r.theta)} frames at {r.fps:g} fps, {len(theta)} at {args.fps:g}",
          flush=True)
    t0 = int(round(args.start * args.fps))
    t1 = len(theta) if args.seconds is None else min(len(theta), t0 + int(round(args.seconds * args.fps)) + 1)
    theta, trans = theta[t0:t1], trans[t0:t1]
    if len(theta) == 0:
        print(f"{clip}: nothing to preview in the chosen time range")
        return 1
    name = jm.clip_name(clip)
    out = Path(args.out) if args.out else Path("runs") / "motion" / name
    out.mkdir(parents=True, exist_ok=True)
    save_npz(out / "motion.npz", {"theta": theta, "trans": trans, "fps": np.float64(args.fps),
                                  "joint_names": np.array(r.joint_names),
                                  "meta": np.asarray(json.dumps(to_jsonable(r.meta, default=str)))})

    verts = skin_frames(body, beta, theta, trans)
    summary = motion_summary(body, beta, theta, trans, args.fps, verts)
    summary["retarget"] = r.meta
    write_json(out / "summary.json", to_jsonable(summary, default=str))
    print(f"{name}: {summary['frames']} frames at {args.fps:g} fps ({summary['duration_s']:.2f} s), "
          f"root speed mean {summary['root_speed_mean_m_s']:.2f} / max {summary['root_speed_max_m_s']:.2f} m/s, "
          f"lowest vertex p5 {summary['lowest_vertex_p5_m'] * 100:.1f} cm, min {summary['lowest_vertex_min_m'] * 100:.1f} cm")

    if args.render:
        from jsoft.progress import progress_bar
        from jsoft.viz.render import save_gif, save_png, tile

        colors = side_colors(body)
        faces = np.asarray(body.faces)
        root = np.asarray(jb.joints(body, beta))[0] + trans  # posed pelvis per frame
        yaw_side, yaw_front = travel_yaw(trans)
        idx = np.linspace(0, len(theta) - 1, max(1, args.frames)).round().astype(int)
        step = max(1, int(round(args.fps / args.gif_fps)))
        views = [(i, yaw_side) for i in idx] + [(i, yaw_front) for i in idx] + \
                [(i, yaw_side) for i in range(0, len(theta), step)]
        gif_frames = len(views) - 2 * len(idx)
        bar = progress_bar(len(views) + gif_frames, f"{name}: render, encode GIF", unit="image")
        images = []
        for i, yaw in views:
            images.append(render_frame(verts[i], faces, colors, root[i], yaw, args.size))
            bar.update(1)
        strip_views, gif = images[:2 * len(idx)], images[2 * len(idx):]
        labels = [f"t={i / args.fps:.2f}s" for i in idx] + [""] * len(idx)
        strip = tile(strip_views, labels=labels, cols=len(idx),
                     title=f"{name} on {body.info.get('name', 'body')}: side (travel to the right) / facing the heading")
        save_png(out / "strip.png", strip)
        save_gif(out / "clip.gif", gif, args.fps / step, progress=lambda n: bar.update(1))
        bar.close()
        print(f"wrote {out / 'strip.png'} and {out / 'clip.gif'} ({len(gif)} frames)")
    print(f"wrote {out / 'motion.npz'} and {out / 'summary.json'}")
    return 0
