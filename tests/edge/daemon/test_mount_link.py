"""Issue 32 on the mock, daemon side: an idle daemon notices a pulled cable (/healthz 503, a mount_lost
event), reconnects by itself when the board is back on the same path (homing again only after a power
cycle, keeping the proof otherwise), and answers /healthz 503 "homing" during start-up homing."""

from __future__ import annotations

import json
import os
import socket
import threading
import time

import numpy as np
import pytest

from edge.daemon.api import ApiClient, ApiServer
from edge.daemon.config import EdgeConfig, load_config
from edge.daemon.service import Service
from firmware_bridge.grbl.mount import GrblMount
from firmware_bridge.mock import GrblSimulator

FAST = dict(status_timeout_s=0.05, reply_timeout_s=1.0, poll_s=0.005)


class Daemon:
    """A Service + ApiServer on the board behind `link`, opened by that path as `run --port` does
    (`opener`: how; a Grbl board by default)."""

    def __init__(self, link: str, opener=None, **config):
        self.config = EdgeConfig(**{**dict(port=link, listen="127.0.0.1:0", settle_ms=0, deadline_s=10,
                                           move_timeout_s=5, park=False), **config})
        self.svc = Service(self.config, opener or (lambda: GrblMount.open(link, **FAST)),
                           lambda: np.zeros((8, 8, 3), np.uint8), runtime=None)
        self.svc.start(home="auto", warm=False)
        self.server = ApiServer(self.svc, self.config)
        self.server.start()
        self.client = ApiClient(self.server.address, timeout_s=20)

    def health(self) -> tuple[int, dict]:
        status, _, raw = self.client.request("GET", "/healthz")
        return status, json.loads(raw)

    def wait_health(self, want: int, seconds: float = 20.0) -> dict:
        end = time.monotonic() + seconds
        while True:
            status, body = self.health()
            if status == want or time.monotonic() > end:
                assert status == want, body
                return body
            time.sleep(0.05)

    def events(self) -> list[str]:
        return [e["event"] for e in self.client.call("GET", "/v1/status")["link"]["events"]]

    def stop(self) -> None:
        self.server.stop()
        self.svc.shutdown()


@pytest.fixture
def rig(tmp_path):
    with GrblSimulator(fast=True, link=tmp_path / "ttyGRBL") as sim:
        d = Daemon(str(sim.link))
        try:
            yield sim, d
        finally:
            d.stop()


def homing_lines(sim: GrblSimulator) -> int:
    return sum(1 for line in sim.lines_received if line.startswith("$H"))


def test_an_idle_daemon_notices_a_pulled_cable(rig):
    sim, d = rig
    assert d.health()[0] == 200
    sim.unplug()
    body = d.wait_health(503)  # no request touched the mount
    assert body["mount_connected"] is False and "lost the link" in body["reason"]
    assert "reconnects by itself" in body["fix"]
    status = d.client.call("GET", "/v1/status")
    assert status["healthy"] is False and status["stage"] in ("lost", "reconnecting")
    assert "mount_lost" in d.events()
    metrics = d.svc.metrics.render()
    assert 'eyevla_mount_events_total{event="mount_lost"} 1' in metrics
    assert "eyevla_mount_connected 0" in metrics and "eyevla_mount_homed 0" in metrics
    code, _, raw = d.client.request("POST", "/v1/move", body={"pan_deg": 5})
    assert code == 503 and "reconnects by itself" in json.loads(raw)["fix"]


def test_a_board_back_after_a_power_cycle_is_reconnected_and_homed_again(rig):
    sim, d = rig
    sim.unplug()
    d.wait_health(503)
    sim.power_cycle()  # the G92 marker is gone with the reset (and the mock's line log starts anew)
    sim.replug()
    d.wait_health(200)
    events = d.events()
    assert events.index("mount_reconnected") < events.index("homed")
    assert homing_lines(sim) == 1
    assert all(d.svc.mount.homed.values())
    assert d.client.call("POST", "/v1/move", {"pan_deg": 5})["pose"]["pan_deg"] == pytest.approx(5.0)
    metrics = d.svc.metrics.render()
    assert "eyevla_mount_connected 1" in metrics and "eyevla_mount_homed 1" in metrics


def test_a_board_that_kept_power_keeps_its_homing_proof_under_a_new_device_node(rig):
    sim, d = rig
    before, node = homing_lines(sim), sim.path
    sim.unplug()
    d.wait_health(503)
    taken = os.openpty()  # the old node stays taken: the board comes back under another, the link follows
    try:
        sim.replug()
        assert sim.path != node
        d.wait_health(200)
    finally:
        for fd in taken:
            os.close(fd)
    assert "homing_proof_kept" in d.events()
    assert homing_lines(sim) == before and all(d.svc.mount.homed.values())


def test_a_board_that_stops_answering_is_lost_and_found_again(rig):
    sim, d = rig
    sim.faults.mute = True
    body = d.wait_health(503)
    assert "no answer" in body["reason"]
    sim.faults.mute = False
    d.wait_health(200)
    assert all(d.svc.mount.homed.values())


def test_no_reconnect_when_switched_off(tmp_path):
    with GrblSimulator(fast=True, link=tmp_path / "ttyGRBL") as sim:
        d = Daemon(str(sim.link), reconnect=False)
        try:
            sim.unplug()
            d.wait_health(503)
            sim.replug()
            time.sleep(1.0)  # several turns of the worker's loop
            assert d.health()[0] == 503 and d.svc.mount is None
        finally:
            d.stop()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_healthz_answers_homing_during_start_up_homing(tmp_path):
    from edge.cli.run import assemble

    # homing at a slow seek: a second or more of cycle, during which the API must already answer
    with GrblSimulator(fast=True, seek_mm_min=6000.0, feed_mm_min=3000.0, link=tmp_path / "ttyGRBL") as sim:
        port = free_port()
        config = load_config(None, {"port": str(sim.link), "camera": "sim:generate?seed=1&w=224&h=168",
                                    "listen": f"127.0.0.1:{port}", "settle_ms": 0.0, "park": False},
                             default_path=tmp_path / "none.toml")
        out: dict = {}
        starter = threading.Thread(target=lambda: out.setdefault("daemon", assemble(config, runtime=object(),
                                                                                   warm=False)))
        starter.start()
        client = ApiClient(f"127.0.0.1:{port}", timeout_s=5)
        seen = []
        while starter.is_alive():
            try:
                status, _, raw = client.request("GET", "/healthz")
            except Exception:
                time.sleep(0.02)
                continue
            seen.append((status, json.loads(raw)))
            if seen[-1][1].get("reason") == "homing":
                stage = client.call("GET", "/v1/status")["stage"]
                code, _, refused = client.request("POST", "/v1/move", body={"pan_deg": 1})
                break
            time.sleep(0.02)
        starter.join()
        daemon = out["daemon"]
        try:
            homing = [body for status, body in seen if body.get("reason") == "homing"]
            assert homing and all(status == 503 for status, body in seen if body in homing)
            assert homing[0]["progress"]["stage"] == "homing" and "deadline_s" in homing[0]["progress"]
            assert stage == "homing"
            assert code == 503 and json.loads(refused)["error"] == "starting"
            assert client.call("GET", "/healthz")["ok"] is True
        finally:
            daemon.stop()


def test_a_modbus_server_stopped_and_restarted_is_reconnected_with_the_drives_still_homed():
    from firmware_bridge import open_mount
    from firmware_bridge.connect import _fast
    from firmware_bridge.mock.modbus_server import DriveSimulator
    from firmware_bridge.modbus.profile import load_profile, merge_axes

    profile = load_profile(None)
    sim = DriveSimulator(profile, {a: _fast(d) for a, d in merge_axes(profile, {}).items()})
    url = sim.start("tcp")
    config = EdgeConfig(port=url, bridge="modbus", listen="127.0.0.1:0", settle_ms=0, deadline_s=10,
                        park=False)
    svc = Service(config, lambda: open_mount(url, bridge="modbus", timeout_s=0.5, retries=0),
                  lambda: np.zeros((8, 8, 3), np.uint8), runtime=None)
    svc.start(home="auto", warm=False)
    try:
        assert svc.health()["ok"] and all(svc.mount.homed.values())
        sim.stop()
        end = time.monotonic() + 10
        while svc.health()["mount_connected"] and time.monotonic() < end:
            time.sleep(0.05)
        assert not svc.health()["ok"] and "lost the link" in svc.health()["reason"]
        sim.start("tcp", port=int(url.rsplit(":", 1)[1]))  # the same address again
        end = time.monotonic() + 20
        while not svc.health()["ok"] and time.monotonic() < end:
            time.sleep(0.05)
        assert svc.health()["ok"] and all(svc.mount.homed.values())
        events = [e["event"] for e in svc.link_status()["events"]]
        assert "mount_reconnected" in events and "homing_proof_kept" in events
    finally:
        svc.shutdown()
        sim.stop()


@pytest.fixture
def rtu_rig(tmp_path):
    """Fast simulated drives serving Modbus RTU on a pty behind a by-id style link, and a daemon on it."""
    from firmware_bridge import open_mount
    from firmware_bridge.connect import _fast
    from firmware_bridge.mock.modbus_server import DriveSimulator
    from firmware_bridge.modbus.profile import load_profile, merge_axes

    profile = load_profile(None)
    sim = DriveSimulator(profile, {a: _fast(d) for a, d in merge_axes(profile, {}).items()},
                         link=tmp_path / "usb-drives-if00")
    url = sim.start("rtu")
    try:
        # 1 s and a retry: a loaded CI host must not make a timeout of the in-process server a fault
        d = Daemon(url, lambda: open_mount(url, bridge="modbus", timeout_s=1.0, retries=1), bridge="modbus")
        try:
            yield sim, d
        finally:
            d.stop()
    finally:
        sim.stop()


@pytest.mark.parametrize("power_cycled", [False, True], ids=["drives-kept-power", "drives-power-cycled"])
def test_a_modbus_rtu_adapter_back_under_a_new_pty_is_reopened_by_its_link(rtu_rig, power_cycled):
    sim, d = rtu_rig
    assert d.health()[0] == 200 and all(d.svc.mount.homed.values())
    link, node = sim.url, os.path.realpath(sim.url)
    held = os.open(node, os.O_RDWR | os.O_NOCTTY)  # keeps the old node allocated: it comes back under another
    sim.stop()  # the adapter is pulled: its pty hangs up and the link goes
    body = d.wait_health(503)
    assert body["mount_connected"] is False and "lost the link" in body["reason"]
    assert "reconnects by itself" in body["fix"]
    code, _, raw = d.client.request("POST", "/v1/move", body={"pan_deg": 5})
    assert code == 503 and "reconnects by itself" in json.loads(raw)["fix"]
    if power_cycled:
        sim.power_cycle()  # the drives lost power too: their HOMING_DONE bits are gone
    try:
        assert sim.start("rtu") == link and os.path.realpath(link) != node
        d.wait_health(200)
    finally:
        os.close(held)
    events = d.events()
    after = events[len(events) - 1 - events[::-1].index("mount_reconnected"):]
    if power_cycled:
        assert "homed" in after and "homing_proof_kept" not in after
    else:
        assert "homing_proof_kept" in after and "homing" not in after
    assert all(d.svc.mount.homed.values())
    assert d.client.call("POST", "/v1/move", {"pan_deg": 5})["pose"]["pan_deg"] == pytest.approx(5.0, abs=0.1)


@pytest.mark.parametrize("silent", [False, True], ids=["blip", "reboot-silence"])
def test_a_modbus_drive_reset_with_the_link_up_is_homed_again_by_the_daemon(rtu_rig, silent):
    sim, d = rtu_rig
    homed_before = d.events().count("homed")
    if silent:  # the drives reboot: silent past the probe's bound, then up again unhomed
        sim.mute = True
        assert "no answer" in d.wait_health(503)["reason"]
        sim.power_cycle()
        sim.mute = False
    else:  # a power blip shorter than any timeout: only the HOMING_DONE bits tell
        sim.power_cycle()
    end = time.monotonic() + 20
    while d.events().count("homed") == homed_before and time.monotonic() < end:
        time.sleep(0.05)
    d.wait_health(200)
    lost = [e for e in d.client.call("GET", "/v1/status")["link"]["events"] if e["event"] == "mount_lost"]
    assert lost and ("no answer" if silent else "was reset") in lost[-1]["reason"]
    assert d.events().count("homed") == homed_before + 1 and all(d.svc.mount.homed.values())
    pose = d.client.call("POST", "/v1/move", {"pan_deg": -5})["pose"]
    assert pose["pan_deg"] == pytest.approx(-5.0, abs=0.1)


def test_a_modbus_link_that_fails_under_the_re_homing_is_reconnected_and_homed(tmp_path):
    """The adapter drops out during the re-homing after a drive reset and is back at once: the daemon
    must not stay 'ready' with unhomed drives (the cycle failed), but reconnect and home again."""
    from firmware_bridge import open_mount
    from firmware_bridge.mock.modbus_server import DriveSimulator

    sim = DriveSimulator(link=tmp_path / "usb-drives-if00")  # the profile's own rates: a cycle of seconds
    url = sim.start("rtu")
    d = Daemon(url, lambda: open_mount(url, bridge="modbus", timeout_s=1.0, retries=1), bridge="modbus")
    try:
        sim.power_cycle()  # a reset with the link up: the daemon re-homes
        end = time.monotonic() + 20
        while d.svc.stage != "rehoming" and time.monotonic() < end:
            time.sleep(0.01)
        assert d.svc.stage == "rehoming"
        # Only the cycle may see the failure, as in the soak where the link was back before the next
        # probe (pymodbus reopens a port for the next request): the watchdog stops watching.
        d.svc.watchdog.close()
        time.sleep(0.5)  # into the cycle
        sim.stop()  # out and straight back in, under the cycle
        sim.start("rtu")
        end = time.monotonic() + 60
        while not (d.health()[0] == 200 and all(d.svc.mount.homed.values())) and time.monotonic() < end:
            time.sleep(0.1)
        assert d.health()[0] == 200 and all(d.svc.mount.homed.values()), d.events()
        pose = d.client.call("POST", "/v1/move", {"pan_deg": 3})["pose"]
        assert pose["pan_deg"] == pytest.approx(3.0, abs=0.1)
    finally:
        d.stop()
        sim.stop()


def test_a_re_homing_that_fails_with_the_link_up_is_unhealthy_retried_then_waits_for_a_home(rig):
    """The board is back after a power cycle but its zoom motor is stalled (ALARM:9): not a lost
    link, yet nothing can move. /healthz 503 with the firmware's error, the cycle retried with a wait
    (bounded), then `needs_home` until POST /v1/home succeeds; never 'ready' with unhomed axes."""
    from firmware_bridge.watchdog import Backoff

    sim, d = rig
    d.svc._rehome_backoff = Backoff(0.2, 0.4)  # the policy's shape, at test speed (5 s, 10 s live)
    sim.faults.stalled = {"zoom"}  # its switch is never reached (the cycle homes zoom first, alone)
    sim.unplug()
    d.wait_health(503)
    sim.power_cycle()
    before = homing_lines(sim)
    sim.replug()
    end = time.monotonic() + 20
    while d.svc.stage != "homing_failed" and time.monotonic() < end:
        time.sleep(0.02)
    status, body = d.health()
    assert status == 503 and body["mount_connected"] is True and body["loop_ok"] is True
    assert body["reason"].startswith("homing failed:") and "ALARM:9" in body["reason"]
    assert "homes again in" in body["fix"] and body["homing_failed"]["attempts"] == 1
    failed = d.client.call("GET", "/v1/status")["link"]
    assert failed["homing_failed"]["max_attempts"] == 3 and failed["homing_failed"]["retry_in_s"] is not None
    body = d.wait_health(503)
    end = time.monotonic() + 30
    while d.svc.stage != "needs_home" and time.monotonic() < end:
        time.sleep(0.05)
    status, body = d.health()
    assert status == 503 and d.client.call("GET", "/v1/status")["stage"] == "needs_home"
    assert "POST /v1/home" in body["fix"] and body["homing_failed"]["retry_in_s"] is None
    events = d.events()
    assert events.count("rehome_failed") == 3 and "needs_home" in events
    assert homing_lines(sim) - before == 3  # bounded: no fourth cycle by itself
    time.sleep(1.0)
    assert homing_lines(sim) - before == 3
    code, _, raw = d.client.request("POST", "/v1/move", body={"pan_deg": 5})
    assert code == 409 and "home" in json.loads(raw)["message"]
    sim.faults.stalled = set()  # the axis freed: someone homes it
    assert all(d.client.call("POST", "/v1/home", {})["homed"].values())
    assert d.health()[0] == 200 and d.svc.stage == "ready"
    assert d.client.call("POST", "/v1/move", {"pan_deg": 5})["pose"]["pan_deg"] == pytest.approx(5.0)


@pytest.mark.parametrize(("watchdog_reads_it", "lost_resets"), [(False, 3), (True, 0)],
                         ids=["first-resets-lost", "watchdog-reads-the-alarm"])
def test_a_far_switch_trip_answers_the_alarm_and_homes(rig, watchdog_reads_it, lost_resets):
    """The real-Grbl peer lost the reset right behind "[MSG:Reset to continue]" in one trip of five:
    the bridge sent one more a timeout later, and when that was lost too the move answered 502 "no
    status reply" and Grbl stayed in its critical lock until the watchdog's reconnect. Now: a reset
    again every half second, the 502 names ALARM:1, and /v1/home recovers. And when the watchdog's
    probe, not the move's poll, read the ALARM line, the move's poll resets the lock at once instead
    of polling a silent board until its retries run out (the same 502 "no status reply")."""
    sim, d = rig
    sim.faults.lost_critical_resets = lost_resets  # the old recovery sent two in all
    out: dict = {}
    mover = threading.Thread(target=lambda: out.update(
        answer=d.client.request("POST", "/v1/move", body={"pan_deg": 160.0})))
    mover.start()
    assert sim.wait_until(lambda s: s.state == "Run", timeout=10), "the move never started"
    mount = d.svc.mount
    if watchdog_reads_it:
        with mount._io:  # the move's poll waits while the watchdog's probe reads the ALARM line
            sim.trip_limit("pan")
            d.svc.watchdog.check_once()
            assert mount._needs_recovery
    else:
        sim.trip_limit("pan")
    mover.join(30)
    code, _, raw = out["answer"]
    err = json.loads(raw)
    assert code == 502 and err["error"] == "alarm" and "ALARM:1" in err["message"], err
    assert "no status reply" not in err["message"] and "/v1/home" in err["fix"]
    assert sim.faults.lost_critical_resets == 0 and not sim._critical  # reset in the end, not locked
    assert sim.ignored_in_lock <= 1  # no `?` polls into the lock (it answers none) but one in flight
    assert d.health()[0] == 200 and d.svc.mount is mount  # the link was never lost
    assert d.client.call("GET", "/v1/status")["mount"]["state"] == "Alarm"
    assert all(d.client.call("POST", "/v1/home", {})["homed"].values())
    assert "mount_lost" not in d.events()
    assert d.client.call("POST", "/v1/move", {"pan_deg": 5})["pose"]["pan_deg"] == pytest.approx(5.0)
