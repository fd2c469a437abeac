"""The virtual PTZ camera and its scenes: rendering, truth parameters, target boxes, completion."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from edge.actions import DEFAULT_VOCABULARY
from edge.camera.open import open_camera
from edge.frames import CameraError
from edge.geometry import CameraModel, bbox_to_action, camera_to_base
from edge.sim.scene import Scene, SceneError, SceneObject, generate_scene
from edge.sim.virtual_camera import VirtualPTZCamera, parse_sim_spec

SPEC = "sim:generate?seed=1&hfov=60&units_per_x=85&cx=4&cy=-3&w=640&h=480"


@pytest.fixture(scope="module")
def cam() -> VirtualPTZCamera:
    return open_camera(SPEC)


# ---------------------------------------------------------------------------------- the spec
def test_spec_sets_the_truth_camera(cam):
    model = cam.camera_model
    assert model.hfov_deg == 60.0
    assert model.magnification(85) == pytest.approx(2.0)
    assert model.principal_point_px == (324.0, 237.0)
    assert (model.width_px, model.height_px) == (640, 480)
    frame = cam.read_latest()
    assert frame.image.shape == (480, 640, 3) and frame.image.dtype == np.uint8
    assert frame.pose == (0.0, 0.0, 0.0)


def test_spec_parsing():
    assert parse_sim_spec("sim:") == ("generate", {})
    assert parse_sim_spec("sim:a/b.png?noise=2&seed=3") == ("a/b.png", {"noise": 2.0, "seed": 3})


@pytest.mark.parametrize(("spec", "match"), [
    ("sim:generate?hfvo=58", "unknown key 'hfvo'"),
    ("sim:generate?hfov=wide", "hfov='wide' is not a valid float"),
    ("sim:generate?seed=1.5", "seed='1.5' is not a valid int"),
    ("sim:generate?hfov=200", "hfov_deg"),
    ("sim:generate?units_per_x=0", "units_per_x"),
    ("sim:generate?noise=-1", "noise"),
    ("sim:generate?scene_hfov=90", "scene_hfov is for image scenes"),
])
def test_bad_spec_is_a_clear_error(spec, match):
    with pytest.raises(ValueError, match=match):
        open_camera(spec)


def test_missing_and_broken_scene_files(tmp_path):
    with pytest.raises(SceneError, match="does not exist"):
        open_camera(f"sim:{tmp_path / 'nope.png'}")
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"\x89PNG\r\n\x1a\n not really a png")
    with pytest.raises(SceneError, match="could not be decoded"):
        open_camera(f"sim:{broken}")
    bad_meta = tmp_path / "meta.png"
    cv2.imwrite(str(bad_meta), np.zeros((10, 10, 3), np.uint8))
    bad_meta.with_suffix(".json").write_text('{"objects": [{"label": "pen"}]}')
    with pytest.raises(SceneError, match="malformed"):
        open_camera(f"sim:{bad_meta}")


# ---------------------------------------------------------------------------------- rendering
def _coordinate_scene(hfov_deg: float = 120.0) -> Scene:
    """A scene whose colour encodes its own pixel coordinates: B = u/W, G = v/H (×255)."""
    h, w = 300, 400
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = np.round((u + 0.5) / w * 255)
    img[..., 1] = np.round((v + 0.5) / h * 255)
    return Scene(img, hfov_deg)


@pytest.mark.parametrize("pose", [(0, 0, 0), (20, 0, 0), (0, -15, 0), (-25, 12, 150), (10, 10, 400)])
def test_rendering_follows_the_gimbal(pose):
    """Each rendered pixel shows the scene point the gimbal maths says it sees (independent of the
    homography code): a pixel's ray, turned by the pose into the base frame, projected into the scene."""
    scene = _coordinate_scene()
    truth = CameraModel(hfov_deg=50, width_px=160, height_px=120, offset_x_px=3, offset_y_px=-2)
    cam = VirtualPTZCamera(scene, truth)
    cam.pose = pose
    frame = cam.read().astype(float)
    scene_cam = scene.camera_model()
    rot = camera_to_base(pose[0], pose[1])
    for u, v in [(10.5, 10.5), (80.5, 60.5), (150.5, 100.5), (30.5, 110.5)]:
        su, sv = scene_cam.project(rot @ truth.ray(u, v, pose[2]), 0)
        b, g = frame[int(v), int(u), 0], frame[int(v), int(u), 1]
        assert b == pytest.approx(su / scene.width_px * 255, abs=1.5)
        assert g == pytest.approx(sv / scene.height_px * 255, abs=1.5)


def test_pan_right_moves_the_view_right():
    scene = _coordinate_scene()
    cam = VirtualPTZCamera(scene, CameraModel(width_px=160, height_px=120))
    centre_blue = cam.render((0, 0, 0))[60, 80, 0]
    assert cam.render((10, 0, 0))[60, 80, 0] > centre_blue + 10  # looking right: larger scene u
    assert cam.render((0, 10, 0))[60, 80, 1] < cam.render((0, 0, 0))[60, 80, 1] - 10  # up: smaller v


def test_generated_scene_covers_the_pan_tilt_range_and_is_textured(cam):
    width, height = cam.scene.width_px, cam.scene.height_px
    for pose in [(30, 20, 0), (-30, 20, 0), (30, -20, 0), (-30, -20, 0)]:
        # Every frame pixel (the border is enough: the view is convex) comes from inside the scene.
        edge = np.linspace(0, 1, 17)
        us = np.concatenate([edge * 640, edge * 640, np.zeros(17), np.full(17, 640.0)])
        vs = np.concatenate([np.zeros(17), np.full(17, 480.0), edge * 480, edge * 480])
        pts = np.linalg.inv(cam.homography(pose)) @ np.vstack([us, vs, np.ones_like(us)])
        su, sv = pts[0] / pts[2], pts[1] / pts[2]
        assert (pts[2] > 0).all() and su.min() >= 0 and sv.min() >= 0, pose
        assert su.max() <= width and sv.max() <= height, pose
    gray = cv2.cvtColor(cam.render((0, 0, 0)), cv2.COLOR_BGR2GRAY).astype(np.float32)
    grad = np.hypot(cv2.Sobel(gray, cv2.CV_32F, 1, 0), cv2.Sobel(gray, cv2.CV_32F, 0, 1))
    assert (grad > 20).mean() > 0.3  # texture almost everywhere, for phase correlation and features
    orb = cv2.ORB_create(500)
    assert len(orb.detect(gray.astype(np.uint8), None)) > 300


def test_generated_scene_is_deterministic_and_has_small_far_objects():
    a, b, c = (generate_scene(seed, n_objects=6, scale=0.5) for seed in (3, 3, 4))
    assert np.array_equal(a.image, b.image) and a.objects == b.objects
    assert a.objects != c.objects
    cam = VirtualPTZCamera(a)
    boxes = cam.targets((0, 0, 0))
    assert len(boxes) == 6
    small_far = 0
    for label, box in boxes.items():
        assert box is not None and box[0] >= 0 and box[1] >= 0 and box[2] <= 640 and box[3] <= 480, label
        side_px = max(box[2] - box[0], box[3] - box[1])  # 4° is about 40 px here (48 off-centre)
        centre = ((box[0] + box[2]) / 2 - 320, (box[1] + box[3]) / 2 - 240)
        if side_px <= 48 and abs(centre[0]) > 150 and abs(centre[1]) > 80:
            small_far += 1
    assert small_far >= 2


@pytest.mark.parametrize("start", [(0.0, 0.0, 0.0), (4.0, -3.0, 40.0)])
def test_geometric_action_centres_and_magnifies_every_object(cam, start):
    """Render at a pose; move by the geometric action that centres each object: it is then centred
    and magnified per the completion criterion, also after the codec's rounding."""
    model = cam.camera_model
    for label in cam.targets(start):
        box = cam.target_box(label, start)
        action = bbox_to_action(box, model, start)
        coded = DEFAULT_VOCABULARY.decode(DEFAULT_VOCABULARY.encode(DEFAULT_VOCABULARY.clamp(action)))
        after = (start[0] + coded.pan_deg, start[1] + coded.tilt_deg, start[2] + coded.zoom_units)
        verdict = cam.score(label, after)
        assert verdict.ok, (label, box, coded, verdict)
        assert not cam.score(label, start).ok


def test_rendered_after_frame_shows_the_object_where_reported():
    """The reported box and the pixels agree: a plain object's colour fills its reported box."""
    base = np.full((600, 800, 3), 30, np.uint8)
    base[280:300, 500:530] = (0, 0, 255)  # a small red card right of centre
    scene = Scene(base, 120.0, (SceneObject("card", (500.0, 280.0, 530.0, 300.0)),))
    cam = VirtualPTZCamera(scene, CameraModel(offset_x_px=5, offset_y_px=2))
    before = cam.target_box("card")
    action = bbox_to_action(before, cam.camera_model)
    cam.pose = (action.pan_deg, action.tilt_deg, action.zoom_units)
    img = cam.read()
    x1, y1, x2, y2 = cam.target_box("card")
    red = (img[..., 2] > 142) & (img[..., 0] < 80)  # more than half-way from background to red
    ys, xs = np.nonzero(red)
    assert xs.min() == pytest.approx(x1, abs=2) and xs.max() == pytest.approx(x2, abs=2)
    assert ys.min() == pytest.approx(y1, abs=2) and ys.max() == pytest.approx(y2, abs=2)
    assert cam.score("card").ok


def test_pose_source_drives_the_view_and_zoom_stops_at_the_lens_end():
    poses = iter([(5.0, 1.0, 2000.0)])

    class MountPose:  # the firmware bridge's Pose shape
        pan_deg, tilt_deg, zoom_units = 5.0, 1.0, 2000.0

    cam = VirtualPTZCamera(generate_scene(2, n_objects=2, scale=0.5), pose_source=lambda: next(poses))
    assert cam.read_latest().pose == (5.0, 1.0, 1000.0)
    cam.pose_source = MountPose
    assert cam.current_pose() == (5.0, 1.0, 1000.0)


def test_failing_pose_source_is_a_camera_error():
    def broken():
        raise OSError("port closed")

    cam = VirtualPTZCamera(generate_scene(2, n_objects=2, scale=0.5), pose_source=broken)
    with pytest.raises(CameraError, match=r"pose source failed.*port closed"):
        cam.read_latest()


def test_noise_and_blur():
    scene = generate_scene(2, n_objects=2, scale=0.5)
    clean = VirtualPTZCamera(scene).read().astype(float)
    noisy = VirtualPTZCamera(scene, noise=4.0, seed=1)
    a, b = noisy.read().astype(float), noisy.read().astype(float)
    assert np.std(a - clean) == pytest.approx(4.0, rel=0.15)
    assert not np.array_equal(a, b)  # fresh noise every frame
    blurred = VirtualPTZCamera(scene, blur=2.0).read().astype(float)
    assert np.abs(np.diff(blurred, axis=1)).mean() < 0.6 * np.abs(np.diff(clean, axis=1)).mean()


def test_scene_save_and_load_through_the_spec(tmp_path):
    scene = generate_scene(5, n_objects=3, scale=0.5)
    path = scene.save(tmp_path / "scene.png")
    cam = open_camera(f"sim:{path}?hfov=58")
    assert cam.scene.objects == scene.objects and cam.scene.hfov_deg == scene.hfov_deg
    direct = VirtualPTZCamera(scene, CameraModel(hfov_deg=58))
    for label, box in direct.targets((3, 2, 50)).items():
        assert cam.targets((3, 2, 50))[label] == pytest.approx(box)
    assert np.array_equal(cam.render((3, 2, 50)), direct.render((3, 2, 50)))
    with pytest.raises(ValueError, match="no object 'nothing' in the scene; it has"):
        cam.target_box("nothing")


def test_object_behind_the_camera_has_no_box():
    scene = _coordinate_scene()
    scene = Scene(scene.image, scene.hfov_deg, (SceneObject("x", (190.0, 140.0, 210.0, 160.0)),))
    cam = VirtualPTZCamera(scene)
    assert cam.targets((180, 0, 0)) == {"x": None}
    with pytest.raises(ValueError, match="behind the camera"):
        cam.target_box("x", (180, 0, 0))
    assert math.isfinite(cam.target_box("x", (0, 0, 0))[0])
