"""Fitting shape and pose to meshes (jsoft.fit) on the tiny toy body: recovery, any placement, robustness."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jsoft import body as jb
from jsoft import fit
from jsoft.body.rotations import aa_to_matrix, geodesic_angle, matrix_to_aa
from jsoft.body.toy import toy_body
from jsoft.errors import InputError
from jsoft.fit import rig as fit_rig

T = 8  # every test uses this many frames and one chunk (retries too), so the compiled solves are shared
OPT = fit.FitOptions(chunk=T)


@pytest.fixture(scope="module")
def body():
    return toy_body(pose_correctives=True)


@pytest.fixture(scope="module")
def seq(body):
    return fit.synthetic_sequence(body, T, seed=1, amplitude=0.5)


def _angle_deg(theta_a, theta_b):
    return np.degrees(np.asarray(geodesic_angle(aa_to_matrix(jnp.asarray(theta_a)), aa_to_matrix(jnp.asarray(theta_b)))))


def test_recovers_known_shape_and_pose(body, seq):
    res = fit.fit_sequence(body, seq["meshes"], options=OPT)
    assert res.residual_mm.max() < 0.01
    np.testing.assert_allclose(res.beta, seq["beta"], atol=2e-3)
    assert _angle_deg(res.theta, seq["theta"]).max() < 0.1
    np.testing.assert_allclose(res.trans, seq["trans"], atol=1e-5)
    assert (res.status == fit.CONVERGED).all() and not res.flagged.any() and res.failed_frames == 0
    assert res.theta.shape == (T, body.num_joints, 3) and res.offsets.shape == (T, body.num_vertices, 3)
    assert np.abs(res.offsets).max() < 1e-4  # no soft tissue in these meshes


@pytest.mark.parametrize("rotvec", [(0.0, 3.0, 0.0), (3.1, 0.0, 0.2), (-1.2, 2.0, 2.5)])
def test_any_heading_and_placement(body, seq, rotvec):
    """A whole sequence rotated about the origin (turned round, upside down, oblique) and moved far away."""
    rot = aa_to_matrix(jnp.asarray(rotvec, jnp.float32))
    shift = np.array([40.0, -7.0, 12.0], np.float32)
    meshes = np.asarray(jnp.einsum("ij,tvj->tvi", rot, seq["meshes"])) + shift
    res = fit.fit_sequence(body, meshes, beta=seq["beta"], options=OPT)
    assert res.residual_mm.max() < 0.05 and not res.flagged.any()
    # The fitted root orientation is the rotated truth.
    root_true = np.asarray(matrix_to_aa(rot @ aa_to_matrix(jnp.asarray(seq["theta"][:, 0]))))
    assert _angle_deg(res.theta[:, 0], root_true).max() < 0.1
    assert _angle_deg(res.theta[:, 1:], seq["theta"][:, 1:]).max() < 0.1


def test_corrupted_frames_are_flagged_not_nan(body, seq):
    meshes = seq["meshes"].copy()
    meshes[3] = np.nan
    meshes[5] = meshes[5][np.random.default_rng(0).permutation(body.num_vertices)]  # scrambled vertices
    res = fit.fit_sequence(body, meshes, beta=seq["beta"], options=OPT)
    assert list(np.flatnonzero(res.flagged)) == [3, 5]
    assert res.retried[5] and np.isnan(res.residual_mm[3])
    for a in (res.theta, res.trans, res.offsets):
        assert np.all(np.isfinite(a))
    assert np.all(res.offsets[3] == 0)
    good = ~res.flagged
    assert res.residual_mm[good].max() < 0.05  # the frames after the bad ones are not thrown off
    assert _angle_deg(res.theta[good], seq["theta"][good]).max() < 0.1


def test_vertex_count_mismatch_names_both_counts(body, seq):
    with pytest.raises(InputError, match=rf"10 vertices but the body has {body.num_vertices}"):
        fit.fit_sequence(body, seq["meshes"][:, :10], options=OPT)
    with pytest.raises(InputError, match="shape"):
        fit.fit_sequence(body, seq["meshes"][..., :2], options=OPT)


def test_offsets_orthogonal_to_the_rig_are_extracted_exactly(body, seq):
    """Meshes LBS(v + Delta) with Delta's skinned displacement orthogonal to what pose (and, on the shape
    frame, shape) changes can do: the fit keeps the true parameters and Eq. 3 returns Delta itself."""
    rng = np.random.default_rng(3)
    rest = np.asarray(body.template)
    raw = 0.004 * np.sin(7 * rest[None, :, 1:2] + rng.uniform(0, 6, (T, 1, 3))) * np.cos(9 * rest[None, :, 0:1])
    delta = np.stack([np.asarray(fit.project_out_rig(body, seq["beta"], seq["theta"][t], seq["trans"][t], raw[t],
                                                     with_beta=t == 0)[0]) for t in range(T)]).astype(np.float32)
    meshes = np.asarray(jb.skin(body, seq["beta"], seq["theta"], seq["trans"], delta))
    res = fit.fit_sequence(body, meshes, options=OPT)
    assert np.abs(delta).max() > 2e-3
    assert np.abs(res.offsets - delta).max() < 5e-5
    np.testing.assert_allclose(res.beta, seq["beta"], atol=5e-3)


def test_analytic_pose_jacobian_matches_autodiff(body):
    rng = np.random.default_rng(4)
    k = body.num_joints
    rig = fit.make_rig(body, fit.select_vertices(body, 100))
    rest, joints = fit_rig.rest_pose(rig, jnp.asarray(rng.normal(size=body.num_betas), jnp.float32))
    rot0 = aa_to_matrix(jnp.asarray(rng.normal(size=(k, 3)) * 0.7, jnp.float32))
    y = (jnp.asarray(rng.normal(size=(k, 3)) * 200, jnp.float32), jnp.asarray(rng.normal(size=3) * 20, jnp.float32))
    args = (rig, rest, joints, rot0, jnp.zeros(3), jnp.zeros(rest.shape), 1.0)
    got = jax.jit(jax.jacfwd(lambda y: fit_rig.pose_residual(y, args)[0]))(y)
    want = jax.jit(jax.jacfwd(lambda y: fit_rig.pose_residual_autodiff(y, args)[0]))(y)
    for g, w in zip(got, want):
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), atol=2e-3 * float(jnp.abs(w).max()))


def test_strategies_agree(body, seq):
    base = fit.fit_sequence(body, seq["meshes"], beta=seq["beta"], options=OPT)
    for strategy in ("kabsch", "chunk"):
        res = fit.fit_sequence(body, seq["meshes"], beta=seq["beta"], options=fit.FitOptions(chunk=T, strategy=strategy))
        assert res.residual_mm.max() < 0.05
        assert _angle_deg(res.theta, base.theta).max() < 0.1


def test_noise_and_soft_tissue_accuracy(body):
    """1 mm noise and smooth soft-tissue bumps: residual near the noise level, offsets recovered to about
    the noise, and the evaluation's absorbed fraction close to its linear prediction."""
    s = fit.synthetic_sequence(body, T, seed=2, offsets_mm=8.0)
    res = fit.fit_sequence(body, s["meshes"], beta=s["beta"], options=OPT)
    acc = fit.evaluate(body, res, s, span_frames=4)
    assert acc["offset_error_mm_mean"] < acc["offset_true_mm_mean"]
    assert abs(acc["absorbed_fraction"] - acc["rig_span_fraction"]) < 0.1
    noisy = s["meshes"] + np.random.default_rng(5).normal(size=s["meshes"].shape).astype(np.float32) * 1e-3
    res = fit.fit_sequence(body, noisy, beta=s["beta"], options=OPT)
    assert 1.0 < np.mean(res.residual_mm) < 2.0  # E|n| = 1.6 mm for 1 mm isotropic noise
    assert not res.flagged.any()


def test_body_loaded_from_an_smpl_pickle(tmp_path):
    """Any Body works, e.g. one read from an SMPL-layout .pkl (its rig unknown to the region painter, so
    soft weighting falls back to uniform weights)."""
    from smpl_files import write_smpl_pkl

    write_smpl_pkl(tmp_path / "model.pkl")
    body = jb.load(tmp_path / "model.pkl")
    s = fit.synthetic_sequence(body, T, seed=7)
    weights = fit.soft_weights(body, 0.1)
    res = fit.fit_sequence(body, s["meshes"], options=OPT, vertex_weights=weights)
    assert res.residual_mm.max() < 0.05 and not res.flagged.any()
    np.testing.assert_allclose(res.beta, s["beta"], atol=5e-3)
