"""Interactive web viewer: a trained model's soft tissue live on motion clips, shape sliders (viser)."""
from __future__ import annotations

import argparse
import json
import sys
import threading
from pathlib import Path

from jsoft.errors import InputError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--run", default=None,
                        help="run folder with model.msgpack (default: the model shipped with jsoft, jsoft.pretrained())")
    parser.add_argument("--port", type=int, default=8080, help="HTTP / websocket port (default: %(default)s)")
    parser.add_argument("--host", default="127.0.0.1",
                        help="address to listen on (default: %(default)s: this machine only)")
    parser.add_argument("--clips", default=None,
                        help="folder of motion clips (.bvh, .bvh.gz, AMASS .npz, theta/trans/fps .npz);"
                             " default: $JSOFT_MOCAP, else the CMU clips shipped in jsoft/motion/clips")
    parser.add_argument("--clip", default=None,
                        help="clip to start with (file name without .bvh / .bvh.gz / .npz; default: the first)")
    parser.add_argument("--sliders", type=int, default=4, help="shape parameters with a slider (default: %(default)s)")
    parser.add_argument("--max-frames", type=int, default=None, help="play only the first N frames of each clip")
    parser.add_argument("--bench", type=int, default=0, metavar="N",
                        help="measure N frames of model evaluation, print JSON and exit (no server)")


def run(args: argparse.Namespace) -> int:
    from experiments.common import load_run
    from jsoft import motion
    from jsoft.viz import viewer

    params, _, body = load_run(Path(args.run) if args.run else None)
    folder = motion.clips_folder(args.clips, motion.CLIP_SUFFIXES)  # --clips, $JSOFT_MOCAP or the shipped clips
    paths = {motion.clip_name(p): p for p in motion.motion_files(folder)}
    first = args.clip or next(iter(paths))
    if first not in paths:
        raise InputError(folder, f"no clip named {first!r}", f"one of {', '.join(list(paths)[:8])} ...")
    clip = viewer.load_clip(paths[first], body, max_frames=args.max_frames)
    if args.bench:
        from jsoft.bench.demo import benchmark

        result = benchmark(params, body, clip, args.bench)
        print(json.dumps({"clip": clip.name, **result}))
        return 0
    player = viewer.Player(params, body, [clip])

    def ready(port):
        print(f"jsoft demo: http://{'localhost' if args.host in ('127.0.0.1', '::1') else args.host}:{port}"
              f"  ({len(paths)} clips, body {body.num_vertices} vertices; Ctrl-C to stop)", flush=True)

    stop = threading.Event()
    try:
        viewer.serve(player, paths, host=args.host, port=args.port, num_sliders=args.sliders,
                     max_frames=args.max_frames, stop=stop, on_ready=ready)
    except KeyboardInterrupt:
        pass
    print(f"model evaluation: median {player.model_ms:.2f} ms per frame ({1000 / player.model_ms:.0f} fps), "
          f"{player.evaluated} frames", file=sys.stderr)
    return 0
