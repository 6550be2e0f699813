"""Body-body contact of the volume model (jsoft.sim.volume.contact) against hand computations, and on the
default body against its own skinning."""
import jax.numpy as jnp
import numpy as np
import pytest

from jsoft.body import default, hostmath
from jsoft.body.geometry import vertex_normals
from jsoft.body.lbs import skin
from jsoft.sim.simulator import Job, collect
from jsoft.sim.volume import VolumeConfig, VolumeSimulator, contact
from jsoft.body.regions import contact_parts, tissue_contact_parts
from jsoft.sim.volume.checks import contact_depths


def _pairs(probe, surface, num_nodes):
    """Pairs whose skin vertex k is solver node k (faces unused by `push`)."""
    return contact.Pairs(jnp.arange(num_nodes, dtype=jnp.int32), jnp.zeros((1, 3), jnp.int32),
                         (jnp.asarray(probe, jnp.int32),), (jnp.asarray(surface, jnp.int32),), ())


def test_push_moves_a_probe_by_its_share_of_the_penetration():
    up = jnp.array([0.0, 1.0, 0.0])
    # Node 0 sits 8 mm behind node 1's plane (normal +y); node 2 is 5 cm away, inactive.
    x = jnp.array([[0.0, -0.008, 0.0], [0.001, 0.0, 0.0], [0.0, -0.05, 0.0]])[..., None]  # (3, 3, N=1)
    pairs = _pairs([0, 2], [1], 3)
    partners = ((jnp.array([[1], [1]]), jnp.broadcast_to(up, (2, 1, 3)), jnp.array([[True], [False]]),
                 jnp.zeros((2, 1))),)
    out = np.asarray(contact.push(x, x[:0], pairs, partners))[..., 0]
    # both simulated: the probe moves half (the partner moves its half as the probe of the other direction)
    np.testing.assert_allclose(out[0], [0.0, -0.004, 0.0], atol=1e-7)
    np.testing.assert_allclose(out[1:], np.asarray(x)[1:, :, 0], atol=0)  # the surface node and the inactive one
    # node 1 kinematic (solver index >= n_f): the probe moves the whole way
    free, kin = x[jnp.array([0, 2])], x[1:2]
    pairs = contact.Pairs(jnp.array([0, 2, 1], jnp.int32), jnp.zeros((1, 3), jnp.int32),
                          (jnp.array([0, 2], jnp.int32),), (jnp.array([1], jnp.int32),), ())
    out = np.asarray(contact.push(free, kin, pairs, ((jnp.array([[2], [2]]),) + partners[0][1:],)))[..., 0]
    np.testing.assert_allclose(out[0], [0.0, 0.0, 0.0], atol=1e-7)
    # outside the plane: nothing moves
    apart = x.at[0, 1].set(0.004)
    np.testing.assert_allclose(np.asarray(contact.push(apart, x[:0], _pairs([0, 2], [1], 3), partners)),
                               np.asarray(apart), atol=0)
    # an allowance of 3 mm (the pair's rest-pose depth): only the 5 mm beyond it is penetration
    allowed = (partners[0][:3] + (jnp.array([[0.003], [0.0]]),),)
    out = np.asarray(contact.push(x, x[:0], _pairs([0, 2], [1], 3), allowed))[..., 0]
    np.testing.assert_allclose(out[0], [0.0, -0.008 + 0.0025, 0.0], atol=1e-7)


def test_both_directions_close_the_gap_once():
    x = jnp.array([[0.0, -0.004, 0.0], [0.0, 0.004, 0.0]])[..., None]  # A below B's skin, B above A's
    pairs = contact.Pairs(jnp.arange(2, dtype=jnp.int32), jnp.zeros((1, 3), jnp.int32),
                          (jnp.array([0], jnp.int32), jnp.array([1], jnp.int32)),
                          (jnp.array([1], jnp.int32), jnp.array([0], jnp.int32)), ())
    partners = ((jnp.array([[1]]), jnp.array([[[0.0, 1.0, 0.0]]]), jnp.array([[True]]), jnp.zeros((1, 1))),
                (jnp.array([[0]]), jnp.array([[[0.0, -1.0, 0.0]]]), jnp.array([[True]]), jnp.zeros((1, 1))))
    out = np.asarray(contact.push(x, x[:0], pairs, partners))[..., 0]
    np.testing.assert_allclose(out, 0.0, atol=1e-7)  # each moved 4 mm: touching, not overshooting


def test_frame_partners_are_the_nearest_other_part_vertex_with_its_normal_and_rest_allowance():
    body = default()
    rest = np.asarray(body.template, np.float32)
    xh = jnp.asarray(rest)[..., None]  # (V, 3, 1): solver node k = skin vertex k
    normals = np.asarray(vertex_normals(rest, body.faces))
    for allowance in (False, True):
        pairs = contact.pairs_of(body, np.arange(body.num_vertices), allowance=allowance)
        assert len(pairs.probe) == 2 * len(contact_parts(body)) == 4
        got = contact.frame_partners(pairs, xh, gate=10.0)
        for probe, surface, bar, (partner, normal, active, allow) in zip(pairs.probe, pairs.surface, pairs.allow, got):
            p, q = np.asarray(probe), np.asarray(surface)
            dist = np.linalg.norm(rest[p][:, None] - rest[q][None], axis=-1)
            rest_depth = -np.einsum("pqc,qc->pq", rest[p][:, None] - rest[q][None], normals[q])
            behind = (rest_depth > 0) & (dist < 0.08)  # the plane test fires in the rest pose
            if not allowance:  # barred: never a partner
                dist = np.where(behind, np.inf, dist)
            j = np.argmin(dist, 1)
            np.testing.assert_array_equal(np.asarray(partner)[:, 0], q[j])
            np.testing.assert_allclose(np.asarray(normal)[:, 0], normals[q[j]], atol=1e-5)
            assert np.asarray(active).all()
            want = np.where(behind, rest_depth, 0.0)[np.arange(len(p)), j] if allowance else 0.0
            np.testing.assert_allclose(np.asarray(allow)[:, 0], want, atol=2e-5)
        # the top of the shoulder: arm and torso meet at an angle
        assert np.isinf(pairs.allow[2]).any() if not allowance else np.asarray(pairs.allow[2]).max() > 0.005
        near = contact.frame_partners(pairs, xh)  # the default 8 cm gate: the rest pose's thighs are apart
        assert not np.asarray(near[0][2]).all() and np.asarray(near[0][2]).any()
    tissue = contact.pairs_of(body, np.arange(body.num_vertices), tissue=True, allowance=True)
    assert len(tissue.probe) == 8  # and breast / torso, belly / thigh, both ways
    x = jnp.asarray(rest)[..., None]
    for pairs in (pairs, tissue):  # nothing is pushed in the rest pose
        np.testing.assert_allclose(np.asarray(contact.push(x, x[:0], pairs, contact.frame_partners(pairs, xh))),
                                   np.asarray(x), atol=1e-6)


def test_a_batch_of_shapes_keeps_each_shapes_allowance():
    """A heavy belly overhangs the groin in its own rest pose, not in the mean shape's: with the
    allowance each shape's is its own, so neither rest pose is pushed in one stacked batch (and the
    mean shape's allowance would push the heavy one: why tissue_contact needs contact_allowance)."""
    body = default()
    beta = np.zeros(body.num_betas)
    beta[:2] = [-0.8, -2.5]
    rests = [np.asarray(body.template, np.float64), hostmath.shaped(body, beta)]
    each = [contact.pairs_of(body, np.arange(body.num_vertices), r, tissue=True, allowance=True) for r in rests]
    both = contact.stack(each)
    xh = jnp.asarray(np.stack(rests, -1), jnp.float32)  # (V, 3, 2)
    out = contact.push(xh, xh[:0], both, contact.frame_partners(both, xh))
    np.testing.assert_allclose(np.asarray(out), np.asarray(xh), atol=1e-6)
    wrong = contact.frame_partners(each[0], xh[..., 1:])  # the heavy rest judged by the mean shape's allowance
    assert np.abs(np.asarray(contact.push(xh[..., 1:], xh[:0, :, 1:], each[0], wrong)) - np.asarray(xh[..., 1:])).max() > 1e-3


def test_the_default_body_keeps_its_thighs_apart_where_its_skinning_crosses_them():
    """Thighs swung inwards by 12 degrees each: LBS sinks one thigh 6.6 mm into the other (2.4 cm at 14
    degrees, more than the crotch's 1 cm base layer can take: `contact`'s docstring); the simulated skin
    with contact stays below 1.5 mm, the same engine without contact does not."""
    body = default()
    beta = np.zeros(body.num_betas, np.float32)
    frames = 50
    theta = np.zeros((frames, body.num_joints, 3), np.float32)
    ramp = np.clip(np.arange(frames) / 20.0, 0.0, 1.0)
    names = list(body.joint_names)
    for name, sign in (("LeftUpLeg", -1.0), ("RightUpLeg", 1.0)):
        theta[:, names.index(name), 2] = sign * np.deg2rad(12.0) * ramp
    trans = np.zeros((frames, 3), np.float32)
    parts, surfaces = {"thighs": contact_parts(body)["thighs"]}, {"thighs": contact_parts(body, 0)["thighs"]}
    lbs = np.asarray(skin(body, beta, theta[-5:], trans[-5:]))
    deep = contact_depths(lbs, body.faces, parts, surfaces)["thighs"].max()
    assert deep > 0.005
    got, still = {}, np.zeros_like(theta)
    for on in (True, False):
        sim = VolumeSimulator(body, VolumeConfig(body_contact=on, chunk=25, burn_in=5), batch=2)
        out = collect(sim.stream([Job("adducted", beta, theta, trans), Job("still", beta, still, trans)]), 2,
                      body.num_vertices)
        got[on] = contact_depths(out[0].vertices[-5:], body.faces, parts, surfaces)["thighs"].max()
        assert np.abs(out[1].offsets).max() < 1e-4  # the rest pose stays still with contact too
    assert got[True] < 0.0015 and got[False] > 0.8 * deep, (deep, got)


def test_a_crease_pinned_probe_leaves_the_move_to_its_partner():
    x = jnp.array([[0.0, -0.009, 0.0], [0.0, 0.0, 0.0]])[..., None]
    partners = ((jnp.array([[1]]), jnp.array([[[0.0, 1.0, 0.0]]]), jnp.array([[True]]), jnp.zeros((1, 1))),)
    pairs = _pairs([0], [1], 2)
    out = np.asarray(contact.push(x, x[:0], pairs, partners, pin=jnp.array([[1.0], [0.0]])))[..., 0]
    np.testing.assert_allclose(out[:, 1], [-0.009, 0.0], atol=1e-7)  # pinned: stays for the skinning
    out = np.asarray(contact.push(x, x[:0], pairs, partners, pin=jnp.array([[0.5], [0.0]])))[..., 0]
    np.testing.assert_allclose(out[0, 1], -0.009 + 0.009 / 3, atol=1e-7)  # share 0.5 / (0.5 + 1)
    back = ((jnp.array([[0]]), jnp.array([[[0.0, -1.0, 0.0]]]), jnp.array([[True]]), jnp.zeros((1, 1))),)  # node 1 into node 0's side
    out = np.asarray(contact.push(x, x[:0], _pairs([1], [0], 2), back, pin=jnp.array([[1.0], [0.0]])))[..., 0]
    np.testing.assert_allclose(out[1, 1], -0.009, atol=1e-7)  # its partner, probing it, moves the whole way


def test_the_tissue_pairs_lie_where_anatomy_puts_them_and_need_the_allowance():
    body = default()
    rest = np.asarray(body.template)
    faces = np.asarray(body.faces)
    parts = tissue_contact_parts(body)
    breasts, below = parts["breast_torso"]
    belly, thighs = parts["belly_thigh"]
    assert rest[breasts, 1].min() > rest[below, 1].mean()  # the breasts above the belly and flanks
    assert (rest[belly, 2] > 0).all() and rest[belly, 1].min() > rest[thighs, 1].mean()  # belly in front, above
    for a, b in parts.values():  # no face joins the two sides (the seams are left out)
        assert a.any() and b.any() and not (a[faces].any(1) & b[faces].any(1)).any()
    with pytest.raises(ValueError, match="contact_allowance"):
        VolumeConfig(tissue_contact=True)
