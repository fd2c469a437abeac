"""A process killed inside its `$H` (issue 32, the peer's "switchloop"): Grbl 1.1h answers no `?` during a
homing cycle, so the next process must wait for the cycle instead of resetting it, and after a cycle cut
short (ALARM:6) with an axis resting on its homing switch it must back that axis off towards its travel
and home, or say what it tried and what to do."""

from __future__ import annotations

import json
import logging
import os
import re
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from firmware_bridge import HomingError
from firmware_bridge.grbl.motion_journal import JOURNAL_NAME, MAX_REFUSALS
from firmware_bridge.grbl.mount import GrblMount
from firmware_bridge.mock import GrblSimulator

FAST = dict(status_timeout_s=0.05, reply_timeout_s=1.0, poll_s=0.005, connect_timeout_s=0.3)
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
TILT = 1


def _slow_homing_sim() -> GrblSimulator:
    """A board whose X+Y cycle lasts ~2 s: tilt finds its switch after 0.5 s and rests on it while pan
    seeks on (zoom, homed first, is 10 units from its switch)."""
    return GrblSimulator(fast=True, seek_mm_min=1200.0, start={"pan": -40.0, "tilt": -10.0, "zoom": -990.0})


def _kill_inside_homing(sim: GrblSimulator) -> None:
    """Another process runs `home` and is SIGKILLed while tilt rests on its switch and pan still seeks."""
    script = textwrap.dedent(f"""
        from firmware_bridge.grbl.mount import GrblMount
        m = GrblMount.open({sim.path!r}, status_timeout_s=0.05, reply_timeout_s=1.0, poll_s=0.005)
        m.home(timeout=60)
    """)
    child = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, env=dict(os.environ))
    try:
        inside = sim.wait_until(lambda s: s._homing is not None and s._switch(TILT) and not s._switch(0), 30)
        assert inside, "the child's cycle never got to tilt on its switch"
        child.send_signal(signal.SIGKILL)
        child.wait(10)
    finally:
        if child.poll() is None:
            child.kill()
    assert sim._homing is not None, "the cycle must outlive the process that sent it"


def _journal() -> Path:
    return Path(os.environ["STATE_DIRECTORY"]) / JOURNAL_NAME


def _end_homing_bound(bounds: float = 1.0) -> None:
    """As if the killed process's `$H` had been sent `bounds` times its bound ago (a cycle slower than
    its worst case): the next connect takes the silent board for a locked one and resets it."""
    data = json.loads(_journal().read_text()) if _journal().exists() else {}
    for entry in data.values():
        if entry.get("homing"):
            entry["homing"]["started"] -= bounds * entry["homing"]["bound_s"] + 0.5
    _journal().write_text(json.dumps(data))


def test_a_new_process_waits_for_the_killed_processs_homing_cycle_instead_of_resetting_it(caplog):
    caplog.set_level(logging.WARNING, logger="firmware_bridge")  # whatever an earlier setup_logging set
    with _slow_homing_sim() as sim:
        _kill_inside_homing(sim)
        start = len(sim.lines_received)
        with GrblMount.open(sim.path, simulator=sim, **FAST) as second:
            assert sim.homing_aborts == 0  # no reset inside the cycle: no ALARM:6
            assert sim.state == "Idle" and not sim._switch(TILT)
            notes = [note for note, _ in second.busy_waits]
            assert notes and "homing cycle a stopped process had started" in notes[0]
            assert "ended with `ok`" in notes[0]
            assert "Grbl answers no `?` inside `$H`" in caplog.text and "worst case" in caplog.text
            assert not any(second.homed.values())  # a cycle it did not run proves nothing
            second.home(timeout=30)
            assert all(second.homed.values())
        assert sim.lines_received[start:].count("$H") == 1 and sim.homing_aborts == 0


def test_the_wait_is_bounded_by_the_cycles_worst_case_from_the_boards_settings():
    with _slow_homing_sim() as sim:
        _kill_inside_homing(sim)
        homing = json.loads(_journal().read_text()).popitem()[1]["homing"]
        # the worst case of $H (zoom, then pan+tilt) by $25/$24/$27/$13x, with the deadline margin
        assert homing["axes"] == ["pan", "tilt", "zoom"] and homing["pins"] == ""
        assert homing["bound_s"] == pytest.approx(1.5 * _full_search_s(sim.settings) + 2.0, rel=0.05)
        assert "$25=1200" in homing["basis"]


def _full_search_s(s) -> float:
    # each cycle: a search of 1.5x the longest $13x and a pull-off at $25, a locate of 5x $27 at $24, a
    # pull-off at $25, and four debounces; the accelerations are near-instant in the fast mock
    per_cycle = []
    for travel in (s[132], max(s[130], s[131])):
        seek = 1.5 * travel / (s[25] / 60) + 2 * s[27] / (s[25] / 60)
        per_cycle.append(seek + 5 * s[27] / (s[24] / 60) + 4 * s[26] / 1000)
    return sum(per_cycle)


def test_after_the_bound_the_reset_cycle_leaves_tilt_on_its_homing_switch_and_home_backs_it_off():
    with _slow_homing_sim() as sim:
        _kill_inside_homing(sim)
        _end_homing_bound()
        with GrblMount.open(sim.path, simulator=sim, **FAST) as second:
            assert sim.homing_aborts == 1 and sim._switch(TILT) == 1  # ALARM:6, tilt on its + switch
            tilt_before = sim.machine_position()[TILT]
            start = len(sim.lines_received)
            second.home(timeout=30)
            assert all(second.homed.values())
        sent = sim.lines_received[start:]
        jogs = [line for line in sent if line.startswith("$J=") and "Y" in line]
        assert jogs and sent.index("$X") < sent.index(jogs[0]) < sent.index("$H"), sent
        target = float(re.search(r"Y(-?[\d.]+)", jogs[0]).group(1))
        assert target < tilt_before  # towards the travel: $23 leaves Y homing to machine 0 (+)
        assert sent.count("$H") == 1 and (sim.settings[20], sim.settings[21]) == (1.0, 1.0)


def test_an_axis_that_cannot_be_freed_is_refused_saying_what_was_tried_and_what_to_do():
    with _slow_homing_sim() as sim:
        _kill_inside_homing(sim)
        _end_homing_bound()
        messages = []
        for attempt in range(MAX_REFUSALS + 1):
            with GrblMount.open(sim.path, simulator=sim, **FAST) as mount:
                if attempt == 0:
                    assert sim._switch(TILT)
                    sim.faults.stalled = {"tilt"}  # the motor turns no more: the back-off cannot work
                start = len(sim.lines_received)
                with pytest.raises(HomingError) as err:
                    mount.home(timeout=30)
                messages.append(str(err.value))
                assert "$H" not in sim.lines_received[start:]
        assert "still on its limit switch" in messages[0]
        last = messages[-1]
        assert f"last {MAX_REFUSALS} homing attempts could not free it" in last
        assert "jogging tilt -3 off its homing switch with $20/$21 off" in last  # what was tried
        assert "move tilt towards -Y, away from its homing switch" in last and "$J=G91 Y-3" in last
        assert "then home again" in last
        assert (sim.settings[20], sim.settings[21]) == (1.0, 1.0)


def test_a_homing_record_too_old_to_be_that_cycle_names_no_end():
    # a record left long ago (a killed `$H`, then a power cycle) says nothing of the cycle a reset cut
    # short now: the pressed tilt's end is unknown, and home refuses with nothing sent
    with _slow_homing_sim() as sim:
        _kill_inside_homing(sim)
        _end_homing_bound(bounds=10.0)
        with GrblMount.open(sim.path, simulator=sim, **FAST) as second:
            assert sim.homing_aborts == 1 and sim._switch(TILT)
            start = len(sim.lines_received)
            with pytest.raises(HomingError, match="cannot tell which end"):
                second.home(timeout=30)
        assert not [x for x in sim.lines_received[start:] if x.startswith(("$H", "$X", "$J", "$2"))]
