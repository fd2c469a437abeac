"""Scenes for the virtual PTZ camera: a wide image of the world plus labelled objects with known boxes.

A scene image is a pinhole picture of the world taken from the mount's base pose (pan 0, tilt 0,
zoom 0), square pixels, optical centre at the image centre, spanning `hfov_deg` horizontally. Any
view of the mount is then a homography of it (`edge.geometry.view_homography`). Objects are
axis-aligned boxes in scene pixels; the virtual camera projects them into each frame.

`board_scene(board, width_mm, distance_m)` puts a printed calibration board in a generated room.
`generate_scene(seed)` paints a textured scene (multi-scale noise plus many small shapes, so phase
correlation and feature matching have something to hold on to) wide enough that pans of ±30° and tilts
of ±20° from the centre stay inside it at zoom 0 (for a 4:3 camera of up to 65° HFOV), with labelled
objects, some small and far from the centre. `Scene.save(path.png)` writes the image plus `path.json`
(FOV and objects), which `Scene.load(path.png)` and the `sim:path.png` camera source read back.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from edge.geometry import BBox, CameraModel, pan_tilt_to_ray

# Wide enough for every pixel of a 4:3 view of up to 65° HFOV at pan ±30°, tilt ±20°, zoom 0
# (|X/Z| <= 2.66, |Y/Z| <= 2.24 in the base frame; tan(71°) = 2.90, tan(68°) = 2.48).
GENERATED_HFOV_DEG = 142.0
GENERATED_VFOV_DEG = 136.0
DEFAULT_FILE_SCENE_HFOV_DEG = 136.0
LABELS = ("pen", "cup", "book", "phone", "bottle", "clock", "plant", "remote", "mug", "lamp", "sign",
          "keys", "wallet", "card", "badge", "box")
# Scene flavours: "textured" (random card colours, the default) or "appearance" (each label always has
# its own colour and shape, so a small vision tower can tell objects apart without reading the label).
FLAVOURS = ("textured", "appearance")
_APPEARANCE_COLOURS = ((40, 40, 230), (230, 90, 30), (40, 200, 40), (0, 220, 240), (220, 40, 220),
                       (240, 240, 240), (0, 140, 255), (120, 40, 120))  # BGR: red, blue, green, yellow, ...
_APPEARANCE_SHAPES = ("circle", "square", "triangle", "diamond", "cross")
# Label i: colour i % 8, shape 3i % 5, so no two labels share both (i mod 40 is unique for i < 16).
APPEARANCES: dict[str, tuple[tuple[int, int, int], str]] = {
    label: (_APPEARANCE_COLOURS[i % 8], _APPEARANCE_SHAPES[3 * i % 5]) for i, label in enumerate(LABELS)}


class SceneError(ValueError):
    """A scene file that cannot be read, or scene parameters that make no sense."""


@dataclass(frozen=True)
class SceneObject:
    """A labelled object: its box (x1, y1, x2, y2) in scene-image pixels."""

    label: str
    box_px: BBox

    def to_dict(self) -> dict[str, Any]:
        return {"label": self.label, "box_px": list(self.box_px)}


@dataclass(frozen=True)
class Scene:
    """A scene image (BGR uint8) seen from the base pose over `hfov_deg`, and its labelled objects."""

    image: np.ndarray
    hfov_deg: float
    objects: tuple[SceneObject, ...] = ()

    def __post_init__(self) -> None:
        if self.image.ndim != 3 or self.image.shape[2] != 3 or self.image.dtype != np.uint8:
            raise SceneError(f"scene image must be H×W×3 uint8 BGR, got shape {self.image.shape} "
                             f"{self.image.dtype}")
        if not 0.0 < self.hfov_deg < 179.0:
            raise SceneError(f"scene hfov {self.hfov_deg}° must lie in (0, 179)")
        labels = [o.label for o in self.objects]
        if len(set(labels)) != len(labels):
            raise SceneError(f"scene object labels must be unique, got {labels}")

    @property
    def width_px(self) -> int:
        return int(self.image.shape[1])

    @property
    def height_px(self) -> int:
        return int(self.image.shape[0])

    def camera_model(self) -> CameraModel:
        """The scene image as a (fixed-zoom) pinhole camera at pose (0, 0, 0)."""
        return CameraModel(hfov_deg=self.hfov_deg, width_px=self.width_px, height_px=self.height_px)

    def object(self, label: str) -> SceneObject:
        """The object called `label`; ValueError lists the labels there are."""
        for obj in self.objects:
            if obj.label == label:
                return obj
        raise ValueError(f"no object {label!r} in the scene; it has {[o.label for o in self.objects]}")

    # ------------------------------------------------------------------ files
    def save(self, path: str | Path) -> Path:
        """Write the image to `path` (PNG) and its FOV and objects to the same name with `.json`."""
        path = Path(path)
        if not cv2.imwrite(str(path), self.image):
            raise SceneError(f"could not write the scene image {path} (is the extension .png?)")
        meta = {"hfov_deg": self.hfov_deg, "objects": [o.to_dict() for o in self.objects]}
        path.with_suffix(".json").write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
        return path

    @classmethod
    def load(cls, path: str | Path, hfov_deg: float | None = None) -> Scene:
        """Read a scene image, plus `<name>.json` (hfov_deg, objects) when it exists.

        `hfov_deg` overrides the file's; without either, the scene spans 136°.
        """
        path = Path(path)
        if not path.is_file():
            raise SceneError(f"scene image {path} does not exist; give an image path or use sim:generate")
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise SceneError(f"scene image {path} could not be decoded (corrupt or not an image); "
                             f"use a PNG or JPEG file")
        meta: dict[str, Any] = {}
        side = path.with_suffix(".json")
        if side.is_file():
            try:
                meta = json.loads(side.read_text(encoding="utf-8"))
                objects = tuple(SceneObject(str(o["label"]), tuple(float(c) for c in o["box_px"]))
                                for o in meta.get("objects", []))
            except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
                raise SceneError(f"scene description {side} is malformed ({exc}); expected "
                                 f'{{"hfov_deg": 136, "objects": '
                                 f'[{{"label": ..., "box_px": [x1, y1, x2, y2]}}]}}') from exc
        else:
            objects = ()
        fov = hfov_deg if hfov_deg is not None else float(meta.get("hfov_deg", DEFAULT_FILE_SCENE_HFOV_DEG))
        return cls(image, fov, objects)


# ---------------------------------------------------------------------------------- generation
def _noise_layer(rng: np.random.Generator, shape: tuple[int, int], cells: int) -> np.ndarray:
    """Smooth colour noise: a cells-wide random grid resized up (cubic), values about 0..1."""
    h, w = shape
    small = rng.random((max(2, cells * h // w), cells, 3), dtype=np.float32)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)


def _textured_background(rng: np.random.Generator, width_px: int, height_px: int) -> np.ndarray:
    # Smooth noise at three scales, summed at quarter resolution and resized up once (fast) ...
    quarter = (max(2, height_px // 4), max(2, width_px // 4))
    smooth = sum(weight * _noise_layer(rng, quarter, cells) for cells, weight in ((6, 0.45), (30, 0.3),
                                                                                 (150, 0.25)))
    smooth = np.clip(smooth * 200.0 + 20.0, 0, 205).astype(np.uint8)
    img = cv2.resize(smooth, (width_px, height_px), interpolation=cv2.INTER_LINEAR)
    # ... plus pixel-level grain.
    img = cv2.add(img, rng.integers(0, 50, img.shape, dtype=np.uint8))
    # Many small random shapes: corners and edges for feature matching.
    n_shapes = width_px * height_px // 2500
    for _ in range(n_shapes):
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        x, y = int(rng.integers(0, width_px)), int(rng.integers(0, height_px))
        r = int(rng.integers(3, 18))
        kind = rng.integers(0, 3)
        if kind == 0:
            cv2.circle(img, (x, y), r, colour, -1, cv2.LINE_AA)
        elif kind == 1:
            cv2.rectangle(img, (x, y), (x + r, y + int(rng.integers(3, 18))), colour, -1)
        else:
            cv2.line(img, (x, y), (x + int(rng.integers(-30, 30)), y + int(rng.integers(-30, 30))), colour,
                     int(rng.integers(1, 4)), cv2.LINE_AA)
    return img


def _draw_object(img: np.ndarray, rng: np.random.Generator, box: tuple[int, int, int, int],
                 label: str) -> None:
    """An object: a coloured card with a border, an inner pattern and its label written on it."""
    x1, y1, x2, y2 = box
    colour = tuple(int(c) for c in rng.integers(40, 256, 3))
    cv2.rectangle(img, (x1, y1), (x2 - 1, y2 - 1), colour, -1)
    w, h = x2 - x1, y2 - y1
    border = max(1, min(w, h) // 12)
    cv2.rectangle(img, (x1, y1), (x2 - 1, y2 - 1), (20, 20, 20), border)
    # Corner marks, so a zoomed-in view still has detail away from the label.
    r = max(1, min(w, h) // 10)
    for px, py in ((x1 + 2 * border + r, y1 + 2 * border + r), (x2 - 2 * border - r, y1 + 2 * border + r),
                   (x1 + 2 * border + r, y2 - 2 * border - r), (x2 - 2 * border - r, y2 - 2 * border - r)):
        cv2.circle(img, (px, py), r, tuple(255 - c for c in colour), -1, cv2.LINE_AA)
    # The label, scaled to fit the card's width.
    (tw, th), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 1.0, 2)
    scale = min(0.7 * (w - 2 * border) / tw, 0.4 * h / th)
    thickness = max(1, round(2 * scale))
    (tw, th), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)
    org = (x1 + (w - tw) // 2, y1 + (h + th) // 2)
    cv2.putText(img, label, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), thickness, cv2.LINE_AA)


def _draw_appearance(img: np.ndarray, box: tuple[int, int, int, int], label: str) -> None:
    """An "appearance" object: its label's own shape in its own colour filling the box, outlined dark,
    with the label written small in the middle."""
    x1, y1, x2, y2 = box
    colour, shape = APPEARANCES[label]
    w, h = x2 - x1, y2 - y1
    cx, cy = (x1 + x2) // 2, (y1 + y2) // 2
    if shape == "square":
        pts = np.array([(x1, y1), (x2 - 1, y1), (x2 - 1, y2 - 1), (x1, y2 - 1)])
    elif shape == "triangle":
        pts = np.array([(cx, y1), (x2 - 1, y2 - 1), (x1, y2 - 1)])
    elif shape == "diamond":
        pts = np.array([(cx, y1), (x2 - 1, cy), (cx, y2 - 1), (x1, cy)])
    elif shape == "cross":
        a, b = w // 3, h // 3
        pts = np.array([(x1 + a, y1), (x2 - a, y1), (x2 - a, y1 + b), (x2 - 1, y1 + b), (x2 - 1, y2 - b),
                        (x2 - a, y2 - b), (x2 - a, y2 - 1), (x1 + a, y2 - 1), (x1 + a, y2 - b), (x1, y2 - b),
                        (x1, y1 + b), (x1 + a, y1 + b)])
    else:  # circle: an ellipse filling the box
        pts = cv2.ellipse2Poly((cx, cy), (max(1, w // 2), max(1, h // 2)), 0, 0, 360, 10)
    pts = pts.astype(np.int32).reshape(-1, 1, 2)
    cv2.fillPoly(img, [pts], colour, cv2.LINE_AA)
    cv2.polylines(img, [pts], True, (20, 20, 20), max(1, min(w, h) // 16), cv2.LINE_AA)
    (tw, th), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 1.0, 1)
    scale = min(0.4 * w / tw, 0.2 * h / th)
    (tw, th), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    cv2.putText(img, label, (cx - tw // 2, cy + th // 2), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1,
                cv2.LINE_AA)


def _scene_px(cam: CameraModel, pan_deg: float, tilt_deg: float) -> tuple[float, float]:
    return cam.project(pan_tilt_to_ray(pan_deg, tilt_deg), 0.0)


def generate_scene(seed: int = 0, *, n_objects: int = 8, scale: float = 1.0,
                   view_hfov_deg: float = 58.0, flavour: str = "textured") -> Scene:
    """A textured scene with `n_objects` labelled objects at known boxes, deterministic in `seed`.

    Objects sit within pan ±24°, tilt ±17° of the centre (inside the zoom-0 view of a 58° camera at the
    base pose, and one codec action away); their larger side spans 2.5° to 12°, and at least two are
    small (<= 4°) and far from the centre. `scale` is scene pixels per view pixel at zoom 0 for a camera
    of `view_hfov_deg` (raise it for sharper zoomed views; memory grows with its square).
    `flavour` "appearance" draws each label as its own shape and colour (`APPEARANCES`), and with
    fewer than three objects drops the small-and-far rule (a curriculum's first, easy scenes).
    """
    if flavour not in FLAVOURS:
        raise SceneError(f"scene flavour {flavour!r} is unknown; use one of {FLAVOURS}")
    if not 1 <= n_objects <= len(LABELS):
        raise SceneError(f"n_objects = {n_objects} must lie in 1..{len(LABELS)}")
    if not 0.25 <= scale <= 4.0:
        raise SceneError(f"scene scale {scale} must lie in [0.25, 4]")
    rng = np.random.default_rng(seed)
    # Focal length: `scale` × that of a 640-px-wide view of `view_hfov_deg`.
    focal = scale * 320.0 / math.tan(math.radians(view_hfov_deg) / 2.0)
    width = round(2 * focal * math.tan(math.radians(GENERATED_HFOV_DEG) / 2.0))
    height = round(2 * focal * math.tan(math.radians(GENERATED_VFOV_DEG) / 2.0))
    img = _textured_background(rng, width, height)
    cam = CameraModel(hfov_deg=GENERATED_HFOV_DEG, width_px=width, height_px=height)

    labels = list(rng.permutation(LABELS)[:n_objects])
    boxes: list[tuple[int, int, int, int]] = []
    objects: list[SceneObject] = []
    for i, label in enumerate(labels):
        for _attempt in range(200):
            if i < 2 and (flavour == "textured" or n_objects >= 3):  # small and far, opposite corners
                side = float(rng.uniform(2.5, 4.0))
                pan = float(rng.uniform(17.0, 23.0)) * (1 if i == 0 else -1)
                tilt = float(rng.uniform(11.0, 16.0)) * (1 if i == 0 else -1)
            else:
                side = float(rng.uniform(2.5, 12.0))
                pan, tilt = float(rng.uniform(-24.0, 24.0)), float(rng.uniform(-17.0, 17.0))
            aspect = float(rng.uniform(0.4, 1.0))
            u, v = _scene_px(cam, pan, tilt)
            big = focal * math.tan(math.radians(side))
            w, h = (big, big * aspect) if rng.random() < 0.6 else (big * aspect, big)
            box = (int(u - w / 2), int(v - h / 2), int(u + w / 2), int(v + h / 2))
            margin = int(0.01 * focal)
            if all(box[2] + margin < b[0] or b[2] + margin < box[0] or box[3] + margin < b[1]
                   or b[3] + margin < box[1] for b in boxes):
                break
        else:
            raise SceneError(f"could not place {n_objects} objects without overlap; use fewer")
        boxes.append(box)
        if flavour == "appearance":
            _draw_appearance(img, box, str(label))
        else:
            _draw_object(img, rng, box, str(label))
        objects.append(SceneObject(str(label), tuple(float(c) for c in box)))
    return Scene(img, GENERATED_HFOV_DEG, tuple(objects))


# ---------------------------------------------------------------------------------- a printed board
BOARD_SCENE_HFOV_DEG = 100.0


def board_scene(board: np.ndarray, board_width_mm: float, distance_m: float, *, seed: int = 0,
                focal_px: float = 1200.0) -> Scene:
    """A calibration board (a print's image, e.g. a ChArUco board) facing the mount at `distance_m`,
    in a generated textured room of 100° HFOV.

    The board is centred on the base pose's axis and spans 2·atan(width / 2·distance) horizontally.
    `focal_px` is the scene image's focal length: it bounds how sharp a zoomed-in view of the board
    stays (1200 px keeps a 320-px view at 57° sharp to about 4x). No objects are labelled.
    """
    if not (board_width_mm > 0 and distance_m > 0 and focal_px > 0):
        raise SceneError(f"board width {board_width_mm} mm, distance {distance_m} m and focal {focal_px} px "
                         f"must be > 0")
    half_angle = math.atan(board_width_mm / 1000.0 / 2.0 / distance_m)
    width = round(2 * focal_px * math.tan(math.radians(BOARD_SCENE_HFOV_DEG) / 2.0))
    height = round(width * 0.75)
    board_w = round(2 * focal_px * math.tan(half_angle))
    if board_w >= 0.9 * width:
        raise SceneError(f"a {board_width_mm} mm board at {distance_m} m fills the whole scene: move it "
                         f"further away")
    img = _textured_background(np.random.default_rng(seed), width, height)
    grey = board if board.ndim == 3 else cv2.cvtColor(board, cv2.COLOR_GRAY2BGR)
    board_h = round(board_w * grey.shape[0] / grey.shape[1])
    grey = cv2.resize(grey, (board_w, board_h), interpolation=cv2.INTER_AREA)
    x0, y0 = (width - board_w) // 2, (height - board_h) // 2
    img[y0:y0 + board_h, x0:x0 + board_w] = grey
    return Scene(img, BOARD_SCENE_HFOV_DEG, ())
