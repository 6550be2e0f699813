import pytest

from experiments.config import load_config
from jsoft.errors import ConfigError


def _write(tmp_path, text):
    p = tmp_path / "c.yaml"
    p.write_text(text)
    return p


def test_defaults_and_packaged_configs_load():
    cfg = load_config(None)
    assert cfg["seed"] == 0 and cfg["body"] == "default"
    for name in ("default", "quick"):
        assert load_config(f"experiments/configs/{name}.yaml")["name"] == name


def test_unknown_key_wrong_type_and_bad_value_are_named(tmp_path):
    with pytest.raises(ConfigError, match=r"c.yaml: unknown key 'sede'"):
        load_config(_write(tmp_path, "sede: 1\n"))
    with pytest.raises(ConfigError, match=r"'seed' = 'one' is a str"):
        load_config(_write(tmp_path, "seed: one\n"))
    with pytest.raises(ConfigError, match=r"'devices' = 0"):
        load_config(_write(tmp_path, "devices: 0\n"))
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(_write(tmp_path, "seed: [1,\n"))
    with pytest.raises(ConfigError, match="no such config file"):
        load_config(tmp_path / "missing.yaml")
