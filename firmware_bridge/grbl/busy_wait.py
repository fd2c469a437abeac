"""Waiting for a board that is still running someone else's motion (`BusyWait`, a mixin of `GrblMount`).

A board found in Run or Jog at connect (another program's G0, a move of a process that died, the back-off
jog of one killed while freeing a switch) refuses `$$`, `$I` and every `$N=` with error:8 until it is
Idle, and a `$H` sent then fails the same way. This bridge waits for it instead, with a bound that
follows the motion: as long as the reported position keeps changing, up to `busy_wait_s` in all, and at
most `STALL_S` without any change (a feed hold, a stalled cycle). Each wait is logged with its reason and
kept in `busy_waits` (what, seconds) for the caller to report.
"""

from __future__ import annotations

import logging
import time

from firmware_bridge.errors import MountTimeout

log = logging.getLogger(__name__)

MOVING_STATES = frozenset({"Run", "Jog"})
STALL_S = 10.0  # Run/Jog with no position change for this long is not a move that will end


class BusyWait:
    """`_wait_while_moving` for a `GrblMount` (uses the session's `_read_status`, `_pose_from`)."""

    busy_wait_s: float = 300.0  # the longest wait for a move already running (GrblMount option)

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
        waited = time.monotonic() - started
        note = (f"waited {waited:.1f} s {when} for a move already running on the board ({first_state}) to "
                f"end; it is {report.state} now")
        log.warning("%s: %s", self.port, note)
        self.busy_waits.append((note, waited))
        return waited
