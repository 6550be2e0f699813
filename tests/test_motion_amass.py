"""AMASS sequences in the real layouts: SMPL+H G `*_poses.npz` (str or bytes gender, float or int rate),
moshpp SMPL-X G `*_stageii.npz` (object keys, split pose keys) beside `*_stagei.npz`, the frame-rate
override and corrections, model families and bodies, folders with shape-only and damaged files."""
import jax
import numpy as np
import pytest

import jsoft.body as jb
from jsoft.body.toy import toy_body
from jsoft.errors import InputError
from jsoft.motion import (
    FAMILY_JOINTS,
    PELVIS_APPROX,
    amass_files,
    load_amass,
    load_amass_folder,
    load_for_body,
    to_family,
    to_smpl24,
    z_up_to_y_up,
)
from jsoft.motion._batch import aa_to_matrix
from jsoft.motion.amass import Z_UP_TO_Y_UP
from smpl_files import amass_smplh_arrays, family_model, write_npz_with_objects, write_stageii


def _sequence(rng, t=12, width=156):
    poses = rng.normal(scale=0.3, size=(t, width))
    trans = np.stack([np.linspace(0, 1, t), np.linspace(0, -0.5, t), 0.9 + 0.01 * rng.normal(size=t)], 1)
    return poses, trans


def _write(path, rng, variant):
    """Two layouts seen in AMASS releases: SMPL+H G (str gender, float mocap_framerate) and the
    dmpl / DFaust / SMPL-X style (bytes gender, int rate, or the mocap_frame_rate key)."""
    poses, trans = _sequence(rng)
    common = dict(poses=poses, trans=trans, betas=rng.normal(size=16), dmpls=np.zeros((len(poses), 8)))
    if variant == "str_float":
        np.savez(path, gender=np.array("female"), mocap_framerate=np.array(120.0), **common)
    elif variant == "bytes_int":
        np.savez(path, gender=np.array(b"male"), mocap_framerate=np.array(60), **common)
    elif variant == "frame_rate_key":
        np.savez(path, gender=np.array("neutral"), mocap_frame_rate=np.array(59.94), **common)
    return poses, trans


@pytest.mark.parametrize("variant, gender, fps", [("str_float", "female", 120.0), ("bytes_int", "male", 60.0),
                                                   ("frame_rate_key", "neutral", 59.94)])
def test_key_variants(tmp_path, variant, gender, fps):
    rng = np.random.default_rng(0)
    path = tmp_path / "seq_poses.npz"
    poses, trans = _write(path, rng, variant)
    seq = load_amass(path, pelvis=(0.0, 0.0, 0.0), z_up=False)
    assert seq.gender == gender and seq.fps == pytest.approx(fps) and isinstance(seq.fps, float)
    assert seq.family == "smplh" and seq.meta["surface_model_type"] == "smplh"
    assert seq.theta.shape == (12, 52, 3) and seq.trans.shape == (12, 3) and seq.betas.shape == (16,)
    np.testing.assert_allclose(seq.theta.reshape(12, -1), poses, atol=1e-6)
    np.testing.assert_allclose(seq.trans, trans, atol=1e-6)
    assert seq.dmpls.shape == (12, 8) and seq.meta["dmpls"] == 8
    assert seq.meta["fps_key"] == ("mocap_frame_rate" if variant == "frame_rate_key" else "mocap_framerate")
    assert seq.name == "seq_poses"
    # SMPL's 24 joints: 0..21 are the first 66 numbers; hands from SMPL+H joints 22 (left index1) and 37 (right index1).
    smpl = to_smpl24(poses)
    np.testing.assert_allclose(smpl[:, 22], poses[:, 66:69], atol=1e-6)
    np.testing.assert_allclose(smpl[:, 23], poses[:, 111:114], atol=1e-6)


def _smplh_model(tmp_path):
    path = tmp_path / "smplh" / "female" / "model.npz"
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **family_model("smplh", 16))
    return path


def test_hand_options_and_other_widths():
    rng = np.random.default_rng(1)
    p156 = rng.normal(size=(5, 156))
    assert np.all(to_smpl24(p156, hands="zeros")[:, 22:] == 0)
    # Between families by joint name: SMPL-X -> SMPL+H drops jaw and eyes, SMPL -> SMPL+H leaves the fingers at rest.
    p165 = rng.normal(size=(5, 55, 3))
    h, note = to_family(p165, "smplx", "smplh")
    np.testing.assert_array_equal(h[:, :22], p165[:, :22])
    np.testing.assert_array_equal(h[:, 22:], p165[:, 25:])
    assert "3 joints dropped" in note
    s, _ = to_family(rng.normal(size=(5, 24, 3)), "smpl", "smplh")
    assert np.all(s[:, 22:] == 0) and s.shape == (5, 52, 3)
    assert len(FAMILY_JOINTS["smplx"]) == 55
    p165 = rng.normal(size=(5, 165))  # SMPL-X: root, 21 body, jaw, 2 eyes, 15 + 15 hand joints
    np.testing.assert_allclose(to_smpl24(p165)[:, 22], p165[:, 75:78])
    np.testing.assert_allclose(to_smpl24(p165)[:, 23], p165[:, 120:123])
    p72 = rng.normal(size=(5, 72))
    np.testing.assert_allclose(to_smpl24(p72).reshape(5, 72), p72)
    with pytest.raises(InputError, match=r"shape \(5, 100\)"):
        to_smpl24(rng.normal(size=(5, 100)))


def test_z_up_conversion_turns_every_vertex_about_the_pelvis():
    """Skinning the converted pose equals turning the original skinned mesh by Rx(-90 deg)."""
    rng = np.random.default_rng(2)
    body = toy_body()
    beta = rng.normal(size=body.num_betas).astype(np.float32)
    theta = (rng.normal(scale=0.4, size=(4, body.num_joints, 3))).astype(np.float32)
    trans = rng.normal(scale=0.5, size=(4, 3)).astype(np.float32)
    j0 = np.asarray(jb.joints(body, beta))[0]
    root, trans_y = z_up_to_y_up(theta[:, 0], trans, j0)
    theta_y = theta.copy()
    theta_y[:, 0] = root
    skin = jax.jit(jb.skin)  # one compile for both calls (eager skinning compiles op by op)
    v_z = np.asarray(skin(body, beta, theta, trans))
    v_y = np.asarray(skin(body, beta, theta_y.astype(np.float32), trans_y.astype(np.float32)))
    np.testing.assert_allclose(v_y, v_z @ Z_UP_TO_Y_UP.T, atol=2e-5)
    # Up in Z becomes up in Y.
    np.testing.assert_allclose(Z_UP_TO_Y_UP @ [0, 0, 1], [0, 1, 0])


def test_load_amass_pivot_choices(tmp_path):
    rng = np.random.default_rng(3)
    path = tmp_path / "a_poses.npz"
    _, trans = _write(path, rng, "str_float")
    pelvis = np.array([0.01, -0.2, 0.03])
    seq = load_amass(path, pelvis=pelvis)
    np.testing.assert_allclose(seq.trans, (trans + pelvis) @ Z_UP_TO_Y_UP.T - pelvis, atol=1e-5)
    assert seq.meta["pivot"] == "given pelvis"
    approx = load_amass(path)
    assert "approximate" in approx.meta["pivot"] and approx.meta["pelvis"] == list(PELVIS_APPROX)
    # An SMPL+H body gives its J0 at the sequence's betas (the model has 16 betas, as AMASS's).
    body = jb.load(_smplh_model(tmp_path))
    seq_b = load_amass(path, body=body)
    b = np.load(path)["betas"].astype(np.float32)
    np.testing.assert_allclose(seq_b.meta["pelvis"], np.asarray(jb.joints(body, b))[0], atol=1e-6)
    np.testing.assert_allclose(seq_b.pelvis, seq_b.meta["pelvis"])
    # A body of another shape space, or not of the SMPL family, is refused (never a silent mix of betas).
    with pytest.raises(InputError, match="cannot take its pelvis from a non-SMPL body"):
        load_amass(path, body=toy_body())
    # load_for_body picks the exact pivot where there is one, the approximate one elsewhere.
    assert load_for_body(path, body).meta["pivot"].startswith("J0 of the given body")
    assert "approximate" in load_for_body(path, toy_body()).meta["pivot"]


def test_folder_skips_shape_npz_and_errors_are_one_line(tmp_path):
    rng = np.random.default_rng(4)
    sub = tmp_path / "CMU" / "01"
    sub.mkdir(parents=True)
    _write(sub / "01_01_poses.npz", rng, "str_float")
    _write(sub / "01_02_poses.npz", rng, "bytes_int")
    np.savez(sub / "shape.npz", gender=np.array("male"), betas=rng.normal(size=16))
    files = amass_files(tmp_path)
    assert [f.name for f in files] == ["01_01_poses.npz", "01_02_poses.npz"]
    seqs = load_amass_folder(tmp_path)
    assert [s.fps for s in seqs] == [120.0, 60.0]
    with pytest.raises(InputError, match="shape-only") as err:
        load_amass(sub / "shape.npz")
    assert "\n" not in str(err.value)
    np.savez(tmp_path / "nofps.npz", poses=np.zeros((3, 156)), trans=np.zeros((3, 3)))
    with pytest.raises(InputError, match="mocap_framerate"):
        load_amass(tmp_path / "nofps.npz")
    assert load_amass(tmp_path / "nofps.npz", fps=30).fps == 30.0
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(InputError, match="readable"):
        load_amass(tmp_path / "junk.npz")
    with pytest.raises(InputError, match="not a folder"):
        amass_files(tmp_path / "missing")


def test_moshpp_stageii_beside_its_stagei(tmp_path, capsys):
    """An SMPL-X G subject folder: `walk_stageii.npz` (object key markers_latent_vids) and `female_stagei.npz`."""
    sub = tmp_path / "SMPL-X G" / "ACCAD" / "Female1"
    sub.mkdir(parents=True)
    seq = write_stageii(sub, "walk")
    assert [f.name for f in amass_files(tmp_path)] == ["walk_stageii.npz"]  # female_stagei.npz: shape only
    m = load_amass(sub / "walk_stageii.npz", z_up=False, pelvis=(0, 0, 0))
    assert m.family == "smplx" and m.meta["family_from"] == "surface_model_type" and m.theta.shape == (12, 55, 3)
    assert m.meta["skipped_keys"] == ["markers_latent_vids"] and m.meta["fps_key"] == "mocap_frame_rate"
    assert m.fps == 120.0 and m.gender == "female" and m.dmpls is None and m.betas.shape == (16,)
    np.testing.assert_allclose(m.theta.reshape(12, -1), seq["poses"], atol=1e-6)
    # The same sequence with only the split keys (root_orient, pose_body, pose_jaw, pose_eye, pose_hand).
    split = {k: v for k, v in seq.items() if k != "poses"}
    write_npz_with_objects(sub / "split_stageii.npz", split, {"markers_latent_vids": {"a": 1}})
    m2 = load_amass(sub / "split_stageii.npz", z_up=False, pelvis=(0, 0, 0))
    np.testing.assert_array_equal(m2.theta, m.theta)
    assert m2.meta["pose_keys"] == "root_orient+pose_body+pose_jaw+pose_eye+pose_hand"
    # Override, and the documented correction of a sub-dataset's wrong stored rate.
    assert load_amass(sub / "walk_stageii.npz", fps=100).meta["fps_from"].startswith("given")
    tc = tmp_path / "SMPL-X G" / "TotalCapture" / "s1"
    tc.mkdir(parents=True)
    write_stageii(tc, "walking1")
    fixed = load_amass(tc / "walking1_stageii.npz")
    assert fixed.fps == 60.0 and fixed.meta["fps_stored"] == 120.0 and "corrected" in fixed.meta["fps_from"]
    # An SMPL-X sequence cannot take its pivot from an SMPL+H body (other shape space).
    with pytest.raises(InputError, match="SMPL-X sequence cannot take its pelvis from an SMPL\\+H body"):
        load_amass(sub / "walk_stageii.npz", body=jb.load(_smplh_model(tmp_path / "models")))
    # A surface_model_type that contradicts the poses is refused, naming the file.
    write_npz_with_objects(sub / "bad_stageii.npz", {**seq, "surface_model_type": np.array("smplh")}, {})
    with pytest.raises(InputError, match="bad_stageii.npz.*poses has shape"):
        load_amass(sub / "bad_stageii.npz")
    # on_error="skip": the bad file is reported on stderr and the others are read.
    motions, bad = load_amass_folder(tmp_path / "SMPL-X G", on_error="skip")
    assert sorted(m.name for m in motions) == ["split_stageii", "walk_stageii", "walking1_stageii"]
    assert [p for p, _ in bad] == [str(sub / "bad_stageii.npz")] and "bad_stageii.npz" in capsys.readouterr().err
    with pytest.raises(InputError, match="bad_stageii"):
        load_amass_folder(tmp_path / "SMPL-X G")


def test_smplh_clip_with_bytes_gender_and_int_rate(tmp_path):
    """DFaust_67 / dmpl_sample style: gender b'female', mocap_framerate int64 60, dmpls, marker arrays."""
    path = tmp_path / "50004_jiggle_on_toes_poses.npz"
    np.savez(path, **amass_smplh_arrays())
    m = load_amass(path)
    assert m.gender == "female" and m.fps == 60.0 and type(m.fps) is float and m.family == "smplh"
    assert m.dmpls.shape == (12, 8) and m.meta["skipped_keys"] == []
    # Standing in AMASS's Z up (root Rx(+90 deg) on average) becomes standing in Y up.
    up = aa_to_matrix(m.theta[:, 0]) @ np.array([0.0, 1.0, 0.0])
    assert np.mean(up[:, 1]) > 0.8
