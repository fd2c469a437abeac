"""How long Grbl 1.1 takes to move and to home, from its `$$` settings (pure arithmetic + a mixin).

Units: one Grbl "mm" is one mount unit (deg, or zoom unit), so distances need no conversion; rates
($110-$112, $24, $25) are per minute, accelerations ($120-$122) per s^2.

- A move is one `G53 G0` line: Grbl's planner runs all its axes together along the straight line,
  at the fastest speed and acceleration that keep every axis within its own $11x and $12x.
- Homing (`limits_go_home` in Grbl's limits.c) runs its cycles one after another; Grbl 1.1h's
  default cycles are Z, then X and Y together. Each cycle: a seek at $25 over up to
  HOMING_SEARCH_SCALAR x the longest $13x of its axes (the firmware gives up with ALARM:9 there),
  a pull-off $27 at $25, a locate at $24 over up to HOMING_LOCATE_SCALAR x $27, a last pull-off at
  $25, and the $26 debounce delay after each of the four. Every homing axis moves at its own homing
  rate, capped by its $11x. The estimate is the worst case (a full search), so a deadline derived
  from it lets the firmware report a missing switch itself instead of being reset mid-cycle.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence

from firmware_bridge.deadlines import MotionEstimate, profile_time_s
from firmware_bridge.mount import AXES, AXIS_UNITS, Pose

HOMING_CYCLES: tuple[tuple[str, ...], ...] = (("zoom",), ("pan", "tilt"))  # HOMING_CYCLE_0, _1
HOMING_SEARCH_SCALAR = 1.5  # Grbl's HOMING_AXIS_SEARCH_SCALAR
HOMING_LOCATE_SCALAR = 5.0  # Grbl's HOMING_AXIS_LOCATE_SCALAR


def _rate(settings: Mapping[int, float], i: int) -> float:
    return settings[110 + i] / 60.0


def move_estimate(settings: Mapping[int, float], start: Pose, target: Pose) -> MotionEstimate:
    """One `G53 G0` line from `start` to `target` (mount poses): the trapezoid along the line."""
    deltas = [target.value(a) - start.value(a) for a in AXES]
    length = math.sqrt(sum(d * d for d in deltas))
    if length == 0.0:
        return MotionEstimate(0.0, "no motion")
    unit = [d / length for d in deltas]
    rate = min(_rate(settings, i) / abs(u) for i, u in enumerate(unit) if u)
    accel = min(settings[120 + i] / abs(u) for i, u in enumerate(unit) if u)
    moved = [i for i, d in enumerate(deltas) if d]
    what = ", ".join(f"{abs(deltas[i]):.4g} {AXIS_UNITS[AXES[i]]} {AXES[i]}" for i in moved)
    if len(moved) == 1:
        u = AXIS_UNITS[AXES[moved[0]]]
        speed = f"at {rate:.3g} {u}/s with {accel:.3g} {u}/s^2"
    else:
        speed = f"in one line at {rate:.3g}/s with {accel:.3g}/s^2 along it"
    figures = ", ".join(f"${110 + i}={settings[110 + i]:g} ${120 + i}={settings[120 + i]:g}" for i in moved)
    return MotionEstimate(profile_time_s(length, rate, accel), f"{what} {speed} ({figures})")


def _cycle_s(settings: Mapping[int, float], cycle: Sequence[int]) -> float:
    """One homing cycle: its four phases, each as long as its slowest axis, plus the debounces."""
    search = HOMING_SEARCH_SCALAR * max(settings[130 + i] for i in cycle)
    pulloff = settings[27]
    phases = ((search, 25), (pulloff, 25), (HOMING_LOCATE_SCALAR * pulloff, 24), (pulloff, 25))
    total = 4 * settings.get(26, 0.0) / 1000.0
    for distance, feed in phases:
        total += max(
            profile_time_s(distance, min(settings[feed], settings[110 + i]) / 60.0, settings[120 + i])
            for i in cycle
        )
    return total


def homing_cycles(axes: Iterable[str]) -> list[list[int]]:
    """The axis indexes of each homing cycle Grbl runs for `axes`, in order."""
    wanted = set(axes)
    cycles = [[AXES.index(a) for a in cycle if a in wanted] for cycle in HOMING_CYCLES]
    return [c for c in cycles if c]


def homing_cycle_estimate(settings: Mapping[int, float], axes: Iterable[str]) -> MotionEstimate:
    """`$H` for `axes`: every cycle with a full switch search (the firmware's own limit)."""
    cycles = homing_cycles(axes)
    seconds = sum(_cycle_s(settings, c) for c in cycles)
    names = " then ".join("+".join(AXES[i] for i in c) for c in cycles)
    return MotionEstimate(
        seconds,
        f"homing {names}: search {HOMING_SEARCH_SCALAR:g}x $13x at $25={settings[25]:g}, "
        f"locate at $24={settings[24]:g}, pull-off $27={settings[27]:g}",
    )


def homed_machine_position(settings: Mapping[int, float], i: int) -> float:
    """Where Grbl 1.1h leaves axis `i` after homing (machine mm): a pull-off off its switch."""
    if int(settings[23]) & (1 << i):  # homes to the low end
        return -settings[130 + i] + settings[27]
    return -settings[27]


class GrblTiming:
    """`Mount.motion_estimate` and `Mount.homing_estimate` for `GrblMount` (a mixin: it uses the
    mount's `settings` ($$), `axes` (AxisMap), `limits`, `home_pose` and `position()`)."""

    def motion_estimate(self, target: Pose, start: Pose | None = None) -> MotionEstimate | None:
        if not self.settings:  # type: ignore[attr-defined]
            return None
        start = self.position() if start is None else start  # type: ignore[attr-defined]
        return move_estimate(self.settings, start, target)  # type: ignore[attr-defined]

    def homing_estimate(self, axes: Iterable[str] | None = None) -> MotionEstimate | None:
        s: Mapping[int, float] = self.settings  # type: ignore[attr-defined]
        if not s:
            return None
        names = list(AXES) if axes is None else [a for a in AXES if a in set(axes)]
        cycle = homing_cycle_estimate(s, names)
        # then home() moves the homed axes from the switches to home_pose, clamped into the limits
        after, home = Pose(), Pose()
        for name in names:
            amap = self.axes[name]  # type: ignore[attr-defined]
            after = after.with_axis(name, amap.to_mount(homed_machine_position(s, AXES.index(name))))
            wanted = getattr(self, "home_pose", Pose()).value(name)
            home = home.with_axis(name, self.limits.axis(name).clamp(wanted))  # type: ignore[attr-defined]
        move = move_estimate(s, after, home)
        return MotionEstimate(cycle.seconds + move.seconds, f"{cycle.basis}; then {move.basis}")
