"""Motion deadlines derived from the firmware's settings (issue 11 section 3), not fixed seconds.

The mock's `fast` mode and its `rate`/`seek`/`sN` options change Grbl's settings, not the clock:
the client reads them with `$$` like any board's, so a derived deadline follows them by itself.
The issue's case (factory rates, ~25 s homing against a fixed 20 s) is run here at settings that
take seconds, against a fixed limit shorter than the motion, as 20 s was in the field.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge.daemon.config import EdgeConfig
from edge.daemon.service import Service
from firmware_bridge import Deadline, MotionEstimate, MountTimeout, Pose, open_mount
from firmware_bridge.deadlines import describe_timeout, profile_time_s
from firmware_bridge.grbl import timing
from firmware_bridge.grbl.protocol import DEFAULT_SETTINGS
from firmware_bridge.modbus import timing as modbus_timing
from firmware_bridge.modbus.profile import AxisDrive

FACTORY = {**DEFAULT_SETTINGS, 110: 500.0, 111: 500.0, 112: 500.0, 120: 10.0, 121: 10.0, 122: 10.0}


def test_profile_is_a_trapezoid_or_a_triangle():
    # 180 deg at 500 deg/min (8.33 deg/s) with 10 deg/s^2: 21.6 s cruising + 0.83 s of ramps
    assert profile_time_s(180.0, 500 / 60, 10.0) == pytest.approx(180 / (500 / 60) + (500 / 60) / 10)
    assert profile_time_s(-2.0, 500 / 60, 10.0) == pytest.approx(2 * math.sqrt(0.2))  # never at speed
    assert profile_time_s(0.0, 1.0, 1.0) == 0.0


def test_the_issues_home_pose_move_needs_more_than_20_s_and_gets_it():
    est = timing.move_estimate(FACTORY, Pose(179.0, 0.0, 0.0), Pose(-1.0, 0.0, 0.0))
    assert est.seconds == pytest.approx(22.43, abs=0.01)
    deadline = Deadline(est)
    assert float(deadline) == pytest.approx(22.43 * 1.5 + 2, abs=0.02) and deadline > 20
    text = describe_timeout(deadline)
    assert "estimated 22.4 s for 180 deg pan at 8.33 deg/s with 10 deg/s^2 ($110=500 $120=10)" in text
    assert "deadline 1.5x + 2 s" in text


def test_one_g0_line_runs_its_axes_together_at_the_tightest_axis():
    # 30 pan + 40 tilt = 50 along the line; each axis 50/s and 200/s^2: the line 62.5/s, 250/s^2
    s = {**DEFAULT_SETTINGS, 110: 3000.0, 111: 3000.0, 120: 200.0, 121: 200.0}
    est = timing.move_estimate(s, Pose(0, 0, 0), Pose(30, 40, 0))
    assert est.seconds == pytest.approx(50 / 62.5 + 62.5 / 250)


def test_homing_is_every_cycle_with_a_full_search_then_locate_and_pull_offs():
    s = {**DEFAULT_SETTINGS, 130: 10.0, 131: 10.0, 132: 20.0, 25: 600.0, 24: 60.0, 27: 1.0, 26: 25.0,
         110: 6000.0, 111: 6000.0, 112: 6000.0, 120: 1e9, 121: 1e9, 122: 1e9}
    # zoom: search 1.5 x 20 at 10/s, pull-off 1 at 10/s, locate 5 x 1 at 1/s, pull-off: 8.2 s;
    # pan+tilt: search 1.5 x 10: 6.7 s; four 25 ms debounces per cycle
    est = timing.homing_cycle_estimate(s, ["pan", "tilt", "zoom"])
    assert est.seconds == pytest.approx(8.2 + 6.7 + 8 * 0.025, abs=1e-3)
    assert "homing zoom then pan+tilt" in est.basis
    assert timing.homing_cycle_estimate(s, ["pan"]).seconds == pytest.approx(6.7 + 0.1, abs=1e-3)
    # the seek never runs faster than the axis's max rate
    slow = {**s, 110: 300.0, 111: 300.0}
    assert timing.homing_cycle_estimate(slow, ["pan"]).seconds > 15 / 5


def test_modbus_moves_take_the_slowest_drive():
    drive = AxisDrive(slave_id=1, max_rate_units_s=90.0, accel_ms=100, units_per_rev=360.0)
    drives = {"pan": drive, "tilt": drive, "zoom": drive}
    est = modbus_timing.move_estimate(drives, Pose(0, 0, 0), Pose(90, 10, 0))
    accel = 1000 / 60 * 360 / 0.1  # 1000 rpm in 100 ms
    assert est.seconds == pytest.approx(profile_time_s(90, 90.0, accel)) and "90 deg pan" in est.basis


def test_a_deadline_has_a_floor_and_says_which_figure_it_is():
    d = Deadline(MotionEstimate(2.0, "x"))
    assert float(d) == 5.0 and float(d.at_least(None)) == 5.0
    floored = d.at_least(8.0)
    assert float(floored) == 8.0 and "configured minimum of 8 s" in describe_timeout(floored)
    assert describe_timeout(20.0) == "20 s"
    assert float(Deadline(None)) == 60.0  # a backend without an estimate


@pytest.fixture
def homed():
    with open_mount("sim://?fast=1") as m:
        m.home(to_home_pose=False, timeout=m.homing_deadline())
        yield m


def test_grbl_mount_estimates_from_the_settings_it_read(homed):
    homed.move_to(0, 0, 0)
    est = homed.motion_estimate(Pose(10.0, 0.0, 0.0))
    rate, accel = homed.settings[110] / 60, homed.settings[120]
    assert est.seconds == pytest.approx(profile_time_s(10.0, rate, accel))
    result = homed.move_to(pan=10.0, wait=False)
    assert isinstance(result.deadline, Deadline) and result.deadline.estimate == est
    homed.wait_idle(result.deadline)


def test_a_move_that_never_ends_times_out_at_its_derived_deadline_with_the_figures(homed):
    homed.move_to(0, 0, 0)
    result = homed.move_to(pan=100.0, wait=False)
    homed.hold()  # the move never finishes (a stuck feed hold looks like a stall to the client)
    with pytest.raises(MountTimeout, match=r"not idle after \d+\.\d s \(estimated \d+\.\d s for 100 deg pan "
                                           r"at .* \(\$110=.*\); deadline 1\.5x \+ 2 s\)") as err:
        homed.wait_idle(result.deadline)
    assert "motion stopped" in str(err.value)


def test_daemon_home_outlives_a_shorter_move_timeout_and_request_deadline():
    """POST /v1/home took ~25 s and was cut at move_timeout_s (20 s): ALARM:6. Here the cycle takes
    seconds and both fixed figures are 1 s; the firmware's own estimate decides."""
    url = "sim://?rate=6000&seek=6000&s132=200"
    cfg = EdgeConfig(port=url, move_timeout_s=1.0, deadline_s=1.0, park=False)
    svc = Service(cfg, lambda: open_mount(url), lambda: np.zeros((8, 8, 3), np.uint8), runtime=None)
    svc.start(home="never", warm=False)
    try:
        answer = svc.call("home", {"axes": None})
        assert all(answer["homed"].values())
        assert answer["pose"] == pytest.approx({"pan_deg": 0.0, "tilt_deg": 0.0, "zoom_units": 0.0}, abs=0.01)
        assert answer["timings_ms"]["total"] > 1000  # it really outlasted both fixed figures
    finally:
        svc.shutdown(park=False)
