"""Issue 32 on the mock, mount layer: a dead link is seen without a request (a pulled cable, a hang-up, a
board that stops answering), and a board found still moving is waited for at connect and before `$H`
(the back-off jog of a killed process included) instead of failing with error:8."""

from __future__ import annotations

import time

import pytest
import serial

from firmware_bridge.grbl.motion_journal import MotionJournal
from firmware_bridge.grbl.mount import GrblMount
from firmware_bridge.mock import GrblSimulator

FAST = dict(status_timeout_s=0.05, reply_timeout_s=1.0, poll_s=0.005)
SLOW = {110: 600.0, 111: 600.0, 120: 100.0, 121: 100.0}  # 10 deg/s: a 20-degree move lasts ~2 s


def lost_within(mount: GrblMount, seconds: float = 8.0) -> str | None:
    """Probe as the watchdog does until the link is reported dead (None if it never is)."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        reason = mount.check_link(0.2)
        if reason is not None:
            return reason
        time.sleep(0.05)
    return None


@pytest.fixture
def board(tmp_path):
    with GrblSimulator(fast=True, link=tmp_path / "ttyGRBL") as sim:
        yield sim


def test_an_idle_link_is_alive(board):
    with GrblMount.open(str(board.link), **FAST) as mount:
        assert all(mount.check_link(0.3) is None for _ in range(5))


def test_a_pulled_cable_is_seen_without_a_request(board):
    with GrblMount.open(str(board.link), **FAST) as mount:
        board.unplug()
        reason = lost_within(mount)
        assert reason is not None and str(board.link) in reason
        assert not any(mount.homed.values())
        with pytest.raises(Exception, match="lost the link"):
            mount.position()  # refused at once, no wait for replies


def test_a_board_that_stops_answering_is_seen(board):
    with GrblMount.open(str(board.link), **FAST) as mount:
        board.faults.mute = True
        reason = lost_within(mount)
        assert reason is not None and "no answer" in reason


def test_the_watchdog_reports_each_lost_mount_once(board):
    from firmware_bridge.watchdog import LinkWatchdog

    seen = []
    with GrblMount.open(str(board.link), **FAST) as mount:
        dog = LinkWatchdog(lambda: mount, lambda m, why: seen.append((m, why)), period_s=0.05).start()
        try:
            board.unplug()
            end = time.monotonic() + 8
            while not seen and time.monotonic() < end:
                time.sleep(0.05)
            time.sleep(0.3)
        finally:
            dog.close()
    assert len(seen) == 1 and seen[0][0] is mount


def test_backoff_doubles_up_to_its_cap():
    from firmware_bridge.watchdog import Backoff

    b = Backoff(0.5, 4.0)
    assert [b.next_delay_s() for _ in range(6)] == [0.5, 1.0, 2.0, 4.0, 4.0, 4.0]
    b.reset()
    assert b.next_delay_s() == 0.5


def test_open_waits_for_a_move_another_program_left_running(tmp_path):
    # the board's own move of 20 degrees at 10 deg/s: `$$` would answer error:8 for ~2 s
    with GrblSimulator(fast=True, settings=SLOW, homing_init_lock=False) as sim:
        sim.run_line("G53 G0 X-20")
        assert sim.wait_until(lambda s: s.state == "Run")
        with GrblMount.open(sim.path, **FAST) as mount:
            assert sim.state == "Idle" and sim.machine_position()[0] == pytest.approx(-20.0)
            assert len(mount.busy_waits) == 1 and "on connect" in mount.busy_waits[0][0]
            assert mount.settings[110] == 600.0  # `$$` was read after the wait


def test_open_during_another_processs_homing_cycle_waits_for_the_banner_after_its_reset(tmp_path):
    # a killed `home` left its `$H` running: Grbl answers no `?` inside the cycle, so the new process
    # resets it after its connect timeout; the banner then comes seconds after the ALARM:6 (2.4 s on the
    # peer), longer than the short wait meant for a board that answered nothing at all
    with GrblSimulator(fast=True, event_scale=1.0, seek_mm_min=1500.0, feed_mm_min=1000.0,
                       homing_init_lock=False) as sim:
        with serial.Serial(sim.path, 115200, timeout=0.3) as other:  # its start-up banner: read
            other.read(4096)
        sim.run_line("$H")
        assert sim.wait_until(lambda s: s.state == "Home")
        with GrblMount.open(sim.path, state_dir=tmp_path, **FAST) as mount:
            assert sim.state == "Alarm"  # the reset ended the other cycle: this one must home again
            assert mount.status().state.value == "Alarm" and not any(mount.homed.values())


def test_home_waits_for_a_backoff_jog_then_restores_the_limits_and_homes(tmp_path):
    # a process died while jogging an axis off its switch with $20/$21 off: its journal says to restore them
    settings = {**SLOW, 20: 0.0, 21: 0.0, 22: 1.0}
    with (GrblSimulator(fast=True, settings=settings, homing_init_lock=False) as sim,
          GrblMount.open(sim.path, state_dir=tmp_path, **FAST) as mount):
        MotionJournal(tmp_path, sim.path).note_pending_settings({20: 1.0, 21: 1.0})
        sim.run_line("$J=G53 X-20 F600")
        assert sim.wait_until(lambda s: s.state == "Jog")
        mount.home(to_home_pose=False)
        assert sim.settings[20] == 1.0 and sim.settings[21] == 1.0
        assert all(mount.homed.values())
        assert any("before homing" in note for note, _ in mount.busy_waits)


@pytest.mark.parametrize("transport", ["tcp", "rtu"])
def test_a_modbus_link_that_goes_away_is_seen_without_a_request(transport):
    from firmware_bridge import open_mount

    with open_mount(f"sim://?transport={transport}", bridge="modbus", timeout_s=0.3, retries=0) as m:
        assert m.check_link() is None
        m.simulator.disconnect()  # the server (and the RTU pty) stop
        end, reason = time.monotonic() + 8, None
        while reason is None and time.monotonic() < end:
            reason = m.check_link()
            time.sleep(0.05)
        assert reason is not None and "lost the link" in reason
        assert not any(m.homed.values())


def test_a_modbus_drive_reset_while_the_link_stays_up_is_reported():
    from firmware_bridge import open_mount

    with open_mount("sim://?fast=1", bridge="modbus", timeout_s=0.3, retries=0) as m:
        m.home(timeout=20)
        assert m.check_link() is None  # homed, answering: alive
        m.simulator.power_cycle("tilt")
        reason = m.check_link()
        assert reason is not None and "tilt (slave 2)" in reason and "was reset" in reason
        assert not any(m.homed.values())


def test_a_closed_modbus_rtu_mount_never_reopens_its_port():
    """A request racing the close (a /v1/status read while the watchdog closes a dead mount) must not
    reopen the port: pymodbus would, and its exclusive lock would refuse the mount that replaces it."""
    from firmware_bridge import ConnectionLost, open_mount
    from firmware_bridge.mock.modbus_server import DriveSimulator
    from firmware_bridge.modbus.profile import Reg

    with DriveSimulator() as sim:
        url = sim.start("rtu")
        old = open_mount(url, bridge="modbus", timeout_s=1.0)
        old.close()
        with pytest.raises(ConnectionLost, match="closed"):
            old.bus.read(1, Reg.MOTION_STATUS)
        with open_mount(url, bridge="modbus", timeout_s=1.0) as new:
            assert new.check_link() is None
