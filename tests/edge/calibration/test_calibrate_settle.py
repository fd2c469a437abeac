"""Calibration that settles by itself: after each move, frames until the picture is still and has
changed (the camera may lag the mount by a few frames); failures that may be timing say so before they
blame a motor; a zoom curve that cannot be followed further ends there and is extrapolated, with an
uncertainty that grows with the distance from the last measured point."""

from __future__ import annotations

import math
from collections import deque

import pytest
from test_calibrate_stages import LIMITS, MemoryMount, renderer

from edge.calibration.run import calibrate
from edge.calibration.stage import CalibrationError, Settings


def lagging(mount: MemoryMount, frames_behind: int):
    """A camera whose picture shows the pose of `frames_behind` grabs ago (a pipeline's buffer)."""
    view = renderer(mount)
    poses: deque = deque(maxlen=frames_behind + 1)

    def grab():
        poses.append(tuple(mount.phys))
        now = tuple(mount.phys)
        mount.phys[:] = list(poses[0])  # render the old pose, then put the mount back
        try:
            return view()
        finally:
            mount.phys[:] = list(now)
    return grab


def _run(mount, grab, stages=("mount", "fov"), **settings):
    mount.set_limits(LIMITS)
    lines: list[str] = []
    cal = calibrate(mount, grab, unit_id="T-1", stages=stages, settings=Settings(**settings),
                    progress=lines.append)
    return cal, lines


def test_a_camera_two_frames_behind_the_mount_calibrates_with_the_default_settle():
    mount = MemoryMount()
    cal, lines = _run(mount, lagging(mount, 2))  # --settle 0 (the default)
    assert cal.camera_model().hfov_deg == pytest.approx(61.3, rel=0.01)
    settle = cal.methods["settle"]
    assert settle["moves"] > 0 and settle["unsettled"] == 0 and settle["floor_s"] == 0.0
    assert any(line.startswith("settle: the picture settled") for line in lines)


def test_a_camera_that_never_follows_is_told_it_may_lag_before_any_motor_is_blamed():
    mount = MemoryMount()
    elsewhere = renderer(MemoryMount())  # the picture of another, unmoving mount
    with pytest.raises(CalibrationError) as err:
        _run(mount, elsewhere, settle_max_s=0.3)
    text = str(err.value)
    assert "the camera may lag the mount (try --settle" in text
    assert text.index("may lag") < text.index("--camera is not the camera")


def test_a_stuck_axis_names_timing_first_then_the_motor():
    mount = MemoryMount(stuck={"tilt"})
    with pytest.raises(CalibrationError) as err:
        _run(mount, renderer(mount), settle_max_s=0.3)
    text = str(err.value)
    assert "tilt axis does not move the camera" in text
    assert text.index("may lag") < text.index("check that motor's wiring")


def test_a_zoom_that_changes_nothing_from_the_start_is_a_motor_fault():
    mount = MemoryMount(stuck={"zoom"})
    with pytest.raises(CalibrationError, match=r"zoom axis does not change the picture.*may lag.*zoom motor"):
        _run(mount, renderer(mount), stages=("mount", "fov", "zoom"), settle_max_s=0.3,
             zoom_max_units=300.0)


def test_the_extrapolation_uncertainty_grows_with_the_distance():
    from edge.calibration.zoom import ASSUMED_SLOPE_REL, extrapolation_sigma

    zs = [10.0, 50.0, 100.0, 160.0, 230.0]
    ms = [1.10, 1.49, 2.02, 2.61, 3.35]  # steps' slopes 0.00975 .. 0.0106 x per unit
    slope = 0.0103
    near, far = (extrapolation_sigma(zs, ms, slope, 0.0, z) for z in (300.0, 600.0))
    assert near > 0 and far == pytest.approx(near * (600 - 230) / (300 - 230))
    assert extrapolation_sigma(zs, ms, slope, 0.0, 230.0) == 0.0  # measured to the end: nothing added
    assert extrapolation_sigma(zs, ms, slope, 0.01, 330.0) == pytest.approx(0.01 * 100)  # the fit's: larger
    line = [1.0 + 0.011 * z for z in zs]  # a perfect line: still the assumption's error, not zero
    assert extrapolation_sigma(zs, line, 0.011, 0.0, 997.0) == pytest.approx(
        ASSUMED_SLOPE_REL * 0.011 * (997 - 230))


def test_an_extrapolated_magnification_max_carries_the_extrapolation_error():
    from edge.calibration.run import _zoom_measurements
    from edge.calibration.stage import ZoomCurve

    samples = tuple({"zoom_units": z, "magnification": m, "fitted": m}
                    for z, m in ((0.0, 1.0), (100.0, 2.0), (200.0, 3.0)))
    curve = ZoomCurve(table=((0.0, 1.0), (200.0, 3.0), (600.0, 7.0)), samples=samples,
                      optical_centre_px=(320.0, 240.0), centre_residual_px=0.1, step_residual_px=0.1,
                      magnification_rel_sigma=0.0002, measured_to_units=200.0, extended_to_units=600.0,
                      extension="linear fit", extension_sigma=0.8)
    measurements: dict = {}
    _zoom_measurements(measurements, {}, curve)
    assert measurements["magnification_max"].uncertainty == pytest.approx(math.hypot(7.0 * 0.0002, 0.8))
    assert measurements["magnification_at_measured_end"].uncertainty < 0.01
