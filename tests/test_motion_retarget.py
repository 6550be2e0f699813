"""Retargeting the shipped CMU clips (jsoft/motion/clips) onto the default body (skips without the body asset)."""
import dataclasses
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


def smpl_like_body(family: str) -> Body:
    """A small body of an SMPL family with SMPL's average rest joints (4 vertices per joint, each skinned
    to its joint; feet vertices reach 8 cm below the ankles), named like smplx names the family."""
    from jsoft.motion.amass import FAMILY_JOINTS, family_parents
    from jsoft.motion.retarget import SMPL_REST_APPROX

    parents = family_parents(family)
    joints = np.zeros((len(parents), 3))
    joints[:22] = SMPL_REST_APPROX
    for j in range(22, len(parents)):  # hand, jaw, eye and finger joints: short steps from the parent
        joints[j] = joints[parents[j]] + (np.sign(joints[parents[j], 0]) * 0.03, 0.0, 0.01)
    k = len(parents)
    template = np.repeat(joints, 4, axis=0) + np.tile([[0.0, -0.02, 0], [0.02, 0, 0], [0, 0, 0.02], [0, -0.08, 0.05]], (k, 1))
    weights = np.repeat(np.eye(k), 4, axis=0)
    return Body(template=template.astype(np.float32), faces=np.arange(3 * k, dtype=np.int32).reshape(-1, 3) % (4 * k),
                shapedirs=np.zeros((4 * k, 3, 2), np.float32), posedirs=np.zeros((4 * k, 3, 0), np.float32),
                j_template=joints.astype(np.float32), j_shapedirs=np.zeros((k, 3, 2), np.float32),
                weights=weights.astype(np.float32), parents=parents, joint_names=FAMILY_JOINTS[family],
                meta=make_meta({"name": f"{family}-like", "model": family}))


def _sequence(family="smplh", t=6, seed=0):
    rng = np.random.default_rng(seed)
    k = {"smpl": 24, "smplh": 52, "smplx": 55}[family]
    return SMPLMotion(name="s", path="s.npz", theta=rng.normal(scale=0.3, size=(t, k, 3)).astype(np.float32),
                      trans=rng.normal(size=(t, 3)).astype(np.float32), betas=np.zeros(16, np.float32),
                      gender="neutral", fps=59.94, meta={"source": "s.npz"}, family=family,
                      pelvis=np.array([0.0, -0.24, 0.028], np.float32))


def test_smpl_family_poses_on_smpl_family_bodies():
    seq = _sequence("smplh")
    theta, trans, fps = retarget(seq, smpl_like_body("smplh"))  # same family: passed through
    np.testing.assert_array_equal(theta, seq.theta)
    np.testing.assert_array_equal(trans, seq.trans)
    assert fps == 59.94
    r = retarget(seq, smpl_like_body("smpl"))  # another family: an explicit conversion by joint name
    assert r.theta.shape == (6, 24, 3) and "SMPL+H -> SMPL by joint name" in r.meta["retarget"]
    np.testing.assert_array_equal(r.theta[:, :22], seq.theta[:, :22])
    # The posed pelvis stays where the sequence has it: pelvis + trans = J0' + trans'.
    j0 = np.asarray(jb.joints(smpl_like_body("smpl"), np.zeros(2, np.float32)))[0]
    np.testing.assert_allclose(r.trans + j0, seq.trans + seq.pelvis, atol=1e-5)
    rx = retarget(_sequence("smplx"), smpl_like_body("smplh"))
    assert "betas are not used" in rx.meta["retarget"] and rx.theta.shape == (6, 52, 3)


def test_amass_poses_drive_the_cmu_rig_body(body):
    """A walk-like SMPL+H sequence (Y up after load_amass) on the default body: upright, facing where
    the sequence faces, its rest pose giving the body's aligned T-pose, feet on the floor."""
    t = 40
    theta = np.zeros((t, 52, 3), np.float32)
    phase = np.linspace(0, 4 * np.pi, t)
    theta[:, 1, 0], theta[:, 2, 0] = 0.4 * np.sin(phase), -0.4 * np.sin(phase)  # hips swing about x
    theta[:, 4, 0], theta[:, 5, 0] = 0.3 * (1 + np.cos(phase)), 0.3 * (1 - np.cos(phase))  # knees bend
    trans = np.stack([np.zeros(t), np.full(t, 0.7), np.linspace(0, 1.5, t)], 1).astype(np.float32)
    seq = SMPLMotion(name="walk", path="walk.npz", theta=theta, trans=trans, betas=np.zeros(16, np.float32),
                     gender="female", fps=30.0, meta={"source": "walk.npz"}, family="smplh")
    r = retarget(seq, body)
    assert r.theta.shape == (t, body.num_joints, 3) and r.fps == 30.0 and r.joint_names == body.joint_names
    assert set(r.meta["aligned_joints"]) >= {"LeftUpLeg", "LeftLeg", "LeftArm", "LeftForeArm"}
    rest = np.asarray(jb.joints(body, np.zeros(body.num_betas, np.float32)), np.float64)
    g, p = hostmath.forward_kinematics(body.parents, aa_to_matrix(r.theta).astype(np.float64), rest)
    hips, head = body.joint_index("Hips"), body.joint_index("Head")
    assert np.all(p[:, head, 1] - p[:, hips, 1] > 0.45)
    np.testing.assert_allclose(g[:, hips] @ np.array([0.0, 0.0, 1.0]), np.tile([0.0, 0.0, 1.0], (t, 1)), atol=1e-5)
    # Thighs follow the hip swing: a turn of the left hip by +x about X swings the knee back (-z), as on SMPL.
    knee, hip = body.joint_index("LeftLeg"), body.joint_index("LeftUpLeg")
    swing = p[:, knee, 2] - p[:, hip, 2]
    assert np.corrcoef(swing, -np.sin(phase))[0, 1] > 0.9
    # The SMPL rest pose's arm bones (SMPL_REST_APPROX: shoulder -> elbow) are where the body's point.
    from jsoft.motion.retarget import SMPL_REST_APPROX

    still = retarget(dataclasses.replace(seq, theta=np.zeros_like(theta)), body, floor="none")
    _, p0 = hostmath.forward_kinematics(body.parents, aa_to_matrix(still.theta[:1]).astype(np.float64), rest)
    d_body = p0[0, body.joint_index("LeftForeArm")] - p0[0, body.joint_index("LeftArm")]
    d_smpl = SMPL_REST_APPROX[18] - SMPL_REST_APPROX[16]
    assert np.dot(d_body, d_smpl) / np.linalg.norm(d_body) / np.linalg.norm(d_smpl) > 0.9999
    low = sole_heights(body, np.zeros(body.num_betas, np.float32), aa_to_matrix(r.theta), r.trans)
    assert abs(np.percentile(low, 5)) < 0.01
    # An SMPL+H source body with those same rest joints gives the same result; an SMPL-X body is refused.
    exact = retarget(seq, body, source_body=smpl_like_body("smplh"))
    np.testing.assert_allclose(exact.theta, r.theta, atol=1e-5)
    assert exact.meta["source_rest"].startswith("joints of the given source body")
    with pytest.raises(InputError, match="shape space"):
        retarget(seq, body, source_body=smpl_like_body("smplx"))
    # Travel: 1.5 m forward, scaled by leg length.
    assert r.trans[-1, 2] - r.trans[0, 2] == pytest.approx(1.5 * r.meta["scale"], rel=1e-4)


def test_cmu_bvh_onto_an_smpl_body(clips):
    smplh = smpl_like_body("smplh")
    r = retarget(clips["09_10"], smplh)
    assert r.theta.shape[1:] == (52, 3) and np.all(np.isfinite(r.theta))
    assert "left_hip" in r.meta["aligned_joints"] and "left_elbow" in r.meta["aligned_joints"]
    rest = np.asarray(jb.joints(smplh, np.zeros(2, np.float32)), np.float64)
    g, p = hostmath.forward_kinematics(smplh.parents, aa_to_matrix(r.theta).astype(np.float64), rest)
    assert np.all(p[:, 15, 1] - p[:, 0, 1] > 0.45)  # head above the pelvis: upright
    speed = _horizontal_speed(r.trans, r.fps).mean()
    assert 2.5 < speed < 5.0  # a run, scaled to the SMPL legs
    low = sole_heights(smplh, np.zeros(2, np.float32), aa_to_matrix(r.theta[::4]), r.trans[::4])
    assert abs(np.percentile(low, 5)) < 0.01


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
