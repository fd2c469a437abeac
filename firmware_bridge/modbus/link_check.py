"""The Modbus link probe the watchdog calls (`ModbusLinkCheck.check_link`, a mixin of `ModbusMount`).

One read of each drive's MOTION_STATUS register (what real masters poll): a failed link (the server or
adapter gone: ConnectionLost) is dead at once; requests that time out are dead once they have done so
for `DEAD_AFTER_S` in a row (a single lost frame on a noisy RS-485 line is not a pulled cable). An
exception reply is an answer: the link is alive. The drives answer while they home, so, unlike Grbl,
there is no state in which silence is normal.
"""

from __future__ import annotations

import time

from firmware_bridge.errors import ConnectionLost, MountError, MountTimeout
from firmware_bridge.modbus.profile import Reg
from firmware_bridge.mount import AXES

DEAD_AFTER_S = 1.5  # timeouts in a row for this long: dead (the same bound as the Grbl probe)


class ModbusLinkCheck:
    """`check_link` for a `ModbusMount` (uses its `bus`, `axes`, `_link_lost`)."""

    _silent_since: float | None = None

    def check_link(self, timeout_s: float = 0.5) -> str | None:
        """None while every drive answers; else why the link is dead (and the mount is marked lost)."""
        if self._closed:
            return None
        try:
            for drive in self.axes.values():
                self.bus.read(drive.slave_id, Reg.MOTION_STATUS)
        except ConnectionLost as exc:
            return self._dead(str(exc))
        except MountTimeout as exc:
            now = time.monotonic()
            if self._silent_since is None:
                self._silent_since = now
            if now - self._silent_since >= DEAD_AFTER_S:
                return self._dead(f"no answer for {now - self._silent_since:.1f} s ({exc})")
            return None
        except MountError:
            pass  # an exception reply: the drive answered
        self._silent_since = None
        return None

    def _dead(self, why: str) -> str:
        self._link_lost = True
        self._homed = dict.fromkeys(AXES, False)
        self._pending.clear()
        return f"lost the link to {self.port}: {why}"
