"""One generic training loop for every stage (ae, pose, regress).

    result = fit(loss_fn, params, data, TrainConfig(epochs=10, batch_size=256, learning_rate=1e-4),
                 ckpt_dir=run / "logs" / "ae_ckpt", validate=val_fn)
    params, history = result

`loss_fn(params, batch, key) -> (loss, aux)` is the user's pure loss; `aux` is a dict of scalar loss
terms (recorded per step, and named when one turns non-finite). The loop builds one jit-compiled
step from it (value_and_grad + optax Adam), feeds it batches and takes care of checkpoints,
resume, validation, progress and numerical guards.

Modules: `config` (TrainConfig, schedules, optimiser), `step` (the jitted step, batches, placement),
`checkpoints` (files, resume checks), `loop` (`fit`).

Determinism: the data order of epoch e is a pure function of (seed, e) and the step key of step s of
(seed, s), so a run resumed from any checkpoint ends with the same parameters as an uninterrupted
one, and the same seed gives the same numbers.

Data parallel: `fit(..., mesh=jsoft.distributed.data_mesh(n))` splits every batch over the mesh's
"data" axis in `step.place` and replicates params and optimiser state; the step is the same function, jit
with replicated outputs, so the compiler inserts the gradient all-reduce. The numbers are those of
one device up to float summation order (the batch mean is reduced in pieces). Without a mesh (or with
one device) nothing of this runs: the one-device path is unchanged. With several processes
(`jsoft.distributed.initialize`) every process runs the same loop on the same seed-determined batches,
holds only its devices' shards, and only process 0 writes checkpoints.
"""
from jsoft.train.checkpoints import checkpoint_path, list_checkpoints, load_latest
from jsoft.train.config import TrainConfig, TrainResult, check_config, make_optimizer, make_schedule
from jsoft.train.loop import fit
from jsoft.train.step import LossFn

__all__ = ["LossFn", "TrainConfig", "TrainResult", "check_config", "checkpoint_path", "fit", "list_checkpoints",
           "load_latest", "make_optimizer", "make_schedule"]
