import jax
import numpy as np
import pytest

import jsoft.body as jb
from jsoft.body.toy import TOY_JOINTS, TOY_MIRROR_JOINTS, toy_body
from jsoft.motion import mirror, mirror_joint_map

M = np.diag([-1.0, 1.0, 1.0])


def _pose(rng, t, k, scale=0.5):
    return (rng.normal(scale=scale, size=(t, k, 3))).astype(np.float32), rng.normal(scale=0.3, size=(t, 3)).astype(np.float32)


def test_mirror_twice_is_identity():
    rng = np.random.default_rng(0)
    body = toy_body()
    theta, trans = _pose(rng, 5, body.num_joints)
    th2, tr2 = mirror(*mirror(theta, trans, body), body)
    np.testing.assert_array_equal(th2, theta)
    np.testing.assert_allclose(tr2, trans, atol=1e-7)
    # Also with a pelvis off the plane (non-symmetric J0): the correction cancels on the second pass.
    th3, tr3 = mirror(*mirror(theta, trans, body, pelvis=(0.02, 0.9, 0.0)), body, pelvis=(0.02, 0.9, 0.0))
    np.testing.assert_allclose(tr3, trans, atol=1e-6)


def test_skinning_the_mirrored_pose_mirrors_the_mesh():
    rng = np.random.default_rng(1)
    body = toy_body()
    beta = rng.normal(size=body.num_betas).astype(np.float32)
    theta, trans = _pose(rng, 3, body.num_joints)
    th_m, tr_m = mirror(theta, trans, body, beta)
    skin = jax.jit(jb.skin)
    v = np.asarray(skin(body, beta, theta, trans))
    v_m = np.asarray(skin(body, beta, th_m, tr_m))
    mv = np.asarray(body.mirror_vertices)
    np.testing.assert_allclose(v_m, v[:, mv] @ M, atol=2e-5)


def test_reflected_rotation_matches_m_r_m():
    from jsoft.motion._batch import aa_to_matrix  # jitted once, shared with the package

    rng = np.random.default_rng(2)
    aa = rng.normal(size=(10, 3)).astype(np.float32)
    th_m, _ = mirror(aa[:, None], None, mirror_joints=[0])
    np.testing.assert_allclose(aa_to_matrix(th_m[:, 0]), M @ aa_to_matrix(aa) @ M, atol=1e-6)


def test_mirror_maps_from_names():
    assert tuple(mirror_joint_map(TOY_JOINTS)) == TOY_MIRROR_JOINTS
    cmu = ["Hips", "LHipJoint", "LeftUpLeg", "RHipJoint", "RightUpLeg", "LowerBack", "LThumb", "RThumb", "Head"]
    assert list(mirror_joint_map(cmu)) == [0, 3, 4, 1, 2, 5, 7, 6, 8]
    smpl = ["pelvis", "left_hip", "right_hip", "spine1", "left_collar", "right_collar"]
    assert list(mirror_joint_map(smpl)) == [0, 2, 1, 3, 5, 4]
    with pytest.raises(ValueError):
        mirror(np.zeros((1, 3, 3)), None, mirror_joints=[1, 2, 0])


def test_default_body_mirror_map_matches_names():
    try:
        body = jb.default()
    except Exception as err:  # the embedded body is built by another issue; its absence is not this test's concern
        pytest.skip(f"default body unavailable: {err}")
    np.testing.assert_array_equal(np.asarray(body.mirror_joints), mirror_joint_map(body.joint_names))
