import h5py
import numpy as np
import pytest

from jsoft.data import DynaFile, read_fit, read_splits, read_truth, write_dyna, write_fit, write_splits, write_truth
from jsoft.errors import InputError


def test_dyna_round_trip_and_real_layout(tmp_path):
    rng = np.random.default_rng(0)
    faces = rng.integers(0, 50, size=(20, 3))
    seqs = {"50004_jiggle_on_toes": rng.normal(size=(7, 50, 3)), "50004_hips": lambda: np.ones((3, 50, 3))}
    write_dyna(tmp_path / "dyna_female.h5", seqs, faces)
    with h5py.File(tmp_path / "dyna_female.h5", "r") as f:  # the licensed files' layout: (V, 3, T)
        assert f["50004_jiggle_on_toes"].shape == (50, 3, 7) and f["faces"].shape == (20, 3)
    with DynaFile(tmp_path / "dyna_female.h5") as d:
        assert d.names == ["50004_hips", "50004_jiggle_on_toes"] and d.subjects == ["50004"]
        np.testing.assert_allclose(d.read("50004_jiggle_on_toes"), seqs["50004_jiggle_on_toes"].astype(np.float32))
        assert "50004_knees" not in d  # a missing (subject, sequence) pair
        with pytest.raises(InputError, match="no sequence '50004_knees'"):
            d.read("50004_knees")


def test_dyna_written_by_hand_like_the_official_files(tmp_path):
    path = tmp_path / "dyna_dataset_m.h5"
    with h5py.File(path, "w") as f:
        f["50002_running_on_spot"] = np.zeros((10, 3, 4), np.float64)  # float64 too: cast on load
        f["faces"] = np.zeros((5, 3), np.int64)
    with DynaFile(path) as d:
        assert d.read("50002_running_on_spot").dtype == np.float32
        assert d.read("50002_running_on_spot").shape == (4, 10, 3)
    with h5py.File(path, "a") as f:
        del f["faces"]
    with pytest.raises(InputError, match="no 'faces' dataset"):
        DynaFile(path)
    (tmp_path / "junk.h5").write_bytes(b"not hdf5 at all")
    with pytest.raises(InputError, match="junk.h5: not a readable HDF5 file"):
        DynaFile(tmp_path / "junk.h5")


def test_truth_fit_and_splits_round_trip(tmp_path):
    off = np.linspace(-0.05, 0.05, 2 * 4 * 3).reshape(2, 4, 3).astype(np.float32)
    write_truth(tmp_path, "s1_walk", np.zeros(3), np.zeros((2, 5, 3)), np.zeros((2, 3)), off)
    t = read_truth(tmp_path, "s1_walk")
    assert np.abs(t["offsets"] - off).max() < 3e-5  # float16 mm: 0.03 mm resolution
    write_fit(tmp_path, "s1_walk", {"beta": np.ones(3), "theta": np.zeros((2, 5, 3)), "trans": np.zeros((2, 3)),
                                    "offsets": off, "flagged": np.array([False, True])})
    f = read_fit(tmp_path, "s1_walk")
    assert f["flagged"].tolist() == [False, True] and np.abs(f["offsets"] - off).max() < 3e-5
    with pytest.raises(InputError, match="no such file"):
        read_splits(tmp_path)
    write_splits(tmp_path, {"subjects": {"train": ["s1"], "test": []}, "sequences": {"train": ["s1_walk"], "test": []}})
    assert read_splits(tmp_path)["sequences"]["train"] == ["s1_walk"]
