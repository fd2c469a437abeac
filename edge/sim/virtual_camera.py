"""The virtual PTZ camera: renders the view a mount pose sees of a scene, with known target boxes.

The truth camera (a `CameraModel`: FOV at zoom 0, frame size, zoom curve, optical-centre offset) looks
at a `Scene` from the pose that `pose_source()` returns (pan_deg, tilt_deg, zoom_units): the mock
firmware's physical pose, a real mount's position, or a pose set by hand. A pose is a rotation about
the camera centre (pan, then tilt about the panned axis: the gimbal of `edge.geometry`), so the view
is one homography of the scene image. Zoom beyond the lens's table is held at its end stop.

Source strings (`open_camera("sim:…")`):

    sim:generate?seed=1&objects=8           a generated, textured scene with labelled objects
    sim:scene.png?hfov=58&units_per_x=85    a scene image (+ scene.json with its FOV and objects)
    sim:board.json?distance=1.2             a printed calibration board (the .json that
                                            `eyevla-edge calibrate target` writes, naming its image
                                            and width_mm) facing the mount at `distance` metres

Keys: hfov, vfov (truth FOV at zoom 0, degrees), w, h (frame pixels), units_per_x (zoom units per 1x
of magnification), zoom_max (units), cx, cy (principal point minus frame centre, pixels, right/down),
noise (Gaussian sigma, grey levels), blur (Gaussian sigma, pixels), seed, objects, scene_scale
(generated scenes), flavour (generated scenes: textured, the default, or appearance: each label its
own colour and shape), scene_hfov (image scenes), distance (board scenes, metres; default 1), k1 (radial
lens distortion, OpenCV's model x_d = x_u·(1 + k1·r²) in normalised coordinates, at every zoom; the
target boxes ignore it).
"""

from __future__ import annotations

import functools
import threading
import time
from collections.abc import Callable
from typing import Any
from urllib.parse import parse_qsl

import cv2
import numpy as np

from edge.frames import DEFAULT_TIMEOUT_S, CameraError, Frame, FrameSource
from edge.geometry import (
    DEFAULT_HFOV_DEG,
    DEFAULT_UNITS_PER_X,
    DEFAULT_ZOOM_MAX_UNITS,
    BBox,
    CameraModel,
    Completion,
    Pose,
    as_pose,
    completion,
    linear_zoom_table,
    opencv_homography,
    view_homography,
)
from edge.sim.scene import Scene, SceneError, board_scene, generate_scene

SPEC_KEYS: dict[str, type] = {
    "hfov": float, "vfov": float, "w": int, "h": int, "units_per_x": float, "zoom_max": float,
    "cx": float, "cy": float, "noise": float, "blur": float, "seed": int, "objects": int,
    "scene_scale": float, "scene_hfov": float, "distance": float, "k1": float, "flavour": str,
}


@functools.lru_cache(maxsize=4)
def _generated(seed: int, n_objects: int, scale: float, flavour: str = "textured") -> Scene:
    """Generated scenes are cached (read-only images): several sources of one seed share one."""
    scene = generate_scene(seed, n_objects=n_objects, scale=scale, flavour=flavour)
    scene.image.flags.writeable = False
    return scene


def _board(path: str, distance_m: float, seed: int) -> Scene:
    """A board scene from a board description (.json with `image` and `width_mm`)."""
    import json
    from pathlib import Path

    desc = Path(path)
    try:
        meta = json.loads(desc.read_text(encoding="utf-8"))
        image_path = desc.with_name(str(meta["image"]))
        width_mm = float(meta["width_mm"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise SceneError(f"board {desc} cannot be read ({exc}): write it with "
                         f"`eyevla-edge calibrate target --out board.png`") from None
    image = cv2.imread(str(image_path), cv2.IMREAD_COLOR)
    if image is None:
        raise SceneError(f"board image {image_path} (named in {desc}) is missing or not an image")
    return board_scene(image, width_mm, distance_m, seed=seed)


def parse_sim_spec(spec: str) -> tuple[str, dict[str, Any]]:
    """Split `sim:<scene>?k=v&…` into the scene part ("generate" when empty) and typed options.

    ValueError names an unknown key (listing the known ones) or a value of the wrong type.
    """
    if not spec.startswith("sim:"):
        raise ValueError(f"virtual camera spec {spec!r} must start with 'sim:'")
    body = spec[len("sim:"):]
    scene, _, query = body.partition("?")
    options: dict[str, Any] = {}
    for key, raw in parse_qsl(query, keep_blank_values=True, strict_parsing=False):
        if key not in SPEC_KEYS:
            raise ValueError(f"virtual camera {spec!r}: unknown key {key!r}; known keys: {sorted(SPEC_KEYS)}")
        try:
            options[key] = SPEC_KEYS[key](raw)
        except ValueError:
            raise ValueError(f"virtual camera {spec!r}: {key}={raw!r} is not a valid "
                             f"{SPEC_KEYS[key].__name__}") from None
    return (scene or "generate", options)


def camera_model_from_options(opt: dict[str, Any]) -> CameraModel:
    """The truth camera a spec's options describe (`parse_sim_spec`'s second value); defaults for
    the keys it lacks."""
    return CameraModel(
        hfov_deg=opt.get("hfov", DEFAULT_HFOV_DEG), vfov_deg=opt.get("vfov"),
        width_px=opt.get("w", 640), height_px=opt.get("h", 480),
        zoom_table=linear_zoom_table(opt.get("units_per_x", DEFAULT_UNITS_PER_X),
                                     opt.get("zoom_max", DEFAULT_ZOOM_MAX_UNITS)),
        offset_x_px=opt.get("cx", 0.0), offset_y_px=opt.get("cy", 0.0))


class VirtualPTZCamera(FrameSource):
    """Renders `scene` as the truth `camera` sees it at `pose_source()` (or at `self.pose`).

    `noise`: Gaussian sensor noise sigma in grey levels (fresh each frame, seeded by `seed`); `blur`:
    Gaussian blur sigma in pixels. `targets()` / `target_box()` give the scene's objects in frame
    pixels at a pose, `score()` EYEVLA.md's completion criterion.
    """

    def __init__(self, scene: Scene, camera: CameraModel | None = None, *,
                 pose_source: Callable[[], Any] | None = None, noise: float = 0.0, blur: float = 0.0,
                 seed: int = 0, name: str = "virtual camera", k1: float = 0.0):
        if noise < 0 or blur < 0:
            raise ValueError(f"noise ({noise}) and blur ({blur}) must be >= 0")
        if not -0.5 <= k1 <= 0.5:
            raise ValueError(f"k1 ({k1}) must lie in [-0.5, 0.5] (radial distortion)")
        self.k1 = float(k1)
        self._distortion_maps: dict[float, tuple[np.ndarray, np.ndarray, int]] = {}
        self.scene = scene
        self.camera_model = camera if camera is not None else CameraModel()
        self.pose_source = pose_source
        self.noise = float(noise)
        self.blur = float(blur)
        self.name = name
        self.pose: Pose = (0.0, 0.0, 0.0)  # used when there is no pose_source
        self._scene_camera = scene.camera_model()
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self._seq = 0

    @classmethod
    def from_spec(cls, spec: str, pose_source: Callable[[], Any] | None = None,
                  camera: CameraModel | None = None) -> VirtualPTZCamera:
        """Build from a `sim:` source string (see the module docstring). `camera`, when given, is the
        truth model and the spec's camera keys must be absent."""
        scene_part, opt = parse_sim_spec(spec)
        seed = opt.get("seed", 0)
        camera_keys = {"hfov", "vfov", "w", "h", "units_per_x", "zoom_max", "cx", "cy"} & set(opt)
        if camera is not None and camera_keys:
            raise ValueError(f"virtual camera {spec!r}: give the camera model or the keys "
                             f"{sorted(camera_keys)}, not both")
        if camera is None:  # checked before the (slower) scene is built or read
            camera = camera_model_from_options(opt)
        if opt.get("noise", 0.0) < 0 or opt.get("blur", 0.0) < 0:
            raise ValueError(f"virtual camera {spec!r}: noise and blur must be >= 0")
        if scene_part == "generate":
            if "scene_hfov" in opt:
                raise ValueError(f"virtual camera {spec!r}: scene_hfov is for image scenes; a generated "
                                 f"scene has its own")
            scene = _generated(seed, opt.get("objects", 8), opt.get("scene_scale", 1.0),
                               opt.get("flavour", "textured"))
        elif scene_part.endswith(".json"):
            scene = _board(scene_part, opt.get("distance", 1.0), seed)
        else:
            for key in ("objects", "scene_scale", "flavour"):
                if key in opt:
                    raise ValueError(f"virtual camera {spec!r}: {key} is only for sim:generate")
            scene = Scene.load(scene_part, hfov_deg=opt.get("scene_hfov"))
        return cls(scene, camera, pose_source=pose_source, noise=opt.get("noise", 0.0),
                   blur=opt.get("blur", 0.0), seed=seed, name=f"virtual camera {spec!r}",
                   k1=opt.get("k1", 0.0))

    # ------------------------------------------------------------------ poses and projections
    def current_pose(self) -> Pose:
        """The pose to render: from `pose_source()` (or `self.pose`), zoom held inside the lens's range."""
        if self.pose_source is None:
            raw: Any = self.pose
        else:
            try:
                raw = self.pose_source()
            except Exception as exc:
                raise CameraError(f"{self.name}: its pose source failed ({type(exc).__name__}: {exc}); "
                                  f"check the mount connection") from exc
        pan, tilt, zoom = as_pose(raw)
        return (pan, tilt, min(max(zoom, 0.0), self.camera_model.zoom_max_units))

    def _pose_or_current(self, pose: Any) -> Pose:
        if pose is None:
            return self.current_pose()
        pan, tilt, zoom = as_pose(pose)
        return (pan, tilt, min(max(zoom, 0.0), self.camera_model.zoom_max_units))

    def homography(self, pose: Any = None) -> np.ndarray:
        """3×3 map from scene pixels to frame pixels at `pose` (default: the current pose)."""
        return view_homography(self._scene_camera, (0.0, 0.0, 0.0), self.camera_model,
                               self._pose_or_current(pose))

    def scene_box_to_frame(self, box_px: BBox, pose: Any = None) -> BBox | None:
        """A box in scene pixels as the bounding box of its projection into the frame at `pose`
        (unclipped: it may lie partly or wholly outside the frame); None if it is behind the camera."""
        h = self.homography(pose)
        x1, y1, x2, y2 = box_px
        pts = h @ np.array([[x1, x2, x2, x1], [y1, y1, y2, y2], [1.0, 1.0, 1.0, 1.0]])
        if np.any(pts[2] <= 1e-9):
            return None
        us, vs = pts[0] / pts[2], pts[1] / pts[2]
        return (float(us.min()), float(vs.min()), float(us.max()), float(vs.max()))

    def targets(self, pose: Any = None) -> dict[str, BBox | None]:
        """Every scene object's box in frame pixels at `pose` (default: current), by label."""
        pose = self._pose_or_current(pose)
        return {o.label: self.scene_box_to_frame(o.box_px, pose) for o in self.scene.objects}

    def target_box(self, label: str, pose: Any = None) -> BBox:
        """One object's box in frame pixels at `pose`; ValueError if unknown or behind the camera."""
        box = self.scene_box_to_frame(self.scene.object(label).box_px, pose)
        if box is None:
            raise ValueError(f"object {label!r} is behind the camera at pose {self._pose_or_current(pose)}")
        return box

    def score(self, label: str, pose: Any = None) -> Completion:
        """EYEVLA.md's automatic completion criterion for object `label` at `pose` (default: current)."""
        return completion(self.target_box(label, pose), self.camera_model.width_px,
                          self.camera_model.height_px)

    # ------------------------------------------------------------------ frames
    def render(self, pose: Any = None) -> np.ndarray:
        """The BGR frame at `pose` (default: the current pose), noise and blur applied. Outside the
        scene image, and wherever the view looks away from the scene's plane, is black."""
        pose = self._pose_or_current(pose)
        size = (self.camera_model.width_px, self.camera_model.height_px)
        if self.k1:
            img = self._render_distorted(pose)
        else:
            img = self._warp(opencv_homography(self.homography(pose)), size)
        if self.blur > 0:
            img = cv2.GaussianBlur(img, (0, 0), self.blur)
        if self.noise > 0:
            with self._lock:
                grain = self._rng.standard_normal(img.shape, dtype=np.float32) * self.noise
            img = np.clip(img.astype(np.float32) + grain, 0, 255).astype(np.uint8)
        return img

    def _warp(self, h_cv: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        """The scene image seen through `h_cv` (scene -> frame, OpenCV pixels) into a `size` frame. The
        scene is a plane in front of the scene camera: a frame pixel whose ray meets that plane behind
        the camera (a pan past 90°) shows background, not the mirrored scene a homography would give."""
        img = cv2.warpPerspective(self.scene.image, h_cv, size, flags=cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
        # The third row of the inverse gives each frame pixel's ray depth in the scene camera (its
        # sign, as view_homography keeps the intrinsics' [0, 0, 1] rows); it is linear in (u, v).
        a, b, c = np.linalg.inv(h_cv)[2]
        w, hgt = size
        corners = [a * u + b * v + c for u in (0, w - 1) for v in (0, hgt - 1)]
        if min(corners) > 1e-9:
            return img  # the whole frame looks at the scene's side of the plane
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(hgt, dtype=np.float64))
        img[(a * u + b * v + c) <= 1e-9] = 0
        return img

    def _render_distorted(self, pose: Pose) -> np.ndarray:
        """The ideal view rendered with a border, then resampled through the radial distortion."""
        map_x, map_y, pad = self._distortion_map(pose[2])
        w, h = self.camera_model.width_px, self.camera_model.height_px
        shift = np.array([[1.0, 0.0, pad], [0.0, 1.0, pad], [0.0, 0.0, 1.0]])
        ideal = self._warp(shift @ opencv_homography(self.homography(pose)), (w + 2 * pad, h + 2 * pad))
        return cv2.remap(ideal, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

    def _distortion_map(self, zoom: float) -> tuple[np.ndarray, np.ndarray, int]:
        """For each (distorted) frame pixel, where it lies in the padded ideal view (cached per zoom)."""
        key = round(zoom, 6)
        if key not in self._distortion_maps:
            cam = self.camera_model
            w, h = cam.width_px, cam.height_px
            pad = max(w, h) // 4
            (fx, fy), (pu, pv) = cam.focal_px(zoom), cam.principal_point_px
            k = np.array([[fx, 0.0, pu], [0.0, fy, pv], [0.0, 0.0, 1.0]])  # OpenCV's (y down)
            grid = np.stack(np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)), -1)
            ideal = cv2.undistortPoints(grid.reshape(-1, 1, 2), k, np.array([self.k1, 0.0, 0.0, 0.0]),
                                        P=k).reshape(h, w, 2)
            if len(self._distortion_maps) > 64:
                self._distortion_maps.clear()
            self._distortion_maps[key] = ((ideal[..., 0] + pad).astype(np.float32),
                                          (ideal[..., 1] + pad).astype(np.float32), pad)
        return self._distortion_maps[key]

    def read_latest(self, max_age_ms: float | None = None, timeout_s: float = DEFAULT_TIMEOUT_S) -> Frame:
        """A frame rendered now at the current pose (always fresh); the pose is in `Frame.pose`."""
        pose = self.current_pose()
        image = self.render(pose)
        with self._lock:
            self._seq += 1
            seq = self._seq
        return Frame(image, time.monotonic(), seq, pose)
