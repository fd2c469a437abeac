"""`eyevla-edge calibrate --bridge onvif` on our mock ONVIF camera, whose head is optical and whose
geometry is known: pan ±1 ↔ ±175°, tilt ±1 ↔ ±45°, magnification 1 + 11·z^1.5 over the zoom space
(firmware_bridge.mock.onvif_ptz.Geometry), none of which the bridge's uncalibrated map (±170°, ±45°,
zoom linear) gets right. The calibration measures it from the camera's snapshots alone and writes the
`units`; a look after calibration then turns the camera as many degrees as the model asked.

Tolerances (stated in docs/onvif.md §4): degrees per unit within 1 % (0.1-0.5 % measured), the
magnification at every zoom-table row within 2 % of the mock's curve, the widest horizontal FOV within
1.5 % of the 58° lens.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "firmware_bridge"))
from onvif_mock_fixture import PASSWORD, mock_camera, need_client, url

from firmware_bridge.mock.onvif_ptz import Geometry

TRUTH = Geometry(pan_deg_per_unit=175.0, tilt_deg_per_unit=45.0, mag_max=12.0, zoom_exponent=1.5)


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """One calibration run through the CLI; yields (the mock, the calibration file, the output)."""
    need_client()
    from click.testing import CliRunner

    from edge.cli.main import main

    where = tmp_path_factory.mktemp("onvif-cal")
    (where / "pw").write_text(PASSWORD + "\n")
    with mock_camera(geometry=TRUTH) as cam:
        out = where / "calibration.json"
        result = CliRunner().invoke(main, [
            "calibrate", "--bridge", "onvif", "--port", url(cam), "--password-file", str(where / "pw"),
            "--camera", "onvif:snapshot", "--out", str(out), "--yes"])
        assert result.exit_code == 0, result.output
        yield cam, out, result.output, where


def test_the_written_units_and_zoom_curve_match_the_cameras_geometry(calibrated):
    _, path, output, _ = calibrated
    data = json.loads(path.read_text())
    units = data["units"]
    assert units["pan_deg_per_unit"] == pytest.approx(175.0, rel=0.01)
    assert units["tilt_deg_per_unit"] == pytest.approx(45.0, rel=0.01)
    assert units["zoom_units_per_unit"] == 900.0 and units["zoom_min"] == 0.0
    table = data["camera"]["zoom_table"]
    assert len(table) >= 6 and table[-1][0] > 850  # measured over the whole zoom space
    for zoom_units, magnification in table:
        z = units["zoom_min"] + zoom_units / units["zoom_units_per_unit"]
        assert magnification == pytest.approx(TRUTH.magnification(z), rel=0.02), (zoom_units, magnification)
    assert data["camera"]["hfov_deg"] == pytest.approx(58.0, rel=0.015)
    # the soft limits are the camera's space in the measured degrees, a margin inside
    assert data["soft_limits"]["pan"]["max"] == pytest.approx(175.0 * 1.0 - 1.0, rel=0.011)
    assert "pan_deg_per_unit" in output and "onvif units" in output


def test_a_look_after_calibration_turns_the_camera_as_far_as_the_model_asked(calibrated, monkeypatch):
    from edge.calibration.file import load_calibration
    from edge.cli.run import assemble
    from edge.daemon.api import ApiClient
    from edge.daemon.config import load_config

    cam, path, _, where = calibrated
    monkeypatch.setenv("STATE_DIRECTORY", str(where))
    config = load_config(None, {
        "port": url(cam), "bridge": "onvif", "password_file": str(where / "pw"), "camera": "onvif:snapshot",
        "calibration": str(path), "bundle": "reference", "listen": "127.0.0.1:0", "start_pose": "current",
        "settle_ms": 0.0, "threads": 1, "park": False}, default_path=Path("/nonexistent/edge.toml"))
    daemon = assemble(config)
    try:
        client = ApiClient(daemon.server.address, timeout_s=120)
        got = client.look("Where is the red block?")
        assert got["executed"]
        target = got["move"]["target"]
        pan, tilt, magnification = cam.ptz.physical_pose()
        # within the units' 1 %, and a tenth of a degree: the look turned it as far as asked
        assert pan == pytest.approx(target["pan_deg"], rel=0.01, abs=0.1)
        assert tilt == pytest.approx(target["tilt_deg"], rel=0.01, abs=0.1)
        model = load_calibration(path).camera_model()  # the magnification the runtime expects there
        assert magnification == pytest.approx(model.magnification(target["zoom_units"]), rel=0.02)
        client.call("POST", "/v1/move", {"pan_deg": 30.0, "tilt_deg": -20.0, "zoom_units": 2.0})
        # (uncalibrated, the camera would have turned 30.88°)
        pan, tilt, _ = cam.ptz.physical_pose()
        assert (pan, tilt) == pytest.approx((30.0, -20.0), abs=0.3)
        assert not np.isclose(pan, 30.0 * 175 / 170, atol=0.5)
    finally:
        daemon.stop()


def test_the_units_stage_measures_another_geometry_and_an_inverted_pan():
    """Not tuned to 175°: a camera whose pan turns left for positive units, 120° per unit, and whose
    tilt turns 60° per unit, measured by the stage alone (Context over its snapshots)."""
    need_client()
    from edge.calibration.onvif_units import measure_onvif_units
    from edge.calibration.stage import Context, Settings
    from edge.camera.snapshot import SnapshotCamera
    from firmware_bridge import open_mount

    with mock_camera(geometry=Geometry(pan_deg_per_unit=-120.0, tilt_deg_per_unit=60.0)) as cam:
        mount = open_mount(url(cam), bridge="onvif", password=PASSWORD)
        snapshots = SnapshotCamera(mount.link.snapshot_uri(), "admin", PASSWORD)
        scale = measure_onvif_units(Context(mount, lambda: snapshots.read_fresh().image, Settings()))
        mount.close()
    assert scale.pan_deg_per_unit == pytest.approx(-120.0, rel=0.01)
    assert scale.tilt_deg_per_unit == pytest.approx(60.0, rel=0.01)
    assert scale.focal_px == pytest.approx(160 / np.tan(np.radians(29.0)), rel=0.01)  # the 58° lens


def test_a_virtual_camera_is_refused_for_an_onvif_calibration(tmp_path):
    """A `sim:` camera is posed by the mount's reported position: it would measure the map it is given."""
    from click.testing import CliRunner

    from edge.cli.main import main

    result = CliRunner().invoke(main, ["calibrate", "--bridge", "onvif", "--port", "onvif://admin@127.0.0.1:9",
                                       "--camera", "sim:generate", "--out", str(tmp_path / "c.json"),
                                       "--yes"])
    assert result.exit_code == 2 and "the camera's own" in result.output
    assert not (tmp_path / "c.json").exists()


def test_a_picture_that_does_not_turn_is_a_clear_error():
    """A digital PTZ at its widest zoom (ipycam's kind) or a picture from elsewhere: the head moves, the
    picture does not; nothing is written (no 0 degrees per unit)."""
    need_client()
    from edge.calibration.onvif_units import measure_onvif_units
    from edge.calibration.stage import CalibrationError, Context, Settings
    from edge.camera.snapshot import SnapshotCamera
    from firmware_bridge import open_mount

    with mock_camera() as cam:
        still = cam.picture(0.0, 0.0, 1.0)
        cam.picture = lambda pan, tilt, magnification: still
        mount = open_mount(url(cam), bridge="onvif", password=PASSWORD)
        snapshots = SnapshotCamera(mount.link.snapshot_uri(), "admin", PASSWORD)
        with pytest.raises(CalibrationError, match=r"the picture did not move .* digital PTZ"):
            measure_onvif_units(Context(mount, lambda: snapshots.read_fresh().image, Settings()))
        mount.close()
