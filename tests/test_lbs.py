import jax
import jax.numpy as jnp
import numpy as np

from jsoft import body as jb
from jsoft.body.toy import toy_body
from reference import lbs_reference


def _pose(rng, k, scale=0.6):
    return (rng.normal(size=(k, 3)) * scale).astype(np.float32)


def test_zero_pose_is_shaped_template_plus_trans():
    b = toy_body(pose_correctives=True)
    beta = np.array([0.5, -1.0, 0.3, 2.0], np.float32)
    trans = np.array([0.3, -0.2, 1.5], np.float32)
    v = jb.skin(b, beta, np.zeros((b.num_joints, 3), np.float32), trans)
    expected = b.template + np.einsum("vcb,b->vc", b.shapedirs, beta) + trans
    np.testing.assert_allclose(np.asarray(v), expected, atol=1e-6)


def test_skin_matches_recursive_reference():
    rng = np.random.default_rng(0)
    b = toy_body(pose_correctives=True)
    beta = rng.normal(size=b.num_betas).astype(np.float32)
    theta, trans = _pose(rng, b.num_joints), rng.normal(size=3).astype(np.float32)
    joints = np.asarray(jb.joints(b, beta), np.float64)
    ref = lbs_reference(b.template.astype(np.float64), b.shapedirs.astype(np.float64), b.posedirs.astype(np.float64),
                        joints, b.parents, b.weights.astype(np.float64), beta, theta, trans)
    np.testing.assert_allclose(np.asarray(jb.skin(b, beta, theta, trans)), ref, atol=2e-5)


def test_unskin_inverts_skin_with_offsets():
    rng = np.random.default_rng(1)
    b = toy_body(pose_correctives=True)
    beta = rng.normal(size=b.num_betas).astype(np.float32)
    theta, trans = _pose(rng, b.num_joints, 0.4), rng.normal(size=3).astype(np.float32)
    offsets = (rng.normal(size=b.template.shape) * 0.01).astype(np.float32)
    posed = jb.skin(b, beta, theta, trans, offsets)
    rest = jb.unskin(b, beta, theta, trans, posed)
    np.testing.assert_allclose(np.asarray(rest), np.asarray(jb.rest_vertices(b, beta, theta, offsets)), atol=1e-5)
    recovered = jb.offsets_from_mesh(b, beta, theta, trans, posed)
    np.testing.assert_allclose(np.asarray(recovered), offsets, atol=1e-5)


def test_batched_over_frames_equals_loop_and_vmap():
    rng = np.random.default_rng(2)
    b = toy_body()
    beta = rng.normal(size=b.num_betas).astype(np.float32)
    theta = (rng.normal(size=(5, b.num_joints, 3)) * 0.5).astype(np.float32)
    trans = rng.normal(size=(5, 3)).astype(np.float32)
    batched = np.asarray(jb.skin(b, beta, theta, trans))
    loop = np.stack([np.asarray(jb.skin(b, beta, theta[t], trans[t])) for t in range(5)])
    vm = np.asarray(jax.vmap(lambda th, tr: jb.skin(b, beta, th, tr))(theta, trans))
    np.testing.assert_allclose(batched, loop, atol=1e-6)
    np.testing.assert_allclose(vm, loop, atol=1e-6)
    # Per-frame betas broadcast too (many avatars at once).
    betas = rng.normal(size=(5, b.num_betas)).astype(np.float32)
    many = np.asarray(jb.skin(b, betas, theta, trans))
    np.testing.assert_allclose(many[3], np.asarray(jb.skin(b, betas[3], theta[3], trans[3])), atol=1e-6)


def test_jit_and_gradients_finite():
    b = toy_body(pose_correctives=True)
    target = np.asarray(jb.skin(b, np.zeros(4, np.float32), np.full((7, 3), 0.1, np.float32), np.zeros(3, np.float32)))

    @jax.jit
    def loss(beta, theta, trans):
        return jnp.sum((jb.skin(b, beta, theta, trans) - target) ** 2)

    grads = jax.grad(loss, argnums=(0, 1, 2))(jnp.zeros(4), jnp.zeros((7, 3)), jnp.zeros(3))
    for g in grads:
        assert np.all(np.isfinite(np.asarray(g)))
    assert float(jnp.abs(grads[1]).sum()) > 0  # the zero pose is not a dead point
    gu = jax.grad(lambda th: jnp.sum(jb.unskin(b, jnp.zeros(4), th, jnp.zeros(3), jnp.asarray(target))))(jnp.zeros((7, 3)))
    assert np.all(np.isfinite(np.asarray(gu)))


def test_forward_kinematics_levels_and_bone_lengths():
    b = toy_body()
    assert jb.kinematic_levels(b.parents) == ((0,), (1, 3, 5), (2, 4, 6))
    rng = np.random.default_rng(3)
    theta = _pose(rng, b.num_joints)
    _, _, posed_joints = jb.joint_transforms(b, np.zeros(4, np.float32), theta, np.zeros(3, np.float32))
    pj = np.asarray(posed_joints)
    for j, p in enumerate(b.parents):
        if p >= 0:  # rigid bones keep their length
            np.testing.assert_allclose(np.linalg.norm(pj[j] - pj[p]), np.linalg.norm(b.j_template[j] - b.j_template[p]), atol=1e-6)
