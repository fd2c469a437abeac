"""Calibration stages against an in-memory mount with backlash and a homography-rendered view.

These isolate the stage logic (fits, retries, bad cases) from the serial link; the end-to-end test of
`eyevla-edge calibrate` against the mock firmware and the virtual camera is in test_calibrate_cli.py.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from edge.calibration.run import calibrate
from edge.calibration.stage import CalibrationError, Settings
from edge.geometry import CameraModel, bbox_to_action, linear_zoom_table, predict_bbox, view_homography
from firmware_bridge import Mount, MountState, MountStatus, Pose, SoftLimits

cv2.setNumThreads(1)

TRUTH = CameraModel(
    hfov_deg=61.3,
    width_px=640,
    height_px=480,
    zoom_table=linear_zoom_table(85.0, 600.0),
    offset_x_px=7.0,
    offset_y_px=-5.0,
)


def _texture(h: int, w: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for sigma in (1.5, 4.0, 12.0, 40.0):
        img += cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), sigma) * sigma
    img = (img - img.min()) / np.ptp(img)
    return cv2.cvtColor((img * 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)


SCENE = _texture(2400, 3200)
SCENE_CAMERA = CameraModel(hfov_deg=120.0, width_px=3200, height_px=2400)


class MemoryMount(Mount):
    """Moves instantly; the physical pose lags the commanded one by a per-axis dead band (backlash)."""

    def __init__(self, backlash=(0.0, 0.0), stuck=(), dead=()):
        super().__init__("memory://")
        self.cmd = [0.0, 0.0, 0.0]
        self.phys = [0.0, 0.0, 0.0]
        self.backlash = (*backlash, 0.0)
        self.stuck = set(stuck)  # axes whose motor turns nothing (firmware still counts steps)
        self.dead = set(dead)  # axes the firmware does not move at all (its position stays)

    def physical_pose(self):
        return tuple(self.phys)

    def _home_axes(self, axes, timeout):
        for a in axes:
            i = ("pan", "tilt", "zoom").index(a)
            self.cmd[i] = self.phys[i] = 0.0
            self._homed[a] = True

    def _move_to_checked(self, target, moving):
        for i, a in enumerate(("pan", "tilt", "zoom")):
            if a not in moving or a in self.dead:
                continue
            self.cmd[i] = target.value(a)
            if a in self.stuck:
                continue
            b = self.backlash[i]
            # The output follows the input only once the gap of width b is taken up.
            self.phys[i] = min(max(self.phys[i], self.cmd[i] - b), self.cmd[i]) if b else self.cmd[i]

    def wait_idle(self, timeout=30.0):
        return self.position()

    def position(self):
        return Pose(*self.cmd)

    def status(self):
        return MountStatus(
            MountState.IDLE, self.position(), self.homed, firmware="memory 1.0", port=self.port
        )

    def stop(self):
        pass

    def close(self):
        pass


def renderer(mount: MemoryMount, camera: CameraModel = TRUTH, scene: np.ndarray = SCENE):
    def grab() -> np.ndarray:
        h = view_homography(SCENE_CAMERA, (0.0, 0.0, 0.0), camera, mount.physical_pose())
        return cv2.warpPerspective(scene, h, (camera.width_px, camera.height_px), flags=cv2.INTER_LINEAR)

    return grab


LIMITS = SoftLimits.from_dict(
    {"pan": {"min": -40, "max": 40}, "tilt": {"min": -20, "max": 20}, "zoom": {"min": 0, "max": 600}}
)


def run(mount: MemoryMount, grab=None, **settings):
    mount.set_limits(LIMITS)
    return calibrate(mount, grab or renderer(mount), unit_id="T-1", settings=Settings(**settings))


def test_full_run_recovers_the_truth() -> None:
    mount = MemoryMount(backlash=(0.35, 0.2))
    cal = run(mount, zoom_max_units=400.0)
    cam = cal.camera_model()
    assert cam.hfov_deg == pytest.approx(TRUTH.hfov_deg, rel=0.01)
    assert cam.vfov_deg == pytest.approx(TRUTH.vfov_deg, rel=0.01)
    for z in (50.0, 150.0, 300.0, 400.0):
        assert cam.magnification(z) == pytest.approx(TRUTH.magnification(z), rel=0.02)
    assert cam.offset_x_px == pytest.approx(7.0, abs=3.0)
    assert cam.offset_y_px == pytest.approx(-5.0, abs=3.0)
    assert cal.backlash["pan_deg"] == pytest.approx(0.35, abs=0.1)
    assert cal.backlash["tilt_deg"] == pytest.approx(0.2, abs=0.1)
    assert cal.soft_limits["pan"] == {"min": -39.0, "max": 39.0}
    assert cal.check["centring_error_px"] < 0.03 * 640
    assert cal.measurements["hfov_deg"].residual < 0.2


def test_geometry_with_the_calibration_centres_a_target() -> None:
    mount = MemoryMount()
    cam = run(mount, zoom_max_units=300.0).camera_model()
    box = (430.0, 90.0, 470.0, 130.0)  # a target up and to the right, seen from (0, 0, 0)
    action = bbox_to_action(box, cam, (0.0, 0.0, 0.0))
    after = predict_bbox(box, action, TRUTH, (0.0, 0.0, 0.0))  # where the true optics put it
    centre_u = (after[0] + after[2]) / 2
    assert abs(centre_u - TRUTH.principal_point_px[0]) < 0.03 * 640


def test_dark_scene_is_refused() -> None:
    mount = MemoryMount()
    dark = (SCENE // 40).astype(np.uint8)
    with pytest.raises(CalibrationError, match="point the camera at a textured scene"):
        run(mount, renderer(mount, scene=dark))


def test_featureless_scene_is_refused() -> None:
    mount = MemoryMount()
    wall = np.full_like(SCENE, 150)
    with pytest.raises(CalibrationError, match=r"featureless.*point the camera at a textured scene"):
        run(mount, renderer(mount, scene=wall))


def test_camera_that_does_not_follow_the_mount_is_named() -> None:
    mount = MemoryMount()
    still = renderer(MemoryMount())  # a camera on another (unmoving) mount
    with pytest.raises(CalibrationError, match=r"did not change when the mount moved.*--camera is not"):
        run(mount, still)


def test_axis_that_does_not_move_is_named() -> None:
    mount = MemoryMount(stuck={"tilt"})
    with pytest.raises(CalibrationError, match="tilt axis does not move the camera"):
        run(mount)


def test_axis_the_firmware_does_not_move_is_named() -> None:
    mount = MemoryMount(dead={"pan"})
    with pytest.raises(CalibrationError, match=r"pan axis does not move: the firmware still reports pan = 0"):
        run(mount)


def test_noisy_measurement_retries_then_fails_with_the_figure() -> None:
    mount = MemoryMount()
    base = renderer(mount)
    rng = np.random.default_rng(5)
    calls = {"n": 0}

    def jittery() -> np.ndarray:  # the scene shakes by up to 3 px between frames
        calls["n"] += 1
        img = base()
        m = np.float32([[1, 0, rng.uniform(-3, 3)], [0, 1, rng.uniform(-3, 3)]])
        return cv2.warpAffine(img, m, (img.shape[1], img.shape[0]))

    with pytest.raises(
        CalibrationError, match=r"failed after 3 attempts.*residual \d+\.\d+ px exceeds 0.6 px"
    ):
        run(mount, jittery, settle_max_s=1e-3)  # no settling wait: each frame as the shaking camera gives it


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"sweep_step_deg": 0.0}, "sweep_step_deg"),
        ({"margin_deg": -1.0}, "margin_deg"),
        ({"zoom_step_scale": 0.9}, "zoom_step_scale"),
        ({"sweep_steps": 0}, "sweep_steps"),
        ({"zoom_max_units": -5.0}, "zoom_max_units"),
    ],
)
def test_bad_settings_name_the_setting(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        Settings(**kwargs)


def test_unknown_stage_is_refused_before_anything_moves() -> None:
    mount = MemoryMount()
    with pytest.raises(CalibrationError, match="unknown stage"):
        calibrate(mount, renderer(mount), unit_id="T", stages=["fov", "focus"])
    assert not any(mount.homed.values())
