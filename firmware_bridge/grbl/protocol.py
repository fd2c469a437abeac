"""Grbl 1.1's serial protocol as data and pure functions: real-time bytes, message kinds, status
reports, settings, error and alarm codes. No I/O here; `grbl.py` (the client) and `mock.py` (the
simulated firmware) both use it so they speak the same language.

Reference: the Grbl 1.1 interface documentation (gnea/grbl wiki: "Grbl v1.1 Interface",
"Grbl v1.1 Commands", "Grbl v1.1 Configuration", "Grbl v1.1 Alarms/Errors").
"""

from __future__ import annotations

import enum
import re
from dataclasses import dataclass, field

# Real-time commands: single bytes picked off the serial stream, never queued as part of a line.
RT_STATUS = b"?"
RT_FEED_HOLD = b"!"
RT_CYCLE_START = b"~"
RT_RESET = b"\x18"
RT_JOG_CANCEL = b"\x85"

RX_BUFFER_SIZE = 128  # bytes of Grbl's serial receive buffer (an Arduino Uno build)
LINE_BUFFER_SIZE = 80  # Grbl's line buffer: a line whose stripped form (`strip_line`) has this
# many characters or more gets error:11

MSG_RESET_TO_CONTINUE = "[MSG:Reset to continue]"
MSG_UNLOCK = "[MSG:'$H'|'$X' to unlock]"
MSG_UNLOCKED = "[MSG:Caution: Unlocked]"
MSG_CHECK_LIMITS = "[MSG:Check Limits]"  # after a reset or power-up with a limit pin engaged ($21=1)

ERROR_CODES: dict[int, str] = {
    1: "expected command letter",
    2: "bad number format",
    3: "invalid '$' statement",
    4: "negative value",
    5: "homing is not enabled ($22=0)",
    6: "step pulse must be at least 3 us",
    7: "EEPROM read failed; settings restored to defaults",
    8: "'$' command needs Grbl to be idle",
    9: "G-code locked out during alarm or jog",
    10: "soft limits cannot be enabled without homing ($22=1)",
    11: "line overflow (more than 80 characters)",
    12: "step rate above 30 kHz",
    13: "safety door detected as opened",
    14: "build info or startup line too long",
    15: "jog target exceeds machine travel",
    16: "invalid jog command",
    17: "laser mode requires PWM output",
    20: "unsupported or invalid G-code command",
    21: "more than one command of a modal group in one block",
    22: "feed rate not set",
    23: "command needs an integer value",
    24: "two commands in one block both need axis words",
    25: "a G-code word is repeated in the block",
    26: "no axis words in a command that needs them",
    27: "line number out of range",
    28: "a required value word is missing",
    29: "G59.x work coordinate systems are not supported",
    30: "G53 is only allowed with G0 and G1",
    31: "axis words in a block that has no command using them",
    32: "G2/G3 arcs need at least one in-plane axis word",
    33: "motion command target is invalid",
    34: "arc radius definition error",
    35: "G2/G3 arcs need at least one in-plane offset word",
    36: "unused value words in the block",
    37: "G43.1 dynamic tool length offset is not on the tool axis",
    38: "tool number above the maximum",
}

ALARM_CODES: dict[int, str] = {
    1: "hard limit triggered; position is likely lost",
    2: "soft limit: the motion target exceeds machine travel",
    3: "reset while in motion; position is likely lost",
    4: "probe fail: probe not in the expected initial state",
    5: "probe fail: probe did not contact the workpiece",
    6: "homing fail: reset during the homing cycle",
    7: "homing fail: safety door opened during homing",
    8: "homing fail: pull-off failed to clear the limit switch",
    9: "homing fail: could not find the limit switch within the search distance",
}
HOMING_ALARMS = frozenset({6, 7, 8, 9})
CRITICAL_ALARMS = frozenset({1, 2})  # Grbl waits for "[MSG:Reset to continue]" then a reset

# Grbl's modal groups (gcode.c): two words of one group in a block are error:21. Keys are words as
# `f"{letter}{value:g}"` writes them ("G0", "G38.2", "M5").
MODAL_GROUPS: dict[str, str] = {
    **dict.fromkeys(("G0", "G1", "G2", "G3", "G38.2", "G38.3", "G38.4", "G38.5", "G80"), "motion"),
    **dict.fromkeys(("G4", "G10", "G28", "G28.1", "G30", "G30.1", "G53", "G92", "G92.1"), "non-modal"),
    **dict.fromkeys(("G17", "G18", "G19"), "plane"),
    **dict.fromkeys(("G90", "G91"), "distance"),
    **dict.fromkeys(("G91.1",), "arc distance"),
    **dict.fromkeys(("G93", "G94"), "feed rate mode"),
    **dict.fromkeys(("G20", "G21"), "units"),
    **dict.fromkeys(("G40",), "cutter compensation"),
    **dict.fromkeys(("G43.1", "G49"), "tool length offset"),
    **dict.fromkeys(("G54", "G55", "G56", "G57", "G58", "G59"), "coordinate system"),
    **dict.fromkeys(("G61",), "path control"),
    **dict.fromkeys(("M0", "M1", "M2", "M30"), "stopping"),
    **dict.fromkeys(("M3", "M4", "M5"), "spindle"),
    **dict.fromkeys(("M7", "M8", "M9"), "coolant"),
}

_COMMENT_RE = re.compile(r"\([^)]*\)?|;.*")


def strip_line(raw: str) -> str:
    """A line as Grbl stores it before parsing: `(...)` and `;` comments, whitespace, control
    characters and `/` (block delete) dropped, letters upper-cased. Its length is what counts
    against `LINE_BUFFER_SIZE`."""
    text = _COMMENT_RE.sub("", raw)
    return "".join(c for c in text if c > " " and c != "/").upper()


def line_overflows(raw: str) -> bool:
    """True when Grbl would answer `raw` (one line, no line end) with error:11."""
    return len(strip_line(raw)) >= LINE_BUFFER_SIZE


BANNER_RE = re.compile(r"^Grbl (?P<version>\d+\.\d+[a-z]?)\s*\['\$' for help\]")
SETTING_RE = re.compile(r"^\$(?P<number>\d+)=(?P<value>-?[0-9.]+)")


class LineKind(enum.Enum):
    """What one line received from Grbl is."""

    OK = "ok"
    ERROR = "error"
    ALARM = "alarm"
    STATUS = "status"
    BANNER = "banner"
    MESSAGE = "message"  # [MSG:...] and other [...] feedback ([GC:], [VER:], [HLP:], ...)
    SETTING = "setting"  # $N=value, from $$
    UNKNOWN = "unknown"  # anything else: a garbled or foreign line


@dataclass(frozen=True)
class GrblLine:
    """One classified line: its kind, the text, and the code for error/alarm lines."""

    kind: LineKind
    text: str
    code: int | None = None


def classify_line(text: str) -> GrblLine:
    """Classify one received line (without its line ending)."""
    if text == "ok":
        return GrblLine(LineKind.OK, text)
    for prefix, kind in (("error:", LineKind.ERROR), ("ALARM:", LineKind.ALARM)):
        if text.startswith(prefix):
            number = text[len(prefix) :]
            if number.isdigit():
                return GrblLine(kind, text, int(number))
            return GrblLine(LineKind.UNKNOWN, text)
    if text.startswith("<") and text.endswith(">"):
        return GrblLine(LineKind.STATUS, text)
    if BANNER_RE.match(text):
        return GrblLine(LineKind.BANNER, text)
    if text.startswith("[") and text.endswith("]"):
        return GrblLine(LineKind.MESSAGE, text)
    if SETTING_RE.match(text):
        return GrblLine(LineKind.SETTING, text)
    return GrblLine(LineKind.UNKNOWN, text)


def banner_version(text: str) -> str | None:
    """'1.1h' from "Grbl 1.1h ['$' for help]", else None."""
    m = BANNER_RE.match(text)
    return m.group("version") if m else None


def describe_error(code: int) -> str:
    return ERROR_CODES.get(code, "unknown error code")


def describe_alarm(code: int) -> str:
    return ALARM_CODES.get(code, "unknown alarm code")


class StatusParseError(ValueError):
    """A status report that does not follow the Grbl 1.1 format."""


GRBL_STATES = ("Idle", "Run", "Hold", "Jog", "Alarm", "Door", "Check", "Home", "Sleep")


@dataclass(frozen=True)
class StatusReport:
    """A parsed `<State|MPos:...|...>` report. Positions are machine mm (our degrees / zoom units).

    Exactly one of `mpos` / `wpos` is given by Grbl (setting $10); `wco` appears now and then.
    """

    state: str  # one of GRBL_STATES
    substate: int | None  # Hold:0/1, Door:0..3
    mpos: tuple[float, ...] | None = None
    wpos: tuple[float, ...] | None = None
    wco: tuple[float, ...] | None = None
    feed: float | None = None
    spindle: float | None = None
    buffer: tuple[int, int] | None = None  # (planner blocks free, rx bytes free)
    pins: str = ""
    overrides: tuple[int, ...] | None = None
    fields: dict[str, str] = field(default_factory=dict)  # every field, raw

    def machine_position(self, last_wco: tuple[float, ...] | None) -> tuple[float, ...] | None:
        """MPos, or WPos + WCO (this report's WCO, else `last_wco`); None when it cannot be known."""
        if self.mpos is not None:
            return self.mpos
        wco = self.wco if self.wco is not None else last_wco
        if self.wpos is None or wco is None:
            return None
        return tuple(w + o for w, o in zip(self.wpos, wco, strict=True))


def _floats(value: str, name: str, text: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in value.split(","))
    except ValueError:
        raise StatusParseError(f"bad {name} field in status report {text!r}") from None


def parse_status(text: str) -> StatusReport:
    """Parse a status report line; fields may come in any order. Raises StatusParseError."""
    if not (text.startswith("<") and text.endswith(">")):
        raise StatusParseError(f"not a status report: {text!r}")
    parts = text[1:-1].split("|")
    state, _, sub = parts[0].partition(":")
    if state not in GRBL_STATES:
        raise StatusParseError(f"unknown state {parts[0]!r} in status report {text!r}")
    substate = None
    if sub:
        if not sub.isdigit():
            raise StatusParseError(f"bad substate {parts[0]!r} in status report {text!r}")
        substate = int(sub)
    fields: dict[str, str] = {}
    for part in parts[1:]:
        name, sep, value = part.partition(":")
        if not sep and name != "":
            # Pn with no pins is never sent; a field without ':' is malformed
            raise StatusParseError(f"bad field {part!r} in status report {text!r}")
        fields[name] = value
    values: dict[str, object] = {}
    for name, key in (("MPos", "mpos"), ("WPos", "wpos"), ("WCO", "wco")):
        if name in fields:
            values[key] = _floats(fields[name], name, text)
            if len(values[key]) < 3:  # type: ignore[arg-type]
                raise StatusParseError(f"{name} needs 3 axes in status report {text!r}")
    if "mpos" not in values and "wpos" not in values:
        raise StatusParseError(f"status report without MPos or WPos: {text!r}")
    if "FS" in fields:
        fs = _floats(fields["FS"], "FS", text)
        values["feed"], values["spindle"] = fs[0], (fs[1] if len(fs) > 1 else None)
    elif "F" in fields:
        values["feed"] = _floats(fields["F"], "F", text)[0]
    if "Bf" in fields:
        bf = _floats(fields["Bf"], "Bf", text)
        if len(bf) != 2:
            raise StatusParseError(f"bad Bf field in status report {text!r}")
        values["buffer"] = (int(bf[0]), int(bf[1]))
    if "Ov" in fields:
        values["overrides"] = tuple(int(v) for v in _floats(fields["Ov"], "Ov", text))
    return StatusReport(
        state=state,
        substate=substate,
        pins=fields.get("Pn", ""),
        fields=fields,
        **values,  # type: ignore[arg-type]
    )


def format_number(value: float) -> str:
    """A coordinate as Grbl expects it: fixed point, 3 decimals, no exponent."""
    text = f"{value:.3f}"
    return "0.000" if text == "-0.000" else text


# The settings Grbl 1.1 reports in `$$`, with the mock's defaults for a pan-tilt-zoom mount
# (1 "mm" = 1 degree or 1 zoom unit). Integer-valued settings print without decimals.
INTEGER_SETTINGS = frozenset({0, 1, 2, 3, 4, 5, 6, 10, 13, 20, 21, 22, 23, 26, 30, 31, 32})
DEFAULT_SETTINGS: dict[int, float] = {
    0: 10,  # step pulse, us
    1: 25,  # step idle delay, ms
    2: 0,  # step port invert mask
    3: 0,  # direction port invert mask
    4: 0,  # step enable invert
    5: 0,  # limit pins invert
    6: 0,  # probe pin invert
    10: 1,  # status report: MPos
    11: 0.010,  # junction deviation, mm
    12: 0.002,  # arc tolerance, mm
    13: 0,  # report inches
    20: 1,  # soft limits
    21: 1,  # hard limits
    22: 1,  # homing cycle
    23: 4,  # homing direction invert mask: Z (zoom) homes to its low end
    24: 300.0,  # homing feed (locate), mm/min
    25: 1500.0,  # homing seek, mm/min
    26: 25,  # homing debounce, ms
    27: 1.0,  # homing pull-off, mm
    30: 1000,  # max spindle speed
    31: 0,  # min spindle speed
    32: 0,  # laser mode
    100: 80.0,  # X (pan) steps per degree
    101: 80.0,  # Y (tilt) steps per degree
    102: 40.0,  # Z (zoom) steps per zoom unit
    110: 3000.0,  # X max rate, deg/min
    111: 3000.0,  # Y max rate, deg/min
    112: 6000.0,  # Z max rate, units/min
    120: 200.0,  # X acceleration, deg/s^2
    121: 200.0,  # Y acceleration, deg/s^2
    122: 500.0,  # Z acceleration, units/s^2
    130: 360.0,  # X max travel, deg
    131: 180.0,  # Y max travel, deg
    132: 1000.0,  # Z max travel, units
}


def format_setting(number: int, value: float) -> str:
    """One `$$` line, e.g. `$0=10` or `$110=3000.000`."""
    if number in INTEGER_SETTINGS:
        return f"${number}={int(value)}"
    return f"${number}={value:.3f}"


def parse_setting(text: str) -> tuple[int, float]:
    """(number, value) from a `$N=value` line. Raises ValueError."""
    m = SETTING_RE.match(text)
    if not m:
        raise ValueError(f"not a Grbl setting line: {text!r}")
    return int(m.group("number")), float(m.group("value"))


def default_origins(
    travel_mm: list[float] | tuple[float, ...], pulloff_mm: float = 0.0
) -> tuple[float, float, float]:
    """The mount coordinate of machine 0 per axis, from max travel ($130-$132) and pull-off ($27).

    Grbl's homed travel runs from -$13x to 0 (machine mm) with a limit switch at each end. By our
    convention pan and tilt are centred on that travel (pan 0 = the middle, the switches at
    +-$130/2), and zoom 0 is one pull-off above the low-end switch (where a zoom that homes to its
    wide end comes to rest): machine -$132..0 is zoom -$27..$132-$27. Calibration may override this.
    """
    pan, tilt, zoom = (float(t) for t in travel_mm)
    return (pan / 2.0, tilt / 2.0, zoom - float(pulloff_mm))
