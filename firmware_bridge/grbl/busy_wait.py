"""Waiting for a board that is still running someone else's motion (`BusyWait`, a mixin of `GrblMount`).

A board found in Run or Jog at connect (another program's G0, a move of a process that died, the back-off
jog of one killed while freeing a switch) refuses `$$`, `$I` and every `$N=` with error:8 until it is
Idle, and a `$H` sent then fails the same way. This bridge waits for it instead, with a bound that
follows the motion: as long as the reported position keeps changing, up to `busy_wait_s` in all, and at
most `STALL_S` without any change (a feed hold, a stalled cycle). Each wait is logged with its reason and
kept in `busy_waits` (what, seconds) for the caller to report.

A board inside `$H` is silent instead: Grbl 1.1h's homing loop (`limits_go_home`) runs no real-time
handling, so a `?` is answered only when the cycle ends (`<Home|...>`, then the `ok`). A reset then
aborts the cycle (ALARM:6) and can leave an axis resting on its homing switch. So when a board does not
answer at connect while the motion journal records a `$H` that a process sent and never saw end (it
was killed), the connect waits for the cycle, up to what is left of that cycle's worst case by the
board's settings (recorded with the `$H`: `homing_cycle_estimate`'s deadline, 1.5x the full-search time
+ 2 s); only after that does it reset the board.
"""

from __future__ import annotations

import logging
import time

from firmware_bridge.errors import MountTimeout
from firmware_bridge.grbl.protocol import LineKind

log = logging.getLogger(__name__)

MOVING_STATES = frozenset({"Run", "Jog"})
STALL_S = 10.0  # Run/Jog with no position change for this long is not a move that will end


class BusyWait:
    """`_wait_while_moving` for a `GrblMount` (uses the session's `_read_status`, `_pose_from`)."""

    busy_wait_s: float = 300.0  # the longest wait for a move already running (GrblMount option)
    _homing_wait_started: float | None = None  # when `_homing_wait_s` began waiting (monotonic s)

    def _wait_while_moving(self, when: str) -> float:
        """Block while the board is in Run/Jog; return the seconds waited (0 when it was not moving).
        MountTimeout when the motion outlasts `busy_wait_s` or stands still for `STALL_S`."""
        report = self._read_status()
        if report.state not in MOVING_STATES:
            return 0.0
        started = last_change = time.monotonic()
        first_state, where = report.state, report.machine_position(self._wco)
        log.warning("%s: the board is in %s %s (a move another program sent, or one a stopped process left "
                    "running): waiting for it to end before going on", self.port, report.state, when)
        while report.state in MOVING_STATES:
            now = time.monotonic()
            here = report.machine_position(self._wco)
            if here != where:
                where, last_change = here, now
            if now - last_change > STALL_S or now - started > self.busy_wait_s:
                why = (f"without moving for {STALL_S:g} s" if now - last_change > STALL_S
                       else f"busy_wait_s = {self.busy_wait_s:g}")
                raise MountTimeout(
                    f"{self.port} stayed in {report.state} {when} for {now - started:.1f} s ({why}): "
                    f"nothing was sent; stop the other program or reset the board, then try again",
                    port=self.port,
                )
            time.sleep(max(self.poll_s, 0.05))
            report = self._read_status()
        return self._report_wait(started, f"{when} for a move already running on the board ({first_state}) "
                                          f"to end; it is {report.state} now")

    def _report_wait(self, started: float, what: str) -> float:
        """Log a wait that began at `started` (monotonic s) and keep it in `busy_waits`; its seconds."""
        waited = time.monotonic() - started
        note = f"waited {waited:.1f} s {what}"
        log.warning("%s: %s", self.port, note)
        self.busy_waits.append((note, waited))
        return waited

    def _homing_wait_s(self) -> float:
        """A silent board at connect: seconds to wait for a `$H` the journal says a process sent and never
        saw end (0: none recorded, or its bound is over: reset as usual). Logs why it waits."""
        cycle = self._journal.homing_started()
        left = self._journal.homing_left_s()
        if cycle is None or left <= 0:
            return 0.0
        started = time.strftime("%H:%M:%S", time.localtime(float(cycle.get("started", 0))))
        log.warning("%s: no status reply, and the homing cycle ($H for %s) that process %s sent at %s has "
                    "not ended as far as it saw: Grbl answers no `?` inside `$H`, and a reset would abort it "
                    "(ALARM:6); waiting up to %.1f s more for it to end (its worst case by the board's "
                    "settings: %s; bound %.1f s)", self.port, ", ".join(cycle["axes"]), cycle.get("pid", "?"),
                    started, left, cycle.get("basis", "?"), float(cycle.get("bound_s", 0)))  # fmt: skip
        self._homing_wait_started = time.monotonic()
        return left

    def _end_of_foreign_cycle(self) -> bool:
        """After `_homing_wait_s`: the board spoke again. Read the cycle's end (its `ok`, or the alarm
        and restart of a failed one) so that no stray `ok` is taken for the next command's, and report
        the wait in `busy_waits`. False when there was no such wait."""
        if self._homing_wait_started is None:
            return False
        started, self._homing_wait_started = self._homing_wait_started, None
        outcome = "it was over already"
        if self._status is not None and self._status.state == "Home":
            deadline = time.monotonic() + self.reply_timeout_s
            while True:
                kind = self._pump_one(deadline)
                if kind is None:
                    outcome = "its `ok` did not come"
                    break
                if kind is LineKind.OK and not self._needs_recovery:
                    outcome = "it ended with `ok`"
                    break
                if kind in (LineKind.ALARM, LineKind.BANNER):
                    outcome = f"it failed with ALARM:{self._alarm_code}"
                    break
        elif self._needs_recovery:
            outcome = f"it failed with ALARM:{self._alarm_code}"
        if not self._needs_recovery:
            self._journal.homing_over()  # else the recovery reads which axes rest on a switch first
        self._report_wait(started, f"on connect for a homing cycle a stopped process had started, instead of "
                                   f"resetting the board inside it; {outcome}")
        return True
