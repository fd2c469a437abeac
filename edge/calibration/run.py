"""Factory calibration: measure one unit's mount and lens and build its calibration file.

The stages (issue 7), each a function of a `Mount` and a frame grabber, run by `calibrate()`:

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

import math
from collections.abc import Sequence

from edge.calibration.backlash import measure_backlash
from edge.calibration.check import check_centring
from edge.calibration.file import Calibration, Measurement
from edge.calibration.fov import measure_angular_scale
from edge.calibration.measure import (
    FeaturelessScene,
    MeasurementError,
    require_texture,
)
from edge.calibration.mount_stage import measure_mount, measuring_pose
from edge.calibration.stage import (
    STAGES,
    CalibrationError,
    Context,
    Grab,
    MountResult,
    Progress,
    Settings,
)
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
) -> Calibration:
    """Run the stages and return the new `Calibration` (not yet saved).

    Stages not in `stages` keep their values from `previous` (or the defaults). The mount stage
    always homes (the others need it), but only sets new soft limits when "mount" is selected.
    """
    unknown = [x for x in stages if x not in STAGES]
    if unknown:
        raise CalibrationError(f"unknown stage(s) {unknown}: choose from {', '.join(STAGES)}")
    ctx = Context(mount, grab, settings or Settings(), progress or (lambda _m: None))
    try:
        return _run_stages(ctx, unit_id, bridge, stages, previous)
    except MeasurementError as exc:  # one not caught inside a stage's retry loop
        raise CalibrationError(str(exc)) from None


def _run_stages(
    ctx: Context, unit_id: str, bridge: str, stages: Sequence[str], previous: Calibration | None
) -> Calibration:
    mount = ctx.mount
    say = ctx.progress
    chosen = [x for x in STAGES if x in stages]
    n = len(chosen) if "mount" in chosen else len(chosen) + 1
    step = iter(range(1, n + 1))
    measurements: dict[str, Measurement] = dict(previous.measurements) if previous else {}

    say(f"[{next(step)}/{n}] mount: connect, home, travel and soft limits")
    if "mount" in chosen or previous is None:
        mres = measure_mount(ctx)
        soft = mres.soft_limits
        travel = mres.travel.to_dict()
    else:
        mount.home(timeout=ctx.settings.move_timeout_s)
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
        require_texture(ctx.frame())  # also learns the frame size
    except FeaturelessScene as exc:
        raise CalibrationError(f"scene check: {exc}") from None
    width, height = ctx.frame_size or (0, 0)
    base = previous.camera_model() if previous else CameraModel(width_px=width, height_px=height)
    if (base.width_px, base.height_px) != (width, height):
        base = base.scaled_to(width, height)
    cam = base.to_dict()

    if "fov" in chosen:
        say(f"[{next(step)}/{n}] angular scale at the widest zoom")
        scale = measure_angular_scale(ctx, start)
        # focal lengths as measured, at the lowest reachable zoom
        measurements["focal_x_px"] = Measurement(
            scale.focal_x_px, scale.residual_x_px, "px", scale.samples // 2
        )
        measurements["focal_y_px"] = Measurement(
            scale.focal_y_px, scale.residual_y_px, "px", scale.samples // 2
        )
        sweep_samples = [dict(x) for x in scale.sweep_samples]
    else:
        sweep_samples = list(previous.sweep_samples) if previous else []
    zoom_samples = list(previous.zoom_samples) if previous else []
    if "zoom" in chosen:
        say(f"[{next(step)}/{n}] zoom curve and optical centre")
        curve = measure_zoom_curve(ctx, start)
        cam.update(
            zoom_table=[list(r) for r in curve.table],
            offset_x_px=curve.optical_centre_px[0] - width / 2.0,
            offset_y_px=curve.optical_centre_px[1] - height / 2.0,
        )
        zoom_samples = [dict(x) for x in curve.samples]
        measurements["magnification_max"] = Measurement(
            curve.table[-1][1],
            curve.table[-1][1] * curve.magnification_rel_sigma,
            "x",
            len(curve.samples) - 1,
        )
        measurements["zoom_step_residual_px"] = Measurement(
            curve.step_residual_px, curve.step_residual_px, "px", len(curve.samples) - 1
        )
        measurements["optical_centre_offset_x_px"] = Measurement(
            cam["offset_x_px"], curve.centre_residual_px, "px", len(curve.samples) - 1
        )
        measurements["optical_centre_offset_y_px"] = Measurement(
            cam["offset_y_px"], curve.centre_residual_px, "px", len(curve.samples) - 1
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
            cam["hfov_deg"], _fov_residual_deg(width, fx0, scale.residual_x_px), "deg", scale.samples // 2
        )
        measurements["vfov_deg"] = Measurement(
            cam["vfov_deg"], _fov_residual_deg(height, fy0, scale.residual_y_px), "deg", scale.samples // 2
        )
    camera = CameraModel.from_dict(cam)
    focal = camera.focal_px(z_start)
    backlash = dict(previous.backlash) if previous else {"pan_deg": 0.0, "tilt_deg": 0.0}
    if "backlash" in chosen:
        say(f"[{next(step)}/{n}] backlash")
        lash = measure_backlash(ctx, start, focal)
        backlash = {"pan_deg": lash.pan_deg, "tilt_deg": lash.tilt_deg}
        measurements["backlash_pan_deg"] = Measurement(
            lash.pan_deg, lash.residual_deg, "deg", ctx.settings.backlash_repeats
        )
        measurements["backlash_tilt_deg"] = Measurement(
            lash.tilt_deg, lash.residual_deg, "deg", ctx.settings.backlash_repeats
        )
    check = dict(previous.check) if previous else {}
    if "check" in chosen:
        say(f"[{next(step)}/{n}] check: re-aim at a feature")
        result = check_centring(ctx, start, camera, backlash)
        check = {"centring_error_px": result.error_px, "limit_px": result.limit_px}
    # Leave the mount where it started, at the widest zoom.
    ctx.move_to(start[0], start[1], mount.limits.zoom.min)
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
    )


def _fov_residual_deg(size_px: int, focal_px: float, residual_px: float) -> float:
    """How far the FOV moves (deg) when the focal length moves by its fit residual."""
    fov = 2 * math.atan(size_px / 2 / focal_px)
    fov2 = 2 * math.atan(size_px / 2 / max(focal_px - residual_px, 1e-6))
    return abs(math.degrees(fov2 - fov))
