"""The ChArUco path (issue 17 §2): `eyevla-edge calibrate target` prints a board; `calibrate --target`
measures intrinsics from it, against the virtual camera's board scene (the printed PNG placed in a
generated room at a chosen distance) with radial distortion, and the Grbl mock on a pty."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import pytest
from click.testing import CliRunner

from edge.calibration.charuco import detect_corners
from edge.calibration.file import load_calibration
from edge.calibration.target import TargetError, load_target
from edge.cli.main import main
from edge.sim.virtual_camera import VirtualPTZCamera

cv2.setNumThreads(1)

TRUTH = {"hfov": 57.3, "units_per_x": 83.0, "cx": 4.0, "cy": -3.0, "k1": -0.12}
LASH = (0.3, 0.2)
ZOOM_MAX = 300.0


def cli(*args: str):
    return CliRunner().invoke(main, ["calibrate", *args], catch_exceptions=False)


@pytest.fixture(scope="module")
def board(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("board") / "board.png"
    result = cli("target", "--out", str(out))
    assert result.exit_code == 0, result.output
    return out.with_suffix(".json")


def test_target_command_writes_a_printable_board_and_says_its_size(board: Path) -> None:
    desc = json.loads(board.read_text())
    assert desc["squares"] == [11, 8] and desc["dpi"] == 300 and desc["image"] == "board.png"
    image = cv2.imread(str(board.with_name("board.png")), cv2.IMREAD_GRAYSCALE)
    # at 300 dpi the PNG is exactly the printed size
    assert image.shape[1] == round(desc["width_mm"] / 25.4 * 300)
    assert image.shape[0] == round(desc["height_mm"] / 25.4 * 300)
    # every inner corner of the printed board is found, with its id
    found = detect_corners(image, load_target(board))
    assert found is not None and sorted(found.ids) == list(range(10 * 7))
    result = cli("target", "--out", str(board.with_name("small.png")), "--squares", "7x5", "--dpi", "150")
    assert result.exit_code == 0 and "print it at 100% scale" in result.output and " mm" in result.output
    assert json.loads(board.with_name("small.json").read_text())["squares"] == [7, 5]


@pytest.mark.parametrize(
    "args, match",
    [
        (["--squares", "eleven"], "must look like 11x8"),
        (["--squares", "2x8"], "3 to 40 squares"),
        (["--dpi", "20"], "--dpi 20 must lie in 72..1200"),
    ],
)
def test_bad_target_options_are_one_line_errors(args, match, tmp_path: Path) -> None:
    result = cli("target", "--out", str(tmp_path / "b.png"), *args)
    assert result.exit_code == 1 and match in result.output and "Traceback" not in result.output
    assert not (tmp_path / "b.png").exists()


def test_a_bad_target_file_is_refused_before_anything_moves(tmp_path: Path) -> None:
    bad = tmp_path / "board.json"
    bad.write_text('{"format": "something else"}')
    result = cli("--port", "sim://?fast=1", "--camera", "sim:generate", "--target", str(bad), "--yes")
    assert result.exit_code == 2 and "'format' must be 'eyevla-charuco'" in result.output
    assert "[1/5]" not in result.output
    with pytest.raises(TargetError, match=r"calibrate target --out board\.png"):
        load_target(tmp_path / "missing.json")


def test_calibrate_still_needs_port_and_camera_without_a_subcommand() -> None:
    result = cli("--camera", "sim:generate")
    assert result.exit_code == 2 and "Missing option '--port'" in result.output


def test_the_virtual_camera_distorts_radially_about_the_optical_centre(board: Path) -> None:
    plain = VirtualPTZCamera.from_spec(f"sim:{board}?distance=0.4&cx=4&cy=-3")
    bent = VirtualPTZCamera.from_spec(f"sim:{board}?distance=0.4&cx=4&cy=-3&k1=-0.12")
    target = load_target(board)
    a, b = detect_corners(plain.render((0, 0, 0)), target), detect_corners(bent.render((0, 0, 0)), target)
    centre = plain.camera_model.principal_point_px
    ids = sorted(set(a.ids) & set(b.ids))
    ra = {i: ((p - centre) ** 2).sum() ** 0.5 for i, p in zip(a.ids, a.image_px, strict=True)}
    rb = {i: ((p - centre) ** 2).sum() ** 0.5 for i, p in zip(b.ids, b.image_px, strict=True)}
    # barrel distortion (k1 < 0) pulls every corner towards the centre, the outer ones the most
    assert all(rb[i] < ra[i] for i in ids if ra[i] > 50)
    far = max(ids, key=lambda i: ra[i])
    f = plain.camera_model.focal_px(0)[0]
    r = ra[far] / f
    assert rb[far] == pytest.approx(ra[far] * (1 - 0.12 * r * r), rel=0.01)


@pytest.fixture(scope="module")
def calibrated(board: Path, tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp("cal") / "cal.json"
    keys = "&".join(f"{k}={v}" for k, v in TRUTH.items())
    camera = f"sim:{board}?distance=0.4&w=640&h=480&noise=1.5&{keys}"
    port = f"sim://?fast=1&backlash_pan={LASH[0]}&backlash_tilt={LASH[1]}"
    result = cli("--port", port, "--camera", camera, "--target", str(board), "--out", str(out),
                 "--zoom-max", str(ZOOM_MAX), "--yes")
    assert result.exit_code == 0, result.output
    return load_calibration(out), result.output


def test_target_path_recovers_the_truth_within_the_targets(calibrated, table_row) -> None:
    cal, _ = calibrated
    cam = cal.camera_model()
    assert cam.hfov_deg == pytest.approx(TRUTH["hfov"], rel=0.01)
    z_meas = cal.methods["zoom"]["measured_to_units"]
    assert z_meas > 0.5 * ZOOM_MAX
    assert cam.magnification(z_meas) == pytest.approx(1 + z_meas / TRUTH["units_per_x"], rel=0.02)
    assert cam.offset_x_px == pytest.approx(TRUTH["cx"], abs=3.0)
    assert cam.offset_y_px == pytest.approx(TRUTH["cy"], abs=3.0)
    assert cal.measurements["distortion_k1"].value == pytest.approx(TRUTH["k1"], abs=0.01)
    assert cal.backlash["pan_deg"] == pytest.approx(LASH[0], abs=0.1)
    assert cal.backlash["tilt_deg"] == pytest.approx(LASH[1], abs=0.1)
    print(table_row("charuco", cal, TRUTH, LASH))  # the closing table's row: pytest -s


def test_the_file_records_which_method_measured_what(calibrated) -> None:
    cal, output = calibrated
    assert "cv2.calibrateCamera" in cal.methods["fov"]["method"]
    assert "ChArUco" in cal.methods["zoom"]["method"] and "ChArUco" in cal.methods["optical_centre"]["method"]
    assert "k1" in cal.methods["distortion"]["method"]
    assert "phase correlation" in cal.methods["backlash"]["method"]
    assert "intrinsics from the ChArUco target" in output and "distortion_k1" in output


def test_plot_draws_the_figure_and_falls_back_without_matplotlib(calibrated, tmp_path, monkeypatch) -> None:
    from edge.calibration import plot as plot_module
    from edge.calibration.stage import Settings
    from edge.cli.calibrate import _write_plot

    cal, _ = calibrated
    figure = tmp_path / "figure.png"
    _write_plot(cal, str(figure), Settings())
    image = cv2.imread(str(figure))
    assert image is not None and image.shape[:2] == (850, 1300) and image.std() > 10
    monkeypatch.setattr(plot_module, "plot_available", lambda: False)
    basic = tmp_path / "basic.png"
    _write_plot(cal, str(basic), Settings())
    assert cv2.imread(str(basic)).shape[:2] == (420, 1000)
