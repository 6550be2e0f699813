"""jsoft.train.fit on a tiny ridge regression with a known closed-form answer."""
import os
import signal
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jsoft import checkpoint, train
from jsoft.errors import ConfigError, NumericalError

N, D, BS = 64, 4, 16  # 4 steps per epoch
RIDGE = 1e-3


def _data():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((N, D)).astype(np.float32)
    y = (x @ np.array([1.0, -2.0, 0.5, 3.0]) + 0.5 + 0.1 * rng.standard_normal(N)).astype(np.float32)
    return {"x": x, "y": y}


DATA = _data()


def _init():
    return {"w": jnp.zeros((D,), jnp.float32), "b": jnp.zeros((), jnp.float32)}


def loss_fn(params, batch, key):
    pred = batch["x"] @ params["w"] + params["b"]
    jitter = 1e-3 * jax.random.normal(key, pred.shape)  # the step key matters, like dropout would
    mse = jnp.mean(jnp.square(pred + jitter - batch["y"]))
    l2 = RIDGE * jnp.sum(jnp.square(params["w"]))
    return mse + l2, {"mse": mse, "l2": l2}


def _ridge_solution():
    """argmin mean((x w + b - y)^2) + RIDGE |w|^2, by the normal equations in float64."""
    x = np.concatenate([DATA["x"], np.ones((N, 1), np.float32)], 1).astype(np.float64)
    reg = np.diag([RIDGE * N] * D + [0.0])
    sol = np.linalg.solve(x.T @ x + reg, x.T @ DATA["y"].astype(np.float64))
    return sol[:D], sol[D]


CFG = train.TrainConfig(epochs=5, batch_size=BS, learning_rate=0.05, seed=3, checkpoint_every=5)


def _same(a, b):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7)


def test_converges_to_closed_form_ridge_solution():
    cfg = CFG._replace(epochs=75, schedule="cosine", checkpoint_every=0)
    params, hist = train.fit(loss_fn, _init(), DATA, cfg, progress=False)
    w, b = _ridge_solution()
    np.testing.assert_allclose(params["w"], w, atol=2e-2)
    np.testing.assert_allclose(params["b"], b, atol=2e-2)
    assert len(hist["loss"]) == 300 and hist["step"] == 300 and len(hist["epoch_loss"]) == 75
    assert hist["epoch_loss"][-1] < 0.05 * hist["epoch_loss"][0]
    # the recorded terms add up to the recorded loss
    np.testing.assert_allclose(np.add(hist["terms"]["mse"], hist["terms"]["l2"]), hist["loss"], rtol=1e-5)
    assert hist["steps_per_s"] > 0 and hist["samples_per_s"] == pytest.approx(BS * hist["steps_per_s"])
    assert hist["stopped"] == "done" and hist["resumed_from"] is None


def test_same_seed_same_params_and_seed_matters():
    a, ha = train.fit(loss_fn, _init(), DATA, CFG, progress=False)
    b, hb = train.fit(loss_fn, _init(), DATA, CFG, progress=False)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(x, y)
    assert ha["loss"] == hb["loss"]
    c, _ = train.fit(loss_fn, _init(), DATA, CFG._replace(seed=4), progress=False)
    assert not np.array_equal(a["w"], c["w"])


def test_resume_after_stop_and_interrupt_equals_uninterrupted(tmp_path):
    full, hist_full = train.fit(loss_fn, _init(), DATA, CFG, ckpt_dir=tmp_path / "a", progress=False)
    run = tmp_path / "b"
    _, h1 = train.fit(loss_fn, _init(), DATA, CFG, ckpt_dir=run, stop_after=7, progress=False)
    assert h1["stopped"] == "stop_after" and h1["step"] == 7
    assert [s for s, _ in train.list_checkpoints(run)] == [7, 5]  # mid-epoch, keep_checkpoints = 2

    def interrupt_at_13(step, params, record):
        if step == 13:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train.fit(loss_fn, _init(), DATA, CFG, ckpt_dir=run, callback=interrupt_at_13, progress=False)
    assert train.list_checkpoints(run)[0][0] == 13
    params, hist = train.fit(loss_fn, _init(), DATA, CFG, ckpt_dir=run, progress=False)
    assert hist["resumed_from"] == 13 and hist["step"] == 20
    _same(params, full)
    np.testing.assert_allclose(hist["loss"], hist_full["loss"], rtol=1e-6)
    # a finished run is not redone: it returns the stored result without training
    calls = []
    again, h3 = train.fit(loss_fn, _init(), DATA, CFG, ckpt_dir=run, progress=False,
                          callback=lambda *a: calls.append(a))
    assert calls == [] and h3["resumed_from"] == 20
    _same(again, full)
    # a different trajectory-changing config refuses to resume
    with pytest.raises(ConfigError, match="learning_rate=0.05"):
        train.fit(loss_fn, _init(), DATA, CFG._replace(learning_rate=0.01), ckpt_dir=run, progress=False)
    # a checkpoint of a different model refuses to load into this one
    from jsoft.errors import InputError

    with pytest.raises(InputError, match="parameter"):
        train.fit(loss_fn, {"w": jnp.zeros((D + 1,)), "b": jnp.zeros(())}, DATA, CFG, ckpt_dir=run,
                  progress=False)


def _child(ckpt_dir, kill_step):
    """Run in a subprocess: train and SIGKILL ourselves after step `kill_step` (no cleanup at all)."""
    def kill(step, params, record):
        if step == kill_step:
            os.kill(os.getpid(), signal.SIGKILL)

    train.fit(loss_fn, _init(), DATA, CFG._replace(checkpoint_every=3), ckpt_dir=ckpt_dir, callback=kill,
              progress=False)


def test_resume_after_real_sigkill_in_subprocess(tmp_path):
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = {**os.environ, "PYTHONPATH": root + os.pathsep + os.environ.get("PYTHONPATH", ""),
           "JAX_PLATFORMS": "cpu"}
    code = (f"import sys; sys.path.insert(0, {os.path.dirname(os.path.abspath(__file__))!r}); "
            f"import test_train; test_train._child({str(tmp_path)!r}, 11)")
    proc = subprocess.run([sys.executable, "-c", code], env=env, cwd=root, capture_output=True, timeout=120)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()[-2000:]
    assert train.list_checkpoints(tmp_path)[0][0] == 9  # the last checkpoint before the kill
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]
    cfg = CFG._replace(checkpoint_every=3)
    params, hist = train.fit(loss_fn, _init(), DATA, cfg, ckpt_dir=tmp_path, progress=False)
    full, _ = train.fit(loss_fn, _init(), DATA, cfg, progress=False)
    assert hist["resumed_from"] == 9
    _same(params, full)


def _batches_with_nan(epoch, key):
    """A batch function: 4 batches per epoch; epoch 2's second batch holds a NaN target (step 10)."""
    order = np.asarray(jax.random.permutation(key, N))
    for i in range(4):
        idx = order[i * BS:(i + 1) * BS]
        batch = {"x": DATA["x"][idx], "y": DATA["y"][idx].copy()}
        if epoch == 2 and i == 1:
            batch["y"][3] = np.nan
        yield batch


def test_nonfinite_loss_names_step_and_term_and_keeps_checkpoint(tmp_path):
    cfg = CFG._replace(checkpoint_every=4)
    with pytest.raises(NumericalError) as info:
        train.fit(loss_fn, _init(), _batches_with_nan, cfg, ckpt_dir=tmp_path, steps_per_epoch=4, progress=False)
    err = info.value
    assert "step 10" in str(err) and "'mse'" in str(err) and err.step == 10 and err.term == "mse"
    assert err.checkpoint == train.checkpoint_path(tmp_path, 8) and err.checkpoint in str(err)
    assert [s for s, _ in train.list_checkpoints(tmp_path)] == [8, 4]  # nothing written for the bad step
    tree, meta = checkpoint.load(err.checkpoint)
    assert meta["step"] == 8 and np.all(np.isfinite(tree["params"]["w"]))
    assert np.all(np.isfinite(err.params["w"]))  # in memory: the params after step 9, not updated by 10
    # the same run without the bad batch is an independent reference for those 9 good steps
    ref, _ = train.fit(loss_fn, _init(), lambda e, k: _batches_with_nan(min(e, 1), k), cfg,
                       steps_per_epoch=4, stop_after=9, progress=False)
    _same(err.params, ref)


def test_nonfinite_gradient_with_finite_loss_names_the_parameter():
    def grad_nan_loss(params, batch, key):
        base, aux = loss_fn(params, batch, key)
        # sqrt'(0) = inf: value 0, gradient NaN, only when the batch is flagged
        kink = jnp.sqrt(jnp.square(params["w"][0] * (1.0 - jnp.max(batch["flag"]))))
        return base + kink, {**aux, "kink": kink}

    data = {**DATA, "flag": np.zeros(N, np.float32)}
    data["flag"][5] = 1.0
    with pytest.raises(NumericalError) as info:
        train.fit(grad_nan_loss, _init(), data, CFG, progress=False)
    err = info.value
    assert err.term == "gradient" and "['w']" in str(err) and "['b']" not in str(err)
    assert "no checkpoint was written" in str(err)
    assert 1 <= err.step <= 4  # sample 5 is in one of the first epoch's batches


def test_validation_schedule_and_callable_data():
    seen = []

    def validate(params):
        seen.append(1)
        loss, _ = loss_fn(params, DATA, jax.random.key(0))
        return {"val_loss": loss}

    def batches(epoch, key):
        return _batches_with_nan(0, key)  # epoch 0 has no NaN

    _, hist = train.fit(loss_fn, _init(), batches, CFG._replace(validate_every=6), validate=validate,
                        steps_per_epoch=4, progress=True)  # the bar is drawn (to captured stderr)
    assert [v["step"] for v in hist["val"]] == [6, 12, 18, 20] and len(seen) == 4
    assert hist["val"][-1]["val_loss"] < hist["val"][0]["val_loss"]


def test_schedules_match_hand_formulas():
    cfg = train.TrainConfig(learning_rate=0.1, schedule="cosine", warmup_steps=10, final_lr_scale=0.1)
    lr = train.make_schedule(cfg, total_steps=110)
    assert float(lr(0)) == 0.0 and float(lr(5)) == pytest.approx(0.05)
    for t in (10, 35, 60, 110):
        frac = (t - 10) / 100
        assert float(lr(t)) == pytest.approx(0.1 * (0.1 + 0.9 * 0.5 * (1 + np.cos(np.pi * frac))), rel=1e-5)
    lin = train.make_schedule(cfg._replace(schedule="linear", warmup_steps=0), total_steps=100)
    assert float(lin(50)) == pytest.approx(0.1 * (1 - 0.5 * 0.9))
    with pytest.raises(ConfigError, match="needs the run length"):
        train.make_schedule(cfg, total_steps=None)


def test_config_validation_names_the_problem():
    with pytest.raises(ConfigError, match="YAML reads 1e-3 as a string"):
        train.check_config(train.TrainConfig(learning_rate="1e-3"))
    with pytest.raises(ConfigError, match="batch_size = 0"):
        train.check_config(train.TrainConfig(batch_size=0))
    with pytest.raises(ConfigError, match="schedule"):
        train.check_config(train.TrainConfig(schedule="cosin"))
    train.check_config(train.TrainConfig(epochs=3, clip_norm=1.0))
    with pytest.raises(ConfigError, match="fewer than training.batch_size"):
        train.fit(loss_fn, _init(), {k: v[:8] for k, v in DATA.items()}, CFG, progress=False)


def test_lr_scales_scale_one_group_and_resume_with_them(tmp_path):
    # Adam's first update is -lr * g / (|g| + eps) per entry: lr_scales multiplies it for one group only.
    cfg = train.TrainConfig(learning_rate=0.1, lr_scales=(("b", 0.25),))
    params = _init()
    grads = {"w": jnp.asarray([1.0, -2.0, 3.0, -4.0]), "b": jnp.asarray(5.0)}
    opt = train.make_optimizer(cfg, 10)
    updates, _ = opt.update(grads, opt.init(params), params)
    np.testing.assert_allclose(updates["w"], -0.1 * np.sign(grads["w"]), rtol=1e-4)  # float32 bias correction
    np.testing.assert_allclose(updates["b"], -0.025, rtol=1e-4)
    # factor 0 freezes the group through a whole fit while the rest trains
    frozen, _ = train.fit(loss_fn, _init(), DATA, CFG._replace(lr_scales=(("b", 0.0),), checkpoint_every=0),
                          progress=False)
    assert float(frozen["b"]) == 0.0 and np.abs(np.asarray(frozen["w"])).max() > 0.1
    # the checkpoint's meta stores the pairs as lists; the same config resumes, another one is refused
    run = CFG._replace(lr_scales=(("b", 0.5),), epochs=2)
    train.fit(loss_fn, _init(), DATA, run, ckpt_dir=tmp_path, progress=False)
    _, hist = train.fit(loss_fn, _init(), DATA, run._replace(epochs=3), ckpt_dir=tmp_path, progress=False)
    assert hist["resumed_from"] is not None
    with pytest.raises(ConfigError, match="lr_scales"):
        train.fit(loss_fn, _init(), DATA, run._replace(epochs=3, lr_scales=(("b", 0.4),)), ckpt_dir=tmp_path,
                  progress=False)
    with pytest.raises(ConfigError, match="lr_scales"):
        train.check_config(train.TrainConfig(lr_scales=(("b", -1.0),)))
