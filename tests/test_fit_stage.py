"""The fit stage on a tiny Dyna-layout file: per-sequence files, summary and metrics, resume, errors."""
import json
import re

import pytest
import yaml

from experiments.run import main
from jsoft import body as jb
from jsoft import fit
from jsoft.body.toy import toy_body
from jsoft.data.dyna import write_dyna
from jsoft.data.store import read_fit

T = 8  # the frame count of tests/test_fit.py: the compiled solves are shared when both files run


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fitstage")
    body = toy_body(pose_correctives=True)  # as in tests/test_fit.py: shared compiled solves
    jb.save(body, tmp / "toy.npz")
    seqs = {f"s{i}_move": fit.synthetic_sequence(body, T, seed=10 + i, amplitude=0.4)["meshes"] for i in range(2)}
    write_dyna(tmp / "dyna_toy.h5", seqs, body.faces)
    config = {"name": "toyfit", "body": str(tmp / "toy.npz"),
              "fit": {"data": str(tmp / "dyna_toy.h5"), "chunk": T, "noise_sequences": 0}}
    (tmp / "toy.yaml").write_text(yaml.safe_dump(config))
    return tmp, body, seqs


def test_fit_stage_writes_fits_and_resumes(setup, capsys):
    tmp, body, seqs = setup
    run = tmp / "run"
    argv = ["fit", "--config", str(tmp / "toy.yaml"), "--out", str(run)]
    assert main(argv) == 0
    for name, meshes in seqs.items():
        stored = read_fit(run, name)
        assert stored["theta"].shape == (T, body.num_joints, 3) and stored["offsets"].shape == meshes.shape
        assert not stored["flagged"].any() and stored["residual_mm"].max() < 0.05
    metrics = json.loads((run / "metrics.json").read_text())["fit"]
    for key in ("residual_mm_mean", "offset_error_mm_mean", "beta_error_mean", "frames_per_s", "failed_frames"):
        assert key in metrics
    assert metrics["failed_frames"] == 0 and metrics["frames"] == 2 * T
    assert json.loads((run / "fit" / "summary.json").read_text())["sequences"] == 2
    # Not a terminal (captured): whole progress lines on stderr instead of a live bar, the last at the end.
    assert re.search(rf"^fit: .*\b{2 * T}/{2 * T}\b", capsys.readouterr().err, re.M)
    # A rerun reuses both fits; after one is lost, only that one is redone.
    assert main(argv) == 0
    assert "2 of 2 sequences already fitted" in capsys.readouterr().out
    (run / "fit" / "s1_move.npz").unlink()
    assert main(argv) == 0
    assert "1 of 2 sequences already fitted" in capsys.readouterr().out
    assert (run / "fit" / "s1_move.npz").exists()


def test_fit_stage_errors(setup, capsys):
    tmp, _, _ = setup
    assert main(["fit", "--out", str(tmp / "empty")]) == 2  # no data stage output
    assert "run `python -m experiments.run data` first" in capsys.readouterr().err
    bad = {"name": "bad", "body": "default", "fit": {"data": str(tmp / "dyna_toy.h5")}}
    (tmp / "bad.yaml").write_text(yaml.safe_dump(bad))
    assert main(["fit", "--config", str(tmp / "bad.yaml"), "--out", str(tmp / "bad")]) == 2
    assert f"vertices but the body has {jb.default().num_vertices}" in capsys.readouterr().err
    (tmp / "worse.yaml").write_text(yaml.safe_dump({"fit": {"strategy": "magic"}}))
    assert main(["fit", "--config", str(tmp / "worse.yaml"), "--out", str(tmp / "worse")]) == 2
    assert "strategy" in capsys.readouterr().err
