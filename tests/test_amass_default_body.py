"""End to end: an AMASS SMPL+H clip (bytes gender, int frame rate, as AMASS ships DFaust_67) found by
name in an AMASS-style folder, retargeted onto the default CMU-rig body by `read_motion`, animated with
skinned as `jsoft.animate` skins (`jsoft.body.skin`; with an untrained model's soft tissue through
`jsoft.animate` itself in the slow test) and exported as glTF, checked by reading it back and by the
Khronos validator."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jsoft
from jsoft.errors import InputError
from jsoft.motion import find_clip, motion_files, read_motion
from jsoft.viz import export as E
from smpl_files import amass_smplh_arrays, write_stageii
from test_export import cached_model, validate


@pytest.fixture(scope="module")
def body():
    try:
        return jsoft.body.default()
    except InputError as err:
        pytest.skip(f"default body unavailable: {err}")


def _motion(tmp_path, body, monkeypatch):
    """theta, trans at 60 fps on the default body from an AMASS-style folder with SMPL+H and SMPL-X files."""
    sub = tmp_path / "DFaust_67" / "50004"
    sub.mkdir(parents=True)
    np.savez(sub / "50004_jiggle_on_toes_poses.npz", **amass_smplh_arrays(t=30, rate=np.int64(60)))
    np.savez(sub / "shape.npz", betas=np.zeros(16), gender=np.array(b"female"))
    write_stageii(sub, "50004_hips")  # an SMPL-X sequence in the same folder (and its female_stagei.npz)
    assert [p.name for p in motion_files(tmp_path)] == ["50004_hips_stageii.npz", "50004_jiggle_on_toes_poses.npz"]
    monkeypatch.setenv("JSOFT_MOCAP", str(tmp_path))
    path = find_clip("50004_jiggle_on_toes_poses")  # a clip name, as the configs and the viewer use
    theta, trans = read_motion(path, body)  # 60 fps already: no resampling
    assert theta.shape == (30, body.num_joints, 3) and trans.shape == (30, 3)
    assert np.all(np.isfinite(theta)) and np.all(np.isfinite(trans))
    theta_x, _ = read_motion(find_clip("50004_hips_stageii"), body)  # SMPL-X at 120 fps -> 60 fps
    assert theta_x.shape == (6, body.num_joints, 3)
    return theta, trans


def _export_and_validate(tmp_path, body, verts):
    assert verts.shape == (30, body.num_vertices, 3) and np.all(np.isfinite(verts))
    assert np.percentile(verts[..., 1].min(axis=1), 5) > -0.05  # standing on the floor, Y up
    assert np.ptp(verts[..., 1], axis=1).min() > 1.2  # a standing human's height, every frame

    glb = E.write_glb(tmp_path / "amass.glb", verts, np.asarray(body.faces), fps=60.0)
    frames, faces, fps = E.glb_frames(glb)
    np.testing.assert_allclose(frames, verts, atol=1e-5)
    assert fps == 60.0 and np.array_equal(faces, np.asarray(body.faces))
    report = validate(glb)
    assert report["issues"]["numErrors"] == 0, report["issues"]["messages"]
    assert report["info"]["animationCount"] == 1


def test_amass_clip_plays_on_the_default_body(tmp_path, body, monkeypatch):
    theta, trans = _motion(tmp_path, body, monkeypatch)
    beta = jnp.zeros(body.num_betas, jnp.float32)
    verts = np.asarray(jax.jit(lambda th, tr: jsoft.body.skin(body, beta, th, tr))(jnp.asarray(theta), jnp.asarray(trans)))
    _export_and_validate(tmp_path, body, verts)


@pytest.mark.slow
def test_amass_clip_animated_with_soft_tissue(tmp_path, body, monkeypatch):
    theta, trans = _motion(tmp_path, body, monkeypatch)
    params, _ = cached_model("default")  # an untrained model from the real init functions (~40 s to build)
    beta = jnp.zeros(body.num_betas, jnp.float32)
    verts = np.asarray(jax.jit(lambda p, th, tr: jsoft.animate(p, body, beta, th, tr, 60.0))(
        params, jnp.asarray(theta), jnp.asarray(trans)))
    _export_and_validate(tmp_path, body, verts)
