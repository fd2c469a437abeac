"""Backing an axis off its far limit switch from another process than the one whose move tripped it
(issue: `move` then `eyevla-edge home`, or a daemon restarted by systemd), a process killed mid
back-off, and a restart loop: each ends homed, or refused with nothing sent, and no `$H` is ever sent
while a switch is pressed at an end the bridge cannot name (each such `$H` pulls the axis another
`$27` into the switch)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap

import pytest

from firmware_bridge import FirmwareAlarm, HomingError
from firmware_bridge.grbl.motion_journal import MAX_REFUSALS
from firmware_bridge.grbl.mount import GrblMount
from firmware_bridge.mock import GrblSimulator

FAST = dict(status_timeout_s=0.05, reply_timeout_s=1.0, poll_s=0.005)
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _pressed(sim: GrblSimulator) -> bool:
    return "X" in sim._status_line().split("Pn:")[-1] if "Pn:" in sim._status_line() else False


def _trip_far_switch(sim: GrblSimulator) -> float:
    """A first process homes and moves pan into its far switch (ALARM:1); returns where it stopped."""
    with GrblMount.open(sim.path, simulator=sim, **FAST) as first:
        first.home(timeout=5)
        with pytest.raises(FirmwareAlarm, match="ALARM:1"):
            first.move_to(pan=-168, timeout=5)  # the switch at -165 stops it first
    assert _pressed(sim)
    return sim.physical_pose()[0]


def _new_process_home(sim: GrblSimulator) -> list[str]:
    """A second GrblMount (a new process's view: no memory but the state directory) runs `home`;
    returns the lines it sent."""
    start = len(sim.lines_received)
    with GrblMount.open(sim.path, simulator=sim, **FAST) as second:
        try:
            second.home(timeout=10)
        finally:
            sent = sim.lines_received[start:]
    return sent


def test_a_new_process_backs_off_the_far_switch_the_old_one_tripped():
    with GrblSimulator(fast=True, switch_travel={"pan": 345}) as sim:
        tripped_at = _trip_far_switch(sim)
        start = len(sim.lines_received)
        with GrblMount.open(sim.path, simulator=sim, **FAST) as second:
            assert not any(second.homed.values())
            second.home(timeout=10)
            assert all(second.homed.values())
        sent = sim.lines_received[start:]
        jogs = [line for line in sent if line.startswith("$J=")]
        assert jogs and sent.index(jogs[0]) < sent.index("$H")  # backed off before any `$H`
        assert sent.count("$H") == 1 and sim.limit_trips == 1
        assert (sim.settings[20], sim.settings[21]) == (1.0, 1.0)
        assert tripped_at == pytest.approx(-165.0, abs=0.5)


def test_an_unknown_end_is_refused_in_a_new_process_with_nothing_sent():
    # powered up resting on the far switch: no motion of this bridge led there, no journal
    with GrblSimulator(fast=True, start={"pan": -360.0}) as sim:
        sent = []
        with pytest.raises(HomingError, match=r"cannot tell which end.*nothing was sent"):
            sent = _new_process_home(sim)
        assert not [line for line in sim.lines_received if line.startswith(("$H", "$X", "$J", "$2"))], sent


def test_a_restart_loop_stops_trying_and_never_pushes_further_in():
    with GrblSimulator(fast=True, switch_travel={"pan": 345}) as sim:
        _trip_far_switch(sim)
        sim.faults.stalled = {"pan"}  # the motor turns no more: each back-off fails
        low = sim.physical_pose()[0]
        for attempt in range(MAX_REFUSALS + 2):  # systemd's Restart= would go on for ever
            start = len(sim.lines_received)
            with pytest.raises(HomingError):
                _new_process_home(sim)
            sent = sim.lines_received[start:]
            assert "$H" not in sent, (attempt, sent)  # never a `$H` with the far switch pressed
            if attempt >= MAX_REFUSALS:
                assert not [x for x in sent if x.startswith(("$X", "$J", "$2"))], sent  # nothing at all
            assert sim.physical_pose()[0] >= low - 1e-6  # never further into the switch
        assert (sim.settings[20], sim.settings[21]) == (1.0, 1.0)


def test_a_process_killed_mid_back_off_leaves_nothing_the_next_cannot_finish(tmp_path):
    with GrblSimulator(fast=True, switch_travel={"pan": 345}) as sim:
        _trip_far_switch(sim)
        sim.settings[24] = 120.0  # a slow homing feed: the 3° back-off jog lasts 1.5 s, time to kill it
        script = textwrap.dedent(f"""
            from firmware_bridge.grbl.mount import GrblMount
            m = GrblMount.open({sim.path!r}, status_timeout_s=0.05, reply_timeout_s=1.0, poll_s=0.005)
            m.home(timeout=30)
        """)
        child = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, env=dict(os.environ))
        try:
            assert sim.wait_until(lambda s: s.state == "Jog", timeout=20), "the back-off never started"
            child.send_signal(signal.SIGKILL)
            child.wait(10)
        finally:
            if child.poll() is None:
                child.kill()
        assert sim.settings[21] == 0.0  # the dead process left hard limits off ($21 lives in EEPROM)
        sim.wait_until(lambda s: s.state != "Jog", timeout=10)
        sim.settings[24] = 600.0
        sent = _new_process_home(sim)
        assert (sim.settings[20], sim.settings[21]) == (1.0, 1.0)  # put back from the journal
        assert "$21=1" in sent and "$H" in sent
        assert sim.limit_trips == 1  # only the first, deliberate trip
