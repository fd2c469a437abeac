"""The Grbl simulator's physics: motion with rate and acceleration, limit switches, backlash, homing.

`MotionMixin` is the part of `GrblSimulator` that moves the axes each tick; it expects the state
`GrblSimulator` sets up.
"""

from __future__ import annotations

import math
from typing import Any

from firmware_bridge.mock.grbl_model import (
    AXES,
    HARD_STOP_MM,
    HOMING_LOCATE_SCALAR,
    HOMING_SEARCH_SCALAR,
)


class MotionMixin:
    """Motion and homing of a `GrblSimulator` (a mixin)."""

    # ---- motion ----------------------------------------------------------------------------------
    def _move_axes(self, delta: list[float]) -> None:
        for i, d in enumerate(delta):
            self._pos[i] += d
            if self._homing is None and d:  # the range motion has covered, for limit tests
                lo, hi = self.extremes[i]
                self.extremes[i] = (min(lo, self._pos[i]), max(hi, self._pos[i]))
            if AXES[i] not in self.faults.stalled:
                lo, hi = self._min_switch[i] - HARD_STOP_MM, self._max_switch[i] + HARD_STOP_MM
                self._motor[i] = min(max(self._motor[i] + d, lo), hi)
            b = self._backlash[i]
            self._output[i] = min(max(self._output[i], self._motor[i] - b), self._motor[i])

    def _switch_present(self, i: int) -> bool:
        return AXES[i] not in self.faults.switch_missing and AXES[i] not in self.faults.stalled

    def _pins(self) -> tuple[bool, ...]:
        """The limit input per axis: both switches of an axis share one pin, as on Grbl."""
        return tuple(bool(self._switch(i)) for i in range(3))

    def _switch(self, i: int) -> int:
        """+1 at the max switch, -1 at the min switch, 0 when neither is pressed."""
        if AXES[i] in self.faults.switch_missing:
            return 0
        if self._motor[i] >= self._max_switch[i] - 1e-9:
            return 1
        if self._motor[i] <= self._min_switch[i] + 1e-9:
            return -1
        return 0

    def _step_motion(self, dt: float) -> None:
        if self._block is None:
            if self.state == "Hold":
                self.substate = 0
                return
            if not self._planner:
                if self.state in ("Run", "Jog"):
                    self.state = "Idle"
                return
            self._block = self._planner.popleft()
        block = self._block
        delta = [t - p for t, p in zip(block.target, self._pos, strict=True)]
        remaining = math.sqrt(sum(d * d for d in delta))
        if remaining < 1e-9:
            self._finish_block()
            return
        unit = [d / remaining for d in delta]
        vmax = min(self.settings[110 + i] / 60.0 / abs(u) for i, u in enumerate(unit) if u)
        accel = min(self.settings[120 + i] / abs(u) for i, u in enumerate(unit) if u)
        if block.kind != "G0" and block.feed_mm_min:
            vmax = min(vmax, block.feed_mm_min / 60.0)
        if self._hold:
            self._speed = max(self._speed - accel * dt, 0.0)
            if self._speed == 0.0:
                if self._cancel:  # a jog cancel ends here: drop the rest of the jog
                    self._planner.clear()
                    self._block, self._hold, self._cancel = None, False, False
                    self.state, self.substate = "Idle", None
                else:
                    self.substate = 0
                return
        else:
            # accelerate, but never faster than we can still stop from at the end of the block
            self._speed = min(self._speed + accel * dt, vmax, math.sqrt(2 * accel * remaining))
            floor = min(accel * dt, remaining / dt)  # progress every tick, even from a standstill
            if block.kind != "G0" and block.feed_mm_min:
                floor = min(floor, block.feed_mm_min / 60.0)  # but a feed (a slow jog) is a feed
            self._speed = max(self._speed, floor)
        step = min(self._speed * dt, remaining)
        if self.settings[21]:  # the limit pin fires at the switch, within a step, not a tick later
            step = min(step, self._distance_to_switch(unit))
        pins = self._pins()
        self._move_axes([u * step for u in unit])
        # hard limits are a pin-change interrupt: a switch closing fires, and so does one opening
        # (moving off a switch with $21=1 raises ALARM:1 again)
        if self.settings[21] and self._pins() != pins:
            self.limit_trips += 1
            self._alarm(1)
            return
        if step >= remaining - 1e-12:
            self._pos = list(block.target)  # land exactly (steps are quantized on a real board)
            self._finish_block()

    def _distance_to_switch(self, unit: list[float]) -> float:
        """How far along `unit` the motors can move before a limit switch closes (inf: none ahead)."""
        best = math.inf
        for i, u in enumerate(unit):
            if not u or not self._switch_present(i) or self._switch(i):
                continue  # a pin already engaged closes no further: it can only open
            switch = self._max_switch[i] if u > 0 else self._min_switch[i]
            gap = (switch - self._motor[i]) / u
            if gap >= 0:
                best = min(best, gap)
        return best

    def _finish_block(self) -> None:
        self._block = None
        self._speed = 0.0
        if self._cancel:  # a jog cancel that the jog's own end overtook is complete now
            self._planner.clear()
            self._hold = self._cancel = False
            self.state, self.substate = "Idle", None
        if not self._planner and self.state in ("Run", "Jog"):
            self.state = "Idle"

    # ---- homing --------------------------------------------------------------------------------
    def _start_homing(self, axes_text: str) -> str | None:
        if not self.settings[22]:
            return "error:5"
        letters = axes_text or "XYZ"
        if any(c not in "XYZ" for c in letters):
            return "error:3"
        # Grbl's default cycles: Z first, then X and Y together
        cycles = [[i for i in (2,) if "XYZ"[i] in letters], [i for i in (0, 1) if "XYZ"[i] in letters]]
        self.state, self.substate = "Home", None
        self._homing = self._homing_cycle([c for c in cycles if c])
        next(self._homing)  # run up to the first tick
        return None

    def _step_homing(self, dt: float) -> None:
        try:
            self._homing.send(dt)
        except StopIteration as done:
            self._homing = None
            code = done.value
            if code:
                self._emit_alarm(code)
                self._emit("ok")
                self._reset()
            else:
                # the status request that waited is answered before the `ok`, still in `Home`
                # (mc_homing_cycle runs the real-time checks before $H returns)
                if self._status_pending:
                    self._status_pending = False
                    self._emit(self._status_line())
                self.state = "Idle"
                self._emit("ok")

    def _homing_cycle(self, cycles: list[list[int]]) -> Any:
        """A generator fed dt each tick; returns 0 on success or an alarm code."""
        s = self.settings
        for axes in cycles:
            direction = {i: (-1 if int(s[23]) & (1 << i) else 1) for i in axes}
            phases = (
                ("seek", s[25], HOMING_SEARCH_SCALAR * max(s[130 + i] for i in axes), True),
                ("pulloff", s[25], s[27], False),
                ("locate", s[24], HOMING_LOCATE_SCALAR * s[27], True),
                ("pulloff", s[25], s[27], False),
            )
            for _name, rate, distance, toward in phases:
                moved = dict.fromkeys(axes, 0.0)
                active = set(axes)
                while active:
                    dt = yield
                    step = rate / 60.0 * dt
                    for i in list(active):
                        if toward and self._switch(i):
                            # the pin is shared by both switches: an engaged one (even the far
                            # one) ends the search at once, and the pull-off cannot clear it
                            active.discard(i)
                            continue
                        sign = direction[i] if toward else -direction[i]
                        if toward:
                            # stop on the switch, as the real cycle does within one step
                            switch = self._max_switch[i] if direction[i] > 0 else self._min_switch[i]
                            gap = abs(switch - self._motor[i])
                            d = min(step, gap) if self._switch_present(i) else step
                        else:
                            d = min(step, distance - moved[i])
                        delta = [0.0, 0.0, 0.0]
                        delta[i] = sign * d
                        self._move_axes(delta)
                        moved[i] += d
                        pressed = bool(self._switch(i))
                        if toward and pressed:
                            active.discard(i)
                        elif toward and moved[i] >= distance:
                            return 9
                        elif not toward and moved[i] >= distance - 1e-12:
                            if pressed:
                                return 8
                            active.discard(i)
            for i in axes:
                travel = s[130 + i]
                self._pos[i] = -s[27] if direction[i] > 0 else -travel + s[27]
                # the motor sits pull-off away from the switch: firmware and motor agree now
                if direction[i] > 0:
                    self._motor[i] = self._max_switch[i] - s[27]
                else:
                    self._motor[i] = self._min_switch[i] + s[27]
                self._move_axes([0.0, 0.0, 0.0])  # re-apply backlash to the output
        return 0
