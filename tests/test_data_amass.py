"""The data stage takes an AMASS folder as its mocap source (`data.mocap`): SMPL+H and SMPL-X sequences in
subject folders, shape-only files beside them, retargeted onto the default CMU-rig body and simulated."""
import json

import numpy as np
import yaml

from experiments.run import main
from jsoft.data.dyna import DynaFile
from smpl_files import amass_smplh_arrays, write_stageii


def test_data_stage_simulates_amass_sequences_on_the_default_body(tmp_path):
    mocap = tmp_path / "amass" / "DFaust_67" / "50004"
    mocap.mkdir(parents=True)
    for i, name in enumerate(["50004_jiggle_on_toes_poses", "50004_knees_poses", "50004_hips_poses"]):
        np.savez(mocap / f"{name}.npz", **amass_smplh_arrays(t=40, seed=i, rate=np.int64(60)))
    np.savez(mocap / "shape.npz", betas=np.zeros(16), gender=np.array(b"female"))  # shape only: skipped
    write_stageii(mocap, "50004_punching", t=80)  # SMPL-X at 120 fps, and its female_stagei.npz
    config = tmp_path / "amass.yaml"
    config.write_text(yaml.safe_dump({
        "name": "amass", "seed": 0, "body": "default",
        "data": {"mocap": str(tmp_path / "amass"), "train_subjects": [[0.0, -1.0]], "test_subjects": [[0.5, 0.5]],
                 "validation_subjects": [], "validation_motions": 0, "mirrors": False,
                 "held_out_motions": ["50004_punching_stageii"], "test_body_train_motions": 1,
                 "test_body_new_motions": 1, "new_motion_subjects": 1, "max_frames": 40, "batch": 4,
                 "renders": 1},
        # The surface model: these synthetic poses are white noise frame to frame (limbs at metres per
        # second), which the volume engine rightly stops as blow-ups; this test is about reading AMASS.
        "sim": {"model": "membrane"}}))
    run = tmp_path / "run"
    assert main(["data", "--config", str(config), "--out", str(run)]) == 0
    splits = json.loads((run / "data" / "splits.json").read_text())
    every = splits["sequences"]["train"] + splits["sequences"]["test"]
    assert "a00_50004_punching_stageii" in splits["sequences"]["test"]
    assert {n.split("_", 1)[1] for n in every} <= {"50004_jiggle_on_toes_poses", "50004_knees_poses",
                                                   "50004_hips_poses", "50004_punching_stageii"}
    with DynaFile(run / "data" / "dyna.h5") as f:
        assert sorted(f.names) == sorted(every)
        verts = f.read("a00_50004_punching_stageii")
    assert verts.shape[0] == 40 and np.all(np.isfinite(verts))  # 80 frames at 120 fps -> 40 at 60 fps
