"""Volumetric flesh model (jsoft.sim.volume): geometry checks and physics against independent truths."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jsoft.body import lbs
from jsoft.body.toy import toy_body
from jsoft.errors import InputError
from jsoft.sim.core import GRAVITY
from jsoft.sim.simulator import Job
from jsoft.sim.volume import VolumeConfig, VolumeSimulator, pd, system, tets


def grid(n: int = 3, size: float = 0.1):
    """A flat (n+1)^2 square grid in the x-z plane at y = 0, faces counter-clockwise seen from +y."""
    xs = np.linspace(0, size, n + 1)
    v = np.array([[x, 0.0, z] for z in xs for x in xs])
    f = []
    for i in range(n):
        for j in range(n):
            a, b, c, d = i * (n + 1) + j, i * (n + 1) + j + 1, (i + 1) * (n + 1) + j, (i + 1) * (n + 1) + j + 1
            f += [[a, c, b], [b, c, d]]
    return v, np.array(f, np.int32)


def block(layers: int = 3, n: int = 3, size: float = 0.1):
    """Nodes (n, 3) and positive tets of a size x size x size block built by the prism rule (layer 0 on top)."""
    v, f = grid(n, size)
    nodes = np.concatenate([v - np.array([0.0, size * l / layers, 0.0]) for l in range(layers + 1)])
    t = tets.prism_tets(f, len(v), layers)
    vol = tets.signed_volumes(nodes, t)
    t[vol < 0] = t[vol < 0][:, [1, 0, 2, 3]]
    return nodes, t, len(v)


def pd_system(nodes, t, num_free, nu=0.45, mu=300.0, h=1 / 120, **kw):
    lam = 2 * mu * nu / (1 - 2 * nu)
    par = pd.Params(h=h, **kw)
    return system.build_system(nodes, t, num_free, np.full(len(t), mu), np.full(len(t), lam), 1000.0, par), par


step = jax.jit(pd.step, static_argnums=1)


def run(sys, par, x, xk, steps, a_ext=None, v=None):
    x = jnp.asarray(x[..., None], jnp.float32)
    xk = jnp.asarray(xk[..., None], jnp.float32)
    v = jnp.zeros_like(x) if v is None else jnp.asarray(v[..., None], jnp.float32)
    a = jnp.zeros_like(x)
    if a_ext is not None:
        a = jnp.broadcast_to(jnp.asarray(a_ext, jnp.float32)[None, :, None], x.shape)
    r = pd.start_rotation(pd.deformation(jnp.concatenate([x, xk])[sys.tets], sys.grad))
    for _ in range(steps):
        x, v, j, r, _, _ = step(sys, par, x, v, xk, xk, jnp.zeros_like(x), a, r)
    return np.asarray(x[..., 0]), np.asarray(v[..., 0]), np.asarray(j[:, 0])


def test_prism_split_is_conforming_and_positive():
    nodes, t, _ = block()
    assert (tets.signed_volumes(nodes, t) > 0).all()
    np.testing.assert_allclose(tets.signed_volumes(nodes, t).sum(), 0.1 ** 3, rtol=1e-9)
    faces = np.sort(np.concatenate([t[:, [0, 1, 2]], t[:, [0, 1, 3]], t[:, [0, 2, 3]], t[:, [1, 2, 3]]]), axis=1)
    _, counts = np.unique(faces, axis=0, return_counts=True)
    assert counts.max() == 2  # every inner triangle shared by exactly two tets: no T-junctions


def test_toy_flesh_is_valid_and_bad_input_is_one_line():
    body = toy_body()
    sim = VolumeSimulator(body, VolumeConfig(), batch=1)
    assert sim.layout.keep.any() and sim.layout.repaired == 0
    v = np.asarray(body.template, np.float64)
    from jsoft.body.hostmath import vertex_normals
    n = vertex_normals(v, body.faces)
    with pytest.raises(InputError, match="not a closed"):
        tets.build(v, n, body.faces[1:], np.full(len(v), 0.01), name="toy")
    flesh = tets.build(v, n, body.faces, np.full(len(v), 0.3), fold=50.0, name="toy")  # deeper than the body
    with pytest.raises(InputError, match="body toy: .*inverted or degenerate.*thinner tissue") as err:
        tets.check(flesh, name="toy")
    assert "\n" not in str(err.value)


def test_rotations_are_the_polar_rotation_and_stay_proper():
    """pd's unit-quaternion rotations against independent truths: scipy's rotations through matrix_quat and
    back (180-degree turns included), the SVD polar factor U V^T of F (Newton start, and refinement from
    identity alone), and a proper rotation for an inverted F."""
    from scipy.spatial.transform import Rotation

    rot = Rotation.random(64, random_state=1).as_matrix()
    axes = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.6, 0.8, 0.0]])
    rot[:4] = Rotation.from_rotvec(np.pi * axes).as_matrix()  # trace -1: w = 0, Shepperd's rule switches case
    q = pd.matrix_quat(jnp.asarray(rot[..., None], jnp.float32))
    np.testing.assert_allclose(np.asarray(pd.rotation_matrix(q))[..., 0], rot, atol=1e-5)
    rng = np.random.default_rng(0)
    f = np.eye(3) + 0.3 * rng.normal(size=(64, 3, 3))
    f = f[np.linalg.det(f) > 0.1][:40]
    u, _, vt = np.linalg.svd(f)
    fj = jnp.asarray(f[..., None], jnp.float32)
    np.testing.assert_allclose(np.asarray(pd.rotation_matrix(pd.start_rotation(fj)))[..., 0], u @ vt, atol=1e-4)
    ident = jnp.zeros((len(f), 4, 1), jnp.float32).at[:, 0].set(1.0)
    np.testing.assert_allclose(np.asarray(pd.rotation_matrix(pd.extract_rotation(fj, ident, 40)))[..., 0], u @ vt,
                               atol=1e-3)
    bad = jnp.asarray((f * np.array([1.0, 1.0, -1.0]))[..., None], jnp.float32)  # det < 0
    r = np.asarray(pd.rotation_matrix(pd.start_rotation(bad)))[..., 0]
    np.testing.assert_allclose(np.einsum("tji,tjk->tik", r, r), np.broadcast_to(np.eye(3), r.shape), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-5)


def test_free_body_falls_at_g_undeformed():
    nodes, t, _ = block()
    sys, par = pd_system(nodes, t, len(nodes))  # every node free: no skeleton holds it
    x, v, j = run(sys, par, nodes, np.zeros((0, 3)), 12, a_ext=GRAVITY)
    n = 12  # implicit Euler: v_n = n h g, x_n = x_0 + h^2 g n (n + 1) / 2
    np.testing.assert_allclose(v.mean(0), n * par.h * GRAVITY, atol=1e-4)
    np.testing.assert_allclose((x - nodes).mean(0), par.h ** 2 * GRAVITY * n * (n + 1) / 2, atol=1e-5)
    assert np.abs((x - nodes) - (x - nodes).mean(0)).max() < 1e-5  # no internal deformation
    np.testing.assert_allclose(j, 1.0, atol=1e-4)


def test_stretched_tet_returns_to_rest():
    nodes, t, _ = block(layers=1, n=1)
    sys, par = pd_system(nodes, t, len(nodes), h=1 / 60, alpha=2.0)
    stretched = nodes * np.array([1.3, 0.8, 1.0])
    x, v, j = run(sys, par, stretched, np.zeros((0, 3)), 400)
    f = np.asarray(pd.deformation(jnp.asarray(x[t][..., None], jnp.float32), sys.grad))[..., 0]
    c = np.einsum("tji,tjk->tik", f, f)  # F^T F = I at rest, whatever rigid motion remains
    assert np.abs(c - np.eye(3)).max() < 2e-3
    assert np.abs(v).max() < 1e-3


def test_bdf2_is_closer_to_the_fine_solution_and_converges_faster_than_implicit_euler():
    """A stretched soft block on a fixed base rings down. Against a fine BDF2 reference (h = 1/960 s) BDF2's
    error is below implicit Euler's and falls faster per halved step (measured: IE 1.7x, BDF2 2.3x per
    halving at 1/60 -> 1/120; the PD fixed point, not the integrator, keeps both from their asymptotic
    orders at these steps)."""
    nodes, t, nv = block(layers=2, n=2)
    free = np.arange(len(nodes)) < 2 * nv  # the bottom layer holds it
    order = np.concatenate([np.flatnonzero(free), np.flatnonzero(~free)])
    inv = np.argsort(order)
    x0 = nodes[order] * np.array([1.15, 1.0, 0.9])
    xk = nodes[order][free.sum():]

    def path(h, bdf2, frames=20, fps=60.0):  # positions at every 1 / fps s
        sys, par = pd_system(nodes[order], inv[t], int(free.sum()), mu=60.0, h=h, alpha=2.0, iterations=30, bdf2=bdf2)
        x = jnp.asarray(x0[: free.sum(), :, None], jnp.float32)
        k = jnp.asarray(xk[..., None], jnp.float32)
        v, zero, past = jnp.zeros_like(x), jnp.zeros_like(x), None
        r = pd.start_rotation(pd.deformation(jnp.concatenate([x, k])[sys.tets], sys.grad))
        out = []
        for i in range(frames * round(1 / (fps * h))):
            x, v, _, r, past, _ = step(sys, par, x, v, k, k, zero, zero, r, None, past)
            if (i + 1) % round(1 / (fps * h)) == 0:
                out.append(np.asarray(x[..., 0], np.float64))
        return np.stack(out)

    ref = path(1 / 960, True)
    assert np.sqrt(np.mean((ref - ref.mean(0)) ** 2)) > 2e-3  # it rings: millimetres
    err = {(h, b): float(np.sqrt(np.mean((path(h, b) - ref) ** 2))) for h in (1 / 60, 1 / 120) for b in (False, True)}
    assert err[1 / 60, True] < 0.75 * err[1 / 60, False] and err[1 / 120, True] < 0.6 * err[1 / 120, False]
    assert err[1 / 60, True] / err[1 / 120, True] > err[1 / 60, False] / err[1 / 120, False] + 0.3


def test_shear_damping_damps_a_shear_mode_far_less_than_damping_through_the_pd_matrix():
    """A block sheared sideways on a fixed base rings in its shear mode. Stiffness damping beta through the
    PD matrix L, whose volume weights (13.5x the shear weights at Poisson 0.45) resist shear too, damps it
    several times more than the same beta through the shear weights alone (why the default's free decay
    is over-damped, docs/measurements/volume.md); both damp more than no stiffness damping. (Measured at
    beta 0.01 s: 0.03 without, 0.16 shear-only, over-damped through L; the shear-only matrix still damps
    ~3.5x more than beta omega / 2, as its G^T G resists the mode's rotation part too.)"""
    from jsoft.sim.signals import fit_damped_oscillation

    nodes, t, nv = block(layers=2, n=2)
    free = np.arange(len(nodes)) < 2 * nv  # the bottom layer holds it
    order = np.concatenate([np.flatnonzero(free), np.flatnonzero(~free)])
    inv = np.argsort(order)
    x0 = nodes[order] + np.outer(0.2 * (nodes[order][:, 1] + 0.1), [1.0, 0.0, 0.0])  # 2 cm at the top
    xk = nodes[order][free.sum():]
    h, every = 1 / 480, 8

    def zeta(beta: float, shear: bool, frames: int = 150):  # damping ratio of the top layer's sideways motion
        sys, par = pd_system(nodes[order], inv[t], int(free.sum()), h=h, iterations=30, bdf2=True, beta=beta,
                          shear_damping=shear)
        x = jnp.asarray(x0[: free.sum(), :, None], jnp.float32)
        k = jnp.asarray(xk[..., None], jnp.float32)
        v, zero, past = jnp.zeros_like(x), jnp.zeros_like(x), None
        r = pd.start_rotation(pd.deformation(jnp.concatenate([x, k])[sys.tets], sys.grad))
        out = []
        for i in range(frames * every):
            x, v, _, r, past, _ = step(sys, par, x, v, k, k, zero, zero, r, None, past)
            if (i + 1) % every == 0:
                out.append(float(np.asarray(x[:nv, 0, 0]).mean()))
        out = np.asarray(out)
        return fit_damped_oscillation(out - out[-30:].mean(), 60.0)

    f0, z0 = zeta(0.0, True)
    fs, zs = zeta(0.01, True)
    fl, zl = zeta(0.01, False)
    assert 0.5 < f0 < 5.0 and z0 < 0.1  # BDF2 at h = 1/480 s: barely any damping of its own
    assert z0 + 0.5 * 0.01 * np.pi * f0 < zs  # at least half of beta omega / 2 on top
    assert np.isnan(zl) or zl > 3.0 * zs  # through L: several times more, or over-damped


def test_squash_keeps_volume_at_poisson_049():
    """Top face pressed down 10 % with the bottom fixed: near-incompressible flesh bulges sideways."""
    nodes, t, nv = block(layers=3, n=3)
    top, bottom = np.arange(nv), np.arange(3 * nv, 4 * nv)
    free = np.setdiff1d(np.arange(len(nodes)), np.concatenate([top, bottom]))
    order = np.concatenate([free, top, bottom])
    inv = np.empty_like(order)
    inv[order] = np.arange(len(order))
    change = {}
    for nu in (0.0, 0.49):
        sys, par = pd_system(nodes[order], inv[t], len(free), nu=nu, alpha=20.0, iterations=20)
        xk = nodes[order][len(free):].copy()
        xk[: nv, 1] -= 0.01
        x, _, j = run(sys, par, nodes[order][: len(free)], xk, 120)
        change[nu] = abs(float(np.sum(np.asarray(sys.volume)[:, 0] * j) / np.sum(np.asarray(sys.volume)) - 1.0))
    assert change[0.49] < 0.02
    assert change[0.49] < 0.3 * change[0.0]


def test_volume_energy_force_is_the_gradient_of_its_energy_and_the_scaling_target_is_not_conservative():
    """The volume term's force G^T w_v (F - P(F)) on a sheared block (all nodes free, shear weights zeroed).
    volume_energy: equal to -grad of sum_t lambda V_t (J_t - 1)^2 / 2 by autodiff (an independent
    computation), so its Jacobian is symmetric. The scaling target F J^-1/3: the same force to first order
    at rest, but its Jacobian is not symmetric where the tets shear, so it is no energy's gradient (what
    let the fold nodes of the default body move without any input, docs/measurements/volume.md)."""
    nodes, t, _ = block(layers=1, n=2)
    rng = np.random.default_rng(3)
    x0 = nodes @ np.array([[1.0, 0.35, 0.0], [0.0, 0.9, 0.2], [0.1, 0.0, 1.05]]) + 0.004 * rng.normal(size=nodes.shape)

    def force_of(par):
        sys, _ = pd_system(nodes, t, len(nodes))
        sys = sys._replace(w_shear=jnp.zeros_like(sys.w_shear))
        r = pd.start_rotation(pd.deformation(jnp.asarray(x0[t][..., None], jnp.float32), sys.grad))
        r = [r[:, i] for i in range(4)]

        def force(x):  # (n * 3,) -> (n * 3,): G^T w_v P(F) - G^T w_v F
            xa = x.reshape(-1, 3, 1)
            q, *_ = pd.local_targets(sys, par, xa, r)
            f = pd.deformation(xa[sys.tets], sys.grad) * sys.w_volume[:, None, None]
            return (pd.node_forces(sys, q) - pd.node_forces(sys, f)).reshape(-1)
        return sys, force

    x = jnp.asarray(x0.reshape(-1), jnp.float32)
    sys, force = force_of(pd.Params(h=1 / 60, volume_energy=True))
    lam_v = np.asarray(sys.w_volume[:, 0]) * pd.Params(h=1 / 60).gamma  # lambda V per tet

    def energy(x):
        j = pd.det3(pd.deformation(x.reshape(-1, 3, 1)[sys.tets], sys.grad))[:, 0]
        return 0.5 * jnp.sum(lam_v * (j - 1.0) ** 2)

    j = np.asarray(pd.det3(pd.deformation(x.reshape(-1, 3, 1)[sys.tets], sys.grad)))
    assert np.abs(j - 1.0).max() > 0.05 and (j > 0.2).all()  # deformed, inside the clip
    f = np.asarray(force(x))
    np.testing.assert_allclose(f, -np.asarray(jax.grad(energy)(x)), rtol=2e-3, atol=2e-3 * np.abs(f).max())
    asym = lambda m: float(np.abs(m - m.T).max() / np.abs(m).max())  # noqa: E731
    assert asym(np.asarray(jax.jacfwd(force)(x))) < 1e-4
    _, scaling = force_of(pd.Params(h=1 / 60))
    assert asym(np.asarray(jax.jacfwd(scaling)(x))) > 0.01


def test_restart_gives_a_constrained_node_implicit_eulers_velocity_and_a_fresh_history():
    """BDF2 with restart: a node that the reach limit stops leaves the step with (x+ - x) / h and the
    constant-velocity history (x+ - h v+, v+); an unconstrained node keeps BDF2's velocity and its history
    (x, v). Checked against the same step without restart (same x+)."""
    nodes, t, nv = block(layers=1, n=1)
    free = np.arange(len(nodes)) < nv  # the top layer moves, the bottom holds it
    order = np.concatenate([np.flatnonzero(free), np.flatnonzero(~free)])
    inv = np.argsort(order)
    n_f = int(free.sum())
    x = jnp.asarray(nodes[order][:n_f, :, None], jnp.float32)
    k = jnp.asarray(nodes[order][n_f:, :, None], jnp.float32)
    v = jnp.zeros_like(x).at[0, 0].set(2.0)  # node 0 flies off sideways at 2 m/s
    reach = jnp.asarray(np.where(np.arange(n_f) == 0, 0.01, 1.0)[:, None], jnp.float32)  # only node 0 is held
    normal = jnp.zeros_like(x).at[:, 1].set(1.0)
    hold = (x, jnp.zeros((n_f, 1)), reach, normal, jnp.full((n_f, 1), 1.0))
    past = (x - 0.002, v * 0.5)
    zero = jnp.zeros_like(x)
    out = {}
    for restart in (False, True):
        sys, par = pd_system(nodes[order], inv[t], n_f, h=1 / 60, iterations=10, bdf2=True, restart=restart)
        r = pd.start_rotation(pd.deformation(jnp.concatenate([x, k])[sys.tets], sys.grad))
        out[restart] = [np.asarray(a) for a in jax.tree.leaves(step(sys, par, x, v, k, k, zero, zero, r, hold, past))]
    (x0, v0, *_, ho0, _), (x1, v1, *_, ho1, hv1) = out[False], out[True]
    np.testing.assert_allclose(x1, x0, atol=1e-7)
    assert abs(np.linalg.norm(x1[0, :, 0] - np.asarray(x)[0, :, 0]) - 0.01) < 1e-6  # node 0 at its limit
    h = 1 / 60
    np.testing.assert_allclose(v1[0], (x1[0] - np.asarray(x)[0]) / h, rtol=1e-5)
    np.testing.assert_allclose(hv1[0], v1[0]), np.testing.assert_allclose(ho1[0], x1[0] - h * v1[0], atol=1e-7)
    assert np.abs(v0[0] - v1[0]).max() > 0.1  # BDF2's own velocity there differs
    np.testing.assert_allclose(v1[1:], v0[1:]), np.testing.assert_allclose(ho1[1:], np.asarray(x)[1:])
    np.testing.assert_allclose(hv1[1:], np.asarray(v)[1:]), np.testing.assert_allclose(ho0, np.asarray(x))


def gentle_motion(body, frames=90, fps=60.0):
    t = np.arange(frames) / fps
    theta = np.zeros((frames, body.num_joints, 3), np.float32)
    theta[:, 1, 2] = 0.25 * np.sin(2 * np.pi * 1.5 * t)  # spine sway
    trans = np.zeros((frames, 3), np.float32)
    trans[:, 1] = 0.03 * np.abs(np.sin(2 * np.pi * 1.5 * t))  # bounce
    return theta, trans


@pytest.fixture(scope="module")
def toy_sim():
    body = toy_body()
    return body, VolumeSimulator(body, VolumeConfig(chunk=30, burn_in=10), batch=2)


def test_still_body_stays_still_and_translation_is_invariant(toy_sim):
    body, sim = toy_sim
    beta = np.zeros(body.num_betas, np.float32)
    theta = np.zeros((60, body.num_joints, 3), np.float32)
    still = np.zeros((60, 3), np.float32)
    moving = np.outer(np.arange(60) / 60.0, [1.2, 0.0, -0.7]).astype(np.float32)  # 1.4 m/s
    events = list(sim.stream([Job("still", beta, theta, still), Job("glide", beta, theta, moving)]))
    out = {ev.job: ev.offsets for ev in events if hasattr(ev, "offsets")}
    stats = {ev.job: ev.stats for ev in events if hasattr(ev, "stats")}
    assert np.abs(out[0]).max() < 1e-4  # gravity sag is in the rest state: nothing moves
    assert np.abs(out[1]).max() < 5e-5  # Galilean invariance
    assert stats[0]["inverted_tet_frames"] == 0 == stats[1]["inverted_tet_frames"]


def test_offsets_round_trip_through_lbs(toy_sim):
    body, sim = toy_sim
    beta = np.zeros(body.num_betas, np.float32)
    theta, trans = gentle_motion(body)
    x, delta, stats = sim.simulate_one(Job("sway", beta, theta, trans))
    assert x.shape == delta.shape == (len(theta), body.num_vertices, 3)
    assert np.isfinite(delta).all() and stats["inverted_tet_frames"] == 0
    assert np.abs(delta).max() > 1e-4  # the flesh moves
    free = np.asarray(sim.shape(beta).skin_free) > 0
    assert (delta[:, ~free] == 0).all()  # kinematic skin: Delta exactly 0
    np.testing.assert_allclose(np.asarray(lbs.skin(body, beta, theta, trans, delta)), x, atol=1e-4)


def test_position_constraints_contact_reach_and_pin():
    """pd.project: a node sinks at most half its depth, travels at most `reach`, and pin 1 is kinematic."""
    target = jnp.zeros((3, 3, 1))
    normal = jnp.broadcast_to(jnp.array([0.0, 1.0, 0.0])[None, :, None], (3, 3, 1))
    depth = jnp.full((3, 1), 0.02)
    x = jnp.array([[0.0, -0.05, 0.0], [0.1, 0.0, 0.0], [0.003, 0.004, 0.0]])[..., None]
    pin = jnp.array([[0.0], [0.0], [1.0]])
    out = np.asarray(pd.project(x, (target, pin, jnp.full((3, 1), 0.03), normal, depth)))[..., 0]
    np.testing.assert_allclose(out[0], [0.0, -0.01, 0.0], atol=1e-7)  # contact: -depth / 2
    np.testing.assert_allclose(out[1], [0.03, 0.0, 0.0], atol=1e-7)  # strain limit
    np.testing.assert_allclose(out[2], 0.0, atol=1e-7)  # pinned to the skinning
    assert pd.project(x, None) is x


def test_side_bound_keeps_a_node_above_the_base_of_its_single_free_tets():
    """pd.side_bound: free node 0 over two kinematic triangles in the plane z = 0 (listed with opposite
    windings); kept at margin x its skinned height above them, moved along the base normal only."""
    nodes = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    t = np.array([[0, 1, 2, 3], [0, 1, 3, 4]])
    vol = [np.linalg.det(np.stack([nodes[r[c]] - nodes[r[0]] for c in (1, 2, 3)], -1)) for r in t]
    t = np.array([r if v > 0 else r[[0, 2, 1, 3]] for r, v in zip(t, vol)])  # positive volumes
    sys = system.build_system(nodes, t, 1, np.full(2, 3000.0), np.full(2, 3000.0), 1000.0, pd.Params(h=0.01))
    assert np.asarray(sys.side_node).tolist() == [0, 0] and sorted(np.asarray(sys.side_slots)[0]) == [0, 1]
    xk = jnp.asarray(nodes[1:])[..., None]  # (4, 3, 1) the kinematic nodes at rest
    below, above = jnp.array([[0.2, 0.1, -0.3]])[..., None], jnp.array([[0.2, 0.1, 0.5]])[..., None]
    for skinned, floor in ((1.0, 0.25), (-0.1, 0.0)):  # a skinning that crushes the tet: only the plane
        planes = pd.side_planes(sys, xk, jnp.array([[0.0, 0.0, skinned]])[..., None], 0.25)
        np.testing.assert_allclose(np.asarray(pd.side_bound(sys, below, planes))[0, :, 0], [0.2, 0.1, floor],
                                   atol=1e-6)
        np.testing.assert_allclose(np.asarray(pd.side_bound(sys, above, planes)), np.asarray(above), atol=0)


def test_sparse_rows_and_conjugate_gradient_match_the_dense_inverse():
    """The sparse rows reproduce K (the Cholesky inverse's inverse) and CG converges to the dense solve."""
    nodes, t, nv = block(layers=2)
    free = np.arange(len(nodes)) >= nv  # the top layer kinematic
    order = np.concatenate([np.flatnonzero(free), np.flatnonzero(~free)])
    inv = np.argsort(order)
    sys, _ = pd_system(nodes[order], inv[t], int(free.sum()), alpha=15.0)
    k = np.linalg.inv(np.asarray(sys.k_inv, np.float64))
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(int(free.sum()), 3, 2)), jnp.float32)
    np.testing.assert_allclose(np.asarray(pd.matvec(sys, x)), np.einsum("ab,bck->ack", k, np.asarray(x)),
                               rtol=2e-3, atol=2e-3 * np.abs(k).max())
    rhs = pd.matvec(sys, x)  # K x: the solution is x
    exact = np.asarray(pd._solve(sys, rhs))
    np.testing.assert_allclose(exact, np.asarray(x), atol=1e-3)
    err = lambda y: float(np.linalg.norm(np.asarray(y) - exact) / np.linalg.norm(exact))  # noqa: E731
    near = x + 0.1 * jnp.asarray(rng.normal(size=x.shape), jnp.float32)
    assert err(pd.conjugate_gradient(sys, rhs, near, 5)) < 0.1 * err(near)  # the warm start improves fast
    assert err(pd.conjugate_gradient(sys, rhs, jnp.zeros_like(x), 40)) < 1e-3


def test_a_batch_of_mixed_shapes_matches_each_shape_alone():
    """With the sparse solve a batch mixes shapes: each sequence gets what it gets in a batch of its own."""
    body = toy_body()
    betas = [np.zeros(body.num_betas, np.float32), np.array([0.0, 1.0, 0.0, 0.0], np.float32)]
    cfg = VolumeConfig(chunk=30, burn_in=10, cg=5)
    theta, trans = gentle_motion(body, frames=60)
    mixed = VolumeSimulator(body, cfg, batch=2, betas=betas[1:])
    jobs = [Job(f"shape{i}", b, theta, trans) for i, b in enumerate(betas)]
    together = [ev for ev in mixed.stream(jobs) if hasattr(ev, "offsets")]
    out = {i: np.concatenate([ev.offsets for ev in together if ev.job == i]) for i in range(2)}
    assert np.abs(out[0] - out[1]).max() > 1e-4  # the shapes differ
    for i, job in enumerate(jobs):
        alone = mixed.simulate_one(job).offsets
        np.testing.assert_allclose(out[i], alone, atol=1e-5)  # rounding (0.01 mm) vs > 0.1 mm apart


def test_region_gradients_are_the_derivative_of_the_region_volumes():
    """`system.region_gradients` (the pressure's A) against autodiff of sum_t V_t det F_t per region, at rest."""
    nodes, t, _ = block(layers=2, n=2)
    n_f = 2 * 9  # the top two node layers
    group = (nodes[t].mean(1)[:, 0] > 0.05).astype(np.int32)  # two regions, split at x = 5 cm
    sys, _ = pd_system(nodes, t, n_f)
    x = jnp.asarray(nodes[..., None], jnp.float32)

    def volumes(xf):
        xa = jnp.concatenate([xf, x[n_f:]])
        j = pd.det3(pd.deformation(xa[sys.tets], sys.grad))[:, 0]
        return jax.ops.segment_sum(sys.volume[:, 0] * j, jnp.asarray(group), num_segments=2)

    auto = np.asarray(jax.jacfwd(volumes)(x[:n_f]))[..., 0]  # (2, n_f, 3)
    dm = np.stack([nodes[t[:, c]] - nodes[t[:, 0]] for c in (1, 2, 3)], axis=-1)
    a = system.region_gradients(t, system.gradients(np.linalg.inv(dm)), np.linalg.det(dm) / 6.0, group, 2, n_f)
    np.testing.assert_allclose(a.transpose(2, 0, 1), auto, atol=1e-6 * np.abs(auto).max())
    assert np.abs(a).max() > 0 and (np.abs(a).sum((0, 1)) > 0).all()


def test_region_pressure_holds_the_volume_a_load_squeezes_out():
    """A block (bottom kinematic) loaded by twice gravity: without the pressure the per-tet volume term
    (Poisson 0.45) lets both halves lose 2 % of their volume; with it, the settled volumes are back at
    rest (the known truth) to within a tenth of that at 7 PD iterations, and to 0.02 % at 30 (the pressure's
    fixed point is the rest volume; 7 iterations settle on a state of the truncated iteration), and the
    block still sags (the pressure acts on volume, not on shape)."""
    nodes, t, nv = block(layers=2, n=3)
    n_f = 2 * nv
    group = (nodes[t].mean(1)[:, 0] > 0.05).astype(np.int32)
    x0 = jnp.asarray(nodes[:n_f, :, None], jnp.float32)
    xk = jnp.asarray(nodes[n_f:, :, None], jnp.float32)
    out = {}
    for iterations, pressure in ((7, 0.0), (7, 0.5), (30, 0.5)):
        par = pd.Params(h=1 / 60, iterations=iterations, alpha=20.0, volume_energy=True, pressure=pressure)
        lam = 2 * 3000.0 * 0.45 / 0.1
        sys = system.build_system(nodes, t, n_f, np.full(len(t), 3000.0), np.full(len(t), lam), 1000.0, par, group, 2)
        x, v, prs = x0, jnp.zeros_like(x0), None
        a = jnp.broadcast_to(jnp.asarray([0.0, -20.0, 0.0], jnp.float32)[None, :, None], x.shape)
        r = pd.start_rotation(pd.deformation(jnp.concatenate([x, xk])[sys.tets], sys.grad))
        for _ in range(240):
            x, v, j, r, _, prs = step(sys, par, x, v, xk, xk, jnp.zeros_like(x), a, r, pressure=prs)
        vol = np.asarray(pd.region_volumes(sys, j))[:, 0] / np.asarray(sys.group_volume)[:, 0] - 1.0
        out[iterations, pressure] = vol, float(np.asarray(x0 - x)[:, 1].mean()), np.abs(np.asarray(v)).max()
    lost, sag0, _ = out[7, 0.0]
    assert (lost < -0.015).all(), lost
    for key, tol in (((7, 0.5), 0.1 * np.abs(lost).min()), ((30, 0.5), 2e-4)):
        held, sag, speed = out[key]
        assert np.abs(held).max() < tol, (key, held)
        assert speed < 1e-3  # settled
        assert sag > 0.5 * sag0 > 1e-3  # still sags by millimetres
