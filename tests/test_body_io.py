import pickle

import numpy as np
import pytest

from jsoft import body as jb
from jsoft.body.toy import toy_body
from jsoft.errors import InputError
from reference import lbs_reference
from smpl_files import smpl_dict, write_smpl_npz, write_smpl_pkl


def check_skins_like_reference(body, d, reg):
    """The loaded body poses like the textbook SMPL formula on the file's own arrays (its shape columns)."""
    rng = np.random.default_rng(5)
    beta = rng.normal(size=body.num_betas).astype(np.float32)
    theta = (rng.normal(size=(body.num_joints, 3)) * 0.5).astype(np.float32)
    trans = np.array([0.1, 0.2, -0.3], np.float32)
    shapedirs = np.asarray(d["shapedirs"] if not hasattr(d["shapedirs"], "x") else d["shapedirs"].x)[..., :body.num_betas]
    ref = lbs_reference(d["v_template"], shapedirs, d["posedirs"], reg, body.parents, d["weights"], beta, theta, trans)
    np.testing.assert_allclose(np.asarray(jb.skin(body, beta, theta, trans)), ref, atol=3e-5)


@pytest.mark.parametrize("dense", [False, True])
@pytest.mark.parametrize("legacy", [True, False])
def test_smpl_pickle_loads_without_chumpy_and_skins(tmp_path, dense, legacy):
    path = tmp_path / "basicModel_f_lbs_10_207_0_v1.0.0.pkl"
    d, reg = write_smpl_pkl(path, dense_regressor=dense, legacy_csc_module=legacy)
    raw = path.read_bytes()
    assert b"chumpy.ch\nCh" in raw
    if not dense:
        assert (b"scipy.sparse.csc\ncsc_matrix" in raw) == legacy
    body = jb.load(path)
    assert body.parents[0] == -1 and body.num_joints == 7
    assert body.info["source"] == "smpl-pkl" and body.info["bs_type"] == "lrotmin"
    np.testing.assert_array_equal(body.mirror_vertices, d["vert_sym_idxs"])
    np.testing.assert_allclose(body.j_template, reg @ d["v_template"], atol=1e-6)
    check_skins_like_reference(body, d, reg)


def test_smpl_npz_and_jsoft_round_trip(tmp_path):
    d, reg = write_smpl_npz(tmp_path / "SMPL_NEUTRAL.npz")
    body = jb.load(tmp_path / "SMPL_NEUTRAL.npz")
    assert body.info["source"] == "smpl-npz"
    check_skins_like_reference(body, d, reg)
    jb.save(body, tmp_path / "mine.npz")
    again = jb.load(tmp_path / "mine.npz")
    for field in ("template", "faces", "shapedirs", "posedirs", "j_template", "j_shapedirs", "weights", "mirror_vertices"):
        np.testing.assert_array_equal(np.asarray(getattr(again, field)), np.asarray(getattr(body, field)))
    assert again.parents == body.parents and again.joint_names == body.joint_names


def test_toy_body_save_load_keeps_optional_fields(tmp_path):
    b = toy_body().replace(tpose=np.full((7, 3), 0.1, np.float32))
    jb.save(b, tmp_path / "toy.npz")
    again = jb.load(tmp_path / "toy.npz")
    np.testing.assert_array_equal(again.tpose, b.tpose)
    np.testing.assert_array_equal(again.mirror_joints, b.mirror_joints)
    assert again.info["name"] == "toy" and again.info["zero_posedirs"] is True


def test_missing_and_unknown_files(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        jb.load(tmp_path / "nope.pkl")
    (tmp_path / "x.obj").write_text("v 0 0 0\n")
    with pytest.raises(InputError, match="unknown body file format"):
        jb.load(tmp_path / "x.obj")
    (tmp_path / "trunc.pkl").write_bytes(pickle.dumps({"a": np.zeros(100)}, protocol=2)[:40])
    with pytest.raises(InputError, match="trunc.pkl: not a readable SMPL pickle"):
        jb.load(tmp_path / "trunc.pkl")


def test_missing_key_is_named(tmp_path):
    d, _ = smpl_dict(dense_regressor=True)
    del d["weights"]
    np.savez(tmp_path / "m.npz", **{k: v for k, v in d.items() if k != "pose_training_info"})
    with pytest.raises(InputError, match="missing key 'weights'"):
        jb.load(tmp_path / "m.npz")


def test_inconsistent_shapes_name_both_sides(tmp_path):
    d, _ = smpl_dict(dense_regressor=True)
    d["weights"] = d["weights"][:-3]
    np.savez(tmp_path / "m.npz", **{k: v for k, v in d.items() if k != "pose_training_info"})
    with pytest.raises(InputError, match=r"weights \(239, 7\) vs 242 vertices and 7 joints"):
        jb.load(tmp_path / "m.npz")


def test_non_finite_values_rejected(tmp_path):
    d, _ = smpl_dict(dense_regressor=True)
    d["shapedirs"] = d["shapedirs"].copy()
    d["shapedirs"][3, 1, 0] = np.nan
    np.savez(tmp_path / "m.npz", **{k: v for k, v in d.items() if k != "pose_training_info"})
    with pytest.raises(InputError, match="'shapedirs' holds non-finite values"):
        jb.load(tmp_path / "m.npz")


def test_pickle_refuses_code(tmp_path):
    class Evil:
        def __reduce__(self):
            import os

            return (os.system, ("echo owned",))

    (tmp_path / "evil.pkl").write_bytes(pickle.dumps({"v_template": Evil()}, protocol=2))
    with pytest.raises(InputError, match="refusing to load"):
        jb.load(tmp_path / "evil.pkl")
