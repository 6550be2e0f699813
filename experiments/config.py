"""Run configs: YAML files validated against the defaults that each stage declares.

Each stage module `experiments/stages/<stage>.py` defines `DEFAULTS = {"<stage>": {...}}`: its own
section with every key and its default value. A config file may set any subset; unknown keys, values of
the wrong type and impossible values are rejected up front (`ConfigError` naming the file and the key),
before any work starts. Top-level keys shared by all stages are in `COMMON`.
"""
from __future__ import annotations

import copy
import importlib
import math
import os
from pathlib import Path

import yaml

from jsoft.errors import ConfigError, describe

COMMON = {
    "name": None,  # run name; default: the config file's stem
    "seed": 0,  # every random key of the run derives from it
    "body": "default",  # "default" (embedded CC0 body) or a path to an SMPL .pkl/.npz or jsoft body .npz
    "devices": 1,  # data-parallel device count for training/fitting/simulation: an int or "all" (1 = no sharding)
    # Several hosts (jsoft.distributed): a key left null is read from JSOFT_COORDINATOR, JSOFT_NUM_PROCESSES,
    # JSOFT_PROCESS_ID; cluster "slurm" | "ompi" | "mpi4py" lets JAX read them from the launcher instead.
    "distributed": {"coordinator": None, "num_processes": None, "process_id": None, "cluster": None},
}
# Values a key takes besides those of its default's type.
_ALSO = {"devices": ("all",)}
STAGES = ("data", "fit", "ae", "pose", "regress", "eval", "bench", "demo", "export")


def stage_defaults() -> dict:
    """COMMON plus every existing stage's DEFAULTS section."""
    out = copy.deepcopy(COMMON)
    for stage in STAGES:
        try:
            module = importlib.import_module(f"experiments.stages.{stage}")
        except ModuleNotFoundError as err:
            if err.name == f"experiments.stages.{stage}":
                continue
            raise
        for key, section in getattr(module, "DEFAULTS", {}).items():
            out[key] = copy.deepcopy(section)
    return out


def _type_ok(default, value) -> bool:
    # A key whose default is None ("not set", e.g. an optional folder) takes any plain value; a key with
    # a real default must keep its type: `latent: null` would otherwise reach the stages as None.
    if default is None:
        return not isinstance(value, dict)
    if value is None:
        return False
    if isinstance(default, bool):
        return isinstance(value, bool)
    if isinstance(default, float):
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if isinstance(default, int):
        return isinstance(value, int) and not isinstance(value, bool)
    if isinstance(default, (list, tuple)):
        return isinstance(value, (list, tuple))
    return isinstance(value, type(default))


def _yaml_hint(default, value) -> str:
    """YAML 1.1 reads 1e-3 (no dot) as text: say so when a number was clearly meant."""
    if isinstance(default, float) and isinstance(value, str):
        try:
            float(value)
        except ValueError:
            return ""
        return f" (YAML reads {value} as text; write it with a dot, e.g. {float(value):.1e})"
    return ""


def _merge(defaults: dict, given: dict, path: str, where: str) -> dict:
    out = copy.deepcopy(defaults)
    for key, value in given.items():
        full = f"{path}{key}"
        if key not in defaults:
            known = ", ".join(sorted(defaults)) or "none"
            raise ConfigError(where, f"unknown key '{full}'", f"one of: {known}")
        default = defaults[key]
        if isinstance(value, str) and value in _ALSO.get(full, ()):
            out[key] = value
            continue
        if isinstance(default, dict) and default:
            if not isinstance(value, dict):
                raise ConfigError(where, f"'{full}' is a {type(value).__name__}", "a mapping")
            out[key] = _merge(default, value, full + ".", where)
            continue
        if not _type_ok(default, value):
            shown = repr(value) if len(repr(value)) <= 60 else repr(value)[:57] + "..."
            raise ConfigError(where, f"'{full}' = {shown} is a {type(value).__name__}{_yaml_hint(default, value)}",
                              f"a {type(default).__name__} like {default!r}" if default is not None else "a plain value")
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(where, f"'{full}' = {value!r}", "a finite number")
        if isinstance(value, int) and not -2**63 <= value < 2**63:  # YAML integers have no size limit; numpy does
            raise ConfigError(where, f"'{full}' = {value} is out of range", "an integer that fits in 64 bits")
        out[key] = float(value) if isinstance(default, float) and value is not None else value
    return out


def load_config(path: str | os.PathLike | None, overrides: dict | None = None) -> dict:
    """Read a YAML config, merge it over the defaults and validate it. `path=None` gives the defaults."""
    defaults = stage_defaults()
    given: dict = {}
    where = "config" if path is None else os.fspath(path)
    if path is not None:
        if not os.path.exists(path):
            raise ConfigError(path, "no such config file", "a YAML file, e.g. experiments/configs/default.yaml")
        try:
            with open(path, "rb") as f:
                text = f.read().decode("utf-8")
            given = yaml.safe_load(text)
            given = {} if given is None else given
        except UnicodeDecodeError as err:
            raise ConfigError(path, f"not UTF-8 text (byte {err.start})", "a YAML text file") from None
        except (yaml.YAMLError, RecursionError) as err:
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise ConfigError(path, f"not valid YAML ({first})") from None
        except OSError as err:
            raise ConfigError(path, f"cannot read ({err.strerror or err})") from None
        if not isinstance(given, dict):
            raise ConfigError(path, f"the top level is a {type(given).__name__}", "a mapping of sections")
    cfg = _merge(defaults, given, "", where)
    if overrides:
        cfg = _merge(cfg, overrides, "", where)
    if cfg["name"] is None:
        cfg["name"] = Path(path).stem if path is not None else "default"
    _check_values(cfg, where)
    return cfg


def _check_values(cfg: dict, where: str) -> None:
    name = cfg["name"]
    if not isinstance(name, str) or not name.strip() or os.sep in name or name in (".", ".."):
        raise ConfigError(where, f"'name' = {name!r}", "a run name: text without '/', used as runs/<name>")
    if not isinstance(cfg["body"], str) or not cfg["body"]:
        raise ConfigError(where, f"'body' = {cfg['body']!r}", "'default' or the path of a body model file")
    if cfg["body"] != "default" and not os.path.isfile(cfg["body"]):
        # Named now rather than when the first stage that needs the body gets there.
        raise ConfigError(where, f"'body' = {cfg['body']!r}: no such file", "'default' or an SMPL .pkl/.npz or jsoft body .npz")
    if not 0 <= cfg["seed"] < 2**63:
        raise ConfigError(where, f"'seed' = {cfg['seed']}", "an integer in [0, 2**63)")
    if cfg["devices"] != "all" and cfg["devices"] < 1:
        raise ConfigError(where, f"'devices' = {cfg['devices']}", "at least 1, or 'all'")
    from jsoft.distributed import resolve_settings

    try:
        resolve_settings(cfg["distributed"], environ={})  # the environment is read when the run starts
    except ConfigError as err:
        raise ConfigError(where, err.problem, err.expected) from None
    for stage in STAGES:
        try:
            module = importlib.import_module(f"experiments.stages.{stage}")
        except ModuleNotFoundError:
            continue
        check = getattr(module, "check_config", None)
        if check is not None:
            try:
                problem = check(cfg)
            except (TypeError, ValueError, KeyError) as err:  # a value the stage's check did not foresee
                problem = f"the '{stage}' settings do not check out ({describe(err)})"
            if problem:
                raise ConfigError(where, problem)


def dump(cfg: dict) -> str:
    return yaml.safe_dump(cfg, sort_keys=False)
