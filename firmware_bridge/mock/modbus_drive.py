"""One simulated Modbus stepper drive: PR0 moves, homing, limit switches, alarms, status bits (`DriveSim`)."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Mapping

from firmware_bridge.modbus.profile import (
    AxisDrive,
    Cmd,
    DriveProfile,
    Reg,
    StatusBit,
    from_int32,
)

__all__ = ["FOLLOWING_ALARM", "HOMING_ALARM", "LIMIT_ALARM", "DriveSim", "plan_motion"]


LIMIT_ALARM = 0x0260  # limit switch reached (POT/NOT)
HOMING_ALARM = 0x0570  # homing failed: switch not found
FOLLOWING_ALARM = 0x0180  # position following error (stall)
STEP_S = 0.001  # how often limit switches and the stall timer are checked, s


def plan_motion(p0: float, v0: float, target: float, accel: float, vmax: float) -> list[tuple[float, float]]:
    """Segments (duration s, acceleration pulses/s²) that take a drive from position p0 (pulses)
    and velocity v0 (pulses/s) to rest exactly at `target`: brake first when moving away or too
    fast to stop in time (the overshoot a real drive makes), then accelerate, cruise at <= vmax and
    decelerate at `accel`. Exact, so no step size can carry an axis past a target."""
    segments: list[tuple[float, float]] = []
    while True:
        d = target - p0
        if d == 0 and v0 == 0:
            return segments
        s = math.copysign(1.0, d) if d else -math.copysign(1.0, v0)
        u, dist = s * v0, abs(d)  # speed toward the target, distance to it
        if u < 0 or u * u / (2 * accel) > dist:
            t = abs(v0) / accel
            acc = -math.copysign(accel, v0)
            segments.append((t, acc))
            p0, v0 = p0 + v0 * t + 0.5 * acc * t * t, 0.0
            continue
        peak = min(vmax, math.sqrt(accel * dist + u * u / 2))
        t_change = abs(peak - u) / accel
        x_cruise = max(0.0, dist - (peak + u) / 2 * t_change - peak * peak / (2 * accel))
        segments += [
            (t_change, s * math.copysign(accel, peak - u)),
            (x_cruise / peak, 0.0),
            (peak / accel, -s * accel),
        ]
        return segments


class DriveSim:
    """One simulated drive. Physical position `phys` is in pulses from the negative limit (= home)
    switch; the drive's counter reads `phys - zero`. Motion follows `plan_motion` segments, re-planned
    on every command from the current position and velocity. Thread-safe; time advances on access."""

    def __init__(
        self,
        profile: DriveProfile,
        drive: AxisDrive,
        *,
        start_units: float,
        pulloff_units: float = 1.0,
        stall_alarm_s: float = 0.1,
        trigger_lag_s: float = 0.0,
    ) -> None:
        self.profile = profile
        self.drive = drive
        self.trigger_lag_s = trigger_lag_s
        self.travel = drive.max_travel_units * drive.pulses_per_unit  # positive switch, pulses
        self.pulloff = pulloff_units * drive.pulses_per_unit
        self.stall_alarm_s = stall_alarm_s
        self.lock = threading.RLock()
        self.phys = (start_units - drive.home_units) * drive.pulses_per_unit
        self.regs: dict[Reg, int] = dict.fromkeys(Reg, 0)
        self.regs[Reg.PULSES_PER_REV] = drive.pulses_per_rev
        self.stalled = False
        self.homing_refused = False
        self._scheduled: list[tuple[float, int]] = []  # (monotonic time, alarm code)
        self._on_next_move: list[tuple[float, int]] = []  # (s after the next move starts, code)
        self.commands: list[str] = []  # every motion command received, for tests
        # every PR0 move: (its physical target in mount units, whether the drive was homed), for soaks
        self.move_log: list[tuple[float, bool]] = []
        self._power_up()
        self.reset_extremes()

    def reset_extremes(self) -> None:
        """Forget the travel extremes recorded so far (tests call it after homing)."""
        with self.lock:
            self.advance()
            self.min_phys = self.max_phys = self.phys

    def extremes_units(self) -> tuple[float, float]:
        """The lowest and highest physical position reached since `reset_extremes`, mount units."""
        with self.lock:
            self.advance()
            d = self.drive
            return (
                d.home_units + self.min_phys / d.pulses_per_unit,
                d.home_units + self.max_phys / d.pulses_per_unit,
            )

    def _power_up(self) -> None:
        self.zero = self.phys  # the counter reads 0 wherever the axis stands at power-up
        self.v = 0.0
        self.mode = "idle"  # idle | move | seek | pulloff | stop
        self.target = self.phys
        self.fault = False
        self.alarm = 0
        self.homing_done = False
        self.command_done = True
        self.path_done = True
        self._stall_time = 0.0
        self._seek_from = self.phys
        self.t = time.monotonic()
        self._plan: list[tuple[float, float]] = []
        self._plan_t0, self._plan_p0, self._plan_v0 = self.t, self.phys, 0.0
        self._ends: list[float] = []
        self._lag_until = self.t
        self._word_before = 0

    # ---- motion ----------------------------------------------------------------------------------
    def _start(self, mode: str, target: float) -> None:
        """Plan a motion from the current state (call after advance())."""
        rpm = {"seek": self.regs[Reg.HOMING_HIGH_SPEED], "pulloff": self.regs[Reg.HOMING_LOW_SPEED]}.get(
            mode, self.regs[Reg.PR0_VELOCITY]
        )
        accel_reg = Reg.HOMING_ACCELERATION if mode in ("seek", "pulloff") else Reg.PR0_ACCELERATION
        # accel is ms per 1000 rpm; a quick stop brakes 10x harder.
        accel = 1000.0 / 60.0 * self.drive.pulses_per_rev / (max(self.regs[accel_reg], 1) / 1000.0)
        if mode == "stop":
            accel *= 10.0
            target = self.phys + math.copysign(self.v * self.v / (2 * accel), self.v)
        vmax = max(rpm, 1) / 60.0 * self.drive.pulses_per_rev
        self.mode, self.target = mode, target
        self._plan = plan_motion(
            self.phys, self.v, target, accel, max(vmax, abs(self.v)) if mode == "stop" else vmax
        )
        # A real drive takes a moment to start after a trigger (and to update its status bits).
        lag = self.trigger_lag_s if mode in ("move", "seek") else 0.0
        self._lag_until = self.t + lag
        self._plan_t0, self._plan_p0, self._plan_v0 = self.t + lag, self.phys, self.v
        ends, t = [], self.t + lag
        for duration, _ in self._plan:
            t += duration
            ends.append(t)
        self._ends = ends

    def _evaluate(self, t: float) -> tuple[float, float, bool]:
        """(position, velocity, finished) of the current plan at time t."""
        elapsed, p, v = max(0.0, t - self._plan_t0), self._plan_p0, self._plan_v0
        for duration, acc in self._plan:
            if elapsed < duration:
                return p + v * elapsed + 0.5 * acc * elapsed * elapsed, v + acc * elapsed, False
            p, v, elapsed = (
                p + v * duration + 0.5 * acc * duration * duration,
                v + acc * duration,
                elapsed - duration,
            )
        return self.target, 0.0, True

    def advance(self, now: float | None = None) -> None:
        """Bring the simulation up to `now` (monotonic s): 1 ms steps plus every segment end."""
        now = time.monotonic() if now is None else now
        with self.lock:
            while self.t < now:
                pending = [when for when, _ in self._scheduled if when > self.t]
                if self.mode == "idle":  # nothing moves: jump to the next scheduled alarm, or to now
                    self.t = min([now, *pending])
                    self._fire_scheduled()
                    continue
                ends = [end for end in self._ends if end > self.t]
                step_to = min([now, self.t + STEP_S, *ends[:1], *pending])
                dt, self.t = step_to - self.t, step_to
                self._fire_scheduled()
                if self.mode != "idle":
                    self._step(dt)

    def _fire_scheduled(self) -> None:
        for when, code in list(self._scheduled):
            if self.t >= when:
                self._scheduled.remove((when, code))
                self._raise(code)

    def _step(self, dt: float) -> None:
        if self.stalled:  # the motor does not turn; the closed loop notices after a while
            self.v = 0.0
            self._stall_time += dt
            if self._stall_time >= self.stall_alarm_s:
                self._raise(FOLLOWING_ALARM)
            return
        self.phys, self.v, finished = self._evaluate(self.t)
        self.min_phys, self.max_phys = min(self.min_phys, self.phys), max(self.max_phys, self.phys)
        if self.mode == "seek":
            if not self.homing_refused and self.phys <= 0.0:
                self.phys, self.v, self.zero = 0.0, 0.0, 0.0  # switch found: the counter is 0 here
                self._start("pulloff", self.pulloff)
            elif abs(self.phys - self._seek_from) > 1.5 * self.travel:
                self._raise(HOMING_ALARM)  # travelled further than the whole axis: no switch
            return
        if (self.phys < 0.0 and self.v < 0) or (self.phys > self.travel and self.v > 0):
            self._raise(LIMIT_ALARM)
        elif finished:
            if self.mode == "pulloff":
                self.homing_done = True
            self.mode = "idle"
            self.command_done = self.path_done = True

    def _raise(self, code: int) -> None:
        self.fault, self.alarm = True, code
        self.v, self.mode, self.target = 0.0, "idle", self.phys
        self.homing_done = False  # position can no longer be trusted

    def set_stalled(self, stalled: bool) -> None:
        """Jam or free the motor; a freed motor re-plans its move from where it stands."""
        with self.lock:
            self.advance()
            self.stalled = stalled
            if not stalled and self.mode != "idle":
                self._start(self.mode, self.target)

    # ---- the register interface ----------------------------------------------------------------------
    def status_word(self) -> int:
        if self.t < self._lag_until and not self.fault:  # not started yet: the bits from before
            return self._word_before
        bits = [StatusBit.ENABLED]
        for on, bit in (
            (self.fault, StatusBit.FAULT),
            (self.mode != "idle", StatusBit.RUNNING),
            (self.command_done, StatusBit.COMMAND_DONE),
            (self.path_done, StatusBit.PATH_DONE),
            (self.homing_done, StatusBit.HOMING_DONE),
        ):
            if on:
                bits.append(bit)
        return self.profile.mask(*bits)

    def counter(self) -> int:
        """The drive's position counter (pulses)."""
        return round(self.phys - self.zero)

    def outputs(self) -> dict[Reg, int]:
        """The read-only registers' current values."""
        high, low = from_int32(self.counter())
        return {
            Reg.MOTION_STATUS: self.status_word(),
            Reg.ALARM_CODE: self.alarm if self.fault else 0,
            Reg.FEEDBACK_POSITION_HIGH: high,
            Reg.FEEDBACK_POSITION_LOW: low,
        }

    def write(self, written: Mapping[Reg, int]) -> bool:
        """Apply one write request (register -> value). False: refuse it (illegal value)."""
        p = self.profile
        with self.lock:
            self.advance()
            for reg, value in written.items():
                if reg not in (Reg.PR_CONTROL, Reg.PR0_TRIGGER, Reg.CONTROL_WORD):
                    self.regs[reg] = value
            command = written.get(Reg.PR0_TRIGGER, written.get(Reg.PR_CONTROL))
            if Reg.CONTROL_WORD in written:
                if written[Reg.CONTROL_WORD] != p.value(Cmd.ALARM_RESET):
                    return False
                self.commands.append("alarm_reset")
                self.fault, self.alarm = False, 0
            if command is None:
                return True
            self._word_before = self.status_word()  # what a lagging drive still shows
            if command == p.value(Cmd.QUICK_STOP):
                self.commands.append("quick_stop")
                if self.mode != "idle":
                    self._start("stop", self.phys)
                return True
            if command not in (p.value(Cmd.TRIGGER_PR0), p.value(Cmd.TRIGGER_HOMING), p.value(Cmd.SET_ZERO)):
                return False
            if self.fault:
                return True  # an alarmed drive ignores motion commands
            if command == p.value(Cmd.SET_ZERO):
                self.zero = self.phys
                return True
            self.command_done = self.path_done = False
            self._stall_time = 0.0
            if command == p.value(Cmd.TRIGGER_HOMING):
                self.commands.append("home")
                self.homing_done = False
                self._seek_from = self.phys
                self._start("seek", -10.0 * self.travel)  # seek until the switch
                return True
            position = from_regs(self.regs[Reg.PR0_POSITION_HIGH], self.regs[Reg.PR0_POSITION_LOW])
            mode = self.regs[Reg.PR0_MODE]
            if mode == p.value(Cmd.MODE_RELATIVE):
                position += self.counter()
            elif mode != p.value(Cmd.MODE_ABSOLUTE):
                self.command_done = self.path_done = True
                return False
            self.commands.append(f"move {position}")
            self.move_log.append((self.drive.home_units + (self.zero + position) / self.drive.pulses_per_unit,
                                  self.homing_done))
            self._start("move", self.zero + position)
            for after_s, code in self._on_next_move:
                self._scheduled.append((self._plan_t0 + after_s, code))
            self._on_next_move.clear()
            return True


def from_regs(high: int, low: int) -> int:
    raw = (high & 0xFFFF) << 16 | (low & 0xFFFF)
    return raw - (1 << 32) if raw & 0x8000_0000 else raw
