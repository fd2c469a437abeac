"""Calibration's limit-switch probe on Grbl: drive one axis slowly into its switch (`SwitchProbe`)."""

from __future__ import annotations

import logging
import math
import time

from firmware_bridge.errors import (
    FirmwareAlarm,
    MountConfigError,
    MountError,
    MountTimeout,
    NotHomedError,
)
from firmware_bridge.grbl.axes import AxisMap
from firmware_bridge.grbl.protocol import (
    RT_JOG_CANCEL,
    format_number,
)
from firmware_bridge.mount import AXES

log = logging.getLogger(__name__)


class SwitchProbe:
    """`probe_travel_end` for a `GrblMount` (a mixin over `GrblSession`)."""

    def probe_travel_end(
        self,
        axis: str,
        direction: int,
        *,
        approach_feed: float = 60.0,
        timeout: float = 120.0,
        slow_zone: float = 5.0,
    ) -> float:
        """Drive `axis` slowly into the limit switch at one end; return where it tripped (mount units).

        The real-Grbl way (needs hard limits, $21=1, so the switch itself stops the axis): a `G53 G0`
        move at the normal rate to `slow_zone` inside the firmware's travel end ($13x), then a
        `$J=G53 ... F<approach_feed>` jog to that end. The switch raises ALARM:1; after Grbl's
        "[MSG:Reset to continue]" the usual alarm recovery resets and re-reads the machine
        position, which is where the switch tripped; then all axes are homed again. If the fast
        move already trips the switch (it sits further inside than `slow_zone`), the axis is
        re-homed and the approach starts twice as far out. A jog that reaches the travel end with
        no alarm raises MountError (no switch there); past `timeout` s the jog is cancelled (0x85)
        and MountTimeout raised. This ignores the soft limits (it is meant to reach the switch),
        never the firmware's own travel.
        """
        if axis not in self.axes:
            raise MountConfigError(f"unknown axis {axis!r}: use one of {', '.join(AXES)}")
        if direction not in (-1, 1):
            raise MountConfigError(f"probe direction must be -1 (min end) or +1 (max end), got {direction!r}")
        for name, value in (("approach_feed", approach_feed), ("timeout", timeout), ("slow_zone", slow_zone)):
            if not (math.isfinite(value) and value > 0):
                raise MountConfigError(f"probe {name} must be a positive number, got {value}")
        if not self.settings.get(21):
            raise MountError(
                f"hard limits are off on {self.port} ($21=0): a limit switch would not stop {axis}; set "
                f"$21=1 to probe the switches, or calibrate without --probe-switches",
                port=self.port,
            )
        amap = self.axes[axis]
        lo, hi = amap.mount_range
        end = lo if direction < 0 else hi
        deadline = time.monotonic() + timeout
        zone = slow_zone
        with self._lock, self._io:
            while True:
                if not self._homed[axis]:
                    raise NotHomedError([axis], port=self.port)
                here = self.position()
                start = end - direction * zone
                if abs(here.value(axis) - end) > zone:
                    try:
                        self._move_to_checked(here.with_axis(axis, start), [axis])
                        self.wait_idle(max(deadline - time.monotonic(), 0.1))
                    except FirmwareAlarm as exc:
                        if exc.code != 1:
                            raise
                        log.warning(
                            "%s: %s switch tripped during the fast move to %g: re-homing, then "
                            "approaching from %g inside the travel end",
                            self.port,
                            axis,
                            start,
                            2 * zone,
                        )
                        self._home_axes(list(AXES), max(deadline - time.monotonic(), 1.0))
                        zone *= 2
                        continue
                return self._approach_switch(axis, amap, end, approach_feed, deadline, timeout)

    def _approach_switch(
        self, axis: str, amap: AxisMap, end: float, feed: float, deadline: float, timeout: float
    ) -> float:
        line = f"$J=G53 {amap.letter}{format_number(amap.to_machine(end))} F{format_number(feed)}"
        mark = self._alarm_count
        self._target = None
        self._note_motion({axis: amap.to_machine(end)})
        try:
            self._command(line)
            while True:
                report = self._read_status()
                if self._alarm_count != mark or self._needs_recovery:
                    raise self._alarm_error(f"while probing the {axis} limit switch")
                if report.state == "Idle":
                    pose = self._pose_from(report)
                    where = f"{pose.value(axis):.3f}" if pose is not None else "an unknown position"
                    raise MountError(
                        f"no limit switch tripped on {axis} up to the end of the firmware's travel "
                        f"({end:g}; stopped at {where}) on {self.port}: check the switch and its wiring, "
                        f"or the max-travel setting ${130 + AXES.index(axis)}",
                        port=self.port,
                    )
                if report.state not in ("Jog", "Run"):
                    raise MountError(
                        f"probing {axis} on {self.port} stopped in state {report.state}", port=self.port
                    )
                if time.monotonic() >= deadline:
                    self._cancel_jog()
                    raise MountTimeout(
                        f"the {axis} limit switch did not trip within {timeout:g} s on {self.port}: "
                        f"jog cancelled, the mount is stopped; raise the approach feed or the timeout",
                        port=self.port,
                    )
                time.sleep(self.poll_s)
        except FirmwareAlarm as exc:
            if exc.code != 1:
                raise
        # the alarm recovery re-read the machine position after the reset: where the switch tripped
        pose = self._pose_from(self._status)
        if pose is None:
            raise MountError(f"{self.port} did not report where the {axis} switch tripped", port=self.port)
        tripped = pose.value(axis)
        log.info("%s: %s limit switch tripped at %.3f; homing again", self.port, axis, tripped)
        self._home_axes(list(AXES), max(deadline - time.monotonic(), 30.0))
        return tripped

    def _cancel_jog(self) -> None:
        """Jog cancel (0x85): decelerate and drop the jog; wait until the mount is idle."""
        self._write(RT_JOG_CANCEL)
        deadline = time.monotonic() + self.reply_timeout_s
        while time.monotonic() < deadline:
            if self._read_status().state in ("Idle", "Alarm"):
                return
            time.sleep(self.poll_s)
