"""Idle is not homed (Grbl keeps no homed flag): homing state comes from the G92 marker this bridge
sets after its own homing, plus its record on disk (firmware_bridge.grbl.homing_proof).

Each way to an unreferenced Idle board leads to "not homed" and a refused move (nothing sent); a soft
reset, a power cycle, or another program's `$X` after one, between two connections, invalidate the
proof; a plain reconnect keeps it (no second homing), and so does a stop's own reset."""

from __future__ import annotations

import json

import pytest
from grbl_terminal import Terminal

from firmware_bridge import NotHomedError
from firmware_bridge.grbl.homing_proof import RECORD_NAME
from firmware_bridge.grbl.mount import GrblMount
from firmware_bridge.mock import GrblSimulator

FAST = dict(status_timeout_s=0.05, reply_timeout_s=1.0, poll_s=0.005)


def _open(sim: GrblSimulator, state_dir) -> GrblMount:
    return GrblMount.open(sim.path, state_dir=state_dir, **FAST)


def _homing_lines(sim: GrblSimulator) -> list[str]:
    return [line for line in sim.lines_received if line.startswith("$H")]


def _refuses_to_move(mount: GrblMount, sim: GrblSimulator) -> None:
    before = len(sim.lines_received)
    with pytest.raises(NotHomedError):
        mount.move_to(0, 0, 0, timeout=5)
    assert not [x for x in sim.lines_received[before:] if x.startswith(("G53", "G0", "G1", "$J"))]
    assert not any(mount.homed.values())


def _other_program(sim: GrblSimulator, data: bytes) -> None:
    """Another program on the port (the mount closed): sends `data` and reads the replies."""
    term = Terminal(sim.path)
    try:
        term.send(data)
        term.quiet_for(0.3)
    finally:
        term.port.close()


def test_idle_after_another_programs_unlock_is_not_homed(tmp_path):
    with GrblSimulator(fast=True) as sim:  # powers up in Alarm ($22=1, HOMING_INIT_LOCK)
        _other_program(sim, b"$X\n")
        assert sim.state == "Idle"
        with _open(sim, tmp_path) as mount:
            _refuses_to_move(mount, sim)


def test_idle_after_a_run_time_homing_enable_is_not_homed(tmp_path):
    with GrblSimulator(fast=True, settings={22: 0}) as sim:  # powered up with homing off: Idle
        _other_program(sim, b"$22=1\n")
        assert sim.state == "Idle" and sim.settings[22] == 1
        with _open(sim, tmp_path) as mount:
            _refuses_to_move(mount, sim)


def test_idle_on_a_build_without_homing_init_lock_is_not_homed(tmp_path):
    with GrblSimulator(fast=True, homing_init_lock=False) as sim:
        assert sim.state == "Idle"
        with _open(sim, tmp_path) as mount:
            _refuses_to_move(mount, sim)


def test_a_plain_reconnect_keeps_the_homing_without_a_second_cycle(tmp_path):
    with GrblSimulator(fast=True) as sim:
        with _open(sim, tmp_path) as mount:
            mount.home(timeout=5)
            mount.move_to(5, 5, 100, timeout=5)
        record = json.loads((tmp_path / RECORD_NAME).read_text())
        assert next(iter(record.values()))["axes"] == ["pan", "tilt", "zoom"]
        assert len(_homing_lines(sim)) == 1
        with _open(sim, tmp_path) as again:
            assert all(again.homed.values())
            again.move_to(0, 0, 0, timeout=5)  # moves without homing again
        assert len(_homing_lines(sim)) == 1


@pytest.mark.parametrize("between", ["soft reset", "power cycle", "power cycle and $X"])
def test_a_reset_or_power_cycle_between_two_runs_invalidates_the_proof(tmp_path, between):
    with GrblSimulator(fast=True) as sim:
        with _open(sim, tmp_path) as mount:
            mount.home(timeout=5)
        if between == "soft reset":
            _other_program(sim, b"\x18")  # Ctrl-X while idle: Grbl keeps a position, but G92 is cleared
            assert sim.state == "Idle"
        else:
            sim.power_cycle()
            if between == "power cycle and $X":
                _other_program(sim, b"$X\n")
                assert sim.state == "Idle"
        with _open(sim, tmp_path) as mount:
            _refuses_to_move(mount, sim)
            mount.home(timeout=5)  # and homing restores it
            assert all(mount.homed.values())


def test_a_missing_record_means_not_homed(tmp_path):
    with GrblSimulator(fast=True) as sim:
        with _open(sim, tmp_path) as mount:
            mount.home(timeout=5)
        (tmp_path / RECORD_NAME).unlink()
        with _open(sim, tmp_path) as mount:
            _refuses_to_move(mount, sim)


def test_a_stop_mid_move_keeps_the_proof_across_a_reconnect(tmp_path):
    with GrblSimulator(fast=True) as sim:
        with _open(sim, tmp_path) as mount:
            mount.home(timeout=5)
            mount.move_to(0, 0, 0, timeout=5)
            sim.settings.update({110: 600.0, 120: 50.0})  # slow pan, so the stop lands mid-move
            mount.move_to(pan=40, wait=False)
            assert sim.wait_until(lambda s: s.state == "Run", timeout=5)
            mount.stop()  # feed hold, then a soft reset: position kept, G92 cleared and set again
            assert all(mount.homed.values())
        with _open(sim, tmp_path) as again:
            assert all(again.homed.values())
        assert len(_homing_lines(sim)) == 1


def test_the_sim_url_models_a_build_without_the_init_lock(tmp_path):
    from firmware_bridge import open_mount

    with open_mount("sim://?fast=1&init_lock=0", state_dir=tmp_path, **FAST) as mount:
        assert mount.simulator.state == "Idle" and not any(mount.homed.values())
        _refuses_to_move(mount, mount.simulator)
