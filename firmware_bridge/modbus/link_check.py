"""The Modbus link probe the watchdog calls (`ModbusLinkCheck.check_link`, a mixin of `ModbusMount`).

One read of each drive's MOTION_STATUS register (what real masters poll): a failed link (the server or
adapter gone: ConnectionLost) is dead at once; requests that time out are dead once no drive has
answered for `DEAD_AFTER_S` (a single lost frame on a noisy RS-485 line is not a pulled cable: the probe
asks again at once, so a dead link is told at most one request after the bound). An exception reply is
an answer: the link is alive. The drives answer while they home, so, unlike Grbl,
there is no state in which silence is normal.

A drive that answers but was reset (its power blipped faster than the timeout bound: HOMING_DONE off,
no alarm, on an axis this mount homed) has lost its homing proof: that is reported too, so the owner
reopens and re-homes it as after a lost link, instead of serving "home first" to every move.
"""

from __future__ import annotations

import time

from firmware_bridge.errors import ConnectionLost, MountError, MountTimeout
from firmware_bridge.modbus.profile import Reg, StatusBit
from firmware_bridge.mount import AXES

DEAD_AFTER_S = 1.5  # timeouts in a row for this long: dead (the same bound as the Grbl probe)


class ModbusLinkCheck:
    """`check_link` for a `ModbusMount` (uses its `bus`, `axes`, `_link_lost`)."""

    _reset_axes: set[str]  # axes seen reset since the last probe (ModbusMount.__init__ sets it)
    _homing: bool
    _homing_epoch: int  # ModbusMount counts each homing start and end

    def check_link(self, timeout_s: float = 0.5) -> str | None:
        """None while every drive answers; else why the link is dead (and the mount is marked lost)."""
        if self._closed:
            return None
        words: dict[str, int] = {}
        epoch = self._proof_epoch()
        while True:
            try:
                for axis, drive in self.axes.items():
                    words[axis] = self.bus.read(drive.slave_id, Reg.MOTION_STATUS, retries=0)[0]
                break
            except ConnectionLost as exc:
                return self._dead(str(exc))
            except MountTimeout as exc:
                # Probe again at once until a drive answers or the bound has passed: one probe per
                # poll would tell a dead link only a poll and a resynchronised request after the bound.
                silent = time.monotonic() - self.bus.last_reply
                if silent >= DEAD_AFTER_S:
                    return self._dead(f"no answer for {silent:.1f} s ({exc})")
            except MountError:
                break  # an exception reply: the drive answered
        p = self.profile
        for axis, word in words.items():
            if not p.has(word, StatusBit.HOMING_DONE) and not p.has(word, StatusBit.FAULT):
                self._note_lost_proof(axis, epoch)
        if self._reset_axes:
            reset = ", ".join(f"{a} (slave {self.axes[a].slave_id})" for a in sorted(self._reset_axes))
            self._reset_axes.clear()
            return self._dead(f"drive {reset} on {self.port} was reset (its homing-done bit went off without "
                              "an alarm): the homing proof is gone", prefix=False)
        return None

    def _proof_epoch(self) -> int | None:
        """Taken before reading status words, for `_note_lost_proof`: None while homing runs."""
        return None if self._homing else self._homing_epoch

    def _note_lost_proof(self, axis: str, epoch: int | None) -> None:
        """`axis` showed HOMING_DONE off and no alarm in a word read after `epoch` was taken (every
        reader calls this before clearing `_homed`): if this mount had homed it, the drive was reset.
        A homing cycle that began or ended meanwhile explains the bit (it is off while homing runs),
        so then nothing is noted."""
        if epoch is not None and epoch == self._homing_epoch and not self._homing and self._homed.get(axis):
            self._reset_axes.add(axis)

    def _dead(self, why: str, prefix: bool = True) -> str:
        self._link_lost = True
        self._homed = dict.fromkeys(AXES, False)
        self._pending.clear()
        return f"lost the link to {self.port}: {why}" if prefix else why
