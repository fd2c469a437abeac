"""Factory calibration: measure one unit's mount and lens and build its calibration file.

The stages (issue 7), each a function of a `Mount` and a frame grabber, run by `calibrate()`:

0. `onvif_units_stage` (ONVIF cameras only, `edge.calibration.onvif_units`): degrees per pan/tilt
   camera unit from the picture; the mount then moves in those units for every later stage, and the
   file gets them as `units`.
1. `measure_mount`: home, take the usable travel of each axis (the firmware's settings; with
   `Settings.probe_switches`, opt-in, each pan/tilt far end is measured by driving the axis slowly
   into its limit switch, `Mount.probe_travel_end`), set soft limits with a margin.
2. `measure_angular_scale`: pan and tilt by known small angles at the widest zoom, measure the image
   shift by phase correlation, fit pixels per tan(angle) → focal length → horizontal/vertical FOV
   (a second pass compares each frame with the view the first focal length predicts, which removes
   the perspective bias of a plain shift).
3. `measure_zoom_curve`: step the zoom in; per step the scale change and its fixed point (the optical
   centre) from SIFT features and a similarity transform; chain the steps into m(zoom units) and fit a
   monotone table.
4. `measure_backlash`: reach the same pan (tilt) from below and from above and measure the difference.
5. `check_centring`: re-aim at a feature with the new camera model (moving with `move_optics_to`,
   which compensates the measured backlash) and report its distance in pixels from the optical centre.

Every sweep approaches its positions from one side, so backlash adds a constant offset and leaves
the measured slopes alone. Bad cases raise `CalibrationError` with the figure and the fix: a dark or
featureless scene, a camera that does not change when the mount moves, an axis that does not move,
a residual still too large after retries. Nothing is written until every stage has passed.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

from edge.calibration.backlash import measure_backlash
from edge.calibration.charuco import measure_intrinsics, measure_zoom_with_target
from edge.calibration.check import check_centring
from edge.calibration.file import Calibration, Measurement
from edge.calibration.fov import measure_angular_scale
from edge.calibration.measure import (
    FeaturelessScene,
    MeasurementError,
    require_measurable,
)
from edge.calibration.mount_stage import measure_mount, measuring_pose
from edge.calibration.onvif_units import onvif_units_stage
from edge.calibration.stage import (
    STAGES,
    AngularScale,
    CalibrationError,
    Context,
    Grab,
    MountResult,
    Progress,
    Settings,
)
from edge.calibration.target import Target
from edge.calibration.zoom import measure_zoom_curve
from edge.geometry import CameraModel
from firmware_bridge import Mount


# ---------------------------------------------------------------------------------- the whole run
def calibrate(
    mount: Mount,
    grab: Grab,
    *,
    unit_id: str,
    bridge: str = "",
    stages: Sequence[str] = STAGES,
    previous: Calibration | None = None,
    settings: Settings | None = None,
    progress: Progress | None = None,
    target: Target | None = None,
) -> Calibration:
    """Run the stages and return the new `Calibration` (not yet saved).

    Stages not in `stages` keep their values from `previous` (or the defaults). The mount stage
    always homes (the others need it), but only sets new soft limits when "mount" is selected.
    With a ChArUco `target`, the fov and zoom stages measure intrinsics from its corners
    (`edge.calibration.charuco`) instead of image shifts and scene features.
    """
    unknown = [x for x in stages if x not in STAGES]
    if unknown:
        raise CalibrationError(f"unknown stage(s) {unknown}: choose from {', '.join(STAGES)}")
    ctx = Context(mount, grab, settings or Settings(), progress or (lambda _m: None))
    try:
        onvif = onvif_units_stage(ctx, stages, previous)  # first: the stages after it measure in degrees
        cal = _run_stages(ctx, unit_id, bridge, stages, previous, target)
    except MeasurementError as exc:  # one not caught inside a stage's retry loop
        raise CalibrationError(str(exc)) from None
    if onvif is None:
        return cal
    return dataclasses.replace(cal, units=onvif.units,
                               measurements={**cal.measurements, **onvif.measurements},
                               methods={**cal.methods, **onvif.methods})


def _run_stages(
    ctx: Context,
    unit_id: str,
    bridge: str,
    stages: Sequence[str],
    previous: Calibration | None,
    target: Target | None = None,
) -> Calibration:
    mount = ctx.mount
    say = ctx.progress
    chosen = [x for x in STAGES if x in stages]
    n = len(chosen) if "mount" in chosen else len(chosen) + 1
    step = iter(range(1, n + 1))
    measurements: dict[str, Measurement] = dict(previous.measurements) if previous else {}
    methods: dict[str, Any] = dict(previous.methods) if previous else {}
    for stage in ("fov", "zoom"):
        if stage in chosen:
            methods.pop(stage, None)

    say(f"[{next(step)}/{n}] mount: connect, home, travel and soft limits")
    if "mount" in chosen or previous is None:
        mres = measure_mount(ctx)
        soft = mres.soft_limits
        travel = mres.travel.to_dict()
    else:
        mount.home(timeout=ctx.settings.move_timeout_s or mount.homing_deadline())
        soft = previous.limits()
        mount.set_limits(soft)
        travel = previous.travel
        st = mount.status()
        mres = MountResult(
            {"identity": st.firmware or "unknown", "port": st.port or mount.port},
            soft,
            soft,
            measuring_pose(soft),
        )
    start = mres.start_pose
    ctx.move_to(start[0], start[1], mount.limits.zoom.min)
    try:
        require_measurable(ctx.frame())  # also learns the frame size
    except FeaturelessScene as exc:
        raise CalibrationError(f"scene check: {exc}") from None
    width, height = ctx.frame_size or (0, 0)
    base = previous.camera_model() if previous else CameraModel(width_px=width, height_px=height)
    if (base.width_px, base.height_px) != (width, height):
        base = base.scaled_to(width, height)
    cam = base.to_dict()

    intr = None
    if target is not None and ("fov" in chosen or "zoom" in chosen):
        label = f"[{next(step)}/{n}]" if "fov" in chosen else "  "
        say(f"{label} intrinsics from the ChArUco target at the widest zoom")
        intr = measure_intrinsics(ctx, start, target)
        measurements["distortion_k1"] = Measurement(intr.k1, intr.rms_px, "", intr.views, intr.k1_sigma)
        methods["distortion"] = {
            "method": "cv2.calibrateCamera on the ChArUco views (k1; k2, k3, p1, p2 fixed at 0)"
        }
    if "fov" in chosen:
        if intr is not None:
            scale = _scale_from_intrinsics(intr, width, height)
            methods["fov"] = {
                "method": f"cv2.calibrateCamera on {intr.views} ChArUco views from a pan/tilt grid "
                "(square pixels), at the widest zoom",
                "reprojection_px": intr.rms_px,
            }
        else:
            say(f"[{next(step)}/{n}] angular scale at the widest zoom")
            scale = measure_angular_scale(ctx, start)
        # focal lengths as measured, at the lowest reachable zoom
        measurements["focal_x_px"] = Measurement(
            scale.focal_x_px, scale.residual_x_px, "px", scale.samples // 2, scale.focal_x_sigma_px
        )
        measurements["focal_y_px"] = Measurement(
            scale.focal_y_px, scale.residual_y_px, "px", scale.samples // 2, scale.focal_y_sigma_px
        )
        methods.setdefault("fov", {
            "method": "pan and tilt sweeps at the widest zoom; image shift by phase correlation, then "
            "against the view the first focal length predicts; line fit of shift vs tan(angle)",
            "sweep_deg": [x["offset_deg"] for x in scale.sweep_samples if x["axis"] == "pan"],
        })
        sweep_samples = [dict(x) for x in scale.sweep_samples]
    else:
        sweep_samples = list(previous.sweep_samples) if previous else []
    zoom_samples = list(previous.zoom_samples) if previous else []
    if "zoom" in chosen:
        say(f"[{next(step)}/{n}] zoom curve and optical centre")
        curve = measure_zoom_curve(ctx, start) if intr is None else measure_zoom_with_target(
            ctx, start, target, intr
        )
        cam.update(
            zoom_table=[list(r) for r in curve.table],
            offset_x_px=curve.optical_centre_px[0] - width / 2.0,
            offset_y_px=curve.optical_centre_px[1] - height / 2.0,
        )
        zoom_samples = [dict(x) for x in curve.samples]
        _zoom_measurements(measurements, methods, curve)
        measurements["zoom_step_residual_px"] = Measurement(
            curve.step_residual_px, curve.step_residual_px, "px", len(curve.samples) - 1
        )
        for axis in ("x", "y"):
            measurements[f"optical_centre_offset_{axis}_px"] = Measurement(
                cam[f"offset_{axis}_px"],
                curve.centre_residual_px,
                "px",
                len(curve.samples) - 1,
                curve.centre_sigma_px,
            )
    z_start = mount.limits.zoom.min
    if "fov" in chosen:
        # The FOV was measured at the lowest reachable zoom; the camera model holds it at zoom 0.
        m_start = (
            curve.magnification_at_start
            if "zoom" in chosen
            else CameraModel.from_dict(cam).magnification(z_start)
        )
        fx0, fy0 = scale.focal_x_px / m_start, scale.focal_y_px / m_start
        cam.update(
            hfov_deg=math.degrees(2 * math.atan(width / 2 / fx0)),
            vfov_deg=math.degrees(2 * math.atan(height / 2 / fy0)),
        )
        measurements["hfov_deg"] = Measurement(
            cam["hfov_deg"],
            _fov_residual_deg(width, fx0, scale.residual_x_px),
            "deg",
            scale.samples // 2,
            _fov_residual_deg(width, fx0, scale.focal_x_sigma_px / m_start),
        )
        measurements["vfov_deg"] = Measurement(
            cam["vfov_deg"],
            _fov_residual_deg(height, fy0, scale.residual_y_px),
            "deg",
            scale.samples // 2,
            _fov_residual_deg(height, fy0, scale.focal_y_sigma_px / m_start),
        )
    camera = CameraModel.from_dict(cam)
    focal = camera.focal_px(z_start)
    backlash = dict(previous.backlash) if previous else {"pan_deg": 0.0, "tilt_deg": 0.0}
    if "backlash" in chosen:
        say(f"[{next(step)}/{n}] backlash")
        lash = measure_backlash(ctx, start, focal)
        backlash = {"pan_deg": lash.pan_deg, "tilt_deg": lash.tilt_deg}
        for axis, value in (("pan", lash.pan_deg), ("tilt", lash.tilt_deg)):
            measurements[f"backlash_{axis}_deg"] = Measurement(
                value, lash.residual_deg, "deg", ctx.settings.backlash_repeats, lash.sigma_deg
            )
        methods["backlash"] = {
            "method": "the start pose reached from below and from above; image shift by phase "
            "correlation, converted with the focal length",
            "repeats": ctx.settings.backlash_repeats,
        }
    check = dict(previous.check) if previous else {}
    if "check" in chosen:
        say(f"[{next(step)}/{n}] check: re-aim at a feature")
        result = check_centring(ctx, start, camera, backlash)
        check = {"centring_error_px": result.error_px, "limit_px": result.limit_px}
        methods["check"] = {"method": "re-aim at an off-centre feature with the new model; template match"}
    # Leave the mount where it started, at the widest zoom.
    ctx.move_to(start[0], start[1], mount.limits.zoom.min)
    say(ctx.settle_report())
    if ctx.settles:
        times = sorted(x.seconds for x in ctx.settles)
        methods["settle"] = {
            "method": "after each move, frames until two consecutive ones differ by no more than twice the "
            "noise floor and the picture changed from before the move (or the ceiling)",
            "median_s": round(times[len(times) // 2], 3), "max_s": round(times[-1], 3),
            "moves": len(times), "unsettled": sum(not x.settled for x in ctx.settles),
            "floor_s": ctx.settings.settle_s, "ceiling_s": ctx.settings.settle_max_s,
            "noise_floor": round(ctx.noise_floor or 0.0, 5),
        }
    firmware = dict(mres.firmware)
    if bridge:
        firmware["bridge"] = bridge
    return Calibration(
        unit_id=unit_id,
        camera=camera.to_dict(),
        soft_limits=soft.to_dict(),
        firmware=firmware,
        travel=travel,
        backlash=backlash,
        measurements=measurements,
        zoom_samples=zoom_samples,
        check=check,
        sweep_samples=sweep_samples,
        methods=methods,
    )


def _scale_from_intrinsics(intr, width: int, height: int) -> AngularScale:
    """The zoom-0 intrinsics in the shape the scene path's FOV stage returns."""
    f = intr.focal_px
    return AngularScale(
        f, f,
        math.degrees(2 * math.atan(width / 2 / f)),
        math.degrees(2 * math.atan(height / 2 / f)),
        intr.rms_px, intr.rms_px, 2 * intr.views, (), intr.focal_sigma_px, intr.focal_sigma_px,
    )


def _zoom_measurements(measurements: dict[str, Measurement], methods: dict[str, Any], curve) -> None:
    """The zoom stage's figures, and how far the curve was measured and how it was extended."""
    n = len(curve.samples) - 1
    m_end = curve.table[-1][1]
    # An extrapolated end is as uncertain as the measured end plus the slope's error over the distance.
    sigma = math.hypot(m_end * curve.magnification_rel_sigma, curve.extension_sigma)
    measurements["magnification_max"] = Measurement(m_end, sigma, "x", n, sigma)
    if curve.extension:
        m_meas = curve.samples[-1]["fitted"]
        measurements["magnification_at_measured_end"] = Measurement(
            m_meas, m_meas * curve.magnification_rel_sigma, "x", n, m_meas * curve.magnification_rel_sigma
        )
    methods["zoom"] = {
        "method": "SIFT similarity transform per zoom step, chained; monotone fit"
        if not curve.samples[0].get("focal_px")
        else "focal length per zoom step from the ChArUco homography and the zoom-0 board pose",
        "measured_to_units": curve.measured_to_units,
        "extended_to_units": curve.extended_to_units,
        "extension": curve.extension or "none (measured to the end)",
        "steps_units": list(curve.steps_units),
        "halvings": curve.halvings,
    }
    methods["optical_centre"] = {
        "method": "weighted fixed point of the zoom steps' similarity transforms"
        if not curve.samples[0].get("focal_px")
        else "mean principal point of the intrinsics at each zoom step (ChArUco)"
    }


def _fov_residual_deg(size_px: int, focal_px: float, residual_px: float) -> float:
    """How far the FOV moves (deg) when the focal length moves by its fit residual."""
    fov = 2 * math.atan(size_px / 2 / focal_px)
    fov2 = 2 * math.atan(size_px / 2 / max(focal_px - residual_px, 1e-6))
    return abs(math.degrees(fov2 - fov))
