"""USD export: the animated mesh read back with pxr, stage metadata, USD's validators (UsdValidation, which replaced UsdUtils.ComplianceChecker), the stage
option. Skipped with the reason when usd-core is not installed (`pip install .[export]`)."""
from __future__ import annotations

import json

import numpy as np
import pytest

pxr = pytest.importorskip("pxr", reason="usd-core not installed (pip install .[export])")
from pxr import Usd, UsdGeom  # noqa: E402

import jsoft.export  # noqa: E402
from experiments.run import main  # noqa: E402
from jsoft.errors import InputError  # noqa: E402
from jsoft.export.to_usd import validate  # noqa: E402
from jsoft.viz import export as E  # noqa: E402


@pytest.fixture(scope="module")
def animation():
    from jsoft.body.toy import toy_body

    body = toy_body()
    rng = np.random.default_rng(0)
    verts = np.asarray(body.template)[None] + 0.01 * np.cumsum(rng.normal(size=(6, body.num_vertices, 3)), 0)
    offsets = 0.004 * rng.normal(size=verts.shape)
    return verts.astype(np.float32), np.asarray(body.faces), offsets.astype(np.float32)


@pytest.mark.parametrize("suffix", [".usdc", ".usda"])
def test_usd_round_trip_and_compliance(tmp_path, animation, suffix):
    verts, faces, offsets = animation
    path = jsoft.export.usd(tmp_path / f"body{suffix}", verts, faces, offsets, fps=60.0)
    stage = Usd.Stage.Open(str(path))
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0 and UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    assert stage.GetTimeCodesPerSecond() == 60.0 and stage.GetFramesPerSecond() == 60.0
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0, len(verts) - 1)
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Body/Mesh"))
    assert stage.GetDefaultPrim().GetPath() == "/Body"
    np.testing.assert_array_equal(np.asarray(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3), faces)
    assert mesh.GetPointsAttr().GetTimeSamples() == list(range(len(verts)))
    normals = E.vertex_normals(verts, faces)
    soft = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("softOffsetMm")
    assert soft.GetInterpolation() == UsdGeom.Tokens.vertex and mesh.GetNormalsInterpolation() == UsdGeom.Tokens.vertex
    for t in range(len(verts)):
        np.testing.assert_array_equal(np.asarray(mesh.GetPointsAttr().Get(t)), verts[t])  # float32 both ways: exact
        np.testing.assert_allclose(np.asarray(mesh.GetNormalsAttr().Get(t)), normals[t], atol=1e-6)
        np.testing.assert_allclose(np.asarray(soft.Get(t)), 1e3 * np.linalg.norm(offsets[t], axis=-1), rtol=1e-6)
    assert validate(path) == []


def test_validator_finds_errors(tmp_path):
    """The check above can fail: a stage without upAxis and metersPerUnit is reported."""
    bare = Usd.Stage.CreateNew(str(tmp_path / "bare.usda"))
    UsdGeom.Mesh.Define(bare, "/M")
    bare.Save()
    assert validate(tmp_path / "bare.usda")


def test_usd_bad_input_leaves_nothing(tmp_path, animation):
    verts, faces, offsets = animation
    with pytest.raises(InputError, match="suffix"):
        jsoft.export.usd(tmp_path / "body.obj", verts, faces, offsets)
    with pytest.raises(InputError, match="offsets"):
        jsoft.export.usd(tmp_path / "body.usdc", verts, faces, offsets[:, :-1])
    with pytest.raises(InputError, match="NaN"):
        jsoft.export.usd(tmp_path / "body.usdc", verts * np.nan, faces, offsets)
    (tmp_path / "file").write_text("")
    with pytest.raises(OSError):  # a folder that is a file: as every other export (jsoft.files.write_bytes)
        jsoft.export.usd(tmp_path / "file" / "body.usdc", verts, faces, offsets)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_export_stage_writes_usd(tmp_path):
    from test_export import write_clip, write_run

    from jsoft.body.toy import toy_body

    run = write_run(tmp_path / "run")
    clip = write_clip(tmp_path / "walk.npz", toy_body(), frames=12)
    out = tmp_path / "out"
    assert main(["export", "--run", str(run), "--motion", str(clip), "--out", str(out), "--formats", "usd"]) == 0
    info = json.loads((out / "export.json").read_text())
    stage = Usd.Stage.Open(str(out / info["files"]["usd"]["file"]))
    pts = np.asarray(UsdGeom.Mesh(stage.GetPrimAtPath("/Body/Mesh")).GetPointsAttr().Get(0))
    assert pts.shape == (toy_body().num_vertices, 3) and stage.GetEndTimeCode() == 11
