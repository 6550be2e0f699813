"""The embedded CC0 default body (jsoft/body/assets/default.npz) and its builder."""
import time

import numpy as np
import pytest

import jsoft.body as jb
from jsoft.body import build
from jsoft.body.default import PATH
from jsoft.body.default import default as load_default

CMU_BVH_JOINTS = (
    "Hips", "LHipJoint", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase", "RHipJoint", "RightUpLeg",
    "RightLeg", "RightFoot", "RightToeBase", "LowerBack", "Spine", "Spine1", "Neck", "Neck1", "Head",
    "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand", "LeftFingerBase", "LeftHandIndex1", "LThumb",
    "RightShoulder", "RightArm", "RightForeArm", "RightHand", "RightFingerBase", "RightHandIndex1", "RThumb",
)
FLIP = np.array([-1.0, 1.0, 1.0])


@pytest.fixture(scope="module")
def body():
    return load_default()


def _fat(v, faces):
    """volume / stature^2 (kg/m^2 at 1 kg/L) of a closed mesh (V, 3)."""
    v = np.asarray(v, np.float64)
    a, b, c = (v[faces[:, k]] for k in range(3))
    vol = np.einsum("fi,fi->", a, np.cross(b, c)) / 6.0
    return 1000.0 * vol / (v[:, 1].max() - v[:, 1].min()) ** 2


def test_loads_fast_with_the_documented_layout(body):
    t = time.perf_counter()
    fresh = load_default.__wrapped__()  # bypass the cache: time a real load
    assert time.perf_counter() - t < 1.0
    assert fresh.num_vertices == body.num_vertices
    v, k = body.num_vertices, body.num_joints
    assert 3000 <= v <= 4000 and k == 31 and body.num_betas == 16
    assert body.joint_names == CMU_BVH_JOINTS
    assert body.posedirs.shape == (v, 3, 9 * (k - 1)) and not np.any(body.posedirs)
    assert body.tpose.shape == (k, 3)
    info = body.info
    assert info["units"] == "m" and info["up"] == "+y" and info["licence"] == "CC0-1.0"
    assert PATH.stat().st_size < 2_000_000
    assert load_default() is load_default()  # lru_cache


def test_public_default_is_callable_twice():
    # jsoft.body.default must stay the function even after jsoft.body.default (the module) is imported.
    assert jb.default() is jb.default()


def test_watertight_closed_surface(body):
    trimesh = pytest.importorskip("trimesh")
    mesh = trimesh.Trimesh(np.asarray(body.template, np.float64), np.asarray(body.faces), process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.euler_number == 2
    assert mesh.volume > 0.03  # outward faces; a ~1.7 m adult holds ~60 L


def test_mirror_maps_are_involutions(body):
    for m in (np.asarray(body.mirror_vertices), np.asarray(body.mirror_joints)):
        np.testing.assert_array_equal(m[m], np.arange(len(m)))
    names = body.joint_names
    mj = np.asarray(body.mirror_joints)
    assert names[mj[names.index("LeftHandIndex1")]] == "RightHandIndex1"
    assert names[mj[names.index("LHipJoint")]] == "RHipJoint"
    assert names[mj[names.index("Spine1")]] == "Spine1"


def test_exactly_symmetric_in_every_shape(body):
    m, mj = np.asarray(body.mirror_vertices), np.asarray(body.mirror_joints)
    t = np.asarray(body.template)
    assert np.abs(t[m] * FLIP - t).max() < 1e-5
    sd = np.asarray(body.shapedirs)
    assert np.abs(sd[m] * FLIP[:, None] - sd).max() < 1e-5
    jt, jsd = np.asarray(body.j_template), np.asarray(body.j_shapedirs)
    assert np.abs(jt[mj] * FLIP - jt).max() < 1e-5
    assert np.abs(jsd[mj] * FLIP[:, None] - jsd).max() < 1e-5
    w = np.asarray(body.weights)
    assert np.abs(w[m][:, mj] - w).max() < 1e-5


def test_skinning_weights(body):
    w = np.asarray(body.weights)
    assert w.min() >= 0.0
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-5)


def test_soles_on_the_floor_and_plausible_size(body):
    t = np.asarray(body.template)
    assert abs(t[:, 1].min()) < 1e-3
    assert 1.6 < t[:, 1].max() < 1.8
    assert abs(body.info.get("floor_offset", 0.0)) < 1e-9


def test_beta0_is_stature_and_beta1_is_fat(body):
    faces = np.asarray(body.faces)
    heights, fats = [], []
    for s in (-2.0, -1.0, 0.0, 1.0, 2.0):
        beta0 = np.zeros(16, np.float32)
        beta0[0] = s
        v = np.asarray(jb.shaped(body, beta0))
        heights.append(v[:, 1].max() - v[:, 1].min())
        beta1 = np.zeros(16, np.float32)
        beta1[1] = s
        fats.append(_fat(jb.shaped(body, beta1), faces))
    assert np.all(np.diff(heights) > 0.02)  # taller as beta[0] rises
    assert np.all(np.diff(fats) < -0.3)  # volume / stature^2 falls as beta[1] rises (negative = heavier)


def test_skin_unskin_round_trip(body):
    import jax

    rng = np.random.default_rng(0)
    beta = rng.normal(size=16).astype(np.float32)
    theta = (rng.normal(size=(body.num_joints, 3)) * 0.3).astype(np.float32)
    trans = np.array([0.2, 0.9, -0.4], np.float32)
    offsets = (rng.normal(size=(body.num_vertices, 3)) * 0.005).astype(np.float32)

    @jax.jit  # one compile is much faster than dispatching every op eagerly
    def residual(b, beta, theta, trans, offsets):
        posed = jb.skin(b, beta, theta, trans, offsets)
        return jb.unskin(b, beta, theta, trans, posed) - jb.shaped(b, beta) - offsets, posed

    res, posed = residual(body, beta, theta, trans, offsets)
    assert np.abs(np.asarray(res)).max() < 1e-4
    assert np.abs(np.asarray(posed) - np.asarray(jb.shaped(body, beta))).max() > 0.05  # it really posed


def _posed_joints(b, beta, theta):
    import jax

    global _POSED_JOINTS
    if _POSED_JOINTS is None:  # compile once for all parametrised cases
        _POSED_JOINTS = jax.jit(lambda b, beta, theta: jb.joint_transforms(b, beta, theta, np.zeros(3, np.float32))[2])
    return _POSED_JOINTS(b, beta, theta)


_POSED_JOINTS = None


def _elevation_deg(p, a, b):
    d = p[b] - p[a]
    return np.degrees(np.arcsin(d[1] / np.linalg.norm(d)))


@pytest.mark.parametrize("stature", [-2.0, 0.0, 2.0])
def test_tpose_puts_the_arms_horizontal(body, stature):
    beta = np.zeros(16, np.float32)
    beta[0] = stature
    p = np.asarray(_posed_joints(body, beta, np.asarray(body.tpose)))
    idx = body.joint_index
    rest = np.asarray(jb.joints(body, beta))
    for side in ("Left", "Right"):
        arm, fore, hand = idx(f"{side}Arm"), idx(f"{side}ForeArm"), idx(f"{side}Hand")
        assert _elevation_deg(rest, arm, fore) < -35.0  # the rest pose is an A-pose
        assert abs(_elevation_deg(p, arm, fore)) < 5.0
        assert abs(_elevation_deg(p, fore, hand)) < 5.0
        # ...pointing sideways (+x for the left arm), not forwards.
        d = p[hand] - p[arm]
        assert (1 if side == "Left" else -1) * d[0] / np.linalg.norm(d) > 0.95
    # Legs straight down in the T-pose.
    for side in ("Left", "Right"):
        assert _elevation_deg(p, idx(f"{side}UpLeg"), idx(f"{side}Foot")) < -84.0


def test_renderer_draws_the_body_quickly(body):
    from jsoft.viz.render import render

    faces = np.asarray(body.faces)
    t = time.perf_counter()
    img = render(np.asarray(body.template), faces, view="front", size=(512, 512))
    elapsed = time.perf_counter() - t
    assert img.shape == (512, 512, 3) and img.dtype == np.uint8
    figure = np.any(img < 250, axis=-1)
    assert 0.05 < figure.mean() < 0.5 and not figure[0, 0]
    assert figure[256, 256]  # the torso is in the middle of the frame
    assert elapsed < 1.0


def test_a_bad_wheel_is_an_input_error(tmp_path):
    from jsoft.errors import InputError

    with pytest.raises(InputError, match="no such file"):
        build.Assets(tmp_path / "missing.whl")
    bad = tmp_path / "anny-0.6.2-py3-none-any.whl"
    bad.write_bytes(b"not a zip")
    with pytest.raises(InputError, match="not a readable wheel"):
        build.Assets(bad)
    with pytest.raises(InputError, match="no anny/data/mpfb2/3dobjs/base.obj"):
        import zipfile

        with zipfile.ZipFile(bad, "w") as z:
            z.writestr("anny/__init__.py", "")
        build.Assets(bad)


def _wheel_or_skip():
    try:
        return build.fetch_wheel()
    except Exception as err:  # no network, no pip: the committed file is all a user needs
        pytest.skip(f"anny wheel not reachable: {err}")


@pytest.mark.slow
def test_rebuild_reproduces_the_committed_body(body):
    wheel = _wheel_or_skip()
    rebuilt, report = build.build_default(wheel, seed=body.info["build_seed"], n_bodies=body.info["build_bodies"])
    np.testing.assert_array_equal(np.asarray(rebuilt.faces), np.asarray(body.faces))
    for name in ("template", "shapedirs", "j_template", "j_shapedirs", "weights", "tpose"):
        np.testing.assert_allclose(np.asarray(getattr(rebuilt, name)), np.asarray(getattr(body, name)), atol=1e-4,
                                   err_msg=name)
    assert report["heldout_joint_error_mm"]["mean"] < 1.5
    assert report["heldout_corr_beta1_fat"] < -0.85
