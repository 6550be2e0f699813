"""ONNX export of the streaming frame: onnxruntime against jsoft.stream_step on a shipped clip, metadata,
refusals. Skipped with the reason when onnx / onnxruntime are not installed (`pip install .[export]`)."""
from __future__ import annotations

import json

import jax
import numpy as np
import pytest

onnx = pytest.importorskip("onnx", reason="onnx not installed (pip install .[export])")
ort = pytest.importorskip("onnxruntime", reason="onnxruntime not installed (pip install .[export])")

import jsoft  # noqa: E402
import jsoft.export  # noqa: E402
from jsoft.errors import InputError  # noqa: E402
from jsoft.export import graph  # noqa: E402

FRAMES = 600


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """The shipped trained default model (jsoft.pretrained) on the default body, its .onnx / .json, and
    600 frames of 01_01."""
    from jsoft import motion

    body = jsoft.body.default()
    params, _ = jsoft.pretrained()
    path = tmp_path_factory.mktemp("onnx") / "soft.onnx"
    jsoft.export.onnx(params, path, body=body)
    theta, trans = motion.read_motion(motion.find_clip("01_01"), body, None, 60.0, FRAMES)
    return params, body, path, theta, trans


def test_onnx_matches_stream_step_on_a_clip(exported):
    params, body, path, theta, trans = exported
    assert len(theta) == FRAMES
    meta = json.loads(path.with_suffix(".json").read_text())
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    beta = np.zeros(meta["num_betas"], np.float32)
    beta[:2] = [0.5, -1.0]  # the shipped model reads the first 2 shape parameters
    step = jax.jit(jsoft.stream_step)
    carry = jsoft.stream_init(params)
    feeds = {c["input"]: np.zeros(i["shape"], i["dtype"]) for c, i in zip(meta["carry"], meta["inputs"][3:])}
    names = [o.name for o in sess.get_outputs()]
    err = []
    for t in range(FRAMES):
        carry, off = step(params, carry, theta[t], trans[t], beta)
        out = dict(zip(names, sess.run(None, {"theta": theta[t], "trans": trans[t], "beta": beta, **feeds})))
        feeds = {c["input"]: out[c["output"]] for c in meta["carry"]}
        err.append(1e3 * float(np.abs(out["offsets"] - np.asarray(off)).max()))
    err = np.asarray(err)
    # float32 floor: jitted and eager JAX differ by up to 2e-4 mm here (the pose derivatives multiply the
    # encoder's rounding by 60 and 3600), median 5e-5 mm (docs/export.md).
    assert np.median(err) < 1e-4, f"median {np.median(err):.2e} mm"
    assert err.max() < 1e-3, f"max {err.max():.2e} mm"
    assert 1e3 * np.abs(np.asarray(off)).max() > 0.1  # the offsets compared are not all zero


def test_onnx_file_and_metadata(exported):
    params, body, path, _, _ = exported
    model = onnx.load(str(path))
    onnx.checker.check_model(model, full_check=True)
    assert model.opset_import[0].version == graph.OPSET
    assert not [i for i in model.graph.input if i.name.startswith("w_")]  # weights are initializers, inside
    meta = json.loads(path.with_suffix(".json").read_text())
    assert [i["name"] for i in meta["inputs"][:3]] == ["theta", "trans", "beta"]
    assert meta["inputs"][0]["shape"] == [body.num_joints, 3] and meta["joint_names"] == list(body.joint_names)
    assert meta["outputs"][-1] == {"name": "offsets", "shape": [body.num_vertices, 3], "dtype": "float32"}
    assert meta["fps"] == 60.0 and meta["opset"] == graph.OPSET and "metres" in meta["units"]["offsets"]
    assert {o.name for o in model.graph.output} == {o["name"] for o in meta["outputs"]}


def test_onnx_refuses_what_it_cannot_express(tmp_path):
    from test_export import cached_model

    params, _ = cached_model("toy")
    for broken, word in (({k: v for k, v in params.items() if k != "pose_ae"}, "pose_ae"),
                         ({k: v for k, v in params.items() if k != "regressor"}, "regressor")):
        with pytest.raises(InputError, match=word) as info:
            jsoft.export.onnx(broken, tmp_path / "m.onnx")
        assert "\n" not in str(info.value)
    assert list(tmp_path.iterdir()) == []  # nothing half-written


def test_graph_translates_the_primitives_it_meets():
    """atan2 in all quadrants and at the origin, a batched dot, select: against JAX."""
    import jax.numpy as jnp

    def fn(y, x, a, b):
        return (jnp.arctan2(y, x), jnp.einsum("nij,njk->nik", a, b), jnp.where(y > 0, jnp.expm1(x), jnp.tanh(y)))

    y = np.array([1.0, -1.0, 1.0, -1.0, 0.0, 0.0, 2.0, -3.0], np.float32)
    x = np.array([1.0, 1.0, -1.0, -1.0, 0.0, -1.0, 0.0, 0.0], np.float32)
    a, b = np.random.default_rng(0).normal(size=(2, 4, 3, 3)).astype(np.float32)
    model = graph.to_graph(fn, [y, x, a, b], ["y", "x", "a", "b"], ["o0", "o1", "o2"])
    got = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"]).run(
        None, {"y": y, "x": x, "a": a, "b": b})
    for g, w in zip(got, fn(y, x, a, b)):
        np.testing.assert_allclose(g, np.asarray(w), atol=1e-5)


def test_export_stage_writes_onnx(tmp_path):
    from test_export import write_clip, write_run

    from experiments.run import main
    from jsoft.body.toy import toy_body

    run = write_run(tmp_path / "run")
    clip = write_clip(tmp_path / "walk.npz", toy_body(), frames=8)
    out = tmp_path / "out"
    assert main(["export", "--run", str(run), "--motion", str(clip), "--out", str(out), "--formats", "onnx"]) == 0
    files = json.loads((out / "export.json").read_text())["files"]
    assert set(files) == {"onnx"}
    meta = json.loads((out / files["onnx"]["metadata"]).read_text())
    assert meta["joint_names"] == list(toy_body().joint_names)
    onnx.checker.check_model(onnx.load(str(out / files["onnx"]["file"])))
