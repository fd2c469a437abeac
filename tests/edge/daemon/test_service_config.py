"""edge.daemon.config: TOML file + command line -> EdgeConfig, with errors that name file, key and fix."""

from __future__ import annotations

from pathlib import Path

import pytest

from edge.daemon.config import ConfigError, EdgeConfig, load_config, parse_listen

NO_DEFAULT = {"default_path": Path("/nonexistent/edge.toml")}


def write(tmp_path, text):
    p = tmp_path / "edge.toml"
    p.write_text(text)
    return p


def test_defaults_file_then_command_line(tmp_path):
    p = write(tmp_path, 'port = "/dev/ttyUSB0"\nqueue_size = 2\nstart_pose = "home"\n'
                        'home_pose = [1, -2.5, 0]\nproviders = ["CUDAExecutionProvider"]\n')
    cfg = load_config(p, {"queue_size": 7, "camera": None}, **NO_DEFAULT)
    assert cfg.port == "/dev/ttyUSB0"
    assert cfg.queue_size == 7  # the command line wins
    assert cfg.camera == "0"  # None = not given: default kept
    assert cfg.start_pose == "home"
    assert cfg.home_pose == (1.0, -2.5, 0.0)
    assert cfg.providers == ("CUDAExecutionProvider",)
    assert cfg.deadline_s == EdgeConfig().deadline_s


def test_default_path_used_when_it_exists(tmp_path):
    p = write(tmp_path, 'bridge = "modbus"\n')
    assert load_config(None, default_path=p).bridge == "modbus"
    assert load_config(None, **NO_DEFAULT).bridge == "grbl"


@pytest.mark.parametrize("text, words", [
    ('bridge = "can"\n', ["bridge", "'grbl'", "'modbus'"]),
    ('start_pose = "far"\n', ["start_pose", "'home'", "'wide'", "'current'"]),
    ('queue_size = 0\n', ["queue_size", "above 0"]),
    ('queue_size = "4"\n', ["queue_size", "whole number"]),
    ('park = "yes"\n', ["park", "true or false"]),
    ('home_pose = [0, 0]\n', ["home_pose", "three finite numbers"]),
    ('home_pose = [0, nan, 0]\n', ["home_pose", "three finite numbers"]),
    ('pan_limits_deg = [-inf, inf]\n', ["pan_limits_deg", "two finite numbers"]),
    ('deadline_s = nan\n', ["deadline_s", "a finite number"]),
    ('move_timeout_s = inf\n', ["move_timeout_s", "a finite number"]),
    ('listen = "nowhere"\n', ["listen", "HOST:PORT"]),
    ('colour = "red"\n', ["unknown key 'colour'", "systemd/edge.toml lists every key"]),
    ('bundel = "x"\n', ["unknown key 'bundel'", "did you mean 'bundle'?"]),
    ('deadline = 30\n', ["unknown key 'deadline'", "'deadline_s'"]),
    ('port = \n', ["not valid TOML"]),
])
def test_file_errors_name_file_key_and_allowed_values(tmp_path, text, words):
    p = write(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load_config(p, **NO_DEFAULT)
    assert str(p) in str(err.value)
    for w in words:
        assert w in str(err.value)


def test_missing_config_file(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.toml", **NO_DEFAULT)


def test_command_line_error_names_the_option():
    with pytest.raises(ConfigError, match=r"option --action-source.*'geometry'"):
        load_config(None, {"action_source": "magic"}, **NO_DEFAULT)


def test_remote_listen_needs_allow_remote_and_token(tmp_path):
    with pytest.raises(ConfigError, match="allow_remote = true"):
        load_config(None, {"listen": "0.0.0.0:8765"}, **NO_DEFAULT)
    with pytest.raises(ConfigError, match="needs a token"):
        load_config(None, {"listen": "0.0.0.0:8765", "allow_remote": True}, **NO_DEFAULT)
    cfg = load_config(None, {"listen": "0.0.0.0:8765", "allow_remote": True, "token": "s3"}, **NO_DEFAULT)
    assert cfg.as_dict()["token"] == "***"


def test_debug_faults_only_on_the_simulator():
    with pytest.raises(ConfigError, match="debug_faults"):
        load_config(None, {"debug_faults": True, "port": "/dev/ttyUSB0"}, **NO_DEFAULT)
    assert load_config(None, {"debug_faults": True, "port": "sim://"}, **NO_DEFAULT).debug_faults


@pytest.mark.parametrize("text, host, port, path, loopback", [
    ("127.0.0.1:8765", "127.0.0.1", 8765, None, True),
    (":9000", "127.0.0.1", 9000, None, True),
    ("[::1]:80", "::1", 80, None, True),
    ("localhost:1", "localhost", 1, None, True),
    ("0.0.0.0:8765", "0.0.0.0", 8765, None, False),
    ("robot.local:8765", "robot.local", 8765, None, False),
    ("unix:/run/eyevla/api.sock", None, None, "/run/eyevla/api.sock", True),
])
def test_parse_listen(text, host, port, path, loopback):
    got = parse_listen(text)
    assert (got.host, got.port, got.path, got.is_loopback) == (host, port, path, loopback)


@pytest.mark.parametrize("text", ["unix:relative.sock", "host:http", "host:70000", "8765"])
def test_parse_listen_errors(text):
    with pytest.raises(ValueError, match="listen"):
        parse_listen(text)


def test_soft_limit_overrides(tmp_path):
    from firmware_bridge import AxisLimits, SoftLimits

    p = write(tmp_path, "pan_limits_deg = [-30, 30]\nzoom_limits_units = [2, 800]\n")
    cfg = load_config(p, **NO_DEFAULT)
    limits = cfg.soft_limits(SoftLimits(tilt=AxisLimits(-10, 10)))
    assert limits.pan == AxisLimits(-30.0, 30.0)
    assert limits.tilt == AxisLimits(-10, 10)  # the calibration's value, not overridden
    assert limits.zoom == AxisLimits(2.0, 800.0)
    with pytest.raises(ConfigError, match=r"tilt_limits_deg.*min < max"):
        load_config(write(tmp_path, "tilt_limits_deg = [5, -5]\n"), **NO_DEFAULT)
