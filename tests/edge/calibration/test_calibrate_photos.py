"""`eyevla-edge calibrate` on real photographs used as the virtual camera's scene (issue 17 §1).

The photographs are scikit-image's bundled sample images (in its wheel, read from disk: no network):
a table top (coffee), a portrait with a busy background (astronaut), an outdoor scene (rocket) and a
page of text (page). Each runs the command end to end against the Grbl mock on a pty, with its own
truth chosen here, and must land within issue 17's targets; a blank and a near-uniform scene must be
refused with one clear line and no file written.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from edge.calibration.file import load_calibration
from edge.cli.main import main

skimage_data = pytest.importorskip("skimage.data")

cv2.setNumThreads(1)

ZOOM_MAX = 300.0

# photo, scene FOV (deg), truth: camera HFOV, zoom units per 1x, centre offset (px), backlash (deg)
CASES = {
    "coffee": (80.0, {"hfov": 57.3, "units_per_x": 83.0, "cx": 4.0, "cy": -3.0}, (0.3, 0.2)),
    "astronaut": (85.0, {"hfov": 61.0, "units_per_x": 70.0, "cx": -5.0, "cy": 2.0}, (0.25, 0.35)),
    "rocket": (80.0, {"hfov": 54.0, "units_per_x": 95.0, "cx": 3.0, "cy": 5.0}, (0.4, 0.15)),
    "page": (75.0, {"hfov": 50.0, "units_per_x": 90.0, "cx": -2.0, "cy": -4.0}, (0.2, 0.3)),
}


def _photo(name: str) -> np.ndarray:
    img = getattr(skimage_data, name)()
    return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR if img.ndim == 2 else cv2.COLOR_RGB2BGR)


def _scene(tmp: Path, image: np.ndarray, name: str) -> str:
    path = tmp / f"{name}.png"
    assert cv2.imwrite(str(path), image)
    return str(path)


def _calibrate(scene_path: str, scene_hfov: float, truth: dict, lash: tuple[float, float], out: Path):
    camera = f"sim:{scene_path}?w=320&h=240&scene_hfov={scene_hfov}&noise=1.5&" + "&".join(
        f"{k}={v}" for k, v in truth.items()
    )
    port = f"sim://?fast=1&backlash_pan={lash[0]}&backlash_tilt={lash[1]}"
    args = ["calibrate", "--port", port, "--camera", camera, "--out", str(out), "--yes"]
    return CliRunner().invoke(main, [*args, "--zoom-max", str(ZOOM_MAX)], catch_exceptions=False)


@pytest.mark.parametrize("name", sorted(CASES))
def test_real_photograph_calibrates_within_the_targets(name: str, tmp_path: Path, table_row) -> None:
    scene_hfov, truth, lash = CASES[name]
    out = tmp_path / "cal.json"
    result = _calibrate(_scene(tmp_path, _photo(name), name), scene_hfov, truth, lash, out)
    assert result.exit_code == 0, result.output
    cal = load_calibration(out)
    cam = cal.camera_model()
    assert cam.hfov_deg == pytest.approx(truth["hfov"], rel=0.01)
    zoom = cal.methods["zoom"]
    z_meas = zoom["measured_to_units"]
    assert z_meas > 0.5 * ZOOM_MAX and zoom["extended_to_units"] == ZOOM_MAX
    assert cam.magnification(z_meas) == pytest.approx(1 + z_meas / truth["units_per_x"], rel=0.02)
    assert cam.offset_x_px == pytest.approx(truth["cx"], abs=3.0)
    assert cam.offset_y_px == pytest.approx(truth["cy"], abs=3.0)
    assert cal.backlash["pan_deg"] == pytest.approx(lash[0], abs=0.1)
    assert cal.backlash["tilt_deg"] == pytest.approx(lash[1], abs=0.1)
    # every optical figure states its uncertainty, in the file and in the printout
    for key in ("hfov_deg", "magnification_max", "optical_centre_offset_x_px", "backlash_pan_deg"):
        assert cal.measurements[key].uncertainty is not None, key
    assert "± (1 sigma)" in result.output and f"zoom curve: measured up to {z_meas:g} units" in result.output
    if z_meas < ZOOM_MAX:  # the photo ran out of detail: steps were halved, then the curve extended
        assert zoom["halvings"] > 0 and "halving the step" in result.output
        assert f"extended to {ZOOM_MAX:g} units by a linear fit" in result.output
    print(table_row(name, cal, truth, lash))  # the truth/measured/uncertainty table: pytest -s


def _blank() -> np.ndarray:
    return np.full((600, 800, 3), 150, np.uint8)


def _near_uniform() -> np.ndarray:
    """A painted wall: a gentle shading gradient and faint mottling far below any usable detail."""
    rng = np.random.default_rng(7)
    yy, xx = np.mgrid[0:600, 0:800].astype(np.float32)
    wall = 140 + 15 * xx / 800 + 8 * yy / 600
    wall += cv2.GaussianBlur(rng.normal(0, 1.0, (600, 800)).astype(np.float32), (0, 0), 6.0)
    return cv2.cvtColor(np.clip(wall, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)


@pytest.mark.parametrize("make", [_blank, _near_uniform], ids=["blank", "near-uniform"])
def test_blank_and_near_uniform_scenes_are_refused_with_one_line(make, tmp_path: Path) -> None:
    out = tmp_path / "cal.json"
    result = _calibrate(_scene(tmp_path, make(), "wall"), 80.0, CASES["coffee"][1], (0.3, 0.2), out)
    assert result.exit_code != 0
    errors = [line for line in result.output.splitlines() if line.startswith("Error:")]
    assert len(errors) == 1, result.output
    assert "featureless" in errors[0] and "0 features" in errors[0]
    assert "point the camera at a textured scene" in errors[0]
    assert not out.exists()
