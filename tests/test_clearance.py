"""Limb clearance of retargeted motion (jsoft.motion.clearance), judged by the independent contact measure
(`checks.contact_depths`: winding numbers and face planes of the skinned mesh)."""
import numpy as np

from jsoft.body import default, hostmath
from jsoft.body.lbs import skin
from jsoft.body.regions import contact_parts
from jsoft.body.toy import toy_body
from jsoft.motion import clear_limbs
from jsoft.sim.volume.checks import contact_depths


def _depth(body, beta, theta, pair):
    v = np.asarray(skin(body, beta, theta, np.zeros((len(theta), 3), np.float32)))
    return contact_depths(v, body.faces, {pair: contact_parts(body)[pair]}, {pair: contact_parts(body, 0)[pair]})[pair]


def _turned(theta_a, theta_b) -> np.ndarray:
    """(T,) degrees between two series of axis-angle rotations (T, 3)."""
    ra, rb = hostmath.rodrigues(theta_a), hostmath.rodrigues(theta_b)
    cos = (np.einsum("tij,tij->t", ra, rb) - 1.0) / 2.0
    return np.rad2deg(np.arccos(np.clip(cos, -1.0, 1.0)))


def test_arms_sunk_into_the_torso_are_swung_out_smoothly_and_only_where_needed():
    body = default()
    beta = np.zeros(body.num_betas, np.float32)
    names = list(body.joint_names)
    arms = [names.index("LeftArm"), names.index("RightArm")]
    theta = np.zeros((120, body.num_joints, 3), np.float32)
    for k, sign in zip(arms, (-1.0, 1.0)):  # 20 degrees towards the body (clear), then 50 (into the torso)
        theta[:60, k, 2], theta[60:, k, 2] = sign * np.deg2rad(20.0), sign * np.deg2rad(50.0)
    out, meta = clear_limbs(body, beta, theta, np.zeros((120, 3), np.float32), 60.0)
    before, after = _depth(body, beta, theta[[30, 100]], "arm_torso"), _depth(body, beta, out[[30, 100]], "arm_torso")
    assert before[0] == 0.0 and before[1] > 0.03  # 34 mm deep under LBS
    assert after[1] < 0.01 and after[0] == 0.0
    changed = np.flatnonzero(np.abs(out - theta).max(axis=(1, 2)) > 0)
    # the ramp starts at most 0.5 s before the contact (hold 0.25 s and its smoothing); only the two arm joints
    assert changed.min() > 30 and (np.abs(out - theta).max(axis=(0, 2)) > 0).sum() == 2
    turn = _turned(theta[:, arms[0]], out[:, arms[0]])
    assert 5.0 < turn[100] < 20.0 and 5.0 < meta["left_arm_deg"] < 20.0
    assert np.abs(np.diff(turn, 2)).max() < 1.0  # a smoothed ramp (the raw step would be ~12 deg in one frame)


def test_crossed_thighs_are_parted_symmetrically():
    body = default()
    beta = np.zeros(body.num_betas, np.float32)
    names = list(body.joint_names)
    legs = [names.index("LeftUpLeg"), names.index("RightUpLeg")]
    theta = np.zeros((40, body.num_joints, 3), np.float32)
    theta[:, legs[0], 2], theta[:, legs[1], 2] = -np.deg2rad(14.0), np.deg2rad(14.0)
    out, meta = clear_limbs(body, beta, theta, np.zeros((40, 3), np.float32), 60.0)
    assert _depth(body, beta, theta[20:21], "thighs")[0] > 0.02
    assert _depth(body, beta, out[20:21], "thighs")[0] < 0.008
    left, right = _turned(theta[:, legs[0]], out[:, legs[0]]), _turned(theta[:, legs[1]], out[:, legs[1]])
    np.testing.assert_allclose(left, right, atol=1e-3)  # half the angle each
    assert meta["thighs_deg"] > 2.0


def test_a_body_without_arms_and_a_clear_motion_are_left_alone():
    body = toy_body()
    beta = np.zeros(body.num_betas, np.float32)
    theta = np.zeros((10, body.num_joints, 3), np.float32)
    out, meta = clear_limbs(body, beta, theta, np.zeros((10, 3), np.float32), 60.0)
    np.testing.assert_array_equal(out, theta)
    assert meta["frames"] == 0.0 and "left_arm_deg" not in meta
