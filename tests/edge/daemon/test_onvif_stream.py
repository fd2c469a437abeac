"""`eyevla-edge run --bridge onvif --camera onvif` on our mock camera, whose GetStreamUri names its RTSP
stream (`firmware_bridge.mock.rtsp_server`, Digest auth with the ONVIF user and password): the daemon
reads its frames from the stream, and they follow the camera's pose through a look of the reference
model; a stream that dies mid-run is a clear 503 until it comes back by itself; a stream URI that does
not answer falls back to snapshots and says why, or fails start-up naming both; the password shows in
no log line, no stderr byte and no /v1/status."""

from __future__ import annotations

import json
import logging
import socket
import sys
import time
from pathlib import Path

import click
import cv2
import numpy as np
import pytest

from edge.daemon.logs import LOGGER_NAME

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "firmware_bridge"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "camera"))
from onvif_mock_fixture import mock_camera, need_client, url
from test_camera import _wait_for

PASSWORD = "Zq9#stream/pw"  # its own, so a hit in the logs cannot be anything else


def _config(camera, password_file: Path, query: str = "", **overrides):
    from edge.daemon.config import load_config

    values = {"port": url(camera) + query, "bridge": "onvif", "password_file": str(password_file),
              "camera": "onvif", "bundle": "reference", "listen": "127.0.0.1:0", "start_pose": "current",
              "settle_ms": 0.0, "threads": 1, "park": False, **overrides}
    return load_config(None, values, default_path=Path("/nonexistent/edge.toml"))


def _decode(jpeg: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR).astype(np.float32)


def _truth(camera) -> np.ndarray:
    """What the mock's lens sees at its head's pose now (the picture the stream carries)."""
    return _decode(camera.picture(*camera.ptz.physical_pose()))


@pytest.fixture
def daemon_logs(caplog, monkeypatch):
    """caplog sees the daemon's own lines, whatever an earlier test's setup_logging left: that stops
    the daemon's logger propagating and may have raised its level."""
    monkeypatch.setattr(logging.getLogger(LOGGER_NAME), "propagate", True)
    caplog.set_level(logging.DEBUG)
    caplog.set_level(logging.DEBUG, logger=LOGGER_NAME)
    return caplog


@pytest.fixture
def password_file(tmp_path, monkeypatch):
    need_client()
    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path))
    (tmp_path / "pw").write_text(PASSWORD + "\n")
    return tmp_path / "pw"


def test_camera_onvif_reads_the_stream_follows_a_look_and_survives_the_stream_dying(
        password_file, daemon_logs, capfd):
    from edge.cli.run import assemble
    from edge.daemon.api import ApiClient

    caplog = daemon_logs
    with mock_camera(password=PASSWORD) as camera:
        daemon = assemble(_config(camera, password_file))
        client = ApiClient(daemon.server.address, timeout_s=120)
        try:
            status = client.call("GET", "/v1/status")
            assert status["camera"] == {"name": f"camera {camera.rtsp.url} (ONVIF stream)", "lost": False,
                                        "stream_error": None}
            assert camera.rtsp.refused >= 1 and "PLAY" in camera.rtsp.requests  # Digest, then played
            before = _decode(client.frame())
            assert np.abs(before - _truth(camera)).mean() < 2  # the stream's frame is the lens's picture
            got = client.look("Where is the red block?")
            assert got["executed"]
            final = got["final_pose"]
            assert camera.ptz.position()[0] == pytest.approx(final["pan_deg"] / 170, abs=2e-3)
            after = _decode(client.frame())
            assert np.abs(after - _truth(camera)).mean() < 2  # the new view, from the stream
            assert np.abs(after - before).mean() > 10  # and the camera did turn
            # the stream dies mid-run: a clear 503 naming it (no password), then frames again by itself
            camera.rtsp.stop()
            lost = _wait_for(lambda: (r := client.request("GET", "/v1/frame.jpg"))[0] == 503 and r,
                             "a 503 for the lost stream", timeout_s=30)
            error = json.loads(lost[2])
            assert error["error"] == "camera" and camera.rtsp.url in error["message"], error
            assert "lost" in error["message"] and client.call("GET", "/v1/status")["camera"]["lost"]
            camera.rtsp.start()
            _wait_for(lambda: client.request("GET", "/v1/frame.jpg")[0] == 200, "frames after it came back",
                      timeout_s=30)
            status_text = json.dumps(client.call("GET", "/v1/status"))
        finally:
            daemon.stop()
    out, err = capfd.readouterr()
    shown = "\n".join([caplog.text, out, err, status_text, json.dumps(got), lost[2].decode()])
    assert "camera_open" in caplog.text and camera.rtsp.url in caplog.text  # the logs did name the stream
    assert PASSWORD not in shown and PASSWORD.replace("/", "%2F") not in shown


def test_a_stream_uri_that_does_not_answer_falls_back_to_snapshots_saying_why(password_file, daemon_logs):
    from edge.cli.run import assemble
    from edge.daemon.api import ApiClient

    caplog = daemon_logs
    with socket.socket() as silent:  # takes connections, answers nothing: a stream that hangs at once
        silent.bind(("127.0.0.1", 0))
        silent.listen(4)
        dead = f"rtsp://127.0.0.1:{silent.getsockname()[1]}/main"
        with mock_camera(password=PASSWORD, stream_uri=dead) as camera:
            t0 = time.monotonic()
            daemon = assemble(_config(camera, password_file, "?timeout_s=2"), runtime=object(), warm=False)
            took = time.monotonic() - t0
            try:
                status = ApiClient(daemon.server.address, timeout_s=30).call("GET", "/v1/status")
            finally:
                daemon.stop()
        assert status["camera"]["name"].startswith("snapshot http://127.0.0.1:")
        assert f"could not open camera {dead} (ONVIF stream)" in status["camera"]["stream_error"]
        assert "event=camera_stream_fallback" in caplog.text and dead in caplog.text
        assert took < 30, f"start-up took {took:.0f} s with a 2 s stream timeout"
        # without snapshots either, start-up fails, naming both
        with mock_camera(password=PASSWORD, stream_uri=dead, picture=False) as camera, \
                pytest.raises(click.ClickException) as info:
            assemble(_config(camera, password_file, "?timeout_s=2"), runtime=object(), warm=False)
    message = info.value.message
    assert f"could not open camera {dead}" in message and "snapshot" in message and "503" in message, message
    assert PASSWORD not in message and PASSWORD not in caplog.text
