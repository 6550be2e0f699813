import jax
import numpy as np
import pytest

import jsoft.body as jb
from jsoft.body.toy import toy_body
from jsoft.errors import InputError
from jsoft.motion import PELVIS_APPROX, amass_files, load_amass, load_amass_folder, to_smpl24, z_up_to_y_up
from jsoft.motion.amass import Z_UP_TO_Y_UP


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
    assert seq.theta.shape == (12, 24, 3) and seq.trans.shape == (12, 3) and seq.betas.shape == (10,)
    # SMPL joints 0..21 are the first 66 numbers; hands from SMPL+H joints 22 (left index1) and 37 (right index1).
    np.testing.assert_allclose(seq.theta[:, :22].reshape(12, -1), poses[:, :66], atol=1e-6)
    np.testing.assert_allclose(seq.theta[:, 22], poses[:, 66:69], atol=1e-6)
    np.testing.assert_allclose(seq.theta[:, 23], poses[:, 111:114], atol=1e-6)
    np.testing.assert_allclose(seq.trans, trans, atol=1e-6)
    assert seq.name == "seq_poses"


def test_hand_options_and_other_widths():
    rng = np.random.default_rng(1)
    p156 = rng.normal(size=(5, 156))
    assert np.all(to_smpl24(p156, hands="zeros")[:, 22:] == 0)
    p165 = rng.normal(size=(5, 165))  # SMPL-X: root, 21 body, jaw, 2 eyes, 15 + 15 hand joints
    np.testing.assert_allclose(to_smpl24(p165)[:, 22], p165[:, 75:78])
    np.testing.assert_allclose(to_smpl24(p165)[:, 23], p165[:, 120:123])
    p72 = rng.normal(size=(5, 72))
    np.testing.assert_allclose(to_smpl24(p72).reshape(5, 72), p72)
    with pytest.raises(InputError, match="100 columns"):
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
    # A body gives its J0 at the sequence's betas (the toy body has 4 betas: the first 4 are used).
    body = toy_body()
    seq_b = load_amass(path, body=body)
    b = np.load(path)["betas"][:4].astype(np.float32)
    np.testing.assert_allclose(seq_b.meta["pelvis"], np.asarray(jb.joints(body, b))[0], atol=1e-6)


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
    with pytest.raises(InputError, match="shape.npz") as err:
        load_amass(sub / "shape.npz")
    assert "\n" not in str(err.value)
    np.savez(tmp_path / "nofps.npz", poses=np.zeros((3, 156)), trans=np.zeros((3, 3)))
    with pytest.raises(InputError, match="mocap_framerate"):
        load_amass(tmp_path / "nofps.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(InputError, match="readable"):
        load_amass(tmp_path / "junk.npz")
    with pytest.raises(InputError, match="not a folder"):
        amass_files(tmp_path / "missing")
