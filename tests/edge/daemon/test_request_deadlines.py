"""A request's deadline covers the motion the firmware says it needs: a move longer than what is left
of the default deadline runs to its end (the deadline grows, as homing's does), and a request whose
own deadline_s cannot cover it is refused before any byte moves the mount (422 with the estimate)."""

from __future__ import annotations

import time

import pytest
from test_daemon_sequences import SLOW, Daemon

from firmware_bridge.mock import GrblSimulator


@pytest.fixture
def slow_daemon():
    """deadline_s 2 s, no move_timeout_s floor, 20 deg/s pan: a 100° move needs ~5.5 s."""
    with GrblSimulator(fast=True, settings=SLOW) as sim:  # read by the mount's estimates at connect
        d = Daemon(sim, deadline_s=2.0, move_timeout_s=None)
        try:
            yield d
        finally:
            d.stop()


def test_a_move_longer_than_the_default_deadline_completes(slow_daemon):
    status, _ = slow_daemon.post("/v1/move", {"pan_deg": 0, "tilt_deg": 0})
    assert status == 200
    t0 = time.monotonic()
    status, answer = slow_daemon.post("/v1/move", {"pan_deg": 100})
    took = time.monotonic() - t0
    assert status == 200, answer
    assert answer["pose"]["pan_deg"] == pytest.approx(100, abs=0.01)
    assert took > 2.0  # it ran past deadline_s, and was not cut there
    assert slow_daemon.sim.state == "Idle"


def test_an_explicit_deadline_too_short_is_refused_before_anything_moves(slow_daemon):
    status, _ = slow_daemon.post("/v1/move", {"pan_deg": 0, "tilt_deg": 0})
    assert status == 200
    sent = len(slow_daemon.sim.lines_received)
    status, err = slow_daemon.post("/v1/move", {"pan_deg": 100, "deadline_s": 1.5})
    assert status == 422 and err["error"] == "deadline_too_short", err
    assert "nothing was moved" in err["message"] and "deadline_s of at least" in err["fix"]
    assert not [x for x in slow_daemon.sim.lines_received[sent:] if x.startswith("G53")]
    assert slow_daemon.sim.firmware_pose()[0] == pytest.approx(0, abs=0.01)
    # one long enough runs
    status, answer = slow_daemon.post("/v1/move", {"pan_deg": 100, "deadline_s": 15})
    assert status == 200 and answer["pose"]["pan_deg"] == pytest.approx(100, abs=0.01)


def test_the_park_on_shutdown_asks_systemd_for_its_derived_time(tmp_path):
    """SIGTERM far from home_pose: the park may outlast TimeoutStopSec, so the daemon sends
    EXTEND_TIMEOUT_USEC covering the park's derived deadline before it moves (issue: a 104 s park
    was SIGKILLed at 60 s)."""
    from test_daemon_e2e import Notifications

    from edge.daemon.sdnotify import Notifier

    notes = Notifications(tmp_path / "notify.sock")
    try:
        with GrblSimulator(fast=True, settings=SLOW) as sim:
            d = Daemon(sim, deadline_s=2.0, move_timeout_s=None)
            try:
                status, _ = d.post("/v1/move", {"pan_deg": 100, "tilt_deg": 0})
                assert status == 200
                need_s = float(d.svc._floored(d.svc._mount.move_deadline(
                    d.svc._mount.limits.clamp(d.svc._mount.home_pose), d.svc._mount.position())))
                d.svc.notifier = Notifier(socket_path=notes.path)
                d.server.stop()
                d.svc.shutdown()
            finally:
                d.svc.shutdown()
            assert sim.firmware_pose()[0] == pytest.approx(0, abs=0.01)  # parked
        extends = [int(m["EXTEND_TIMEOUT_USEC"]) for m in notes.messages if "EXTEND_TIMEOUT_USEC" in m]
        assert extends and max(extends) >= need_s * 1e6 > 4e6, (extends, need_s)
        order = [k for m in notes.messages for k in m if k in ("STOPPING", "EXTEND_TIMEOUT_USEC")]
        assert order[0] == "STOPPING" and "EXTEND_TIMEOUT_USEC" in order[1:]
    finally:
        notes.close()
