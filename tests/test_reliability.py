"""Fault injection: bad input reaches the user as one line, killed runs resume, blow-ups are caught.

* the CLI, run as a real program, prints `error: <one line>` and exits 2 for a bad config, a damaged
  body / BVH / AMASS / model file, and a stage run before the stage it depends on;
* writers replace files atomically: a crash at any point leaves the old file (or none), never a part;
* a training run SIGKILLed at an arbitrary point after its first checkpoint, then rerun, ends with the
  same params as an uninterrupted run; SIGTERM checkpoints and exits like Ctrl-C;
* the numerical guard names the step and the loss term and keeps the last good checkpoint;
* `jsoft.apply` on 10,000 frames of real motion keeps its GRU state and offsets bounded.
Nothing here depends on timing: the kill waits for a checkpoint file, with a generous timeout.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jsoft
import resumable_run
from jsoft import checkpoint, train
from jsoft.errors import InputError, NumericalError
from jsoft.motion import SHIPPED_CLIPS
from smpl_files import write_smpl_pkl

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = Path(__file__).with_name("resumable_run.py")
ENV = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
WAIT_S = 180  # generous: the machine may be busy; only a broken run takes this long


# ---------------------------------------------------------------------------------------------
# the CLI: one line on stderr, exit status 2

def _cli_cases(tmp: Path) -> dict:
    """name -> (argv after `python -m experiments.run`, text the error line must contain)."""
    (tmp / "unknown_key.yaml").write_text("name: x\npose:\n  latnet: 4\n")
    (tmp / "flipped.yaml").write_bytes(b"name: x\nseed: \xff\xfe\n")
    write_smpl_pkl(tmp / "model.pkl")
    (tmp / "cut.pkl").write_bytes((tmp / "model.pkl").read_bytes()[:3000])
    (tmp / "bad_body.yaml").write_text(f"name: x\nbody: {tmp / 'cut.pkl'}\n")
    (tmp / "cut.bvh.gz").write_bytes((SHIPPED_CLIPS / "01_01.bvh.gz").read_bytes()[:5000])
    np.savez(tmp / "seq_poses.npz", poses=np.zeros((5, 150)), trans=np.zeros((5, 3)), mocap_framerate=np.array(60.0))
    run = tmp / "run_model"
    run.mkdir()
    jsoft.save(run / "model.msgpack", {"regressor": {"w": np.ones(3, np.float32)}, "soft_ae": {}}, {})
    raw = bytearray((run / "model.msgpack").read_bytes())
    raw[-2] ^= 0xFF
    (run / "model.msgpack").write_bytes(bytes(raw))
    order = tmp / "run_order"
    (order / "data").mkdir(parents=True)
    (order / "data" / "splits.json").write_text("{}")
    quick = str(ROOT / "experiments" / "configs" / "quick.yaml")
    out = str(tmp / "out")
    return {
        "unknown config key": (["pose", "--config", str(tmp / "unknown_key.yaml"), "--out", out], "unknown key 'pose.latnet'"),
        "binary garbage in config": (["pose", "--config", str(tmp / "flipped.yaml"), "--out", out], "not UTF-8"),
        "truncated SMPL pickle": (["pose", "--config", str(tmp / "bad_body.yaml"), "--out", out], "cut.pkl: not a readable SMPL pickle"),
        "truncated BVH": (["motion", "--clip", str(tmp / "cut.bvh.gz"), "--out", out], "cut.bvh.gz: damaged gzip data"),
        "AMASS of the wrong width": (["motion", "--clip", str(tmp / "seq_poses.npz"), "--out", out], "poses has shape (5, 150)"),
        "corrupted model": (["export", "--run", str(run), "--motion", str(SHIPPED_CLIPS / "02_01.bvh.gz"), "--out", out],
                            "checksum mismatch"),
        "stage before its input stage": (["regress", "--config", quick, "--out", str(order)],
                                         "run `python -m experiments.run fit` first"),
    }


# Run as real programs (a fresh interpreter, the `__main__` path); the rest in this process below.
AS_PROGRAM = ("unknown config key", "truncated SMPL pickle", "stage before its input stage")


def test_cli_program_prints_one_line_and_exits_2(tmp_path):
    cases = _cli_cases(tmp_path)
    # Started together, waited for together: the programs spend their time importing, not computing.
    procs = {name: subprocess.Popen([sys.executable, "-m", "experiments.run", *cases[name][0]], cwd=ROOT, env=ENV,
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for name in AS_PROGRAM}
    failures = []
    for name, proc in procs.items():
        _, err = proc.communicate(timeout=WAIT_S)
        problem = _check_error_line(proc.returncode, err, cases[name][1])
        if problem:
            failures.append(f"{name}: {problem}")
    assert not failures, "\n".join(failures)


def test_cli_main_prints_one_line_and_returns_2(tmp_path, capsys):
    from experiments.run import main

    failures = []
    for name, (argv, expected) in _cli_cases(tmp_path).items():
        rc = main(argv)
        problem = _check_error_line(rc, capsys.readouterr().err, expected)
        if problem:
            failures.append(f"{name}: {problem}")
    assert not failures, "\n".join(failures)


def _check_error_line(rc: int, stderr: str, expected: str) -> str | None:
    lines = stderr.strip().splitlines()
    if rc != 2 or len(lines) != 1 or not lines[0].startswith("error: ") or expected not in lines[0]:
        return f"exit {rc}, stderr {stderr[-1500:]!r} (wanted one line with {expected!r})"
    return None


# ---------------------------------------------------------------------------------------------
# atomic writers

def _writers(tmp: Path):
    """(name, path, write()) for every writer of the finished modules."""
    from experiments import common
    from jsoft.body.toy import toy_body
    from jsoft.files import save_npz, write_text

    yield "jsoft.body.save", tmp / "body.npz", lambda: jsoft.body.save(toy_body(), tmp / "body.npz")
    yield "checkpoint.save", tmp / "c.msgpack", lambda: checkpoint.save(tmp / "c.msgpack", {"w": np.ones(4)}, {"s": 1})
    yield "jsoft.save", tmp / "m.msgpack", lambda: jsoft.save(tmp / "m.msgpack", {"w": np.ones(4)})
    yield "files.save_npz", tmp / "a.npz", lambda: save_npz(tmp / "a.npz", {"x": np.arange(5)})
    yield "files.write_text", tmp / "r.md", lambda: write_text(tmp / "r.md", "# report\n")
    yield "common.write_text", tmp / "config.yaml", lambda: common.write_text(tmp / "config.yaml", "seed: 1\n")
    yield "common.update_metrics", tmp / "metrics.json", lambda: common.update_metrics(tmp, "fit", {"mm": 1.0})


def _temp_files(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if ".tmp" in p.name)


def test_writers_never_leave_a_partial_file(tmp_path, monkeypatch):
    for name, path, write in _writers(tmp_path):
        write()
        before = path.read_bytes()

        # A crash after the data went out but before the rename: the old file must survive whole.
        def crash(*args, **kwargs):
            raise KeyboardInterrupt("killed mid-write")

        monkeypatch.setattr(os, "replace", crash)
        with pytest.raises(KeyboardInterrupt):
            write()
        monkeypatch.undo()
        assert path.read_bytes() == before, f"{name} damaged the old file"
        assert _temp_files(tmp_path) == [], f"{name} left {_temp_files(tmp_path)}"
        write()  # and the writer still works afterwards
        assert path.read_bytes() == before


# ---------------------------------------------------------------------------------------------
# kill and resume

@pytest.fixture(scope="module")
def reference_params():
    """The uninterrupted run, trained in this process (same code, same seeds as the script)."""
    params, hist = resumable_run.run()
    assert hist["stopped"] == "done"
    return resumable_run.flatten(params)


def _child(ckpt: Path, out: Path, *flags) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(SCRIPT), str(ckpt), str(out), *flags], cwd=ROOT, env=ENV,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_checkpoint(ckpt: Path, proc: subprocess.Popen) -> None:
    deadline = time.monotonic() + WAIT_S
    while not train.list_checkpoints(ckpt):
        if proc.poll() is not None:
            raise AssertionError(f"the run ended before its first checkpoint: {proc.stderr.read()[-2000:]}")
        if time.monotonic() > deadline:
            proc.kill()
            raise AssertionError(f"no checkpoint in {ckpt} after {WAIT_S} s")
        time.sleep(0.02)


def _assert_same(out: Path, reference: dict) -> None:
    with np.load(out) as z:
        got = {k: z[k] for k in z.files}
    assert sorted(got) == sorted(reference)
    for key in reference:
        np.testing.assert_allclose(got[key], reference[key], rtol=1e-5, atol=1e-6, err_msg=key)


def _checkpoints_readable(ckpt: Path) -> list[int]:
    """Steps of the checkpoints; every one must load (a torn write would fail its checksum)."""
    steps = []
    for step, path in train.list_checkpoints(ckpt):
        _, meta = checkpoint.load(path)
        assert meta["step"] == step and meta["kind"] == "train_state"
        steps.append(step)
    # A kill in the middle of a write may leave the writer's hidden temp file, never a checkpoint name.
    assert all(name.startswith(".") and name.endswith(".tmp") for name in _temp_files(ckpt)), _temp_files(ckpt)
    return steps


def test_sigkill_then_rerun_ends_like_an_uninterrupted_run(tmp_path, reference_params):
    ckpt, out = tmp_path / "ckpt", tmp_path / "out.npz"
    # --pace slows the steps so the kill lands mid-run; --hold-at-end makes sure it can never come too late.
    proc = _child(ckpt, out, "--pace", "0.03", "--hold-at-end")
    _wait_for_checkpoint(ckpt, proc)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=WAIT_S)
    assert proc.returncode == -signal.SIGKILL
    assert not out.exists()
    steps = _checkpoints_readable(ckpt)
    assert steps, "the killed run left no checkpoint"
    # What a kill in the middle of `write_bytes` leaves (the kill above may or may not have done it):
    (ckpt / ".step_000000099.msgpack.k1ll3d.tmp").write_bytes(b"\x83half a checkpoint")

    again = _child(ckpt, out)
    stdout, stderr = again.communicate(timeout=WAIT_S)
    assert again.returncode == 0, stderr[-2000:]
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["stopped"] == "done" and summary["resumed_from"] == max(steps)
    _assert_same(out, reference_params)
    _checkpoints_readable(ckpt)
    assert _temp_files(ckpt) == [], "the resumed run should clear the killed writer's temp files"


def test_sigterm_checkpoints_and_resumes(tmp_path, reference_params):
    ckpt, out = tmp_path / "ckpt", tmp_path / "out.npz"
    proc = _child(ckpt, out, "--pace", "0.03", "--hold-at-end", "--sigterm")
    _wait_for_checkpoint(ckpt, proc)
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=WAIT_S)
    assert proc.returncode == 130 and stderr.strip().splitlines()[-1] == "interrupted: rerun the same command to resume"
    _, meta = checkpoint.load(train.list_checkpoints(ckpt)[0][1])
    assert meta["stopped"] == "interrupted"  # written on the way out, not only periodically
    # The rerun, in this process this time: the same code path as the CLI's resume.
    params, hist = resumable_run.run(ckpt)
    assert hist["resumed_from"] == meta["step"]
    for key, value in resumable_run.flatten(params).items():
        np.testing.assert_allclose(value, reference_params[key], rtol=1e-5, atol=1e-6, err_msg=key)


def test_redo_then_interrupt_then_resume_continues_the_redo(tmp_path, reference_params):
    """`--force` (resume=False) over a finished run, interrupted, then a plain rerun: it must continue
    the redo, not pick up the old run's higher-numbered checkpoints."""
    ckpt = tmp_path / "ckpt"
    resumable_run.run(ckpt)  # the old, finished run: checkpoints up to step 36
    train.fit(resumable_run.loss_fn, resumable_run.init_params(), resumable_run.dataset(), resumable_run.CONFIG,
              ckpt_dir=ckpt, resume=False, stop_after=10, progress=False)
    assert [s for s, _ in train.list_checkpoints(ckpt)] == [10, 8, 6]
    params, hist = resumable_run.run(ckpt)
    assert hist["resumed_from"] == 10
    for key, value in resumable_run.flatten(params).items():
        np.testing.assert_allclose(value, reference_params[key], rtol=1e-5, atol=1e-6, err_msg=key)


# ---------------------------------------------------------------------------------------------
# numerical guards

def test_nonfinite_loss_is_named_and_last_good_checkpoint_kept(tmp_path, capsys):
    ckpt = tmp_path / "ckpt"
    assert resumable_run.main([str(ckpt), str(tmp_path / "out.npz"), "--nan-at", "9"]) == 2
    line = capsys.readouterr().err.strip()
    assert line == (f"error: non-finite loss term 'mse' = nan at step 9 (epoch 1); training stopped, "
                    f"last good checkpoint {train.checkpoint_path(ckpt, 8)}")
    assert [s for s, _ in train.list_checkpoints(ckpt)] == [8, 6, 4]  # nothing written for the bad step
    tree, _ = checkpoint.load(train.checkpoint_path(ckpt, 8))
    assert all(np.all(np.isfinite(v)) for v in jax.tree_util.tree_leaves(tree["params"]))
    with pytest.raises(NumericalError, match="at step 9"):  # a rerun meets the same bad batch: same message
        resumable_run.run(ckpt, nan_at=9)


def test_saved_model_with_nan_is_refused(tmp_path):
    jsoft.save(tmp_path / "m.msgpack", {"regressor": {"w": np.array([1.0, np.nan], np.float32)}, "soft_ae": {}})
    with pytest.raises(InputError, match=r"parameter \['regressor'\]\['w'\] holds non-finite values"):
        jsoft.load(tmp_path / "m.msgpack")


# ---------------------------------------------------------------------------------------------
# apply on 10,000 frames of real motion

FRAMES = 10_000
WINDOW = 1000


def _long_motion(body, frames: int):
    """Real CMU clips at 60 fps, concatenated (and looped) to `frames` frames.

    Each clip is moved on the floor so that it starts where the previous one ended: the root path is
    continuous, as in one long capture, instead of jumping back at every join.
    """
    from jsoft.motion import load_bvh, resample, retarget

    clips = []
    for name in ("01_01", "05_02", "02_01", "07_01"):
        theta, trans, fps = retarget(load_bvh(SHIPPED_CLIPS / f"{name}.bvh.gz"), body)
        theta, trans = resample(theta, trans, fps, 60.0)
        clips.append((np.asarray(theta, np.float32), np.asarray(trans, np.float32)))
    thetas, transes, end, total, i = [], [], None, 0, 0
    while total < frames:
        theta, trans = clips[i % len(clips)]
        trans = trans.copy()
        if end is not None:
            trans[:, [0, 2]] += end[[0, 2]] - trans[0, [0, 2]]
        thetas.append(theta)
        transes.append(trans)
        end, total, i = trans[-1], total + len(theta), i + 1
    return np.concatenate(thetas)[:frames], np.concatenate(transes)[:frames], clips[0]


@pytest.fixture(scope="module")
def long_run():
    """(params, gamma (T, D), beta) of a model built by the real init functions on a real clip's statistics."""
    from test_export import make_model

    body = jsoft.body.default()
    theta, trans, first_clip = _long_motion(body, FRAMES)
    params, _ = make_model(body, motions=[first_clip])
    gamma = jax.jit(jsoft.descriptor, static_argnums=3)(params, jnp.asarray(theta), jnp.asarray(trans), 60.0)
    beta = jnp.asarray(np.linspace(-1.5, 1.5, body.num_betas), jnp.float32)
    return params, gamma, beta


def _states_and_offsets(params, gamma, beta, chunk: int = 500):
    """GRU state norm per frame and offsets (as max |offset| per frame) over the whole sequence.

    The state is carried across chunks with the streaming `jsoft.step`, so this is exactly `apply` on
    the whole sequence without holding (T, V, 3) offsets in memory at once.
    """
    @jax.jit
    def run_chunk(state, g):
        def one(s, g_t):
            s, off = jsoft.step(params, s, g_t, beta)
            return s, (jnp.linalg.norm(s), jnp.max(jnp.abs(off)), jnp.all(jnp.isfinite(off)))

        return jax.lax.scan(one, state, g)

    state = jsoft.init_state(params)
    norms, peaks, finite = [], [], []
    for start in range(0, gamma.shape[0], chunk):
        state, (n, p, f) = run_chunk(state, gamma[start:start + chunk])
        norms.append(np.asarray(n))
        peaks.append(np.asarray(p))
        finite.append(np.asarray(f))
    return np.concatenate(norms), np.concatenate(peaks), np.concatenate(finite)


def _assert_bounded(norms, peaks, finite, max_offset_m: float):
    assert np.all(finite) and np.all(np.isfinite(norms)), "non-finite offsets or GRU state"
    first, last = norms[:WINDOW].mean(), norms[-WINDOW:].mean()
    assert last <= 1.5 * first + 1e-3, f"GRU state drifts: mean norm {first:.3f} over the first {WINDOW} frames, {last:.3f} over the last"
    assert norms.max() <= 3.0 * max(norms[:WINDOW].max(), 1e-3), "GRU state explodes somewhere in the sequence"
    assert peaks.max() < max_offset_m, f"offsets up to {peaks.max():.3f} m"
    assert peaks[-WINDOW:].max() <= 1.5 * peaks[:WINDOW].max() + 1e-4, "offsets grow over the sequence"


def test_apply_on_10k_frames_of_real_motion_stays_bounded(long_run):
    params, gamma, beta = long_run
    assert gamma.shape[0] == FRAMES and bool(jnp.all(jnp.isfinite(gamma)))
    # The descriptor itself must not drift on a long capture (velocities, not positions).
    # (Means, not maxima: the joins between clips give one-frame spikes in the accelerations.)
    g = np.abs(np.asarray(gamma))
    assert g[-WINDOW:].mean() <= 2.0 * g[:WINDOW].mean()
    norms, peaks, finite = _states_and_offsets(params, gamma, beta)
    _assert_bounded(norms, peaks, finite, max_offset_m=0.5)
    # And the streaming numbers are `apply`'s numbers (a short check, the whole sequence would be 400 MB).
    ref = jsoft.apply(params, gamma[:200], beta)
    assert float(jnp.max(jnp.abs(ref))) == pytest.approx(float(peaks[:200].max()), rel=1e-4, abs=1e-7)


TRAINED = sorted(Path(ROOT / "runs").glob("*/model.msgpack"))


@pytest.mark.skipif(not TRAINED, reason="no trained runs/*/model.msgpack yet")
@pytest.mark.parametrize("model", TRAINED, ids=[p.parent.name for p in TRAINED])
def test_trained_model_on_10k_frames_stays_bounded(model):
    params, meta = jsoft.load(model)
    body = jsoft.body.default()
    if meta.get("num_vertices") not in (None, body.num_vertices):
        pytest.skip(f"{model} is for a {meta['num_vertices']}-vertex body, not the default one")
    theta, trans, _ = _long_motion(body, FRAMES)
    gamma = jax.jit(jsoft.descriptor, static_argnums=3)(params, jnp.asarray(theta), jnp.asarray(trans), 60.0)
    norms, peaks, finite = _states_and_offsets(params, gamma, jnp.zeros(body.num_betas, jnp.float32))
    _assert_bounded(norms, peaks, finite, max_offset_m=0.15)  # soft tissue moves centimetres, not decimetres
