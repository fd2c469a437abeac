"""`eyevla-edge run --bridge onvif --port onvif://… --camera onvif` on the virtual ONVIF camera (ipycam,
its own process on loopback) with the reference model: the picture comes from the stream at the URI
ipycam's GetStreamUri answers (served there by our mock RTSP server: ipycam's own needs ffmpeg), or,
without one, from its snapshots; a look moves the camera as decided, read back from the camera itself;
a wrong password stops start-up with a clear error."""

from __future__ import annotations

import sys
from pathlib import Path

import click
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "firmware_bridge"))
from onvif_peer_fixture import PASSWORD, running_peer


def _config(peer, password_file: Path, **overrides):
    from edge.daemon.config import load_config

    values = {
        "port": peer.url,
        "bridge": "onvif",
        "password_file": str(password_file),
        "camera": "onvif",
        "bundle": "reference",
        "listen": "127.0.0.1:0",
        "start_pose": "current",
        "settle_ms": 0.0,
        "threads": 1,
        "park": False,
        **overrides,
    }
    return load_config(None, values, default_path=Path("/nonexistent/edge.toml"))


@pytest.mark.parametrize("rtsp", [True, False], ids=["stream", "snapshots"])
def test_a_look_moves_the_onvif_camera_as_decided(tmp_path, monkeypatch, rtsp):
    from edge.cli.run import assemble
    from edge.daemon.api import ApiClient

    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path))
    (tmp_path / "pw").write_text(PASSWORD + "\n")
    with running_peer(tmp_path, rtsp=rtsp) as peer:
        daemon = assemble(_config(peer, tmp_path / "pw"))
        try:
            client = ApiClient(daemon.server.address, timeout_s=120)
            camera = client.call("GET", "/v1/status")["camera"]
            got = client.look("Where is the red block?")
        finally:
            daemon.stop()
        if rtsp:  # ipycam's answer, not ours: rtsp://127.0.0.1:PORT/video_main
            assert camera["name"].endswith("/video_main (ONVIF stream)") and camera["stream_error"] is None
        else:
            assert camera["name"].startswith("snapshot ") and "could not open" in camera["stream_error"]
        assert got["executed"]
        final, ptz = got["final_pose"], peer.ptz()
        # the default linear map: pan ±170° and tilt ±45° over [-1, 1], zoom 0..900 units over [0, 1]
        assert ptz["pan"] == pytest.approx(final["pan_deg"] / 170, abs=1e-3)
        assert ptz["tilt"] == pytest.approx(final["tilt_deg"] / 45, abs=1e-3)
        assert ptz["zoom"] == pytest.approx(final["zoom_units"] / 900, abs=1e-3)
        assert (final["pan_deg"], final["tilt_deg"], final["zoom_units"]) != (0.0, 0.0, 0.0)


def test_a_wrong_password_stops_start_up_with_a_clear_error(tmp_path):
    from edge.cli.run import assemble

    (tmp_path / "pw").write_text("not it\n")
    with running_peer(tmp_path) as peer, pytest.raises(click.ClickException) as info:
        assemble(_config(peer, tmp_path / "pw"))
    assert "refused user admin" in info.value.message and "not it" not in info.value.message


def test_the_onvif_camera_needs_the_onvif_bridge():
    from edge.daemon.config import ConfigError, load_config

    with pytest.raises(ConfigError, match="needs bridge = 'onvif'"):
        load_config(None, {"port": "sim://", "camera": "onvif"}, default_path=Path("/nonexistent/edge.toml"))
