"""Speed and memory benchmarks with targets (issue 14): inference, fitting, simulation, training, body model.

    from jsoft import bench
    results = bench.run_suite()                 # default sizes and body (docs/measurements/bench.md: how long)
    bench.write_results(results, "bench.json")  # and bench.md beside it: the README table
    # or: python -m experiments.run bench [--run RUN] --out bench.json [--quick]
    # scaling over devices: python -m jsoft.bench.scaling

One module per benchmarked thing: `inference` (one streaming avatar split like the paper, variants,
many avatars, limits), `peer` (the same frame in onnxruntime and a PyTorch-eager twin), `flags` (XLA CPU option sets), `training`, `body` (skin / unskin), `fit` and
`sim` (run in a child process with a time limit, `external`), `scaling` (data-parallel paths over
devices, its own CLI), `demo` (the viewer's frame rate: `python -m experiments.run demo --bench N`);
beside them `timing` (interleaved rounds, thunks, XLA's analysis), `machine`, `model` (the timed
model), `targets`, `suite` and `report` (bench.json and the Markdown table).

Everything is timed after compilation. Alternatives that answer one question are timed by
`timing.interleaved`, so comparisons stay fair while other processes load the machine. The machine is
described in `machine_info` (CPU, caches, cores, memory, versions, backend, XLA_FLAGS) with the 1-minute
load average before and after: above the core count, every time here is pessimistic.

bench.json (format "jsoft-bench-1"): `machine`, `load_average` {before, after}, `model`, `inference`
{step_ms, onnx {step_ms, onnx_1_thread, onnx_2_threads}, torch {step_ms, torch_eager}, pruning, timings,
frames_per_s {"1", "16", "256"}, batched, limits, memory, flags, compile_s} (onnx / torch step_ms null with a
"status" line when onnxruntime / torch are missing: extras `export`, `peer`), `fit`,
`sim` {status, frames_per_s, compile_s, detail}, `train` {ae, pose, regress: steps_per_s, samples_per_s,
step_ms, compile_s}, `body` {skin_ms, unskin_ms: {single, batched}}, `peak_rss_mb`, `wall_s`. Numbers
with a target are {"value", "target", "unit", "better", "met"} ("better" is "lower" for times, "higher"
for rates; "met" is None when the value is missing); `TARGETS` holds the targets, other numbers are plain.
The keys "stream_frame..." name the whole streaming frame, `jsoft.stream_step`.

The inference model is RUN/model.msgpack when one is given, otherwise an untrained model built with the
real `init` functions of the three networks at their default sizes on the default body (the speed does
not depend on the weights' values). Not a test: nothing here asserts a time. What was measured, on which
machine and run: docs/measurements/bench.md.
"""
from jsoft.bench.inference import bench_inference
from jsoft.bench.machine import machine_info
from jsoft.bench.model import TINY, ModelSizes, build_model
from jsoft.bench.report import markdown_table, write_results
from jsoft.bench.suite import FORMAT, SECTIONS, SuiteConfig, run_suite
from jsoft.bench.targets import TARGETS, target

__all__ = [
    "FORMAT",
    "SECTIONS",
    "TARGETS",
    "TINY",
    "ModelSizes",
    "SuiteConfig",
    "bench_inference",
    "build_model",
    "machine_info",
    "markdown_table",
    "run_suite",
    "target",
    "write_results",
]
