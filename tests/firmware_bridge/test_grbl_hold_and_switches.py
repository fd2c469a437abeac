"""Issue 11 §1-§2 on the mock with real Grbl 1.1h behaviour: a stop never leaves a feed hold or a
queued move behind, connecting clears a hold another program left, and homing backs an axis off
the far limit switch it rests on (the one narrow `$X`, with `$20`/`$21` restored even on failure)."""

from __future__ import annotations

import logging
import time

import pytest

from firmware_bridge import FirmwareAlarm, HomingError, MountState, open_mount
from firmware_bridge.grbl.mount import GrblMount
from firmware_bridge.mock import GrblSimulator

FAST = dict(status_timeout_s=0.05, reply_timeout_s=1.0, poll_s=0.005)
SLOW = {110: 1800.0, 111: 1800.0, 120: 100.0, 121: 100.0}  # 30 deg/s: a test can act mid-move
SHORT_PAN = "sim://?fast=1&switch_travel_pan=345"  # pan's min switch at -165, inside the soft limits


def spy_writes(mount: GrblMount) -> list[bytes]:
    """Every chunk the client writes from now on (the real link still sends it)."""
    sent: list[bytes] = []
    write = mount._link.write

    def record(data: bytes) -> None:
        sent.append(bytes(data))
        write(data)

    mount._link.write = record
    return sent


def motion_bytes(sent: list[bytes]) -> list[bytes]:
    return [b for b in sent if b in (b"!", b"~", b"\x18", b"\x85")]


def settled(sim: GrblSimulator) -> bool:
    """Idle or Alarm, nothing queued: a later `~` would start nothing."""
    return sim.state in ("Idle", "Alarm") and sim._block is None and not sim._planner


@pytest.fixture
def homed():
    with open_mount("sim://?fast=1", **FAST) as m:
        m.home(timeout=5)
        yield m


def test_stop_on_an_idle_mount_sends_nothing_and_the_next_move_runs(homed):
    sent = spy_writes(homed)
    homed.stop()
    homed.stop()
    assert motion_bytes(sent) == []  # a `!` here would put real Grbl in Hold:0 until a `~`
    assert homed.status().detail == "Idle"
    assert homed.move_to(pan=10, timeout=5).pose.pan_deg == 10.0


def test_stop_mid_move_then_stop_again_leaves_idle_with_no_queued_move(homed):
    homed.simulator.settings.update(SLOW)
    homed.move_to(pan=-40, wait=False)
    time.sleep(0.3)
    homed.stop()
    homed.stop()  # what the daemon's failure path does after a /v1/stop
    status = homed.status()
    assert status.detail == "Idle" and status.all_homed
    assert settled(homed.simulator)
    stopped_at = status.pose.pan_deg
    assert -40 < stopped_at < 0
    homed._write(b"~")  # a cycle start must find nothing to resume
    time.sleep(0.1)
    assert homed.position().pan_deg == stopped_at
    assert homed.move_by(pan=1, timeout=5).pose.pan_deg == pytest.approx(stopped_at + 1)


def test_a_stop_waits_for_a_slow_deceleration_instead_of_resetting_in_motion(homed):
    """An axis that needs longer than the reply timeout to decelerate (here 2 s at 20 deg/s and
    10 deg/s^2, against reply_timeout_s = 1) must still come to a hold before the reset, so the
    position and the homing survive the stop."""
    homed.write_setting(110, 1200.0)
    homed.write_setting(120, 10.0)
    homed.move_to(pan=-150, wait=False)
    assert homed.simulator.wait_until(lambda s: s._speed > 15.0, timeout=5)  # near full rate
    homed.stop()
    status = homed.status()
    assert status.detail == "Idle" and status.all_homed  # no ALARM:3 on the way
    assert settled(homed.simulator)


def test_connect_clears_a_hold_another_program_left_and_keeps_the_position(caplog):
    caplog.set_level(logging.WARNING, logger="firmware_bridge")
    with GrblSimulator(fast=True) as sim:
        first = GrblMount.open(sim.path, simulator=sim, **FAST)
        first.home(timeout=5)
        sim.settings.update(SLOW)
        first.move_to(pan=-40, wait=False)
        time.sleep(0.3)
        first.hold()  # then the program goes away, the hold and the rest of the move queued
        assert sim.wait_until(lambda s: s.state == "Hold" and s.substate == 0, timeout=3)
        first._target = None
        first.close()
        held_at = sim.machine_position()
        caplog.clear()
        second = GrblMount.open(sim.path, simulator=sim, **FAST)  # `$I` would wait forever in a hold
        try:
            assert second.firmware == "Grbl 1.1h"
            # the banner after our own reset of the hold is not a board that just booted
            assert "has just booted" not in caplog.text
            assert sim.state == "Idle" and settled(sim)
            assert sim.machine_position() == held_at  # a reset in a completed hold keeps it
            second._write(b"~")
            time.sleep(0.1)
            assert sim.machine_position() == held_at  # the rest of the move is gone
        finally:
            second.close()


def test_home_after_a_move_tripped_the_far_switch_backs_off_and_homes(caplog):
    caplog.set_level(logging.WARNING, logger="firmware_bridge")  # whatever an earlier test set
    with open_mount(SHORT_PAN, **FAST) as mount:
        mount.home(timeout=5)
        with pytest.raises(FirmwareAlarm, match="ALARM:1"):
            mount.move_to(pan=-168, timeout=5)  # the switch at -165 stops it first
        assert "X" in mount.simulator._status_line().split("Pn:")[-1]
        sim = mount.simulator
        sim.lines_received.clear()
        mount.home(timeout=10)
        assert mount.status().state is MountState.IDLE and mount.status().all_homed
        assert sim.lines_received.count("$X") == 1
        assert [line for line in sim.lines_received if line.startswith(("$20", "$21"))] == [
            "$20=0", "$21=0", "$21=1", "$20=1"]  # fmt: skip
        assert (sim.settings[20], sim.settings[21]) == (1.0, 1.0)
        assert "setting $21=0 temporarily" in caplog.text and "restored $21=1" in caplog.text


def test_probe_then_home_works_with_the_axis_left_on_its_far_switch():
    with open_mount(SHORT_PAN, **FAST) as mount:
        mount.home(timeout=5)
        tripped = mount.probe_travel_end("pan", -1, approach_feed=600, timeout=30)
        assert tripped == pytest.approx(-165.0, abs=0.2)
        assert mount.status().all_homed  # the probe's own re-homing backed off the switch first
        mount.home(timeout=10)
        assert mount.move_to(pan=-160, timeout=5).pose.pan_deg == -160.0


def test_a_switch_at_an_unknown_end_is_refused_without_unlocking():
    # the board powers up with pan resting on its far switch: its position count says 0
    with GrblSimulator(fast=True, start={"pan": -360.0}) as sim, \
            GrblMount.open(sim.path, simulator=sim, **FAST) as mount:
        with pytest.raises(HomingError, match=r"cannot tell which end.*by hand") as err:
            mount.home(timeout=5)
        assert err.value.code == 8
        assert "$X" not in sim.lines_received
        assert (sim.settings[20], sim.settings[21]) == (1.0, 1.0)


def test_settings_are_restored_when_backing_off_fails():
    with GrblSimulator(fast=True, switch_travel={"pan": 345}) as sim:
        with GrblMount.open(sim.path, simulator=sim, **FAST) as mount:
            mount.home(timeout=5)
            with pytest.raises(FirmwareAlarm):
                mount.move_to(pan=-168, timeout=5)
            sim.faults.stalled = {"pan"}  # the motor turns no more: the switch stays pressed
            with pytest.raises(HomingError, match="still on its limit switch"):
                mount.home(timeout=10)
            assert (sim.settings[20], sim.settings[21]) == (1.0, 1.0)
            assert sim.lines_received[-2:] == ["$21=1", "$20=1"]  # no re-lock `$H`: it would push pan in
            assert not any(mount.homed.values())
        # Idle after the `$X`, but a later client does not take it for homed (no homing marker)
        with GrblMount.open(sim.path, simulator=sim, **FAST) as later:
            assert sim.state == "Idle" and not any(later.homed.values())
