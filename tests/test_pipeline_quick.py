"""The whole pipeline on quick.yaml (every stage, real simulator and fitter): the report's structure.

Slow (several minutes on 2 cores), so it is marked `slow` and `.ci/run` runs it on its own after the suite:
    python -m pytest -q -m slow tests/test_pipeline_quick.py
"""
import json
import re

import pytest

from experiments.run import main

pytestmark = pytest.mark.slow


def test_all_on_quick_config_writes_the_report(tmp_path):
    run = tmp_path / "quick"
    assert main(["all", "--config", "experiments/configs/quick.yaml", "--out", str(run), "--seeds", "2"]) == 0
    metrics = json.loads((run / "metrics.json").read_text())
    assert {"data", "fit", "ae", "pose", "regress", "eval"} <= set(metrics)
    for key in ("frames", "subjects", "sequences"):
        assert key in metrics["data"]
    for key in ("residual_mm_mean", "offset_error_mm_mean", "beta_error_mean", "frames_per_s", "failed_frames"):
        assert key in metrics["fit"]
    assert {r["method"] for r in metrics["ae"]["table"]} == {"pca", "ae"}
    assert "mesh_error_mm" in metrics["pose"] and "train_s" in metrics["regress"]
    ev = metrics["eval"]
    assert ev["seeds"] == 2 and metrics["data"]["sequences"]["validation"]
    for protocol in ("fitted", "truth"):
        table = ev["protocols"][protocol]
        assert {"zero", "dyna_phi", "dyna_beta", "paper", "paper_ar", "ours", "ours_transfer", "ours_raw_theta"} <= set(table["models"])
        for groups in table["models"].values():
            assert set(groups) <= {"new_motion", "new_body", "new_both", "all"}
            assert all(c["ci95"][0] <= c["mean"] <= c["ci95"][1] for c in groups.values())
        assert isinstance(table["wins"], list)
    assert set(ev["speed_vs_beta1"]) >= {"beta1", "truth", "ours", "dyna_phi"}
    assert set(ev["runtime_ms"]) >= {"pose_encoder", "regressor", "decoder", "total"}
    report = (run / "report.md").read_text()
    for section in ("## Claims", "## Protocol `fitted`", "## Protocol `truth`", "Wins", "## Training convergence",
                    "Table 1", "Figure 7", "Figure 8", "## Runtime"):
        assert section in report, section
    for image in re.findall(r"\]\(([^)]+\.(?:png|gif))\)", report):
        assert (run / image).exists(), image
    for model in ("soft_ae.msgpack", "pose_ae.msgpack", "model.msgpack", "data/dyna.h5", "data/splits.json"):
        assert (run / model).exists(), model
