"""ae -> pose -> regress on a small run folder, and the trained model reloaded in a fresh process."""
import json
import subprocess
import sys

import numpy as np
import pytest

from experiments.run import main
from jsoft.data.store import read_splits, write_splits
from run_fixture import make_run

CONFIG = {
    "ae": {"latent": 4, "sizes": [4], "hidden": 16, "units": 1, "epochs": 2, "batch_size": 64, "frame_stride": 2},
    "pose": {"latent": 4, "hidden": 32, "residual_units": 1, "mesh_pcs": 16, "epochs": 1, "stride": 30, "basis_poses": 200},
    "regress": {"hidden": 16, "epochs": 2, "batch_size": 4, "window": 24, "warmup": 4, "stride": 12, "subject_epochs": 1,
                "transfer": True},
}


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    run = tmp_path_factory.mktemp("run")
    config = make_run(run, extra_config=CONFIG)
    splits = read_splits(run)  # a validation part: a held-out body on a held-out motion
    splits["sequences"]["test"].remove("t0_02_02")
    splits["sequences"]["validation"] = ["t0_02_02"]
    write_splits(run, splits)
    for stage in ("ae", "pose", "regress"):
        assert main([stage, "--config", str(config), "--out", str(run)]) == 0
    return run, config


def test_stages_write_models_and_metrics(trained):
    run, _ = trained
    for f in ("soft_ae.msgpack", "pose_ae.msgpack", "regressor.msgpack", "model.msgpack", "figures/ae_vs_pca.png",
              "figures/pose_normalisation.png"):
        assert (run / f).exists(), f
    metrics = json.loads((run / "metrics.json").read_text())
    assert {r["method"] for r in metrics["ae"]["table"]} == {"pca", "ae"}
    assert metrics["pose"]["mesh_error_mm"] > 0
    # the pose AE never sees the held-out motions (clips no training sequence performs)
    assert set(metrics["pose"]["excluded_clips"]) == {"09_06", "02_02", "09_01"}
    assert not set(metrics["pose"]["clips"]) & {"09_06", "02_02", "09_01"}
    assert metrics["regress"]["transferred_sequences"] > 0  # motion transfer made new sequences
    assert metrics["regress"]["validation"]["sequences"] == 1  # scored on validation, not on test
    assert np.isfinite(metrics["regress"]["validation"]["offsets_mm"])
    curve = metrics["ae"]["curves"]["AE 4"]  # convergence: train and validation error per step, PCA floor
    assert len(curve["step"]) >= 2 and len(curve["validation_mm"]) == len(curve["step"]) and curve["floor_mm"] > 0
    reg = metrics["regress"]["curves"]["regressor"]
    assert len(reg["step"]) >= 2 and reg["floor_mm"] > 0 and np.isfinite(reg["validation_mm"]).all()


def test_sweep_scores_variants_on_validation(trained, capsys):
    import argparse

    from experiments.stages import sweep

    run, config = trained
    parser = argparse.ArgumentParser()
    sweep.add_arguments(parser)
    args = parser.parse_args(["--config", str(config), "--out", str(run), "--grid", "regress.ar_order=0,2"])
    assert sweep.run(args) == 0
    record = json.loads((run / "sweeps" / "ar_order.json").read_text())
    assert [v["overrides"] for v in record["variants"]] == [{"ar_order": 0}, {"ar_order": 2}]
    assert record["validation_sequences"] == ["t0_02_02"]
    assert all(np.isfinite(v["validation_mm"]) and v["wall_s"] > 0 and v["config"]["ar_order"] in (0, 2)
               for v in record["variants"])
    assert record["best"]["validation_mm"] == min(v["validation_mm"] for v in record["variants"])
    assert "best {'ar_order'" in capsys.readouterr().out
    assert sweep.parse_grid(["transfer=true,false"]) == {"transfer": [True, False]}


def test_ae_seeds_and_scores_with_intervals(trained):
    from experiments.common import load_body, seed_dir
    from jsoft import api
    from jsoft.data.names import test_groups
    from jsoft.evaluation import regressor_model, score, summarise, zero_model

    run, config = trained
    assert main(["ae", "--config", str(config), "--out", str(run), "--seeds", "2"]) == 0
    assert (seed_dir(run, 1) / "soft_ae.msgpack").exists()
    ae = json.loads((run / "metrics.json").read_text())["ae"]
    assert ae["seeds"] == 2
    # Table 1's row of the pipeline's size now spans both seeds: seed 1's per-sequence errors, recomputed
    # here from its saved model, are the ones the row was built from
    from experiments.stages.ae import errors, load_offsets, rest_of, split_test
    from jsoft.models import soft_ae

    row = next(r for r in ae["table"] if r["method"] == "ae" and r["dim"] == 4)
    assert row["seeds"] == 2
    p1, _ = api.load(seed_dir(run, 1) / "soft_ae.msgpack")
    for group, names in split_test(read_splits(run)).items():
        if not names:
            continue
        d, s, b, n = load_offsets(run, names)
        e = errors(lambda x: soft_ae.reconstruct(p1, x), d, rest_of(load_body({"body": "default"}), b), s,
                   np.asarray(load_body({"body": "default"}).faces), n)
        np.testing.assert_allclose(ae["values"]["ae_4"][group][1], e["per_sequence_mm"], rtol=1e-5)
        assert row[f"{group}_ci95"][0] <= row[f"{group}_mm"] <= row[f"{group}_ci95"][1]
    body = load_body({"body": "default"})
    params, _ = api.load(run / "model.msgpack")
    models = {"zero": [zero_model(body)], "ours": [regressor_model(params)] * 2}
    test = read_splits(run)["sequences"]["test"]
    for protocol in ("fitted", "truth"):
        s = score(run, body, models, test, protocol)
        assert s["values"]["ours"]["mean_mm"].shape == (2, len(test))
        out = summarise(s, test_groups(read_splits(run)))
        cell = out["models"]["ours"]["all"]
        assert cell["ci95"][0] <= cell["mean"] <= cell["ci95"][1]
        assert {"soft_mm", "relative", "speed_error_mm_s", "power_2-6hz"} <= set(cell["measures"])
        assert all(w["ci95"][1] < 0 for w in out["wins"])


def test_finished_stage_is_not_redone(trained, capsys):
    run, config = trained
    before = (run / "model.msgpack").stat().st_mtime_ns
    assert main(["regress", "--config", str(config), "--out", str(run)]) == 0
    assert "exists" in capsys.readouterr().out and (run / "model.msgpack").stat().st_mtime_ns == before


def test_model_reloads_in_a_fresh_process_with_the_same_offsets(trained):
    run, _ = trained
    import jax.numpy as jnp

    import jsoft
    from jsoft.data.store import read_fit

    fit = read_fit(run, "t0_09_06")
    params, meta = jsoft.load(run / "model.msgpack")
    assert meta["fps"] == 60.0
    gamma = jsoft.descriptor(params, jnp.asarray(fit["theta"]), jnp.asarray(fit["trans"]), 60.0)
    here = np.asarray(jsoft.apply(params, gamma, jnp.asarray(fit["beta"])))
    np.save(run / "inputs_theta.npy", fit["theta"])
    np.save(run / "inputs_trans.npy", fit["trans"])
    np.save(run / "inputs_beta.npy", fit["beta"])
    code = (
        "import sys, numpy as np, jax.numpy as jnp, jsoft\n"
        "run = sys.argv[1]\n"
        "p, _ = jsoft.load(run + '/model.msgpack')\n"
        "g = jsoft.descriptor(p, jnp.asarray(np.load(run + '/inputs_theta.npy')), jnp.asarray(np.load(run + '/inputs_trans.npy')), 60.0)\n"
        "np.save(run + '/fresh.npy', np.asarray(jsoft.apply(p, g, jnp.asarray(np.load(run + '/inputs_beta.npy')))))\n"
    )
    subprocess.run([sys.executable, "-c", code, str(run)], check=True)
    np.testing.assert_allclose(np.load(run / "fresh.npy"), here, atol=1e-6)
    # Streaming gives the same numbers frame by frame.
    state = jsoft.init_state(params)
    for t in range(5):
        state, off = jsoft.step(params, state, gamma[t], jnp.asarray(fit["beta"]))
        np.testing.assert_allclose(np.asarray(off), here[t], atol=1e-5)
    # The inference form (folded decoder) gives the same offsets, batch and stream.
    fast = jsoft.for_inference(params)
    scale = float(np.abs(here).max())
    np.testing.assert_allclose(np.asarray(jsoft.apply(fast, gamma, jnp.asarray(fit["beta"]))), here, atol=1e-5 * scale)
    _, off = jsoft.step(fast, jsoft.init_state(fast), gamma[0], jnp.asarray(fit["beta"]))
    np.testing.assert_allclose(np.asarray(off), here[0], atol=1e-5 * scale)


def test_table_of_intervals_and_paired_wins():
    from experiments.stages.ae import table_of

    frames = {"new_motion": [100, 300, 200]}
    pca = [[1.0, 2.0, 3.0]]
    values = {"pca_8": {"new_motion": pca},
              "ae_8": {"new_motion": [[0.9, 1.9, 2.9], [0.95, 1.95, 2.85]]},  # lower on every sequence and seed
              "pca_16": {"new_motion": pca},
              "ae_16": {"new_motion": [[0.5, 2.5, 3.0]]}}  # lower on one, higher on another: no win
    rows, comparisons = table_of(values, frames, [8, 16], seed=0)
    by = {(r["method"], r["dim"]): r for r in rows}
    # frame-weighted mean by hand: (1 x 100 + 2 x 300 + 3 x 200) / 600
    assert by["pca", 8]["new_motion_mm"] == pytest.approx(1300 / 600)
    assert by["ae", 8]["seeds"] == 2 and by["pca", 8]["seeds"] == 1
    lo, hi = by["pca", 8]["new_motion_ci95"]
    assert 1.0 <= lo <= 1300 / 600 <= hi <= 3.0
    win = {c["dim"]: c for c in comparisons}
    assert win[8]["win"] and win[8]["ci95"][1] < 0
    assert win[8]["difference"] == pytest.approx(((-0.1 * 600) + (-0.05 * 100 - 0.05 * 300 - 0.15 * 200)) / 1200)
    assert not win[16]["win"]


def test_a_diverging_row_is_named_and_left_out_while_the_others_train(trained, tmp_path):
    from experiments.common import train_rows
    from experiments.config import load_config

    run, config = trained
    cfg = load_config(config)
    rows = [{"name": "steady", "overrides": {"transfer": False}, "out_dir": tmp_path / "steady", "k": 0},
            # a rate that sends the codes to infinity within a few steps: a real divergence, not a mock
            {"name": "blowup", "overrides": {"transfer": False, "learning_rate": 1.0e8, "ar_learning_rate_scale": 1.0},
             "out_dir": tmp_path / "blowup", "k": 0}]
    out = train_rows(run, cfg, rows, force=True, workers=1)
    assert list(out["failed"]) == ["blowup"] and "non-finite" in out["failed"]["blowup"]
    assert (tmp_path / "steady" / "model.msgpack").exists() and not (tmp_path / "blowup" / "model.msgpack").exists()
    assert out["steady_train_s"] > 0 and out["blowup_train_s"] > 0
