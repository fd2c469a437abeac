"""Stage 5, the check: re-aim at a feature with the new camera model (moving with `move_optics_to`,
which compensates the measured backlash) and measure its distance from the optical centre.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import cv2
import numpy as np

from edge.calibration.stage import (
    CalibrationError,
    CentringCheck,
    Context,
)
from edge.geometry import CameraModel, centring_pan_tilt_deg
from firmware_bridge import Mount


# ---------------------------------------------------------------------------------- 5. check
def _pick_feature(gray: np.ndarray, camera: CameraModel) -> tuple[float, float]:
    """A well-textured point away from the centre (about a third of the way to a corner)."""
    h, w = gray.shape
    corners = cv2.goodFeaturesToTrack(gray, maxCorners=200, qualityLevel=0.01, minDistance=10, blockSize=7)
    cu, cv_ = camera.principal_point_px
    want = (cu + 0.22 * w, cv_ - 0.2 * h)
    if corners is None:
        return want
    pts = corners.reshape(-1, 2)
    inside = (pts[:, 0] > 40) & (pts[:, 0] < w - 40) & (pts[:, 1] > 40) & (pts[:, 1] < h - 40)
    pts = pts[inside] if inside.any() else pts
    best = pts[np.argmin(np.hypot(pts[:, 0] - want[0], pts[:, 1] - want[1]))]
    return float(best[0]), float(best[1])


def move_optics_to(
    mount: Mount,
    pan: float,
    tilt: float,
    backlash: Mapping[str, float] | None = None,
    *,
    preload_deg: float = 2.0,
    timeout: float | None = None,
) -> None:
    """Move so that the optics, not only the motors, end at (pan, tilt) degrees.

    Both axes make their last approach upward from at least `preload_deg` below, which takes up the
    gear play; after an upward approach the output lags the motor by the backlash, so the command
    overshoots by the calibration file's `backlash` ({"pan_deg": ..., "tilt_deg": ...}). The firmware
    then reports (pan, tilt) + backlash while the camera looks at (pan, tilt). Targets are clamped
    into the soft limits.
    """
    lash = {"pan": 0.0, "tilt": 0.0}
    for axis in lash:
        lash[axis] = float((backlash or {}).get(f"{axis}_deg", 0.0))
    lim = mount.limits
    below = {a: max(t - lash[a] - preload_deg, lim.axis(a).min) for a, t in (("pan", pan), ("tilt", tilt))}
    mount.move_to(below["pan"], below["tilt"], timeout=timeout)
    final = {a: min(t + lash[a], lim.axis(a).max) for a, t in (("pan", pan), ("tilt", tilt))}
    mount.move_to(final["pan"], final["tilt"], timeout=timeout)


def check_centring(
    ctx: Context, start: tuple[float, float], camera: CameraModel, backlash: Mapping[str, float] | None = None
) -> CentringCheck:
    """Stage 5: aim at a feature with `camera` (the gimbal model) and measure where it lands (px).

    Both moves go through `move_optics_to` with the measured `backlash`, so the figure is what a
    backlash-compensated move with this calibration achieves.
    """
    s = ctx.settings

    def aim(pan: float, tilt: float) -> np.ndarray:
        move_optics_to(ctx.mount, pan, tilt, backlash, preload_deg=s.preload_deg, timeout=s.move_timeout_s)
        return ctx.frame()

    zoom = ctx.mount.limits.zoom.min
    ctx.move_to(zoom=zoom)
    frame = aim(*start)
    gray = _smoothed_gray(frame)
    u, v = _pick_feature(gray, camera)
    half = 32  # px; the patch is matched on lightly blurred frames so sensor noise does not count
    ui, vi = round(u), round(v)
    template = gray[vi - half : vi + half + 1, ui - half : ui + half + 1]
    dpan, dtilt = centring_pan_tilt_deg(u, v, camera, (start[0], start[1], zoom))
    after = aim(start[0] + dpan, start[1] + dtilt)
    score = cv2.matchTemplate(_smoothed_gray(after), template, cv2.TM_CCOEFF_NORMED)
    _, best, _, (bx, by) = cv2.minMaxLoc(score)
    if best < 0.5:
        raise CalibrationError(
            f"check: the feature at ({u:.0f}, {v:.0f}) px was not found after re-aiming (match {best:.2f}); "
            f"the calibration is far off or the scene moved"
        )
    found = (bx + half + _subpixel(score, bx, by, 0), by + half + _subpixel(score, bx, by, 1))
    cu, cv_ = camera.principal_point_px
    error = math.hypot(found[0] - cu, found[1] - cv_)
    limit = s.max_check_error_frac * camera.width_px
    ctx.progress(
        f"  re-aimed at the feature at ({u:.0f}, {v:.0f}) px: it landed {error:.2f} px from the centre"
    )
    if error > limit:
        raise CalibrationError(
            f"check: the re-aimed feature is {error:.1f} px from the optical centre (limit {limit:.1f} px); "
            f"the measured field of view or centre is off: re-run the calibration on a static, textured scene"
        )
    return CentringCheck(error, limit, (u, v))


def _smoothed_gray(frame: np.ndarray) -> np.ndarray:
    gray = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY) if frame.ndim == 3 else frame
    return cv2.GaussianBlur(gray, (0, 0), 1.5)


def _subpixel(score: np.ndarray, x: int, y: int, axis: int) -> float:
    """Parabolic peak refinement of a correlation map along one axis."""
    idx = [y, x]
    lo, hi = list(idx), list(idx)
    lo[axis] -= 1
    hi[axis] += 1
    if min(lo) < 0 or hi[0] >= score.shape[0] or hi[1] >= score.shape[1]:
        return 0.0
    a, b, c = score[tuple(lo)], score[y, x], score[tuple(hi)]
    den = a - 2 * b + c
    return float(0.5 * (a - c) / den) if den < 0 else 0.0
