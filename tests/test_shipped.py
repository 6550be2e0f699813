"""The model shipped in the package (jsoft.pretrained) and its float16-with-scales storage."""
import jax
import numpy as np
import yaml

import jsoft
from jsoft import api
from jsoft.shipped import INFERENCE_KEYS, pack, unpack, write


def test_storage_keeps_each_column_to_float16_precision_of_its_own_scale():
    rng = np.random.default_rng(0)
    w = rng.normal(size=(101, 300)).astype(np.float32)
    w[:, :10] *= 1e-5  # decoder columns of vertices that barely move: float16 alone would make them subnormal
    tree = {"big": w, "bias": rng.normal(size=(300,)).astype(np.float32), "steps": np.int32(7)}
    back = unpack(pack(tree))
    col = np.abs(w).max(axis=0)
    assert np.all(np.abs(back["big"] - w) <= col * 2.0 ** -11 + 1e-30)
    assert np.abs(back["big"][:, :10] - w[:, :10]).max() <= 1e-5 * 2.0 ** -10 * np.abs(w[:, :10] / 1e-5).max()
    np.testing.assert_array_equal(back["bias"], tree["bias"])  # small leaves stay float32
    assert back["steps"] == 7


def test_written_model_loads_back_with_its_provenance(tmp_path):
    from jsoft.bench.model import TINY, build_model

    body = jsoft.body.default()
    params = build_model(body, TINY)
    run = tmp_path / "run"
    run.mkdir()
    api.save(run / "model.msgpack", params, {"fps": 60.0})
    (run / "config.yaml").write_text(yaml.safe_dump({"name": "run", "body": "default"}))
    meta = write(run, tmp_path / "shipped.msgpack")
    got, meta2 = jsoft.pretrained(tmp_path / "shipped.msgpack")
    assert meta2["provenance"]["config"]["body"] == "default" and meta2["storage"] == meta["storage"]
    # Only what inference reads is kept; everything kept comes back to float16 precision.
    assert set(got) == set(params) and all(set(got[n]) == set(INFERENCE_KEYS[n]) for n in INFERENCE_KEYS)
    kept = {n: {k: part[k] for k in INFERENCE_KEYS[n]} if n in INFERENCE_KEYS else part for n, part in params.items()}
    for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(kept)):
        a, b = np.asarray(a), np.asarray(b)
        assert a.shape == b.shape and a.dtype == b.dtype and np.abs(a - b).max() <= 1e-3 * max(np.abs(b).max(), 1e-12)
    st = meta["storage"]
    assert st["max_offset_mm"] > 1.0 and 0.0 <= st["max_offset_error_mm"] < 2e-3 * st["max_offset_mm"]


def test_a_model_file_that_is_not_a_shipped_one_is_refused(tmp_path):
    from jsoft.errors import InputError
    import pytest

    api.save(tmp_path / "m.msgpack", {"regressor": {}, "soft_ae": {}})
    with pytest.raises(InputError, match="not a pretrained-model file"):
        jsoft.pretrained(tmp_path / "m.msgpack")


def test_the_shipped_model_puts_soft_tissue_on_the_default_body():
    from jsoft import motion

    params, meta = jsoft.pretrained()
    body = jsoft.body.default()
    assert api.num_vertices(params) == body.num_vertices and meta["fps"] == api.MODEL_FPS
    prov = meta["provenance"]
    assert prov["config"]["body"] == "default" and prov["data"]["engine"] in ("membrane", "volume")
    assert meta["storage"]["max_offset_error_mm"] < 0.01 * meta["storage"]["max_offset_mm"]
    # A heavy body running: the model moves the flesh by millimetres, and the heavy body more than a thin one.
    theta, trans = motion.read_motion(motion.find_clip("09_10"), body, None, 60.0, 240)
    speed = {}
    for b1 in (-2.0, 0.5):
        beta = np.zeros(body.num_betas, np.float32)
        beta[1] = b1
        off = np.asarray(jax.jit(api.apply)(params, api.descriptor(params, theta, trans, 60.0), beta))
        assert np.all(np.isfinite(off))
        speed[b1] = 1e3 * 60.0 * np.linalg.norm(np.diff(off, axis=0), axis=-1).mean()
    assert speed[-2.0] > speed[0.5] > 1.0, speed


def test_export_without_a_run_uses_the_shipped_model(tmp_path):
    import json

    from experiments.run import main

    assert main(["export", "--motion", "02_01", "--out", str(tmp_path), "--frames", "6", "--formats", "pc2"]) == 0
    record = json.loads((tmp_path / "export.json").read_text())
    assert record["model_meta"]["format"] == "jsoft-pretrained-1"
