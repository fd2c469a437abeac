"""The mock against what the real Grbl 1.1h firmware was seen doing (issue 11, section 4).

Each test pins one behaviour of the real firmware that the mock used to get wrong; the expected
lines and delays come from the same tables the mock uses (`grbl.protocol`, `mock.grbl_model`).
"""

from __future__ import annotations

import time

import pytest
from grbl_terminal import Terminal

from firmware_bridge.grbl.protocol import (
    LINE_BUFFER_SIZE,
    MSG_CHECK_LIMITS,
    MSG_RESET_TO_CONTINUE,
    MSG_UNLOCK,
    line_overflows,
    strip_line,
)
from firmware_bridge.mock import BANNER, GrblSimulator
from firmware_bridge.mock.grbl_model import BANNER_DELAY_S, FAST_EVENT_SCALE, RESET_TO_CONTINUE_DELAY_S


def home(term: Terminal) -> None:
    assert term.ask(b"$H\n")[-1] == "ok"


def idle(sim: GrblSimulator) -> bool:
    return sim.wait_until(lambda s: s.state == "Idle" and not s._planner and s._block is None, timeout=5)


# ---- 1. a feed hold on an idle machine ----------------------------------------------------------
def test_feed_hold_while_idle_holds_and_answers_no_line_until_cycle_start(sim, term):
    home(term)
    # `!?` in one pass: the report shows the state from before the hold, as on the firmware
    assert term.ask(b"!?", until="<")[0].startswith("<Idle|")
    assert term.ask(b"?", until="<")[0].startswith("<Hold:0|")
    term.send(b"G53 G0 X-20\nG90\n")
    assert term.quiet_for(0.3) == []  # no ok, no motion: the main loop is suspended
    assert sim.machine_position()[0] == -1.0
    assert term.ask(b"?", until="<")[0].startswith("<Hold:0|")
    term.send(b"~")  # the queued line runs now: the resume starts the move sent during the hold
    assert term.read_until(lambda ls: ls.count("ok") == 2)[0] == "ok"
    assert idle(sim) and sim.machine_position()[0] == -20.0


def test_reset_clears_a_hold_on_an_idle_machine_without_an_alarm(sim, term):
    home(term)
    term.send(b"!")
    assert sim.wait_until(lambda s: s.state == "Hold" and s.substate == 0)
    term.send(b"G53 G0 X-20\n")
    lines = term.ask(b"\x18", until=BANNER)
    assert not any(line.startswith("ALARM") for line in lines)  # nothing was moving
    assert term.ask(b"?", until="<")[0].startswith("<Idle|MPos:-1.000,")
    assert term.quiet_for(0.2) == [] and sim.machine_position()[0] == -1.0  # the queued line is gone


# ---- 2. limit switches: one shared pin per axis, edge-triggered hard limits ----------------------
def trip_far_switch(sim: GrblSimulator, term: Terminal) -> None:
    """Home, then jog pan into its far (min) switch with soft limits off: ALARM:1, reset."""
    home(term)
    assert term.ask(b"$20=0\n") == ["ok"]
    assert term.ask(b"$J=G53 X-365 F60000\n") == ["ok"]
    assert term.read_until(lambda ls: MSG_RESET_TO_CONTINUE in ls) == ["ALARM:1", MSG_RESET_TO_CONTINUE]
    assert sim.machine_position()[0] == pytest.approx(-360.0)  # stopped at the switch
    term.send(b"\x18")  # the pin is still engaged:
    assert term.read_until(lambda ls: MSG_UNLOCK in ls) == [BANNER, MSG_CHECK_LIMITS, MSG_UNLOCK]


def test_reset_with_a_limit_pin_engaged_says_check_limits_only_with_hard_limits(sim, term):
    trip_far_switch(sim, term)
    assert "|Pn:X" in term.ask(b"?", until="<")[0]
    assert term.ask(b"$21=0\n") == ["ok"]
    term.send(b"\x18")
    assert term.read_until(lambda ls: MSG_UNLOCK in ls) == [BANNER, MSG_UNLOCK]  # Alarm stays, no check


def test_homing_on_the_far_switch_fails_after_the_pull_off_with_alarm_8(sim, term):
    trip_far_switch(sim, term)
    term.send(b"$H\n")
    lines = term.read_until(lambda ls: MSG_UNLOCK in ls)
    assert lines == ["ALARM:8", "ok", BANNER, MSG_CHECK_LIMITS, MSG_UNLOCK]
    assert term.ask(b"?", until="<")[0].startswith("<Alarm|")


def test_jogging_off_a_switch_with_hard_limits_on_raises_alarm_1_when_it_opens(sim, term):
    trip_far_switch(sim, term)
    assert term.ask(b"$X\n") == ["[MSG:Caution: Unlocked]", "ok"]  # position kept
    assert term.ask(b"?", until="<")[0].startswith("<Idle|MPos:-360.000,")
    term.send(b"$J=G91 X5 F1000\n")
    lines = term.read_until(lambda ls: MSG_RESET_TO_CONTINUE in ls)
    assert lines == ["ok", "ALARM:1", MSG_RESET_TO_CONTINUE]
    assert sim.machine_position()[0] < -359.0  # it fired as the switch opened


def test_recovery_off_a_switch_unlock_limits_off_jog_restore_home(sim, term):
    trip_far_switch(sim, term)
    for line in (b"$X\n", b"$21=0\n", b"$J=G91 X5 F1000\n"):
        assert term.ask(line)[-1] == "ok"
    assert idle(sim) and sim.machine_position()[0] == pytest.approx(-355.0)
    assert "Pn:" not in term.ask(b"?", until="<")[0]
    for line in (b"$21=1\n", b"$20=1\n"):
        assert term.ask(line) == ["ok"]
    home(term)
    assert sim.machine_position() == (-1.0, -1.0, -999.0) and sim.state == "Idle"


# ---- 3. status during homing ------------------------------------------------------------------
def test_status_asked_during_homing_answers_home_before_the_ok():
    with GrblSimulator(fast=True, seek_mm_min=20000.0) as s:
        t = Terminal(s.path)
        t.send(b"$H\n")
        assert s.wait_until(lambda s: s.state == "Home")
        t.send(b"?")
        lines = t.read_until(lambda ls: "ok" in ls, timeout=5)
        reports = [line for line in lines if line.startswith("<")]
        assert len(reports) == 1 and reports[0].startswith("<Home|MPos:-1.000,-1.000,-999.000|")
        assert lines[-2:] == [reports[0], "ok"]
        assert t.ask(b"?", until="<")[0].startswith("<Idle|")
        t.port.close()


def test_a_reset_inside_homing_leaves_the_axis_that_found_its_switch_resting_on_it():
    # the peer (issue 32's switchloop): silent through `$H`, then ALARM:6 with Y at 90.004, pins -Y-
    start = {"pan": -40.0, "tilt": -10.0, "zoom": -990.0}
    with GrblSimulator(fast=True, seek_mm_min=1200.0, start=start) as s:
        t = Terminal(s.path)
        t.send(b"$H\n")
        assert s.wait_until(lambda s: s._homing is not None and s._switch(1) and not s._switch(0), 10)
        t.send(b"?")
        assert not [line for line in t.quiet_for(0.3) if line.startswith("<")]  # no report inside `$H`
        t.send(b"\x18")
        lines = t.read_until(lambda ls: MSG_UNLOCK in ls, timeout=5)
        assert lines[:2] == ["ALARM:6", "ok"] and MSG_CHECK_LIMITS in lines  # $21=1, a pin pressed
        report = t.ask(b"?", until="<")[0]
        assert report.startswith("<Alarm|") and "Pn:Y" in report and s.homing_aborts == 1
        t.port.close()

# ---- 4. alarm timing ------------------------------------------------------------------------
def test_reset_to_continue_comes_later_and_a_reset_before_it_is_ignored():
    delay = RESET_TO_CONTINUE_DELAY_S[1]
    with GrblSimulator(fast=True, event_scale=1.0) as s:
        t = Terminal(s.path)
        home(t)
        assert t.ask(b"$20=0\n") == ["ok"]
        t.send(b"$J=G53 X-365 F60000\n")
        assert t.read_until(lambda ls: "ALARM:1" in ls)[-1] == "ALARM:1"
        raised = time.monotonic()
        t.send(b"\x18?")  # inside the window: both ignored
        assert t.read_until(lambda ls: MSG_RESET_TO_CONTINUE in ls) == [MSG_RESET_TO_CONTINUE]
        assert time.monotonic() - raised >= 0.8 * delay
        assert t.quiet_for(0.1) == [] and s.state == "Alarm"  # the early reset did nothing
        t.send(b"\x18")
        assert t.read_until(lambda ls: MSG_UNLOCK in ls)[0] == BANNER
        t.port.close()


def test_banner_after_a_reset_that_raised_alarm_3_comes_later_and_input_meanwhile_is_lost():
    delay = BANNER_DELAY_S[3]
    with GrblSimulator(fast=True, event_scale=1.0, rate_mm_min=600.0, accel_mm_s2=50.0) as s:
        t = Terminal(s.path)
        home(t)
        assert t.ask(b"G53 G0 X-100\n") == ["ok"]
        assert s.wait_until(lambda s: s.state == "Run")
        t.send(b"\x18")
        assert t.read_until(lambda ls: "ALARM:3" in ls)[-1] == "ALARM:3"
        raised = time.monotonic()
        t.send(b"?G90\n")  # sent while it restarts: lost
        assert t.read_until(lambda ls: MSG_UNLOCK in ls) == [BANNER, MSG_UNLOCK]
        assert time.monotonic() - raised >= 0.8 * delay
        assert t.quiet_for(0.1) == []  # no status and no ok for what came in meanwhile
        t.port.close()


def test_fast_mode_keeps_the_alarm_order_with_short_delays(sim, term):
    assert sim.event_scale == FAST_EVENT_SCALE < 1.0
    home(term)
    term.send(b"G53 G0 X5\n")  # beyond the travel: ALARM:2
    assert term.read_until(lambda ls: MSG_RESET_TO_CONTINUE in ls) == ["ALARM:2", MSG_RESET_TO_CONTINUE]


# ---- 5. what a line may hold ------------------------------------------------------------------
def test_line_length_counts_the_stripped_line_against_the_80_char_buffer(sim, term):
    home(term)
    long_raw = b"G53 G0 X-10 (" + b"a comment " * 8 + b")   ; and a trailing one\n"
    assert len(long_raw) > LINE_BUFFER_SIZE
    assert term.ask(long_raw) == ["ok"]  # 11 characters are stored
    assert idle(sim) and sim.machine_position()[0] == -10.0
    fits = "G53G0X-20." + "0" * (LINE_BUFFER_SIZE - 1 - len("G53G0X-20."))  # 79 stored
    assert len(strip_line(fits)) == LINE_BUFFER_SIZE - 1 and not line_overflows(fits)
    assert term.ask(fits.encode() + b"\n") == ["ok"]
    assert term.ask(fits.encode() + b"0\n", until="error") == ["error:11"]  # 80 stored
    assert idle(sim) and sim.machine_position()[0] == -20.0


@pytest.mark.parametrize(
    ("line", "reply"),
    [
        (b"G90 G90\n", "error:21"),  # one modal group twice, even the same word
        (b"G90 G91 G53 G0 X-5\n", "error:21"),
        (b"G53 G53 G0 X-5\n", "error:21"),
        (b"G0 G1 X-5 F100\n", "error:21"),
        (b"M5 M5\n", "error:21"),
        (b"$J=G91 G91 X1 F100\n", "error:21"),
        (b"G53 G1 X-5 F100 F200\n", "error:25"),  # a value word twice
        (b"G90 G21 G94 G17 G54 M5 M9\n", "ok"),  # one word from each of seven groups
    ],
)
def test_repeated_words_in_one_block(sim, term, line, reply):
    home(term)
    assert term.ask(line, until=reply) == [reply]
    assert idle(sim) and sim.machine_position() == (-1.0, -1.0, -999.0)


# ---- 6. the mock's own jog-cancel race ----------------------------------------------------------
def test_a_jog_cancel_that_arrives_as_the_jog_ends_leaves_the_next_move_alone():
    """Driven by hand (`step`), the cancel lands on each tick of the jog in turn, its last included:
    every time, the next G0 must still run to its target."""
    ticks = 0
    for cancel_at in range(200):
        s = GrblSimulator(fast=True, settings={22: 0})  # no homing: Idle at power-up, at 0
        try:
            s.step(b"$J=G53 X-20 F60000\n")
            for _ in range(cancel_at):
                s.step()
            s.step(b"\x85")
            for _ in range(50):
                s.step()
            assert s.state == "Idle" and s.machine_position()[0] > -20.0 - 1e-9
            jog_done = s.machine_position()[0] == -20.0
            s.step(b"G53 G0 X-30\n")
            for _ in range(200):
                s.step()
            assert (s.state, s.machine_position()[0]) == ("Idle", -30.0), f"cancel at tick {cancel_at}"
        finally:
            s.close()
        if jog_done:  # the cancel came after the jog's end: every tick has been tried
            ticks = cancel_at
            break
    assert ticks > 2
