"""The data stage's plan: train / validation / test by subject and by motion, the test part unchanged by validation."""
from experiments.stages.data import DEFAULTS, plan, subject_betas
from jsoft.data import names

CLIPS = ["01_01", "02_01", "02_04", "05_02", "07_01", "07_12", "09_01", "09_10", "09_12"]


def _plan(**changes):
    d = dict(DEFAULTS["data"], **changes)
    return plan(d, subject_betas(d, 16, 0), CLIPS)


def test_validation_has_its_own_subjects_and_motions():
    sp = _plan()
    seqs = sp["sequences"]
    assert seqs["validation"] and not set(seqs["validation"]) & set(seqs["test"])
    clips = lambda part: {names.clip_of(names.motion_of(n)) for n in seqs[part]}  # noqa: E731
    val_only = clips("validation") - clips("train")
    assert val_only and not val_only & clips("test")  # validation clips: never trained on, never tested on
    subjects = lambda part: {names.subject_of(n) for n in seqs[part]}  # noqa: E731
    assert subjects("validation") & set(sp["subjects"]["validation"]) == set(sp["subjects"]["validation"])
    assert not set(sp["subjects"]["validation"]) & (subjects("train") | subjects("test"))
    groups = names.test_groups(sp, "validation")
    assert all(groups.values()), groups  # new motion, new body and both
    assert names.held_out_clips(sp) >= val_only


def test_test_split_is_the_same_with_and_without_validation():
    with_val, without = _plan(), _plan(validation_subjects=[], validation_motions=0)
    assert with_val["sequences"]["test"] == without["sequences"]["test"]
    assert without["sequences"]["validation"] == []
    assert names.test_groups(with_val) == names.test_groups(without)
