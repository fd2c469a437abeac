"""`eyevla-edge calibrate` end to end: the GRBL mock firmware on a pty and the virtual PTZ camera,
with truth parameters chosen here (not the defaults)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from edge.calibration import run as calibrate_module
from edge.calibration.check import move_optics_to
from edge.calibration.file import load_calibration
from edge.calibration.run import calibrate
from edge.calibration.stage import CalibrationError, Settings
from edge.camera.open import open_camera
from edge.cli.main import main
from edge.sim.scene import Scene
from firmware_bridge import open_mount

cv2.setNumThreads(1)

TRUTH = {"hfov": 63.5, "units_per_x": 75.0, "cx": 6.0, "cy": -4.0, "zoom_max": 600.0}
BACKLASH = {"pan": 0.3, "tilt": 0.2}
PORT = f"sim://?fast=1&backlash_pan={BACKLASH['pan']}&backlash_tilt={BACKLASH['tilt']}"
CAMERA = "sim:generate?seed=3&" + "&".join(f"{k}={v}" for k, v in TRUTH.items())
ZOOM_MAX = 450.0


def invoke(*args: str, input: str | None = None):
    return CliRunner().invoke(main, ["calibrate", *args], input=input, catch_exceptions=False)


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """One full calibration run through the command (shared by the truth checks)."""
    out = tmp_path_factory.mktemp("cal") / "calibration.json"
    plot = out.with_name("plot.png")
    result = invoke(
        "--port",
        PORT,
        "--camera",
        CAMERA,
        "--id",
        "PTZ-0042",
        "--out",
        str(out),
        "--zoom-max",
        str(ZOOM_MAX),
        "--plot",
        str(plot),
        "--yes",
    )
    assert result.exit_code == 0, result.output
    return out, result.output


def test_calibration_recovers_the_truth(calibrated: tuple[Path, str]) -> None:
    out, _ = calibrated
    cal = load_calibration(out)
    cam = cal.camera_model()
    assert cal.unit_id == "PTZ-0042"
    assert cal.firmware["identity"].startswith("Grbl 1.1")
    assert cam.hfov_deg == pytest.approx(TRUTH["hfov"], rel=0.01)
    for z in (40.0, 120.0, 250.0, 450.0):
        assert cam.magnification(z) == pytest.approx(1 + z / TRUTH["units_per_x"], rel=0.02), z
    assert cam.offset_x_px == pytest.approx(TRUTH["cx"], abs=3.0)
    assert cam.offset_y_px == pytest.approx(TRUTH["cy"], abs=3.0)
    assert cal.backlash["pan_deg"] == pytest.approx(BACKLASH["pan"], abs=0.1)
    assert cal.backlash["tilt_deg"] == pytest.approx(BACKLASH["tilt"], abs=0.1)
    # every measured value has its residual, and the soft limits sit inside the travel
    assert {"hfov_deg", "vfov_deg", "magnification_max", "backlash_pan_deg"} <= set(cal.measurements)
    assert cal.soft_limits["pan"]["max"] < cal.travel["pan"]["max"]
    assert cal.check["centring_error_px"] < 0.03 * cam.width_px


def test_output_has_progress_a_summary_and_a_plot(calibrated: tuple[Path, str]) -> None:
    out, output = calibrated
    for stage in ("[1/5] mount", "[2/5] angular scale", "[3/5] zoom curve", "[4/5] backlash", "[5/5] check"):
        assert stage in output
    assert "quantity" in output and "hfov_deg" in output and f"wrote {out}" in output
    plot = cv2.imread(str(out.with_name("plot.png")))
    assert plot is not None and plot.shape[0] > 200 and plot.std() > 10


def _scene_file(tmp_path: Path, image: np.ndarray) -> str:
    path = tmp_path / "scene.png"
    Scene(image, 136.0).save(path)
    return f"sim:{path}?hfov=60"


def test_dark_scene_is_refused_and_nothing_written(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    dark = rng.integers(0, 8, (1500, 2000, 3), dtype=np.uint8)
    out = tmp_path / "cal.json"
    result = invoke("--port", PORT, "--camera", _scene_file(tmp_path, dark), "--out", str(out), "--yes")
    assert result.exit_code != 0
    assert "point the camera at a textured scene" in result.output
    assert "Traceback" not in result.output
    assert not out.exists()


def test_featureless_scene_is_refused(tmp_path: Path) -> None:
    wall = np.full((1500, 2000, 3), 140, np.uint8)
    result = invoke(
        "--port", PORT, "--camera", _scene_file(tmp_path, wall), "--out", str(tmp_path / "c.json"), "--yes"
    )
    assert result.exit_code != 0
    assert "featureless" in result.output and "point the camera at a textured scene" in result.output


def test_camera_that_does_not_see_the_mount_move(tmp_path: Path) -> None:
    still = tmp_path / "still.png"
    cam = open_camera(CAMERA)
    cv2.imwrite(str(still), cam.read())
    result = invoke("--port", PORT, "--camera", str(still), "--out", str(tmp_path / "c.json"), "--yes")
    assert result.exit_code != 0
    assert "did not change when the mount moved" in result.output and "--camera" in result.output


def test_axis_that_stalls_mid_run_is_named() -> None:
    with open_mount(PORT) as mount:
        cam = open_camera(CAMERA, pose_source=mount.simulator.physical_pose)

        def stall_tilt_after_homing(message: str) -> None:
            if message.startswith("[2/5]"):
                mount.simulator.faults.stalled.add("tilt")

        with pytest.raises(CalibrationError, match="tilt axis does not move the camera"):
            calibrate(mount, cam.read, unit_id="T", progress=stall_tilt_after_homing)


def test_axis_that_never_moves_fails_homing_with_a_hint() -> None:
    with open_mount(PORT) as mount:
        mount.simulator.faults.stalled.add("pan")
        cam = open_camera(CAMERA, pose_source=mount.simulator.physical_pose)
        with pytest.raises(CalibrationError, match=r"homing failed.*ALARM:9.*axis that does not move"):
            calibrate(mount, cam.read, unit_id="T")


def test_shaking_scene_retries_then_fails_with_the_figure() -> None:
    rng = np.random.default_rng(1)
    with open_mount(PORT) as mount:
        cam = open_camera(CAMERA, pose_source=mount.simulator.physical_pose)

        def shaking() -> np.ndarray:  # the camera wobbles on its mount by up to 3 px a frame
            m = np.float32([[1, 0, rng.uniform(-3, 3)], [0, 1, rng.uniform(-3, 3)]])
            return cv2.warpAffine(cam.read(), m, (640, 480))

        progress: list[str] = []
        with pytest.raises(CalibrationError, match=r"after 3 attempts.*residual \d+\.\d+ px exceeds"):
            calibrate(mount, shaking, unit_id="T", settings=Settings(retries=2), progress=progress.append)
        assert any("retrying (2/3)" in p for p in progress)


def test_interrupted_run_keeps_the_old_file(
    calibrated: tuple[Path, str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "calibration.json"
    out.write_bytes(calibrated[0].read_bytes())
    before = out.read_bytes()

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(calibrate_module, "measure_backlash", interrupted)
    result = invoke("--port", PORT, "--camera", CAMERA, "--out", str(out), "--steps", "backlash", "--yes")
    assert result.exit_code != 0
    assert "interrupted" in result.output and "unchanged" in result.output
    assert out.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["calibration.json"]


def test_partial_run_keeps_the_other_stages(calibrated: tuple[Path, str], tmp_path: Path) -> None:
    out = tmp_path / "calibration.json"
    out.write_bytes(calibrated[0].read_bytes())
    old = json.loads(out.read_text())
    result = invoke("--port", PORT, "--camera", CAMERA, "--out", str(out), "--steps", "backlash", "--yes")
    assert result.exit_code == 0, result.output
    new = load_calibration(out)
    assert new.camera == old["camera"]
    assert new.backlash["pan_deg"] == pytest.approx(BACKLASH["pan"], abs=0.1)
    assert json.loads(out.with_name("calibration.json.bak").read_text()) == old


def test_declining_the_prompt_moves_nothing(tmp_path: Path) -> None:
    out = tmp_path / "c.json"
    result = CliRunner().invoke(
        main, ["calibrate", "--port", PORT, "--camera", CAMERA, "--out", str(out)], input="n\n"
    )
    assert result.exit_code != 0
    assert "Move the mount now?" in result.output and "Aborted" in result.output
    assert not out.exists()


def test_bad_arguments_are_one_line_errors(tmp_path: Path) -> None:
    result = CliRunner().invoke(
        main, ["calibrate", "--port", PORT, "--camera", CAMERA, "--steps", "fov,nope"]
    )
    assert result.exit_code == 2 and "unknown stage" in result.output
    result = invoke(
        "--port",
        str(tmp_path / "no-such-tty"),
        "--camera",
        CAMERA,
        "--out",
        str(tmp_path / "c.json"),
        "--yes",
    )
    assert (
        result.exit_code == 1
        and "cannot open the mount" in result.output
        and "Traceback" not in result.output
    )
    blocker = tmp_path / "file"
    blocker.write_text("")
    result = invoke("--port", PORT, "--camera", CAMERA, "--out", str(blocker / "c.json"), "--yes")
    assert result.exit_code == 1 and "pass a writable --out" in result.output
    assert "[1/5]" not in result.output  # refused before anything moved


@pytest.mark.slow
def test_runtime_geometry_mode_with_the_file_centres_its_target(
    calibrated: tuple[Path, str], tiny_bundle_fp32: Path
) -> None:
    """The runtime's geometry action source, given the calibration file's camera (and its backlash
    for the move), centres a known scene target and the box the tiny model wrote, as the virtual
    camera's truth optics see it."""
    from edge.inference.runtime import Runtime

    cal = load_calibration(calibrated[0])
    model = cal.camera_model()
    runtime = Runtime.load(tiny_bundle_fp32, threads=1)
    with open_mount(PORT, limits=cal.limits()) as mount:
        cam = open_camera(CAMERA, pose_source=mount.simulator.physical_pose)
        w, h = cam.camera_model.width_px, cam.camera_model.height_px
        mount.home()
        zoom0 = cal.limits().zoom.min
        # a known target: the labelled object farthest from the centre that is wholly in view
        mount.move_to(0.0, 0.0, zoom0)
        move_optics_to(mount, 0.0, 0.0, cal.backlash)
        boxes = {
            k: b for k, b in cam.targets().items() if b and b[0] > 0 and b[1] > 0 and b[2] < w and b[3] < h
        }
        label = max(boxes, key=lambda k: abs((boxes[k][0] + boxes[k][2]) / 2 - w / 2))
        for target in (label, "the model's box"):
            mount.move_to(zoom=zoom0)
            move_optics_to(mount, 0.0, 0.0, cal.backlash)
            before = mount.simulator.physical_pose()
            if target == label:
                box = cam.target_box(label)
                action = runtime.geometric_action(box, model, (w, h), (0.0, 0.0, zoom0))
            else:
                decision = runtime.decide(
                    cam.read(),
                    "What is written on the sign?",
                    action_source="geometry",
                    camera=model,
                    pose=(0.0, 0.0, zoom0),
                )
                box, action = decision.bbox, decision.action
            mount.move_to(zoom=zoom0 + action.zoom_units)
            move_optics_to(mount, action.pan_deg, action.tilt_deg, cal.backlash)
            # where the box centre's scene point lands now, through the truth optics
            scene_pt = np.linalg.solve(
                cam.homography(before), [(box[0] + box[2]) / 2, (box[1] + box[3]) / 2, 1.0]
            )
            u, v, s = cam.homography(mount.simulator.physical_pose()) @ scene_pt
            assert abs(u / s - w / 2) < 0.03 * w, (target, box, action, u / s)
            assert abs(v / s - h / 2) < 0.03 * w, (target, box, action, v / s)
            if target == label:
                assert cam.score(label).ok, cam.target_box(label)  # centred and magnified (EYEVLA.md)


def test_noisy_camera_that_does_not_see_the_mount_move() -> None:
    """Sensor noise changes every pixel of every frame; the check looks at picture motion, not noise."""
    with open_mount(PORT) as mount:
        elsewhere = open_camera(CAMERA + "&noise=4")  # renders a fixed pose: not on this mount
        with pytest.raises(
            CalibrationError, match=r"did not change when the mount moved \(picture moved pan 0\.\d"
        ):
            calibrate(mount, elsewhere.read, unit_id="T")


def test_zoom_past_the_lens_end_says_where_it_stopped(tmp_path: Path) -> None:
    """A curve that stops changing after measured steps ends there and is extrapolated, the file written
    (only a zoom that changes nothing from the start is a motor fault)."""
    camera = CAMERA.replace("zoom_max=600.0", "zoom_max=200.0")  # the lens ends before the zoom travel
    result = invoke("--port", PORT, "--camera", camera, "--out", str(tmp_path / "c.json"), "--yes")
    assert result.exit_code == 0, result.output
    assert "stopped changing past zoom" in result.output and "--zoom-max" in result.output
    assert "check the zoom motor" not in result.output
    data = json.loads((tmp_path / "c.json").read_text())
    assert data["methods"]["zoom"]["measured_to_units"] < data["methods"]["zoom"]["extended_to_units"]


def test_move_optics_to_lands_the_optics_on_target_from_either_side() -> None:
    with open_mount(PORT) as mount:
        mount.home()
        lash = {"pan_deg": BACKLASH["pan"], "tilt_deg": BACKLASH["tilt"]}
        for pan, tilt in ((5.0, -3.0), (-4.0, 2.5), (-4.2, 2.4), (6.0, 6.0)):  # reversals included
            move_optics_to(mount, pan, tilt, lash)
            optics = mount.simulator.physical_pose()
            assert optics[0] == pytest.approx(pan, abs=0.01) and optics[1] == pytest.approx(tilt, abs=0.01)
        mount.move_to(3.0, 3.0)
        mount.move_to(0.0, 0.0)
        mount.move_to(1.0, 1.0)  # a plain move up after a move down: the optics stay short by the backlash
        assert mount.simulator.physical_pose()[0] == pytest.approx(1.0 - BACKLASH["pan"], abs=0.01)


def test_no_answer_in_a_non_terminal_says_to_pass_yes(tmp_path: Path) -> None:
    out = tmp_path / "c.json"
    result = CliRunner().invoke(main, ["calibrate", "--port", PORT, "--camera", CAMERA, "--out", str(out)],
                                input="")  # standard input closed, as under a script or a pipe
    assert result.exit_code == 1
    assert "Move the mount now?" in result.output and "pass --yes" in result.output
    assert "Aborted" not in result.output and not out.exists()
