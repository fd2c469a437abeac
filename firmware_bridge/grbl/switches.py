"""Homing when an axis rests on a limit switch (`SwitchRelease`, a mixin over `GrblSession`).

Grbl wires both switches of an axis to one input, so it cannot tell which one is pressed. An axis
left on its far switch (a move that tripped it, calibration's switch probe) makes `$H` fail at once
with ALARM:8: the cycle takes the pressed pin for its homing switch, pulls off further into the far
one and finds the pin still active. The one recovery that works on the real firmware: unlock (`$X`,
the only place this bridge sends it), turn soft and hard limits off (`$20=0`, `$21=0`: a hard limit
also fires when a switch *releases*), jog a short way off the switch, restore both settings (in a
`finally`, so also when the jog fails), then `$H` again. Every settings change is logged.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Iterator

from firmware_bridge.errors import HomingError, MountError
from firmware_bridge.grbl.protocol import format_number, format_setting
from firmware_bridge.mount import AXES

log = logging.getLogger(__name__)

LIMIT_SETTINGS = {20: 0.0, 21: 0.0}  # soft limits, hard limits: off while backing off a switch


class SwitchRelease:
    """`$H` with the limit-switch recovery, and the bookkeeping of which end a switch trip was at."""

    _motion_dirs: dict[str, int]  # axis -> +1/-1: the direction of the last motion we sent
    _switch_end: dict[str, int]  # axis -> +1 (machine 0 end) / -1 (-$13x end) it rests on a switch at
    _homed_once = False  # the firmware's position count is from a homing cycle we saw

    # ---- bookkeeping ------------------------------------------------------------------------------
    def _note_motion(self, machine_targets: dict[str, float]) -> None:
        """Remember the direction of each axis of a move or jog about to be sent (machine units)."""
        here = self._status.machine_position(self._wco) if self._status is not None else None
        dirs = {}
        for axis, target in machine_targets.items():
            if here is not None and target != here[AXES.index(axis)]:
                dirs[axis] = 1 if target > here[AXES.index(axis)] else -1
        self._motion_dirs = dirs

    def _note_switch_trip(self, pins: str) -> None:
        """After ALARM:1: an axis whose limit pin is still active rests on the switch it was moving
        towards (the end is unknown when we did not send that motion)."""
        ends = dict(getattr(self, "_switch_end", {}))
        for axis, direction in getattr(self, "_motion_dirs", {}).items():
            if self.axes[axis].letter in pins:
                ends[axis] = direction
        self._switch_end = ends
        self._motion_dirs = {}

    # ---- homing ------------------------------------------------------------------------------------
    def _home_line(self, line: str, axes: list[str], timeout: float) -> None:
        """Send `$H…` and wait for it; on ALARM:8 with an axis on a switch, back off it and retry."""
        try:
            self._command(line, timeout=timeout)
        except HomingError as exc:
            if exc.code != 8:
                raise
            self._release_switches(axes, exc)
            log.info("%s: homing again after backing off the limit switch", self.port)
            self._command(line, timeout=timeout)
        self._homed_once = True
        self._switch_end = {}

    def _release_switches(self, axes: list[str], failure: HomingError) -> None:
        report = self._read_status()
        on_switch = [a for a in axes if self.axes[a].letter in report.pins]
        if not on_switch:
            raise HomingError(
                f"{failure}; no limit pin is active now, so the pull-off ($27={self.settings.get(27, 0):g}) "
                f"did not clear the homing switch: raise $27, or check the switch wiring",
                code=8,
                port=self.port,
            ) from failure
        ends = {axis: self._switch_end_of(axis, report, failure) for axis in on_switch}
        # an axis on its homing switch needs nothing: the cycle's pull-off leaves that one
        plan = {axis: -end for axis, end in ends.items() if end != self._homing_end(axis)}
        if not plan:
            raise HomingError(
                f"{failure}; {', '.join(on_switch)} rests on its homing switch and the pull-off "
                f"($27={self.settings.get(27, 0):g}) does not clear it: raise $27",
                code=8,
                port=self.port,
            ) from failure
        log.warning("%s: ALARM:8 with %s on its far limit switch: unlocking ($X) to back off it",
                    self.port, ", ".join(plan))  # fmt: skip
        self._command("$X")
        try:
            with self._limits_off():
                for axis, direction in plan.items():
                    self._jog_off(axis, direction)
        except BaseException:
            self._relock()
            raise

    def _relock(self) -> None:
        """After `$X` and a failed back-off, Grbl is unlocked with a position no homing set, and a
        later client would take Idle for homed: one more `$H` either homes (the switch let go after
        all) or fails at once with ALARM:8 while the pin is pressed, and the alarm locks it again."""
        self._homed = dict.fromkeys(AXES, False)
        with contextlib.suppress(MountError):
            self._command("$H", timeout=self.reply_timeout_s)

    def _homing_end(self, axis: str) -> int:
        """+1 when `axis` homes to machine 0 (Grbl's default), -1 when $23 inverts it."""
        return -1 if int(self.settings.get(23, 0)) & (1 << AXES.index(axis)) else 1

    def _switch_end_of(self, axis: str, report, failure: HomingError) -> int:
        """Which end (+1: machine 0, -1: -$13x) the pressed switch of `axis` is at; refuse when
        unknown. From the motion that tripped it, else from a position counted since a homing."""
        end = getattr(self, "_switch_end", {}).get(axis)
        machine = report.machine_position(self._wco)
        if end is None and self._homed_once and machine is not None:
            end = 1 if machine[AXES.index(axis)] > -self.axes[axis].travel / 2 else -1  # the nearer end
        if end is None:
            raise HomingError(
                f"{failure}; {axis} rests on a limit switch (Pn:{report.pins}) and this bridge cannot "
                f"tell which end (Grbl shares one input for both switches, and the firmware's position "
                f"is not from a homing cycle): move {axis} off its switch by hand, then home again",
                code=8,
                port=self.port,
            ) from failure
        return end

    @contextlib.contextmanager
    def _limits_off(self) -> Iterator[None]:
        """$20=0 and $21=0 for the body; each one restored afterwards, also when the body fails."""
        changed: dict[int, float] = {}
        try:
            for number, value in LIMIT_SETTINGS.items():
                old = float(self.settings.get(number, 0.0))
                if old == value:
                    continue
                log.warning("%s: setting $%d=%g temporarily (was %g) to back an axis off its limit "
                            "switch", self.port, number, value, old)  # fmt: skip
                changed[number] = old  # first: a garbled `ok` may follow a setting already stored
                self._command(format_setting(number, value))
                self.settings[number] = value
            yield
        finally:
            failed = []
            for number, old in reversed(changed.items()):
                try:
                    self._command(format_setting(number, old))
                except MountError as exc:
                    log.error("%s: could not restore $%d=%g: %s", self.port, number, old, exc)
                    failed.append(f"${number}={old:g}")
                    continue
                self.settings[number] = old
                log.warning("%s: restored $%d=%g", self.port, number, old)
            if failed:
                raise MountError(
                    f"{self.port}: could not restore {', '.join(failed)} after backing off a limit "
                    f"switch: set it by hand (the firmware keeps settings in EEPROM)",
                    port=self.port,
                )

    def _jog_off(self, axis: str, direction: int) -> None:
        """Jog `axis` a short way in `direction` at the homing feed; the limit pin must clear."""
        i = AXES.index(axis)
        amap = self.axes[axis]
        distance = max(3 * float(self.settings.get(27, 1.0)), 2.0)
        feed = float(self.settings.get(24, 100.0)) or 100.0
        here = self._read_status().machine_position(self._wco)
        if here is None:
            raise HomingError(f"{self.port} reported no position to jog {axis} from", port=self.port)
        target = here[i] + direction * distance
        log.warning("%s: jogging %s %+g off its limit switch (hard and soft limits off)", self.port, axis,
                    direction * distance)  # fmt: skip
        self._command(f"$J=G53 {amap.letter}{format_number(target)} F{format_number(feed)}")
        deadline = time.monotonic() + 2 * distance / feed * 60 + self.reply_timeout_s
        while True:
            report = self._read_status()
            if report.state == "Idle":
                break
            if report.state != "Jog" or time.monotonic() > deadline:
                self._cancel_jog()
                raise HomingError(
                    f"backing {axis} off its limit switch on {self.port} stopped in state "
                    f"{report.state}: free it by hand, then home again",
                    port=self.port,
                )
            time.sleep(self.poll_s)
        if amap.letter in report.pins:
            raise HomingError(
                f"{axis} is still on its limit switch after backing off {distance:g} on {self.port}: "
                f"free it by hand (or check the switch), then home again",
                port=self.port,
            )
