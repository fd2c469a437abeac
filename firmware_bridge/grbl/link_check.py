"""The Grbl link probe the watchdog calls (`GrblLinkCheck.check_link`, a mixin of `GrblMount`).

Three ways a link dies, each seen here: the port vanishes (a USB adapter unplugged: its device node
or by-id link is gone), the other end hangs up (the reader thread's read fails: a pty closed, EIO),
or the board stops answering (no byte for `DEAD_AFTER_S` while `?` polls were being sent: a hung
adapter, a board that lost power behind a powered hub). Grbl answers `?` at once in every state but
two, where silence is normal and the probe says nothing: a homing cycle, and an alarm lock before its
reset (the next command's recovery handles that one). A probe never waits for the exchange lock: when
another thread is talking to the board, that exchange has its own timeouts.
"""

from __future__ import annotations

import os
import time

from firmware_bridge.errors import ConnectionLost, MountError
from firmware_bridge.grbl.protocol import RT_STATUS, LineKind

# No byte for this long, with polls going out, is a dead link. Grbl answers `?` within a few ms; this
# leaves room for a loaded host and still reports within 2 s at the watchdog's rate.
DEAD_AFTER_S = 1.5
MIN_WAIT_S = 0.2  # the shortest wait for an answer to one `?` (Grbl's comes within milliseconds)


class GrblLinkCheck:
    """`check_link` for a `GrblMount`; uses its `_link`, `_io`, `_lost` and the session's line pump."""

    def check_link(self, timeout_s: float = 0.5) -> str | None:
        """None while the board answers; else why the link is dead (and the mount is marked lost, so
        every later call raises ConnectionLost at once instead of waiting for replies)."""
        if self._lost is not None or self._link.lost is not None:
            return self._dead(f"the link failed: {self._link.lost or self._lost}")
        path = self._link.name
        if path.startswith("/") and not os.path.exists(path):
            return self._dead(f"{path} is gone (cable pulled, or the board lost power)")
        if self._homing_active or self._needs_recovery:
            return None  # Grbl answers nothing while homing or in an alarm lock: not a dead link
        if not self._io.acquire(blocking=False):
            return None
        try:
            sent = time.monotonic()
            self._write(RT_STATUS)
            # wait no longer than the silence bound (but long enough for an answer): a dead link is then
            # reported DEAD_AFTER_S after its last byte, not a whole probe later
            deadline = min(sent + timeout_s, max(sent + MIN_WAIT_S, self._link.last_rx + DEAD_AFTER_S))
            while time.monotonic() < deadline:
                if self._pump_one(deadline) is LineKind.STATUS:
                    return None
        except ConnectionLost as exc:
            return self._dead(str(exc))
        except MountError:
            return None  # an alarm or a garbled line: the board spoke, so the link is alive
        finally:
            self._io.release()
        silent_s = time.monotonic() - self._link.last_rx
        if silent_s >= DEAD_AFTER_S:
            return self._dead(f"no answer from the board for {silent_s:.1f} s (status polls unanswered)")
        return None

    def _dead(self, why: str) -> str:
        reason = f"lost the link to {self.port}: {why}"
        if self._lost is None:
            self._lost = ConnectionLost(reason, port=self.port)
            self._unhome()
            self._target = None
        return reason
