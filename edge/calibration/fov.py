"""Stage 2, the angular scale: known small pan/tilt steps at the widest zoom, the image shift by phase
correlation, pixels per tan(angle) → focal length → horizontal and vertical FOV.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

from edge.calibration.measure import (
    LineFit,
    MeasurementError,
    image_difference,
    image_shift_px,
    require_measurable,
    robust_line_fit,
)
from edge.calibration.stage import (
    AngularScale,
    CalibrationError,
    Context,
    retrying,
)
from edge.geometry import CameraModel, view_homography


# ---------------------------------------------------------------------------------- 2. angular scale
def _check_axes_move(ctx: Context) -> None:
    """Step pan and tilt once each: the firmware must report motion and the picture must change.

    Neither axis changing the picture means the camera is not on this mount (or nothing moves at
    all); one axis not changing it means that axis's motor turns nothing.
    """
    s = ctx.settings
    changes: dict[str, float] = {}
    for axis in ("pan", "tilt"):
        pose0 = ctx.mount.position()
        before = ctx.frame()
        step = 2 * s.sweep_step_deg
        ctx.mount.move_by(**{axis: step}, timeout=s.move_timeout_s)
        after = ctx.frame()
        moved = ctx.mount.position().value(axis) - pose0.value(axis)
        ctx.mount.move_by(**{axis: -step}, timeout=s.move_timeout_s)
        if abs(moved) < 1e-3:
            raise CalibrationError(
                f"{axis} axis does not move: the firmware still reports {axis} = "
                f"{pose0.value(axis):g} after a "
                f"{step:g} deg move; check that axis's motor driver, enable line and settings"
            )
        changes[axis] = picture_motion_px(before, after, s.min_change)
    still = [a for a, c in changes.items() if c < STILL_PX]
    figures = ", ".join(f"{a} {c:.2f} px" for a, c in changes.items())
    if len(still) == 2:
        raise CalibrationError(
            f"the camera image did not change when the mount moved (picture moved {figures} for "
            f"{step:g} deg steps): {ctx.timing_hint()}--camera is not the camera on this mount, or the "
            f"motors are not wired to it"
        )
    if still:
        raise CalibrationError(
            f"the {still[0]} axis does not move the camera (picture moved {figures} for {step:g} deg "
            f"steps): {ctx.timing_hint()}the firmware counts steps but the picture stays: check that "
            f"motor's wiring, driver and coupling"
        )


STILL_PX = 1.0  # a step that moves the picture less than this did not move the camera


def picture_motion_px(before: np.ndarray, after: np.ndarray, min_change: float) -> float:
    """How far the picture moved (px) between two frames; inf when it changed beyond recognition.

    A shift, not a pixel difference, so sensor noise on a camera that does not move reads as 0.
    """
    if image_difference(before, after) < min_change:
        return 0.0
    sh = image_shift_px(before, after, crop_fraction=0.5)
    if sh.response < 0.1:  # nothing in common: it certainly moved (or is not a steady picture)
        return math.inf
    return math.hypot(sh.dx_px, sh.dy_px)


def _sweep(ctx: Context, axis: str, start: tuple[float, float]) -> tuple[list[float], list[np.ndarray]]:
    """Frames at angle offsets k·step (k = -n..n) about `start`, all approached from below (so backlash
    is the same constant at every position). Returns (offsets in degrees, frames)."""
    s = ctx.settings
    centre = start[0] if axis == "pan" else start[1]
    offsets = [k * s.sweep_step_deg for k in range(-s.sweep_steps, s.sweep_steps + 1)]
    ctx.move_to(**{axis: centre - s.sweep_steps * s.sweep_step_deg - s.preload_deg})
    frames = []
    for off in offsets:
        ctx.move_to(**{axis: centre + off})
        frames.append(ctx.frame())
    require_measurable(frames[len(frames) // 2])
    return offsets, frames


def _sweep_shifts(
    axis: str,
    offsets: Sequence[float],
    frames: Sequence[np.ndarray],
    start: tuple[float, float],
    focal_px: tuple[float, float] | None,
) -> list[float]:
    """Shift (px, along the axis's image direction) of each sweep frame against the middle one.

    With `focal_px` = (fx, fy), the middle frame is first warped by the rotation that focal length
    predicts (`view_homography`), so what remains is a near-uniform shift proportional to the focal
    length's error; without, the raw shift of a small central crop (perspective makes pixels away
    from the centre move further, which biases a large crop).
    """
    ref = frames[len(frames) // 2]
    h, w = ref.shape[:2]
    model = None
    if focal_px is not None:
        model = CameraModel(
            hfov_deg=math.degrees(2 * math.atan(w / 2 / focal_px[0])),
            vfov_deg=math.degrees(2 * math.atan(h / 2 / focal_px[1])),
            width_px=w,
            height_px=h,
        )
    pose = {"pan": start[0], "tilt": start[1]}
    shifts = []
    for off, frame in zip(offsets, frames, strict=True):
        if model is None:
            sh = image_shift_px(ref, frame, crop_fraction=0.25)
        else:
            moved = dict(pose, **{axis: pose[axis] + off})
            hom = view_homography(
                model, (pose["pan"], pose["tilt"], 0.0), model, (moved["pan"], moved["tilt"], 0.0)
            )
            sh = image_shift_px(
                cv2.warpPerspective(ref, hom, (w, h), flags=cv2.INTER_LINEAR), frame, crop_fraction=0.5
            )
        if off != 0 and sh.response < 0.05:
            raise MeasurementError(
                f"{axis} {off:+g} deg: the frames do not overlap (correlation {sh.response:.2f}); "
                f"use a smaller sweep step"
            )
        # Pan right moves the scene left (dx < 0); tilt up moves it down (dy > 0).
        shifts.append(-sh.dx_px if axis == "pan" else sh.dy_px)
    return shifts


def measure_angular_scale(ctx: Context, start: tuple[float, float]) -> AngularScale:
    """Stage 2: focal length in pixels on each axis at zoom 0, from pan and tilt sweeps.

    Two passes per sweep: a small-crop phase correlation gives a first focal length; then the frames
    are compared against the view that focal length predicts, and the remaining shift corrects it.
    """
    s = ctx.settings
    ctx.move_to(start[0], start[1], ctx.mount.limits.zoom.min)
    # First prove that each axis moves the picture at all, with one plain step.
    _check_axes_move(ctx)

    width, height = ctx.frame_size or (0, 0)
    fits = {}
    focal: list[float] = []
    for axis in ("pan", "tilt"):

        def one(axis: str = axis):
            offsets, frames = _sweep(ctx, axis, start)
            tans = [math.tan(math.radians(o)) for o in offsets]
            first = robust_line_fit(tans, _sweep_shifts(axis, offsets, frames, start, None))
            if first.slope <= 0:
                raise CalibrationError(
                    f"{axis}: the image moved the wrong way (slope {first.slope:.1f} px per tan(angle)); "
                    f"the {axis} direction is inverted: flip that axis's direction setting in the firmware"
                )
            guess = (focal[0], first.slope) if focal else (first.slope, first.slope)
            rest = _sweep_shifts(axis, offsets, frames, start, guess)
            fit = robust_line_fit(tans, rest)
            if fit.residual_rms > s.max_sweep_residual_px:
                raise MeasurementError(
                    f"{axis} sweep residual {fit.residual_rms:.2f} px exceeds {s.max_sweep_residual_px} px "
                    f"(the mount or the scene moved, or the axis skips steps)"
                )
            total = LineFit(
                first.slope + fit.slope,
                fit.intercept,
                fit.residual_rms,
                fit.n_points,
                fit.n_inliers,
                fit.slope_sigma,
            )
            samples = [
                {
                    "axis": axis,
                    "offset_deg": o,
                    "shift_px": total.slope * t + d - fit.slope * t,
                    "residual_px": d - (fit.slope * t + fit.intercept),
                }
                for o, t, d in zip(offsets, tans, rest, strict=True)
            ]
            return total, samples

        fits[axis] = retrying(f"angular scale ({axis})", s.retries + 1, ctx.progress, one)
        fit = fits[axis][0]
        focal.append(fit.slope)
        ctx.progress(f"  {axis}: {fit.slope:.2f} px per tan(angle), residual {fit.residual_rms:.3f} px")
    (fx, rx), (fy, ry) = fits["pan"], fits["tilt"]
    hfov = math.degrees(2 * math.atan(width / 2 / fx.slope))
    vfov = math.degrees(2 * math.atan(height / 2 / fy.slope))
    return AngularScale(
        fx.slope,
        fy.slope,
        hfov,
        vfov,
        fx.residual_rms,
        fy.residual_rms,
        fx.n_points + fy.n_points,
        tuple(rx + ry),
        fx.slope_sigma,
        fy.slope_sigma,
    )
