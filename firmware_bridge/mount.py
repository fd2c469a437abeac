"""The one interface to a pan-tilt-zoom mount, whatever firmware drives it.

Mount coordinates: pan degrees (positive right, as seen from the camera), tilt degrees (positive up),
zoom in raw zoom units (larger is narrower). Backends convert to their firmware's units in one place
each (GRBL: `firmware_bridge.grbl.axes.AxisMap`).

Safety lives here, in the base class, so every backend gets the same checks:
- a target outside the soft limits raises `LimitError` (axis, requested, allowed range) before any
  byte is sent, unless the caller asks for `clamp=True`, and then the result says what was clamped;
- an axis that has not been homed since the firmware started (or since an alarm) refuses to move
  with `NotHomedError`.

Backends implement `_home_axes`, `_move_to_checked`, `wait_idle`, `position`, `status`, `stop` and
`close`, and keep `self._homed` current; `probe_travel_end` (calibration's limit-switch probe) is
optional. Open a mount with `open_mount(url, bridge=...)` (`firmware_bridge.connect`).
"""

from __future__ import annotations

import abc
import enum
import math
import threading
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from firmware_bridge.continuous import DEFAULT_DEADMAN_S, DeadMan, check_velocities
from firmware_bridge.deadlines import Deadline, MotionEstimate
from firmware_bridge.errors import (
    AuthenticationFailed,
    ConnectionLost,
    FirmwareAlarm,
    FirmwareError,
    HomingError,
    LimitError,
    MountConfigError,
    MountError,
    MountTimeout,
    NoResponse,
    NotHomedError,
    PortBusy,
)

__all__ = [
    "AXES",
    "AuthenticationFailed",
    "AxisLimits",
    "ConnectionLost",
    "Deadline",
    "FirmwareAlarm",
    "FirmwareError",
    "HomingError",
    "LimitError",
    "MotionEstimate",
    "Mount",
    "MountConfigError",
    "MountError",
    "MountState",
    "MountStatus",
    "MountTimeout",
    "MoveResult",
    "NoResponse",
    "NotHomedError",
    "PortBusy",
    "Pose",
    "SoftLimits",
]

AXES: tuple[str, ...] = ("pan", "tilt", "zoom")
AXIS_UNITS: dict[str, str] = {"pan": "deg", "tilt": "deg", "zoom": "units"}


@dataclass(frozen=True)
class Pose:
    """A mount position: pan and tilt in degrees, zoom in raw zoom units."""

    pan_deg: float = 0.0
    tilt_deg: float = 0.0
    zoom_units: float = 0.0

    def value(self, axis: str) -> float:
        """The value of one axis ("pan", "tilt" or "zoom") in that axis's unit."""
        return self.as_tuple()[_axis_index(axis)]

    def as_tuple(self) -> tuple[float, float, float]:
        """(pan_deg, tilt_deg, zoom_units): the shape a virtual camera's pose source returns."""
        return (self.pan_deg, self.tilt_deg, self.zoom_units)

    def with_axis(self, axis: str, value: float) -> Pose:
        """A copy with one axis replaced."""
        values = list(self.as_tuple())
        values[_axis_index(axis)] = float(value)
        return Pose(*values)

    def to_dict(self) -> dict[str, float]:
        return {"pan_deg": self.pan_deg, "tilt_deg": self.tilt_deg, "zoom_units": self.zoom_units}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Pose:
        return cls(float(data["pan_deg"]), float(data["tilt_deg"]), float(data["zoom_units"]))


def _axis_index(axis: str) -> int:
    try:
        return AXES.index(axis)
    except ValueError:
        raise MountConfigError(f"unknown axis {axis!r}: use one of {', '.join(AXES)}") from None


@dataclass(frozen=True)
class AxisLimits:
    """The allowed range of one axis, [min, max], in that axis's mount unit (deg or zoom units)."""

    min: float
    max: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.min) and math.isfinite(self.max)):
            raise MountConfigError(f"soft limits must be finite numbers (got min={self.min}, max={self.max})")
        if self.min >= self.max:
            raise MountConfigError(f"soft limit min must be below max (got min={self.min}, max={self.max})")

    def contains(self, value: float) -> bool:
        return self.min <= value <= self.max

    def clamp(self, value: float) -> float:
        return min(max(value, self.min), self.max)

    def as_tuple(self) -> tuple[float, float]:
        return (self.min, self.max)

    def to_dict(self) -> dict[str, float]:
        return {"min": self.min, "max": self.max}


DEFAULT_AXIS_LIMITS: dict[str, AxisLimits] = {
    "pan": AxisLimits(-170.0, 170.0),
    "tilt": AxisLimits(-45.0, 45.0),
    "zoom": AxisLimits(0.0, 900.0),
}


@dataclass(frozen=True)
class SoftLimits:
    """Soft limits for all three axes, in mount units. The defaults suit an uncalibrated mount;
    the calibration file (`soft_limits`) replaces them."""

    pan: AxisLimits = field(default_factory=lambda: DEFAULT_AXIS_LIMITS["pan"])
    tilt: AxisLimits = field(default_factory=lambda: DEFAULT_AXIS_LIMITS["tilt"])
    zoom: AxisLimits = field(default_factory=lambda: DEFAULT_AXIS_LIMITS["zoom"])

    def __post_init__(self) -> None:
        for axis in AXES:
            if not isinstance(getattr(self, axis), AxisLimits):
                raise MountConfigError(f"soft_limits.{axis} must be AxisLimits, got {getattr(self, axis)!r}")

    def axis(self, name: str) -> AxisLimits:
        """The limits of one axis by name."""
        _axis_index(name)
        return getattr(self, name)

    def contains(self, pose: Pose) -> bool:
        return all(self.axis(a).contains(pose.value(a)) for a in AXES)

    def clamp(self, pose: Pose) -> Pose:
        return Pose(*(self.axis(a).clamp(pose.value(a)) for a in AXES))

    def to_dict(self) -> dict[str, dict[str, float]]:
        """{"pan": {"min": ..., "max": ...}, "tilt": {...}, "zoom": {...}} (mount units)."""
        return {a: self.axis(a).to_dict() for a in AXES}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> SoftLimits:
        """Read `to_dict()` output. Missing axes keep their defaults; errors name the key."""
        if not isinstance(data, Mapping):
            raise MountConfigError(f"soft_limits must be a mapping of axis -> {{min, max}}, got {data!r}")
        unknown = set(data) - set(AXES)
        if unknown:
            raise MountConfigError(f"soft_limits: unknown axis {sorted(unknown)}: use {', '.join(AXES)}")
        axes: dict[str, AxisLimits] = {}
        for name in AXES:
            if name not in data:
                continue
            entry = data[name]
            try:
                lo, hi = float(entry["min"]), float(entry["max"])
            except (KeyError, TypeError, ValueError):
                raise MountConfigError(
                    f"soft_limits.{name} must be {{'min': number, 'max': number}}, got {entry!r}"
                ) from None
            try:
                axes[name] = AxisLimits(lo, hi)
            except MountConfigError as exc:
                raise MountConfigError(f"soft_limits.{name}: {exc}") from None
        return cls(**axes)


class MountState(str, enum.Enum):
    """What the mount is doing (GRBL's state names; other backends map onto these)."""

    IDLE = "Idle"
    RUN = "Run"
    JOG = "Jog"
    HOLD = "Hold"
    HOME = "Home"
    ALARM = "Alarm"
    DOOR = "Door"
    CHECK = "Check"
    SLEEP = "Sleep"
    DISCONNECTED = "Disconnected"
    UNKNOWN = "Unknown"

    @property
    def moving(self) -> bool:
        return self in (MountState.RUN, MountState.JOG, MountState.HOME)


@dataclass(frozen=True)
class MountStatus:
    """A snapshot of the mount. `pose` is None when the position is not known to be current
    (disconnected, lost after an alarm, never read)."""

    state: MountState
    pose: Pose | None
    homed: Mapping[str, bool]
    alarm: str | None = None
    firmware: str = ""
    port: str = ""
    detail: str = ""  # the raw state text, e.g. "Hold:0" or the last status line
    time_s: float = 0.0  # time.monotonic() when the snapshot was taken

    @property
    def all_homed(self) -> bool:
        return all(self.homed.get(a, False) for a in AXES)

    def to_dict(self) -> dict[str, Any]:
        return {
            "state": self.state.value,
            "pose": self.pose.to_dict() if self.pose is not None else None,
            "homed": dict(self.homed),
            "alarm": self.alarm,
            "firmware": self.firmware,
            "port": self.port,
            "detail": self.detail,
        }


@dataclass(frozen=True)
class MoveResult:
    """What a move did: the checked target sent to the firmware, which axes were clamped (one
    human-readable note each, empty when none), the final pose when the move was waited on, and
    the deadline for its wait (derived from the firmware's settings unless a timeout was given)."""

    target: Pose
    clamped: tuple[str, ...] = ()
    pose: Pose | None = None
    deadline: float | None = None


class Mount(abc.ABC):
    """A pan-tilt-zoom mount. Use as a context manager; `close()` stops motion first.

    Thread-safe: one command at a time (an internal lock); `stop()` and `status()` may be called
    from another thread while a move waits.
    """

    # Why a reopened mount that reads as homed needs no new homing cycle (the daemon's reconnect says it)
    reference_note = "the board carries this bridge's homing marker: it was not reset"

    def __init__(self, port: str, limits: SoftLimits | None = None) -> None:
        self.port = port
        self._limits = limits if limits is not None else SoftLimits()
        self._homed: dict[str, bool] = dict.fromkeys(AXES, False)
        self._lock = threading.RLock()
        self.home_pose = Pose()  # where `home()` leaves the mount (each axis clamped into the limits)
        self._deadman = DeadMan()  # ends a continuous move that is not renewed in time

    # ---- limits and homing flags -------------------------------------------------------------
    @property
    def limits(self) -> SoftLimits:
        """The soft limits every target is checked against (mount units)."""
        return self._limits

    def set_limits(self, limits: SoftLimits) -> None:
        """Replace the soft limits (e.g. after loading a calibration file)."""
        if not isinstance(limits, SoftLimits):
            raise MountConfigError(f"set_limits needs SoftLimits, got {limits!r}")
        self._limits = limits

    @property
    def homed(self) -> dict[str, bool]:
        """Axis name -> homed since the firmware started (and no alarm since)."""
        return dict(self._homed)

    def check_target(self, target: Pose, *, moving: Iterable[str] = AXES, clamp: bool = False) -> MoveResult:
        """Check (or clamp) a target against homing and the soft limits without moving.

        Only the axes in `moving` are checked; the others keep their current value. Raises
        `NotHomedError` or `LimitError`; with clamp=True returns the clamped target and one note
        per clamped axis instead of raising `LimitError`.
        """
        wanted = set(moving)  # once: `moving` may be a one-shot iterator
        moving = [a for a in AXES if a in wanted]
        not_homed = [a for a in moving if not self._homed.get(a, False)]
        if not_homed:
            raise NotHomedError(not_homed, port=self.port)
        notes: list[str] = []
        for axis in moving:
            value = target.value(axis)
            if not math.isfinite(value):
                raise MountConfigError(f"{axis} target must be a finite number, got {value}")
            lim = self._limits.axis(axis)
            if lim.contains(value):
                continue
            if not clamp:
                raise LimitError(axis, value, lim.as_tuple(), port=self.port)
            clamped = lim.clamp(value)
            notes.append(
                f"{axis} clamped from {value:g} to {clamped:g} {AXIS_UNITS[axis]} "
                f"(soft limits [{lim.min:g}, {lim.max:g}])"
            )
            target = target.with_axis(axis, clamped)
        return MoveResult(target=target, clamped=tuple(notes))

    # ---- commands --------------------------------------------------------------------------------
    def home(self, axes: Iterable[str] | None = None, *, timeout: float | None = None,
             to_home_pose: bool = True) -> Pose:
        """Run the homing cycle for `axes` (all when None), then move those axes to `home_pose`
        (each clamped into its soft limits: the switches, where the cycle ends, lie outside them);
        blocks until done. `timeout` (seconds) bounds the cycle, and the move gets what is left of it
        but never less than its own derived deadline; None gives the cycle `homing_deadline(axes)`
        and the move its derived deadline. Returns the pose.

        to_home_pose=False stays where the cycle ended (at the switch's pull-off), outside the soft
        limits; only a caller that deliberately works at the switches wants that."""
        if axes is None:
            names = list(AXES)
        else:
            wanted = list(axes)  # once: `axes` may be a one-shot iterator
            for a in wanted:
                _axis_index(a)
            names = [a for a in AXES if a in wanted]
        if not names:
            raise MountConfigError("home: no axes given: pass None for all, or some of pan, tilt, zoom")
        with self._lock:
            self.end_continuous()
            started = time.monotonic()
            self._home_axes(names, self.homing_deadline(names) if timeout is None else timeout)
            if to_home_pose:
                inside = {a: self._limits.axis(a).clamp(self.home_pose.value(a)) for a in names}
                left = None
                if timeout is not None:  # what is left of it, but never less than the move needs
                    here = self.position()
                    target = Pose(*(inside.get(a, here.value(a)) for a in AXES))
                    needed = float(self.move_deadline(target, here))
                    left = max(timeout - (time.monotonic() - started), needed)
                self.move_to(**inside, timeout=left)
        return self.position()

    def move_to(
        self,
        pan: float | None = None,
        tilt: float | None = None,
        zoom: float | None = None,
        *,
        clamp: bool = False,
        wait: bool = True,
        timeout: float | None = None,
    ) -> MoveResult:
        """Move to an absolute pose (degrees, degrees, zoom units); None keeps an axis where it is.

        Blocks until idle (or `timeout` s, `MountTimeout`) unless wait=False; then call `wait_idle`
        with the result's `deadline`. timeout None: the move's `move_deadline`.
        """
        with self._lock:
            self.end_continuous()  # a move replaces a continuous one, from where that one stopped
            target, moving, start = self._target_of(pan, tilt, zoom, relative=False)
            return self._execute(target, moving, clamp=clamp, wait=wait, timeout=timeout, start=start)

    def move_by(
        self,
        pan: float = 0.0,
        tilt: float = 0.0,
        zoom: float = 0.0,
        *,
        clamp: bool = False,
        wait: bool = True,
        timeout: float | None = None,
    ) -> MoveResult:
        """Move relative to the current position (degrees, degrees, zoom units); zero axes stay.

        The target (current + delta) is checked against the soft limits before anything is sent.
        """
        with self._lock:
            self.end_continuous()  # the step counts from where a continuous move stopped
            target, moving, start = self._target_of(pan, tilt, zoom, relative=True)
            return self._execute(target, moving, clamp=clamp, wait=wait, timeout=timeout, start=start)

    def planned_move(self, pan: float | None, tilt: float | None, zoom: float | None, *, relative: bool,
                     clamp: bool = False) -> tuple[Pose, Deadline]:
        """What `move_by` (relative) or `move_to` would do, sending nothing: the target after the soft-limit
        check (LimitError as they raise it) and the move's deadline from the current pose."""
        with self._lock:
            target, moving, start = self._target_of(pan, tilt, zoom, relative=relative)
            checked = self.check_target(target, moving=moving, clamp=clamp).target
            return checked, self.move_deadline(checked, start if start is not None else self.position())

    def _target_of(self, pan: float | None, tilt: float | None, zoom: float | None, *, relative: bool
                   ) -> tuple[Pose, list[str], Pose | None]:
        """(target, moving axes, start pose or None when every axis is given absolutely)."""
        values = {"pan": pan, "tilt": tilt, "zoom": zoom}
        if relative:
            deltas = {a: float(v or 0.0) for a, v in values.items()}
            for axis, d in deltas.items():
                if not math.isfinite(d):
                    raise MountConfigError(f"{axis} step must be a finite number, got {d}")
            current = self.position()
            target = Pose(*(current.value(a) + deltas[a] for a in AXES))
            return target, [a for a in AXES if deltas[a] != 0.0], current
        moving = [a for a in AXES if values[a] is not None]
        current = self.position() if len(moving) < len(AXES) else None
        target = Pose(*(float(v) if v is not None else current.value(a) for a, v in values.items()))
        return target, moving, current

    def _execute(
        self, target: Pose, moving: list[str], *, clamp: bool, wait: bool, timeout: float | None,
        start: Pose | None = None,
    ) -> MoveResult:
        checked = self.check_target(target, moving=moving, clamp=clamp)
        if not moving:
            return MoveResult(target=checked.target, pose=self.position() if wait else None)
        deadline = self.move_deadline(checked.target, start) if timeout is None else timeout
        self._move_to_checked(checked.target, moving)
        pose = self.wait_idle(deadline) if wait else None
        return MoveResult(target=checked.target, clamped=checked.clamped, pose=pose, deadline=deadline)

    # ---- continuous moves and presets (every backend: they are built on the moves above) -----------
    def continuous(self, pan: float = 0.0, tilt: float = 0.0, zoom: float = 0.0, *,
                   timeout_s: float = DEFAULT_DEADMAN_S) -> MoveResult:
        """Move at velocities given as fractions of each axis's top speed, in [-1, 1] (sign: direction in
        mount coordinates; 0: that axis stays). The motion heads for the soft limit on each moving axis
        and stops there at the latest, or when `timeout_s` passes without another `continuous` call (the
        dead-man), or at `stop()`, `end_continuous()` or any other move. Returns at once; the result's
        target is the limit pose the motion heads for."""
        velocities = check_velocities(pan, tilt, zoom, timeout_s)
        moving = [a for a in AXES if velocities[a] != 0.0]
        with self._lock:
            if not moving:
                self.end_continuous()
                return MoveResult(target=self.position())
            if self.continuous_active and velocities != getattr(self, "_continuous_velocities", None):
                self.end_continuous()  # a new velocity: a queued move towards the old limit must not run on
            self._continuous_velocities = velocities
            here = self.position()
            ends = {a: (self._limits.axis(a).max if velocities[a] > 0 else self._limits.axis(a).min)
                    for a in moving}
            target = Pose(*(ends.get(a, here.value(a)) for a in AXES))
            checked = self.check_target(target, moving=moving)
            self._continuous_checked(checked.target, moving, {a: abs(velocities[a]) for a in moving})
            self._deadman.arm(float(timeout_s), self._deadman_expired)
            return MoveResult(target=checked.target)

    @property
    def continuous_active(self) -> bool:
        """Whether a continuous move is running (armed and not yet ended)."""
        return self._deadman.active

    def end_continuous(self) -> bool:
        """End a running continuous move (stop, wait until idle); False when none was running."""
        if not self._deadman.disarm():
            return False
        self.stop()
        self.wait_idle(self.move_deadline(self.position()))
        return True

    def cancel_continuous(self) -> bool:
        """Forget a running continuous move's dead-man without stopping (the caller stops the mount
        itself, e.g. `/v1/stop` from another thread); False when none was running."""
        return self._deadman.disarm()

    def _deadman_expired(self) -> None:
        self.stop()  # from the timer's thread: stop() is documented safe from any thread

    def _continuous_checked(self, target: Pose, moving: list[str], speeds: Mapping[str, float]) -> None:
        """Start motion towards an already checked target at `speeds` (fractions of each axis's top speed).
        This default moves at the backend's normal speed; backends with speed control override it."""
        self._move_to_checked(target, moving)

    # ---- how long motion takes (the deadlines of every wait) -------------------------------------
    def motion_estimate(self, target: Pose, start: Pose | None = None) -> MotionEstimate | None:
        """How long a move from `start` (None: the current pose) to `target` takes by the firmware's
        rates and accelerations. None when this backend cannot tell; backends override it."""
        return None

    def homing_estimate(self, axes: Iterable[str] | None = None) -> MotionEstimate | None:
        """The longest `home(axes)` (all when None) takes by the firmware's settings: the cycle
        with a full search for each switch, then the move to `home_pose`. None when unknown."""
        return None

    def move_deadline(self, target: Pose, start: Pose | None = None) -> Deadline:
        """The deadline for a move's wait: `motion_estimate` with its margin (see `Deadline`)."""
        return Deadline(self.motion_estimate(target, start))

    def homing_deadline(self, axes: Iterable[str] | None = None) -> Deadline:
        """The deadline for `home(axes)`: `homing_estimate` with its margin."""
        return Deadline(self.homing_estimate(axes))

    def check_link(self, timeout_s: float = 0.5) -> str | None:
        """Is the link to the firmware alive? None when it is, else why not (one sentence naming the
        port). Called by `firmware_bridge.watchdog.LinkWatchdog` a few times a second from its own
        thread, so it must be cheap, never move anything, and never wait much beyond `timeout_s`.
        This base version asks `status()`; backends with a cheaper probe override it."""
        status = self.status()
        if status.state is MountState.DISCONNECTED:
            return f"lost the link to {self.port}: {status.alarm or status.detail or 'disconnected'}"
        return None

    def hold(self) -> None:
        """Pause motion (decelerate, keep the queued move); `resume()` continues it. Optional."""
        raise MountError(f"{type(self).__name__} on {self.port} has no feed hold: use stop()", port=self.port)

    def resume(self) -> None:
        """Continue after `hold()`. Optional."""
        raise MountError(f"{type(self).__name__} on {self.port} has no feed hold to resume", port=self.port)

    def probe_travel_end(
        self,
        axis: str,
        direction: int,
        *,
        approach_feed: float = 60.0,
        timeout: float = 120.0,
        slow_zone: float = 5.0,
    ) -> float:
        """Find where the limit switch at one end of an axis really is; return that mount coordinate.

        Opt-in calibration only (`eyevla-edge calibrate --probe-switches`): this is the one command
        that deliberately goes past the soft limits, up to the end of the firmware's travel.
        direction: -1 for the min end, +1 for the max end (mount coordinates). The axis must be
        homed. A backend moves at its normal speed to `slow_zone` inside the firmware's travel end,
        then approaches at `approach_feed` (units per minute) until the switch trips, records where,
        recovers from the switch alarm and homes again. Raises MountError when no switch trips
        before the travel end, MountTimeout after `timeout` s (motion stopped). Optional: this base
        version says the backend cannot probe.
        """
        raise MountError(
            f"{type(self).__name__} on {self.port} cannot probe the limit switches yet: calibrate "
            f"without --probe-switches (the travel then comes from the firmware's settings)",
            port=self.port,
        )

    # ---- what a backend implements -------------------------------------------------------------
    @abc.abstractmethod
    def _home_axes(self, axes: list[str], timeout: float) -> None:
        """Home these axes (blocking) and set self._homed for them; raise HomingError on failure."""

    @abc.abstractmethod
    def _move_to_checked(self, target: Pose, moving: list[str]) -> None:
        """Send a move to an already checked absolute target; do not wait for it to finish."""

    @abc.abstractmethod
    def wait_idle(self, timeout: float = 30.0) -> Pose:
        """Block until the mount is idle; return the final pose. Raises MountTimeout,
        FirmwareAlarm (alarm while waiting) or ConnectionLost."""

    @abc.abstractmethod
    def position(self) -> Pose:
        """The current pose, freshly read from the firmware (never a stale cached value)."""

    @abc.abstractmethod
    def status(self) -> MountStatus:
        """A fresh status snapshot; on a lost link, state DISCONNECTED and pose None (no raise)."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Decelerate to a stop now and drop any queued motion; position stays known."""

    @abc.abstractmethod
    def close(self) -> None:
        """Stop motion (if the link is up) and release the port. Safe to call twice."""

    def __enter__(self) -> Mount:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
