"""Camera geometry: pinhole maths, zoom curve, gimbal, bbox <-> action round trips, pseudo-labels."""

from __future__ import annotations

import json
import math
from collections import namedtuple

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge.actions import DEFAULT_VOCABULARY, Action
from edge.geometry import (
    COMPLETION_MIN_FILL,
    CameraModel,
    angle_deg_to_normalised,
    as_pose,
    bbox_to_action,
    camera_to_base,
    centring_pan_tilt_deg,
    completion,
    fov_at_magnification_deg,
    larger_side_fill,
    normalised_to_angle_deg,
    normalised_to_pixel,
    opencv_homography,
    pan_tilt_to_ray,
    pixel_to_normalised,
    predict_bbox,
    pseudo_label,
    ray_to_pan_tilt_deg,
    view_homography,
)

CAM = CameraModel()  # 58° HFOV, 640x480, m(z) = 1 + z/90 up to 1000 units
OFFSET_CAM = CameraModel(hfov_deg=62.0, vfov_deg=40.0, width_px=800, height_px=600,
                         zoom_table=((0, 1.0), (300, 3.0), (700, 8.0), (1200, 15.0)),
                         offset_x_px=6.0, offset_y_px=-4.0)


# ---------------------------------------------------------------------------------- 1-D pieces
def test_pixel_normalised_round_trip_and_y_up():
    assert pixel_to_normalised(320, 240, 640, 480) == (0.0, 0.0)
    assert pixel_to_normalised(640, 0, 640, 480) == (1.0, 1.0)  # top right: x right, y up
    assert pixel_to_normalised(0, 480, 640, 480) == (-1.0, -1.0)
    u, v = normalised_to_pixel(*pixel_to_normalised(123.4, 56.7, 640, 480), 640, 480)
    assert (u, v) == pytest.approx((123.4, 56.7))


def test_angle_at_frame_edge_is_half_fov():
    assert normalised_to_angle_deg(1.0, 58.0) == pytest.approx(29.0)
    assert normalised_to_angle_deg(-0.5, 58.0) == pytest.approx(-math.degrees(math.atan(0.5 * math.tan(
        math.radians(29.0)))))
    assert angle_deg_to_normalised(normalised_to_angle_deg(0.37, 40.0), 40.0) == pytest.approx(0.37)


def test_fov_shrinks_with_magnification_per_tangent_law():
    assert fov_at_magnification_deg(58.0, 1.0) == pytest.approx(58.0)
    fov = fov_at_magnification_deg(58.0, 4.0)
    assert math.tan(math.radians(fov / 2)) == pytest.approx(math.tan(math.radians(29.0)) / 4.0)
    with pytest.raises(ValueError, match="magnification"):
        fov_at_magnification_deg(58.0, 0.0)


# ---------------------------------------------------------------------------------- zoom curve
def test_default_zoom_curve_is_one_plus_z_over_90():
    assert CAM.magnification(0) == 1.0
    assert CAM.magnification(90) == pytest.approx(2.0)
    assert CAM.magnification(450) == pytest.approx(6.0)
    assert CAM.zoom_units_for(6.0) == pytest.approx(450.0)


def test_zoom_table_interpolates_and_inverts():
    assert OFFSET_CAM.magnification(150) == pytest.approx(2.0)
    assert OFFSET_CAM.magnification(500) == pytest.approx(5.5)
    for z in np.linspace(0, 1200, 37):
        assert OFFSET_CAM.zoom_units_for(OFFSET_CAM.magnification(z)) == pytest.approx(z)
    assert OFFSET_CAM.hfov_deg_at(300) == pytest.approx(fov_at_magnification_deg(62.0, 3.0))


@pytest.mark.parametrize(("table", "match"), [
    (((0, 1.0),), "at least 2 rows"),
    (((0, 1.2), (100, 2.0)), "start at"),
    (((0, 1.0), (100, 2.0), (100, 3.0)), "strictly increasing"),
    (((0, 1.0), (100, 2.0), (200, 1.5)), "strictly increasing"),
])
def test_bad_zoom_table_is_refused(table, match):
    with pytest.raises(ValueError, match=match):
        CameraModel(zoom_table=table)


def test_zoom_outside_table_is_a_clear_error():
    with pytest.raises(ValueError, match=r"zoom 1001.0 units is outside .*\[0, 1000.0\]"):
        CAM.magnification(1001)
    with pytest.raises(ValueError, match=r"magnification 0\.5"):
        CAM.zoom_units_for(0.5)


@pytest.mark.parametrize("kwargs", [{"hfov_deg": 0}, {"hfov_deg": 180}, {"vfov_deg": float("nan")},
                                    {"width_px": 1}, {"width_px": 640.5}, {"offset_x_px": float("inf")}])
def test_bad_camera_model_values_are_refused(kwargs):
    with pytest.raises(ValueError):
        CameraModel(**kwargs)


def test_camera_model_dict_round_trip_through_json():
    data = json.loads(json.dumps(OFFSET_CAM.to_dict()))
    assert CameraModel.from_dict(data) == OFFSET_CAM
    assert CameraModel.from_dict({"hfov_deg": 60}).vfov_deg == pytest.approx(
        2 * math.degrees(math.atan(math.tan(math.radians(30)) * 0.75)))
    with pytest.raises(ValueError, match="unknown keys"):
        CameraModel.from_dict({"hfov": 60})


def test_scaled_to_keeps_angles():
    half = OFFSET_CAM.scaled_to(400, 300)
    ray_full = OFFSET_CAM.ray(100, 50, 300)
    ray_half = half.ray(50, 25, 300)
    assert ray_half == pytest.approx(ray_full)


# ---------------------------------------------------------------------------------- gimbal
def test_pixel_ray_project_round_trip_with_offset():
    for u, v in [(0, 0), (800, 600), (417.3, 12.9), OFFSET_CAM.principal_point_px]:
        for z in (0, 250, 1200):
            assert OFFSET_CAM.project(OFFSET_CAM.ray(u, v, z), z) == pytest.approx((u, v))
    assert OFFSET_CAM.ray(*OFFSET_CAM.principal_point_px, 0) == pytest.approx([0, 0, 1])
    with pytest.raises(ValueError, match="behind the camera"):
        CAM.project([0.1, 0.0, -1.0], 0)


def test_gimbal_is_pan_then_tilt_about_the_panned_axis():
    # The optical axis at pan 90° points right whatever the tilt-free start; tilt then lifts it.
    assert pan_tilt_to_ray(90, 0) == pytest.approx([1, 0, 0], abs=1e-12)
    assert pan_tilt_to_ray(0, 90) == pytest.approx([0, 1, 0], abs=1e-12)
    assert pan_tilt_to_ray(30, 20) == pytest.approx([math.sin(math.radians(30)) * math.cos(math.radians(20)),
                                                     math.sin(math.radians(20)),
                                                     math.cos(math.radians(30)) * math.cos(math.radians(20))])
    for pan, tilt in [(0, 0), (12.5, -7.25), (-29.9, 29.9), (170, -80)]:
        assert ray_to_pan_tilt_deg(pan_tilt_to_ray(pan, tilt)) == pytest.approx((pan, tilt))
    r = camera_to_base(23, -11)
    assert r @ r.T == pytest.approx(np.eye(3))


def test_centring_matches_eyevla_formula_from_rest():
    u, v = 560.0, 70.0
    x, y = pixel_to_normalised(u, v, 640, 480)
    big_x = x * math.tan(math.radians(CAM.hfov_deg / 2))
    big_y = y * math.tan(math.radians(CAM.vfov_deg / 2))
    pan, tilt = centring_pan_tilt_deg(u, v, CAM)
    assert pan == pytest.approx(math.degrees(math.atan(big_x)))
    assert tilt == pytest.approx(math.degrees(math.atan(big_y / math.sqrt(1 + big_x ** 2))))
    # The separable shortcut would overshoot this off-centre target.
    assert math.degrees(math.atan(big_y)) > tilt + 0.5


def test_centring_from_posed_start_puts_target_on_axis():
    pose = (14.0, -9.0, 120.0)
    u, v = 80.0, 420.0
    dpan, dtilt = centring_pan_tilt_deg(u, v, CAM, pose)
    target = camera_to_base(pose[0], pose[1]) @ CAM.ray(u, v, pose[2])
    axis = pan_tilt_to_ray(pose[0] + dpan, pose[1] + dtilt)
    assert np.cross(target / np.linalg.norm(target), axis) == pytest.approx([0, 0, 0], abs=1e-12)


def test_view_homography_agrees_with_ray_maths():
    a, b = (3.0, -2.0, 50.0), (-8.0, 6.0, 300.0)
    h = view_homography(OFFSET_CAM, a, OFFSET_CAM, b)
    u, v = 222.0, 333.0
    p = h @ [u, v, 1.0]
    rel = camera_to_base(b[0], b[1]).T @ camera_to_base(a[0], a[1])
    expected = OFFSET_CAM.project(rel @ OFFSET_CAM.ray(u, v, 50), 300)
    assert (p[0] / p[2], p[1] / p[2]) == pytest.approx(expected)


def test_as_pose_accepts_tuples_and_pose_objects():
    mount_pose = namedtuple("Pose", "pan_deg tilt_deg zoom_units")(1.0, 2.0, 3.0)
    assert as_pose(mount_pose) == (1.0, 2.0, 3.0)
    assert as_pose([1, 2, 3]) == (1.0, 2.0, 3.0)
    for bad in [(1, 2), 5, (1, 2, float("nan"))]:
        with pytest.raises(ValueError, match=r"pose|finite"):
            as_pose(bad)


# ---------------------------------------------------------------------------------- bbox <-> action
boxes = st.tuples(st.floats(0, 600), st.floats(0, 440), st.floats(8, 200), st.floats(8, 200)).map(
    lambda t: (t[0], t[1], min(t[0] + t[2], 640.0), min(t[1] + t[3], 480.0))).filter(
    lambda b: b[2] - b[0] > 4 and b[3] - b[1] > 4)
poses = st.tuples(st.floats(-40, 40), st.floats(-25, 25), st.floats(0, 300))


@settings(max_examples=300, deadline=None)
@given(box=boxes, pose=poses, fill=st.floats(0.2, 0.7))
def test_bbox_action_round_trip_is_centred_and_sized(box, pose, fill):
    action = bbox_to_action(box, CAM, pose, fill=fill)
    assert action.zoom_units >= 0.0
    assert pose[2] + action.zoom_units <= CAM.zoom_max_units + 1e-9
    after = predict_bbox(box, action, CAM, pose)
    # The box's centre pixel lands exactly on the optical axis ...
    u, v, e = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2, 1e-3
    dot = predict_bbox((u - e, v - e, u + e, v + e), action, CAM, pose)
    assert (dot[0] + dot[2]) / 2 == pytest.approx(320, abs=1e-4)
    assert (dot[1] + dot[3]) / 2 == pytest.approx(240, abs=1e-4)
    # ... while the hull of the re-projected box is skewed by perspective: a large corner box from a
    # tilted pose (box=(0, 0, 191, 195), tilt -18°) lands 2% of the height off; 5% bounds it and
    # stays well inside the completion criterion's 10%.
    cu, cv = (after[0] + after[2]) / 2, (after[1] + after[3]) / 2
    assert abs(cu - 320) < 0.05 * 640 and abs(cv - 240) < 0.05 * 480
    achieved = larger_side_fill(after, 640, 480)
    if action.zoom_units == 0.0:
        assert achieved >= fill - 1e-9  # already big enough: zoom only increases
    elif pose[2] + action.zoom_units >= CAM.zoom_max_units - 1e-9:
        assert achieved <= fill + 1e-9  # lens at its end
    else:
        assert achieved == pytest.approx(fill, rel=1e-6)


@settings(max_examples=200, deadline=None)
@given(box=boxes, pose=poses)
def test_default_fill_meets_completion_when_zoom_allows(box, pose):
    action = bbox_to_action(box, CAM, pose)
    after = predict_bbox(box, action, CAM, pose)
    verdict = completion(after, 640, 480)
    assert verdict.centred and verdict.inside
    if larger_side_fill(after, 640, 480) >= COMPLETION_MIN_FILL:
        assert verdict.ok


@pytest.mark.parametrize("cam", [CAM, OFFSET_CAM])
def test_large_fill_never_pushes_the_box_out_of_the_frame(cam):
    w, h = cam.width_px, cam.height_px
    box = (w / 2 - 50, h / 2 - 45, w / 2 + 50, h / 2 + 45)  # larger side: the width, but h/H > w/W
    action = bbox_to_action(box, cam, fill=0.95)
    after = predict_bbox(box, action, cam)
    assert action.zoom_units > 0
    assert after[0] >= -1e-6 and after[1] >= -1e-6 and after[2] <= w + 1e-6 and after[3] <= h + 1e-6
    assert max(-after[0], -after[1], after[2] - w, after[3] - h) == pytest.approx(0.0, abs=1e-6)  # touches


def test_round_trip_with_offset_camera_lands_on_principal_point():
    box = (40.0, 30.0, 90.0, 70.0)
    pose = (5.0, 3.0, 100.0)
    action = bbox_to_action(box, OFFSET_CAM, pose, fill=0.5)
    after = predict_bbox(box, action, OFFSET_CAM, pose)
    centre = ((after[0] + after[2]) / 2, (after[1] + after[3]) / 2)
    assert centre == pytest.approx(OFFSET_CAM.principal_point_px, abs=3.0)
    assert larger_side_fill(after, 800, 600) == pytest.approx(0.5)


def test_survives_codec_rounding():
    box = (520.0, 40.0, 560.0, 80.0)
    exact = bbox_to_action(box, CAM)
    coded = DEFAULT_VOCABULARY.decode(DEFAULT_VOCABULARY.encode(exact))
    assert completion(predict_bbox(box, coded, CAM), 640, 480).ok


def test_centred_box_only_zooms_and_big_box_does_not_zoom_out():
    centred = (300.0, 225.0, 340.0, 255.0)  # 40 px wide: 0.0625 of the frame
    action = bbox_to_action(centred, CAM, fill=0.5)
    assert action.pan_deg == pytest.approx(0.0, abs=1e-12) and action.tilt_deg == pytest.approx(0, abs=1e-12)
    assert CAM.magnification(action.zoom_units) == pytest.approx(8.0)
    big = (20.0, 20.0, 620.0, 460.0)
    assert bbox_to_action(big, CAM, (0, 0, 200)).zoom_units == 0.0


def test_tiny_box_clips_to_zoom_range():
    action = bbox_to_action((319.0, 239.0, 321.0, 241.0), CAM, (0, 0, 900))
    assert action.zoom_units == pytest.approx(100.0)


def test_predict_bbox_pure_zoom_scales_about_principal_point():
    box = (100.0, 100.0, 200.0, 150.0)
    after = predict_bbox(box, Action(0, 0, 90), CAM)  # m: 1 -> 2
    assert after == pytest.approx((320 - 440, 240 - 280, 320 - 240, 240 - 180))


@pytest.mark.parametrize(("box", "match"), [
    ((10, 10, 5, 20), "inverted"),
    ((10, 10, 20), r"\(x1, y1, x2, y2\)"),
    ((0, 0, float("nan"), 4), "finite"),
    ((0, 0, 5000, 4000), "another image size"),
])
def test_bad_boxes_are_refused(box, match):
    with pytest.raises(ValueError, match=match):
        bbox_to_action(box, CAM)


def test_bad_fill_is_refused():
    with pytest.raises(ValueError, match="fill"):
        bbox_to_action((0, 0, 10, 10), CAM, fill=0.0)


# ---------------------------------------------------------------------------------- pseudo-labels
def test_pseudo_label_quantities():
    label = pseudo_label((480, 0, 640, 120), 640, 480)  # a quarter-size box in the top-right corner
    assert label.centre == pytest.approx((0.75, 0.75))
    assert label.w1 == pytest.approx(1 / 16)
    assert label.w2 == pytest.approx(1.0)  # same aspect as the frame: the crop fills it exactly
    assert label.ratio == pytest.approx(1 / 16)
    assert label.linear_magnification == pytest.approx(4.0)


def test_pseudo_label_non_frame_aspect_box():
    label = pseudo_label((0, 200, 320, 280), 640, 480)  # 320x80: width binds, 2x crop
    assert label.centre == pytest.approx((-0.5, 0.0))
    assert label.w1 == pytest.approx(320 * 80 / (640 * 480))
    assert label.w2 == pytest.approx(640 * 160 / (640 * 480))
    assert label.linear_magnification == pytest.approx(2.0)


def test_completion_criterion_edges():
    assert completion((208, 156, 432, 324), 640, 480).ok  # 224/640 = 0.35 exactly, centred
    assert not completion((208, 156, 431, 324), 640, 480).magnified
    assert not completion((-1, 100, 300, 380), 640, 480).inside
    off = completion((208 + 65, 156, 432 + 65, 324), 640, 480)  # centre 65 px right: > 64 = 10%
    assert off.inside and off.magnified and not off.centred
    tall = completion((300, 30, 340, 450), 640, 480)  # larger side is the height: 420/480
    assert tall.fill == pytest.approx(420 / 480)


def test_opencv_homography_keeps_pixel_centres_right():
    """A 2x zoom about the frame centre, warped by OpenCV: a square's brightness centroid lands where
    the continuous-pixel maths puts it (index = continuous - 0.5), not half a pixel off."""
    import cv2

    small = CameraModel(width_px=64, height_px=48, zoom_table=((0, 1.0), (10, 2.0)))
    img = np.zeros((48, 64), np.float32)
    img[20:22, 28:30] = 1.0  # continuous x in [28, 30], y in [20, 22]: centre (29, 21)
    h = view_homography(small, (0, 0, 0), small, (0, 0, 10))
    out = cv2.warpPerspective(img, opencv_homography(h), (64, 48), flags=cv2.INTER_LINEAR)
    ys, xs = np.mgrid[0:48, 0:64]
    centroid = ((out * xs).sum() / out.sum(), (out * ys).sum() / out.sum())
    expected = (32 + 2 * (29 - 32) - 0.5, 24 + 2 * (21 - 24) - 0.5)
    assert centroid == pytest.approx(expected, abs=0.05)


def test_centring_pans_the_short_way_round():
    # At pan 170° a target 25° to the right sits at base pan 195° = -165°: the action is +25°, not -335°.
    u = 320 + 320 * math.tan(math.radians(25)) / math.tan(math.radians(29))
    dpan, dtilt = centring_pan_tilt_deg(u, 240, CAM, (170.0, 0.0, 0.0))
    assert dpan == pytest.approx(25.0) and dtilt == pytest.approx(0.0, abs=1e-9)
    dpan, _ = centring_pan_tilt_deg(640 - u, 240, CAM, (-170.0, 0.0, 0.0))
    assert dpan == pytest.approx(-25.0)


def test_gimbal_formulas_meet_completion_where_the_separable_shortcut_does_not():
    """EYEVLA.md: actions from the gimbal formulas centre every random target; tilt = atan(Y) misses
    some off-centre ones under the same yaw-then-pitch rotation."""
    rng = np.random.default_rng(0)
    gimbal_ok = separable_ok = 0
    n = 300
    for _ in range(n):
        w, h = rng.uniform(20, 80, 2)
        cx, cy = rng.uniform(w / 2, 640 - w / 2), rng.uniform(h / 2, 480 - h / 2)
        box = (cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2)
        exact = DEFAULT_VOCABULARY.clamp(bbox_to_action(box, CAM))  # zoom may reach the lens end, 1000
        action = DEFAULT_VOCABULARY.decode(DEFAULT_VOCABULARY.encode(exact))
        y = pixel_to_normalised(cx, cy, 640, 480)[1] * math.tan(math.radians(CAM.vfov_deg / 2))
        separable = Action(action.pan_deg, math.degrees(math.atan(y)), action.zoom_units)
        gimbal_ok += completion(predict_bbox(box, action, CAM), 640, 480).ok
        separable_ok += completion(predict_bbox(box, separable, CAM), 640, 480).ok
    assert gimbal_ok == n
    assert separable_ok < 0.95 * n
