"""runtime.config: the daemon's TOML is validated once, with errors naming file and key."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import pytest

from drivers.can_protocol import MsgKind
from runtime.config import (ON_FAULT_DEFAULT, CanEndpoint, ConfigError, ModbusEndpoint, load_config,
                            parse_config)
from runtime.errors import InputError

DEPLOY = Path(__file__).resolve().parent.parent / "deploy" / "edgecomp.toml"

MINIMAL = {"robot": "kuka-kr300-r2500", "model": "m.onnx",
           "source": {"kind": "can", "interface": "virtual", "channel": "x"}}


def test_the_example_config_is_valid_and_documented_defaults_hold():
    cfg = load_config(DEPLOY)
    assert cfg.robot.name == "kuka-kr300-r2500" and cfg.dof == 6
    assert cfg.model_path == DEPLOY.parent / "model.onnx"
    assert isinstance(cfg.source, CanEndpoint) and cfg.source.bus.interface == "socketcan"
    assert cfg.source.targets == (MsgKind.TARGET_JOINT, MsgKind.TARGET_CARTESIAN)
    assert isinstance(cfg.sink, CanEndpoint) and cfg.sink.shared
    assert cfg.safety.on_fault == "passthrough" == ON_FAULT_DEFAULT
    assert cfg.safety.max_correction_deg == (0.5,) * 6
    assert cfg.status.host == "127.0.0.1" and not cfg.imu.enabled


def test_defaults_of_a_minimal_config():
    cfg = parse_config(MINIMAL, path="min.toml", base_dir="/etc/edgecomp")
    assert cfg.model_path == Path("/etc/edgecomp/m.onnx")
    assert cfg.sink.shared and cfg.sink.kind == "can"
    assert cfg.cycle.deadline_s == 0.002 and cfg.safety.ramp_in
    assert cfg.safety.max_slew_deg == (0.01,) * 6


def test_modbus_source_defaults_to_localhost_and_sink_shares_it():
    cfg = parse_config({**MINIMAL, "source": {"kind": "modbus", "port": 1502}}, path="c.toml")
    assert isinstance(cfg.source, ModbusEndpoint)
    assert cfg.source.server.host == "127.0.0.1" and cfg.source.server.port == 1502
    assert cfg.source.server.dof == 6
    assert cfg.sink.shared and cfg.sink.kind == "modbus"
    # a CAN source with a Modbus sink needs its own server
    cfg = parse_config({**MINIMAL, "sink": {"kind": "modbus", "port": 1503}}, path="c.toml")
    assert cfg.sink.server.port == 1503


def test_per_joint_lists():
    cfg = parse_config({**MINIMAL, "safety": {"max_correction_deg": [1, 1, 1, 2, 2, 2]}}, path="c.toml")
    assert cfg.safety.max_correction_deg == (1.0, 1.0, 1.0, 2.0, 2.0, 2.0)


@pytest.mark.parametrize("patch, key, words", [
    ({"robot": "no-such-robot"}, "robot", "not a built-in robot"),
    ({"model": 3}, "model", "expected a string"),
    ({"sorce": {}}, "sorce", "unknown key"),
    ({"source": {"kind": "can"}}, "source.interface", "required"),
    ({"source": {"kind": "serial"}}, "source.kind", "expected one of"),
    ({"source": {"kind": "can", "interface": "nope", "channel": "x"}}, "source.interface", "unknown interface"),
    ({"source": {"kind": "can", "interface": "virtual", "bitrate": -5}}, "source.bitrate", "positive integer"),
    ({"source": {"kind": "can", "interface": "virtual", "targets": ["joints"]}}, "source.targets", "joint"),
    ({"source": {"kind": "modbus", "host": "plc.local"}}, "source.host", "IP address"),
    ({"source": {"kind": "modbus", "port": 70000}}, "source.port", "0..65535"),
    ({"sink": {"kind": "can", "targets": ["joint"]}}, "sink.targets", "only the source"),
    ({"safety": {"on_fault": "ignore"}}, "safety.on_fault", "passthrough"),
    ({"safety": {"max_correction_mm": -1}}, "safety.max_correction_mm", "positive"),
    ({"safety": {"max_correction_deg": [1, 1, 1]}}, "safety.max_correction_deg", "list of 6"),
    ({"safety": {"max_slew_deg": [0.01, 0.01, 0.01, 0.01, 0.01, math.nan]}}, "safety.max_slew_deg[5]", "positive"),
    ({"safety": {"limits_deg": [[-200, 200]] * 6}}, "safety.limits_deg[0]", "outside the robot"),
    ({"safety": {"limits_deg": [[10, -10]] * 6}}, "safety.limits_deg[0]", "lo < hi"),
    ({"safety": {"max_correction": 1}}, "safety.max_correction", "unknown key"),
    ({"safety": {"ramp_in": "yes"}}, "safety.ramp_in", "true or false"),
    ({"cycle": {"deadline_s": 0}}, "cycle.deadline_s", "positive"),
    ({"cycle": {"period_s": 0.004, "input_timeout_s": 0.001}}, "cycle.input_timeout_s", "at least"),
    ({"imu": {"enabled": True}}, "imu.model", "required when imu.enabled"),
    ({"ik": {"seed_deg": [0, 0, 0, 0, 0, 0]}}, "ik.seed_deg[1]", "outside the joint limits"),
    ({"status": {"host": "0.0.0.0x"}}, "status.host", "IP address"),
    ({"log": {"level": "loud"}}, "log.level", "expected one of"),
])
def test_errors_name_file_and_key(patch, key, words):
    with pytest.raises(ConfigError) as ei:
        parse_config({**MINIMAL, **patch}, path="/etc/edgecomp/edgecomp.toml")
    msg = str(ei.value)
    assert msg.startswith(f"/etc/edgecomp/edgecomp.toml: {key}"), msg
    assert words in msg, msg
    assert isinstance(ei.value, InputError)


def test_missing_required_keys():
    for k in ("robot", "model", "source"):
        data = {x: v for x, v in MINIMAL.items() if x != k}
        with pytest.raises(ConfigError, match=f"c.toml: {k}: required"):
            parse_config(data, path="c.toml")


def test_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "none.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("robot = \n")
    with pytest.raises(ConfigError, match=r"bad.toml: invalid TOML: .*line 1"):
        load_config(bad)
    bad.write_bytes(b"robot = \"\xff\"\n")
    with pytest.raises(ConfigError, match="line 1: not UTF-8"):
        load_config(bad)


def test_overrides_merge_one_level(tmp_path):
    cfg = load_config(DEPLOY, overrides={"safety": {"ramp_in": False}})
    assert not cfg.safety.ramp_in and cfg.safety.max_correction_mm == 10.0
    # the example's tables are what the docs list
    data = tomllib.loads(DEPLOY.read_text())
    assert set(data) == {"robot", "model", "source", "sink", "cycle", "safety", "ik", "imu", "status", "log"}
