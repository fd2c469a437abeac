"""Proof that a Grbl board is still homed: a marker in the board that no reset survives, and a record
of it on disk.

Grbl 1.1 keeps no "homed" flag. Its alarm lock applies at power-up only (main.c, before the main loop,
and only when built with HOMING_INIT_LOCK); `$X` by any program, `$22=1` set at run time, or a build
without that option all leave it Idle with a position nobody referenced. So Idle proves nothing.

What does: the G92 coordinate offset. `gc_init()` clears the whole parser state, G92 included, at
power-up and at every soft reset (the main loop calls it after each abort), and G92 is never stored in
EEPROM; moves of this bridge are `G53` (machine coordinates), so the offset changes nothing they do.
After a homing cycle it ran, this bridge sets a random G92 offset, reads it back with `$#`, and writes
{port: offset, axes} to its record file (fsync'd, replaced atomically). On connect, an Idle board whose
`$#` G92 equals the record's is still homed, for the axes the record names; anything else (no record, a
cleared or different offset: a reset, a power cycle, another program's G92) is "not homed", and the
daemon homes or refuses a move. After its own soft resets (a stop, a stray hold cleared), which keep
Grbl's position but clear G92, the bridge writes a new marker while it still holds the proof.

The record lives in `$STATE_DIRECTORY` (systemd's StateDirectory) or `~/.local/share/eyevla-edge/`, or
where `state_dir` says.
"""

from __future__ import annotations

import contextlib
import logging
import os
import random
import re
import time
from pathlib import Path
from typing import Any

from firmware_bridge.errors import FirmwareError, MountError
from firmware_bridge.grbl.state_file import default_state_dir, read_json, write_json
from firmware_bridge.mount import AXES

log = logging.getLogger(__name__)

RECORD_NAME = "grbl-homing.json"
_G92_RE = re.compile(r"\[G92:([-\d.]+),([-\d.]+),([-\d.]+)")
_MATCH_MM = 0.0015  # `$#` prints 3 decimals


def _port_key(port: str) -> str:
    with contextlib.suppress(OSError, ValueError):
        return os.path.realpath(port) if port.startswith("/") else port
    return port


class HomingProof:
    """The marker and record half of `GrblMount` (a mixin: it uses the session's `_command`)."""

    port: str
    state_dir: Path | None = None
    _homed: dict[str, bool]

    @property
    def _record_path(self) -> Path:
        return (self.state_dir or default_state_dir()) / RECORD_NAME

    def _read_g92(self) -> tuple[float, float, float] | None:
        """The G92 offset `$#` reports (None when the board does not answer it)."""
        try:
            lines = self._command("$#")
        except (FirmwareError, MountError):
            return None
        for text in lines:
            m = _G92_RE.match(text)
            if m:
                return tuple(float(v) for v in m.groups())  # type: ignore[return-value]
        return None

    def _load_records(self) -> dict[str, Any]:
        return read_json(self._record_path)

    def _save_records(self, records: dict[str, Any]) -> None:
        path = self._record_path
        try:
            write_json(path, records)
        except OSError as exc:  # no proof kept: the next connect homes again (safe, slower)
            log.warning("%s: cannot write the homing record %s (%s): the next start homes again",
                        self.port, path, exc)

    def _write_homing_proof(self) -> None:
        """After homing (or our own reset of a homed board): a fresh G92 marker, and its record."""
        axes = [a for a in AXES if self._homed.get(a)]
        if not axes:
            return
        values = [round(random.uniform(100.0, 900.0), 3) for _ in AXES]
        words = " ".join(f"{letter}{v:.3f}" for letter, v in zip("XYZ", values, strict=True))
        try:
            self._command(f"G92 {words}")
        except (FirmwareError, MountError) as exc:
            log.warning("%s: could not set the homing marker (%s): the next start homes again", self.port,
                        exc)
            return
        g92 = self._read_g92()
        if g92 is None or not any(abs(v) > _MATCH_MM for v in g92):
            return
        records = self._load_records()
        records[_port_key(self.port)] = {"g92": list(g92), "axes": axes, "time": time.time()}
        self._save_records(records)

    def _proven_homed_axes(self) -> list[str]:
        """The axes the record says this bridge homed, if the board still carries its marker.

        The record is looked up by the marker itself, not only by the port's device node: a board
        unplugged and plugged back may come up under another node (/dev/ttyUSB1 behind the same by-id
        link), and three random offsets matching to 1/1000 name the board that carries them."""
        records = self._load_records()
        g92 = self._read_g92()
        if g92 is None or not any(abs(v) > _MATCH_MM for v in g92):
            return []  # cleared: the board reset or power-cycled since
        mine = records.get(_port_key(self.port))
        for record in [mine, *(r for r in records.values() if r is not mine)]:
            if isinstance(record, dict) and _marker_matches(record.get("g92"), g92):
                return [a for a in record.get("axes", []) if a in AXES]
        return []


def _marker_matches(want: Any, g92: tuple[float, float, float]) -> bool:
    if not isinstance(want, list) or len(want) != 3:
        return False
    try:
        return all(abs(a - float(b)) <= _MATCH_MM for a, b in zip(g92, want, strict=True))
    except (TypeError, ValueError):
        return False
