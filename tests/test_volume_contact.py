"""Body-body contact of the volume model (jsoft.sim.volume.contact) against hand computations, and on the
default body against its own skinning."""
import jax.numpy as jnp
import numpy as np

from jsoft.body import default
from jsoft.body.geometry import vertex_normals
from jsoft.body.lbs import skin
from jsoft.sim.simulator import Job, collect
from jsoft.sim.volume import VolumeConfig, VolumeSimulator, contact
from jsoft.body.regions import contact_parts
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
    partners = ((jnp.array([[1], [1]]), jnp.broadcast_to(up, (2, 1, 3)), jnp.array([[True], [False]])),)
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


def test_both_directions_close_the_gap_once():
    x = jnp.array([[0.0, -0.004, 0.0], [0.0, 0.004, 0.0]])[..., None]  # A below B's skin, B above A's
    pairs = contact.Pairs(jnp.arange(2, dtype=jnp.int32), jnp.zeros((1, 3), jnp.int32),
                          (jnp.array([0], jnp.int32), jnp.array([1], jnp.int32)),
                          (jnp.array([1], jnp.int32), jnp.array([0], jnp.int32)), ())
    partners = ((jnp.array([[1]]), jnp.array([[[0.0, 1.0, 0.0]]]), jnp.array([[True]])),
                (jnp.array([[0]]), jnp.array([[[0.0, -1.0, 0.0]]]), jnp.array([[True]])))
    out = np.asarray(contact.push(x, x[:0], pairs, partners))[..., 0]
    np.testing.assert_allclose(out, 0.0, atol=1e-7)  # each moved 4 mm: touching, not overshooting


def test_frame_partners_are_the_nearest_other_part_vertex_with_its_normal():
    body = default()
    pairs = contact.pairs_of(body, np.arange(body.num_vertices))
    parts = contact_parts(body)
    assert len(pairs.probe) == 2 * len(parts) == 4
    rest = np.asarray(body.template, np.float32)
    xh = jnp.asarray(rest)[..., None]  # (V, 3, 1): solver node k = skin vertex k
    got = contact.frame_partners(pairs, xh, gate=10.0)
    normals = np.asarray(vertex_normals(rest, body.faces))
    for probe, surface, barred, (partner, normal, active) in zip(pairs.probe, pairs.surface, pairs.barred, got):
        p, q = np.asarray(probe), np.asarray(surface)
        d = np.where(np.asarray(barred), np.inf, np.linalg.norm(rest[p][:, None] - rest[q][None], axis=-1))
        np.testing.assert_array_equal(np.asarray(partner)[:, 0], q[np.argmin(d, 1)])
        np.testing.assert_allclose(np.asarray(normal)[:, 0], normals[q[np.argmin(d, 1)]], atol=1e-5)
        assert np.asarray(active).all()
    assert np.asarray(pairs.barred[2]).any()  # the top of the shoulder: arm and torso meet
    near = contact.frame_partners(pairs, xh)  # the default 8 cm gate: the rest pose's thighs are apart
    assert not np.asarray(near[0][2]).all() and np.asarray(near[0][2]).any()
    for probe, (partner, normal, active) in zip(pairs.probe, near):  # and nothing touches at rest
        depth = -np.sum((rest[np.asarray(probe)] - rest[np.asarray(partner)[:, 0]]) * np.asarray(normal)[:, 0], -1)
        assert not (np.asarray(active)[:, 0] & (depth > 0)).any()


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
    partners = ((jnp.array([[1]]), jnp.array([[[0.0, 1.0, 0.0]]]), jnp.array([[True]])),)
    pairs = _pairs([0], [1], 2)
    out = np.asarray(contact.push(x, x[:0], pairs, partners, pin=jnp.array([[1.0], [0.0]])))[..., 0]
    np.testing.assert_allclose(out[:, 1], [-0.009, 0.0], atol=1e-7)  # pinned: stays for the skinning
    out = np.asarray(contact.push(x, x[:0], pairs, partners, pin=jnp.array([[0.5], [0.0]])))[..., 0]
    np.testing.assert_allclose(out[0, 1], -0.009 + 0.009 / 3, atol=1e-7)  # share 0.5 / (0.5 + 1)
    back = ((jnp.array([[0]]), jnp.array([[[0.0, -1.0, 0.0]]]), jnp.array([[True]])),)  # node 1 into node 0's side
    out = np.asarray(contact.push(x, x[:0], _pairs([1], [0], 2), back, pin=jnp.array([[1.0], [0.0]])))[..., 0]
    np.testing.assert_allclose(out[1, 1], -0.009, atol=1e-7)  # its partner, probing it, moves the whole way
