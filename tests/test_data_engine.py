"""The data stage's engine switch (`sim.model`): the volumetric engine writes the same Dyna-layout output and
truth as the membrane, and a blow-up ends only its own sequence."""
import json

import numpy as np
import pytest
import yaml

from experiments.config import load_config
from experiments.run import main
from jsoft.body import default
from jsoft.body.lbs import skin
from jsoft.data.dyna import DynaFile
from jsoft.data.store import read_truth
from jsoft.errors import ConfigError
from smpl_files import amass_smplh_arrays


def smooth_sequence(t: int, seed: int, jump_at: int | None = None) -> dict:
    """An AMASS SMPL+H sequence of a standing body swaying gently (the fixture's random poses are jittery);
    jump_at: the root teleports 2 m sideways at that frame (a broken capture: no flesh keeps up with it)."""
    arr = amass_smplh_arrays(t=t, seed=seed, rate=np.int64(60))
    time = np.arange(t) / 60.0
    poses = np.zeros((t, 156))
    poses[:, 0] = np.pi / 2  # standing, Z up
    poses[:, 3 * 3 + 0] = 0.15 * np.sin(2 * np.pi * 1.5 * time + seed)  # spine sway
    trans = np.stack([0.5 * time, np.zeros(t), 0.95 + 0.02 * np.abs(np.sin(2 * np.pi * 1.5 * time))], 1)
    if jump_at is not None:
        trans[jump_at:, 0] += 2.0
    arr.update(poses=poses, trans=trans)
    return arr


def volume_run_config(tmp_path, frames: int, batch: int, train_beta1: float, volume: dict, jump: bool = False):
    """A tiny volume-engine run config on synthetic AMASS clips (calm_a, calm_b, and `jump` whose root
    teleports 2 m halfway): one train and one test body; returns the config's path."""
    mocap = tmp_path / "amass" / "S1"
    mocap.mkdir(parents=True)
    for i, name in enumerate(["calm_a", "calm_b"]):
        np.savez(mocap / f"{name}_poses.npz", **smooth_sequence(frames, i))
    if jump:
        np.savez(mocap / "jump_poses.npz", **smooth_sequence(frames, 2, jump_at=frames // 2))
    config = tmp_path / "volume.yaml"
    config.write_text(yaml.safe_dump({
        "name": "volume", "seed": 0, "body": "default",
        "data": {"mocap": str(tmp_path / "amass"), "train_subjects": [[0.0, train_beta1]], "test_subjects": [[0.5, 0.5]],
                 "validation_subjects": [], "validation_motions": 0, "mirrors": False, "held_out_motions": [],
                 "test_body_train_motions": 1, "test_body_new_motions": 0, "new_motion_subjects": 1,
                 "max_frames": frames, "burn_in": 10, "batch": batch, "renders": 1},
        "sim": {"model": "volume", "volume": volume}}))
    return config


def test_volume_engine_writes_the_dataset_and_a_blow_up_ends_only_its_sequence(tmp_path, capsys):
    config = volume_run_config(tmp_path, 24, 4, -1.0, {"chunk": 34}, jump=True)
    run = tmp_path / "run"
    assert main(["data", "--config", str(config), "--out", str(run)]) == 0
    log = capsys.readouterr().out
    assert "blew up in sequence a00_jump_poses at frame 1" in log  # the teleport is at clip frame 12
    splits = json.loads((run / "data" / "splits.json").read_text())
    every = splits["sequences"]["train"] + splits["sequences"]["test"]
    assert sorted(splits["failed"]) == ["a00_jump_poses"]
    assert "a00_jump_poses" not in every and {"a00_calm_a_poses", "a00_calm_b_poses"} <= set(every)
    assert not (run / "data" / "truth" / "a00_jump_poses.npz").exists()
    body = default()
    total, count = 0.0, 0
    with DynaFile(run / "data" / "dyna.h5") as f:
        assert sorted(f.names) == sorted(every)
        for name in every:
            t = read_truth(run, name)
            verts = f.read(name)
            assert verts.shape == (24, body.num_vertices, 3) and np.isfinite(t["offsets"]).all()
            total += float(np.linalg.norm(t["offsets"], axis=-1).sum())
            count += t["offsets"].shape[0] * t["offsets"].shape[1]
            if name == "a00_calm_a_poses":  # rest-space truth: LBS(v + Delta) = the simulated skin
                posed = np.asarray(skin(body, t["beta"], t["theta"], t["trans"], t["offsets"]))
                assert np.abs(posed - verts).max() < 2e-4  # float16 mm storage of Delta
                assert np.abs(t["offsets"]).max() > 1e-4  # the flesh moved
    data = json.loads((run / "metrics.json").read_text())["data"]
    assert data["model"] == "volume" and data["failed"].keys() == {"a00_jump_poses"}
    np.testing.assert_allclose(data["truth_offset_mm"], 1000.0 * total / count, rtol=1e-2)  # float16 truth


def test_sim_section_is_checked_and_defaults_to_the_volume_model():
    assert load_config(None)["sim"] == {"model": "volume", "volume": {}}
    assert load_config("experiments/configs/quick.yaml")["sim"]["model"] == "membrane"
    with pytest.raises(ConfigError, match="'sim.model' = 'fem'.*membrane, volume"):
        load_config(None, {"sim": {"model": "fem"}})
    with pytest.raises(ConfigError, match="unknown key 'sim.volume.step'"):
        load_config(None, {"sim": {"model": "volume", "volume": {"step": 0.1}}})
    with pytest.raises(ConfigError, match="'sim.volume.iterations' = 2.5"):
        load_config(None, {"sim": {"volume": {"iterations": 2.5}}})
    assert load_config(None, {"sim": {"volume": {"max_speed": 5}}})["sim"]["volume"] == {"max_speed": 5}
