"""The volume engine's validation (`jsoft.sim.volume.checks`, `jsoft.sim.nonlinearity`,
`experiments.volume_validation`): each measure against a case whose answer is known without the engine."""
import json

import numpy as np
import pytest

from experiments.data_validation import validate_dataset
from experiments.run import main
from experiments.common import volume_config
from experiments.volume_validation import VOLUME_TARGETS, Budget, judged
from jsoft.body import default
from jsoft.body.toy import toy_body
from jsoft.data.store import read_splits
from jsoft.sim.nonlinearity import Offsets, subspace_errors, supported_sizes
from jsoft.sim.signals import ar2_residual_fast
from jsoft.sim.volume import VolumeConfig, VolumeSimulator
from jsoft.sim.volume.checks import contact_depths, gravity_sag, penetration_depth
from test_data_engine import volume_run_config


@pytest.mark.parametrize("row", sorted(VOLUME_TARGETS))
def test_judged_entries_flip_at_their_bounds(row):
    lo, hi = VOLUME_TARGETS[row]
    entry = judged(row, 1.5)
    assert set(entry) == {"value", "target", "ok"} and entry["target"] == [lo, hi]
    for bound, inward in ((lo, 1.0), (hi, -1.0)):
        if bound is None:
            continue
        step = 1e-6 * max(abs(bound), 1.0)
        assert judged(row, bound)["ok"] and judged(row, bound + inward * step)["ok"]  # bounds are inclusive
        assert not judged(row, bound - inward * step)["ok"]
    assert not judged(row, float("nan"))["ok"]


def sphere(radius: float, centre, n_lat: int = 32, n_lon: int = 64):
    """A closed UV sphere with outward counter-clockwise faces, poles on the y axis."""
    verts = [[0.0, 1.0, 0.0]]
    for i in range(1, n_lat):
        p = np.pi * i / n_lat
        verts += [[np.sin(p) * np.sin(2 * np.pi * j / n_lon), np.cos(p), np.sin(p) * np.cos(2 * np.pi * j / n_lon)]
                  for j in range(n_lon)]
    verts.append([0.0, -1.0, 0.0])
    ring = lambda i, j: 1 + (i - 1) * n_lon + j % n_lon  # noqa: E731
    faces = [[0, ring(1, j), ring(1, j + 1)] for j in range(n_lon)]
    for i in range(1, n_lat - 1):
        for j in range(n_lon):
            faces += [[ring(i, j), ring(i + 1, j), ring(i, j + 1)], [ring(i, j + 1), ring(i + 1, j), ring(i + 1, j + 1)]]
    last = len(verts) - 1
    faces += [[last, ring(n_lat - 1, j + 1), ring(n_lat - 1, j)] for j in range(n_lon)]
    return np.asarray(verts) * radius + np.asarray(centre, np.float64), np.asarray(faces)


def test_penetration_depth_of_overlapping_spheres_is_their_overlap():
    r, overlap = 0.1, 0.01
    vb, fb = sphere(r, (0.0, 0.0, 0.0))
    n = vb - vb.mean(0)
    assert (np.einsum("fc,fc->f", np.cross(vb[fb[:, 1]] - vb[fb[:, 0]], vb[fb[:, 2]] - vb[fb[:, 0]]),
                      n[fb].mean(1)) > 0).all()  # faces wind outwards
    part = np.ones(len(vb), bool)
    va, fa = sphere(r, (0.0, -(2 * r - overlap), 0.0))  # its north pole is `overlap` inside b's south pole
    d = penetration_depth(va, vb, fb, part)
    np.testing.assert_allclose(d.max(), overlap, rtol=0.02)
    truth = np.maximum(r - np.linalg.norm(va, axis=1), 0.0)  # each point's depth inside the true sphere b
    assert (d > 0).sum() > 10 and np.abs(d - truth).max() < 0.05 * overlap  # the whole lens, not only the tip
    gap, _ = sphere(r, (0.0, -(2 * r + overlap), 0.0))
    assert penetration_depth(gap, vb, fb, part).max() == 0.0
    assert penetration_depth(vb, vb, fb, part).max() < 1e-12  # the surface itself is not inside
    inner = np.array([[0.0, r - 0.03, 0.0], [0.0, 0.0, 0.0]])  # 3 cm under b's north pole; b's centre
    got = penetration_depth(inner, vb, fb, part, radius=0.05)
    np.testing.assert_allclose(got[0], 0.03, rtol=0.02)
    assert got[1] == 0.0  # farther than `radius` from the surface: not measured
    # Both spheres as one mesh with two parts: each is the other's depth, the pair gives the overlap.
    verts, faces = np.concatenate([va, vb]), np.concatenate([fa, fb + len(va)])
    a = np.arange(len(verts)) < len(va)
    np.testing.assert_allclose(contact_depths(verts[None], faces, {"p": (a, ~a)})["p"], [overlap], rtol=0.02)


def test_subspace_errors_on_a_low_rank_signal_leave_the_noise():
    body = toy_body()
    rng = np.random.default_rng(0)
    basis = rng.normal(size=(3, body.num_vertices, 3)) * 0.01  # the signal lies in a 3-dimensional subspace
    sigma = 1e-4  # plus isotropic noise of 0.1 mm per coordinate
    rest = np.asarray(body.template, np.float32)[None]

    def frames(n):
        d = np.einsum("nk,kvc->nvc", rng.normal(size=(n, 3)), basis) + rng.normal(size=(n, body.num_vertices, 3)) * sigma
        return Offsets(d.astype(np.float32), np.zeros(n, np.int32), rest)

    assert supported_sizes((25, 50, 100), 41) == [20] and supported_sizes((1, 3), 200) == [1, 3]
    train, test = frames(200), frames(80)
    pca_only = {r["size"]: r for r in subspace_errors(train, test, body.faces, sizes=(1, 3, 40), steps=0)["rows"]}
    assert pca_only[1]["pca_mm"] > 0.3 * np.linalg.norm(test.delta, axis=-1).mean() * 1000  # misses 2 of 3 axes
    # Three components leave the noise: the mean length of a 3-d normal vector, sqrt(8 / pi) sigma.
    np.testing.assert_allclose(pca_only[3]["pca_mm"], 1000 * np.sqrt(8 / np.pi) * sigma, rtol=0.05)
    assert pca_only[40]["pca_mm"] <= pca_only[3]["pca_mm"] and pca_only[3]["ae_mm"] is None
    (row,) = subspace_errors(train, test, body.faces, sizes=(3,), steps=5, hidden=16, units=1)["rows"]
    assert row["pca_mm"] == pca_only[3]["pca_mm"]
    assert row["ae_mm"] < 2 * row["pca_mm"]  # the autoencoder starts at the PCA optimum; 5 steps stay near it


def test_ar2_residual_vanishes_on_an_exactly_linear_system():
    rng = np.random.default_rng(1)
    a1, a2 = np.diag([1.9, 1.8, 1.7, 1.6]), np.diag([-0.95, -0.9, -0.85, -0.8])  # damped oscillators
    b = rng.normal(size=(2, 4))
    lift = rng.normal(size=(4, 30))  # code -> 10 vertices x 3
    seqs, inputs = [], []
    for _ in range(3):
        x = rng.normal(size=(200, 2))
        z = np.zeros((200, 4))
        for t in range(2, 200):
            z[t] = z[t - 1] @ a1 + z[t - 2] @ a2 + x[t] @ b
        seqs.append((z @ lift).reshape(200, 10, 3))
        inputs.append(x)
    assert ar2_residual_fast(seqs, inputs, np.ones(10, bool), components=25, ridge=1e-6)["residual"] < 1e-3
    # The default ridge (1e-3, as the validation runs it) shrinks these slow poles' coefficients a little.
    assert ar2_residual_fast(seqs, inputs, np.ones(10, bool), components=25)["residual"] < 0.05
    noisy = ar2_residual_fast([s + rng.normal(size=s.shape) * s.std() for s in seqs], inputs, np.ones(10, bool),
                              components=25)
    assert noisy["residual"] > 0.3  # white noise is not predictable from the past


def test_bending_forward_sags_along_the_rest_space_load():
    body = toy_body()
    sim = VolumeSimulator(body, VolumeConfig(iterations=6, burn_in=5, chunk=30), batch=1)
    # 30 degrees: the toy's one spine joint bent further makes an LBS crease over its chest (pinned flesh).
    a = np.radians(30.0)
    out = gravity_sag(sim, degrees=30.0, frames=90, settle=60, regions=("breasts",))
    assert out["rest_max_mm"] < 0.1  # the rest pose is the gravity equilibrium: nothing moves
    breasts = out["regions"]["breasts"]
    # Rest-space gravity of the chest turned by a about +x is R^T g = g (0, -cos a, sin a); relative to the
    # template (sagged by g itself) the load is g (0, 1 - cos a, sin a): forward and a little up.
    load = np.array([0.0, 1.0 - np.cos(a), np.sin(a)])
    mean = np.asarray(breasts["mean_mm"])
    assert breasts["sag_mm"] > 0.2 and mean @ load > 0.9 * np.linalg.norm(mean) * np.linalg.norm(load)
    assert breasts["direction_cos"] > 0.9  # the check's own load (from the skinning) agrees
    assert out["drift_mm"] < 0.1 * breasts["max_mm"]  # settled: far less motion than the sag


def test_volume_branch_of_validate_dataset_judges_every_target(tmp_path):
    config = volume_run_config(tmp_path, 30, 1, -0.5, {"chunk": 20, "iterations": 3})
    run = tmp_path / "run"
    assert main(["data", "--config", str(config), "--out", str(run)]) == 0
    from experiments.config import load_config

    cfg = load_config(str(config))
    budget = Budget(clip_frames=30, still_frames=20, bend_frames=30, settle_frames=20, fat_phis=(-2.0, 0.0, 2.0),
                    fat_motions=1, contact_stride=10, decay_window=0.4, ae_sizes=(25,), ae_steps=0, ae_stride=2)
    lines = []
    summary = validate_dataset(run, default(), read_splits(run), config=volume_config(cfg), model="volume",
                               budget=budget, progress=lines.append)
    tgt = summary["targets"]
    rows = {"rest_still_max_mm", "posed_still_drift_mm", "galilean_max_mm", "iterations_rel_rms", "substeps_rel_rms",
            "inverted_tet_frames", "nan_sequences", "volume_change_max",
            "gravity_sag_mm_belly", "gravity_sag_mm_breasts", "penetration_mm_thighs", "penetration_mm_arm_torso",
            "whole_body_mean_mm", "running_soft_max_mm", "still_vertex_fraction", "energy_above_15hz", "fat_ratio",
            "fat_speed_ratio", "fat_monotonic"}
    assert rows <= set(tgt) and any(k.startswith("free_decay_hz_") for k in tgt)
    for name, entry in tgt.items():
        assert set(entry) == {"value", "target", "ok"} and isinstance(entry["ok"], bool), name
        assert entry["ok"] == (np.isfinite(entry["value"]) and
                               all(b is None or (entry["value"] - b) * s >= 0 for b, s in zip(entry["target"], (1, -1))))
    assert tgt["nan_sequences"]["value"] == 0 and summary["all_ok"] == all(e["ok"] for e in tgt.values())
    (row,) = summary["nonlinearity"]["pca_vs_ae"]  # ae_steps 0: PCA only (the autoencoder has its own test)
    assert row["size"] < 25 and row["pca_mm"] > 0 and row["ae_mm"] is None  # 25 clipped to what 30 frames support
    assert np.isfinite(summary["linearity_residual"])
    report = json.loads((run / "data" / "validation.json").read_text())
    assert report["targets"].keys() == tgt.keys() and report["engine"] == "volume"
    assert (run / "figures" / "volume_validation.png").stat().st_size > 0
    assert len(lines) >= 5 and all(line.startswith("validate (volume)") for line in lines)
