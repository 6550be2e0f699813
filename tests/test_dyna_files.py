"""Dyna-layout HDF5: synthetic files in the real release's layout, its file-name variants, missing pairs,
folders holding the female and male files, and damaged or mismatched files (one-line InputError)."""
import h5py
import numpy as np
import pytest

from jsoft.data import names
from jsoft.data.dyna import (
    DFAUST_SEQUENCES,
    DFAUST_SUBJECTS,
    DYNA_FEMALE,
    DYNA_MALE,
    DYNA_SEQUENCES,
    DynaFile,
    find_dyna_files,
    write_dyna,
)
from jsoft.errors import InputError

V, F = 30, 40


def release_like(path, subjects, skip=(), frames=5, seed=0, dtype=np.float32, sequences=DYNA_SEQUENCES[:3]):
    """A file as the official scripts read it: '<sid>_<seq>' datasets (V, 3, T) and 'faces' (F, 3), 0-based."""
    rng = np.random.default_rng(seed)
    data = {}
    with h5py.File(path, "w") as f:
        for sid in subjects:
            for seq in sequences:
                if (sid, seq) in skip:
                    continue
                v = rng.normal(size=(V, 3, frames)).astype(dtype)
                f[f"{sid}_{seq}"] = v
                data[f"{sid}_{seq}"] = v
        f["faces"] = rng.integers(0, V, size=(F, 3)).astype(np.int64)
        f["faces"][0] = [V - 1, 0, 1]
    return data


def test_release_layout_with_a_missing_pair(tmp_path):
    path = tmp_path / "dyna_female.h5"
    data = release_like(path, DYNA_FEMALE[:2], skip={("50020", "knees")})
    with DynaFile(path) as d:
        assert "50020_knees" not in d and "50004_knees" in d  # the missing (subject, sequence) pair is absent
        assert d.subjects == ["50004", "50020"] and d.num_vertices == V
        assert d.sequences_of("50020") == ["50020_hips", "50020_light_hopping_stiff"]
        v = d.read("50004_hips")
        assert v.shape == (5, V, 3) and v.dtype == np.float32
        np.testing.assert_array_equal(v, np.transpose(data["50004_hips"], (2, 0, 1)))
        assert d.read("50004_hips", slice(1, 3)).shape == (2, V, 3)
        with pytest.raises(InputError, match="no sequence '50020_knees'"):
            d.read("50020_knees")
    assert names.split("50004_jiggle_on_toes") == ("50004", "jiggle_on_toes")


@pytest.mark.parametrize("name", ["dyna_female.h5", "dyna_dataset_f.h5", "dyna_female.hdf5", "dyna_female_zip.h5",
                                  "dyna_female_small.h5"])
def test_name_variants_found_in_a_folder(tmp_path, name):
    release_like(tmp_path / name, DYNA_FEMALE[:1], dtype=np.float64)  # float64 files are cast on read
    (tmp_path / "notes.h5").write_bytes(b"not picked up: not a Dyna file name")
    assert [p.name for p in find_dyna_files(tmp_path)] == [name]
    with DynaFile(tmp_path) as d:
        assert d.subjects == ["50004"] and d.read("50004_hips").dtype == np.float32


def test_folder_merges_female_and_male_files(tmp_path):
    release_like(tmp_path / "dyna_female.h5", DYNA_FEMALE, seed=0)
    release_like(tmp_path / "dyna_male.h5", DYNA_MALE, seed=0)  # same seed: same faces
    with DynaFile(tmp_path) as d:
        assert d.subjects == sorted(DYNA_FEMALE + DYNA_MALE) and len(d.names) == 30
        assert d.read("50027_hips").shape == (5, V, 3)
    release_like(tmp_path / "dyna_dataset_m.h5", DYNA_MALE[:1], seed=1)  # other faces and a duplicate sequence
    with pytest.raises(InputError, match="its 'faces' differ from those of .*dyna_dataset_m.h5"):
        DynaFile(tmp_path)


def test_round_trip_writer(tmp_path):
    rng = np.random.default_rng(3)
    seqs = {"s01_09_10": rng.normal(size=(7, V, 3)), "s01_09_10-mirror": lambda: np.ones((4, V, 3))}
    faces = rng.integers(0, V, size=(F, 3))
    write_dyna(tmp_path / "dyna.h5", seqs, faces)
    assert not list(tmp_path.glob(".*tmp*"))
    with DynaFile(tmp_path / "dyna.h5") as d:
        assert d.names == ["s01_09_10", "s01_09_10-mirror"] and d.num_frames("s01_09_10") == 7
        np.testing.assert_allclose(d.read("s01_09_10"), seqs["s01_09_10"].astype(np.float32))
        np.testing.assert_array_equal(d.faces, faces.astype(np.int32))
    with pytest.raises(ValueError, match="not '<subject>_<sequence>'"):
        write_dyna(tmp_path / "bad.h5", {"nosubject": np.zeros((1, V, 3))}, faces)
    assert not (tmp_path / "bad.h5").exists()


def test_damaged_and_mismatched_files_give_one_line_errors(tmp_path):
    path = tmp_path / "dyna_male.h5"
    release_like(path, DYNA_MALE[:1])
    with h5py.File(path, "a") as f:
        del f["50002_hips"]
        f.create_group("50002_hips")  # a group where a dataset belongs
        f["50002_knees_bad"] = np.zeros((V, 4, 2), np.float32)  # wrong middle axis
        f["50002_text"] = np.array([b"a", b"b"] * (3 * V)).reshape(V, 3, 2)
        f["50002_nan"] = np.full((V, 3, 2), np.nan, np.float32)
        f["50002_short"] = np.zeros((V - 5, 3, 2), np.float32)
    with DynaFile(path) as d:
        for name, msg in [("50002_hips", "is a Group, not a dataset"), ("50002_knees_bad", r"has shape \(30, 4, 2\)"),
                          ("50002_text", "not numeric"), ("50002_nan", "non-finite vertices"),
                          ("50002_short", "has 25 vertices but 'faces' uses 30")]:
            with pytest.raises(InputError, match=msg):
                d.read(name)
    raw = path.read_bytes()
    (tmp_path / "dyna_cut.h5").write_bytes(raw[: len(raw) // 3])
    with pytest.raises(InputError, match="dyna_cut.h5"):
        DynaFile(tmp_path / "dyna_cut.h5")
    with pytest.raises(InputError, match="no such file"):
        DynaFile(tmp_path / "dyna_female.h5")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match="holds no Dyna-layout file.*registrations_f.hdf5"):
        DynaFile(empty)
    with h5py.File(tmp_path / "dyna_faces.h5", "w") as f:
        f["faces"] = np.zeros((4, 2), np.int32)
    with pytest.raises(InputError, match="'faces' is not an \\(F, 3\\) dataset"):
        DynaFile(tmp_path / "dyna_faces.h5")


def test_dfaust_registrations_by_path_and_in_a_folder(tmp_path):
    """DFAUST ships registrations_f.hdf5 / registrations_m.hdf5 in Dyna's layout, with two more motions."""
    folder = tmp_path / "dfaust"
    folder.mkdir()
    seqs = ("chicken_wings", "personal_move", "running_on_spot_bugfix")
    assert set(seqs) <= set(DFAUST_SEQUENCES) and DFAUST_SUBJECTS[0] == "50002" and DFAUST_SUBJECTS[-1] == "50027"
    release_like(folder / "registrations_f.hdf5", DYNA_FEMALE[:2], sequences=seqs, skip={("50022", "chicken_wings")})
    release_like(folder / "registrations_m.hdf5", DYNA_MALE[:1], sequences=seqs)
    with h5py.File(folder / "registrations_f.hdf5", "r") as f, h5py.File(folder / "registrations_m.hdf5", "a") as m:
        m["faces"][...] = f["faces"][()]  # one topology in both files, as in the release
    assert [p.name for p in find_dyna_files(folder)] == ["registrations_f.hdf5", "registrations_m.hdf5"]
    with DynaFile(folder) as d:
        assert d.subjects == ["50002", "50004", "50020"]
        assert d.sequences_of("50004") == ["50004_chicken_wings", "50004_personal_move", "50004_running_on_spot_bugfix"]
        assert d.read("50002_personal_move").shape == (5, V, 3)
    with DynaFile(folder / "registrations_m.hdf5") as d:
        assert d.names == ["50002_chicken_wings", "50002_personal_move", "50002_running_on_spot_bugfix"]
    assert names.split("50004_running_on_spot_bugfix") == ("50004", "running_on_spot_bugfix")
