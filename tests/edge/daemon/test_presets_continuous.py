"""Presets and continuous moves through the daemon's API: on the Grbl mock (real Grbl 1.1h behaviour
on a pty) and on the virtual ONVIF camera (ipycam, another process; skipped where it cannot run)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from edge.daemon.api import ApiClient, ApiServer
from edge.daemon.config import EdgeConfig
from edge.daemon.service import Service
from firmware_bridge.grbl.mount import GrblMount
from firmware_bridge.mock import GrblSimulator

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "firmware_bridge"))
from onvif_peer_fixture import PASSWORD, running_peer

FAST = dict(status_timeout_s=0.05, reply_timeout_s=1.0, poll_s=0.005)
SLOW = {110: 1200.0, 111: 1200.0, 120: 100.0, 121: 100.0}  # 20 deg/s: a continuous move lasts


class Daemon:
    """A Service + ApiServer around `mount_factory`; `restart()` is a new `run` on the same mount."""

    def __init__(self, mount_factory, grab=lambda: np.zeros((8, 8, 3), np.uint8), **config):
        self.config = EdgeConfig(
            **{
                **dict(
                    port="test",
                    listen="127.0.0.1:0",
                    settle_ms=0,
                    deadline_s=20,
                    move_timeout_s=10,
                    park=False,
                ),
                **config,
            }
        )
        self.factory, self.grab = mount_factory, grab
        self.restart()

    def restart(self) -> None:
        self.svc = Service(self.config, self.factory, self.grab, runtime=None)
        self.svc.start(home="auto", warm=False)
        self.server = ApiServer(self.svc, self.config)
        self.server.start()
        self.client = ApiClient(self.server.address, timeout_s=30)

    def request(self, method: str, path: str, body: dict | None = None) -> tuple[int, dict]:
        status, _, raw = self.client.request(method, path, body=body)
        return status, json.loads(raw) if raw.startswith(b"{") else {"raw": raw}

    def stop(self) -> None:
        self.server.stop()
        self.svc.shutdown()


@pytest.fixture
def grbl(tmp_path):
    with GrblSimulator(fast=True, settings=SLOW) as sim:
        d = Daemon(lambda: GrblMount.open(sim.path, simulator=sim, state_dir=tmp_path, **FAST))
        d.sim = sim
        try:
            yield d
        finally:
            d.stop()


def test_presets_on_the_grbl_mock_save_list_goto_delete_and_survive_a_restart(grbl):
    assert grbl.request("POST", "/v1/move", {"pan_deg": 12.0, "tilt_deg": -3.0})[0] == 200
    status, saved = grbl.request("POST", "/v1/presets", {"name": "door"})
    assert status == 200 and saved["pose"]["pan_deg"] == pytest.approx(12.0)
    grbl.request("POST", "/v1/move", {"pan_deg": 0.0, "tilt_deg": 0.0})
    grbl.stop()
    grbl.restart()  # a new daemon: the presets come from the state directory
    assert grbl.request("GET", "/v1/presets")[1]["presets"]["door"]["tilt_deg"] == pytest.approx(-3.0)
    status, went = grbl.request("POST", "/v1/presets/door/goto")
    assert status == 200 and went["pose"]["pan_deg"] == pytest.approx(12.0, abs=0.01)
    assert grbl.request("DELETE", "/v1/presets/door") == (200, {"deleted": "door"})
    assert grbl.request("GET", "/v1/presets")[1] == {"presets": {}}


def test_bad_preset_requests_are_refused_with_the_fix(grbl):
    assert grbl.request("POST", "/v1/presets", {"name": "../etc"})[0] == 400
    status, err = grbl.request("POST", "/v1/presets/nope/goto")
    assert status == 404 and "GET /v1/presets" in err["fix"]
    assert grbl.request("DELETE", "/v1/presets/nope")[0] == 404
    assert grbl.request("PUT", "/v1/presets/nope")[0] == 405


def test_a_continuous_move_on_the_grbl_mock_stops_by_its_dead_man_inside_the_limits(grbl):
    start = grbl.svc.mount.position().pan_deg
    status, got = grbl.request("POST", "/v1/continuous", {"pan": 0.5, "timeout_s": 0.3})
    assert status == 200 and got["heading_for"]["pan_deg"] == grbl.svc.mount.limits.pan.max
    assert grbl.sim.wait_until(lambda s: s.state == "Run", timeout=5), "the move never started"
    # nobody renews it: the dead-man stops it well before the soft limit (170 deg at 20 deg/s)
    assert grbl.sim.wait_until(lambda s: s.state == "Idle" and not s._planner, timeout=10)
    assert not grbl.svc.mount.continuous_active
    pan = grbl.svc.mount.position().pan_deg
    assert start < pan < grbl.svc.mount.limits.pan.max
    # at half the axis's top speed: a feed move at half of $110 (1200 mm/min), not a rapid
    sent = grbl.sim.lines_received
    assert any(line.startswith("G53 G1 F600") for line in sent), sent[-5:]


def test_stop_ends_a_continuous_move_and_a_move_replaces_one(grbl):
    grbl.request("POST", "/v1/continuous", {"pan": -1.0, "timeout_s": 5})
    assert grbl.sim.wait_until(lambda s: s.state == "Run", timeout=5)
    assert grbl.request("POST", "/v1/stop")[1]["stopped"] is True
    assert grbl.sim.wait_until(lambda s: s.state == "Idle", timeout=10)
    assert not grbl.svc.mount.continuous_active
    grbl.request("POST", "/v1/continuous", {"tilt": 1.0, "timeout_s": 5})
    status, moved = grbl.request("POST", "/v1/move", {"tilt_deg": 0.0})
    assert status == 200 and moved["pose"]["tilt_deg"] == pytest.approx(0.0, abs=0.01)
    assert not grbl.svc.mount.continuous_active


@pytest.mark.parametrize(
    "body",
    [{"pan": 2}, {"pan": "fast"}, {"pan": 0.1, "timeout_s": 0}, {"pan": 0.1, "timeout_s": 60}, {"yaw": 0.1}],
)
def test_bad_continuous_requests_are_400(grbl, body):
    status, err = grbl.request("POST", "/v1/continuous", body)
    assert status == 400 and err["fix"]
    assert grbl.sim.state == "Idle"


# ---------------------------------------------------------------------- the virtual ONVIF camera
@pytest.fixture
def onvif(tmp_path, monkeypatch):
    from edge.camera.onvif import open_onvif_camera
    from firmware_bridge import open_mount

    monkeypatch.setenv("EYEVLA_ONVIF_PASSWORD", PASSWORD)
    with running_peer(tmp_path) as peer:
        camera: list = []

        def grab():
            if not camera:
                camera.append(open_onvif_camera(d.svc.mount.link, PASSWORD, prefer_stream=False))
            return camera[0].read_fresh().image

        d = Daemon(
            lambda: open_mount(peer.url, bridge="onvif", state_dir=tmp_path),
            grab=grab,
            port=peer.url,
            bridge="onvif",
        )
        d.peer = peer
        try:
            yield d
        finally:
            d.stop()


def test_the_daemon_drives_the_onvif_camera_and_shows_its_picture(onvif):
    status, _moved = onvif.request("POST", "/v1/move", {"pan_deg": 85.0, "zoom_units": 450.0})
    assert status == 200 and onvif.peer.ptz()["pan"] == pytest.approx(0.5)
    state = onvif.request("GET", "/v1/status")[1]["mount"]
    assert "no homing" in state["detail"] and all(state["homed"].values())
    status, _, jpeg = onvif.client.request("GET", "/v1/frame.jpg")
    assert status == 200 and jpeg[:2] == b"\xff\xd8"  # the camera's own snapshot (GetSnapshotUri)


def test_presets_and_continuous_moves_on_the_onvif_camera(onvif):
    onvif.request("POST", "/v1/move", {"pan_deg": -34.0, "tilt_deg": 9.0})
    assert onvif.request("POST", "/v1/presets", {"name": "gate"})[0] == 200
    onvif.request("POST", "/v1/move", {"pan_deg": 0.0, "tilt_deg": 0.0})
    assert onvif.request("POST", "/v1/presets/gate/goto")[0] == 200
    assert onvif.peer.ptz()["pan"] == pytest.approx(-0.2) and onvif.peer.ptz()["tilt"] == pytest.approx(0.2)
    status, got = onvif.request("POST", "/v1/continuous", {"tilt": -0.5, "timeout_s": 0.5})
    assert status == 200 and got["heading_for"]["tilt_deg"] == -45.0
    assert onvif.request("POST", "/v1/stop")[0] == 200
    assert -1.0 <= onvif.peer.ptz()["tilt"] <= 0.2


def test_the_cli_verbs_drive_the_daemon(grbl):
    from click.testing import CliRunner

    from edge.cli.main import main

    api = ["--api", grbl.server.address]
    run = CliRunner().invoke
    grbl.request("POST", "/v1/move", {"pan_deg": 7.0})
    saved = run(main, ["preset", "save", "left", *api])
    assert saved.exit_code == 0 and "saved left: pan +7.0°" in saved.output
    assert "left" in run(main, ["preset", "list", *api]).output
    grbl.request("POST", "/v1/move", {"pan_deg": 0.0})
    went = run(main, ["preset", "goto", "left", *api])
    assert went.exit_code == 0 and grbl.svc.mount.position().pan_deg == pytest.approx(7.0, abs=0.01)
    moved = run(main, ["continuous", "--tilt", "0.2", "--for-s", "0.2", *api])
    assert moved.exit_code == 0 and "stopped" in moved.output and not grbl.svc.mount.continuous_active
    assert run(main, ["stop", *api]).output.strip() == "stopped"
    missing = run(main, ["preset", "goto", "nowhere", *api])
    assert missing.exit_code == 1 and "no preset 'nowhere'" in missing.output
    assert run(main, ["continuous", "--pan", "3", *api]).exit_code == 2  # outside [-1, 1]: a usage error


def test_a_renewal_with_a_new_direction_reverses_at_once(grbl):
    grbl.request("POST", "/v1/continuous", {"pan": 0.5, "timeout_s": 5})
    assert grbl.sim.wait_until(lambda s: s.state == "Run", timeout=5)
    assert grbl.sim.wait_until(lambda s: s.physical_pose()[0] > 2.0, timeout=10)
    status, got = grbl.request("POST", "/v1/continuous", {"pan": -0.5, "timeout_s": 0.3})
    reversed_at = grbl.svc.mount.position().pan_deg  # the move towards +170 was ended (stop, idle) first
    assert status == 200 and got["heading_for"]["pan_deg"] == grbl.svc.mount.limits.pan.min
    assert grbl.sim.wait_until(lambda s: s.state == "Idle" and not s._planner, timeout=10)
    assert grbl.svc.mount.position().pan_deg < reversed_at  # it went back, not on towards +170
