"""The systemd unit, udev rule and example config: `systemd-analyze verify` where it exists, and the
settings the daemon depends on."""

from __future__ import annotations

import configparser
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from edge.daemon.config import load_config

SYSTEMD = Path(__file__).resolve().parent.parent / "systemd"
UNIT = SYSTEMD / "eyevla-edge.service"


def unit_settings() -> dict[str, list[str]]:
    """Key -> every value it is given in the unit (comment lines skipped)."""
    out: dict[str, list[str]] = {}
    for line in UNIT.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";", "[")):
            continue
        key, _, value = line.partition("=")
        out.setdefault(key, []).append(value)
    return out


@pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                    reason="systemd-analyze is not installed (apt-get install systemd); .ci/run installs it")
def test_systemd_analyze_verify(tmp_path):
    # verify checks that ExecStart(Pre) exists: point it at this venv's interpreter, keep the rest.
    text = UNIT.read_text()
    text = re.sub(r"^(ExecStart(?:Pre)?)=\S+", rf"\1={sys.executable} -m edge.cli", text, flags=re.M)
    unit = tmp_path / "eyevla-edge.service"
    unit.write_text(text)
    proc = subprocess.run(["systemd-analyze", "verify", "--man=no", str(unit)], capture_output=True,
                          text=True, timeout=60)
    problems = [line for line in (proc.stdout + proc.stderr).splitlines()
                if "eyevla-edge.service" in line]
    assert proc.returncode == 0 and not problems, proc.stdout + proc.stderr


def test_the_unit_runs_the_quick_doctor_before_the_daemon():
    pre = unit_settings()["ExecStartPre"][0].split()
    assert pre[1:4] == ["doctor", "--quick", "--config"] and pre[4] == "/etc/eyevla/edge.toml"


def test_unit_has_the_settings_the_daemon_relies_on():
    s = unit_settings()
    assert s["Type"] == ["notify"]
    assert s["Restart"] == ["on-failure"]
    assert s["User"] == ["eyevla"]
    assert set(s["SupplementaryGroups"][0].split()) == {"dialout", "video"}
    assert s["DevicePolicy"] == ["closed"]
    # class grants survive a replug; path grants would not
    assert {v.split()[0] for v in s["DeviceAllow"]} == {"char-ttyUSB", "char-ttyACM", "char-ttyS",
                                                        "char-ttyTHS", "char-video4linux"}
    assert s["StateDirectory"] == ["eyevla"] and s["ConfigurationDirectory"] == ["eyevla"]
    assert "WatchdogSec" in s
    for off in ("PrivateDevices", "PrivateUsers", "MemoryDenyWriteExecute"):
        assert off not in s, f"{off} breaks serial/video/GPU access"
    # the ExecStart reads the config from the ConfigurationDirectory
    assert "--config /etc/eyevla/edge.toml" in s["ExecStart"][0]


def test_example_config_loads(tmp_path):
    cfg = load_config(SYSTEMD / "edge.toml", default_path=tmp_path / "none.toml")
    assert cfg.port == "/dev/eyevla-mount"
    assert cfg.listen_address.is_loopback


def test_udev_rule_names_the_mount_by_serial():
    rules = [line for line in (SYSTEMD / "99-eyevla.rules").read_text().splitlines()
             if line and not line.startswith("#")]
    mount = next(r for r in rules if 'SUBSYSTEM=="tty"' in r)
    assert 'ATTRS{serial}==' in mount and 'SYMLINK+="eyevla-mount"' in mount
    # every rule is KEY op "value" pairs separated by commas
    for rule in rules:
        for part in rule.split(", "):
            assert re.fullmatch(r'[A-Z_]+(\{[^}]+\})?(==|!=|\+=|=)"[^"]*"', part.strip()), part


def test_configparser_reads_the_unit():
    # a stray quote or continuation would show up here first
    cp = configparser.ConfigParser(strict=False, interpolation=None)
    cp.read_string(UNIT.read_text().replace("=\n", "= \n"))
    assert cp.has_section("Service") and cp.has_section("Install")


# ---------------------------------------------------------------------- issue 12 §3: real hardware
def test_a_slow_mount_never_fails_the_unit_for_good():
    s = unit_settings()
    assert s["StartLimitIntervalSec"] == ["0"] and "StartLimitBurst" not in s  # restarts never run out
    assert s["Restart"] == ["on-failure"] and int(s["RestartSec"][0]) >= 5
    exec_start = s["ExecStart"][0].split()
    wait = int(exec_start[exec_start.index("--wait-for-port") + 1])
    assert wait >= 60  # the daemon waits for /dev/eyevla-mount, saying so in STATUS=
    assert int(s["TimeoutStartSec"][0]) > wait + 120  # and the wait leaves time for homing and warm-up


def test_the_serial_classes_of_a_jetson_and_a_nuc_are_granted():
    grants = {v.split()[0]: v.split()[1] for v in unit_settings()["DeviceAllow"]}
    for cls in ("char-ttyUSB", "char-ttyACM", "char-ttyS", "char-ttyTHS", "char-video4linux"):
        assert grants.get(cls) == "rw", cls


def test_private_tmp_is_off_for_the_argus_socket_and_says_why():
    s = unit_settings()
    assert s.get("PrivateTmp", ["no"]) == ["no"]  # nvarguscamerasrc needs the host's /tmp/argus_socket
    assert "/tmp/argus_socket" in UNIT.read_text()


def test_the_unit_waits_for_the_network_for_rtsp_cameras():
    s = unit_settings()
    assert "network-online.target" in s["Wants"][0].split()
    assert "network-online.target" in s["After"][0].split()
