"""Region painting from any rig, fatness and breast scores (jsoft.body.regions), per-vertex tissue parameters
(jsoft.sim.tissue)."""
import numpy as np
import pytest

import jsoft.body as jb
from jsoft.body import hostmath
from jsoft.body import regions as R
from jsoft.body.io import SMPL_JOINT_NAMES
from jsoft.body.toy import toy_body
from jsoft.errors import InputError
from jsoft.sim import tissue as TI


@pytest.fixture(scope="module")
def default():
    body = jb.default()
    return body, R.paint(body)


def test_known_rigs_map_and_unknown_rig_is_named():
    assert tuple(TI.REGIONS) == R.SOFT_REGIONS  # the design table has a row for every painted soft region
    assert R.joint_parts(SMPL_JOINT_NAMES)[SMPL_JOINT_NAMES.index("left_hip")] == "thigh"
    cmu = ("Hips", "LHipJoint", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase", "LowerBack", "Spine", "Spine1",
           "Neck", "Neck1", "Head", "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand", "LeftFingerBase",
           "LeftHandIndex1", "LThumb", "RightArm", "RThumb", "RHipJoint")
    parts = dict(zip(cmu, R.joint_parts(cmu)))
    assert parts["LeftUpLeg"] == "thigh" and parts["RightArm"] == "upper_arm" and parts["RThumb"] == "hand"
    assert set(R.joint_parts(toy_body().joint_names)) == {"pelvis", "chest", "head", "thigh", "shin"}
    with pytest.raises(InputError, match="unknown rig: cannot map joints joint_0, joint_1"):
        R.joint_parts([f"joint_{k}" for k in range(5)])


def test_default_body_regions_sit_where_anatomy_says(default):
    body, reg = default
    v = np.asarray(body.template)
    n = hostmath.vertex_normals(v, body.faces)
    assert np.allclose(reg.weights.sum(1), 1.0, atol=1e-5)
    mid = {name: v[reg.mask(name)].mean(0) for name in reg.names if reg.mask(name).any()}
    facing = {name: n[reg.mask(name)].mean(0) for name in mid}
    j = {name: np.asarray(body.j_template)[body.joint_index(name)] for name in ("LeftUpLeg", "LeftLeg", "Spine1", "Head")}
    assert facing["breasts"][2] > 0.5 and mid["breasts"][1] > j["Spine1"][1] - 0.1  # chest front
    assert facing["belly"][2] > 0.5 and j["LeftUpLeg"][1] < mid["belly"][1] < j["Spine1"][1]
    assert facing["buttocks"][2] < -0.5 and facing["upper_back"][2] < -0.5 and facing["calves"][2] < -0.3
    assert j["LeftLeg"][1] < mid["thighs"][1] < j["LeftUpLeg"][1] and mid["calves"][1] < j["LeftLeg"][1]
    assert mid["cheeks"][1] > j["Head"][1] - 0.05
    # the lower face: from the cheekbones down past the mouth (jowls) to the underside of the jaw
    cheeks = reg.mask("cheeks")
    assert v[cheeks, 1].max() > j["Head"][1] + 0.03 and v[cheeks, 1].min() < j["Head"][1] - 0.04
    assert (cheeks & (n[:, 1] < -0.5)).sum() >= 10 and (v[cheeks, 2] > j["Head"][2]).all()
    # hands, feet, head top and shins are stiff; the blend keeps stiff vertices wholly stiff
    stiff = reg.mask("stiff")
    for joint in ("LeftHand", "LeftFoot"):
        near = np.linalg.norm(v - np.asarray(body.j_template)[body.joint_index(joint)], axis=1) < 0.05
        assert stiff[near].all()
    assert np.allclose(reg.weights[stiff, reg.index("stiff")], 1.0)
    # left-right symmetric painting (the default body is exactly symmetric)
    assert (reg.label == reg.label[np.asarray(body.mirror_vertices)]).mean() > 0.98


def test_fatness_and_tissue_scale_with_shape(default):
    body, reg = default
    stats = R.population_stats(body)
    betas = np.zeros((3, body.num_betas))
    betas[:, 1] = [-2.5, 0.0, 2.5]  # negative beta[1] = heavier
    phi = R.fatness(body, betas, stats)
    assert phi[0] > 1.5 and abs(phi[1]) < 0.5 and phi[2] < -1.5
    heavy, _ = TI.tissue(body, betas[0], reg, stats=stats)
    thin, _ = TI.tissue(body, betas[2], reg, stats=stats)
    belly = reg.mask("belly") & (heavy.soft > 0) & (thin.soft > 0)
    assert np.median(heavy.thickness[belly]) > 2.5 * np.median(thin.thickness[belly])  # thicker ...
    assert np.median(heavy.freq[belly]) < 0.5 * np.median(thin.freq[belly])  # ... and slower
    assert ((heavy.freq >= 1.5) & (heavy.freq <= 20.0)).all() and ((thin.freq >= 1.5) & (thin.freq <= 20.0)).all()
    assert (heavy.thickness[heavy.soft == 0] == 0).all()


def test_breast_score_separates_flat_and_female_chests(default):
    body, reg = default
    # the direction in beta space that grows the breasts most (a least-squares fit over random shapes)
    rng = np.random.default_rng(0)
    betas = rng.normal(size=(200, body.num_betas))
    prom = R.breast_prominence(body, betas, reg)
    d = np.linalg.lstsq(np.c_[np.ones(len(betas)), betas], prom, rcond=None)[0][1:]
    d /= np.linalg.norm(d)
    flat, female = R.breast_prominence(body, -2 * d, reg), R.breast_prominence(body, 1.2 * d, reg)
    assert R.breast_score(flat) < 0.2 and R.breast_score(female) > 0.8
    p_f, info = TI.tissue(body, 1.2 * d, reg)
    p_m, _ = TI.tissue(body, -2 * d, reg)
    sel = reg.mask("breasts") & (p_f.soft > 0) & (p_m.soft > 0)
    assert info.breast > 0.8 and np.median(p_f.freq[sel]) < np.median(p_m.freq[sel])


def test_toy_body_is_painted_too():
    body = toy_body()
    reg = R.paint(body)
    params, info = TI.tissue(body, None, reg)
    assert params.soft.sum() > 20 and reg.mask("thighs").any() and reg.mask("stiff").any()
    assert info.breast == 0.0 or 0.0 <= info.breast <= 1.0
