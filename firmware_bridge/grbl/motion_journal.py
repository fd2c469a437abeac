"""Which way each axis last moved, and which end it rests on a limit switch at, kept across processes.

Grbl wires both switches of an axis to one input, so after a move trips a switch (ALARM:1) only the
program that sent the move knows which end the axis stands at. A new process (`eyevla-edge home` after
`move`, or the daemon restarted by systemd) needs it to back the axis off the right way, and must never
guess: a `$H` with the far switch pressed pulls the axis another `$27` into it on every try.

The journal is one small JSON file in the state directory (next to the homing record), per port:
- `moves`: axis -> [direction +1/-1, start, target] (machine units) of the last motion sent, written
  before the line goes out;
- `switch_end`: axis -> [end +1 (machine 0) / -1 (far end), the position Grbl counted after the trip];
- `restore`: settings changed for a while ($20/$21 while backing off a switch), put back by the next
  process if this one dies first;
- `refused`: homing attempts in a row that found a switch pressed and could not recover; after
  `MAX_REFUSALS` homing refuses at once, sending nothing; `refused_why`: what the last one tried;
- `homing`: a `$H` sent and not yet answered: {started (wall clock s), pid, axes, pins (pressed when it
  was sent), bound_s (the cycle's worst case by the board's settings, with the deadline margin),
  basis}. A process that finds a silent board while this entry's bound lasts waits for the cycle
  instead of resetting it (Grbl answers no `?` inside `$H`), and after an aborted cycle an axis pressed
  now and not then rests on its homing switch (a cycle moves its axes only towards them).
Every write is fsync'd and replaces the file atomically. An entry counts only while the board's
position count agrees with it (the trip's position, or a position on the way of the last move): a power
cycle (the count restarts at 0) or another board on the same port makes it moot, so the journal never
names an end for a board it did not see.
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
from pathlib import Path
from typing import Any

from firmware_bridge.grbl.state_file import read_json, write_json

log = logging.getLogger(__name__)

JOURNAL_NAME = "grbl-motion.json"
MAX_REFUSALS = 2
_SAME_MM = 0.01


class MotionJournal:
    """The journal of one port in `directory` (created on first write)."""

    def __init__(self, directory: Path, port: str):
        self.path = Path(directory) / JOURNAL_NAME
        with contextlib.suppress(OSError, ValueError):
            port = os.path.realpath(port) if port.startswith("/") else port
        self.key = port

    def _all(self) -> dict[str, Any]:
        return read_json(self.path)

    def entry(self) -> dict[str, Any]:
        """This port's entry: {"dirs": {...}, "switch_end": {...}, "refused": n} (empty parts omitted)."""
        entry = self._all().get(self.key)
        return entry if isinstance(entry, dict) else {}

    def _update(self, **changes: Any) -> None:
        data = self._all()
        entry = dict(data.get(self.key) or {})
        entry.update(changes)
        data[self.key] = entry
        try:
            write_json(self.path, data)
        except OSError as exc:  # without it a new process only refuses more often (never guesses)
            log.warning("%s: cannot write the motion journal %s (%s)", self.key, self.path, exc)

    def switch_end(self, axis: str, here: float) -> int | None:
        """The end `axis` rests on a switch at, if the journal saw that trip and Grbl still counts the
        position it counted then (`here`, machine units)."""
        got = (self.entry().get("switch_end") or {}).get(axis)
        if isinstance(got, list) and len(got) == 2 and got[0] in (1, -1) and abs(here - got[1]) <= _SAME_MM:
            return int(got[0])
        return None

    def last_direction(self, axis: str, here: float) -> int | None:
        """The direction of the last motion sent on `axis`, if `here` lies on its way (past its start,
        not beyond its target): the switch it is pressed against is the one that motion ran into."""
        got = (self.entry().get("moves") or {}).get(axis)
        if not (isinstance(got, list) and len(got) == 3 and got[0] in (1, -1)):
            return None
        direction, start, target = int(got[0]), float(got[1]), float(got[2])
        travelled, full = (here - start) * direction, (target - start) * direction
        return direction if _SAME_MM < travelled <= full + _SAME_MM else None

    def refusals(self) -> int:
        return int(self.entry().get("refused", 0) or 0)

    def refusal_reason(self) -> str:
        """What the last refused attempt tried and why it failed ('' when not recorded)."""
        return str(self.entry().get("refused_why") or "")

    def note_motion(self, moves: dict[str, tuple[int, float, float]]) -> None:
        """Before a move or jog goes out: axis -> (direction, start, target), machine units. Motion is
        sent only outside a homing cycle, so any `homing` entry is over."""
        if moves:
            old = dict(self.entry().get("moves") or {})
            self._update(moves={**old, **{a: list(m) for a, m in moves.items()}}, homing=None)

    def note_switch_ends(self, ends: dict[str, tuple[int, float]]) -> None:
        """After a trip: axis -> (end, the position Grbl counts there)."""
        self._update(switch_end={a: list(e) for a, e in ends.items()})

    def note_refusal(self, why: str = "") -> int:
        """One more homing attempt that found a switch pressed and could not go on (`why`: what it
        tried, for the message of the next refusal); the new count."""
        count = self.refusals() + 1
        self._update(refused=count, refused_why=why)
        return count

    def note_homing(self, axes: list[str], pins: str, bound_s: float, basis: str) -> None:
        """Before `$H` goes out: the cycle's axes, the pins pressed now, its worst-case time."""
        self._update(homing={"started": time.time(), "pid": os.getpid(), "axes": list(axes), "pins": pins,
                             "bound_s": float(bound_s), "basis": basis})

    def homing_started(self) -> dict[str, Any] | None:
        """The `$H` a process sent and did not see end (see `note_homing`), or None."""
        got = self.entry().get("homing")
        ok = isinstance(got, dict) and isinstance(got.get("axes"), list) and isinstance(got.get("pins"), str)
        return got if ok else None

    def homing_left_s(self) -> float:
        """Seconds left of that cycle's worst case (0 when none is recorded or it is over)."""
        got = self.homing_started()
        try:
            bound, started = float(got["bound_s"]), float(got["started"])  # type: ignore[index]
        except (TypeError, KeyError, ValueError):
            return 0.0
        return min(max(started + bound - time.time(), 0.0), bound)  # a clock set back: never beyond it

    def homing_over(self) -> None:
        """The recorded `$H` ended (ok or an alarm): forget it."""
        if self.entry().get("homing") is not None:
            self._update(homing=None)

    def note_pending_settings(self, old: dict[int, float]) -> None:
        """Before settings are changed for a while: their values to restore (cleared with {})."""
        self._update(restore={str(k): v for k, v in old.items()})

    def pending_settings(self) -> dict[int, float]:
        """Settings a process changed and may not have restored (it died in between)."""
        return {int(k): float(v) for k, v in (self.entry().get("restore") or {}).items()}

    def homed(self) -> None:
        """A homing cycle succeeded: no switch is pressed, nothing refused, no cycle outstanding."""
        self._update(switch_end={}, refused=0, refused_why="", homing=None)
