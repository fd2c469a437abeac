"""The ONVIF stage: degrees per pan/tilt unit of an ONVIF camera, measured from its picture.

A stepper mount counts in degrees already; an ONVIF camera counts in its own spaces (most in the
generic [-1, 1]), and how many degrees one unit turns is the camera model's secret. The angular-scale
stage cannot tell it: a pan sweep measures focal length × angle, and the angle is what is unknown here.
So this stage measures the focal length in a way that needs no angle: a camera turning about its
centre maps one view onto the next by `K R K⁻¹`, and only the true focal length makes that map a
rotation. For pairs of frames a pan step apart (and a tilt step apart), at the widest zoom:

1. SIFT matches between the two frames, RANSAC homography inliers (`edge.calibration.measure`);
2. for a focal length f, each pair's rays `K⁻¹ x` are rotated onto each other by the best rotation
   (Kabsch, closed form); the f that leaves the least angular residual over all pairs is the focal
   length (a scan, then golden-section refinement);
3. each pair's rotation angle about the image's vertical (pan) or horizontal (tilt) axis, over the
   camera units the camera reports it moved, gives degrees per unit (a least-squares slope through 0).

The principal point is taken at the frame centre (the zoom stage measures the optical centre later;
a few pixels off move the focal length by far less than the step sizes here resolve). The result
replaces the mount's unit map (`OnvifMount.set_units`), so every later stage measures in true degrees.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from edge.calibration.measure import FewFeatures, WeakMatch, _features, to_gray
from edge.calibration.stage import CalibrationError, Context

PAN_STEP_DEG = 12.0  # nominal degrees (the uncalibrated map): about a fifth of a typical widest view
TILT_STEP_DEG = 9.0
WIDE_FRACTION = 0.25  # the second pass's steps: a quarter of the view (pairs up to half a view apart)
MIN_MATCHES = 40
STILL_PX = 1.0  # a step that moves the picture less than this turned nothing
MAX_RESIDUAL_PX = 1.5  # RMS of the rotation fit: above it the camera does not turn about its centre


@dataclass(frozen=True)
class UnitScale:
    """What the stage measured: degrees per camera unit on pan and tilt (signed: negative where the
    camera turns the other way), their standard errors (jackknife over the frame pairs, so the focal
    length's error is in them), the focal length at the widest zoom (px), the
    rotation fit's RMS residual (px), and one sample per frame pair."""

    pan_deg_per_unit: float
    tilt_deg_per_unit: float
    pan_sigma: float
    tilt_sigma: float
    focal_px: float
    residual_px: float
    samples: tuple[dict[str, Any], ...]


@dataclass(frozen=True)
class _Pair:
    axis: str
    units: float  # camera units moved (reported by the camera)
    src: np.ndarray  # (n, 2) pixels in the first frame, centred on the principal point
    dst: np.ndarray  # the same points in the second frame


def matched_points(before: np.ndarray, after: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Matched pixels (n x 2 each) between two frames: SIFT, ratio test, RANSAC homography inliers."""
    a8 = np.clip(to_gray(before) * 255.0, 0, 255).astype(np.uint8)
    b8 = np.clip(to_gray(after) * 255.0, 0, 255).astype(np.uint8)
    ka, da = _features(a8)
    kb, db = _features(b8)
    if da is None or db is None or len(ka) < MIN_MATCHES or len(kb) < MIN_MATCHES:
        raise FewFeatures(f"too few image features ({len(ka)} and {len(kb)}) to measure a pan or tilt step")
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(da, db, k=2)
    good = [m for m, *rest in pairs if rest and m.distance < 0.75 * rest[0].distance]
    if len(good) < MIN_MATCHES:
        raise WeakMatch(f"only {len(good)} features match across the step (need {MIN_MATCHES})")
    src = np.float64([ka[m.queryIdx].pt for m in good])
    dst = np.float64([kb[m.trainIdx].pt for m in good])
    _, mask = cv2.findHomography(src, dst, cv2.RANSAC, 1.5)
    keep = mask.ravel().astype(bool) if mask is not None else np.zeros(len(src), bool)
    if keep.sum() < MIN_MATCHES:
        raise WeakMatch(f"only {int(keep.sum())} matches agree on one view change (need {MIN_MATCHES})")
    return src[keep], dst[keep]


def _rays(px: np.ndarray, focal: float) -> np.ndarray:
    rays = np.column_stack([px / focal, np.ones(len(px))])
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def _rotation(src: np.ndarray, dst: np.ndarray, focal: float) -> tuple[np.ndarray, float]:
    """The rotation taking the rays of `src` onto those of `dst` (Kabsch), and the sum of squared
    residuals (radians²)."""
    a, b = _rays(src, focal), _rays(dst, focal)
    u, _, vt = np.linalg.svd(b.T @ a)
    d = np.sign(np.linalg.det(u @ vt))
    r = u @ np.diag([1.0, 1.0, d]) @ vt
    return r, float(((a @ r.T - b) ** 2).sum())


def fit_focal(pairs: list[_Pair], width: int) -> tuple[float, float]:
    """The focal length (px) whose rotations explain every pair best, and the RMS residual (px)."""

    def cost(f: float) -> float:  # squared residuals in pixels (radians shrink as f grows: scale back)
        return f * f * sum(_rotation(p.src, p.dst, f)[1] for p in pairs)

    grid = np.geomspace(0.2 * width, 20.0 * width, 90)
    costs = [cost(f) for f in grid]
    i = int(np.argmin(costs))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    golden = (math.sqrt(5) - 1) / 2
    a, b = hi - golden * (hi - lo), lo + golden * (hi - lo)
    ca, cb = cost(a), cost(b)
    for _ in range(60):
        if ca < cb:
            hi, b, cb = b, a, ca
            a = hi - golden * (hi - lo)
            ca = cost(a)
        else:
            lo, a, ca = a, b, cb
            b = lo + golden * (hi - lo)
            cb = cost(b)
    focal = (lo + hi) / 2
    n = sum(len(p.src) for p in pairs)
    return focal, math.sqrt(cost(focal) / max(n, 1))


def _camera_xy(ctx: Context) -> tuple[float, float]:
    x, y, _ = ctx.mount.units.to_camera(ctx.mount.position())  # type: ignore[attr-defined]
    return x, y


def _frames(ctx: Context, axis: str, start: tuple[float, float],
            step: float) -> list[tuple[float, np.ndarray]]:
    """Frames at start - step, start and start + step on `axis` (nominal degrees), each approached from
    below (so a camera's backlash is the same at all three), with the camera units it reports."""
    s = ctx.settings
    i = 0 if axis == "pan" else 1
    out = []
    for k in (-1, 0, 1):
        target = list(start)
        target[i] += k * step
        low = list(target)
        low[i] -= s.preload_deg
        ctx.move_to(*low, ctx.mount.limits.zoom.min)
        ctx.move_to(*target)
        out.append((_camera_xy(ctx)[i], ctx.frame()))
    return out


def _step_pairs(ctx: Context, axis: str, start: tuple[float, float], step: float) -> list[_Pair]:
    """Frame pairs one and two `step`s (nominal degrees) apart on `axis`, points centred on the frame."""
    shots = _frames(ctx, axis, start, step)
    height, width = shots[0][1].shape[:2]
    centre = np.array([width / 2.0, height / 2.0])
    pairs = []
    for (u0, f0), (u1, f1) in ((shots[0], shots[1]), (shots[1], shots[2]), (shots[0], shots[2])):
        if abs(u1 - u0) < 1e-6:
            raise CalibrationError(
                f"onvif units: the camera reports the same {axis} position after a {step:g} deg step: "
                f"its {axis} does not move (check the camera's PTZ settings)")
        try:
            src, dst = matched_points(f0, f1)
        except WeakMatch as exc:
            raise CalibrationError(
                f"onvif units: {axis} step of {u1 - u0:+.4f} camera units: {exc}; point the camera at a "
                f"textured scene that fills the view at the widest zoom") from None
        moved = float(np.median(np.linalg.norm(dst - src, axis=1)))
        if moved < STILL_PX:
            raise CalibrationError(
                f"onvif units: the picture did not move ({moved:.2f} px) when the camera's {axis} moved "
                f"{u1 - u0:+.4f} units: a digital PTZ (a crop, which turns nothing at the widest zoom) "
                f"cannot be calibrated, or --camera is not this camera's picture")
        pairs.append(_Pair(axis, u1 - u0, src - centre, dst - centre))
    return pairs


def _slopes(pairs: list[_Pair], focal: float) -> tuple[dict[str, tuple[float, float]], list[dict[str, Any]]]:
    """Per axis (degrees per unit, its standard error) from each pair's rotation angle; the samples."""
    samples, slopes = [], {}
    for axis in ("pan", "tilt"):
        units, angles = [], []
        for p in (q for q in pairs if q.axis == axis):
            rotation, _ = _rotation(p.src, p.dst, focal)
            vector = cv2.Rodrigues(rotation)[0].ravel()
            shift = (p.dst - p.src).mean(axis=0)
            # pan right moves the scene left (dx < 0); tilt up moves it down (dy > 0), image y down
            sign = -np.sign(shift[0]) if axis == "pan" else np.sign(shift[1])
            angle = math.degrees(abs(vector[1] if axis == "pan" else vector[0])) * float(sign)
            units.append(p.units)
            angles.append(angle)
            samples.append({"axis": axis, "camera_units": p.units, "angle_deg": angle, "matches": len(p.src)})
        u, a = np.array(units), np.array(angles)
        slope = float((u @ a) / (u @ u))
        spread = a - slope * u
        slopes[axis] = (slope, float(math.sqrt((spread @ spread) / max(len(u) - 1, 1) / (u @ u))))
    return slopes, samples


def _wide_steps(ctx: Context, start: tuple[float, float], focal: float,
                slopes: dict[str, tuple[float, float]]) -> tuple[float, float]:
    """Nominal steps that turn the camera by WIDE_FRACTION of its view (the perspective that tells the
    focal length grows with the angle), kept inside the soft limits."""
    width, height = ctx.frame_size or (0, 0)
    units: Any = ctx.mount.units  # type: ignore[attr-defined]
    lim = ctx.mount.limits
    out = []
    for axis, size, nominal, centre in (("pan", width, units.pan_deg_per_unit, start[0]),
                                        ("tilt", height, units.tilt_deg_per_unit, start[1])):
        view_deg = math.degrees(2 * math.atan(size / 2 / focal))
        step = WIDE_FRACTION * view_deg / abs(slopes[axis][0]) * abs(nominal)
        room = min(centre - lim.axis(axis).min - ctx.settings.preload_deg, lim.axis(axis).max - centre)
        out.append(max(min(step, room), 1.0))
    return out[0], out[1]


def measure_onvif_units(ctx: Context, start: tuple[float, float] = (0.0, 0.0)) -> UnitScale:
    """Degrees per pan and tilt unit at the widest zoom (see the module docstring): a first pass of
    fixed nominal steps, then one of steps a quarter of the view wide, all pairs fitted together."""
    pairs = _step_pairs(ctx, "pan", start, PAN_STEP_DEG) + _step_pairs(ctx, "tilt", start, TILT_STEP_DEG)
    width = (ctx.frame_size or (0, 0))[0]
    focal, _ = fit_focal(pairs, width)
    pan_step, tilt_step = _wide_steps(ctx, start, focal, _slopes(pairs, focal)[0])
    pairs += _step_pairs(ctx, "pan", start, pan_step) + _step_pairs(ctx, "tilt", start, tilt_step)
    focal, residual = fit_focal(pairs, width)
    if residual > MAX_RESIDUAL_PX:
        raise CalibrationError(
            f"onvif units: the views do not fit a camera turning about its centre (residual "
            f"{residual:.2f} px over {MAX_RESIDUAL_PX} px): keep the scene still and far (metres, not "
            f"centimetres) from the camera")
    slopes, samples = _slopes(pairs, focal)
    sigma = _jackknife_sigma(pairs, width)
    ctx.progress(
        f"  focal length {focal:.1f} px at the widest zoom (rotation fit, residual {residual:.2f} px); "
        f"pan {slopes['pan'][0]:.3f} ± {sigma['pan']:.3f} deg/unit, tilt {slopes['tilt'][0]:.3f} ± "
        f"{sigma['tilt']:.3f} deg/unit")
    return UnitScale(slopes["pan"][0], slopes["tilt"][0], sigma["pan"], sigma["tilt"], focal,
                     residual, tuple(samples))


def _jackknife_sigma(pairs: list[_Pair], width: int) -> dict[str, float]:
    """Standard errors of degrees per unit, the focal length's error included: the whole fit (focal
    length, then slopes) repeated leaving out one pair at a time (the jackknife)."""
    estimates: dict[str, list[float]] = {"pan": [], "tilt": []}
    for i in range(len(pairs)):
        rest = pairs[:i] + pairs[i + 1:]
        slopes, _ = _slopes(rest, fit_focal(rest, width)[0])
        for axis in estimates:
            estimates[axis].append(slopes[axis][0])
    n = len(pairs)
    return {axis: float(math.sqrt((n - 1) / n * np.sum((np.array(v) - np.mean(v)) ** 2)))
            for axis, v in estimates.items()}


@dataclass(frozen=True)
class UnitsResult:
    """The calibration file's `units` object and the figures and method the stage adds to it."""

    units: dict[str, float]
    measurements: dict[str, Any]
    methods: dict[str, Any]


def onvif_units_stage(ctx: Context, stages: Any, previous: Any) -> UnitsResult | None:
    """Run this stage on a mount with a unit map (an ONVIF camera; None for any other mount) and leave
    the mount in the measured units, so the stages after it measure in true degrees. Without the fov
    stage a previous file's `units` are kept (and used)."""
    from edge.calibration.file import Measurement
    from firmware_bridge.onvif.units import OnvifUnits

    mount: Any = ctx.mount
    if not callable(getattr(mount, "set_units", None)):
        return None
    kept = dict(previous.units) if previous is not None and previous.units else {}
    if "fov" not in stages and kept:
        mount.set_units(OnvifUnits.from_dict(kept, source="calibration (kept)"))
        return UnitsResult(kept, {}, {})
    ctx.progress("[0] onvif units: degrees per pan/tilt camera unit, from the picture")
    mount.home(timeout=ctx.settings.move_timeout_s or mount.homing_deadline())
    base = OnvifUnits.default(mount.spaces)  # measured from the plain map, whatever a file said before
    mount.set_units(base)
    lim = mount.limits
    start = tuple(0.0 if axis.contains(0.0) else (axis.min + axis.max) / 2 for axis in (lim.pan, lim.tilt))
    scale = measure_onvif_units(ctx, start)  # type: ignore[arg-type]
    units = OnvifUnits(scale.pan_deg_per_unit, base.pan_centre, scale.tilt_deg_per_unit, base.tilt_centre,
                       base.zoom_units_per_unit, base.zoom_min, source="calibration")
    mount.set_units(units)
    per_axis = len(scale.samples) // 2
    measurements = {
        "pan_deg_per_unit": Measurement(units.pan_deg_per_unit, scale.residual_px, "deg/unit", per_axis,
                                        scale.pan_sigma),
        "tilt_deg_per_unit": Measurement(units.tilt_deg_per_unit, scale.residual_px, "deg/unit", per_axis,
                                         scale.tilt_sigma),
        "rotation_focal_px": Measurement(scale.focal_px, scale.residual_px, "px", len(scale.samples)),
    }
    methods = {"onvif_units": {
        "method": "pan and tilt steps at the widest zoom; SIFT matches; the focal length that makes each "
                  "pair's view change a rotation (Kabsch), then each rotation's angle over the camera units "
                  "the camera reported",
        "first_steps_deg_nominal": [PAN_STEP_DEG, TILT_STEP_DEG],
        "second_steps": f"{WIDE_FRACTION:g} of the view",
        "samples": [dict(x) for x in scale.samples],
        "zoom": "zoom units linear in the camera's zoom space (zoom_units_per_unit); its magnification "
                "curve is the zoom stage's camera.zoom_table",
    }}
    return UnitsResult(units.to_dict(), measurements, methods)
