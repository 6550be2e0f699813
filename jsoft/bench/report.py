"""The report: bench.json and the Markdown table (each measured number beside its target, the machine)."""
from __future__ import annotations

import os
from pathlib import Path

from jsoft.files import write_json, write_text


def _fmt(x, digits: int = 3) -> str:
    if x is None:
        return "-"
    if isinstance(x, str):
        return x
    if abs(x) >= 1000:
        return f"{x:,.0f}"
    if abs(x) >= 100:
        return f"{x:.0f}"
    if abs(x) >= 10:
        return f"{x:.1f}"
    return f"{x:.{digits}g}"


def _met(t: dict | None) -> str:
    if not t or t.get("met") is None:
        return "-"
    return "yes" if t["met"] else "**no**"


def markdown_table(results: dict) -> str:
    """The README table: each measured number beside its target, and the machine it ran on."""
    rows = []

    def row(what, value, goal="-", met="-", note=""):
        rows.append(f"| {what} | {value} | {goal} | {met} | {note} |")

    inf = results.get("inference")
    if inf:
        s, t = inf["step_ms"], inf["timings"]
        row("inference, one avatar: ms/frame (pose encoder + GRU + decoder, float32)", _fmt(s["value"]),
            f"<= {s['target']}", _met(s), f"min {_fmt(s['min_ms'])}, CPU time {_fmt(s['cpu_ms'])}; paper (GTX 1080) 4.8")
        row("&nbsp;&nbsp;pose encoder / regressor / decoder, ms (each its own call)", " / ".join(
            _fmt(s[k]) for k in ("pose_encoder_ms", "regressor_ms", "decoder_ms")), "-", "-", "paper 0.6 / 1.9 / 2.3")
        row("&nbsp;&nbsp;`jsoft.step` (GRU + decoder, gamma given), ms", _fmt(s["jsoft_step_ms"]))
        b = s.get("best_float32_variant")
        if b and b["name"] != "whole_frame":
            row(f"&nbsp;&nbsp;best float32 variant: {b['name']}, ms", _fmt(b["ms"]), f"<= {s['target']}",
                "yes" if b["met"] else "**no**", f"min {_fmt(b['min_ms'])}, CPU time {_fmt(b['cpu_ms'])}")
        for key, label in (("onnx", "onnxruntime"), ("torch", "PyTorch-eager twin")):
            peer = inf.get(key) or {}
            runs = {k: v for k, v in peer.items() if isinstance(v, dict)}
            if runs:
                row(f"&nbsp;&nbsp;same frame in {label}: " + " / ".join(k.replace("_", " ") for k in runs) + ", ms",
                    " / ".join(_fmt(v["ms"]) for v in runs.values()), "-", "-",
                    "x" + " / x".join(f"{v['ratio_to_jsoft']:.2f}" for v in runs.values()) + " of jsoft's whole frame, x"
                    + " / x".join(f"{v['ratio_to_best_jsoft']:.2f}" for v in runs.values()) + " of its best float32 "
                    "variant, same rounds")
            elif peer:
                row(f"&nbsp;&nbsp;same frame in {label}", "-", "-", "-", peer.get("status", "skipped"))
        pr = inf.get("pruning")
        if pr:
            row("&nbsp;&nbsp;decoder with never-moving vertices pruned, ms", _fmt(pr["decoder_ms"]), "-", "-",
                f"{100 * pr['fraction_of_vertices']:.1f}% of vertices pruned, max offset change "
                f"{_fmt(pr['max_offset_difference_mm'])} mm; unpruned (weights baked alike) "
                f"{_fmt(pr['unpruned_decoder_ms'])} ms, x{pr['ratio']:.2f}")
        for name in ("compiled_object", "baked_params", "baked_params_donated_carry", "whole_frame_async", "whole_frame_unfolded",
                     "baked_params_bfloat16", "baked_params_float16", "decoder_unfolded", "decoder_bfloat16",
                     "decoder_float16"):
            v = t.get(name)
            if v and name.startswith("decoder"):  # ratios are to the whole frame: rescale to the decoder's
                row(f"&nbsp;&nbsp;variant {name}, ms", _fmt(v["median_ms"]), "-", "-",
                    f"x{v['ratio'] / t['decoder']['ratio']:.2f} of the float32 decoder's time, same rounds")
            elif v:
                row(f"&nbsp;&nbsp;variant {name}, ms", _fmt(v["median_ms"]), "-", "-",
                    f"x{v['ratio']:.2f} of the whole frame's time, same rounds")
        for n, r in inf["frames_per_s"].items():
            note = [f"T = {r['frames_per_call']} frames per call", f"CPU-time rate {_fmt(r['cpu_frames_per_s'])}"]
            for key, label in (("apply_bfloat16_frames_per_s", "bfloat16 decoder"),
                               ("stream_frame_frames_per_s", "whole streaming frames"),
                               ("stream_frame_bfloat16_frames_per_s", "whole frames, bfloat16"),
                               ("apply_unfolded_frames_per_s", "decoder not folded")):
                if r.get(key):
                    note.append(f"{label} {_fmt(r[key])}")
            goal = f">= {_fmt(r['target'])}" if r.get("target") else "-"
            row(f"inference, `apply` with {n} avatar(s): avatar-frames/s", _fmt(r["value"]), goal, _met(r), "; ".join(note))
        lim = inf.get("limits", {})
        if lim:
            fw, mv, db, lg = lim["frame_weights"], lim["decoder_matvec"], lim["decoder_batched"], lim["large_call"]
            row("limit: empty jitted call / passing the param tree, ms", f"{_fmt(lim['dispatch_floor_ms'])} / "
                f"{_fmt(lim['param_tree_argument_ms'])}", "-", "-", f"{lim['param_leaves']} param leaves")
            bw = lim.get("memory_gb_per_s") or {}
            row("limit: weights read per one-avatar frame", f"{_fmt(fw['mb'])} MB", "-", "-",
                f"{_fmt(fw['gb_per_s'])} GB/s at the median, {_fmt(fw['gb_per_s_best'])} at the best frame; memory "
                f"copy {_fmt(bw.get('median'))} GB/s (best {_fmt(bw.get('best'))}): "
                f"{_fmt(lim.get('frame_weights_ms_at_memory_bandwidth'))} ms per frame from memory")
            row(f"limit: decoder last layer for one frame ({mv['shape'][0]} x {mv['shape'][1]})", f"{_fmt(mv['ms'])} ms",
                "-", "-", f"{_fmt(mv['gb_per_s'])} GB/s ({_fmt(mv['gb_per_s_best'])} best), "
                f"{_fmt(mv['gflop_per_s'])} GFLOP/s")
            row(f"limit: decoder for {db['frames']} frames at once", f"{_fmt(db['ms_per_frame'], 2)} ms/frame", "-", "-",
                f"{_fmt(db['gflop_per_s'])} GFLOP/s, {_fmt(db['output_gb_per_s'])} GB/s written")
            row(f"limit: one `apply` call of {lg['avatars']} x {lg['T']} frames ({_fmt(lg['output_mb'])} MB out)",
                f"{_fmt(lg['frames_per_s'])} frames/s", "-", "-",
                f"user {_fmt(lg['user_ms'])} / system {_fmt(lg['sys_ms'])} ms, {lg['page_faults']:,} page faults")
        mem = inf.get("memory", {})
        if mem:
            st = mem.get("xla", {}).get("whole_frame", {})
            big = max(inf["frames_per_s"], key=int)
            ap = mem.get("xla", {}).get(f"apply_{big}", {})
            row("memory: peak RSS after inference, MB", _fmt(mem["peak_rss_mb"]), "-", "-",
                f"XLA buffers, whole frame: args {_fmt(st.get('argument_mb'))} / temp {_fmt(st.get('temp_mb'))} MB; "
                f"apply x{big}: out {_fmt(ap.get('output_mb'))} / temp {_fmt(ap.get('temp_mb'))} MB")
        fl = inf.get("flags")
        if fl and "frame" in fl:
            for name in fl["frame"]:
                ratios = " / ".join(f"x{fl[c][name]['ratio']:.2f}" for c in ("frame", "decoder", "apply", "apply_bfloat16"))
                opts = ", ".join(f"{k}={v!r}" for k, v in fl["sets"][name].items()) or "none"
                row(f"XLA options `{name}`: frame / decoder / apply x{fl['avatars']} / same bf16, time ratio", ratios,
                    "-", "-", f"`{opts}`")
        for name, err in (fl or {}).get("errors", {}).items():
            row(f"XLA options `{name}`", "error", "-", "-", err[:80])
    for name, label in (("fit", "fitting"), ("sim", "simulation")):
        r = results.get(name)
        if r:
            t = r["frames_per_s"]
            value = _fmt(t["value"]) if t["value"] is not None else r["status"]
            note = f"compile {_fmt(r.get('compile_s'))} s" if r.get("compile_s") is not None else ""
            if r.get("called_with"):
                note += (", " if note else "") + ", ".join(f"{k}={v}" for k, v in r["called_with"].items()
                                                           if k != "verbose")
            row(f"{label}: frames/s", value, f">= {_fmt(t['target'])}", _met(t), note)
    for stage, r in (results.get("train") or {}).items():
        extra = f", {_fmt(r['frames_per_s'])} frames/s" if "frames_per_s" in r else ""
        row(f"training `{stage}`: steps/s (samples/s)", f"{_fmt(r['steps_per_s'])} ({_fmt(r['samples_per_s'])})", "-",
            "-", f"batch {r['batch']}{extra}, compile {_fmt(r['compile_s'])} s")
    bd = results.get("body")
    if bd:
        for key in ("skin_ms", "unskin_ms"):
            row(f"body: `{key[:-3]}`, ms/frame, one frame / {bd['batch']} at once",
                f"{_fmt(bd[key]['single'])} / {_fmt(bd[key]['batched'], 2)}", "-", "-", f"V = {bd['vertices']}")
    m = results.get("machine", {})
    la = results.get("load_average", {})
    head = "| measure | value | target | met | note |\n|---|---|---|---|---|"
    foot = (f"\n\nMachine: {m.get('cpu')}, {m.get('cores_usable')} cores, {m.get('memory_gb')} GB, "
            f"{m.get('backend')} backend, jax {m.get('jax')} / jaxlib {m.get('jaxlib')}, "
            f"XLA_FLAGS `{m.get('xla_flags') or 'none'}`; 1-minute load average {_fmt(la.get('before'))} before, "
            f"{_fmt(la.get('after'))} after (above {m.get('cores_usable')} means other processes shared the CPU and the "
            f"times are pessimistic). Medians over interleaved rounds; suite wall time {_fmt(results.get('wall_s'))} s.")
    return head + "\n" + "\n".join(rows) + foot


def write_results(results: dict, path: str | os.PathLike) -> tuple[Path, Path]:
    """bench.json at `path` and the Markdown table beside it (same stem, .md); atomic writes."""
    path = Path(path)
    md = path.with_suffix(".md")
    # The numbers first: a table that fails to render must not lose a ten-minute measurement.
    write_json(path, results)
    write_text(md, markdown_table(results) + "\n")
    return path, md
