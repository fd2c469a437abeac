"""The optical PTZ of the mock ONVIF camera: where it points, how it moves, and what its lens magnifies.

Unlike a digital PTZ (a crop of a fixed picture), this head turns: a position in ONVIF's generic spaces
(pan and tilt in [-1, 1], zoom in [0, 1]) is an angle and a magnification through a `Geometry` that a
test chooses, so a calibration has something real to measure. The defaults are deliberately not the
bridge's uncalibrated map (±170° / ±45°, zoom linear): pan ±1 is ±175°, tilt ±1 is ±45°, and the
magnification is `1 + 11·z^1.5` (1x to 12x, non-linear).

Moves take time: each axis runs at its top speed times the requested fraction towards its target, so
GetStatus reports MOVING until every axis has arrived, then IDLE. Time is computed from the clock, not
from a thread, so the state is exact whenever it is read.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field


@dataclass(frozen=True)
class Geometry:
    """Camera units -> physical pose: `pan_deg = x · pan_deg_per_unit`, `tilt_deg = y ·
    tilt_deg_per_unit`, `magnification = 1 + (mag_max - 1) · z^zoom_exponent`."""

    pan_deg_per_unit: float = 175.0
    tilt_deg_per_unit: float = 45.0
    mag_max: float = 12.0
    zoom_exponent: float = 1.5

    def magnification(self, z: float) -> float:
        return 1.0 + (self.mag_max - 1.0) * max(0.0, min(1.0, z)) ** self.zoom_exponent

    def zoom_for(self, magnification: float) -> float:
        """The zoom position (0..1) of a magnification (the inverse of `magnification`)."""
        frac = (max(1.0, min(self.mag_max, magnification)) - 1.0) / (self.mag_max - 1.0)
        return frac ** (1.0 / self.zoom_exponent)


@dataclass(frozen=True)
class Speeds:
    """Top speed of each axis in camera units per second (a full pan sweep, -1 to 1, in 2/pan s)."""

    pan: float = 2.0
    tilt: float = 2.0
    zoom: float = 1.5


@dataclass
class _Axis:
    """One axis moving from `start` towards `target` at `rate` units/s since `t0` (until `until`)."""

    position: float
    lo: float
    hi: float
    start: float = 0.0
    target: float = 0.0
    rate: float = 0.0
    t0: float = 0.0
    until: float = math.inf  # a continuous move's timeout: it stops there, wherever it is

    def at(self, now: float) -> float:
        if self.rate <= 0:
            return self.position
        elapsed = max(0.0, min(now, self.until) - self.t0)
        travel = abs(self.target - self.start)
        done = min(travel, elapsed * self.rate)
        return self.start + math.copysign(done, self.target - self.start)

    def moving(self, now: float) -> bool:
        return self.rate > 0 and now < self.until and abs(self.at(now) - self.target) > 1e-12

    def settle(self, now: float) -> None:
        """Fold the motion so far into `position` (and end it once it has arrived or timed out)."""
        self.position = self.at(now)
        if not self.moving(now):
            self.rate, self.until = 0.0, math.inf

    def go(self, target: float, rate: float, now: float, until: float = math.inf) -> None:
        self.settle(now)
        self.start, self.target = self.position, max(self.lo, min(self.hi, target))
        self.rate, self.t0, self.until = max(rate, 0.0), now, until
        if self.rate == 0.0:  # a zero velocity: hold still
            self.target = self.position


@dataclass(frozen=True)
class Preset:
    token: str
    name: str
    position: tuple[float, float, float]


@dataclass
class OpticalPtz:
    """The head's state. Every method takes and returns camera units (the generic spaces)."""

    geometry: Geometry = field(default_factory=Geometry)
    speeds: Speeds = field(default_factory=Speeds)
    clock: Callable[[], float] = time.monotonic
    max_presets: int = 32

    def __post_init__(self) -> None:
        self._lock = threading.Lock()
        self._axes = {"pan": _Axis(0.0, -1.0, 1.0), "tilt": _Axis(0.0, -1.0, 1.0),
                      "zoom": _Axis(0.0, 0.0, 1.0)}
        self._presets: dict[str, Preset] = {}
        self._next_token = 1
        self.moves: list[tuple[str, tuple[float, float, float]]] = []  # (operation, target): for tests

    # ---- reading ---------------------------------------------------------------------------------
    def position(self) -> tuple[float, float, float]:
        now = self.clock()
        with self._lock:
            return tuple(self._axes[a].at(now) for a in ("pan", "tilt", "zoom"))  # type: ignore[return-value]

    def moving(self) -> tuple[bool, bool]:
        """(pan/tilt moving, zoom moving): GetStatus's MoveStatus."""
        now = self.clock()
        with self._lock:
            return (self._axes["pan"].moving(now) or self._axes["tilt"].moving(now),
                    self._axes["zoom"].moving(now))

    def physical_pose(self) -> tuple[float, float, float]:
        """(pan_deg, tilt_deg, magnification) the lens has now: what the picture shows."""
        x, y, z = self.position()
        g = self.geometry
        return x * g.pan_deg_per_unit, y * g.tilt_deg_per_unit, g.magnification(z)

    # ---- moving ----------------------------------------------------------------------------------
    def absolute(self, x: float | None, y: float | None, z: float | None,
                 speed: tuple[float | None, float | None] = (None, None)) -> None:
        """AbsoluteMove: an axis given None stays where it is; speed fractions (pan/tilt, zoom) of the
        top speed (None: the top speed). The pan/tilt speed is shared so both arrive together."""
        now = self.clock()
        with self._lock:
            pan, tilt, zoom = self._axes["pan"], self._axes["tilt"], self._axes["zoom"]
            for axis in (pan, tilt, zoom):
                axis.settle(now)
            pt_frac = 1.0 if speed[0] is None else abs(speed[0])
            z_frac = 1.0 if speed[1] is None else abs(speed[1])
            # pan and tilt move along a straight line in the space: the slower axis sets the time
            dx = 0.0 if x is None else abs(x - pan.position)
            dy = 0.0 if y is None else abs(y - tilt.position)
            t_move = max(dx / self.speeds.pan, dy / self.speeds.tilt) / max(pt_frac, 1e-6)
            if x is not None:
                pan.go(x, dx / t_move if t_move > 0 else 0.0, now)
            if y is not None:
                tilt.go(y, dy / t_move if t_move > 0 else 0.0, now)
            if z is not None:
                zoom.go(z, self.speeds.zoom * z_frac, now)
            self.moves.append(("AbsoluteMove", tuple(a.target for a in (pan, tilt, zoom))))

    def relative(self, dx: float, dy: float, dz: float) -> None:
        """RelativeMove: a translation from where the head is now (clamped to the space)."""
        x, y, z = self.position()
        self.absolute(x + dx, y + dy, z + dz)

    def continuous(self, vx: float, vy: float, vz: float, timeout_s: float | None) -> None:
        """ContinuousMove: velocities in [-1, 1] of the top speed, towards the space's edge, until
        `timeout_s` (None: until Stop)."""
        now = self.clock()
        until = math.inf if timeout_s is None else now + max(timeout_s, 0.0)
        with self._lock:
            for name, v, top in (("pan", vx, self.speeds.pan), ("tilt", vy, self.speeds.tilt),
                                 ("zoom", vz, self.speeds.zoom)):
                axis = self._axes[name]
                edge = axis.hi if v > 0 else axis.lo
                axis.go(edge, abs(max(-1.0, min(1.0, v))) * top, now, until)
            self.moves.append(("ContinuousMove", (vx, vy, vz)))

    def stop(self, pan_tilt: bool = True, zoom: bool = True) -> None:
        now = self.clock()
        with self._lock:
            names = (["pan", "tilt"] if pan_tilt else []) + (["zoom"] if zoom else [])
            for name in names:
                axis = self._axes[name]
                axis.settle(now)
                axis.rate, axis.until = 0.0, math.inf
            self.moves.append(("Stop", self.position_unlocked(now)))

    def position_unlocked(self, now: float) -> tuple[float, float, float]:
        return tuple(self._axes[a].at(now) for a in ("pan", "tilt", "zoom"))  # type: ignore[return-value]

    # ---- presets ---------------------------------------------------------------------------------
    def presets(self) -> list[Preset]:
        with self._lock:
            return list(self._presets.values())

    def set_preset(self, name: str, token: str | None = None) -> str:
        """SetPreset at the current position; a new token unless `token` names one to overwrite.
        KeyError: an unknown token; OverflowError: no room for another preset."""
        position = self.position()
        with self._lock:
            if token:
                if token not in self._presets:
                    raise KeyError(token)
            else:
                if len(self._presets) >= self.max_presets:
                    raise OverflowError(self.max_presets)
                token = f"preset_{self._next_token}"
                self._next_token += 1
            self._presets[token] = Preset(token, name or token, position)
            return token

    def goto_preset(self, token: str) -> None:
        """GotoPreset; KeyError for an unknown token."""
        with self._lock:
            preset = self._presets[token]
        self.absolute(*preset.position)

    def remove_preset(self, token: str) -> None:
        with self._lock:
            del self._presets[token]
