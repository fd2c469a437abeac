"""The ONVIF link, watched (issue 34, as issue 32 did for Grbl/Modbus), on our mock camera: an idle
daemon notices the camera gone (/healthz 503 with the reason, a mount_lost event) and reopens it by
itself when it answers again on the same port, with no homing (the camera references itself)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "firmware_bridge"))
from onvif_mock_fixture import PASSWORD, mock_camera, need_client, url
from test_mount_link import Daemon as GrblDaemon

from edge.daemon.errors import ServiceError


class Daemon(GrblDaemon):
    """The Grbl tests' daemon (health, wait_health, stop), its mount factory opening the camera as
    `run --bridge onvif` does."""

    def __init__(self, camera, query: str = "", **config):
        from edge.daemon.api import ApiClient, ApiServer
        from edge.daemon.config import EdgeConfig
        from edge.daemon.service import Service
        from firmware_bridge import open_mount

        port = url(camera) + query
        self.config = EdgeConfig(**{**dict(port=port, bridge="onvif", listen="127.0.0.1:0", settle_ms=0,
                                           deadline_s=20, move_timeout_s=10, park=False), **config})
        self.svc = Service(self.config, lambda: open_mount(port, bridge="onvif", password=PASSWORD),
                           lambda: np.zeros((8, 8, 3), np.uint8), runtime=None)
        self.svc.start(home="auto", warm=False)
        self.server = ApiServer(self.svc, self.config)
        self.server.start()
        self.client = ApiClient(self.server.address, timeout_s=30)

    def link_events(self) -> list[dict]:
        return self.client.call("GET", "/v1/status")["link"]["events"]


@pytest.fixture
def rig(request):
    need_client()
    with mock_camera(picture=False) as camera:
        daemon = Daemon(camera, getattr(request, "param", ""))
        try:
            yield camera, daemon
        finally:
            daemon.stop()


def test_a_camera_gone_is_seen_while_idle_and_reopened_by_itself_without_homing(rig):
    camera, d = rig
    assert d.health()[0] == 200
    port = camera.port
    camera.stop()  # power gone: connections refused, no request running
    body = d.wait_health(503)
    assert body["mount_connected"] is False and "lost the link" in body["reason"]
    assert "stopped answering" in body["reason"] and "reconnects by itself" in body["fix"]
    assert "mount_lost" in [e["event"] for e in d.link_events()]
    with pytest.raises(ServiceError) as refused:  # "not connected", with the last reason
        d.client.call("POST", "/v1/move", {"pan_deg": 5.0, "tilt_deg": 0.0, "zoom_units": 0.0})
    assert refused.value.http_status == 503 and refused.value.code == "mount_unavailable"
    camera.start()  # back on the same port
    assert camera.port == port
    d.wait_health(200)
    events = {e["event"]: e for e in d.link_events()}
    assert "mount_reconnected" in events and "homing" not in events
    assert "references itself" in events["homing_proof_kept"]["why"]
    moved = d.client.call("POST", "/v1/move", {"pan_deg": 17.0, "tilt_deg": -9.0, "zoom_units": 90.0})
    assert moved["pose"]["pan_deg"] == pytest.approx(17.0, abs=1e-3)
    assert camera.ptz.position() == pytest.approx((0.1, -0.2, 0.1), abs=1e-5)  # the default map


@pytest.mark.parametrize("rig", ["?timeout_s=120"], indirect=True)
def test_a_camera_that_stops_answering_is_lost_long_before_its_request_timeout_and_comes_back(rig):
    camera, d = rig
    assert d.health()[0] == 200
    camera.mute()  # a pulled network cable: the connection stays, nothing answers
    body = d.wait_health(503, seconds=30)  # each request would wait 120 s for its answer
    assert "no answer to GetStatus" in body["reason"]
    camera.unmute()
    d.wait_health(200)
    assert [e["event"] for e in d.link_events()].count("mount_reconnected") == 1
