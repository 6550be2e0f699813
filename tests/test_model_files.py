"""SMPL-family model files as the real releases write them (synthetic arrays, real layouts).

Python-2 SMPL pickles (protocols 0 and 2, chumpy and scipy globals), a Python-3 protocol-5 pickle, a
chumpy-operation pickle, odd unused keys, and SMPL+H / SMPL-X model .npz files with their object keys.
The writers are in tests/smpl_files.py; what the loader reads is described in docs/model-files.md.
"""
import collections
import os
import pickle

import numpy as np
import pytest
import scipy.sparse

from jsoft import body as jb
from jsoft.body.io import SMPL_JOINT_NAMES, SMPLH_JOINT_NAMES, SMPLX_JOINT_NAMES, shape_columns
from jsoft.errors import InputError
from jsoft.files import NpzArchive, open_npz, read_npz
from smpl_files import (family_model, family_objects, py2_pickle_bytes, smpl_dict, smpl_pkl_bytes,
                        write_npz_with_objects)
from test_body_io import check_skins_like_reference


def one_line_error(fn, path, match):
    """fn() raises InputError: one line, naming the file, matching `match`."""
    with pytest.raises(InputError, match=match) as err:
        fn()
    assert "\n" not in str(err.value) and str(path) in str(err.value)
    return str(err.value)


# ---------------------------------------------------------------------------------------------------
# SMPL pickles


@pytest.mark.parametrize("protocol", [0, 2])
def test_python2_pickle_loads(tmp_path, protocol):
    d, reg = smpl_dict()
    raw = py2_pickle_bytes(d, protocol)
    # What Python 2 with numpy 1.x wrote: its module names, byte strings, no Python-3 codec calls.
    for name in (b"numpy.core.multiarray\n_reconstruct", b"chumpy.ch\nCh", b"scipy.sparse.csc\ncsc_matrix", b"__builtin__\n"):
        assert name in raw
    assert (b"copy_reg\n_reconstructor" in raw) == (protocol == 0) and b"_codecs" not in raw
    path = tmp_path / "basicModel_f_lbs_10_207_0_v1.0.0.pkl"
    path.write_bytes(raw)
    body = jb.load(path)
    assert body.info["source"] == "smpl-pkl" and body.info["bs_style"] == "lbs"
    assert (body.info["gender"], body.info["gender_from"]) == ("female", "file name")
    np.testing.assert_array_equal(body.shapedirs, d["shapedirs"].astype(np.float32))
    check_skins_like_reference(body, d, reg)


def test_protocol5_pickle_loads_and_gender_from_content(tmp_path):
    """A file cleaned and re-saved by Python 3 (plain arrays, scipy's current module names)."""
    d, reg = smpl_dict()
    d["gender"] = b"male"
    raw = pickle.dumps(d, protocol=5)
    assert b"_frombuffer" in raw and b"scipy.sparse._csc" in raw
    path = tmp_path / "model.pkl"
    path.write_bytes(raw)
    body = jb.load(path)
    assert (body.info["gender"], body.info["gender_from"]) == ("male", "content")
    check_skins_like_reference(body, d, reg)


@pytest.mark.parametrize("writer", [py2_pickle_bytes, smpl_pkl_bytes])
def test_chumpy_operation_is_refused_with_the_fix(tmp_path, writer):
    d, _ = smpl_dict()
    path = tmp_path / "SMPL_NEUTRAL.pkl"
    path.write_bytes(writer(d, 2, chumpy_op=True))
    assert b"chumpy.ch_ops\nadd" in path.read_bytes()
    msg = one_line_error(lambda: jb.load(path), path, r"'shapedirs' is a chumpy expression \(chumpy.ch_ops.add\)")
    assert "np.array(value)" in msg and "clean_ch.py" in msg


def test_odd_unused_keys_are_ignored(tmp_path):
    class Marker:
        def __reduce__(self):
            return (os.makedirs, (str(tmp_path / "ran"),))

    d, reg = smpl_dict()
    broken = scipy.sparse.csc_matrix(reg)
    broken.indices = broken.indices.copy()
    broken.indices[0] = 10**6
    d.update(J_regressor_prior=broken, pose_training_info=collections.OrderedDict(a=1), code=Marker(),
             J=smpl_dict()[0]["v_template"][:2])
    raw = smpl_pkl_bytes(d, chumpy_op=False)
    path = tmp_path / "basicmodel_m_lbs_10_207_0_v1.1.0.pkl"
    path.write_bytes(raw)
    body = jb.load(path)
    assert not (tmp_path / "ran").exists()  # the unknown global was recorded, never called
    assert body.info["gender"] == "male"
    check_skins_like_reference(body, d, reg)
    # The same global on a key the body uses is refused by name.
    path.write_bytes(smpl_pkl_bytes(dict(d, weights=Marker())))
    one_line_error(lambda: jb.load(path), path, "'weights' is a os.makedirs object: refusing to load os.makedirs")
    assert not (tmp_path / "ran").exists()


# ---------------------------------------------------------------------------------------------------
# SMPL+H and SMPL-X model .npz files


def test_family_joint_names_follow_smplx():
    assert len(SMPL_JOINT_NAMES) == 24 and len(SMPLH_JOINT_NAMES) == 52 and len(SMPLX_JOINT_NAMES) == 55
    assert SMPLH_JOINT_NAMES[:22] == SMPLX_JOINT_NAMES[:22] == SMPL_JOINT_NAMES[:22]
    assert SMPLX_JOINT_NAMES[22:25] == ("jaw", "left_eye_smplhf", "right_eye_smplhf")
    assert SMPLH_JOINT_NAMES[22:28] == ("left_index1", "left_index2", "left_index3", "left_middle1", "left_middle2", "left_middle3")
    assert SMPLX_JOINT_NAMES[37:40] == ("left_thumb1", "left_thumb2", "left_thumb3")
    assert SMPLX_JOINT_NAMES[40] == "right_index1" and SMPLH_JOINT_NAMES[-1] == SMPLX_JOINT_NAMES[-1] == "right_thumb3"


@pytest.mark.parametrize("family, n, split", [("smplx", 400, (300, 100)), ("smplx", 20, (10, 10)),
                                              ("smpl", 300, (300, 0)), ("smplh", 16, (16, 0))])
def test_shape_and_expression_columns(family, n, split):
    shape, expression = shape_columns(family, n)
    assert (shape.stop - shape.start, expression.stop - expression.start) == split and shape.start == 0


def test_smplh_model_npz(tmp_path):
    """AMASS's extended SMPL+H (16 betas) in smplh/female/model.npz, with a pickled sparse J_regressor_prior."""
    d = family_model("smplh", 16)
    path = tmp_path / "smplh" / "female" / "model.npz"
    path.parent.mkdir(parents=True)
    write_npz_with_objects(path, d, family_objects("smplh"))
    body = jb.load(path)
    assert body.joint_names == SMPLH_JOINT_NAMES and body.num_betas == 16
    info = body.info
    assert info["model"] == "smplh" and info["skipped_keys"] == ["J_regressor_prior"] and "expression_components" not in info
    assert (info["gender"], info["gender_from"]) == ("female", "folder name")
    mirror = body.mirror_joints
    assert body.joint_names[mirror[body.joint_index("left_index1")]] == "right_index1"
    check_skins_like_reference(body, d, d["J_regressor"])


@pytest.mark.parametrize("columns", [400, 20])
def test_smplx_model_npz(tmp_path, columns):
    """SMPLX_NEUTRAL(_2020).npz: 300 + 100 (or 10 + 10) shape + expression columns, object keys skipped."""
    d = family_model("smplx", columns)
    path = tmp_path / "SMPLX_NEUTRAL_2020.npz"
    write_npz_with_objects(path, d, family_objects("smplx"))
    body = jb.load(path)
    shape, expression = (300, 100) if columns == 400 else (10, 10)
    assert body.joint_names == SMPLX_JOINT_NAMES and body.num_betas == shape
    np.testing.assert_array_equal(body.shapedirs, d["shapedirs"][..., :shape].astype(np.float32))
    info = body.info
    assert info["model"] == "smplx" and info["expression_components"] == expression
    assert info["skipped_keys"] == ["allow_pickle", "joint2num", "part2num"]
    assert (info["gender"], info["gender_from"]) == ("neutral", "file name")
    np.testing.assert_allclose(info["hands_mean_left"], d["hands_meanl"], rtol=1e-6)
    assert body.joint_names[body.mirror_joints[body.joint_index("left_eye_smplhf")]] == "right_eye_smplhf"
    check_skins_like_reference(body, d, d["J_regressor"])


def test_smplx_expression_is_kept_apart_and_folds_in_by_hand(tmp_path):
    d = family_model("smplx", 20)
    path = tmp_path / "SMPLX_FEMALE.npz"
    write_npz_with_objects(path, d, family_objects("smplx"))
    body = jb.load(path)
    assert body.num_expressions == 10 and body.num_betas == 10
    psi = np.linspace(-1.0, 1.0, 10).astype(np.float32)
    # By hand, the smplx way: expression directions are the columns after the shape ones, joints regressed.
    rest = d["v_template"] + d["shapedirs"][..., 10:] @ psi
    posed = jb.skin(jb.with_expression(body, psi), np.zeros(10, np.float32), np.zeros((55, 3), np.float32),
                    np.zeros(3, np.float32))
    np.testing.assert_allclose(posed, rest, atol=1e-5)
    np.testing.assert_allclose(jb.joints(jb.with_expression(body, psi), np.zeros(10, np.float32)),
                               d["J_regressor"] @ rest, atol=1e-5)
    # Zero expression is the body as loaded; the jsoft file keeps the directions.
    np.testing.assert_allclose(jb.with_expression(body, np.zeros(10, np.float32)).template, body.template)
    jb.save(body, tmp_path / "mine.npz")
    again = jb.load(tmp_path / "mine.npz")
    np.testing.assert_array_equal(again.exprdirs, body.exprdirs)
    with pytest.raises(ValueError, match="no expression"):
        jb.with_expression(jb.load(tmp_path / "mine.npz").replace(exprdirs=None, j_exprdirs=None), psi)


def test_model_npz_reads_only_the_keys_a_body_uses(tmp_path, monkeypatch):
    d = family_model("smplx", 20)
    path = tmp_path / "SMPLX_MALE.npz"
    write_npz_with_objects(path, d, family_objects("smplx"))
    read = []
    getitem = NpzArchive.__getitem__
    monkeypatch.setattr(NpzArchive, "__getitem__", lambda self, key: read.append(key) or getitem(self, key))
    jb.load(path)
    assert set(read) == {"v_template", "f", "shapedirs", "posedirs", "kintree_table", "J_regressor", "weights",
                         "hands_meanl", "hands_meanr"}


def test_object_array_where_the_body_needs_numbers(tmp_path):
    d = family_model("smplh", 16)
    reg = d.pop("J_regressor")
    path = tmp_path / "model.npz"
    write_npz_with_objects(path, d, {"J_regressor": scipy.sparse.csc_matrix(reg)})
    one_line_error(lambda: jb.load(path), path, "'J_regressor' is stored as an object array .* never unpickled")


# ---------------------------------------------------------------------------------------------------
# The lazy .npz reader


def test_open_npz_is_lazy_and_skips_object_arrays(tmp_path):
    path = tmp_path / "a.npz"
    write_npz_with_objects(path, {"x": np.arange(3), "s": np.array("female")}, {"info": {"a": 1}})
    with open_npz(path, "a test archive") as z:
        assert z.keys == ("x", "s") and z.skipped == ("info",)
        assert "x" in z and "info" not in z and z.get("nope") is None
        np.testing.assert_array_equal(z["x"], np.arange(3))
        one_line_error(lambda: z["info"], path, "'info' is not a plain array")
        with pytest.raises(KeyError):
            z["nope"]
    assert set(read_npz(path)) == {"x", "s"} and set(read_npz(path, keys=["s", "nope"])) == {"s"}


def test_damaged_archive_is_one_error(tmp_path):
    path = tmp_path / "SMPLX_FEMALE.npz"
    write_npz_with_objects(path, family_model("smplx", 20), family_objects("smplx"))
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])
    one_line_error(lambda: jb.load(path), path, "damaged .npz archive")
    one_line_error(lambda: read_npz(path, "an SMPL-X model"), path, r"damaged .npz archive .*\(expected an SMPL-X model\)")
