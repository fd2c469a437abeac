"""Motion deadlines: how long a move or a homing cycle may take, derived from the firmware's settings.

A wait for motion ends at DEADLINE_FACTOR x the estimate + DEADLINE_SLACK_S. The factor absorbs a
machine slower than its settings (planner junctions, a loaded motor); the slack covers the start of
motion and the status polls. A backend that cannot estimate its motion waits
UNKNOWN_MOTION_DEADLINE_S. A `Deadline` is a float that remembers its estimate, so the timeout error
can say which figure was exceeded (`describe_timeout`). Backends make the estimates
(`Mount.motion_estimate`, `Mount.homing_estimate`); this module only holds the shared arithmetic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware_bridge.errors import MountConfigError

__all__ = ["DEADLINE_FACTOR", "DEADLINE_SLACK_S", "UNKNOWN_MOTION_DEADLINE_S", "Deadline", "MotionEstimate",
           "describe_timeout", "profile_time_s"]

DEADLINE_FACTOR = 1.5  # x the estimate: room for a machine slower than its settings
DEADLINE_SLACK_S = 2.0  # + this: the start of motion, serial round trips, status polls
UNKNOWN_MOTION_DEADLINE_S = 60.0  # for a backend with no estimate (test doubles, future backends)


def profile_time_s(distance: float, rate: float, accel: float) -> float:
    """Seconds to cover `distance` from rest to rest at up to `rate` (units/s), speeding up and
    braking at `accel` (units/s^2): a trapezoid, or a triangle when the rate is never reached."""
    d = abs(distance)
    if d == 0.0:
        return 0.0
    if not (rate > 0 and accel > 0):
        raise MountConfigError(f"a rate and an acceleration must be above 0 (got {rate}, {accel})")
    if d >= rate * rate / accel:
        return d / rate + rate / accel
    return 2.0 * math.sqrt(d / accel)


@dataclass(frozen=True)
class MotionEstimate:
    """How long a motion takes by the firmware's settings, and the figures that say so (`basis`,
    e.g. "180 deg pan at 8.3 deg/s with 10 deg/s^2")."""

    seconds: float
    basis: str

    @property
    def deadline_s(self) -> float:
        """The estimate with its margin: DEADLINE_FACTOR x seconds + DEADLINE_SLACK_S."""
        return self.seconds * DEADLINE_FACTOR + DEADLINE_SLACK_S

    def __str__(self) -> str:
        return (f"estimated {self.seconds:.1f} s for {self.basis}; deadline "
                f"{DEADLINE_FACTOR:g}x + {DEADLINE_SLACK_S:g} s")  # fmt: skip


class Deadline(float):
    """A timeout in seconds that keeps what it was derived from, so the `MountTimeout` raised when
    it passes can say which figure was exceeded (`describe_timeout`). Goes wherever a float does."""

    estimate: MotionEstimate | None
    floor_s: float

    def __new__(cls, estimate: MotionEstimate | None, floor_s: float = 0.0) -> Deadline:
        base = estimate.deadline_s if estimate is not None else UNKNOWN_MOTION_DEADLINE_S
        self = super().__new__(cls, max(base, float(floor_s)))
        self.estimate, self.floor_s = estimate, float(floor_s)
        return self

    def at_least(self, floor_s: float | None) -> Deadline:
        """The same deadline, but never shorter than `floor_s` (None: unchanged)."""
        return self if floor_s is None else Deadline(self.estimate, max(self.floor_s, floor_s))

    def why(self) -> str:
        if self.floor_s >= float(self) and self.floor_s > 0:
            return f"the configured minimum of {self.floor_s:g} s"
        if self.estimate is None:
            return "the backend gives no motion estimate"
        return str(self.estimate)


def describe_timeout(timeout: float) -> str:
    """'32.3 s (estimated 21.5 s for ...; deadline 1.5x + 2 s)' for a `Deadline`, '20 s' for a number."""
    if isinstance(timeout, Deadline):
        return f"{float(timeout):.1f} s ({timeout.why()})"
    return f"{timeout:g} s"
