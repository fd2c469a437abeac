"""Issue 11 §1: the daemon survives any sequence of failed requests, stops, resets and SIGTERMs on the
mock with real Grbl 1.1h behaviour (`!` on an idle machine is Hold:0 until `~`), with the firmware
left Idle or Alarm, never in a hold with a queued move. The service and its HTTP API run in-process
on a GrblMount over the simulator's pty (the test owns the simulator so it can act like another
program on the port)."""

from __future__ import annotations

import json
import os
import random
import threading
import time

import numpy as np
import pytest

from edge.daemon.api import ApiClient, ApiServer
from edge.daemon.config import EdgeConfig
from edge.daemon.service import Service
from firmware_bridge.grbl.mount import GrblMount
from firmware_bridge.mock import GrblSimulator

FAST = dict(status_timeout_s=0.05, reply_timeout_s=1.0, poll_s=0.005)
SLOW = {110: 1200.0, 111: 1200.0, 120: 100.0, 121: 100.0}  # 20 deg/s: a move lasts long enough to stop


def settled(sim: GrblSimulator) -> bool:
    return sim.state in ("Idle", "Alarm") and sim._block is None and not sim._planner


class Daemon:
    """A Service + ApiServer on `sim`; `restart()` is a new `run` on the same board."""

    def __init__(self, sim: GrblSimulator, **config):
        self.sim = sim
        self.config = EdgeConfig(**{**dict(port=sim.path, listen="127.0.0.1:0", settle_ms=0, deadline_s=10,
                                           move_timeout_s=5, park=True), **config})
        self.restart()

    def restart(self) -> None:
        self.svc = Service(self.config, lambda: GrblMount.open(self.sim.path, simulator=self.sim, **FAST),
                           lambda: np.zeros((8, 8, 3), np.uint8), runtime=None)
        self.svc.start(home="auto", warm=False)
        self.server = ApiServer(self.svc, self.config)
        self.server.start()
        self.client = ApiClient(self.server.address, timeout_s=20)

    def post(self, path: str, body: dict | None = None) -> tuple[int, dict]:
        status, _, raw = self.client.request("POST", path, body=body or {})
        return status, json.loads(raw)

    def stop(self) -> None:
        self.server.stop()
        self.svc.shutdown()


@pytest.fixture
def daemon():
    with GrblSimulator(fast=True) as sim:
        d = Daemon(sim)
        try:
            yield d
        finally:
            d.stop()


def move_in_thread(d: Daemon, out: dict, **body) -> threading.Thread:
    def go():
        out["answer"] = d.post("/v1/move", body)
    t = threading.Thread(target=go)
    t.start()
    assert d.sim.wait_until(lambda s: s.state == "Run", timeout=5), "the move never started"
    return t


def test_a_refused_move_leaves_no_hold_and_the_next_move_runs(daemon):
    status, err = daemon.post("/v1/move", {"pan_deg": 400})
    assert status == 422 and err["error"] == "limits"
    assert daemon.sim.state == "Idle"  # no `!` went out: real Grbl would sit in Hold:0
    status, got = daemon.post("/v1/move", {"pan_deg": -150})
    assert status == 200 and got["pose"]["pan_deg"] == -150.0


def test_stop_mid_move_then_status_and_the_next_move(daemon):
    daemon.sim.settings.update(SLOW)
    out: dict = {}
    t = move_in_thread(daemon, out, pan_deg=60)
    time.sleep(0.2)
    assert daemon.post("/v1/stop")[0] == 200
    t.join(10)
    status, err = out["answer"]
    assert status == 409 and err["error"] == "stopped"
    mount = daemon.client.call("GET", "/v1/status")["mount"]
    assert mount["detail"] == "Idle" and all(mount["homed"].values())
    assert 0 < mount["pose"]["pan_deg"] < 60  # position kept
    assert settled(daemon.sim)
    assert daemon.post("/v1/move", {"pan_deg": 0})[0] == 200


def test_a_reset_from_another_program_then_home(daemon):
    fd = os.open(daemon.sim.path, os.O_WRONLY | os.O_NOCTTY)
    try:
        os.write(fd, b"\x18")  # Ctrl-X from another program while idle
    finally:
        os.close(fd)
    deadline = time.monotonic() + 5
    while True:  # the daemon un-homes once it reads the unasked banner
        status, err = daemon.post("/v1/move", {"pan_deg": 5})
        if status != 200 or time.monotonic() > deadline:
            break
    assert status == 409 and err["error"] == "not_homed"
    assert daemon.sim.state == "Idle"  # the 409 sent no feed hold
    assert daemon.post("/v1/home")[0] == 200
    assert daemon.post("/v1/move", {"pan_deg": 5})[0] == 200


def test_sigterm_mid_move_parks_and_the_next_run_works(daemon):
    daemon.sim.settings.update(SLOW)
    assert daemon.post("/v1/move", {"pan_deg": 20})[0] == 200
    out: dict = {}
    t = move_in_thread(daemon, out, pan_deg=-40)
    daemon.stop()  # what SIGTERM does: abort, stop, park at home_pose, close
    t.join(10)
    assert out["answer"][0] in (409, 503)
    assert settled(daemon.sim) and daemon.sim.state == "Idle"
    assert daemon.sim.firmware_pose()[:2] == pytest.approx((0.0, 0.0), abs=0.01)  # parked
    daemon.restart()
    assert daemon.client.call("GET", "/v1/status")["mount"]["detail"] == "Idle"
    assert daemon.post("/v1/home")[0] == 200
    assert daemon.post("/v1/move", {"pan_deg": 3})[0] == 200


def test_any_sequence_of_failures_stops_and_resets_leaves_idle_or_alarm(daemon):
    rng = random.Random(11)
    fast = {n: daemon.sim.settings[n] for n in SLOW}
    steps = ["refused", "move", "stop_mid_move", "stop_idle", "reset", "home"]
    for _ in range(16):
        step = rng.choice(steps)
        if step == "refused":
            daemon.post("/v1/move", {"tilt_deg": 500})
        elif step == "move":  # also the 409 when a reset has un-homed the mount
            daemon.post("/v1/move", {"pan_deg": rng.uniform(-20, 20)})
        elif step == "stop_mid_move" and all(daemon.svc.mount.homed.values()):
            daemon.sim.settings.update(SLOW)
            out: dict = {}
            pan = daemon.svc.mount.position().pan_deg
            t = move_in_thread(daemon, out, pan_deg=-30 if pan > 0 else 30)
            daemon.post("/v1/stop")
            t.join(10)
            daemon.sim.settings.update(fast)
        elif step == "stop_idle":
            daemon.post("/v1/stop")
        elif step == "reset":  # Ctrl-X from another program
            daemon.svc.mount._write(b"\x18")
            time.sleep(0.05)
        elif step == "home":
            daemon.post("/v1/home")
        assert daemon.sim.wait_until(settled, timeout=2), f"after {step}: {daemon.sim.state}"
    assert daemon.post("/v1/home")[0] == 200
    assert daemon.post("/v1/move", {"pan_deg": 1})[0] == 200
