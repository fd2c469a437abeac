"""Stage 1, the mount: home, the usable travel of each axis (firmware settings or probed limit
switches), and soft limits a margin inside it.
"""

from __future__ import annotations

from edge.calibration.stage import CalibrationError, Context, MountResult
from firmware_bridge import AxisLimits, HomingError, Mount, MountError, SoftLimits


# ---------------------------------------------------------------------------------- 1. mount
def firmware_travel(mount: Mount) -> SoftLimits:
    """The usable travel of each axis in mount units: the firmware's own range where the backend
    exposes one (GRBL: $130-$132 max travel mapped through each axis's origin, as `axes[...]`
    `.mount_range`), else the mount's configured soft limits."""
    axes = getattr(mount, "axes", None)
    try:
        return SoftLimits(**{a: AxisLimits(*axes[a].mount_range) for a in ("pan", "tilt", "zoom")})
    except (TypeError, KeyError, AttributeError):
        return mount.limits


def measure_mount(ctx: Context) -> MountResult:
    """Home all axes, take the usable travel, set soft limits `margin` inside it on the mount.

    The usable travel comes from `firmware_travel` (GRBL: the $130-$132 max travel); with
    `settings.probe_switches` the far end of pan and tilt (away from the home switch) is then
    measured at its limit switch (`probe_far_switches`). Homing that fails (an axis that does not
    move, a missing switch) raises `CalibrationError` with a hint, and so does a probe that fails.
    """
    s = ctx.settings
    ctx.progress("  homing all axes")
    try:
        # the probe tells the far switch from the home switch by where the homing cycle ended
        timeout = s.move_timeout_s or ctx.mount.homing_deadline()
        ctx.mount.home(timeout=timeout, to_home_pose=not s.probe_switches)
    except HomingError as exc:
        raise CalibrationError(
            f"mount: homing failed: {exc}. An axis that does not move (motor, driver, wiring) or a missing "
            f"limit switch fails homing like this"
        ) from None
    status = ctx.mount.status()
    firmware = {"identity": status.firmware or "unknown", "port": status.port or ctx.mount.port}
    travel = firmware_travel(ctx.mount)
    if s.probe_switches:
        travel = probe_far_switches(ctx, travel)
        firmware["travel_from"] = "limit switches (probed)"
    limits = {}
    for axis in ("pan", "tilt"):
        lim = travel.axis(axis)
        needed = 2 * s.margin_deg + 2 * (s.sweep_steps * s.sweep_step_deg + s.preload_deg)
        if lim.max - lim.min <= needed:
            raise CalibrationError(
                f"mount: {axis} travel [{lim.min:g}, {lim.max:g}] deg is too short to calibrate (need more "
                f"than {needed:g} deg): check the firmware's max-travel setting for {axis}"
            )
        limits[axis] = AxisLimits(lim.min + s.margin_deg, lim.max - s.margin_deg)
    zlim = travel.zoom
    limits["zoom"] = AxisLimits(zlim.min + s.zoom_margin_units, zlim.max - s.zoom_margin_units)
    soft = SoftLimits(**limits)
    ctx.mount.set_limits(soft)
    start = measuring_pose(soft)
    for axis in ("pan", "tilt"):
        ctx.progress(
            f"  {axis}: travel [{travel.axis(axis).min:g}, {travel.axis(axis).max:g}] deg, soft limits "
            f"[{soft.axis(axis).min:g}, {soft.axis(axis).max:g}] deg"
        )
    ctx.progress(f"  zoom: soft limits [{soft.zoom.min:g}, {soft.zoom.max:g}] units")
    return MountResult(firmware, travel, soft, start)


def probe_far_switches(ctx: Context, travel: SoftLimits) -> SoftLimits:
    """`travel` with the far end of pan and tilt replaced by where its limit switch trips.

    The far end is the one away from where homing left the axis (the home switch). Each probe
    drives the axis into the switch and homes again (`Mount.probe_travel_end`); a backend that
    cannot probe, a switch that never trips or a timeout raises `CalibrationError` (the mount is
    stopped).
    """
    s = ctx.settings
    probed = {"pan": travel.pan, "tilt": travel.tilt, "zoom": travel.zoom}
    for axis in ("pan", "tilt"):
        lim = travel.axis(axis)
        here = ctx.mount.position().value(axis)
        direction = -1 if here - lim.min > lim.max - here else 1
        end_name = "min" if direction < 0 else "max"
        ctx.progress(
            f"  {axis}: approaching the {end_name} limit switch slowly ({s.probe_feed_deg_min:g} deg/min)"
        )
        try:
            end = ctx.mount.probe_travel_end(
                axis,
                direction,
                approach_feed=s.probe_feed_deg_min,
                timeout=s.probe_timeout_s,
                slow_zone=s.probe_slow_zone_deg,
            )
        except MountError as exc:
            raise CalibrationError(f"mount: probing the {axis} limit switch failed: {exc}") from None
        old = lim.min if direction < 0 else lim.max
        ctx.progress(f"  {axis}: {end_name} switch at {end:.3f} deg (the firmware's travel ends at {old:g})")
        try:
            probed[axis] = AxisLimits(end, lim.max) if direction < 0 else AxisLimits(lim.min, end)
        except ValueError as exc:
            raise CalibrationError(
                f"mount: the probed {axis} switch at {end:.3f} deg leaves no travel: {exc}"
            ) from None
    return SoftLimits(**probed)


def measuring_pose(soft: SoftLimits) -> tuple[float, float]:
    """Where the optical stages measure: straight ahead when that is inside the limits, else
    mid-travel (pan_deg, tilt_deg)."""
    pan, tilt = (0.0 if lim.contains(0.0) else (lim.min + lim.max) / 2 for lim in (soft.pan, soft.tilt))
    return (float(pan), float(tilt))
