"""ModbusMount against the simulated drives behind a real pymodbus server (TCP on 127.0.0.1, and
RTU on a pseudo-terminal opened with pyserial on both ends)."""

from __future__ import annotations

import re
import threading
import time

import pytest

from firmware_bridge.connect import open_modbus_mount, open_mount
from firmware_bridge.errors import (
    ConnectionLost,
    FirmwareAlarm,
    FirmwareError,
    HomingError,
    LimitError,
    MountConfigError,
    MountTimeout,
    NoResponse,
    NotHomedError,
)
from firmware_bridge.mock import FOLLOWING_ALARM, HOMING_ALARM, LIMIT_ALARM, DriveSimulator
from firmware_bridge.modbus.profile import Reg, load_profile
from firmware_bridge.mount import AXES, MountState, Pose, SoftLimits

# Fast but realistic: moves take tens of milliseconds, homing well under a second.
FAST = {
    "pan": {"max_rate_units_s": 900.0, "homing_high_rpm": 3000, "homing_low_rpm": 600, "accel_ms": 20},
    "tilt": {"max_rate_units_s": 900.0, "homing_high_rpm": 3000, "homing_low_rpm": 600, "accel_ms": 20},
    "zoom": {"max_rate_units_s": 9000.0, "homing_high_rpm": 3000, "homing_low_rpm": 600, "accel_ms": 20},
}
SLOW_PAN = {**FAST, "pan": {**FAST["pan"], "max_rate_units_s": 200.0}}  # a 100-deg move lasts ~0.5 s


def open_sim(transport="tcp", axes=FAST, **opts):
    # Generous per-request timeout: the CI machine is small and shared; the timeout tests set theirs.
    opts.setdefault("timeout_s", 1.0)
    opts.setdefault("retries", 1)
    return open_mount(f"sim://?transport={transport}", bridge="modbus", axes=axes, **opts)


@pytest.fixture
def mount():
    with open_sim() as m:
        yield m


@pytest.fixture
def homed(mount):
    mount.home()
    return mount


def pan_slave(mount):
    return mount.simulator.axis("pan")


# ---- connect -------------------------------------------------------------------------------------
@pytest.mark.parametrize("transport", ["tcp", "rtu"])
def test_connect_reports_identity_and_an_unhomed_idle_mount(transport):
    with open_sim(transport) as m:
        if transport == "rtu":
            assert m.port.startswith("/dev/")  # a real pty, opened with pyserial
        else:
            assert m.port.startswith("tcp://127.0.0.1:")
        st = m.status()
        assert st.state is MountState.IDLE
        assert st.homed == dict.fromkeys(AXES, False)
        assert "leadshine-pr" in st.firmware and "pan=1 tilt=2 zoom=3" in st.firmware
        assert st.pose is not None and st.alarm is None


def test_wrong_slave_id_is_no_response_naming_slave_and_port():
    sim = DriveSimulator()
    url = sim.start("tcp")
    try:
        with pytest.raises(NoResponse, match=rf"no reply from Modbus slave 9 \(pan\) on {url}.*slave id"):
            open_modbus_mount(url, axes={"pan": {"slave_id": 9}}, timeout_s=0.2, retries=0)
    finally:
        sim.stop()


def test_pulses_per_rev_mismatch_is_a_config_error():
    sim = DriveSimulator(axes={**load_profile().axes})
    sim.axis("tilt").regs[Reg.PULSES_PER_REV] = 4000
    url = sim.start("tcp")
    try:
        with pytest.raises(MountConfigError, match=r"slave 2 \(tilt\).*4000 pulses/rev.*says 10000"):
            open_modbus_mount(url, timeout_s=0.2)
    finally:
        sim.stop()


def test_nothing_listening_is_connection_lost_naming_the_port():
    sim = DriveSimulator()
    url = sim.start("tcp")
    sim.stop()  # a port that was just in use and is now closed
    with pytest.raises(ConnectionLost, match=rf"cannot open Modbus link {url}"):
        open_modbus_mount(url, timeout_s=0.1, retries=0)


# ---- homing --------------------------------------------------------------------------------------
def test_moves_refused_until_homed_and_nothing_is_sent(mount):
    writes = mount.simulator.writes
    with pytest.raises(NotHomedError, match="home first"):
        mount.move_by(pan=5)
    with pytest.raises(NotHomedError):
        mount.move_to(tilt=0)
    assert mount.simulator.writes == writes
    assert pan_slave(mount).commands == []


@pytest.mark.parametrize("transport", ["tcp", "rtu"])
def test_homing_finds_the_switches_and_zeroes_the_counters(transport):
    with open_sim(transport) as m:
        pose = m.home(to_home_pose=False)
        assert m.homed == dict.fromkeys(AXES, True)
        for axis in AXES:
            drive = m.axes[axis]
            # The counter is 0 at the switch, and homing ends 1 unit (the pull-off) off it.
            assert pose.value(axis) == pytest.approx(drive.home_units + 1.0, abs=2 / drive.pulses_per_unit)
        assert m.simulator.physical_pose() == pytest.approx(pose.as_tuple(), abs=0.02)
        assert m.status().state is MountState.IDLE


def test_homing_ends_at_the_home_pose_inside_the_soft_limits():
    """The drives home to -174/-49 deg, outside the default limits; home() then moves inside them."""
    with open_sim() as m:
        assert m.home().as_tuple() == pytest.approx((0.0, 0.0, 0.0), abs=0.02)
        m.home_pose = Pose(-175.0, 10.0, 0.0)
        assert m.home(["pan"]).pan_deg == pytest.approx(-170.0, abs=0.02)
        assert m.move_by(pan=1.0).pose.pan_deg == pytest.approx(-169.0, abs=0.02)


def test_re_homing_a_drive_slow_to_start_waits_for_the_new_cycle():
    with open_sim(axes=SLOW_PAN) as m:
        m.home()
        m.move_to(pan=-100.0)
        for axis in AXES:  # each still shows the old HOMING_DONE for 50 ms after the trigger
            m.simulator.axis(axis).trigger_lag_s = 0.05
        pose = m.home(to_home_pose=False)
        assert pose.pan_deg == pytest.approx(-174.0, abs=0.01)
        assert m.simulator.physical_pose()[0] == pytest.approx(-174.0, abs=0.01)


def test_homing_only_the_named_axes(mount):
    mount.home(["zoom"])
    assert mount.homed == {"pan": False, "tilt": False, "zoom": True}
    mount.move_to(zoom=400)
    with pytest.raises(NotHomedError, match="axis pan"):
        mount.move_by(pan=1)


def test_homing_failure_raises_stops_and_leaves_the_axis_unhomed(mount):
    mount.simulator.refuse_homing("tilt")
    with pytest.raises(HomingError, match=r"homing tilt failed.*0x0570 homing failed.*home switch") as info:
        mount.home(timeout=10)
    assert info.value.code == HOMING_ALARM
    assert mount.homed["tilt"] is False
    assert "quick_stop" in pan_slave(mount).commands  # every axis was told to stop
    st = mount.status()
    assert st.state is MountState.ALARM and "tilt" in st.alarm
    # Once the switch works again, homing clears the alarm and succeeds.
    mount.simulator.refuse_homing("tilt", False)
    mount.home()
    assert mount.homed["tilt"] is True


def test_drive_power_cycle_means_home_first_even_with_the_link_up(homed):
    homed.move_to(pan=10, tilt=5, zoom=100)
    homed.simulator.power_cycle("tilt")
    writes = homed.simulator.writes
    with pytest.raises(NotHomedError, match="axis tilt"):
        homed.move_to(tilt=10)
    assert homed.simulator.writes == writes
    assert homed.homed == {"pan": True, "tilt": False, "zoom": True}


def test_reopening_adopts_the_drives_homing_state():
    sim = DriveSimulator(axes=_fast_axes())
    url = sim.start("tcp")
    try:
        with open_modbus_mount(url, axes=FAST, timeout_s=0.2) as first:
            first.home(["pan"])
        # A second program (e.g. `eyevla-edge jog` after `eyevla-edge home`) sees the same drives.
        with open_modbus_mount(url, axes=FAST, timeout_s=0.2) as second:
            assert second.homed == {"pan": True, "tilt": False, "zoom": False}
            second.move_by(pan=20)
    finally:
        sim.stop()


def _fast_axes():
    from dataclasses import replace

    return {a: replace(d, **FAST[a]) for a, d in load_profile().axes.items()}


# ---- moves -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("transport", ["tcp", "rtu"])
def test_moves_reach_the_target_and_the_position_tracks_them(transport):
    with open_sim(transport) as m:
        m.home()
        result = m.move_to(pan=30.0, tilt=-10.0, zoom=300.0)
        assert result.clamped == ()
        assert result.pose.as_tuple() == pytest.approx((30.0, -10.0, 300.0), abs=0.01)
        assert m.simulator.physical_pose() == pytest.approx((30.0, -10.0, 300.0), abs=0.01)
        result = m.move_by(pan=-12.5, zoom=50.0)
        assert result.pose.as_tuple() == pytest.approx((17.5, -10.0, 350.0), abs=0.02)
        assert m.position().as_tuple() == pytest.approx((17.5, -10.0, 350.0), abs=0.02)


def test_position_moves_while_a_move_runs():
    with open_sim(axes=SLOW_PAN) as m:
        m.home(to_home_pose=False)  # pan at -174 deg (the cycle's end)
        m.move_to(pan=-74.0, wait=False)
        seen = []
        for _ in range(200):
            seen.append(m.position().pan_deg)
            if m.status().state is MountState.IDLE:
                break
            time.sleep(0.01)
        final = m.wait_idle(5.0)
        between = [p for p in seen if -169.0 < p < -79.0]
        assert len(between) >= 3, seen  # positions in flight, not just start and end
        assert seen == sorted(seen)  # monotone, no jumps back
        assert final.pan_deg == pytest.approx(-74.0, abs=0.01)


def test_a_drive_slow_to_start_is_still_waited_for():
    # Right after a trigger a drive may still show the last move's "done" bits for a moment.
    with open_sim(axes=SLOW_PAN) as m:
        m.home()
        m.simulator.axis("pan").trigger_lag_s = 0.05
        m.simulator.axis("tilt").trigger_lag_s = 0.05
        pose = m.move_to(pan=-150.0, tilt=10.0).pose
        assert pose.pan_deg == pytest.approx(-150.0, abs=0.01)
        assert pose.tilt_deg == pytest.approx(10.0, abs=0.01)
        assert m.simulator.physical_pose()[:2] == pytest.approx((-150.0, 10.0), abs=0.01)


@pytest.fixture
def slow_homed():
    with open_sim(axes=SLOW_PAN) as m:
        m.home()
        yield m


def test_status_says_run_while_moving_and_stop_decelerates_short_of_the_target(slow_homed):
    m = slow_homed
    m.move_to(pan=150.0, wait=False)  # 324 deg at 200 deg/s: 1.6 s
    assert m.status().state is MountState.RUN
    time.sleep(0.1)
    m.stop()
    pose = m.wait_idle(5.0)
    assert -170.0 < pose.pan_deg < 140.0
    assert m.status().state is MountState.IDLE
    assert "quick_stop" in pan_slave(m).commands
    assert m.homed["pan"] is True  # a stop keeps the position known


def test_stop_and_status_from_another_thread_while_a_move_waits(slow_homed):
    m = slow_homed
    done = {}

    def move():
        done["result"] = m.move_to(pan=150.0, timeout=10.0)  # blocks ~1.6 s unless stopped

    worker = threading.Thread(target=move)
    worker.start()
    time.sleep(0.15)
    assert m.status().state is MountState.RUN  # no deadlock on the mount's command lock
    m.stop()
    worker.join(5.0)
    assert not worker.is_alive()
    assert done["result"].pose.pan_deg < 140.0


# ---- soft limits -----------------------------------------------------------------------------------
def test_soft_limit_refusal_names_axis_and_range_and_sends_nothing(homed):
    homed.move_to(pan=0.0, tilt=0.0, zoom=0.0)
    writes = homed.simulator.writes
    commands = list(pan_slave(homed).commands)
    with pytest.raises(LimitError, match=r"pan target 200 is outside the soft limits \[-170, 170\]"):
        homed.move_to(pan=200.0)
    with pytest.raises(LimitError, match=r"tilt target -49.99\d* is outside the soft limits \[-45, 45\]"):
        homed.move_by(tilt=-50.0, pan=1.0)
    assert homed.simulator.writes == writes
    assert pan_slave(homed).commands == commands


def test_clamp_moves_to_the_limit_and_says_so(homed):
    result = homed.move_to(pan=500.0, zoom=-3.0, clamp=True)
    assert result.pose.pan_deg == pytest.approx(170.0, abs=0.01)
    assert result.pose.zoom_units == pytest.approx(0.0, abs=0.01)
    assert any("pan clamped from 500 to 170" in note for note in result.clamped)


def test_custom_soft_limits_apply():
    with open_sim(limits=SoftLimits.from_dict({"pan": {"min": -10, "max": 10}})) as m:
        m.home()
        m.move_to(pan=10.0)
        with pytest.raises(LimitError, match=r"\[-10, 10\]"):
            m.move_by(pan=0.5)


# ---- alarms, timeouts, disconnects -----------------------------------------------------------------
@pytest.mark.parametrize("transport", ["tcp", "rtu"])
def test_drive_alarm_mid_move_is_reported_position_reread_axis_unhomed(transport):
    with open_sim(transport, axes=SLOW_PAN) as m:
        m.home(to_home_pose=False)  # pan at -174 deg (the cycle's end)
        m.simulator.inject_alarm("pan", FOLLOWING_ALARM, after_s=0.15, on_next_move=True)
        with pytest.raises(FirmwareAlarm, match=r"pan \(slave 1\) 0x0180 position following error") as info:
            m.move_to(pan=-74.0, tilt=10.0)
        message = str(info.value)
        assert info.value.code == FOLLOWING_ALARM
        assert "position re-read: pan" in message and "un-homed" in message and m.port in message
        # The position reported is where the axis stopped, read after the alarm: mid-way.
        physical_pan = m.simulator.physical_pose()[0]
        assert -169.0 < physical_pan < -79.0
        reported = float(re.search(r"position re-read: pan (-?[\d.]+) deg", message).group(1))
        assert reported == pytest.approx(physical_pan, abs=0.02)
        assert m.position().pan_deg == pytest.approx(physical_pan, abs=0.01)
        assert m.homed["pan"] is False and m.homed["zoom"] is True
        st = m.status()
        assert st.state is MountState.ALARM and "0x0180" in st.alarm
        with pytest.raises(NotHomedError):
            m.move_by(pan=1.0)
        m.home(["pan"])  # homing is the recovery: it clears the alarm first
        assert "alarm_reset" in m.simulator.axis("pan").commands
        assert m.move_to(pan=-150.0).pose.pan_deg == pytest.approx(-150.0, abs=0.01)


def test_stalled_motor_ends_in_a_following_error_alarm(homed):
    homed.simulator.set_stalled("zoom")
    with pytest.raises(FirmwareAlarm, match=r"zoom.*0x0180"):
        homed.move_to(zoom=800.0)
    assert homed.homed["zoom"] is False


def test_an_alarmed_drive_refuses_the_next_move_before_anything_is_sent(homed):
    # An alarm raised while idle (e.g. over-temperature) is found before the next move goes out.
    homed.simulator.inject_alarm("tilt", 0x00F0)
    assert homed.homed["tilt"] is True  # nobody has polled the drive since
    writes = homed.simulator.writes
    with pytest.raises(
        FirmwareAlarm, match=r"tilt drive \(slave 2\).*0x00F0 over-temperature: nothing was sent"
    ):
        homed.move_to(tilt=1.0)
    assert homed.simulator.writes == writes


def test_trip_limit_while_idle_shows_in_status_and_unhomes(homed):
    homed.simulator.trip_limit("pan")
    st = homed.status()
    assert st.state is MountState.ALARM and "pan: 0x0260 limit switch" in st.alarm
    assert homed.homed["pan"] is False
    with pytest.raises(NotHomedError):
        homed.move_by(pan=1.0)


def test_soft_limits_beyond_the_travel_are_refused():
    wide = SoftLimits.from_dict({"pan": {"min": -170, "max": 200}})
    with pytest.raises(MountConfigError, match=r"soft limits of pan \[-170, 200\] reach the drive's travel"):
        open_sim(limits=wide)
    with open_sim() as m, pytest.raises(MountConfigError, match="reach the drive's travel"):
        m.set_limits(wide)


def test_limit_switch_hit_is_an_alarm():
    # A switch mounted short of the configured travel: the drive runs into it at -175 + 300 = 125 deg,
    # inside the soft limits.
    with open_sim() as m:
        m.home()
        pan_slave(m).travel = 300.0 * m.axes["pan"].pulses_per_unit
        with pytest.raises(FirmwareAlarm, match="0x0260 limit switch") as info:
            m.move_to(pan=150.0)
        assert info.value.code == LIMIT_ALARM
        assert m.homed["pan"] is False


def test_timeout_is_a_clear_error_and_status_has_no_stale_pose():
    with open_sim(timeout_s=0.2, retries=0) as m:
        m.home()
        m.simulator.response_delay_s = 0.4
        with pytest.raises(MountTimeout, match=r"no reply from Modbus slave 1 on tcp://.* within 0.2 s"):
            m.position()
        st = m.status()
        assert st.state is MountState.UNKNOWN and st.pose is None and "no reply" in st.detail
        m.simulator.response_delay_s = 0.0
        time.sleep(0.5)  # let the late replies drain
        assert m.position().pan_deg == pytest.approx(0.0, abs=0.01)  # home() ended at the home pose


@pytest.mark.parametrize("transport", ["tcp", "rtu"])
def test_a_late_reply_is_never_taken_for_the_answer_to_the_next_request(transport):
    with open_sim(transport, timeout_s=0.2, retries=0) as m:
        m.home()
        m.move_to(pan=10.0, tilt=20.0, zoom=300.0)
        m.simulator.response_delay_s = 0.25  # the pan reply arrives after the client gave up
        with pytest.raises(MountTimeout):
            m.position()
        m.simulator.response_delay_s = 0.0
        # Without resynchronising, pan's late reply would answer the next read (tilt's, or pan's).
        assert m.position().as_tuple() == pytest.approx((10.0, 20.0, 300.0), abs=0.02)
        assert m.status().pose.as_tuple() == pytest.approx((10.0, 20.0, 300.0), abs=0.02)


def test_retries_are_bounded_and_counted_in_the_message():
    with open_sim(timeout_s=0.1, retries=2) as m:
        m.simulator.response_delay_s = 0.5
        before = m.simulator.requests
        with pytest.raises(MountTimeout, match=r"within 0.1 s \(3 tries\)"):
            m.bus.read(1, Reg.MOTION_STATUS)
        assert m.simulator.requests - before == 3
        m.simulator.response_delay_s = 0.0


def test_move_that_does_not_finish_in_time_is_stopped_and_reported(homed):
    homed.simulator.set_stalled("pan")  # never arrives (the stall alarm comes too late here)
    homed.simulator.axis("pan").stall_alarm_s = 60.0
    with pytest.raises(MountTimeout, match=r"not idle after 0.3 s \(pan still moving\).*motion stopped"):
        homed.move_to(pan=0.0, timeout=0.3)
    assert "quick_stop" in pan_slave(homed).commands


def test_bad_command_value_is_a_firmware_error_naming_register_and_slave(homed):
    with pytest.raises(FirmwareError, match=r"slave 3 .* refused writing PR_CONTROL \(0x6002\).*exception 3"):
        homed.bus.write(3, Reg.PR_CONTROL, 0x7777)


@pytest.mark.parametrize("transport", ["tcp", "rtu"])
def test_disconnect_mid_move_is_connection_lost_and_nothing_stale(transport):
    with open_sim(transport, axes=SLOW_PAN) as m:
        m.home(to_home_pose=False)  # pan at -174 deg (the cycle's end)
        m.move_to(pan=-74.0, wait=False)
        time.sleep(0.05)
        m.simulator.disconnect()
        with pytest.raises(ConnectionLost, match=r"Modbus link .* lost while .*check the cable"):
            m.wait_idle(5.0)
        with pytest.raises(ConnectionLost):
            m.position()
        with pytest.raises((ConnectionLost, NotHomedError)):
            m.move_by(pan=1.0)
        st = m.status()
        assert st.state is MountState.DISCONNECTED and st.pose is None
        assert st.homed == dict.fromkeys(AXES, False)  # the drives may have restarted meanwhile
        assert m.port in st.detail
    # close() after a lost link must not hang or raise (the context manager just did it).


# ---- property: random requests never leave the soft limits -----------------------------------------
LIMITS = SoftLimits.from_dict(
    {"pan": {"min": -60, "max": 60}, "tilt": {"min": -20, "max": 30}, "zoom": {"min": 0, "max": 600}}
)
VERY_FAST = {
    "pan": {"max_rate_units_s": 3000.0, "homing_high_rpm": 6000, "homing_low_rpm": 1000, "accel_ms": 2},
    "tilt": {"max_rate_units_s": 3000.0, "homing_high_rpm": 6000, "homing_low_rpm": 1000, "accel_ms": 2},
    "zoom": {"max_rate_units_s": 30000.0, "homing_high_rpm": 6000, "homing_low_rpm": 1000, "accel_ms": 2},
}


def test_random_move_requests_never_leave_the_soft_limits():
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    value = st.one_of(
        st.floats(-400, 1000, allow_nan=False),
        st.sampled_from([-60.0, 60.0, 0.0, 600.0, 30.0, -20.0, float("nan"), float("inf")]),
    )
    request = st.tuples(st.sampled_from(["to", "by"]), value, value, value, st.booleans(), st.booleans())
    outcomes = {"moved": 0, "refused": 0, "bad": 0}
    with open_sim(axes=VERY_FAST, limits=LIMITS, poll_interval_s=0.001) as m:
        m.home()
        m.move_to(pan=0.0, tilt=0.0, zoom=0.0)
        for axis in AXES:
            m.simulator.axis(axis).reset_extremes()

        @settings(max_examples=250, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
        @given(st.lists(request, min_size=1, max_size=8))
        def run(requests):
            for kind, pan, tilt, zoom, clamp, wait in requests:
                try:
                    if kind == "to":
                        m.move_to(pan=pan, tilt=tilt, zoom=zoom, clamp=clamp, wait=wait)
                    else:
                        m.move_by(pan=pan / 4, tilt=tilt / 4, zoom=zoom / 4, clamp=clamp, wait=wait)
                    outcomes["moved"] += 1
                except LimitError:
                    outcomes["refused"] += 1
                except MountConfigError:  # NaN or infinity: refused with a clear error
                    outcomes["bad"] += 1

        run()
        m.wait_idle(5.0)
        for axis in AXES:
            lo, hi = m.simulator.axis(axis).extremes_units()
            lim = LIMITS.axis(axis)
            tolerance = 1.0 / m.axes[axis].pulses_per_unit  # one pulse
            assert lim.min - tolerance <= lo and hi <= lim.max + tolerance, (axis, lo, hi)
    total = sum(outcomes.values())
    assert total >= 1000, outcomes
    assert outcomes["moved"] > 300 and outcomes["refused"] > 100 and outcomes["bad"] > 10, outcomes
