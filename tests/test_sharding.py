"""Data parallelism (jsoft.distributed) on forced CPU devices: 4 devices give the numbers of 1.

Each multi-device check runs in a subprocess started with XLA_FLAGS=--xla_force_host_platform_device_count=4
(the flag must be set before JAX starts, and the rest of the suite runs on one device); the script prints
one JSON line of measured differences. The multi-host check starts two processes of two devices each,
joined by jax.distributed on localhost. Settings, shards and config keys are tested in process.
"""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from jsoft import distributed
from jsoft.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def _env(devices: int, **extra) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JSOFT_", "JAX_COORDINATOR"))}
    env.update(XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}", JAX_PLATFORMS="cpu",
               PYTHONPATH=str(ROOT), **extra)
    return env


def _run(script: str, devices: int = 4, timeout: float = 240, **env) -> dict:
    """Run `script` in a fresh Python with `devices` host devices; its last stdout line is JSON."""
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(script)], cwd=ROOT, env=_env(devices, **env),
                          capture_output=True, text=True, timeout=timeout, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


# A small MLP regression: the loss is a mean over the batch, so the sharded step must all-reduce it.
TRAIN = """
import json, jax, jax.numpy as jnp, numpy as np
from jsoft import distributed, train
from jsoft.train import step as train_step
from jsoft.errors import ConfigError

def loss_fn(p, batch, key):
    h = jnp.tanh(batch["x"] @ p["w1"] + p["b1"])
    h = h * jax.random.bernoulli(key, 0.9, h.shape) / 0.9  # dropout: the step key must be the same too
    err = jnp.mean((h @ p["w2"] - batch["y"]) ** 2)
    return err, {"mse": err}

rng = np.random.default_rng(0)
data = {"x": rng.normal(size=(96, 16)).astype(np.float32), "y": rng.normal(size=(96, 4)).astype(np.float32)}
params = {"w1": (rng.normal(size=(16, 32)) * 0.3).astype(np.float32), "b1": np.zeros(32, np.float32),
          "w2": (rng.normal(size=(32, 4)) * 0.3).astype(np.float32)}
tc = train.TrainConfig(epochs=2, batch_size=16, learning_rate=1e-2, clip_norm=1.0)
mesh = distributed.data_mesh(MESH)
out = {"devices": jax.device_count(), "mesh": mesh.size}
for steps in (1, None):  # one step, then the whole run (12 steps)
    p1, h1 = train.fit(loss_fn, params, data, tc, progress=False, stop_after=steps)
    pn, hn = train.fit(loss_fn, params, data, tc, progress=False, stop_after=steps, mesh=mesh)
    key = "step" if steps == 1 else "run"
    out[key] = max(float(np.abs(np.asarray(a) - np.asarray(b)).max()) for a, b in
                   zip(jax.tree.leaves(p1), jax.tree.leaves(pn)))
    out[key + "_loss"] = float(np.abs(np.asarray(h1["loss"]) - np.asarray(hn["loss"])).max())
    out[key + "_steps"] = [h1["step"], hn["step"]]
out["params_replicated"] = all(isinstance(x, np.ndarray) for x in jax.tree.leaves(pn))  # host copies of replicated params
# A checkpoint written on the mesh resumes on one device (and the run ends where the 1-device run does).
if jax.process_count() == 1:
    import tempfile
    with tempfile.TemporaryDirectory() as ckpt:
        train.fit(loss_fn, params, data, tc, progress=False, stop_after=5, mesh=mesh, ckpt_dir=ckpt)
        pr, hr = train.fit(loss_fn, params, data, tc, progress=False, ckpt_dir=ckpt)
    out["resumed"] = [hr["resumed_from"], max(float(np.abs(np.asarray(a) - np.asarray(b)).max())
                                              for a, b in zip(jax.tree.leaves(p1), jax.tree.leaves(pr)))]
placed = train_step.place(data, mesh)
out["batch_shards"] = sorted({s.data.shape[0] for s in placed["x"].addressable_shards})
try:
    train.fit(loss_fn, params, data, tc._replace(batch_size=18), progress=False, mesh=mesh)
except ConfigError as err:
    out["error"] = str(err)
print(json.dumps(out))
"""


def test_train_step_on_4_devices_equals_1():
    got = _run(TRAIN.replace("MESH", "4"))
    assert got["devices"] == 4 and got["mesh"] == 4
    assert got["step_steps"] == [1, 1] and got["run_steps"] == [12, 12]
    assert got["step"] < 1e-6 and got["step_loss"] < 1e-6  # the mean is reduced in 4 pieces: rounding only
    assert got["run"] < 1e-5 and got["run_loss"] < 1e-5
    assert got["params_replicated"] and got["batch_shards"] == [24]  # 96 samples -> 24 per device
    assert "training.batch_size = 18 does not split evenly over the 4 devices" in got["error"]
    assert got["resumed"][0] == 5 and got["resumed"][1] < 1e-5


SIM = """
import json, jax, numpy as np
from jsoft import distributed
from jsoft.body.toy import toy_body
from jsoft.sim import Job, SimConfig, Simulator

body = toy_body()
K, B = body.num_joints, body.num_betas

def job(i):
    rng = np.random.default_rng(i)
    t = np.arange(40 + 13 * i) / 60.0  # different lengths: padding and chunking as in the data stage
    theta = rng.normal(size=(len(t), K, 3)).astype(np.float32) * 0.01
    theta[:, 3, 0] += 0.5 * np.sin(2 * np.pi * 1.4 * t + i)
    theta[:, 4, 0] += 0.4 * (1 + np.sin(2 * np.pi * 1.4 * t))
    trans = np.stack([0 * t, 0.05 * np.abs(np.sin(2 * np.pi * 1.4 * t)), 1.2 * t], 1).astype(np.float32)
    return Job(f"s{i}", (rng.normal(size=B) * 0.5).astype(np.float32), theta, trans)

def run(sim, jobs):
    res = sim.simulate_many(jobs)
    return [(r.vertices, r.offsets) for r in res], {j: r.stats for j, r in enumerate(res)}

jobs = [job(i) for i in range(5)]  # 5 jobs in batches of 4: a padded second batch
cfg = SimConfig(burn_in=10, chunk=30)
one, s1 = run(Simulator(body, cfg, batch=4), jobs)
sim4 = Simulator(body, cfg, batch=3, devices=distributed.data_mesh(4))  # batch rounded up to 4
four, s4 = run(sim4, jobs)
diff = max(float(np.abs(a - b).max()) for x, y in zip(one, four) for a, b in zip(x, y))
peak = "peak_displacement_m"
same = all({k: v for k, v in s1[j].items() if k != peak} == {k: v for k, v in s4[j].items() if k != peak} for j in s1)
print(json.dumps({"diff": diff, "stats_equal": same and s1.keys() == s4.keys(), "batch": sim4.batch,
                  "peak_diff": max(abs(s1[j][peak] - s4[j][peak]) for j in s1),
                  "frames": [len(v) for v, _ in four]}))
"""


def test_simulation_on_4_devices_equals_1():
    got = _run(SIM)
    assert got["batch"] == 4 and got["frames"] == [40 + 13 * i for i in range(5)]
    # Bit-identical when first measured; with jax 0.10.2 the sharded run differs in the last float32 bits
    # (3.6e-7 m), so 1 um is allowed on the outputs and on the peak |u| of the stats.
    assert got["diff"] <= 1e-6 and got["peak_diff"] <= 1e-6 and got["stats_equal"]


FIT = """
import json, yaml, jax, numpy as np
from pathlib import Path
from experiments.run import main
from jsoft import body as jb, distributed, fit
from jsoft.body.toy import toy_body
from jsoft.data.dyna import write_dyna
from jsoft.data.store import read_fit

T = 8
body = toy_body()  # no pose correctives: a fifth less to compile, and compiling is most of this test
opt = fit.FitOptions(chunk=T)
seqs = [fit.synthetic_sequence(body, T, seed=10 + i, amplitude=0.4)["meshes"] for i in range(4)]
keys = ("beta", "theta", "trans", "offsets", "residual_mm")
one = fit.fit_sequences(body, seqs, options=opt)
four = fit.fit_sequences(body, seqs, options=opt, devices=distributed.data_mesh(4))
out = {"lib": max(float(np.abs(getattr(a, k) - getattr(b, k)).max()) for a, b in zip(one, four) for k in keys)}

# The stage: devices 1 and 4 on a tiny Dyna file (shape_frames 1: the solves compiled above).
tmp = Path(TMP)
jb.save(body, tmp / "toy.npz")
write_dyna(tmp / "toy.h5", {f"s{i}_move": m for i, m in enumerate(seqs)}, body.faces)
runs = {}
for n in (1, 4):
    cfg = {"name": "toy", "body": str(tmp / "toy.npz"), "devices": n,
           "fit": {"data": str(tmp / "toy.h5"), "chunk": T, "noise_sequences": 0, "shape_frames": 1}}
    (tmp / f"d{n}.yaml").write_text(yaml.safe_dump(cfg))
    assert main(["fit", "--config", str(tmp / f"d{n}.yaml"), "--out", str(tmp / f"run{n}")]) == 0
    runs[n] = json.loads((tmp / f"run{n}" / "fit" / "summary.json").read_text())
out["stage"] = max(float(np.abs(read_fit(tmp / "run1", s)[k] - read_fit(tmp / "run4", s)[k]).max())
                   for s in [r["name"] for r in runs[1]["per_sequence"]] for k in keys)
out["residual"] = [runs[n]["residual_mm_mean"] for n in (1, 4)]
out["devices_key"] = runs[4].get("devices")
out["rate"] = runs[4]["frames_per_s"]
print(json.dumps(out))
"""


def test_fitting_on_4_devices_equals_1(tmp_path):
    got = _run(FIT.replace("TMP", repr(str(tmp_path))))
    assert got["lib"] <= 1e-6 and got["stage"] <= 1e-6  # bit-identical when measured
    assert got["residual"][0] == pytest.approx(got["residual"][1], abs=1e-6) and got["residual"][0] < 0.05
    assert got["devices_key"] == 4 and got["rate"] > 0


MULTIHOST = """
import json, os, jax
from jsoft import distributed
assert distributed.initialize({})  # from JSOFT_COORDINATOR, JSOFT_NUM_PROCESSES, JSOFT_PROCESS_ID
names = [f"seq{i}" for i in range(5)]
import numpy as np
""" + TRAIN.replace("print(json.dumps(out))", """
out["process"] = jax.process_index()
out["local"] = len(jax.local_devices())
out["shard"] = distributed.process_shard(names)
print(json.dumps(out))
""")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_hosts_train_like_one_device():
    """Two processes x two devices, a 4-device mesh across them: the step equals one device's."""
    script = textwrap.dedent(MULTIHOST.replace("MESH", "'all'"))
    env = _env(2, JSOFT_COORDINATOR=f"127.0.0.1:{_free_port()}", JSOFT_NUM_PROCESSES="2")
    procs = [subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, env={**env, "JSOFT_PROCESS_ID": str(i)},
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(2)]
    outs = []
    try:
        for p in procs:
            stdout, stderr = p.communicate(timeout=240)
            assert p.returncode == 0, stderr[-3000:]
            outs.append(json.loads(stdout.strip().splitlines()[-1]))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    for i, got in enumerate(sorted(outs, key=lambda o: o["process"])):
        assert got["process"] == i and got["local"] == 2 and got["devices"] == 4 and got["mesh"] == 4
        assert got["step"] < 1e-6 and got["run"] < 1e-5 and got["run_steps"] == [12, 12]
        assert got["params_replicated"] and got["batch_shards"] == [24]
        assert got["shard"] == [f"seq{k}" for k in range(i, 5, 2)]


# ---------------------------------------------------------------------------------------------------
# In process: settings, shares, config keys


def test_settings_from_config_then_environment():
    env = {"JSOFT_COORDINATOR": "10.0.0.1:1234", "JSOFT_NUM_PROCESSES": "4", "JSOFT_PROCESS_ID": "2"}
    assert distributed.resolve_settings({}, env) == {"coordinator": "10.0.0.1:1234", "num_processes": 4,
                                                     "process_id": 2, "cluster": None}
    got = distributed.resolve_settings({"process_id": 3, "coordinator": None}, env)
    assert got["process_id"] == 3 and got["coordinator"] == "10.0.0.1:1234"  # the config wins, null falls back
    assert distributed.resolve_settings({}, {"JAX_COORDINATOR_ADDRESS": "h:1"})["coordinator"] == "h:1"
    assert distributed.resolve_settings({}, {})["num_processes"] is None
    assert not distributed.initialize({"num_processes": 1})  # one process: nothing to join
    with pytest.raises(ConfigError, match="JSOFT_NUM_PROCESSES = 'two' is not an integer"):
        distributed.resolve_settings({}, {"JSOFT_NUM_PROCESSES": "two"})
    with pytest.raises(ConfigError, match="process_id = 4 with num_processes = 4"):
        distributed.resolve_settings({"process_id": 4}, env)
    with pytest.raises(ConfigError, match="without a coordinator address"):
        distributed.resolve_settings({"num_processes": 2, "process_id": 0}, {})
    with pytest.raises(ConfigError, match="distributed.cluster = 'pbs'"):
        distributed.resolve_settings({"cluster": "pbs"}, {})


def test_process_shard_devices_and_single_device_default():
    items = list(range(10))
    shares = [distributed.process_shard(items, i, 3) for i in range(3)]
    assert sorted(x for share in shares for x in share) == items and [len(s) for s in shares] == [4, 3, 3]
    assert distributed.process_shard(items) == items  # one process: everything
    assert distributed.mesh_from_config({"devices": 1}) is None  # the unchanged one-device path
    mesh = distributed.data_mesh("all")
    assert mesh.axis_names == ("data",) and mesh.size == 1 and not distributed.is_sharded(mesh)
    with pytest.raises(ConfigError, match="only 1 device"):
        distributed.data_mesh(4)
    with pytest.raises(ConfigError, match="'devices' = 'many'"):
        distributed.parse_devices("many", 4)
    seen = distributed.map_on_devices(lambda x, d: (x * x, d), [1, 2, 3], distributed.local_devices(None))
    assert [s[0] for s in seen] == [1, 4, 9]


def test_config_keys(tmp_path):
    from experiments.config import load_config

    def load(text):
        (tmp_path / "c.yaml").write_text(text)
        return load_config(tmp_path / "c.yaml")

    assert load_config(None)["devices"] == 1
    assert load("devices: all\n")["devices"] == "all"
    got = load("devices: 8\ndistributed: {coordinator: 'n0:1234', num_processes: 2, process_id: 1}\n")
    assert got["devices"] == 8 and got["distributed"]["num_processes"] == 2
    with pytest.raises(ConfigError, match="'devices' = 'some' is a str"):
        load("devices: some\n")
    with pytest.raises(ConfigError, match="unknown key 'distributed.hosts'"):
        load("distributed: {hosts: 2}\n")
    with pytest.raises(ConfigError, match="c.yaml: process_id = 2 with num_processes = 2"):
        load("distributed: {coordinator: 'n0:1', num_processes: 2, process_id: 2}\n")
    np.testing.assert_equal(load("distributed: {cluster: slurm}\n")["distributed"]["cluster"], "slurm")
