"""`eyevla-edge` mount commands: home, jog, move, status, find-port, mock (over the pty mock)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from click.testing import CliRunner

from edge.cli.main import main
from firmware_bridge import MountState, open_mount

SIM = "sim://?fast=1"


def run(*args: str):
    return CliRunner().invoke(main, list(args), catch_exceptions=False)


def test_move_and_jog_home_first_and_print_the_pose():
    result = run("move", "--port", SIM, "--home", "--pan", "10", "--tilt", "-5", "--zoom", "200")
    assert result.exit_code == 0, result.output
    assert result.output.strip() == "at pan 10.000 deg, tilt -5.000 deg, zoom 200.000 units"
    result = run("jog", "--port", SIM, "--home", "--pan", "1", "--zoom", "5")  # homing ends inside the limits
    assert result.exit_code == 0, result.output
    assert "at pan 1.000 deg, tilt 0.000 deg, zoom 5.000 units" in result.output


def test_errors_are_one_line_with_the_fix_and_exit_nonzero():
    result = run("jog", "--port", SIM, "--pan", "1")
    assert result.exit_code == 1
    assert result.output.startswith("Error: axis pan on sim://?fast=1 is not homed: home first")
    assert "Traceback" not in result.output and result.output.count("\n") == 1
    result = run("move", "--port", SIM, "--home", "--tilt", "80")
    assert result.exit_code == 1
    assert "tilt target 80 is outside the soft limits [-45, 45]" in result.output
    result = run("status", "--port", "/dev/does-not-exist")
    assert result.exit_code == 1
    assert "cannot open /dev/does-not-exist" in result.output and "find-port" in result.output


def test_clamp_says_what_it_clamped():
    result = CliRunner().invoke(main, ["move", "--port", SIM, "--home", "--tilt", "80", "--clamp"])
    assert result.exit_code == 0
    assert "note: tilt clamped from 80 to 45 deg" in result.output
    assert "tilt 45.000 deg" in result.output


def test_limits_file_from_a_calibration(tmp_path):
    calibration = tmp_path / "cal.json"
    calibration.write_text(json.dumps({"unit_id": "x", "soft_limits": {"pan": {"min": -20, "max": 20}}}))
    result = run("move", "--port", SIM, "--home", "--limits", str(calibration), "--pan", "30")
    assert result.exit_code == 1
    assert "pan target 30 is outside the soft limits [-20, 20]" in result.output
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"pan": {"min": 5, "max": -5}}))
    result = run("status", "--port", SIM, "--limits", str(bad))
    assert result.exit_code == 1 and "soft_limits.pan" in result.output


def test_status_json_and_home():
    result = run("status", "--port", SIM, "--json")
    data = json.loads(result.output)
    assert data["state"] == "Alarm" and data["firmware"] == "Grbl 1.1h"
    assert data["homed"] == {"pan": False, "tilt": False, "zoom": False}
    assert data["limits"]["tilt"] == {"min": -45.0, "max": 45.0}
    result = run("home", "--port", SIM)
    assert result.output.strip() == "homed: pan 0.000 deg, tilt 0.000 deg, zoom 0.000 units"


def test_find_port_lists_without_prompting():
    result = run("find-port", "--list")
    assert result.exit_code == 0
    assert result.output.startswith(("device", "no serial ports found"))


def test_mock_command_serves_a_pty_that_the_client_opens_by_path(tmp_path):
    link = tmp_path / "grbl"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "edge.cli", "mock", "--fast", "--link", str(link)],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        env=env,
    )
    try:
        path = proc.stdout.readline().strip()
        assert path.startswith("/dev/pts/")
        assert os.path.realpath(link) == path
        with open_mount(str(link), status_timeout_s=0.05) as mount:
            assert mount.firmware == "Grbl 1.1h"
            mount.home(timeout=5)
            assert mount.move_by(pan=-10, timeout=5).pose.pan_deg == -10.0
        with open_mount(path, status_timeout_s=0.05) as mount:  # the mock keeps running between clients
            status = mount.status()
            assert status.state is MountState.IDLE and status.pose.pan_deg == -10.0
            assert status.all_homed  # Grbl ($22=1) leaves its alarm lock only by homing: trust it
    finally:
        proc.terminate()
        proc.wait(timeout=5)
    assert not link.exists()
