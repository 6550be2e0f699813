"""Export a motion animated with a trained model: PLY/OBJ sequence, PC2 point cache + rest OBJ, glTF (.glb), USD;
or the model itself as an ONNX streaming frame (`onnx`, docs/export.md)."""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from jsoft.errors import InputError

FORMATS = ("ply", "obj", "pc2", "glb", "usd", "onnx")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--run", default=None, help="run folder with model.msgpack (and config.yaml for its body); "
                        "default: the model shipped with jsoft (jsoft.pretrained(), the embedded default body)")
    parser.add_argument("--motion", required=True,
                        help="motion clip: BVH (.bvh, .bvh.gz), AMASS .npz, a .npz of theta/trans/fps, or a clip"
                             " name such as 02_01 ($JSOFT_MOCAP or the clips shipped in jsoft/motion/clips)")
    parser.add_argument("--beta", default=None, help="shape parameters b0,b1,... (the rest are 0; default: the mean shape);"
                             " write --beta=-1,2 when the first is negative")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--frames", type=int, default=None, help="export only the first N frames (at 60 fps)")
    parser.add_argument("--formats", default="ply,pc2,glb",
                        help=f"comma-separated subset of {','.join(FORMATS)}"
                             " (default: %(default)s; obj = an OBJ sequence; usd = an animated mesh, .usdc; onnx ="
                             " the model's streaming frame with its .json, needs no motion frames)")
    parser.add_argument("--name", default=None, help="base name of the files (default: the clip's name)")
    parser.add_argument("--no-soft", action="store_true", help="skinning only, no soft tissue (for comparison)")
    parser.add_argument("--gltf-normals", choices=("on", "off"), default="on",
                        help="store per-frame normals in the .glb (smooth shading; doubles its size)")


def parse_beta(text: str | None, num_betas: int) -> np.ndarray:
    """'0.5,-1' -> (B,) float32 padded with zeros; InputError for bad numbers or too many values."""
    beta = np.zeros(num_betas, np.float32)
    if not text:
        return beta
    try:
        values = [float(x) for x in text.replace(" ", "").split(",") if x != ""]
    except ValueError:
        raise InputError(None, f"--beta {text!r} is not a list of numbers",
                         "comma-separated numbers, e.g. 1.5,-2") from None
    if len(values) > num_betas:
        raise InputError(None, f"--beta has {len(values)} values, the body has {num_betas} shape parameters",
                         f"at most {num_betas} values")
    if not np.all(np.isfinite(values)):
        raise InputError(None, f"--beta {text!r} has a non-finite value", "finite numbers")
    beta[:len(values)] = values
    return beta


def run(args: argparse.Namespace) -> int:
    import jax
    import jax.numpy as jnp

    import jsoft
    from jsoft import motion
    from jsoft.body import shaped
    from jsoft.files import write_json
    from jsoft.progress import progress_bar
    from jsoft.viz import export as E

    fps = motion.PIPELINE_FPS

    formats = [f for f in args.formats.split(",") if f]
    unknown = sorted(set(formats) - set(FORMATS))
    if unknown or not formats:
        raise InputError(None, f"--formats {args.formats!r}", f"a comma-separated subset of {','.join(FORMATS)}")
    if args.frames is not None and args.frames < 1:
        raise InputError(None, f"--frames {args.frames}", "at least 1")
    t0 = time.perf_counter()

    def say(done: str) -> None:
        print(f"{done} ({time.perf_counter() - t0:.0f} s)", flush=True)

    from experiments.common import load_run

    params, meta, body = load_run(Path(args.run) if args.run else None)
    beta = parse_beta(args.beta, body.num_betas)
    clip = motion.find_clip(args.motion)
    theta, trans = motion.read_motion(clip, body, beta, fps, args.frames)
    name = args.name or motion.clip_name(clip)
    say(f"{name}: {len(theta)} frames at {fps:g} fps on the body, shape {args.beta or 'mean'}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    files = {}
    if "onnx" in formats:
        import jsoft.export

        onnx_path, json_path = jsoft.export.onnx(params, out / f"{name}.onnx", body=body, fps=fps)
        files["onnx"] = {"file": onnx_path.name, "bytes": onnx_path.stat().st_size, "metadata": json_path.name}
        say("onnx streaming frame written")
    # What jsoft.animate does at the model's 60 fps, with the offsets kept for the colour map.
    if args.no_soft:
        offsets = np.zeros((len(theta), body.num_vertices, 3), np.float32)
    else:
        gamma = jax.jit(jsoft.descriptor, static_argnums=3)(params, jnp.asarray(theta), jnp.asarray(trans), fps)
        offsets = np.asarray(jax.jit(jsoft.apply)(params, gamma, jnp.asarray(beta)))
    verts = posed(body, beta, theta, trans, offsets)
    say("soft tissue and skinning done")
    faces = np.asarray(body.faces)
    rest = np.asarray(shaped(body, jnp.asarray(beta)))
    vmax = E.robust_max(offsets)
    if "ply" in formats or "obj" in formats:
        for fmt in ("ply", "obj"):
            if fmt in formats:
                colours = E.offset_colors(offsets, vmax) if fmt == "ply" else None
                bar = progress_bar(len(verts), f"{name}: {fmt} sequence", unit="frame")  # a line every 30 s in a log
                paths = E.write_sequence(out / f"{name}_{fmt}", verts, faces, colours, fmt=fmt, prefix=name,
                                         progress=lambda n, bar=bar: bar.update(1))
                bar.close()
                files[f"{fmt}_sequence"] = {"folder": f"{name}_{fmt}", "files": len(paths),
                                            "bytes": sum(p.stat().st_size for p in paths)}
                say(f"{fmt} sequence written")
    if "pc2" in formats:
        E.write_obj(out / f"{name}_rest.obj", rest, faces, name=name,
                    comment="rest mesh (shaped, unposed) for the point cache; keep the vertex order")
        E.write_pc2(out / f"{name}.pc2", verts, start_frame=0.0, sample_rate=1.0)
        files["pc2"] = {"file": f"{name}.pc2", "bytes": (out / f"{name}.pc2").stat().st_size,
                        "rest_obj": f"{name}_rest.obj"}
    if "glb" in formats:
        E.write_glb(out / f"{name}.glb", verts, faces, fps, normals=args.gltf_normals == "on", name=name,
                    extras={"motion": str(args.motion), "beta": beta.tolist()})
        files["glb"] = {"file": f"{name}.glb", "bytes": (out / f"{name}.glb").stat().st_size,
                        "chunks": int(np.ceil(max(len(verts) - 1, 1) / E.MAX_TARGETS))}
    if "usd" in formats:
        import jsoft.export

        jsoft.export.usd(out / f"{name}.usdc", verts, faces, offsets, fps)
        files["usd"] = {"file": f"{name}.usdc", "bytes": (out / f"{name}.usdc").stat().st_size,
                        "primvar": "softOffsetMm"}
        say("usd written")
    info = {"motion": str(args.motion), "run": str(args.run), "frames": int(len(verts)), "fps": fps,
            "seconds": len(verts) / fps, "vertices": int(body.num_vertices), "beta": beta.tolist(),
            "soft_tissue": not args.no_soft, "units": "m", "up": "+y", "forward": "+z",
            "colour": {"quantity": "|offset| (rest space)", "map": "viridis", "min_m": 0.0, "max_m": vmax},
            "offset_mm": {"mean": 1000 * float(np.linalg.norm(offsets, axis=-1).mean()),
                          "max": 1000 * float(np.linalg.norm(offsets, axis=-1).max())},
            "files": files, "model_meta": {k: v for k, v in meta.items() if isinstance(v, (str, int, float, bool))}}
    write_json(out / "export.json", info)
    sizes = ", ".join(f"{k} {v['bytes'] / 1e6:.1f} MB" for k, v in files.items())
    print(f"exported {len(verts)} frames ({len(verts) / fps:.1f} s at {fps:g} fps) of {name} to {out}: {sizes} "
          f"in {time.perf_counter() - t0:.1f} s")
    return 0


def posed(body, beta, theta, trans, offsets, chunk: int = 256) -> np.ndarray:
    """skin(body, beta, theta, trans, offsets) -> (T, V, 3), in chunks of frames (one compile)."""
    import jax

    from jsoft.body import skin
    from jsoft.chunks import chunked_map

    fn = jax.jit(lambda th, tr, off: skin(body, beta, th, tr, off))
    return chunked_map(fn, theta, trans, offsets, chunk=chunk).astype(np.float32)
