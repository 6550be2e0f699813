"""Run configs: YAML files validated against the defaults that each stage declares.

Each stage module `experiments/stages/<stage>.py` defines `DEFAULTS = {"<stage>": {...}}`: its own
section with every key and its default value. A config file may set any subset; unknown keys, values of
the wrong type and impossible values are rejected up front (`ConfigError` naming the file and the key),
before any work starts. Top-level keys shared by all stages are in `COMMON`.
"""
from __future__ import annotations

import copy
import importlib
import os
from pathlib import Path

import yaml

from jsoft.errors import ConfigError

COMMON = {
    "name": None,  # run name; default: the config file's stem
    "seed": 0,  # every random key of the run derives from it
    "body": "default",  # "default" (embedded CC0 body) or a path to an SMPL .pkl/.npz or jsoft body .npz
    "devices": 1,  # data-parallel device count for training/fitting/simulation (1 = no sharding)
}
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
    if default is None or value is None:
        return True
    if isinstance(default, bool):
        return isinstance(value, bool)
    if isinstance(default, float):
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if isinstance(default, int):
        return isinstance(value, int) and not isinstance(value, bool)
    if isinstance(default, (list, tuple)):
        return isinstance(value, (list, tuple))
    return isinstance(value, type(default))


def _merge(defaults: dict, given: dict, path: str, where: str) -> dict:
    out = copy.deepcopy(defaults)
    for key, value in given.items():
        full = f"{path}{key}"
        if key not in defaults:
            known = ", ".join(sorted(defaults)) or "none"
            raise ConfigError(where, f"unknown key '{full}'", f"one of: {known}")
        default = defaults[key]
        if isinstance(default, dict) and default:
            if not isinstance(value, dict):
                raise ConfigError(where, f"'{full}' is a {type(value).__name__}", "a mapping")
            out[key] = _merge(default, value, full + ".", where)
            continue
        if not _type_ok(default, value):
            raise ConfigError(where, f"'{full}' = {value!r} is a {type(value).__name__}", f"a {type(default).__name__} like {default!r}")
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
            with open(path) as f:
                given = yaml.safe_load(f) or {}
        except yaml.YAMLError as err:
            raise ConfigError(path, f"not valid YAML ({str(err).splitlines()[0]})") from None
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
    if cfg["devices"] < 1:
        raise ConfigError(where, f"'devices' = {cfg['devices']}", "at least 1")
    for stage in STAGES:
        try:
            module = importlib.import_module(f"experiments.stages.{stage}")
        except ModuleNotFoundError:
            continue
        check = getattr(module, "check_config", None)
        if check is not None:
            problem = check(cfg)
            if problem:
                raise ConfigError(where, problem)


def dump(cfg: dict) -> str:
    return yaml.safe_dump(cfg, sort_keys=False)
