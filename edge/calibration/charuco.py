"""Calibration with a printed ChArUco target (issue 17 §2): intrinsics from detected board corners.

- zoom 0 (the lowest reachable zoom): the mount looks at the board from a grid of pan/tilt poses
  (partial views are fine: every ChArUco corner carries its id) and `cv2.calibrateCamera` fits the
  focal length (square pixels), the optical centre and the radial distortion k1, with their standard
  deviations;
- each zoom step, at the start pose: the corners it sees are matched by id to the widest view's (so
  a partial view works), both undistorted with k1; the similarity between them gives the
  magnification (focal length = f0 · m, measured against zoom 0, not chained) and its fixed point the
  optical centre. When too few corners are seen the step is halved, and at the floor the measured
  curve ends there and is extended like the scene path's.

The FOV and the centre then come from intrinsics, not from image shifts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from edge.calibration.measure import WeakMatch, fit_similarity
from edge.calibration.stage import CalibrationError, Context, ZoomCurve
from edge.calibration.target import Target
from edge.calibration.zoom import zoom_curve_from_samples

MIN_CORNERS = 8  # a homography needs 4; a few more keep it well determined
GRID_PAN_DEG = (-20.0, -10.0, 0.0, 10.0, 20.0)  # rotations give calibrateCamera its board orientations
GRID_TILT_DEG = (-12.0, 0.0, 12.0)
_FLAGS = cv2.CALIB_FIX_ASPECT_RATIO | cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3


@dataclass(frozen=True)
class Corners:
    """Detected board corners: board positions (mm, z = 0) and frame pixels, one row per corner id."""

    ids: np.ndarray  # (n,) int
    object_mm: np.ndarray  # (n, 3) float32
    image_px: np.ndarray  # (n, 2) float32


@dataclass(frozen=True)
class Intrinsics:
    """`cv2.calibrateCamera`'s answer at zoom 0, with its standard deviations."""

    focal_px: float
    centre_px: tuple[float, float]
    k1: float
    rms_px: float
    focal_sigma_px: float
    centre_sigma_px: float
    k1_sigma: float
    views: int

    def matrix(self, focal_px: float | None = None, centre_px: tuple[float, float] | None = None):
        f = self.focal_px if focal_px is None else focal_px
        cx, cy = self.centre_px if centre_px is None else centre_px
        return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])

    @property
    def dist(self) -> np.ndarray:
        return np.array([self.k1, 0.0, 0.0, 0.0, 0.0])


def detect_corners(frame: np.ndarray, target: Target) -> Corners | None:
    """The board's ChArUco corners in `frame` (None when fewer than `MIN_CORNERS` are seen)."""
    gray = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY) if frame.ndim == 3 else frame
    board = target.board()
    corners, ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(gray)
    if ids is None or len(ids) < MIN_CORNERS:
        return None
    obj, img = board.matchImagePoints(corners, ids)
    return Corners(
        ids.ravel().astype(int), obj.reshape(-1, 3).astype(np.float32), img.reshape(-1, 2).astype(np.float32)
    )


def _approach(ctx: Context, pan: float, tilt: float, zoom: float | None = None) -> None:
    """Move to (pan, tilt) approaching both axes from below, so backlash is the same every time."""
    pre = ctx.settings.preload_deg
    ctx.move_to(pan - pre, tilt - pre, zoom)
    ctx.move_to(pan, tilt)


def measure_intrinsics(ctx: Context, start: tuple[float, float], target: Target) -> Intrinsics:
    """Zoom 0: board views from the pan/tilt grid about `start`, then `cv2.calibrateCameraExtended`."""
    lim = ctx.mount.limits
    objects, images = [], []
    for tilt in GRID_TILT_DEG:
        for pan in GRID_PAN_DEG:
            p, t = start[0] + pan, start[1] + tilt
            low = (p - ctx.settings.preload_deg, t - ctx.settings.preload_deg)
            if not all(lim.pan.contains(x) for x in (p, low[0])) or not all(
                lim.tilt.contains(x) for x in (t, low[1])
            ):
                continue  # this grid pose (or its approach) lies outside the soft limits
            _approach(ctx, p, t, lim.zoom.min)
            found = detect_corners(ctx.frame(), target)
            if found is not None:
                objects.append(found.object_mm)
                images.append(found.image_px)
    if len(objects) < 4:
        raise CalibrationError(
            f"target: the ChArUco board was found in only {len(objects)} of "
            f"{len(GRID_PAN_DEG) * len(GRID_TILT_DEG)} views (need 4): face the board to the mount at "
            f"its start pose, filling about half the widest view, evenly lit and in focus"
        )
    width, height = ctx.frame_size or (0, 0)
    rms, k, dist, _, _, std, _, _ = cv2.calibrateCameraExtended(
        objects, images, (width, height), np.eye(3), None, flags=_FLAGS
    )
    std = std.ravel()
    ctx.progress(
        f"  board in {len(objects)} views: f = {k[1, 1]:.2f} ± {std[1]:.2f} px, centre "
        f"({k[0, 2]:.2f}, {k[1, 2]:.2f}) ± {max(std[2], std[3]):.2f} px, k1 = {dist.ravel()[0]:.4f}, "
        f"reprojection {rms:.3f} px"
    )
    return Intrinsics(
        float(k[1, 1]), (float(k[0, 2]), float(k[1, 2])), float(dist.ravel()[0]), float(rms),
        float(std[1]), float(max(std[2], std[3])), float(std[4]), len(objects),
    )


def _undistort(px: np.ndarray, intr: Intrinsics, focal_px: float) -> np.ndarray:
    """Pixels without the radial distortion k1 (normalised coordinates, so the same k1 at every zoom)."""
    k = intr.matrix(focal_px)
    return cv2.undistortPoints(px.reshape(-1, 1, 2), k, intr.dist, P=k).reshape(-1, 2)


def _zoom_step(ref: Corners, found: Corners, intr: Intrinsics, m_guess: float):
    """The similarity from the zoom-0 view's corners to this view's, matched by corner id: its scale
    is the magnification and its fixed point the optical centre (iterated for the undistortion)."""
    common, i_ref, i_now = np.intersect1d(ref.ids, found.ids, return_indices=True)
    if len(common) < MIN_CORNERS:
        raise WeakMatch(f"only {len(common)} board corners in common with the widest view")
    src = _undistort(ref.image_px[i_ref], intr, intr.focal_px)
    sim = None
    for _ in range(3):
        dst = _undistort(found.image_px[i_now], intr, intr.focal_px * m_guess)
        sim = fit_similarity(src, dst, min_inliers=MIN_CORNERS)
        m_guess = sim.scale
    return sim


def measure_zoom_with_target(
    ctx: Context, start: tuple[float, float], target: Target, intr: Intrinsics
) -> ZoomCurve:
    """Per zoom step at the start pose: K from the board; m(z) = f(z) / f(z_min); centre from K."""
    s = ctx.settings
    zlim = ctx.mount.limits.zoom
    z_end = min(zlim.max, s.zoom_max_units) if s.zoom_max_units is not None else zlim.max
    z = zlim.min
    _approach(ctx, start[0], start[1], z)
    ref = detect_corners(ctx.frame(), target)
    if ref is None:
        raise CalibrationError("target: the board is not in view at the start pose: face it to the mount")
    samples = [{"zoom_units": float(z), "magnification": 1.0, "step_scale": 1.0, "residual_px": 0.0,
                "focal_px": intr.focal_px}]
    centres, weights = [], []
    step, halvings, worst, stopped, rel_sigma, m = s.zoom_first_step_units, 0, 0.0, "", 0.0, 1.0
    while z < z_end - 1e-6:
        z_next = min(z + step, z_end)
        ctx.move_to(zoom=z_next)
        found = detect_corners(ctx.frame(), target)
        try:
            if found is None:
                raise WeakMatch("too few board corners seen")
            sim = _zoom_step(ref, found, intr, m)
            if sim.residual_px > s.max_zoom_residual_px:
                raise WeakMatch(f"board fit residual {sim.residual_px:.2f} px")
        except WeakMatch as exc:
            if step / 2.0 < s.zoom_min_step_units - 1e-9:
                stopped = str(exc)
                break
            step, halvings = step / 2.0, halvings + 1
            ctx.progress(f"  zoom {z_next:g}: {exc}; halving the step to {step:g} units")
            ctx.move_to(zoom=max(zlim.min, z - step))
            continue
        if sim.scale <= m:
            raise CalibrationError(
                f"zoom step to {z_next:g} units did not enlarge the board (m {sim.scale:.4f} after "
                f"{m:.4f}): larger zoom units must zoom in; check the zoom motor and its direction setting"
            )
        rel_sigma = sim.scale_sigma / sim.scale  # not chained: every step is measured against zoom 0
        worst = max(worst, sim.residual_px)
        samples.append({"zoom_units": float(z_next), "magnification": sim.scale,
                        "step_scale": sim.scale / m, "residual_px": sim.residual_px,
                        "step_units": float(z_next - z), "focal_px": intr.focal_px * sim.scale})
        if sim.fixed_point_px is not None:
            centres.append(sim.fixed_point_px)
            weights.append((sim.scale - 1.0) ** 2)
        ctx.progress(f"  zoom {z_next:g}: {sim.n_inliers} corners, m = {sim.scale:.3f}, "
                     f"residual {sim.residual_px:.2f} px")
        step = float(np.clip((z_next - z) * math.log(s.zoom_step_scale) / math.log(max(sim.scale / m, 1.001)),
                             5.0, 400.0))
        z, m = z_next, sim.scale
    if len(samples) < 3:
        raise CalibrationError(
            f"target: only {len(samples) - 1} zoom step(s) saw the board ({stopped}): bring the board "
            f"closer or use a board with smaller squares (--squares)"
        )
    return zoom_curve_from_samples(
        samples, centres, weights, worst, rel_sigma**2, z_end, halvings, stopped, ctx
    )
