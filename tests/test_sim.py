"""The soft-tissue simulator against the note's validation targets, on the small toy body.

Every test shares a few module-level simulators (one compile each: the default config, a lightly
smoothed one for free decays, one with twice the substeps, one deliberately unstable).
"""
import numpy as np
import pytest

import jsoft.body as jb
from jsoft.body import hostmath
from jsoft.body.toy import toy_body
from jsoft.errors import InputError, NumericalError
from jsoft.sim import Job, SimConfig, Simulator
from jsoft.sim import tissue as TI
from jsoft.sim.checks import step_motion
from jsoft.sim.core import run_chunk
from jsoft.sim.signals import fit_damped_oscillation, peak_decrement
from jsoft.sim.simulator import lead_in

BODY = toy_body()
V, K, B = BODY.num_vertices, BODY.num_joints, BODY.num_betas
ZERO = np.zeros(B, np.float32)
NORMALS = hostmath.vertex_normals(BODY.template, BODY.faces)
FRONT = np.where(NORMALS[:, 2] > 0.97)[0]  # vertices facing +z
DEFAULT = SimConfig()


@pytest.fixture(scope="module")
def sim():
    return Simulator(BODY, DEFAULT, batch=4)


@pytest.fixture(scope="module")
def decay_sim():  # the step is smoothed only lightly, so the decay after it is free
    return Simulator(BODY, DEFAULT.replace(smooth_hz=(25.0, 29.0)), batch=13)


def run_all(sim, jobs):
    return [(r.vertices, r.offsets) for r in sim.simulate_many(jobs)]


def bounce(frames=150, seed=0, amp=1.0):
    """A bouncing, swaying, turning walk-like motion of the toy body."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames) / 60.0
    theta = np.zeros((frames, K, 3), np.float32)
    theta[:, 0, 1] = 0.3 * amp * np.sin(2 * np.pi * 0.7 * t)
    theta[:, 3, 0] = 0.5 * amp * np.sin(2 * np.pi * 1.4 * t)
    theta[:, 5, 0] = -0.5 * amp * np.sin(2 * np.pi * 1.4 * t)
    theta[:, 4, 0] = 0.4 * amp * (1 + np.sin(2 * np.pi * 1.4 * t + 1.0))
    theta[:, 6, 0] = 0.4 * amp * (1 + np.sin(2 * np.pi * 1.4 * t + 2.0))
    trans = np.stack([0.02 * np.sin(2 * np.pi * 1.4 * t), 0.06 * amp * np.abs(np.sin(2 * np.pi * 1.4 * t)),
                      1.5 * t], 1).astype(np.float32)
    theta += rng.normal(size=theta.shape).astype(np.float32) * 0.01
    return theta, trans


def step(frames, at, velocity):
    return step_motion(BODY, frames, at, velocity)


def test_damped_oscillation_fits_recover_a_known_decay():
    f, zeta, fps = 4.0, 0.12, 60.0
    t = np.arange(90) / fps
    w = 2 * np.pi * f
    x = np.exp(-zeta * w * t) * np.cos(w * np.sqrt(1 - zeta ** 2) * t)
    np.testing.assert_allclose(fit_damped_oscillation(x, fps), (f, zeta), rtol=1e-6)
    f_p, z_p = peak_decrement(x, fps)  # no model: peaks fall on frames, so only roughly
    assert abs(f_p - f) < 0.1 * f and abs(z_p - zeta) < 0.02


def test_galilean_invariance(sim):
    theta = np.zeros((120, K, 3), np.float32)
    trans = (np.arange(120)[:, None] / 60.0 * np.array([1.5, 0.3, 2.0]) + np.array([5.0, 0.0, -3.0])).astype(np.float32)
    (verts, offs), = run_all(sim, [Job("glide", ZERO, theta, trans)])
    u = verts - np.asarray(jb.skin(BODY, ZERO, theta, trans))
    assert 1000 * np.abs(u).max() < 0.05 and 1000 * np.abs(offs).max() < 0.05


def test_round_trip_exact_and_finite(sim):
    theta, trans = bounce(140)
    params = TI.tissue(BODY)[0]
    (verts, offs), = run_all(sim, [Job("bounce", ZERO, theta, trans, params)])
    assert verts.shape == (140, V, 3) and np.isfinite(verts).all() and np.isfinite(offs).all()
    posed = np.asarray(jb.skin(BODY, ZERO, theta, trans, offs))
    assert 1000 * np.abs(posed - verts).max() < 0.1  # LBS(v + Delta) = x
    assert np.abs(offs[:, params.soft == 0]).max() == 0.0  # kinematic vertices carry no offset
    assert 1000 * np.linalg.norm(offs, axis=-1).max() > 1.0  # and the soft ones do move


def test_one_compile_for_all_shapes_and_lengths(sim):
    theta, trans = bounce(90)
    run_all(sim, [Job("a", ZERO, theta, trans)])
    n = run_chunk._cache_size()
    beta = np.array([1.0, -2.0, 0.5, 0.3], np.float32)
    params = TI.tissue(BODY, beta, phi=2.0)[0]
    run_all(sim, [Job("b", beta, theta[:71], trans[:71], params), Job("c", ZERO, theta, trans)])
    assert run_chunk._cache_size() == n


def test_free_decay_per_region_and_nonlinearity(decay_sim):
    regions = list(TI.REGIONS.items())
    jobs = [Job(name, ZERO, *step(150, 40, (0, 0, 0.1)), TI.uniform_tissue(V, d.f0, d.zeta, d.h0)) for name, d in regions]
    base = TI.uniform_tissue(V, 5.0, 0.15, 0.03)
    jobs += [Job("small", ZERO, *step(150, 40, (0, 0, -0.1)), base), Job("push", ZERO, *step(150, 40, (0, 0, 1.2)), base),
             Job("pull", ZERO, *step(150, 40, (0, 0, -1.2)), base)]
    res = run_all(decay_sim, jobs)

    def normal_u(j, vel):
        th, tr = step(150, 40, vel)
        u = res[j][0] - np.asarray(jb.skin(BODY, ZERO, th, tr))
        return np.einsum("tvc,vc->tv", u[:, FRONT], NORMALS[FRONT])

    for j, (name, d) in enumerate(regions):  # 2. free decay: within 5 % and 0.03 of the design
        sig = normal_u(j, (0, 0, 0.1)).mean(1)[46:106]
        f, z = fit_damped_oscillation(sig, 60.0)
        assert abs(f - d.f0) / d.f0 < 0.05, (name, f, d.f0)
        assert abs(z - d.zeta) < 0.03, (name, z, d.zeta)
    n = len(regions)
    small, push, pull = normal_u(n, (0, 0, -0.1)), normal_u(n + 1, (0, 0, 1.2)), normal_u(n + 2, (0, 0, -1.2))
    # 4a. sublinear growth: 12x the velocity step gives well under 12x the (outward) peak
    assert pull.max() < 0.8 * 12 * small.max()
    # 4b. the frequency rises with amplitude (hardening tether)
    f_small = fit_damped_oscillation(small.mean(1)[46:106], 60.0)[0]
    f_big = fit_damped_oscillation(pull.mean(1)[46:106], 60.0)[0]
    assert f_big > 1.05 * f_small
    # 4c. one-sided contact: inward motion stops at c = 0.4 h, outward goes further
    c = 0.4 * 0.03
    assert -push.min() <= c + 1e-4
    assert pull.max() > 1.3 * -push.min()


def test_substep_convergence(sim):
    theta, trans = bounce(120)
    fine = Simulator(BODY, DEFAULT.replace(substeps=2 * DEFAULT.substeps), batch=4)
    (_, a), = run_all(sim, [Job("s", ZERO, theta, trans)])
    (_, b), = run_all(fine, [Job("2s", ZERO, theta, trans)])
    rms = lambda q: np.sqrt(np.mean(q.astype(np.float64) ** 2))
    assert rms(a - b) / rms(b) < 0.03


def test_fat_monotonic(sim):
    theta, trans = bounce(150, amp=1.3)
    jobs = [Job(f"phi{p}", ZERO, theta, trans, TI.tissue(BODY, phi=p)[0]) for p in (-2.0, 0.0, 2.0)]
    res = run_all(sim, jobs)
    mean = [np.linalg.norm(o, axis=-1).mean() for _, o in res]
    speed = [np.linalg.norm(np.diff(o, axis=0), axis=-1).mean() for _, o in res]
    assert mean[0] < mean[1] < mean[2] and speed[0] < speed[1] < speed[2]
    assert mean[2] / mean[0] >= 3.0 and speed[2] / speed[0] >= 3.0


def test_blow_up_is_caught_and_named():
    stiff = TI.uniform_tissue(V, 20.0, 0.01, 0.03)
    cfg = DEFAULT.replace(substeps=1, hardening=False, strain_limit=False, contact=False, max_speed=5.0)
    bad = Simulator(BODY, cfg, batch=1)
    job = Job("walk_07_01", ZERO, *bounce(200), stiff)
    with pytest.raises(NumericalError, match="substeps = 1 is unstable"):
        list(bad.stream([job]))
    with pytest.raises(NumericalError, match=r"sequence walk_07_01 at frame -?\d+ .*in region \w+ \(vertex \d+\)"):
        list(bad.stream([job], check=False))


def test_lead_in_continues_the_motion():
    theta, trans = bounce(40)
    th, tr = lead_in(theta, trans, 30)
    assert th.shape == (70, K, 3) and np.array_equal(tr[30:], trans)
    v = np.diff(tr, axis=0)
    assert np.abs(v[29] - v[30]).max() < 1e-3  # velocity continuous at the join
    np.testing.assert_allclose(tr[29], 2 * trans[0] - trans[1], atol=1e-6)


def test_bad_motion_shape_is_an_input_error(sim):
    with pytest.raises(InputError, match="theta"):
        list(sim.stream([Job("x", ZERO, np.zeros((10, K + 1, 3), np.float32), np.zeros((10, 3), np.float32))]))
