"""Training windows, mirrored offsets and the motion bookkeeping of motion transfer (no training)."""
import numpy as np

import jsoft.transfer as transfer_lib
from jsoft.data.sequences import mirror_offsets, windows, with_gamma


def _record(t, subject="a00", motion="09_10", mirror=False, d=3, b=4, l=2):
    rng = np.random.default_rng(t)
    return {"name": f"{subject}_{motion}", "subject": subject, "motion": motion, "mirror": mirror,
            "gamma_bar": rng.normal(size=(t, d)).astype(np.float32), "gamma_raw": rng.normal(size=(t, d + 1)),
            "beta": np.arange(b, dtype=np.float32), "z": rng.normal(size=(t, l)).astype(np.float32),
            "mask": np.ones(t, np.float32)}


def test_windows_cover_every_frame_pad_the_tail_and_mask_the_warmup():
    recs = with_gamma([_record(50), _record(7)], raw_theta=False)
    w = windows(recs, length=20, warmup=5, stride=20)
    # 50 frames: starts 0, 20 and 30 (the last window ends at the end); 7 frames: one padded window
    assert w["gamma"].shape == (4, 20, 3) and w["beta"].shape == (4, 4) and w["z"].shape == (4, 20, 2)
    np.testing.assert_array_equal(w["gamma"][2], recs[0]["gamma"][30:50])
    assert w["mask"][0].all() and not w["mask"][1][:5].any() and w["mask"][1][5:].all()
    assert w["mask"][3][:7].all() and not w["mask"][3][7:].any() and not w["gamma"][3][7:].any()


def test_mirror_offsets_flips_x_and_permutes_vertices():
    off = np.arange(2 * 3 * 3, dtype=np.float32).reshape(2, 3, 3)
    out = mirror_offsets(off, np.array([2, 1, 0]))
    np.testing.assert_array_equal(out[:, 0], off[:, 2] * [-1, 1, 1])
    np.testing.assert_array_equal(mirror_offsets(out, np.array([2, 1, 0])), off)


def test_transfer_keeps_a_mirrored_copy_apart_from_a_captured_mirror(monkeypatch):
    # a00 performs 09_10 and has its mirrored copy (motion '09_10-mirror', mirror=True); a01 performed
    # '09_10-mirror' on capture. A copy counts as a motion only among copies (as when copies were tagged
    # '~mirror'), so each subject gets both of the other's sequences.
    recs = [_record(30, "a00", "09_10"), _record(30, "a00", "09_10-mirror", mirror=True),
            _record(30, "a01", "09_10-mirror"), _record(30, "a01", "07_01")]
    monkeypatch.setattr(transfer_lib, "train_regressor", lambda *a, **k: (None, {}))
    monkeypatch.setattr(transfer_lib, "predict_codes", lambda p, g, b: np.zeros(g.shape[:2] + (2,), np.float32))
    settings = {"subject_epochs": 1, "subject_batch_size": 1, "transfer_per_subject": None}
    new = transfer_lib.transfer(recs, settings, seed=0, ckpt_root=None)
    assert [(r["subject"], r["motion"]) for r in new] == [("a00", "09_10-mirror"), ("a00", "07_01"),
                                                          ("a01", "09_10"), ("a01", "09_10-mirror")]
    assert [r["name"] for r in new][:1] == ["a00_09_10-mirror~from_a01"]
    np.testing.assert_array_equal(new[0]["beta"], recs[0]["beta"])
