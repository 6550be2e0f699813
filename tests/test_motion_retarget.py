"""Retargeting the shipped CMU clips (jsoft/motion/clips) onto the default body (skips without the body asset)."""
import json
from pathlib import Path

import numpy as np
import pytest

import jsoft.body as jb
from jsoft.body import hostmath
from jsoft.body.model import Body, make_meta
from jsoft.errors import InputError
from jsoft.motion import SMPLMotion, load_bvh, mirror, retarget
from jsoft.motion._batch import aa_to_matrix
from jsoft.motion.retarget import sole_heights

CLIPS = Path(__file__).resolve().parents[1] / "jsoft" / "motion" / "clips"
WALKS = ("02_01", "02_02", "07_01", "07_04", "07_12", "09_12")
RUNS = ("09_01", "09_02", "09_05", "09_06", "09_09", "09_10", "09_11")


@pytest.fixture(scope="module")
def body():
    try:
        return jb.default()
    except InputError as err:
        pytest.skip(f"default body unavailable: {err}")


@pytest.fixture(scope="module")
def clips():
    return {p.name.split(".")[0]: load_bvh(p) for p in sorted(CLIPS.glob("*.bvh.gz"))}


@pytest.fixture(scope="module")
def retargeted(clips, body):
    return {name: retarget(m, body) for name, m in clips.items()}


def _horizontal_speed(pos, fps):
    return np.linalg.norm(np.diff(pos[:, [0, 2]], axis=0), axis=1) * fps


def test_every_clip_retargets_with_cmu_quirks_removed(clips, retargeted, body):
    assert len(retargeted) == 28
    for name, r in retargeted.items():
        m = clips[name]
        theta, trans, fps = r
        zeros = int(np.all(m.data == 0, axis=1).sum())
        assert theta.shape == (m.num_frames - 1 - zeros, body.num_joints, 3), name
        assert trans.shape == (len(theta), 3) and fps == 120.0
        assert np.all(np.isfinite(theta)) and np.all(np.isfinite(trans))
        assert r.meta["dropped_tpose_frame"] and r.meta["binding"] == 0
        assert r.meta["scale"] == pytest.approx(r.meta["leg_length_body_m"] / r.meta["leg_length_clip_m"])
    assert retargeted["07_12"].meta["zero_frames"] == [1] and retargeted["07_12"].num_frames == 262
    assert retargeted["09_10"].meta["zero_frames"] == [1, 2, 3, 4] and retargeted["09_10"].num_frames == 128


def test_feet_stay_near_the_floor(retargeted, body):
    beta = np.zeros(body.num_betas, np.float32)
    for name, r in retargeted.items():
        low = sole_heights(body, beta, aa_to_matrix(r.theta[::2]), r.trans[::2])
        # Lowest foot vertex per frame: ground contacts at 0 (the 5th percentile is put there), never
        # deep below it; over a walk one foot is always down, so the typical frame is near 0 too.
        assert abs(np.percentile(low, 5)) < 0.01, name
        assert low.min() > -0.05, (name, low.min())
        if name in WALKS:
            assert low.min() > -0.03 and np.median(low) < 0.06, (name, low.min(), np.median(low))


def test_runs_have_running_speed_and_face_where_they_go(clips, retargeted, body):
    rest = np.asarray(jb.joints(body, np.zeros(body.num_betas, np.float32)), np.float64)
    head, hips = body.joint_index("Head"), body.joint_index("Hips")
    for name in RUNS:
        m, r = clips[name], retargeted[name]
        keep = ~np.all(m.data == 0, axis=1)
        keep[0] = False
        raw = _horizontal_speed(m.root_positions[keep], m.fps).mean()
        assert 3.0 < raw < 5.0, (name, raw)  # the README's 3.5-3.7 m/s
        speed = _horizontal_speed(r.trans, r.fps).mean()
        assert speed == pytest.approx(raw * r.meta["scale"], rel=0.01)  # scaled to the body's legs
        assert 2.5 < speed < 5.0
        g, p = hostmath.forward_kinematics(body.parents, aa_to_matrix(r.theta).astype(np.float64), rest)
        assert np.all(p[:, head, 1] - p[:, hips, 1] > 0.45), name  # upright: head well above the pelvis
        forward = g[:, hips] @ np.array([0.0, 0.0, 1.0])  # the body faces +Z at rest
        travel = (r.trans[-1] - r.trans[0]) / np.linalg.norm(r.trans[-1] - r.trans[0])
        assert np.mean(forward @ travel) > 0.85, name


def test_binding_frame_reproduces_the_body_tpose(clips, body):
    r = retarget(clips["02_01"], body, drop_tpose=False, align=(), flat=(), floor="none")
    assert r.meta["binding"] == 0 and not r.meta["dropped_tpose_frame"]
    rot = aa_to_matrix(r.theta[0])
    np.testing.assert_allclose(rot, aa_to_matrix(np.asarray(body.tpose)), atol=2e-5)
    # With alignment, the binding frame's arm bones point where the clip's do (8 deg below horizontal).
    r2 = retarget(clips["02_01"], body, drop_tpose=False)
    rest = np.asarray(jb.joints(body, np.zeros(body.num_betas, np.float32)), np.float64)
    _, p = hostmath.forward_kinematics(body.parents, aa_to_matrix(r2.theta[:1]).astype(np.float64), rest)
    arm, fore = body.joint_index("LeftArm"), body.joint_index("LeftForeArm")
    d = p[0, fore] - p[0, arm]
    assert np.degrees(np.arctan2(-d[1], d[0])) == pytest.approx(8.0, abs=0.5)


def test_frozen_end_joints_keep_their_tpose(retargeted, body):
    r = retargeted["09_12"]  # a clip whose end joints are known to flip
    tpose = aa_to_matrix(np.asarray(body.tpose))
    rot = aa_to_matrix(r.theta)
    for name in r.meta["end_joints"]["joints"]:
        k = body.joint_index(name)
        np.testing.assert_allclose(rot[:, k], np.broadcast_to(tpose[k], rot[:, k].shape), atol=2e-5, err_msg=name)


def test_mirrored_clip_is_still_on_the_floor(retargeted, body):
    r = retargeted["07_01"]
    beta = np.zeros(body.num_betas, np.float32)
    th_m, tr_m = mirror(r.theta, r.trans, body)
    th2, tr2 = mirror(th_m, tr_m, body)
    np.testing.assert_array_equal(th2, r.theta)
    np.testing.assert_allclose(tr2, r.trans, atol=1e-6)
    low = sole_heights(body, beta, aa_to_matrix(r.theta[::4]), r.trans[::4])
    low_m = sole_heights(body, beta, aa_to_matrix(th_m[::4]), tr_m[::4])
    np.testing.assert_allclose(low_m, low, atol=2e-3)  # the body is symmetric: same heights, feet swapped


def test_joint_name_aliases_and_shapes(clips, body, retargeted):
    m = clips["09_10"]
    names = tuple(n.replace("HandIndex1", "HandFinger1") for n in body.joint_names)  # MakeHuman's spelling
    r = retarget(m, body.replace(joint_names=names))
    np.testing.assert_allclose(r.theta, retargeted["09_10"].theta, atol=1e-6)
    # A taller body (beta[0] ~ stature) gets a proportionally larger root path and still stands on the floor.
    beta = np.zeros(body.num_betas, np.float32)
    beta[0] = 2.0
    tall = retarget(m, body, beta)
    assert tall.meta["scale"] > retargeted["09_10"].meta["scale"] * 1.03
    low = sole_heights(body, beta, aa_to_matrix(tall.theta), tall.trans)
    assert abs(np.percentile(low, 5)) < 0.01
    with pytest.raises(InputError, match="joint names"):
        retarget(m, body.replace(joint_names=tuple(f"j{i}" for i in range(body.num_joints))))


def test_smpl_poses_on_an_smpl_rig_are_passed_through():
    k = 24
    tiny = Body(template=np.zeros((1, 3), np.float32), faces=np.zeros((0, 3), np.int32),
                shapedirs=np.zeros((1, 3, 1), np.float32), posedirs=np.zeros((1, 3, 0), np.float32),
                j_template=np.zeros((k, 3), np.float32), j_shapedirs=np.zeros((k, 3, 1), np.float32),
                weights=np.ones((1, k), np.float32) / k, parents=(-1,) + (0,) * (k - 1),
                joint_names=tuple(f"j{i}" for i in range(k)), meta=make_meta({"name": "tiny"}))
    rng = np.random.default_rng(0)
    seq = SMPLMotion(name="s", path="s.npz", theta=rng.normal(size=(6, 24, 3)).astype(np.float32),
                     trans=rng.normal(size=(6, 3)).astype(np.float32), betas=np.zeros(10, np.float32),
                     gender="neutral", fps=59.94, meta={"source": "s.npz"})
    theta, trans, fps = retarget(seq, tiny)
    np.testing.assert_array_equal(theta, seq.theta)
    np.testing.assert_array_equal(trans, seq.trans)
    assert fps == 59.94
    with pytest.raises(InputError, match="24-joint"):
        retarget(seq, tiny.replace(parents=(-1, 0), joint_names=("a", "b"), j_template=np.zeros((2, 3), np.float32)))


def test_preview_stage_writes_summary_and_images(tmp_path, clips, body):
    from experiments.run import main

    clip = CLIPS / "09_10.bvh.gz"
    rc = main(["motion", "--clip", str(clip), "--out", str(tmp_path), "--render", "--frames", "2",
               "--size", "48", "--seconds", "0.2", "--gif-fps", "10"])
    assert rc == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["frames"] == 13 and summary["fps"] == 60.0
    assert (tmp_path / "strip.png").stat().st_size > 0 and (tmp_path / "clip.gif").stat().st_size > 0
    saved = np.load(tmp_path / "motion.npz")
    assert saved["theta"].shape == (13, body.num_joints, 3)
