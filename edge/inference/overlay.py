"""Draw a Decision on its frame: the target box and the field of view the camera will have after the action.

The post-action view is drawn as the quadrilateral of the current frame that the camera will see once
it has panned, tilted and zoomed: the new view's four corners are cast as rays, turned from the new
pose into the current one (the gimbal model of `edge.geometry`) and projected into this frame. A pure
rotation and zoom maps straight lines to straight lines, so four corners draw it exactly.
"""

from __future__ import annotations

from typing import Any

import numpy as np

BOX_BGR = (60, 220, 60)  # green: the target box the model wrote
VIEW_BGR = (0, 200, 255)  # amber: where the camera will look after the action
TEXT_BGR = (255, 255, 255)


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


def draw_decision(frame_bgr: np.ndarray, decision: Any, camera: Any = None,
                  pose: Any = (0.0, 0.0, 0.0)) -> np.ndarray:
    """A copy of `frame_bgr` with the decision's box, the post-action view and a caption.

    `camera`: the `edge.geometry.CameraModel` of this camera (from its calibration); without one the
    default model (58° horizontal FOV, 90 zoom units per 1x) is assumed and the caption says so.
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
    thick = max(1, round(min(w, h) / 240))
    x1, y1, x2, y2 = (round(v) for v in decision.bbox)
    cv2.rectangle(img, (x1, y1), (x2, y2), BOX_BGR, thick, cv2.LINE_AA)
    view = post_action_view(cam, decision.action, pose)
    if view is not None:
        cv2.polylines(img, [np.round(view).astype(np.int32).reshape(-1, 1, 2)], True, VIEW_BGR, thick,
                      cv2.LINE_AA)
        cx, cy = view.mean(axis=0)
        size = 4 * thick
        cv2.line(img, (round(cx) - size, round(cy)), (round(cx) + size, round(cy)), VIEW_BGR, thick)
        cv2.line(img, (round(cx), round(cy) - size), (round(cx), round(cy) + size), VIEW_BGR, thick)
    a = decision.action
    caption = (f"pan {a.pan_deg:+.1f} deg  tilt {a.tilt_deg:+.1f} deg  zoom {a.zoom_units:+.0f}"
               f"  ({decision.action_source}{', camera assumed' if assumed else ''})")
    scale = max(0.35, min(w, h) / 900)
    (tw, th), base = cv2.getTextSize(caption, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    cv2.rectangle(img, (0, 0), (min(w, tw + 8), th + base + 8), (0, 0, 0), -1)
    cv2.putText(img, caption, (4, th + 4), cv2.FONT_HERSHEY_SIMPLEX, scale, TEXT_BGR, 1, cv2.LINE_AA)
    return img
