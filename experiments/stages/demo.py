"""Interactive web viewer: a trained model's soft tissue live on motion clips, shape sliders (viser)."""
from __future__ import annotations

import argparse
import json
import sys
import threading
from pathlib import Path

from jsoft.errors import InputError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--run", default="runs/default", help="run folder with model.msgpack (default: %(default)s)")
    parser.add_argument("--port", type=int, default=8080, help="HTTP / websocket port (default: %(default)s)")
    parser.add_argument("--host", default="127.0.0.1",
                        help="address to listen on (default: %(default)s: this machine only)")
    parser.add_argument("--clips", default=None,
                        help="folder of motion clips (.bvh, AMASS .npz, theta/trans/fps .npz);"
                             " default: shared/mocap/cmu")
    parser.add_argument("--clip", default=None,
                        help="clip to start with (file name without extension; default: the first)")
    parser.add_argument("--sliders", type=int, default=4, help="shape parameters with a slider (default: %(default)s)")
    parser.add_argument("--max-frames", type=int, default=None, help="play only the first N frames of each clip")
    parser.add_argument("--bench", type=int, default=0, metavar="N",
                        help="measure N frames of model evaluation, print JSON and exit (no server)")


def run(args: argparse.Namespace) -> int:
    from experiments.stages.export import load_run
    from jsoft.viz import viewer

    params, _, body = load_run(Path(args.run))
    folder = Path(args.clips) if args.clips else viewer.default_clip_folder()
    if folder is None:
        raise InputError(None, "no motion clips found", "--clips FOLDER (or shared/mocap/cmu beside the repository)")
    paths = {p.stem: p for p in viewer.clip_files(folder)}
    if not paths:
        raise InputError(folder, "no .bvh or .npz clips in the folder", "motion clips")
    first = args.clip or next(iter(paths))
    if first not in paths:
        raise InputError(folder, f"no clip named {first!r}", f"one of {', '.join(list(paths)[:8])} ...")
    clip = viewer.load_clip(paths[first], body, params, args.max_frames)
    if args.bench:
        result = viewer.benchmark(params, body, clip, args.bench)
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
