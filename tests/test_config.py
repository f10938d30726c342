"""Configuration loading and validation."""
import pytest

from controller.config import ConfigError, load_config, parse_config


def test_shipped_sim_config_loads():
    cfg = load_config(sim=True)
    assert len(cfg.axes) == 4
    assert cfg.robot.forearm == 2000.0


def test_unknown_key_is_named():
    with pytest.raises(ConfigError, match=r"robot\.colour: unknown key"):
        parse_config({"robot": {"colour": "red"}})


def test_wrong_type_is_named():
    with pytest.raises(ConfigError, match=r"can\.sync_period_ms"):
        parse_config({"can": {"sync_period_ms": "fast"}})


def test_soft_limits_outside_mechanical_refused():
    with pytest.raises(ConfigError, match="outside the mechanical"):
        parse_config({"robot": {"joint_max_deg": [200, 100, 100, 360]}})


def test_node_id_conflict_refused():
    axes = [{"name": "a", "node_id": 1}, {"name": "b", "node_id": 1}]
    with pytest.raises(ConfigError, match="node_id 1"):
        parse_config({"axes": axes})


def test_malformed_toml(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[robot\nx=1")
    with pytest.raises(ConfigError, match="malformed TOML"):
        load_config(p)


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="no such config file"):
        load_config(tmp_path / "nope.toml")
