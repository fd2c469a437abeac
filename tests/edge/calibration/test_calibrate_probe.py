"""Calibration's opt-in limit-switch probe (`eyevla-edge calibrate --probe-switches`): against the
GRBL mock with its far switches placed short of (or beyond) the firmware's $13x travel, so the
probe has to find the real switch, not echo the settings."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from click.testing import CliRunner

from edge.calibration.mount_stage import measure_mount, probe_far_switches
from edge.calibration.stage import CalibrationError, Context, Settings
from edge.cli.main import main
from firmware_bridge import MountError, MountState, MountTimeout, open_mount

FAST = dict(status_timeout_s=0.05, reply_timeout_s=1.0, poll_s=0.005)
TRAVEL = {"pan": 360.0, "tilt": 180.0}  # the mock's default $130, $131
SHORT = {"pan": 8.0, "tilt": 3.0}  # how far short of $13x the real min switch sits
PROBE = Settings(probe_switches=True, probe_feed_deg_min=300.0, probe_timeout_s=30.0, margin_deg=1.5)
CAMERA = "sim:generate?seed=3&hfov=60"


def short_port() -> str:
    return "sim://?fast=1&" + "&".join(f"switch_travel_{a}={TRAVEL[a] - SHORT[a]:g}" for a in SHORT)


def test_probe_finds_the_real_switches_and_sets_soft_limits_inside_them() -> None:
    with open_mount(short_port(), **FAST) as mount:
        assert (mount.settings[130], mount.settings[131]) == (TRAVEL["pan"], TRAVEL["tilt"])
        firmware_lo = {a: mount.axes[a].mount_range[0] for a in SHORT}
        messages: list[str] = []
        result = measure_mount(Context(mount, lambda: None, PROBE, messages.append))
        for axis in ("pan", "tilt"):
            truth = firmware_lo[axis] + SHORT[axis]
            lim, soft = result.travel.axis(axis), result.soft_limits.axis(axis)
            assert lim.min == pytest.approx(truth, abs=0.2), axis
            assert lim.max == mount.axes[axis].mount_range[1]  # the home end stays the firmware's
            assert soft.min == pytest.approx(lim.min + PROBE.margin_deg)
            assert mount.limits.axis(axis) == soft
        assert result.firmware["travel_from"] == "limit switches (probed)"
        # pan's switch lies further inside than the 5 deg slow zone: the fast move tripped it, then the
        # probe re-homed and approached slowly from 10 deg; tilt's was found by the slow approach alone
        assert mount.simulator.limit_trips == 3
        assert mount.homed == {"pan": True, "tilt": True, "zoom": True}
        assert mount.status().state is MountState.IDLE
        assert any("min switch at" in m for m in messages)
        mount.move_to(pan=result.soft_limits.pan.min, tilt=result.soft_limits.tilt.min, timeout=10)
        assert mount.simulator.limit_trips == 3  # the new soft limits keep clear of the switches


def test_probing_is_off_by_default() -> None:
    assert Settings().probe_switches is False
    with open_mount(short_port(), **FAST) as mount:
        result = measure_mount(Context(mount, lambda: None, Settings()))
        assert result.travel.pan.as_tuple() == mount.axes["pan"].mount_range  # the firmware's, not probed
        assert "travel_from" not in result.firmware
        assert mount.simulator.limit_trips == 0
        assert not any(line.startswith("$J=") for line in mount.simulator.lines_received)


def test_a_switch_that_never_trips_is_a_clear_error_and_the_mount_is_stopped() -> None:
    # the real switch lies 5 deg beyond the firmware's travel: the jog ends at the travel end ($20)
    with open_mount(f"sim://?fast=1&switch_travel_pan={TRAVEL['pan'] + 5:g}", **FAST) as mount:
        with pytest.raises(CalibrationError, match=r"probing the pan limit switch failed: no limit switch"):
            measure_mount(Context(mount, lambda: None, PROBE))
        assert mount.simulator.limit_trips == 0
        status = mount.status()
        assert status.state is MountState.IDLE and status.pose is not None
        assert status.pose.pan_deg == pytest.approx(mount.axes["pan"].mount_range[0], abs=0.01)


def test_a_probe_that_times_out_cancels_the_jog() -> None:
    with open_mount(short_port(), **FAST) as mount:
        mount.home(timeout=10)
        with pytest.raises(MountTimeout, match=r"did not trip within 0\.5 s.*jog cancelled"):
            mount.probe_travel_end("pan", -1, approach_feed=6.0, timeout=0.5, slow_zone=20.0)
        assert mount.status().state is MountState.IDLE
        assert mount.simulator.limit_trips == 0


def test_probe_needs_hard_limits_and_a_homed_axis() -> None:
    with open_mount("sim://?fast=1&s21=0", **FAST) as mount:
        mount.home(timeout=10)
        with pytest.raises(MountError, match=r"hard limits are off.*\$21=1"):
            mount.probe_travel_end("pan", -1)
    with open_mount("sim://?fast=1", **FAST) as mount, pytest.raises(MountError, match="home"):
        mount.probe_travel_end("pan", -1)


def test_modbus_cannot_probe_and_says_so_in_one_line(tmp_path: Path) -> None:
    message = r"cannot probe the limit switches.*without --probe-switches"
    with (
        open_mount("sim://?transport=tcp", bridge="modbus") as mount,
        pytest.raises(CalibrationError, match=message),
    ):
        probe_far_switches(Context(mount, lambda: None, PROBE), mount.limits)
    args = ["--port", "sim://?transport=tcp", "--bridge", "modbus", "--camera", CAMERA, "--steps", "mount"]
    result = CliRunner().invoke(
        main, ["calibrate", *args, "--out", str(tmp_path / "c.json"), "--probe-switches", "--yes"]
    )
    assert result.exit_code != 0 and "Traceback" not in result.output
    assert re.search(
        r"calibration failed, nothing was written: mount: probing the pan .*" + message, result.output
    )
    assert not (tmp_path / "c.json").exists()


def test_cli_probe_switches_asks_first_and_writes_the_probed_travel(tmp_path: Path) -> None:
    runner = CliRunner()
    out = tmp_path / "cal.json"
    args = ["calibrate", "--port", short_port(), "--camera", CAMERA, "--out", str(out), "--steps", "mount"]
    asked = runner.invoke(main, [*args, "--probe-switches"], input="n\n")
    assert asked.exit_code != 0 and not out.exists()
    assert "drives each pan/tilt axis slowly into its far limit switch" in asked.output
    plain = runner.invoke(main, args, input="n\n")
    assert "far limit switch" not in plain.output

    result = runner.invoke(main, [*args, "--probe-switches", "--yes"], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    data = json.loads(out.read_text())
    for axis in ("pan", "tilt"):
        truth = -TRAVEL[axis] / 2 + SHORT[axis]
        assert data["travel"][axis]["min"] == pytest.approx(truth, abs=0.2)
        assert data["soft_limits"][axis]["min"] == pytest.approx(data["travel"][axis]["min"] + 1.0)
