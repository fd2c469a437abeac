"""Draw a decision on its frame: the boxes, the field of view the camera will have after the action,
a caption, the instruction and a legend that says which colour is which.

The post-action view is drawn as the quadrilateral of the current frame that the camera will see once
it has panned, tilted and zoomed: the new view's four corners are cast as rays, turned from the new
pose into the current one (the gimbal model of `edge.geometry`) and projected into this frame. A pure
rotation and zoom maps straight lines to straight lines, so four corners draw it exactly. In check
mode the geometry's view (from the box, by the camera model) is drawn beside the model's.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

# The overlay's colours are none that the generated scenes draw objects in (edge.sim.scene's appearance
# colours: red, blue, green, yellow, magenta, white, orange, purple), so a box never reads as an object.
BOX_BGR = (255, 255, 0)  # cyan: the target box the model wrote
VIEW_BGR = (114, 128, 250)  # salmon: where the camera will look after the action
GEOMETRY_BGR = (255, 0, 140)  # violet: where the geometry's action (from the box) would look
TRUTH_BGR = (0, 255, 128)  # lime: the target's true box (simulated scenes)
TEXT_BGR = (255, 255, 255)
OUTLINE_BGR = (0, 0, 0)  # a dark rim under every line, so it shows on light and dark scenes alike


def post_action_view(camera: Any, action: Any, pose: Any = (0.0, 0.0, 0.0)) -> np.ndarray | None:
    """Corners (4 x 2, pixels of the current frame, clockwise from top-left) of the region the camera
    sees after `action` from `pose` (pan_deg, tilt_deg, zoom_units); None when a corner of the new view
    lies behind the current one (a turn of 90° or more). Zoom beyond the lens's table is drawn at the
    table's end."""
    from edge.geometry import as_pose, camera_to_base

    pan0, tilt0, zoom0 = as_pose(pose)
    zoom1 = min(max(zoom0 + action.zoom_units, 0.0), camera.zoom_max_units)
    after = camera_to_base(pan0 + action.pan_deg, tilt0 + action.tilt_deg)
    new_to_old = camera_to_base(pan0, tilt0).T @ after
    w, h = camera.width_px, camera.height_px
    corners = []
    try:
        for u, v in ((0, 0), (w, 0), (w, h), (0, h)):
            corners.append(camera.project(new_to_old @ camera.ray(u, v, zoom1), zoom0))
    except ValueError:
        return None
    return np.asarray(corners, dtype=np.float64)


def line_thickness(width_px: int, height_px: int) -> int:
    """Line width in pixels for a frame: never 1 px (lost after JPEG or a resize), wider on big frames."""
    return max(2, round(min(width_px, height_px) / 240))


def _polyline(img: np.ndarray, points: Any, colour: tuple[int, int, int], thick: int) -> None:
    import cv2

    pts = [np.round(np.asarray(points)).astype(np.int32).reshape(-1, 1, 2)]
    cv2.polylines(img, pts, True, OUTLINE_BGR, thick + 2, cv2.LINE_8)
    cv2.polylines(img, pts, True, colour, thick, cv2.LINE_8)  # solid, not anti-aliased: the exact colour


def draw_box(img: np.ndarray, box: Sequence[float], colour: tuple[int, int, int], thick: int) -> None:
    """Draw an (x1, y1, x2, y2) box in place: `thick` px of `colour` on a 1-px dark rim each side."""
    x1, y1, x2, y2 = box
    _polyline(img, [(x1, y1), (x2, y1), (x2, y2), (x1, y2)], colour, thick)


def draw_view(img: np.ndarray, corners: np.ndarray, colour: tuple[int, int, int], thick: int) -> None:
    """Draw a post-action view (`post_action_view`'s corners) and a cross at its centre, in place."""
    import cv2

    _polyline(img, corners, colour, thick)
    cx, cy = (round(v) for v in corners.mean(axis=0))
    size = 4 * thick
    cv2.line(img, (cx - size, cy), (cx + size, cy), colour, thick)
    cv2.line(img, (cx, cy - size), (cx, cy + size), colour, thick)


def _text_scale(w: int, h: int) -> float:
    return max(0.35, min(w, h) / 900)


def draw_caption(img: np.ndarray, lines: Sequence[str]) -> int:
    """White text lines on a black band at the top of the frame, in place; returns the band's height."""
    import cv2

    h, w = img.shape[:2]
    scale = _text_scale(w, h)
    y = 0
    for line in lines:
        (tw, th), base = cv2.getTextSize(line, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
        cv2.rectangle(img, (0, y), (min(w, tw + 8), y + th + base + 8), (0, 0, 0), -1)
        cv2.putText(img, line, (4, y + th + 4), cv2.FONT_HERSHEY_SIMPLEX, scale, TEXT_BGR, 1, cv2.LINE_AA)
        y += th + base + 8
    return y


def place_legend(img: np.ndarray, items: Sequence[tuple[str, tuple[int, int, int]]],
                 avoid: Sequence[Sequence[float]] = (), top_margin: int = 0
                 ) -> tuple[np.ndarray, tuple[int, int, int, int] | None]:
    """Draw the key where it covers none of the boxes in `avoid` (frame pixels): the first free corner
    of bottom-left, bottom-right, top-right, top-left (below `top_margin`, the caption band); when every
    corner would cover a box, in a strip added below the frame. Returns (the image, possibly taller,
    and the key's rectangle (x1, y1, x2, y2) in it), in place when the key fits in the frame."""
    import cv2

    if not items:
        return img, None
    h, w = img.shape[:2]
    scale = _text_scale(w, h)
    sizes = [cv2.getTextSize(name, cv2.FONT_HERSHEY_SIMPLEX, scale, 1) for name, _ in items]
    row = max(th + base for (_, th), base in sizes) + 6
    kw, kh = min(w, max(tw for (tw, _), _ in sizes) + row + 8), row * len(items) + 4
    corners = [(0, h - kh), (w - kw, h - kh), (w - kw, top_margin), (0, top_margin)]
    pad = line_thickness(w, h) + 2

    def free(x: int, y: int) -> bool:
        return y >= top_margin and not any(
            b[0] - pad < x + kw and x < b[2] + pad and b[1] - pad < y + kh and y < b[3] + pad for b in avoid)
    spot = next(((x, y) for x, y in corners if free(x, y)), None)
    if spot is None:  # every corner holds a box: the key goes below the frame
        img = np.vstack([img, np.zeros((kh, w, 3), img.dtype)])
        spot = (0, h)
    x0, y0 = spot
    cv2.rectangle(img, (x0, y0), (x0 + kw - 1, y0 + kh - 1), (0, 0, 0), -1)
    for i, (name, colour) in enumerate(items):
        y = y0 + 4 + i * row
        cv2.rectangle(img, (x0 + 4, y), (x0 + 4 + row - 6, y + row - 6), colour, -1)
        cv2.putText(img, name, (x0 + row + 4, y + row - 6), cv2.FONT_HERSHEY_SIMPLEX, scale, TEXT_BGR, 1,
                    cv2.LINE_AA)
    return img, (x0, y0, x0 + kw, y0 + kh)


def _in_frame(box: Sequence[float], w: int, h: int) -> bool:
    x1, y1, x2, y2 = box
    return x2 >= 0 and y2 >= 0 and x1 <= w and y1 <= h


def _action_text(a: Any) -> str:
    return f"pan {a.pan_deg:+.1f} deg  tilt {a.tilt_deg:+.1f} deg  zoom {a.zoom_units:+.0f}"


def annotate(frame_bgr: np.ndarray, *, camera: Any = None, pose: Any = (0.0, 0.0, 0.0),
             box: Sequence[float] | None = None, action: Any = None, action_source: str = "model",
             geometry_action: Any = None, truth: Sequence[float] | None = None,
             instruction: str | None = None, caption: str | None = None) -> np.ndarray:
    """A copy of `frame_bgr` with whatever is given drawn on it, and a legend naming each colour.

    `box`: the model's box (frame pixels); `action`: what will be executed, drawn as the view it leads
    to; `geometry_action`: the geometry's action (check mode), drawn as its own view; `truth`: the
    target's true box; `instruction` and `caption`: text lines at the top (the caption defaults to
    the action). `camera`: the `edge.geometry.CameraModel` (default model when None: the caption says
    so); `pose`: the mount's pose (pan_deg, tilt_deg, zoom_units) when the frame was taken.
    """
    import cv2

    from edge.geometry import CameraModel

    img = np.ascontiguousarray(frame_bgr).copy()
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    h, w = img.shape[:2]
    assumed = camera is None
    cam = CameraModel(width_px=w, height_px=h) if assumed else camera
    if (cam.width_px, cam.height_px) != (w, h):
        cam = cam.scaled_to(w, h)
    thick = line_thickness(w, h)
    legend: list[tuple[str, tuple[int, int, int]]] = []
    for act, colour, name in ((geometry_action, GEOMETRY_BGR, "view after the geometry's action"),
                              (action, VIEW_BGR, f"view after the action ({action_source})")):
        view = post_action_view(cam, act, pose) if act is not None else None
        if view is not None:
            draw_view(img, view, colour, thick)
            legend.append((name, colour))
    for b, colour, name in ((truth, TRUTH_BGR, "target (true box)"), (box, BOX_BGR, "model's box")):
        if b is not None:  # boxes over the views: a small box stays visible under a view's cross
            draw_box(img, b, colour, thick)
            legend.append((name if _in_frame(b, w, h) else f"{name}: outside the frame", colour))
    if caption is None and action is not None:
        caption = f"{_action_text(action)}  ({action_source}{', camera assumed' if assumed else ''})"
    band = draw_caption(img, [line for line in (caption, instruction) if line])
    drawn = [b for b in (truth, box) if b is not None]
    return place_legend(img, legend, avoid=drawn, top_margin=band)[0]


def draw_decision(frame_bgr: np.ndarray, decision: Any, camera: Any = None, pose: Any = (0.0, 0.0, 0.0),
                  *, instruction: str | None = None, truth: Sequence[float] | None = None) -> np.ndarray:
    """A copy of `frame_bgr` with the decision's box, its post-action view (and in check mode the
    geometry's), a caption, the instruction when given, the true box when given, and a legend.

    `camera`: the `edge.geometry.CameraModel` of this camera (from its calibration); without one the
    default model (58° horizontal FOV, 90 zoom units per 1x) is assumed and the caption says so.
    """
    check = decision.action_source == "check"
    return annotate(frame_bgr, camera=camera, pose=pose, box=decision.bbox, action=decision.action,
                    action_source=decision.action_source,
                    geometry_action=decision.geometry_action if check else None, truth=truth,
                    instruction=instruction)
