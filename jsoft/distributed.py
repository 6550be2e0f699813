"""Scale-out through JAX itself: a 1-D device mesh, several hosts, each process's share of the work.

    initialize(cfg["distributed"])          # first, before any JAX computation; a no-op for one process
    mesh = mesh_from_config(cfg)            # None when `devices: 1`: every stage keeps its one-device path
    train.fit(loss_fn, params, data, tc, mesh=mesh)     # batch sharded over "data", params replicated
    Simulator(body, config, batch, mesh=local_mesh(mesh))  # the batch of sequences sharded over devices
    names = process_shard(names)            # the sequences this process fits or simulates

Data parallel only: one mesh axis, "data". Training shards each batch over all devices of all processes
(the compiler inserts the gradient all-reduce); fitting and simulation are embarrassingly parallel over
sequences, so each process takes its round-robin share of them and spreads that over its own devices,
with no communication at all. Process 0 merges the summaries after a barrier.

Settings (the config's `distributed:` block; a key left null falls back to the environment):
    coordinator     "host:port" of process 0      JSOFT_COORDINATOR, else JAX_COORDINATOR_ADDRESS
    num_processes   how many processes in all     JSOFT_NUM_PROCESSES
    process_id      this process, 0 .. n-1        JSOFT_PROCESS_ID
    cluster         "slurm" | "ompi" | "mpi4py": let JAX read the three from the cluster's launcher
With neither a cluster nor num_processes > 1 nothing is initialised (one process, the default).
"""
from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from jsoft.errors import ConfigError

AXIS = "data"
SETTINGS = {"coordinator": None, "num_processes": None, "process_id": None, "cluster": None}
_ENV = {"coordinator": ("JSOFT_COORDINATOR", "JAX_COORDINATOR_ADDRESS"),
        "num_processes": ("JSOFT_NUM_PROCESSES",), "process_id": ("JSOFT_PROCESS_ID",)}
_CLUSTERS = ("slurm", "ompi", "mpi4py")


# ---------------------------------------------------------------------------------------------------
# Several processes


def resolve_settings(settings: dict | None = None, environ=os.environ) -> dict:
    """The distributed settings: each key from `settings`, else from the environment, else None.

    Raises ConfigError naming the key (or variable) with an impossible value.
    """
    given = dict(settings or {})
    unknown = sorted(set(given) - set(SETTINGS))
    if unknown:
        raise ConfigError(None, f"unknown distributed key(s) {', '.join(unknown)}", "some of " + ", ".join(SETTINGS))
    out = {**SETTINGS, **{k: v for k, v in given.items() if v is not None}}
    for key, names in _ENV.items():
        for name in names:
            if out[key] is None and environ.get(name):
                out[key] = environ[name]
                where = name
                break
        else:
            where = f"distributed.{key}"
        if key != "coordinator" and out[key] is not None:
            try:
                out[key] = int(out[key])
            except (TypeError, ValueError):
                raise ConfigError(None, f"{where} = {out[key]!r} is not an integer", "an integer") from None
    n, i = out["num_processes"], out["process_id"]
    if n is not None and n < 1:
        raise ConfigError(None, f"num_processes = {n}", "at least 1")
    if n is not None and n > 1 and out["cluster"] is None and (out["coordinator"] is None or i is None):
        raise ConfigError(None, f"num_processes = {n} without a coordinator address or a process id",
                          "distributed.coordinator and .process_id (or JSOFT_COORDINATOR / JSOFT_PROCESS_ID)")
    if i is not None and n is not None and not 0 <= i < n:
        raise ConfigError(None, f"process_id = {i} with num_processes = {n}", "0 <= process_id < num_processes")
    if out["cluster"] is not None and out["cluster"] not in _CLUSTERS:
        raise ConfigError(None, f"distributed.cluster = {out['cluster']!r}", "null or one of " + ", ".join(_CLUSTERS))
    return out


def initialize(settings: dict | None = None) -> bool:
    """Join the processes of a multi-host run (`jax.distributed.initialize`); True when there are several.

    Must come before the first JAX computation of the process (JAX's rule). Calling it again, or with
    settings that mean one process, does nothing.
    """
    s = resolve_settings(settings)
    if s["cluster"] is None and (s["num_processes"] or 1) <= 1:
        return False
    if not jax.distributed.is_initialized():
        jax.distributed.initialize(coordinator_address=s["coordinator"], num_processes=s["num_processes"],
                                   process_id=s["process_id"], cluster_detection_method=s["cluster"])
    return jax.process_count() > 1


def is_main() -> bool:
    """Whether this is process 0, the one that writes shared outputs (summaries, checkpoints)."""
    return jax.process_index() == 0


def barrier(name: str) -> None:
    """Wait until every process gets here (no-op for one process): e.g. all shards written, then merge."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def process_shard(items: Sequence, index: int | None = None, count: int | None = None) -> list:
    """This process's round-robin share of `items` (all of them for one process).

    Round-robin rather than blocks: the lists the stages shard are sorted (by name, or by length in the
    simulator), so neighbours are alike and every process gets a similar amount of work.
    """
    index = jax.process_index() if index is None else index
    count = jax.process_count() if count is None else count
    return list(items)[index::count]


# ---------------------------------------------------------------------------------------------------
# The mesh


def parse_devices(value: Any, available: int) -> int:
    """The device count a `devices` setting asks for: an int >= 1, or "all". ConfigError when impossible."""
    if value == "all":
        return available
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ConfigError(None, f"'devices' = {value!r}", "an integer >= 1 or 'all'")
    if value > available:
        raise ConfigError(None, f"'devices' = {value} but only {available} device(s) are visible",
                          f"devices <= {available} (on CPU, XLA_FLAGS=--xla_force_host_platform_device_count=N "
                          "makes N host devices)")
    return int(value)


def data_mesh(devices: int | str | Sequence | None = None) -> Mesh:
    """A 1-D Mesh over axis "data": of the given devices, of the first n (an int), or of all (None / "all").

    With several processes the mesh must hold every process's devices in equal numbers (training shards
    each batch over all of them), so an int must be a multiple of the process count; each process then
    contributes its first n / processes local devices.
    """
    if devices is None or isinstance(devices, (str, int, np.integer)):
        n = parse_devices("all" if devices is None else devices, jax.device_count())
        procs = jax.process_count()
        if n % procs:
            raise ConfigError(None, f"'devices' = {n} with {procs} processes", f"a multiple of {procs}, or 'all'")
        per = n // procs
        devices = [d for p in range(procs) for d in
                   sorted((d for d in jax.devices() if d.process_index == p), key=lambda d: d.id)[:per]]
    return Mesh(np.asarray(list(devices)), (AXIS,))


def mesh_from_config(cfg: dict) -> Mesh | None:
    """The run's mesh from its top-level `devices` key; None for one device (the unchanged default path)."""
    n = parse_devices(cfg.get("devices", 1), jax.device_count())
    return data_mesh(n) if n > 1 else None


def is_sharded(mesh: Mesh | None) -> bool:
    """Whether `mesh` asks for a multi-device path (None and a 1-device mesh do not)."""
    return mesh is not None and mesh.size > 1


def local_devices(mesh: Mesh | None) -> list:
    """The devices of `mesh` that belong to this process (the default device when there is no mesh)."""
    if mesh is None:
        return [jax.local_devices()[0]]
    return [d for d in mesh.devices.flat if d.process_index == jax.process_index()]


def local_mesh(mesh: Mesh | None) -> Mesh | None:
    """The part of `mesh` on this process, as a mesh of its own (None when that is a single device)."""
    devs = local_devices(mesh)
    return Mesh(np.asarray(devs), (AXIS,)) if mesh is not None and len(devs) > 1 else None


# ---------------------------------------------------------------------------------------------------
# Placing data


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (sample) axis split over "data", the other axes whole."""
    return NamedSharding(mesh, P(AXIS))


def check_divisible(size: int, mesh: Mesh, what: str = "batch size") -> None:
    """ConfigError unless `size` samples split evenly over the mesh's devices."""
    if size % mesh.size:
        raise ConfigError(None, f"{what} = {size} does not split evenly over the {mesh.size} devices of the mesh",
                          f"a multiple of {mesh.size} (or another device count)")


def _put(tree: Any, sharding: NamedSharding) -> Any:
    """device_put for one process; for several, each process builds the shards it holds from its own
    copy of the (identical, seed-determined) global value."""
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)

    def one(x):
        if jax.dtypes.issubdtype(getattr(x, "dtype", None), jax.dtypes.prng_key):  # typed keys: place their data
            return jax.random.wrap_key_data(one(jax.random.key_data(x)), impl=jax.random.key_impl(x))
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])

    return jax.tree_util.tree_map(one, tree)


def shard_batch(batch: Any, mesh: Mesh) -> Any:
    """Every leaf (n, ...) of `batch` split over the mesh along its first axis; n must divide evenly
    (padding would change the loss, so a clear ConfigError instead)."""
    for leaf in jax.tree_util.tree_leaves(batch):
        check_divisible(int(np.shape(leaf)[0]) if np.ndim(leaf) else 1, mesh)
    return _put(batch, batch_sharding(mesh))


def replicate(tree: Any, mesh: Mesh) -> Any:
    """A full copy of every leaf on every device of the mesh (parameters, optimiser state)."""
    return _put(tree, replicated(mesh))


# ---------------------------------------------------------------------------------------------------
# Independent work items on several local devices


def map_on_devices(fn: Callable[[Any, Any], Any], items: Sequence, devices: Sequence) -> list:
    """[fn(item, device) for item in items], item i on devices[i % n], one host thread per device.

    Each call runs under `jax.default_device(device)`, so the arrays it creates and the computations it
    dispatches stay on that device; the numbers are those of a one-device run (same program, same
    device kind). JAX releases the GIL while a computation runs, so the devices work at once. The first
    exception stops the workers at their next item and is re-raised.
    """
    devices = list(devices)
    if len(devices) <= 1:
        with jax.default_device(devices[0]) if devices else contextlib.nullcontext():
            return [fn(item, devices[0] if devices else None) for item in items]
    results: list = [None] * len(items)
    stop = threading.Event()

    def worker(k: int) -> None:
        dev = devices[k]
        with jax.default_device(dev):
            for i in range(k, len(items), len(devices)):
                if stop.is_set():
                    return
                try:
                    results[i] = fn(items[i], dev)
                except BaseException:
                    stop.set()
                    raise

    with ThreadPoolExecutor(len(devices), thread_name_prefix="jsoft-device") as pool:
        futures = [pool.submit(worker, k) for k in range(len(devices))]
    for f in futures:
        f.result()  # re-raises the first worker's error
    return results

