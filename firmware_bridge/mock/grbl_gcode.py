"""The Grbl simulator's line interpreter: `$` commands, settings, G-code and jogging into the planner.

`GcodeMixin` is the part of `GrblSimulator` that executes received lines; it expects the state
`GrblSimulator` sets up.
"""

from __future__ import annotations

import math
import re

from firmware_bridge.grbl.protocol import (
    DEFAULT_SETTINGS,
    INTEGER_SETTINGS,
    LINE_BUFFER_SIZE,
    MODAL_GROUPS,
    MSG_UNLOCKED,
    format_setting,
    strip_line,
)
from firmware_bridge.mock.grbl_model import (
    _WORD_RE,
    PLANNER_BLOCKS,
    SUSPENDED_STATES,
    VERSION,
    _Block,
)


class GcodeMixin:
    """Executes the lines a `GrblSimulator` receives (a mixin)."""

    # ---- lines -------------------------------------------------------------------------------------
    def _execute_lines(self) -> None:
        # a suspended main loop (a hold) reads no line until `~` or a reset
        while not self._critical and self._homing is None and self.state not in SUSPENDED_STATES:
            end = next((i for i, c in enumerate(self._rx) if c in (10, 13)), None)
            if end is None:
                return
            raw = bytes(self._rx[:end]).decode("ascii", "replace")
            result = self._execute(raw)
            if result == "wait":  # planner full: Grbl blocks here without reading on
                return
            del self._rx[: end + 1]
            self.lines_received.append(raw)
            if result is not None:
                self._emit(result)

    def _execute(self, raw: str) -> str | None:
        """Run one line; return the reply ("ok", "error:N"), None when deferred, or "wait"."""
        line = strip_line(raw)
        if len(line) >= LINE_BUFFER_SIZE:  # Grbl counts what it stores, not what was sent
            return "error:11"
        if line == "":
            return "ok"  # empty lines are answered, for syncing
        if self.state == "Sleep":
            return None
        if line.startswith("$"):
            return self._system(line)
        if self.state in ("Alarm", "Jog"):
            return "error:9"
        return self._gcode(line)

    def _system(self, line: str) -> str | None:
        idle_or_alarm = self.state in ("Idle", "Alarm")
        if line == "$":
            self._emit("[HLP:$$ $# $G $I $N $x=val $Nx=line $J=line $SLP $C $X $H ~ ! ? ctrl-x]")
            return "ok"
        if line.startswith("$J="):
            return self._jog(line[3:])
        if not idle_or_alarm:
            return "error:8"
        if line == "$$":
            for number in sorted(self.settings):
                self._emit(format_setting(number, self.settings[number]))
            return "ok"
        if line == "$#":
            for name in ("G54", "G55", "G56", "G57", "G58", "G59", "G28", "G30"):
                self._emit(f"[{name}:0.000,0.000,0.000]")
            self._emit(f"[G92:{','.join(f'{v:.3f}' for v in self._g92)}]")
            self._emit("[TLO:0.000]")
            self._emit("[PRB:0.000,0.000,0.000:0]")
            return "ok"
        if line == "$G":
            mode = "G91" if self._distance_relative else "G90"
            self._emit(f"[GC:{self._motion_mode} G54 G17 G21 {mode} G94 M5 M9 T0 F{self._feed or 0:g} S0]")
            return "ok"
        if line == "$I":
            self._emit(f"[VER:{VERSION}.20190830:]")
            self._emit("[OPT:V,15,128]")
            return "ok"
        if line == "$N":
            self._emit("$N0=")
            self._emit("$N1=")
            return "ok"
        if line == "$X":
            if self.state == "Alarm":
                self.state = "Idle"
                self._emit(MSG_UNLOCKED)
            return "ok"
        if line == "$SLP":
            self.state = "Sleep"
            self._emit("[MSG:Sleeping]")
            return "ok"
        if line.startswith("$H"):
            return self._start_homing(line[2:])
        m = re.fullmatch(r"\$(\d+)=(.*)", line)
        if m:
            return self._set(int(m.group(1)), m.group(2))
        return "error:3"

    def _set(self, number: int, text: str) -> str:
        if number not in DEFAULT_SETTINGS:
            return "error:3"
        try:
            value = float(text)
        except ValueError:
            return "error:2"
        if not math.isfinite(value):
            return "error:2"
        if value < 0:
            return "error:4"
        if number == 0 and value < 3:
            return "error:6"
        if number in INTEGER_SETTINGS:
            value = float(int(value))
        if number == 20 and value and not self.settings[22]:
            return "error:10"
        self.settings[number] = value
        if number == 22 and not value:
            self.settings[20] = 0.0  # Grbl forces soft limits off with homing
        return "ok"

    def _words(self, line: str) -> dict[str, list[float]] | str:
        """Split a block into letter -> values; an error string when malformed."""
        words: dict[str, list[float]] = {}
        pos = 0
        while pos < len(line):
            m = _WORD_RE.match(line, pos)
            if not m:
                return "error:1"
            if m.group(2) is None:
                return "error:2"
            words.setdefault(m.group(1), []).append(float(m.group(2)))
            pos = m.end()
        return _repeated_words(words) or words

    def _target(self, words: dict[str, list[float]], relative: bool, machine: bool) -> list[float] | str:
        target = list(self._pos)
        for i, letter in enumerate("XYZ"):
            values = words.get(letter, [])
            if len(values) > 1:
                return "error:25"
            if values:
                if relative and not machine:
                    target[i] = target[i] + values[0]
                else:  # absolute: work coordinates are machine + the G92 offset (G54 is 0 here)
                    target[i] = values[0] + (0.0 if machine else self._g92[i])
        return target

    def _outside_travel(self, target: list[float]) -> bool:
        return any(t > 1e-6 or t < -self.settings[130 + i] - 1e-6 for i, t in enumerate(target))

    def _gcode(self, line: str) -> str | None:
        words = self._words(line)
        if isinstance(words, str):
            return words
        unsupported = set(words) - set("GMXYZFNP")
        if unsupported:
            return "error:20"
        motion, machine, offset = None, False, None
        for g in words.get("G", []):
            if g in (92.0, 92.1):
                offset = g
            elif g in (0.0, 1.0):
                if motion is not None:
                    return "error:21"
                motion = "G0" if g == 0 else "G1"
            elif g == 53.0:
                machine = True
            elif g == 90.0:
                self._distance_relative = False
            elif g == 91.0:
                self._distance_relative = True
            elif g in (17.0, 21.0, 54.0, 94.0):
                pass
            else:
                return "error:20"
        for mcode in words.get("M", []):
            if mcode not in (0.0, 2.0, 5.0, 9.0, 30.0):
                return "error:20"
        if offset is not None:  # G92 / G92.1: the coordinate offset gc_init clears at every reset
            return self._set_offset(words, offset, motion)
        if "F" in words:
            self._feed = words["F"][-1]
        if motion is not None:
            self._motion_mode = motion
        if machine and self._motion_mode not in ("G0", "G1"):
            return "error:30"
        if not any(letter in words for letter in "XYZ"):
            return "ok"
        if self._motion_mode == "G1" and not self._feed:
            return "error:22"
        target = self._target(words, self._distance_relative, machine)
        if isinstance(target, str):
            return target
        if self.settings[20] and self._outside_travel(target):
            self._deferred_ok += 1  # this line's ok comes after the reset
            self._alarm(2)
            return None
        if len(self._planner) >= PLANNER_BLOCKS:
            return "wait"
        self._queue(_Block(self._motion_mode, target, self._feed), "Run")
        return "ok"

    def _set_offset(self, words: dict[str, list[float]], g: float, motion: str | None) -> str:
        """G92 X.. Y.. Z..: the current position gets these work coordinates; G92.1 clears them."""
        if motion is not None:
            return "error:31"  # an axis command conflict: G92 is itself one
        if g == 92.1:
            self._g92 = [0.0, 0.0, 0.0]
            return "ok"
        if not any(letter in words for letter in "XYZ"):
            return "error:26"
        for i, letter in enumerate("XYZ"):
            if letter in words:
                self._g92[i] = self._pos[i] - words[letter][0]
        self._reports = 0  # Grbl refreshes WCO in the next report after a change
        return "ok"

    def _jog(self, text: str) -> str:
        if self.state not in ("Idle", "Jog"):
            return "error:8"
        words = self._words(text)
        if isinstance(words, str):
            return words
        if set(words) - set("GXYZF"):
            return "error:16"
        relative, machine = self._distance_relative, False
        for g in words.get("G", []):
            if g == 91.0:
                relative = True
            elif g == 90.0:
                relative = False
            elif g == 53.0:
                machine = True
            elif g not in (20.0, 21.0):
                return "error:16"
        if "F" not in words:
            return "error:22"
        if not any(letter in words for letter in "XYZ"):
            return "error:26"
        target = self._target(words, relative, machine)
        if isinstance(target, str):
            return target
        if self.settings[20] and self._outside_travel(target):
            return "error:15"
        if len(self._planner) >= PLANNER_BLOCKS:
            return "wait"
        self._queue(_Block("jog", target, words["F"][-1]), "Jog")
        return "ok"

    def _queue(self, block: _Block, state: str) -> None:
        pending = [*([self._block] if self._block else []), *self._planner]
        last = pending[-1].target if pending else self._pos
        if max(abs(a - b) for a, b in zip(block.target, last, strict=True)) < 1e-9:
            return  # Grbl drops zero-length blocks
        self._planner.append(block)
        if self.state == "Idle":
            self.state = state

    def _jog_cancel(self) -> None:
        """Decelerate to a stop, then drop every queued jog block (Grbl's 0x85, or `!` in a jog)."""
        self._planner.clear()
        if self._block is None:
            self.state, self.substate = "Idle", None
        else:
            self._hold, self._cancel = True, True


def _repeated_words(words: dict[str, list[float]]) -> str | None:
    """error:21 for two commands of one modal group (`G90 G90`, `G0 G1`), error:25 for a value
    word given twice (`F100 F200`; axis words are checked with the target); None when neither."""
    for letter in "GM":
        groups = [MODAL_GROUPS.get(f"{letter}{value:g}") for value in words.get(letter, [])]
        known = [g for g in groups if g is not None]  # unknown words are error:20 later
        if len(set(known)) < len(known):
            return "error:21"
    if any(len(values) > 1 for letter, values in words.items() if letter not in "GMXYZ"):
        return "error:25"
    return None
