"""ae -> pose -> regress on a small run folder, and the trained model reloaded in a fresh process."""
import json
import subprocess
import sys

import numpy as np
import pytest

from experiments.run import main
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
    assert np.isfinite(metrics["regress"]["held_out"]["offsets_mm"])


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
