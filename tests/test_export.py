"""Exports: OBJ / PLY / PC2 / glTF writers and readers, the glTF validator, and the `export` stage.

`make_model` (also used by test_demo.py) builds an UNTRAINED model through the real init functions of
the three networks on small synthetic data, so the tests run the real code path before any training
stage has produced a model.msgpack.
"""
from __future__ import annotations

import functools
import json
import os
import shutil
import subprocess
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jsoft
from experiments.run import main
from jsoft.body.toy import toy_body
from jsoft.errors import InputError
from jsoft.viz import export as E

ROOT = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------------------------
# test models and run folders

def make_model(body, *, seed: int = 0, pose_latent: int = 4, pose_hidden: int = 32, mesh_pcs: int = 16,
               soft_latent: int = 4, soft_hidden: int = 16, reg_hidden: int = 32, poses: int = 48, motions=None):
    """(params, meta) of an untrained model for `body`, from the real `init` of each network.

    Synthetic data: random poses for the pose AE, smooth random offsets (combinations of the shape
    directions) for the soft-tissue AE, and for the regressor's normalisation statistics `motions`
    [(theta (T, K, 3), trans (T, 3)) at 60 fps] or short synthetic walks (`synthetic_motion`).
    """
    from jsoft.models import pose_ae, regressor, soft_ae

    rng = np.random.default_rng(seed)
    k_pose, k_soft, k_reg = jax.random.split(jax.random.PRNGKey(seed), 3)
    k = body.num_joints
    theta_samples = (0.3 * rng.normal(size=(poses, k, 3))).astype(np.float32)
    pose_cfg = pose_ae.PoseAEConfig(latent=pose_latent, hidden=pose_hidden, residual_units=1, mesh_pcs=mesh_pcs)
    pose_params = pose_ae.init(k_pose, pose_cfg, body, theta_samples)

    width = 2 * soft_latent
    sd = np.asarray(body.shapedirs)  # (V, 3, B)
    coef = rng.normal(size=(2 * width + 4, sd.shape[-1])) * 0.3
    offsets = np.einsum("vcb,nb->nvc", sd, coef) + 0.002 * rng.normal(size=(len(coef),) + sd.shape[:2])
    soft_params = soft_ae.init(k_soft, soft_ae.SoftAEConfig(latent=soft_latent, hidden=soft_hidden, units=1),
                               jnp.asarray(offsets, jnp.float32))

    if motions is None:
        motions = [synthetic_motion(k, 48, 60.0, seed + s) for s in range(3)]
    t_len = min(len(m[0]) for m in motions)
    n_seq = len(motions)
    theta_seq = np.stack([m[0][:t_len] for m in motions]).astype(np.float32)
    trans_seq = np.stack([m[1][:t_len] for m in motions]).astype(np.float32)
    gamma = jax.jit(jsoft.descriptor, static_argnums=3)({"pose_ae": pose_params}, jnp.asarray(theta_seq),
                                                        jnp.asarray(trans_seq), 60.0)
    beta = jnp.asarray(rng.normal(size=(n_seq, body.num_betas)), jnp.float32)
    seq_offsets = np.einsum("vcb,nb->nvc", sd, rng.normal(size=(n_seq * t_len, sd.shape[-1])) * 0.3)
    z = soft_ae.encode(soft_params, jnp.asarray(seq_offsets, jnp.float32)).reshape(n_seq, t_len, -1)
    reg_params = regressor.init(k_reg, regressor.RegressorConfig(hidden=reg_hidden), gamma, beta, z)
    params = {"pose_ae": pose_params, "regressor": reg_params, "soft_ae": soft_params}
    meta = {"fps": 60.0, "trained": False, "note": "untrained test model (real init functions, synthetic data)"}
    return params, meta


@functools.lru_cache(maxsize=4)
def cached_model(body_name: str = "toy", **model_kwargs):
    """`make_model` of the toy or the default body, built once per test session (the real init
    functions run eagerly and compile op by op: seconds each time)."""
    body = toy_body() if body_name == "toy" else jsoft.body.default()
    return make_model(body, **model_kwargs)


def write_run(folder: Path, body_name: str = "toy", *, body_file: bool = True, **model_kwargs) -> Path:
    """A run folder with config.yaml and model.msgpack for the toy or the default body."""
    body = toy_body() if body_name == "toy" else jsoft.body.default()
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    params, meta = cached_model(body_name, **model_kwargs)
    jsoft.save(folder / "model.msgpack", params, meta)
    if body_file:
        jsoft.body.save(body, folder / "body.npz")
        (folder / "config.yaml").write_text(f"name: test\nseed: 0\nbody: {folder / 'body.npz'}\n")
    else:
        (folder / "config.yaml").write_text("name: test\nseed: 0\nbody: default\n")
    return folder


def synthetic_motion(num_joints: int, frames: int, fps: float, seed: int):
    """(theta (T, K, 3), trans (T, 3)): every joint swaying at about 1.2 Hz, the root walking along +Z."""
    rng = np.random.default_rng(seed)
    time = np.arange(frames) / fps
    amp = 0.3 * rng.uniform(0.5, 1.0, size=(1, num_joints, 3))
    theta = (amp * np.sin(2 * np.pi * 1.2 * time[:, None, None] + rng.uniform(0, 6, size=amp.shape))).astype(np.float32)
    theta[:, 0] *= 0.2
    trans = np.stack([0.02 * np.sin(2 * np.pi * time), 0.03 * np.abs(np.sin(2 * np.pi * 1.2 * time)), 1.0 * time], 1)
    return theta, trans.astype(np.float32)


def write_clip(path: Path, body, frames: int = 90, fps: float = 60.0, seed: int = 1) -> Path:
    """A retargeted motion .npz (theta, trans, fps) for `body` (`synthetic_motion`)."""
    theta, trans = synthetic_motion(body.num_joints, frames, fps, seed)
    np.savez(path, theta=theta, trans=trans, fps=np.float32(fps))
    return Path(path)


@pytest.fixture(scope="module")
def toy():
    return toy_body()


@pytest.fixture(scope="module")
def sequence(toy):
    rng = np.random.default_rng(0)
    v0 = np.asarray(toy.template)
    frames = v0[None] + 0.01 * np.cumsum(rng.normal(size=(7,) + v0.shape), 0)
    return frames.astype(np.float32), np.asarray(toy.faces)


# ---------------------------------------------------------------------------------------------
# formats

def test_pc2_header_layout_and_round_trip(tmp_path, sequence):
    verts, _ = sequence
    path = E.write_pc2(tmp_path / "a.pc2", verts, start_frame=1.0, sample_rate=1.0)
    raw = path.read_bytes()
    assert raw[:12] == b"POINTCACHE2\0"
    version, points, start, rate, samples = np.frombuffer(raw[12:32], "<i4,<i4,<f4,<f4,<i4")[0]
    assert (version, points, start, rate, samples) == (1, verts.shape[1], 1.0, 1.0, len(verts))
    assert len(raw) == 32 + verts.size * 4
    back, header = E.read_pc2(path)
    np.testing.assert_array_equal(back, verts)  # float32 in, float32 out: exact
    assert header["samples"] == len(verts) and header["points"] == verts.shape[1]


def test_pc2_reader_rejects_bad_files(tmp_path, sequence):
    verts, _ = sequence
    good = E.pc2_bytes(verts)
    (tmp_path / "short.pc2").write_bytes(good[:-4])
    (tmp_path / "magic.pc2").write_bytes(b"POINTCACHE3\0" + good[12:])
    for name in ("short.pc2", "magic.pc2"):
        with pytest.raises(InputError, match=name):
            E.read_pc2(tmp_path / name)


def test_obj_round_trip_within_float32_and_opens_in_trimesh(tmp_path, sequence):
    import trimesh

    verts, faces = sequence
    path = E.write_obj(tmp_path / "rest.obj", verts[0], faces)
    v, f = E.read_obj(path)
    np.testing.assert_array_equal(v, verts[0])  # 9 significant digits round-trip float32 exactly
    np.testing.assert_array_equal(f, faces)
    mesh = trimesh.load(path, process=False, maintain_order=True)
    np.testing.assert_allclose(mesh.vertices, verts[0], rtol=0, atol=1e-7)
    np.testing.assert_array_equal(mesh.faces, faces)


def test_read_obj_quads_negative_indices_and_errors(tmp_path):
    (tmp_path / "q.obj").write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nf -4/1 -3/1 -2/1 -1/1\n")
    v, f = E.read_obj(tmp_path / "q.obj")
    assert v.shape == (4, 3) and f.tolist() == [[0, 1, 2], [0, 2, 3]]
    (tmp_path / "bad.obj").write_text("v 0 0 0\nf 1 2 3\n")
    with pytest.raises(InputError, match="bad.obj"):
        E.read_obj(tmp_path / "bad.obj")


def test_ply_colours_round_trip_and_open_in_trimesh(tmp_path, sequence):
    import trimesh

    verts, faces = sequence
    offsets = verts - verts[0]
    colours = E.offset_colors(offsets, E.robust_max(offsets))
    paths = E.write_sequence(tmp_path / "ply", verts, faces, colours)
    assert [p.name for p in paths[:2]] == ["frame_00000.ply", "frame_00001.ply"]
    v, f, c = E.read_ply(paths[3])
    np.testing.assert_array_equal(v, verts[3])
    np.testing.assert_array_equal(f, faces)
    np.testing.assert_array_equal(c, colours[3])
    mesh = trimesh.load(paths[3], process=False)
    np.testing.assert_array_equal(np.asarray(mesh.vertices, np.float32), verts[3])
    np.testing.assert_array_equal(mesh.visual.vertex_colors[:, :3], colours[3])
    assert np.all(colours[0] == E.colormap(0.0, 0.0, 1.0))  # frame 0 has no offset: the colour of 0


def test_colormap_ends_and_monotone_brightness():
    c = E.colormap(np.linspace(0, 1, 11), 0.0, 1.0)
    assert c.dtype == np.uint8 and c.shape == (11, 3)
    assert tuple(c[0]) == (68, 1, 84) and tuple(c[-1]) == (253, 231, 37)  # viridis ends
    assert np.all(np.diff(c.astype(int).sum(1)[3:]) > 0)
    np.testing.assert_array_equal(E.colormap([-5.0, 5.0], 0.0, 1.0), c[[0, -1]])  # clipped


@pytest.mark.parametrize("max_targets", [E.MAX_TARGETS, 2])
def test_glb_structure_and_playback(tmp_path, sequence, max_targets):
    verts, faces = sequence
    path = E.write_glb(tmp_path / "a.glb", verts, faces, fps=60.0, max_targets=max_targets)
    raw = path.read_bytes()
    assert raw[:4] == b"glTF" and int.from_bytes(raw[8:12], "little") == len(raw) and len(raw) % 4 == 0
    gltf, binary = E.read_glb(path)
    assert gltf["asset"]["version"] == "2.0"
    assert gltf["buffers"][0]["byteLength"] == len(binary) and len(binary) % 4 == 0
    for view in gltf["bufferViews"]:
        assert view["byteOffset"] % 4 == 0 and view["byteOffset"] + view["byteLength"] <= len(binary)
    for acc in gltf["accessors"]:
        if "min" in acc:  # min / max are the data's own, exactly
            data = E._accessor(gltf, binary, gltf["accessors"].index(acc))
            data = data.reshape(acc["count"], -1)
            assert acc["min"] == data.min(0).tolist() and acc["max"] == data.max(0).tolist()
    anim = gltf["animations"][0]
    inputs = [E._accessor(gltf, binary, s["input"]) for s in anim["samplers"] if s["interpolation"] == "LINEAR"]
    times = np.unique(np.concatenate(inputs))
    np.testing.assert_allclose(times, np.arange(len(verts)) / 60.0, rtol=1e-6)
    chunks = len(gltf["nodes"])
    assert chunks == (1 if max_targets >= len(verts) - 1 else int(np.ceil((len(verts) - 1) / max_targets)))
    frames, f, fps = E.glb_frames(path)
    assert fps == 60.0 and np.array_equal(f, faces)
    np.testing.assert_allclose(frames, verts, rtol=0, atol=1e-6)


def test_glb_single_frame_and_bad_input(tmp_path, sequence):
    verts, faces = sequence
    E.write_glb(tmp_path / "one.glb", verts[:1], faces)
    gltf, _ = E.read_glb(tmp_path / "one.glb")
    assert "animations" not in gltf and len(gltf["nodes"]) == 1
    with pytest.raises(InputError):
        E.glb_bytes(verts, faces + 10_000)
    with pytest.raises(InputError):
        E.glb_bytes(verts[..., :2], faces)
    bad = verts.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(InputError, match="NaN"):
        E.glb_bytes(bad, faces)


def test_writes_are_atomic_no_temp_files_left(tmp_path, sequence):
    verts, faces = sequence
    E.write_pc2(tmp_path / "a.pc2", verts)
    E.write_glb(tmp_path / "a.glb", verts, faces)
    E.write_obj(tmp_path / "a.obj", verts[0], faces)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.glb", "a.obj", "a.pc2"]


# ---------------------------------------------------------------------------------------------
# the Khronos glTF validator

VALIDATOR = "2.0.0-dev.3.10"  # the npm package's version these tests were written against
VALIDATE_JS = """
const fs = require("fs");
const validator = require("gltf-validator");
const file = process.argv[2];
validator.validateBytes(new Uint8Array(fs.readFileSync(file)), {uri: file, maxIssues: 100})
  .then((report) => console.log(JSON.stringify(report)))
  .catch((error) => { console.error(String(error)); process.exit(3); });
"""


def gltf_validator() -> Path:
    """A folder with the npm package gltf-validator installed (cached; skips without node / npm)."""
    node, npm = shutil.which("node"), shutil.which("npm")
    if not node or not npm:
        pytest.skip("node and npm are needed for the glTF validator: apt-get install -y nodejs npm")
    cache = Path(os.environ.get("JSOFT_CACHE", Path.home() / ".cache" / "jsoft")) / "gltf-validator"
    if not (cache / "node_modules" / "gltf-validator").is_dir():
        cache.mkdir(parents=True, exist_ok=True)
        cmd = [npm, "install", "--no-audit", "--no-fund", "--prefix", str(cache), f"gltf-validator@{VALIDATOR}"]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
        if r.returncode != 0:
            pytest.skip(f"npm install gltf-validator failed: {r.stderr.strip()[-300:]}")
    (cache / "validate.js").write_text(VALIDATE_JS)
    return cache


def validate(path: Path) -> dict:
    folder = gltf_validator()
    r = subprocess.run(["node", str(folder / "validate.js"), str(path)], capture_output=True, text=True,
                       timeout=120, cwd=folder)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


@pytest.mark.parametrize("max_targets", [E.MAX_TARGETS, 3])
def test_khronos_validator_reports_no_issues(tmp_path, sequence, max_targets):
    verts, faces = sequence
    path = E.write_glb(tmp_path / "a.glb", verts, faces, fps=60.0, max_targets=max_targets)
    report = validate(path)
    issues = report["issues"]
    assert issues["numErrors"] == 0, issues["messages"]
    assert issues["numWarnings"] == 0, issues["messages"]
    assert report["info"]["animationCount"] == 1 and report["info"]["hasMorphTargets"]


# ---------------------------------------------------------------------------------------------
# the export stage

def test_export_stage_writes_all_formats(tmp_path, toy):
    run = write_run(tmp_path / "run")
    clip = write_clip(tmp_path / "walk.npz", toy, frames=40, fps=30.0)  # resampled to 60 fps on the way
    out = tmp_path / "out"
    rc = main(["export", "--run", str(run), "--motion", str(clip), "--beta", "0.5,-1", "--out", str(out),
               "--frames", "50"])
    assert rc == 0
    info = json.loads((out / "export.json").read_text())
    assert info["fps"] == 60.0 and info["frames"] == 50 and info["beta"][:2] == [0.5, -1.0]
    pc2, header = E.read_pc2(out / "walk.pc2")
    assert pc2.shape == (50, toy.num_vertices, 3) and header["sample_rate"] == 1.0
    rest, faces = E.read_obj(out / "walk_rest.obj")
    np.testing.assert_array_equal(faces, np.asarray(toy.faces))
    assert rest.shape == (toy.num_vertices, 3)
    plys = sorted((out / "walk_ply").glob("*.ply"))
    assert len(plys) == 50
    v, _, c = E.read_ply(plys[10])
    np.testing.assert_array_equal(v, pc2[10])
    assert c is not None
    frames, _, _ = E.glb_frames(out / "walk.glb")
    np.testing.assert_allclose(frames, pc2, atol=1e-5)
    # The same numbers as the public API: animate the model on the same motion.
    params, _ = jsoft.load(run / "model.msgpack")
    from jsoft.motion import read_motion

    theta, trans = read_motion(clip, toy)
    beta = np.zeros(toy.num_betas, np.float32)
    beta[:2] = [0.5, -1.0]
    animate = jax.jit(lambda p, b, th, tr: jsoft.animate(p, toy, b, th, tr, 60.0))
    ref = np.asarray(animate(params, jnp.asarray(beta), jnp.asarray(theta[:50]), jnp.asarray(trans[:50])))
    np.testing.assert_allclose(pc2, ref, atol=1e-5)


def test_export_stage_errors_are_one_line(tmp_path, toy, capsys):
    run = write_run(tmp_path / "run")
    out = str(tmp_path / "o")
    assert main(["export", "--run", str(run), "--motion", str(tmp_path / "missing.bvh"), "--out", out]) == 2
    assert "missing.bvh" in capsys.readouterr().err
    clip = write_clip(tmp_path / "c.npz", toy, frames=5)
    assert main(["export", "--run", str(run), "--motion", str(clip), "--beta", "1,x", "--out", out]) == 2
    assert "--beta" in capsys.readouterr().err
    assert main(["export", "--run", str(tmp_path / "nothing"), "--motion", str(clip), "--out", out]) == 2
    assert "model.msgpack" in capsys.readouterr().err
