"""Image measurements on synthetic frames warped by a known amount with OpenCV."""

from __future__ import annotations

import itertools

import cv2
import numpy as np
import pytest

from edge.calibration.measure import (
    FeaturelessScene,
    MeasurementError,
    WeakMatch,
    fit_monotone_table,
    fit_similarity,
    fixed_point_px,
    image_difference,
    image_shift_px,
    require_measurable,
    require_texture,
    robust_line_fit,
    similarity_between,
    texture_report,
)

cv2.setNumThreads(1)


def textured(h: int, w: int, seed: int = 0) -> np.ndarray:
    """A grey scene with texture at several scales (blurred noise), uint8."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for sigma in (1.5, 4.0, 12.0):
        img += cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), sigma) * sigma
    img = (img - img.min()) / np.ptp(img)
    return (img * 255).astype(np.uint8)


SCENE = textured(900, 1200)


def view(dx: float = 0.0, dy: float = 0.0) -> np.ndarray:
    """A 480x640 window of SCENE whose content is shifted by (dx, dy) pixels."""
    m = np.float32([[1, 0, dx], [0, 1, dy]])
    return cv2.warpAffine(SCENE, m, (1200, 900), flags=cv2.INTER_CUBIC)[200:680, 300:940]


@pytest.mark.parametrize(("dx", "dy"), [(5.3, -2.2), (-17.6, 9.4), (0.0, 31.25)])
def test_image_shift_recovers_a_known_subpixel_shift(dx: float, dy: float) -> None:
    shift = image_shift_px(view(), view(dx, dy))
    assert shift.dx_px == pytest.approx(dx, abs=0.2)
    assert shift.dy_px == pytest.approx(dy, abs=0.2)
    assert shift.response > 0.3


def test_image_shift_of_unrelated_frames_has_a_weak_peak() -> None:
    other = textured(480, 640, seed=7)
    assert image_shift_px(view(), other).response < 0.2


def test_robust_line_fit_drops_an_outlier_and_reports_the_residual() -> None:
    x = np.linspace(-3, 3, 9)
    y = 10.0 * x + 1.0 + np.array([0.05, -0.05, 0.05, -0.05, 0.05, -0.05, 0.05, -0.05, 0.0])
    y[2] += 25.0  # one bad frame
    fit = robust_line_fit(x, y)
    assert fit.slope == pytest.approx(10.0, abs=0.05)
    assert fit.intercept == pytest.approx(1.0, abs=0.05)
    assert fit.n_inliers == 8
    assert fit.residual_rms == pytest.approx(0.05, abs=0.02)


def test_robust_line_fit_refuses_degenerate_input() -> None:
    with pytest.raises(MeasurementError, match="at least 3 points"):
        robust_line_fit([1.0, 1.0, 1.0], [0.0, 1.0, 2.0])
    with pytest.raises(MeasurementError, match="NaN"):
        robust_line_fit([0.0, 1.0, 2.0], [0.0, float("nan"), 2.0])


@pytest.mark.parametrize(
    ("scale", "centre"), [(1.3, (352.0, 221.0)), (1.12, (300.0, 260.0)), (0.8, (320.0, 240.0))]
)
def test_similarity_recovers_scale_and_fixed_point_of_a_zoom(
    scale: float, centre: tuple[float, float]
) -> None:
    base = view()
    cx, cy = centre
    m = np.float32([[scale, 0, (1 - scale) * cx], [0, scale, (1 - scale) * cy]])
    zoomed = cv2.warpAffine(base, m, (640, 480), flags=cv2.INTER_CUBIC)
    sim = similarity_between(base, zoomed)
    assert sim.scale == pytest.approx(scale, rel=2e-3)
    assert abs(sim.rotation_deg) < 0.05
    assert sim.fixed_point_px is not None
    assert sim.fixed_point_px[0] == pytest.approx(cx, abs=1.0)
    assert sim.fixed_point_px[1] == pytest.approx(cy, abs=1.0)
    assert sim.residual_px < 0.5


def test_fixed_point_of_a_pure_zoom_and_none_for_the_identity() -> None:
    s, c = 1.5, (100.0, -40.0)
    assert fixed_point_px(s, 0.0, (1 - s) * c[0], (1 - s) * c[1]) == pytest.approx(c)
    assert fixed_point_px(1.0, 0.0, 3.0, 4.0) is None


def test_similarity_on_a_featureless_frame_says_point_at_texture() -> None:
    flat = np.full((480, 640), 120, np.uint8)
    with pytest.raises(FeaturelessScene, match="point the camera at a textured scene"):
        similarity_between(flat, flat)


def test_monotone_table_pools_violations_and_keeps_order() -> None:
    table = fit_monotone_table([0, 100, 200, 300], [1.0, 2.2, 2.0, 4.0])
    assert table == [(0.0, 1.0), (100.0, 2.1), (200.0, 2.1), (300.0, 4.0)]
    weighted = fit_monotone_table([0, 1], [3.0, 1.0], weights=[3.0, 1.0])
    assert weighted == [(0.0, 2.5), (1.0, 2.5)]
    rng = np.random.default_rng(3)
    z = np.arange(0, 800, 50.0)
    fitted = [m for _, m in fit_monotone_table(z[::-1], (1 + z / 85 + rng.normal(0, 0.2, z.size))[::-1])]
    assert all(b >= a for a, b in itertools.pairwise(fitted))


def test_texture_check_refuses_dark_and_featureless_frames() -> None:
    rng = np.random.default_rng(0)
    dark = (textured(480, 640) // 40).astype(np.uint8)
    wall = np.clip(170 + rng.normal(0, 2.0, (480, 640)), 0, 255).astype(np.uint8)
    with pytest.raises(FeaturelessScene, match=r"dark.*point the camera at a textured scene"):
        require_texture(dark)
    with pytest.raises(FeaturelessScene, match=r"featureless.*point the camera at a textured scene"):
        require_texture(wall)
    bgr = cv2.cvtColor(view(), cv2.COLOR_GRAY2BGR)
    assert require_texture(bgr).textured_fraction > 0.9
    assert texture_report(wall).textured_fraction < 0.1


def test_image_difference_is_zero_for_the_same_frame_and_rejects_size_mismatch() -> None:
    a = view()
    assert image_difference(a, a) == 0.0
    assert image_difference(a, view(4.0, 0.0)) > 0.02
    with pytest.raises(MeasurementError, match="differ in size"):
        image_difference(a, a[:100])


def test_measurable_scene_check_counts_spread_features_not_texture_share() -> None:
    rng = np.random.default_rng(1)
    blank = np.full((480, 640), 150, np.uint8)
    noisy_wall = np.clip(150 + rng.normal(0, 2.0, (480, 640)), 0, 255).astype(np.uint8)
    for wall in (blank, noisy_wall):
        with pytest.raises(FeaturelessScene, match=r"featureless \(0 features in 0 of 9 regions"):
            require_measurable(wall)
    # one textured patch in a corner is not enough spread; texture everywhere passes
    patch = blank.copy()
    patch[:120, :160] = view()[:120, :160]
    with pytest.raises(FeaturelessScene, match=r"in 1 of 9 regions"):
        require_measurable(patch)
    report = require_measurable(view())
    assert report.n_features >= 40 and report.regions == 9


def test_fit_similarity_recovers_scale_and_fixed_point_and_refuses_too_few_points() -> None:
    rng = np.random.default_rng(2)
    src = rng.uniform(0, 600, (30, 2))
    centre, scale = np.array([310.0, 250.0]), 1.7
    dst = centre + scale * (src - centre)
    sim = fit_similarity(src, dst, min_inliers=8)
    assert sim.scale == pytest.approx(scale, rel=1e-6)
    assert sim.fixed_point_px == pytest.approx(tuple(centre), abs=1e-3)
    with pytest.raises(WeakMatch, match="only 5 matched points"):
        fit_similarity(src[:5], dst[:5], min_inliers=8)
