"""The benchmark suite's structure (jsoft.bench, `python -m experiments.run bench`), never its timings.

A benchmark is not a test: nothing here compares a time with a number. These checks only make sure
the suite runs end to end on tiny sizes, writes the keys other tools read, puts every target beside
its number and reports missing or failing sections instead of crashing.
"""
from __future__ import annotations

import json
import sys
import types

import pytest

from jsoft import bench
from jsoft.bench import scaling
from jsoft.bench.external import call_external, run_external
from jsoft.body.toy import toy_body

REQUIRED = [("inference", "step_ms"), ("inference", "frames_per_s"), ("fit", "frames_per_s"), ("sim", "frames_per_s"),
            ("body", "skin_ms"), ("machine",)]


def test_target_semantics():
    assert bench.target(0.4, 0.5, "lower", "ms")["met"] is True
    assert bench.target(0.6, 0.5, "lower", "ms")["met"] is False
    assert bench.target(40_000, 30_000, "higher", "frames/s")["met"] is True
    t = bench.target(None, 50, "higher", "frames/s")
    assert t["met"] is None and t["value"] is None and t["target"] == 50


def test_machine_info_describes_the_machine():
    m = bench.machine_info()
    for key in ("cpu", "cores", "cores_usable", "memory_gb", "jax", "jaxlib", "backend", "xla_flags",
                "load_average_1min"):
        assert key in m
    json.dumps(m)


def test_external_benchmarks_missing_or_failing_are_reported(monkeypatch):
    monkeypatch.setitem(sys.modules, "fake_bench_missing", types.ModuleType("fake_bench_missing"))
    r = call_external("fake_bench_missing", {}, 50.0, progress=lambda s: None)
    assert r["status"] == "missing" and r["frames_per_s"]["met"] is None

    failing = types.ModuleType("fake_bench_failing")

    def broken(**kwargs):
        raise RuntimeError("not finished")

    failing.benchmark = broken
    monkeypatch.setitem(sys.modules, "fake_bench_failing", failing)
    r = call_external("fake_bench_failing", {}, 50.0, progress=lambda s: None)
    assert r["status"].startswith("error: RuntimeError")

    working = types.ModuleType("fake_bench_ok")
    working.benchmark = lambda frames: {"frames_per_s": 80.0, "compile_s": 1.5}
    monkeypatch.setitem(sys.modules, "fake_bench_ok", working)
    r = call_external("fake_bench_ok", {"frames": 4}, 50.0, progress=lambda s: None)
    assert r["status"] == "ok" and r["frames_per_s"]["met"] is True and r["compile_s"] == 1.5


def test_child_process_reports_a_module_without_benchmark():
    r = run_external("jsoft.bench.targets", {}, 50.0, timeout_s=120.0)
    assert r["status"] == "missing" and r["frames_per_s"]["target"] == 50.0 and r["process_wall_s"] > 0


def test_scaling_row_and_table():
    row = scaling.run_one("train", 1)
    assert row["workload"] == "train" and row["devices"] == 1 and row["rate"] > 0 and row["unit"] == "samples/s"
    row["speedup"] = 1.0
    table = scaling.table([row])
    assert table.startswith("| workload | devices |") and "| train | 1 |" in table and "1.00x" in table


def test_cli_rejects_unknown_sections(tmp_path, capsys):
    from experiments.run import main

    assert main(["bench", "--sections", "inference,warp", "--out", str(tmp_path / "b.json")]) == 2
    assert "warp" in capsys.readouterr().err


@pytest.fixture(scope="module")
def tiny_results():
    """The suite on the toy body with tiny networks: inference (no variants) and body; fit/sim skipped."""
    config = bench.SuiteConfig.tiny()._replace(avatars=(1, 2), variants=False, sections=("inference", "body"))
    return bench.run_suite(None, config, body=toy_body(), progress=lambda s: None)


def test_suite_writes_required_keys_and_table(tiny_results, tmp_path):
    r = tiny_results
    for path in REQUIRED:
        node = r
        for key in path:
            assert key in node, path
            node = node[key]
    step = r["inference"]["step_ms"]
    assert {"value", "target", "met", "pose_encoder_ms", "regressor_ms", "decoder_ms"} <= set(step)
    assert step["target"] == bench.TARGETS["step_ms"] and step["value"] > 0
    fps = r["inference"]["frames_per_s"]
    assert set(fps) == {"1", "2"} and all(v["value"] > 0 for v in fps.values())
    assert fps["2"]["target"] == bench.TARGETS["batched_frames_per_s"]
    assert r["fit"]["status"] == "skipped" and r["fit"]["frames_per_s"]["target"] == bench.TARGETS["fit_frames_per_s"]
    assert r["body"]["skin_ms"]["single"] > 0 and r["body"]["unskin_ms"]["batched"] > 0
    assert r["load_average"]["before"] is not None and r["load_average"]["after"] is not None
    lim = r["inference"]["limits"]
    assert lim["dispatch_floor_ms"] > 0 and lim["decoder_matvec"]["gb_per_s"] > 0
    assert r["inference"]["memory"]["peak_rss_mb"] > 0
    for peer, module in (("onnx", "onnxruntime"), ("torch", "torch")):
        got = r["inference"][peer]
        assert (got["step_ms"] > 0) if _installed(module) else (got["step_ms"] is None and "skipped" in got["status"])

    json_path, md_path = bench.write_results(r, tmp_path / "out" / "bench.json")
    assert json.loads(json_path.read_text())["format"] == bench.FORMAT
    table = md_path.read_text()
    assert table.startswith("| measure | value | target | met |")
    assert "<= 0.5" in table and ">= 30,000" in table and ">= 50" in table and ">= 250" in table
    assert "load average" in table


def _installed(module: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(module) is not None


def test_peers_skip_with_a_line_when_packages_are_missing(monkeypatch):
    from jsoft.bench import peer
    from test_export import cached_model

    params, _ = cached_model("toy")
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import fails as if not installed
    lines = []
    thunks, skipped = peer.peer_thunks(params, {}, progress=lines.append)
    assert thunks == {} and set(skipped) == {"onnx", "torch"} and "onnxruntime" in lines[0]


def test_peers_run_the_exported_frame():
    """onnxruntime and the PyTorch twin step the toy model's frame and thread its carry."""
    pytest.importorskip("onnxruntime", reason="onnxruntime not installed (pip install .[export])")
    from jsoft.bench import peer
    from test_export import cached_model

    params, _ = cached_model("toy")
    from jsoft.bench.model import frame_inputs

    theta, trans, beta, _ = frame_inputs(params, None)
    inputs = {"theta": theta, "trans": trans, "beta": beta}
    thunks, skipped = peer.peer_thunks(params, {k: __import__("numpy").asarray(v) for k, v in inputs.items()},
                                       progress=lambda s: None)
    assert {"onnx_1_thread", "onnx_2_threads"} <= set(thunks)
    assert ("torch_eager" in thunks) == _installed("torch") and ("torch" in skipped) != _installed("torch")
    for thunk in thunks.values():
        assert thunk() == 1 and thunk() == 1
    if _installed("torch"):  # the twin computes what onnxruntime computes
        import numpy as np

        from jsoft.export.to_onnx import stream_graph

        model, meta = stream_graph(params)
        sess = peer._session(model.SerializeToString(), 1)
        feeds = {**{k: np.asarray(v) for k, v in inputs.items()},
                 **{i["name"]: np.zeros(i["shape"], i["dtype"]) for i in meta["inputs"][3:]}}
        want = dict(zip([o.name for o in sess.get_outputs()], sess.run(None, feeds)))
        got = peer.torch_twin(model)(feeds)
        for name, value in want.items():
            np.testing.assert_allclose(got[name], value, atol=1e-6)


@pytest.mark.slow
def test_whole_tiny_suite_with_training():
    r = bench.run_suite(None, bench.SuiteConfig.tiny(), body=toy_body(), progress=lambda s: None)
    for stage in ("ae", "pose", "regress"):
        assert r["train"][stage]["steps_per_s"] > 0 and r["train"][stage]["samples_per_s"] > 0
    assert {"baked_params", "decoder_bfloat16", "whole_frame_async"} <= set(r["inference"]["timings"])
    bench.markdown_table(r)
