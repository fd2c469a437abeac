"""A Modbus drive family's profile: register names, commands, status bits, per-axis mechanics."""

from __future__ import annotations

import enum
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

from firmware_bridge.errors import (
    MountConfigError,
)
from firmware_bridge.mount import AXES

__all__ = [
    "AxisDrive",
    "Cmd",
    "DriveProfile",
    "Reg",
    "RegisterSpec",
    "StatusBit",
    "from_int32",
    "load_profile",
    "merge_axes",
    "to_int32",
]


PROFILE_DIR = Path(__file__).parent.parent / "profiles"
DEFAULT_PROFILE = "leadshine-pr"


# ---- names the code can check ----------------------------------------------------------------------
class Reg(str, enum.Enum):
    """Register names. A profile maps each to an address; the code never uses raw addresses."""

    PR0_MODE = "PR0_MODE"
    PR0_POSITION_HIGH = "PR0_POSITION_HIGH"
    PR0_POSITION_LOW = "PR0_POSITION_LOW"
    PR0_VELOCITY = "PR0_VELOCITY"
    PR0_ACCELERATION = "PR0_ACCELERATION"
    PR0_DECELERATION = "PR0_DECELERATION"
    PR0_DWELL = "PR0_DWELL"
    PR0_TRIGGER = "PR0_TRIGGER"
    PR_CONTROL = "PR_CONTROL"
    MOTION_STATUS = "MOTION_STATUS"
    ALARM_CODE = "ALARM_CODE"
    CONTROL_WORD = "CONTROL_WORD"
    FEEDBACK_POSITION_HIGH = "FEEDBACK_POSITION_HIGH"
    FEEDBACK_POSITION_LOW = "FEEDBACK_POSITION_LOW"
    HOMING_MODE = "HOMING_MODE"
    HOMING_HIGH_SPEED = "HOMING_HIGH_SPEED"
    HOMING_LOW_SPEED = "HOMING_LOW_SPEED"
    HOMING_ACCELERATION = "HOMING_ACCELERATION"
    HOMING_DECELERATION = "HOMING_DECELERATION"
    PULSES_PER_REV = "PULSES_PER_REV"


class Cmd(str, enum.Enum):
    """Command and mode values written to registers."""

    MODE_ABSOLUTE = "MODE_ABSOLUTE"
    MODE_RELATIVE = "MODE_RELATIVE"
    TRIGGER_PR0 = "TRIGGER_PR0"
    TRIGGER_HOMING = "TRIGGER_HOMING"
    SET_ZERO = "SET_ZERO"
    QUICK_STOP = "QUICK_STOP"
    ALARM_RESET = "ALARM_RESET"
    HOMING_MODE_NEGATIVE_LIMIT = "HOMING_MODE_NEGATIVE_LIMIT"


class StatusBit(str, enum.Enum):
    """Bits of the MOTION_STATUS register."""

    FAULT = "FAULT"
    ENABLED = "ENABLED"
    RUNNING = "RUNNING"
    COMMAND_DONE = "COMMAND_DONE"
    PATH_DONE = "PATH_DONE"
    HOMING_DONE = "HOMING_DONE"


# The PR0 motion block is written as one frame (the manual's "immediate trigger" method), so its
# registers must be consecutive in exactly this order; the profile loader checks it.
PR0_BLOCK: tuple[Reg, ...] = (
    Reg.PR0_MODE,
    Reg.PR0_POSITION_HIGH,
    Reg.PR0_POSITION_LOW,
    Reg.PR0_VELOCITY,
    Reg.PR0_ACCELERATION,
    Reg.PR0_DECELERATION,
    Reg.PR0_DWELL,
    Reg.PR0_TRIGGER,
)
INT32_PAIRS: tuple[tuple[Reg, Reg], ...] = (
    (Reg.PR0_POSITION_HIGH, Reg.PR0_POSITION_LOW),
    (Reg.FEEDBACK_POSITION_HIGH, Reg.FEEDBACK_POSITION_LOW),
)


# ---- the mount's mechanics per axis -------------------------------------------------------------
@dataclass(frozen=True)
class AxisDrive:
    """One axis's drive: slave id, scaling and motion settings (mount units: deg or zoom units).

    pulses_per_rev: the drive's pulses per motor revolution (checked against the drive at connect);
    units_per_rev: mount units the axis turns per motor revolution (gearing);
    home_units: the mount coordinate of the home switch, where the drive counter is 0 after homing;
    max_travel_units: switch-to-switch travel (the simulator's positive limit switch lies there);
    max_rate_units_s: move speed; accel_ms: ms per 1000 rpm for acceleration and deceleration;
    homing_high_rpm / homing_low_rpm: the homing cycle's seek and approach speeds (motor rpm);
    in_position_pulses: how close the feedback counter must be to a move's target for it to count
    as arrived.
    """

    slave_id: int
    pulses_per_rev: int = 10000
    units_per_rev: float = 360.0
    home_units: float = 0.0
    max_travel_units: float = 360.0
    max_rate_units_s: float = 90.0
    accel_ms: int = 100
    homing_high_rpm: int = 60
    homing_low_rpm: int = 10
    in_position_pulses: int = 10

    def __post_init__(self) -> None:
        checks = [
            (isinstance(self.slave_id, int) and 1 <= self.slave_id <= 247, "slave_id", "an integer 1..247"),
            (self.pulses_per_rev > 0, "pulses_per_rev", "positive"),
            (self.units_per_rev > 0 and math.isfinite(self.units_per_rev), "units_per_rev", "positive"),
            (math.isfinite(self.home_units), "home_units", "finite"),
            (self.max_travel_units > 0, "max_travel_units", "positive"),
            (
                self.max_rate_units_s > 0 and math.isfinite(self.max_rate_units_s),
                "max_rate_units_s",
                "positive",
            ),
            (0 < self.accel_ms <= 0xFFFF, "accel_ms", "1..65535"),
            (0 < self.homing_high_rpm <= 0xFFFF, "homing_high_rpm", "1..65535"),
            (0 < self.homing_low_rpm <= 0xFFFF, "homing_low_rpm", "1..65535"),
            (
                isinstance(self.in_position_pulses, int) and self.in_position_pulses >= 0,
                "in_position_pulses",
                ">= 0",
            ),
        ]
        for ok, name, want in checks:
            if not ok:
                raise MountConfigError(f"axis option {name}={getattr(self, name)!r} must be {want}")
        if self.rpm_for(self.max_rate_units_s) > 0xFFFF:
            raise MountConfigError(f"max_rate_units_s={self.max_rate_units_s} exceeds the drive's rpm range")

    @property
    def pulses_per_unit(self) -> float:
        """Drive pulses per mount unit (deg or zoom unit)."""
        return self.pulses_per_rev / self.units_per_rev

    def units_to_pulses(self, units: float) -> int:
        """Mount coordinate -> drive counter (pulses from the home switch)."""
        return round((units - self.home_units) * self.pulses_per_unit)

    def pulses_to_units(self, pulses: int) -> float:
        """Drive counter (pulses) -> mount coordinate."""
        return self.home_units + pulses / self.pulses_per_unit

    def rpm_for(self, units_per_s: float) -> int:
        """Motor rpm for an axis speed in mount units per second (at least 1)."""
        return max(1, round(units_per_s / self.units_per_rev * 60.0))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, where: str) -> AxisDrive:
        """Build from a mapping; unknown keys and bad values raise MountConfigError naming `where`."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(k for k in data if k not in names and not k.startswith("_"))
        if unknown:
            raise MountConfigError(f"{where}: unknown option(s) {unknown}: use {sorted(names)}")
        try:
            return cls(**{k: v for k, v in data.items() if k in names})
        except (MountConfigError, TypeError) as exc:
            raise MountConfigError(f"{where}: {exc}") from None


# ---- drive family profile -----------------------------------------------------------------------
@dataclass(frozen=True)
class RegisterSpec:
    """One register of a profile: address, access ("r", "w", "rw"), unit, and whether a manual
    confirmed it."""

    address: int
    access: str
    unit: str
    confirmed: bool
    source: str


@dataclass(frozen=True)
class DriveProfile:
    """A drive family's register map (`registers`), command values (`values`), MOTION_STATUS bit
    numbers (`status_bits`), alarm texts by code, default serial settings and default axes."""

    name: str
    description: str
    registers: Mapping[Reg, RegisterSpec]
    values: Mapping[Cmd, int]
    status_bits: Mapping[StatusBit, int]
    alarms: Mapping[int, str]
    serial: Mapping[str, Any]
    axes: Mapping[str, AxisDrive]
    path: str = ""

    def address(self, reg: Reg) -> int:
        """The address of a named register."""
        return self.registers[reg].address

    def value(self, cmd: Cmd) -> int:
        """The 16-bit value of a named command or mode."""
        return self.values[cmd]

    def has(self, status: int, bit: StatusBit) -> bool:
        """Whether a MOTION_STATUS word has a named bit set."""
        return bool(status >> self.status_bits[bit] & 1)

    def mask(self, *bits: StatusBit) -> int:
        """The MOTION_STATUS word with these bits set."""
        return sum(1 << self.status_bits[b] for b in set(bits))

    def alarm_text(self, code: int) -> str:
        """A human-readable alarm name ("0x0180 position following error ...")."""
        return f"0x{code:04X} {self.alarms.get(code, 'unknown alarm (see the drive manual)')}"

    def unconfirmed(self) -> list[str]:
        """Names of the registers whose address or unit no manual confirmed."""
        return [r.value for r, spec in self.registers.items() if not spec.confirmed]


def _int(text: Any, where: str) -> int:
    try:
        value = int(text, 0) if isinstance(text, str) else int(text)
    except (TypeError, ValueError):
        raise MountConfigError(f'{where}: {text!r} is not an integer (write hex as "0x6200")') from None
    if not 0 <= value <= 0xFFFF:
        raise MountConfigError(f"{where}: {value:#x} is outside 0x0000..0xFFFF")
    return value


def _named(section: Mapping[str, Any], enum_type: type[enum.Enum], where: str) -> dict[Any, Any]:
    """Map an enum's members to a profile section, requiring each member once and nothing else."""
    if not isinstance(section, Mapping):
        raise MountConfigError(f"{where} must be a JSON object")
    known = {m.value for m in enum_type}
    unknown = sorted(set(section) - known)
    missing = sorted(known - set(section))
    if unknown:
        raise MountConfigError(f"{where}: unknown name(s) {unknown}: the code knows {sorted(known)}")
    if missing:
        raise MountConfigError(f"{where}: missing {missing}: every name must be mapped")
    return {enum_type(k): v for k, v in section.items()}


def load_profile(name_or_path: str | Path | None = None) -> DriveProfile:
    """Load a drive profile by name (a file in `firmware_bridge/profiles/`, `-` or `_` alike) or path.

    Checks that every `Reg`/`Cmd`/`StatusBit` is defined, addresses and values fit 16 bits, no two
    registers share an address, the PR0 block is consecutive and 32-bit pairs are high, low.
    """
    name_or_path = name_or_path or DEFAULT_PROFILE
    path = Path(name_or_path)
    if not path.suffix:
        path = PROFILE_DIR / (str(name_or_path).replace("-", "_") + ".json")
    if not path.is_file():
        shipped = sorted(p.stem.replace("_", "-") for p in PROFILE_DIR.glob("*.json"))
        raise MountConfigError(
            f"Modbus profile {name_or_path!r} not found ({path}): use one of {shipped} or a path"
        )
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise MountConfigError(f"Modbus profile {path}: cannot read it as JSON: {exc}") from None
    where = str(path)

    registers: dict[Reg, RegisterSpec] = {}
    for reg, spec in _named(data.get("registers", {}), Reg, f"{where}: registers").items():
        at = f"{where}: registers.{reg.value}"
        if not isinstance(spec, Mapping) or "address" not in spec:
            raise MountConfigError(f'{at} must be an object with an "address"')
        access = spec.get("access", "rw")
        if access not in ("r", "w", "rw"):
            raise MountConfigError(f"{at}.access must be r, w or rw, got {access!r}")
        registers[reg] = RegisterSpec(
            _int(spec["address"], f"{at}.address"),
            access,
            str(spec.get("unit", "")),
            bool(spec.get("confirmed", False)),
            str(spec.get("source", "")),
        )
    by_address: dict[int, Reg] = {}
    for reg, spec in registers.items():
        if spec.address in by_address:
            raise MountConfigError(
                f"{where}: registers {by_address[spec.address].value} and {reg.value} "
                f"share address {spec.address:#06x}"
            )
        by_address[spec.address] = reg
    first = registers[PR0_BLOCK[0]].address
    for offset, reg in enumerate(PR0_BLOCK):
        if registers[reg].address != first + offset:
            raise MountConfigError(
                f"{where}: registers.{reg.value} must be at {first + offset:#06x}: the PR0 block "
                f"({', '.join(r.value for r in PR0_BLOCK)}) is written as one frame and must be consecutive"
            )
    for high, low in INT32_PAIRS:
        if registers[low].address != registers[high].address + 1:
            raise MountConfigError(
                f"{where}: registers.{low.value} must follow {high.value} (int32, high word first)"
            )

    values = {
        cmd: _int(v.get("value") if isinstance(v, Mapping) else v, f"{where}: values.{cmd.value}")
        for cmd, v in _named(data.get("values", {}), Cmd, f"{where}: values").items()
    }
    bits: dict[StatusBit, int] = {}
    for bit, v in _named(data.get("status_bits", {}), StatusBit, f"{where}: status_bits").items():
        n = v.get("bit") if isinstance(v, Mapping) else v
        if not isinstance(n, int) or not 0 <= n <= 15:
            raise MountConfigError(f"{where}: status_bits.{bit.value} must be a bit number 0..15, got {n!r}")
        bits[bit] = n
    if len(set(bits.values())) != len(bits):
        raise MountConfigError(f"{where}: status_bits: two names share a bit number")
    alarms = {
        _int(code, f"{where}: alarms"): str(v.get("text", "") if isinstance(v, Mapping) else v)
        for code, v in data.get("alarms", {}).items()
    }
    axes_data = data.get("axes", {})
    axes = {}
    for axis in AXES:
        if axis not in axes_data:
            raise MountConfigError(f"{where}: axes.{axis} is missing")
        axes[axis] = AxisDrive.from_dict(axes_data[axis], where=f"{where}: axes.{axis}")
    slave_ids = [a.slave_id for a in axes.values()]
    if len(set(slave_ids)) != len(slave_ids):
        raise MountConfigError(f"{where}: axes: every axis needs its own slave_id, got {slave_ids}")
    serial = {
        k: v for k, v in data.get("serial", {}).items() if k in ("baudrate", "parity", "stopbits", "bytesize")
    }
    return DriveProfile(
        name=str(data.get("name", path.stem)),
        description=str(data.get("description", "")),
        registers=registers,
        values=values,
        status_bits=bits,
        alarms=alarms,
        serial=serial,
        axes=axes,
        path=str(path),
    )


def to_int32(high: int, low: int) -> int:
    """Two 16-bit registers (high word first) -> signed 32-bit integer."""
    raw = (high & 0xFFFF) << 16 | (low & 0xFFFF)
    return raw - (1 << 32) if raw & 0x8000_0000 else raw


def from_int32(value: int) -> tuple[int, int]:
    """Signed 32-bit integer -> (high, low) 16-bit registers."""
    if not -(1 << 31) <= value < (1 << 31):
        raise MountConfigError(f"position {value} pulses does not fit the drive's 32-bit position register")
    raw = value & 0xFFFF_FFFF
    return raw >> 16, raw & 0xFFFF


def merge_axes(profile: DriveProfile, overrides: Mapping[str, Any]) -> dict[str, AxisDrive]:
    """The profile's axes with per-axis option overrides (`open_modbus_mount(axes=...)`)."""
    if not isinstance(overrides, Mapping) or set(overrides) - set(AXES):
        raise MountConfigError(f"axes must map some of {', '.join(AXES)} to option dicts, got {overrides!r}")
    merged = {}
    for axis in AXES:
        base = profile.axes[axis]
        extra = overrides.get(axis, {})
        if isinstance(extra, AxisDrive):
            merged[axis] = extra
            continue
        names = {f.name for f in fields(AxisDrive)}
        bad = sorted(set(extra) - names)
        if bad:
            raise MountConfigError(f"axes.{axis}: unknown option(s) {bad}: use {sorted(names)}")
        try:
            merged[axis] = replace(base, **extra)
        except MountConfigError as exc:
            raise MountConfigError(f"axes.{axis}: {exc}") from None
    ids = [d.slave_id for d in merged.values()]
    if len(set(ids)) != len(ids):
        raise MountConfigError(f"axes: every axis needs its own slave_id, got {ids}")
    return merged
