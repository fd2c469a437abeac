"""The mock firmware spoken to byte by byte over its pty, as a Grbl 1.1 board would answer."""

from __future__ import annotations

import time

import pytest
from grbl_terminal import Terminal

from firmware_bridge.mock import BANNER, GrblSimulator, simulator_from_query
from firmware_bridge.mount import MountConfigError


def home(term):
    assert term.ask(b"$H\n")[-1] == "ok"


def test_boot_banner_alarm_lock_and_unlock(sim, term):
    term.send(b"\x18")
    lines = term.read_until(lambda ls: "[MSG:'$H'|'$X' to unlock]" in ls)
    assert BANNER in lines
    assert term.ask(b"?", until="<")[-1].startswith("<Alarm|MPos:0.000,0.000,0.000|")
    assert term.ask(b"G0 X-1\n", until="error") == ["error:9"]
    assert term.ask(b"$X\n") == ["[MSG:Caution: Unlocked]", "ok"]
    assert sim.state == "Idle"


def test_settings_listing_and_rules(sim, term):
    lines = term.ask(b"$$\n")
    assert "$22=1" in lines and "$130=360.000" in lines and lines[-1] == "ok"
    assert term.ask(b"$110=5000\n") == ["ok"]
    assert "$110=5000.000" in term.ask(b"$$\n")
    assert term.ask(b"$999=1\n", until="error") == ["error:3"]
    assert term.ask(b"$27=-1\n", until="error") == ["error:4"]
    assert term.ask(b"$22=0\n") == ["ok"]
    assert "$20=0" in term.ask(b"$$\n")  # homing off forced soft limits off
    assert term.ask(b"$20=1\n", until="error") == ["error:10"]
    assert term.ask(b"$H\n", until="error") == ["error:5"]


def test_every_line_end_is_answered_so_crlf_gets_two_oks(sim, term):
    term.send(b"$X\n")
    term.read_until(lambda ls: "ok" in ls)
    term.send(b"G90\r\n")
    assert term.read_until(lambda ls: ls.count("ok") == 2) == ["ok", "ok"]


def test_jog_beyond_travel_is_error_15_and_moves_nothing(sim, term):
    home(term)
    before = sim.machine_position()
    assert term.ask(b"$J=G91 X10 F1000\n", until="error") == ["error:15"]  # X at -1, travel ends at 0
    assert sim.machine_position() == before
    assert term.ask(b"$J=G53 X-50 F60000\n") == ["ok"]
    assert sim.wait_until(lambda s: s.state == "Idle" and s.machine_position()[0] == -50.0)


def test_soft_limit_alarm_locks_until_reset_and_the_ok_comes_after_it(sim, term):
    home(term)
    term.send(b"G53 G0 X5\n")
    assert term.read_until(lambda ls: "[MSG:Reset to continue]" in ls) == [
        "ALARM:2",
        "[MSG:Reset to continue]",
    ]
    term.send(b"?")
    assert term.quiet_for(0.1) == []  # no status in the critical lock
    term.send(b"\x18")
    lines = term.read_until(lambda ls: "[MSG:'$H'|'$X' to unlock]" in ls)
    assert lines == ["ok", BANNER, "[MSG:'$H'|'$X' to unlock]"]
    assert term.ask(b"?", until="<")[0].startswith("<Alarm|MPos:-1.000,-1.000,-999.000")


def test_reset_sent_before_reset_to_continue_is_ignored(sim, term):
    home(term)
    with sim._lock:
        time.sleep(0.2)  # the firmware thread ends its select and waits for the lock, having read nothing
        term.send(b"\x18")  # the reset is on its way, unread, ...
        time.sleep(0.02)
        sim.trip_limit("pan")  # ... when the alarm fires: entering the lock clears it, as on Grbl
    lines = term.read_until(lambda ls: "[MSG:Reset to continue]" in ls)
    assert lines == ["ALARM:1", "[MSG:Reset to continue]"]
    term.send(b"?")
    assert term.quiet_for(0.1) == []  # no banner, and no status: still in the critical lock
    term.send(b"\x18")
    assert BANNER in term.read_until(lambda ls: BANNER in ls)


def test_no_status_while_homing_then_one_report(term):
    with GrblSimulator(fast=True, seek_mm_min=20000.0) as slow_home:
        t = Terminal(slow_home.path)
        t.send(b"$H\n")
        time.sleep(0.05)
        t.send(b"??")
        assert not any(line.startswith("<") for line in t.quiet_for(0.1))
        lines = t.read_until(lambda ls: "ok" in ls, timeout=5)
        assert lines[-2].startswith("<Home|MPos:-1.000,-1.000,-999.000|") and lines[-1] == "ok"
        assert [line for line in lines if line.startswith("<")] == [lines[-2]]  # one report for `??`
        t.port.close()


def test_reset_while_moving_is_alarm_3(sim, term):
    home(term)
    sim.settings.update({110: 600.0, 120: 50.0})
    assert term.ask(b"G53 G0 X-100\n") == ["ok"]
    time.sleep(0.1)
    term.send(b"\x18")
    lines = term.read_until(lambda ls: "[MSG:'$H'|'$X' to unlock]" in ls)
    assert lines == ["ALARM:3", BANNER, "[MSG:'$H'|'$X' to unlock]"]


def test_feed_hold_and_resume_on_the_wire(sim, term):
    home(term)
    sim.settings.update({110: 1200.0, 120: 100.0})
    assert term.ask(b"G53 G0 X-40\n") == ["ok"]
    time.sleep(0.2)
    term.send(b"!")
    assert sim.wait_until(lambda s: s.state == "Hold" and s.substate == 0)
    held = sim.machine_position()
    assert term.ask(b"?", until="<")[0].startswith("<Hold:0|")
    time.sleep(0.1)
    assert sim.machine_position() == held
    term.send(b"~")
    assert sim.wait_until(lambda s: s.state == "Idle", timeout=5)
    assert sim.machine_position()[0] == -40.0


def test_receive_buffer_overflow_loses_bytes_as_grbl_does(sim, term):
    term.send(b"G" * 300)
    assert sim.wait_until(lambda s: s.rx_overflows > 0)
    assert sim.rx_overflows == 300 - 127


def test_homing_direction_and_backlash_in_the_physical_pose():
    with GrblSimulator(fast=True, backlash={"tilt": 0.25}) as s:
        t = Terminal(s.path)
        home(t)
        assert s.machine_position() == (-1.0, -1.0, -999.0)  # zoom homes to its low end ($23=4)
        assert s.firmware_pose() == (179.0, 89.0, 0.0)
        assert t.ask(b"G53 G0 Y-80\n") == ["ok"]
        s.wait_until(lambda s: s.state == "Idle")
        assert t.ask(b"G53 G0 Y-70\n") == ["ok"]
        s.wait_until(lambda s: s.state == "Idle")
        assert s.firmware_pose()[1] == 20.0
        assert s.physical_pose()[1] == pytest.approx(19.75)
        t.port.close()


def test_sim_query_options_are_checked():
    with pytest.raises(MountConfigError, match="must be a number"):
        simulator_from_query({"rate": ["fast"]})
    with pytest.raises(MountConfigError, match=r"\$999 is not a Grbl 1.1 setting"):
        simulator_from_query({"s999": ["1"]})
    sim = simulator_from_query({"fast": ["1"], "s27": ["2"], "backlash_pan": ["0.5"], "delay": ["0.01"]})
    try:
        assert sim.settings[27] == 2.0 and sim.faults.reply_delay_s == 0.01
    finally:
        sim.close()
