"""GrblMount against the pty mock firmware: the "Done when" list of issue 3 for the GRBL bridge."""

from __future__ import annotations

import os
import threading
import time

import pytest

from firmware_bridge import (
    ConnectionLost,
    FirmwareAlarm,
    FirmwareError,
    HomingError,
    LimitError,
    MountConfigError,
    MountError,
    MountState,
    MountTimeout,
    NoResponse,
    NotHomedError,
    Pose,
    SoftLimits,
    open_mount,
)
from firmware_bridge.grbl.mount import GrblMount
from firmware_bridge.mock import GrblSimulator

FAST = dict(status_timeout_s=0.05, reply_timeout_s=1.0, poll_s=0.005)


@pytest.fixture
def mount():
    with open_mount("sim://?fast=1", **FAST) as m:
        yield m


@pytest.fixture
def homed(mount):
    mount.home(timeout=5)
    return mount


@pytest.fixture
def slow(homed):
    """Homed at pan 0, tilt 0; then moves run at 30 deg/s (100 deg/s^2) so tests can act mid-move."""
    homed.move_to(0, 0, timeout=5)
    homed.simulator.settings.update({110: 1800.0, 111: 1800.0, 120: 100.0, 121: 100.0})
    return homed


def moved_lines(sim: GrblSimulator) -> list[str]:
    return [line for line in sim.lines_received if line.startswith("G53")]


def test_connect_reads_banner_identity_and_boots_into_alarm(mount):
    status = mount.status()
    assert mount.firmware == "Grbl 1.1h"
    assert status.state is MountState.ALARM
    assert status.homed == {"pan": False, "tilt": False, "zoom": False}
    assert status.alarm and "home" in status.alarm
    assert status.port == "sim://?fast=1"


def test_connect_to_a_port_where_nothing_answers_says_what_to_try():
    master, slave = os.openpty()  # a serial port with no firmware behind it
    path = os.ttyname(slave)
    try:
        with pytest.raises(NoResponse, match=rf"no response from {path} at 115200 baud.*--bridge modbus"):
            GrblMount.open(path, connect_timeout_s=0.3, **FAST)
    finally:
        os.close(master)
        os.close(slave)


def test_open_rejects_unknown_options_and_missing_ports():
    with pytest.raises(MountConfigError, match="unknown GRBL bridge option"):
        open_mount("sim://?fast=1", speed=3)
    with pytest.raises(MountConfigError, match="unknown sim:// option 'bogus'"):
        open_mount("sim://?bogus=1")
    with pytest.raises(ConnectionLost, match=r"/dev/nonexistent-tty.*find-port"):
        open_mount("/dev/nonexistent-tty")


def test_settings_are_read_written_and_kept(mount):
    assert mount.settings[110] == 120000.0
    mount.write_setting(110, 5000)
    assert mount.read_settings()[110] == 5000.0
    assert mount.simulator.settings[110] == 5000.0
    mount.write_setting(22, 0)  # homing off also forces soft limits off, as on Grbl
    assert mount.settings[20] == 0
    with pytest.raises(FirmwareError, match="error:10") as err:
        mount.write_setting(20, 1)
    assert err.value.code == 10


def test_soft_limits_must_fit_the_firmware_travel(mount):
    with pytest.raises(MountConfigError, match=r"pan \[-200, 170\] reach .*\$130=360"):
        mount.set_limits(SoftLimits.from_dict({"pan": {"min": -200, "max": 170}}))


def test_homing_success_marks_axes_and_sets_the_machine_origin(mount):
    pose = mount.home(timeout=5, to_home_pose=False)
    # pan/tilt home to their max end, zoom to its low end, each 1 unit ($27) off the switch
    assert pose == Pose(179.0, 89.0, 0.0)
    assert mount.homed == {"pan": True, "tilt": True, "zoom": True}
    assert mount.status().state is MountState.IDLE


def test_homing_ends_at_the_home_pose_inside_the_soft_limits(mount):
    """The cycle ends at the switches (pan 179, tilt 89), outside the default limits [-170, 170] and
    [-45, 45]; home() then moves to home_pose, each axis clamped into its limits."""
    assert mount.home(timeout=5) == Pose(0.0, 0.0, 0.0)
    mount.home_pose = Pose(175.0, -20.0, 5.0)
    assert mount.home(timeout=5) == Pose(170.0, -20.0, 5.0)
    assert mount.move_by(pan=-1, timeout=5).pose.pan_deg == 169.0


def test_homing_failure_reports_the_alarm_and_leaves_axes_unhomed(mount):
    mount.simulator.faults.switch_missing = {"tilt"}
    with pytest.raises(HomingError, match=r"ALARM:9 .*could not find the limit switch") as err:
        mount.home(timeout=5)
    assert err.value.code == 9
    assert mount.homed == {"pan": False, "tilt": False, "zoom": False}
    assert mount.status().state is MountState.ALARM
    with pytest.raises(NotHomedError):
        mount.move_by(pan=1)


def test_stalled_axis_fails_homing_then_homes_once_it_turns_again(mount):
    mount.simulator.faults.stalled = {"pan"}
    with pytest.raises(HomingError, match="ALARM:9"):
        mount.home(timeout=5)
    mount.simulator.faults.stalled = set()
    assert mount.home(timeout=5) == Pose(0.0, 0.0, 0.0)


def test_stall_mid_move_is_invisible_to_open_loop_firmware_but_not_to_the_optics(homed):
    homed.move_to(pan=0, tilt=0, timeout=5)
    homed.simulator.faults.stalled = {"tilt"}
    assert homed.move_to(pan=10, tilt=10, timeout=5).pose == Pose(10.0, 10.0, 0.0)
    assert homed.simulator.physical_pose() == pytest.approx((10.0, 0.0, 0.0))


def test_homing_disabled_in_firmware_is_refused_with_the_fix(mount):
    mount.write_setting(22, 0)
    with pytest.raises(HomingError, match=r"\$22=0.*\$22=1"):
        mount.home()


def test_unhomed_axis_refuses_to_move_before_anything_is_sent(mount):
    with pytest.raises(NotHomedError, match=r"pan .*home first"):
        mount.move_by(pan=5)
    assert moved_lines(mount.simulator) == []


def test_moves_track_position_absolute_and_relative(homed):
    result = homed.move_to(10, -5, 250, timeout=5)
    assert result.pose == Pose(10.0, -5.0, 250.0) == homed.position()
    result = homed.move_by(pan=-2.5, zoom=50, timeout=5)
    assert result.target == Pose(7.5, -5.0, 300.0)
    assert homed.position() == Pose(7.5, -5.0, 300.0)
    assert homed.simulator.physical_pose() == pytest.approx((7.5, -5.0, 300.0))
    assert homed.move_to(tilt=2, timeout=5).pose == Pose(7.5, 2.0, 300.0)


def test_position_moves_during_a_move_and_state_is_run(slow):
    slow.move_to(pan=20, wait=False)
    time.sleep(0.25)
    status = slow.status()
    assert status.state is MountState.RUN
    assert 0.0 < status.pose.pan_deg < 20.0
    assert slow.wait_idle(5) == Pose(20.0, 0.0, 0.0)


def test_soft_limit_refusal_sends_nothing_and_names_axis_and_range(homed):
    before = list(homed.simulator.lines_received)
    with pytest.raises(LimitError) as err:
        homed.move_to(pan=0, tilt=60)
    assert (err.value.axis, err.value.requested, err.value.allowed) == ("tilt", 60.0, (-45.0, 45.0))
    assert "tilt target 60 is outside the soft limits [-45, 45]" in str(err.value)
    with pytest.raises(LimitError, match="zoom"):
        homed.move_by(zoom=-5)  # zoom 0 - 5 < 0
    assert homed.simulator.lines_received == before


def test_clamped_move_says_what_it_clamped(homed):
    result = homed.move_to(pan=400, tilt=0, clamp=True, timeout=5)
    assert result.target.pan_deg == 170.0
    assert result.clamped == ("pan clamped from 400 to 170 deg (soft limits [-170, 170])",)
    assert homed.position().pan_deg == 170.0


def test_hard_limit_alarm_mid_move_is_reported_reset_reread_and_unhomed(slow):
    slow.move_to(pan=30, wait=False)
    time.sleep(0.2)
    slow.simulator.trip_limit("pan")
    expected = r"ALARM:1 \(hard limit.*position re-read as pan .*home again"
    with pytest.raises(FirmwareAlarm, match=expected) as err:
        slow.wait_idle(5)
    assert err.value.code == 1
    status = slow.status()
    assert status.state is MountState.ALARM
    assert not any(status.homed.values())
    assert status.pose is not None and 0 < status.pose.pan_deg < 30  # re-read after the reset
    assert status.pose.pan_deg == pytest.approx(slow.simulator.firmware_pose()[0], abs=1e-3)
    with pytest.raises(NotHomedError):
        slow.move_by(pan=1)
    slow.home(timeout=5, to_home_pose=False)  # at this test's slow rates the home pose is 6 s away
    assert slow.move_to(pan=170, timeout=5).pose.pan_deg == 170.0


def test_a_hard_limit_whose_resets_are_never_taken_says_so_and_the_next_command_resets_again(slow):
    """Resets every 0.5 s for the reply timeout after the message, then a FirmwareAlarm naming the
    alarm (not a status timeout); the lock is remembered, so a later `home` resets it again."""
    sim = slow.simulator
    sim.faults.lost_critical_resets = 1000  # the board takes none
    slow.move_to(pan=30, wait=False)
    time.sleep(0.2)
    sim.trip_limit("pan")
    t0 = time.monotonic()
    with pytest.raises(FirmwareAlarm, match=r"ALARM:1 .*did not restart after \d+ resets.*home again") as err:
        slow.wait_idle(10)
    assert err.value.code == 1 and time.monotonic() - t0 < 4.0  # the message, then 2 x reply_timeout_s
    assert 1000 - sim.faults.lost_critical_resets >= 3 and sim._critical  # resent, still locked
    sim.faults.lost_critical_resets = 0  # the board takes resets again
    slow.home(timeout=5, to_home_pose=False)
    assert not sim._critical and all(slow.homed.values())


def test_alarm_while_idle_is_reported_by_status_and_blocks_moves(homed):
    homed.simulator.trip_limit("zoom")
    time.sleep(0.05)
    status = homed.status()
    assert status.state is MountState.ALARM
    assert status.alarm.startswith("ALARM:1")
    with pytest.raises(NotHomedError):
        homed.move_by(zoom=10)


def test_feed_hold_pauses_and_resume_finishes_the_move(slow):
    slow.move_to(pan=25, wait=False)
    time.sleep(0.3)
    slow.hold()
    assert slow.simulator.wait_until(lambda s: s.state == "Hold" and s.substate == 0, timeout=3)
    held = slow.status()
    assert held.detail == "Hold:0"
    time.sleep(0.1)
    assert slow.position() == held.pose  # really stopped
    assert 0 < held.pose.pan_deg < 25
    slow.resume()
    assert slow.wait_idle(5).pan_deg == 25.0


def test_stop_decelerates_keeps_position_and_homing(slow):
    slow.move_to(pan=-30, wait=False)
    time.sleep(0.3)
    slow.stop()
    status = slow.status()
    assert status.state is MountState.IDLE
    assert -30 < status.pose.pan_deg < 0
    assert status.all_homed
    assert slow.move_by(pan=1, timeout=5).pose.pan_deg == pytest.approx(status.pose.pan_deg + 1)


def test_garbled_status_reply_is_retried(homed):
    homed.move_to(pan=12, tilt=3, zoom=40, timeout=5)
    homed.simulator.faults.garble_output_bytes = 6
    assert homed.position() == Pose(12.0, 3.0, 40.0)
    assert homed.garbled_lines >= 1


def test_garbled_ok_of_a_move_is_resolved_by_resending(homed):
    homed.simulator.faults.garble_output_bytes = 2  # the "ok" of the next line
    result = homed.move_to(pan=-40, tilt=0, zoom=10, timeout=5)
    assert result.pose == Pose(-40.0, 0.0, 10.0)
    assert homed.garbled_lines >= 1


def test_silent_firmware_times_out_with_the_port_named(homed):
    homed.retries = 2
    homed.simulator.faults.mute = True
    t0 = time.monotonic()
    with pytest.raises(MountTimeout, match=r"no status reply from sim://\?fast=1 after 2 tries"):
        homed.position()
    assert time.monotonic() - t0 < 2.0
    assert homed.status().state is MountState.UNKNOWN
    homed.simulator.faults.mute = False
    assert homed.position() == Pose(0.0, 0.0, 0.0)


def test_disconnect_mid_move_is_clear_and_never_reports_a_stale_position(slow):
    slow.move_to(pan=30, wait=False)
    time.sleep(0.2)
    slow.simulator.disconnect()
    with pytest.raises(ConnectionLost, match=r"lost the link to sim://.*position is unknown"):
        slow.wait_idle(5)
    status = slow.status()
    assert status.state is MountState.DISCONNECTED
    assert status.pose is None
    assert not any(status.homed.values())
    with pytest.raises(ConnectionLost):
        slow.position()
    with pytest.raises(ConnectionLost):
        slow.move_by(pan=1)


def test_backlash_shows_in_the_physical_pose_only():
    with open_mount("sim://?fast=1&backlash_pan=0.5", **FAST) as m:
        m.home(timeout=5, to_home_pose=False)
        m.move_to(pan=10, timeout=5)  # came down from 179: the gear lags on the low side... of nothing
        assert m.simulator.physical_pose()[0] == pytest.approx(10.0)
        m.move_to(pan=20, timeout=5)  # reversal: the output trails the motor by the backlash
        assert m.position().pan_deg == 20.0
        assert m.simulator.physical_pose()[0] == pytest.approx(19.5)
        m.move_to(pan=15, timeout=5)
        assert m.simulator.physical_pose()[0] == pytest.approx(15.0)


def test_wait_idle_timeout_stops_the_mount(slow):
    slow.move_to(pan=-60, wait=False)
    with pytest.raises(MountTimeout, match=r"not idle after 0.2 s.*motion stopped"):
        slow.wait_idle(0.2)
    p1 = slow.position()
    time.sleep(0.1)
    assert slow.position() == p1
    assert slow.status().state is MountState.IDLE


def test_close_is_idempotent_and_closes_the_owned_simulator():
    m = open_mount("sim://?fast=1", **FAST)
    sim = m.simulator
    m.close()
    m.close()
    assert not sim._running or sim.wait_until(lambda s: not s._running, 1.0)


def test_firmware_restart_unhomes_and_the_position_is_the_new_count(homed):
    homed.move_to(pan=20, tilt=0, zoom=0, timeout=5)
    homed.simulator.power_cycle()
    time.sleep(0.05)
    status = homed.status()
    assert status.state is MountState.ALARM
    assert not any(status.homed.values())
    assert status.pose == Pose(180.0, 90.0, 999.0)  # Grbl boots at machine 0: not the real pose
    with pytest.raises(NotHomedError):
        homed.move_by(pan=1)
    assert homed.home(timeout=5) == Pose(0.0, 0.0, 0.0)


def test_status_and_stop_during_homing_answer_at_once():
    with open_mount("sim://?fast=1&seek=3000", **FAST) as m:  # a 4 s seek
        errors = []

        def run_home():
            try:
                m.home(timeout=10)
            except Exception as exc:  # collected for the assertion below
                errors.append(exc)

        worker = threading.Thread(target=run_home)
        worker.start()
        time.sleep(0.2)
        status = m.status()
        assert status.state is MountState.HOME and status.pose is None
        m.stop()  # a reset aborts the cycle
        worker.join(timeout=5)
        assert len(errors) == 1 and isinstance(errors[0], HomingError) and errors[0].code == 6
        assert m.status().state is MountState.ALARM


def test_mounts_without_feed_hold_say_so():
    from firmware_bridge.mount import Mount

    class Bare(Mount):
        _home_axes = _move_to_checked = wait_idle = position = status = stop = close = lambda *a: None

    with pytest.raises(MountError, match="no feed hold"):
        Bare("p").hold()


def test_delayed_replies_are_waited_for_with_doubling_retries(homed):
    homed.move_to(pan=-3, tilt=4, zoom=5, timeout=5)
    homed.simulator.faults.reply_delay_s = 0.12  # longer than the first two status waits
    assert homed.position() == Pose(-3.0, 4.0, 5.0)


def test_firmware_soft_limit_alarm_is_recovered_although_its_ok_comes_after_the_reset(homed):
    homed.simulator.settings[130] = 100.0  # the board's travel shrank behind the client's back
    with pytest.raises(FirmwareAlarm, match=r"ALARM:2 \(soft limit.*while running 'G53 G0 X-279.000'") as err:
        homed.move_to(pan=-99, timeout=5)
    assert err.value.code == 2
    status = homed.status()
    assert status.state is MountState.ALARM and not any(status.homed.values())
    assert status.pose == Pose(0.0, 0.0, 0.0)  # Grbl keeps the position on a soft-limit alarm
    homed.simulator.settings[130] = 360.0
    homed.home(timeout=5)
    assert homed.move_to(pan=-99, timeout=5).pose.pan_deg == -99.0  # in step again: no stray ok


def test_default_limits_fit_a_shorter_travel_but_given_limits_are_never_changed():
    with open_mount("sim://?fast=1&s130=200", **FAST) as m:  # pan travel -100..100
        assert m.limits.pan.as_tuple() == (-99.0, 99.0)  # one pull-off inside the switches
        assert m.limits.tilt == SoftLimits().tilt
    with pytest.raises(MountConfigError, match=r"soft limits of pan \[-170, 170\] reach"):
        open_mount("sim://?fast=1&s130=200", limits=SoftLimits(), **FAST)


def test_an_alarm_state_seen_without_its_message_still_unhomes(homed):
    # The restart's banner and lock message are lost on the wire; the next report says Alarm.
    homed.simulator.faults.mute = True
    homed.simulator.power_cycle()
    homed.simulator.faults.mute = False
    status = homed.status()
    assert status.state is MountState.ALARM
    assert not any(status.homed.values())
    sent = len(moved_lines(homed.simulator))
    with pytest.raises(NotHomedError):
        homed.move_by(pan=1)
    assert len(moved_lines(homed.simulator)) == sent


def test_axes_may_be_given_as_any_iterable(mount):
    mount.home(axis for axis in ("pan", "tilt", "zoom"))
    assert mount.homed == {"pan": True, "tilt": True, "zoom": True}
    checked = mount.check_target(Pose(0.0, 99.0, 0.0), moving=iter(["pan", "zoom"]))
    assert checked.target == Pose(0.0, 99.0, 0.0)  # tilt not moving: not checked
    with pytest.raises(LimitError, match="tilt"):
        mount.check_target(Pose(0.0, 99.0, 0.0), moving=iter(["tilt"]))


def test_an_alarm_still_unread_when_a_move_is_asked_for_refuses_the_move(homed):
    homed.simulator.trip_limit("zoom")
    assert homed.simulator.wait_until(lambda s: s.state == "Alarm")
    time.sleep(0.05)  # the ALARM line waits in the client's queue; nothing has read it yet
    sent = len(moved_lines(homed.simulator))
    with pytest.raises(NotHomedError):
        homed.move_to(10, 0, 10, timeout=5)  # all three axes: no position read first
    assert len(moved_lines(homed.simulator)) == sent
