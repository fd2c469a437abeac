"""How long Modbus drives take to move and to home, from the profile's axis settings (`AxisDrive`).

Each axis is its own drive: a move triggers them all at once and lasts as long as the slowest one,
each a trapezoid at its PR0 speed (`rpm_for(max_rate_units_s)`, so the rpm rounding counts) and
its ramp (`accel_ms` per 1000 rpm). Homing (all axes at once) seeks the negative switch at
`homing_high_rpm` over up to HOMING_SEARCH_SCALAR x `max_travel_units`, then backs off at
`homing_low_rpm` by the drive's pull-off, which the bus cannot read: PULLOFF_ALLOWANCE_UNITS.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

from firmware_bridge.deadlines import MotionEstimate, profile_time_s
from firmware_bridge.modbus.profile import AxisDrive
from firmware_bridge.mount import AXES, AXIS_UNITS, Pose

HOMING_SEARCH_SCALAR = 1.5  # a drive that finds no switch within this x its travel raises an alarm
PULLOFF_ALLOWANCE_UNITS = 10.0  # the most a drive's homing pull-off is assumed to be (not readable)


def drive_accel(drive: AxisDrive) -> float:
    """The drive's ramp in mount units/s^2 (`accel_ms` milliseconds per 1000 rpm)."""
    return 1000.0 / 60.0 * drive.units_per_rev / (drive.accel_ms / 1000.0)


def rpm_speed(drive: AxisDrive, rpm: float) -> float:
    """Motor rpm -> mount units per second."""
    return rpm / 60.0 * drive.units_per_rev


def move_estimate(drives: Mapping[str, AxisDrive], start: Pose, target: Pose) -> MotionEstimate:
    """One move: every axis's drive on its own, the slowest one sets the time."""
    worst, basis = 0.0, "no motion"
    for axis in AXES:
        distance = abs(target.value(axis) - start.value(axis))
        if not distance:
            continue
        drive = drives[axis]
        rate, accel = rpm_speed(drive, drive.rpm_for(drive.max_rate_units_s)), drive_accel(drive)
        seconds = profile_time_s(distance, rate, accel)
        if seconds >= worst:
            u = AXIS_UNITS[axis]
            worst = seconds
            basis = (f"{distance:.4g} {u} {axis} at {rate:.3g} {u}/s with {accel:.3g} {u}/s^2 "
                     f"(max_rate_units_s={drive.max_rate_units_s:g}, accel_ms={drive.accel_ms})")  # fmt: skip
    return MotionEstimate(worst, basis)


def homing_cycle_estimate(drives: Mapping[str, AxisDrive], axes: Iterable[str]) -> MotionEstimate:
    """The drives' homing of `axes` (run together): the slowest full search plus its pull-off."""
    worst, basis = 0.0, "no axes"
    for axis in axes:
        drive = drives[axis]
        accel = drive_accel(drive)
        search = HOMING_SEARCH_SCALAR * drive.max_travel_units
        seconds = profile_time_s(search, rpm_speed(drive, drive.homing_high_rpm), accel) + profile_time_s(
            PULLOFF_ALLOWANCE_UNITS, rpm_speed(drive, drive.homing_low_rpm), accel
        )
        if seconds >= worst:
            worst = seconds
            basis = (f"homing {axis}: search {HOMING_SEARCH_SCALAR:g}x max_travel_units="
                     f"{drive.max_travel_units:g} at homing_high_rpm={drive.homing_high_rpm}, pull-off at "
                     f"homing_low_rpm={drive.homing_low_rpm}")  # fmt: skip
    return MotionEstimate(worst, basis)


class ModbusTiming:
    """`Mount.motion_estimate` and `Mount.homing_estimate` for `ModbusMount` (a mixin: it uses the
    mount's `axes` (AxisDrive per axis), `limits`, `home_pose` and `position()`)."""

    def motion_estimate(self, target: Pose, start: Pose | None = None) -> MotionEstimate | None:
        start = self.position() if start is None else start  # type: ignore[attr-defined]
        return move_estimate(self.axes, start, target)  # type: ignore[attr-defined]

    def homing_estimate(self, axes: Iterable[str] | None = None) -> MotionEstimate | None:
        drives: Mapping[str, AxisDrive] = self.axes  # type: ignore[attr-defined]
        names = list(AXES) if axes is None else [a for a in AXES if a in set(axes)]
        cycle = homing_cycle_estimate(drives, names)
        after, home = Pose(), Pose()  # the drives stop at their home switch (+ a pull-off)
        for name in names:
            after = after.with_axis(name, drives[name].home_units)
            wanted = getattr(self, "home_pose", Pose()).value(name)
            home = home.with_axis(name, self.limits.axis(name).clamp(wanted))  # type: ignore[attr-defined]
        move = move_estimate(drives, after, home)
        return MotionEstimate(cycle.seconds + move.seconds, f"{cycle.basis}; then {move.basis}")
