"""What every calibration stage shares: the settings, the results, the run context and the retry rule.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from edge.calibration.measure import (
    FeaturelessScene,
    MeasurementError,
    image_difference,
)
from firmware_bridge import Mount, SoftLimits

STAGES: tuple[str, ...] = ("mount", "fov", "zoom", "backlash", "check")

Grab = Callable[[], np.ndarray]
"""Returns a fresh BGR frame taken after the mount has settled."""

Progress = Callable[[str], None]


class CalibrationError(RuntimeError):
    """A calibration stage failed; the message names the stage, the figure and the fix."""


@dataclass(frozen=True)
class Settings:
    """What the stages do. Angles in degrees, zoom in zoom units, residual limits in pixels."""

    margin_deg: float = 1.0  # soft limits sit this far inside the usable pan/tilt travel
    zoom_margin_units: float = 2.0  # and zoom this far inside its travel (the end switches)
    sweep_step_deg: float = 1.0  # angular-scale sweep: positions k·step, k = -n..n
    sweep_steps: int = 3
    preload_deg: float = 2.0  # approach distance that takes up the backlash before a sweep
    zoom_first_step_units: float = 30.0
    zoom_step_scale: float = 1.35  # aim for this scale change per zoom step
    zoom_min_step_units: float = 4.0  # weak matches halve the zoom step down to this floor
    zoom_max_units: float | None = None  # default: the zoom soft limit
    backlash_approach_deg: float = 3.0
    backlash_repeats: int = 2
    max_sweep_residual_px: float = 0.6
    max_zoom_residual_px: float = 1.0
    max_check_error_frac: float = 0.03  # of the frame width
    min_change: float = 0.004  # mean grey change below which "the image did not change"
    retries: int = 2
    move_timeout_s: float | None = None  # per move/homing; None: derived from the firmware's settings
    settle_s: float = 0.0  # the floor: always wait this long after a move before the first frame
    settle_max_s: float = 2.0  # the ceiling: after a move, grab frames until the picture settles, this long
    settle_poll_s: float = 0.05  # between the frames compared while settling
    probe_switches: bool = False  # opt-in: measure each pan/tilt far end at its limit switch
    probe_feed_deg_min: float = 60.0  # the slow approach to a switch, degrees per minute
    probe_slow_zone_deg: float = 5.0  # the fast move stops this far inside the firmware's travel end
    probe_timeout_s: float = 180.0  # per axis, the fast move, the approach and the re-homing

    def __post_init__(self) -> None:
        for name in (
            "sweep_step_deg",
            "preload_deg",
            "zoom_first_step_units",
            "zoom_min_step_units",
            "backlash_approach_deg",
            "max_sweep_residual_px",
            "max_zoom_residual_px",
            "max_check_error_frac",
            "move_timeout_s",
            "probe_feed_deg_min",
            "probe_slow_zone_deg",
            "probe_timeout_s",
            "settle_max_s",
            "settle_poll_s",
        ):
            value = getattr(self, name)
            if value is None and name == "move_timeout_s":
                continue
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"calibration setting {name} = {value!r} must be a positive number")
        for name in ("margin_deg", "zoom_margin_units", "min_change", "settle_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"calibration setting {name} = {value!r} must be a number >= 0")
        if self.sweep_steps < 1 or self.backlash_repeats < 1 or self.retries < 0:
            raise ValueError(
                f"sweep_steps ({self.sweep_steps}) and backlash_repeats ({self.backlash_repeats}) must be "
                f">= 1 and retries ({self.retries}) >= 0"
            )
        if self.zoom_step_scale <= 1.0:
            raise ValueError(f"zoom_step_scale = {self.zoom_step_scale} must be above 1 (a zoom-in per step)")
        if self.zoom_max_units is not None and not self.zoom_max_units > 0:
            raise ValueError(f"zoom_max_units = {self.zoom_max_units} must be > 0 zoom units")


# ---------------------------------------------------------------------------------- results
@dataclass(frozen=True)
class MountResult:
    firmware: dict[str, str]
    travel: SoftLimits
    soft_limits: SoftLimits
    start_pose: tuple[float, float]  # (pan_deg, tilt_deg) where the optical measurements happen


@dataclass(frozen=True)
class AngularScale:
    focal_x_px: float
    focal_y_px: float
    hfov_deg: float
    vfov_deg: float
    residual_x_px: float
    residual_y_px: float
    samples: int
    sweep_samples: tuple[dict[str, Any], ...] = ()  # per sweep position: axis, offset, shift, residual
    focal_x_sigma_px: float = 0.0  # standard errors of the focal lengths (the sweep line fits' slopes)
    focal_y_sigma_px: float = 0.0


@dataclass(frozen=True)
class ZoomCurve:
    table: tuple[tuple[float, float], ...]  # (zoom_units, magnification), monotone, from (0, 1)
    samples: tuple[dict[str, float], ...]
    optical_centre_px: tuple[float, float]  # (u, v) in frame pixels
    centre_residual_px: float
    step_residual_px: float  # worst RMS reprojection error of a zoom step
    magnification_at_start: float = 1.0  # m at the lowest reachable zoom (where the FOV is measured)
    magnification_rel_sigma: float = 0.0  # relative standard error of m at the last step (chained)
    centre_sigma_px: float = 0.0  # standard error of the optical centre (weighted spread / sqrt(n))
    measured_to_units: float = 0.0  # the last zoom position actually measured
    extended_to_units: float = 0.0  # where the table ends (> measured_to_units when extended)
    extension: str = ""  # how the table was extended past the measured end ("" when it was not)
    steps_units: tuple[float, ...] = ()  # the zoom steps taken, in order
    halvings: int = 0  # how often a weak match halved the step
    extension_sigma: float = 0.0  # standard error the extrapolation adds at the table's end (x)


@dataclass(frozen=True)
class Backlash:
    pan_deg: float
    tilt_deg: float
    residual_deg: float  # largest spread between repeats
    sigma_deg: float = 0.0  # standard error of the mean of the repeats (the larger axis's)


@dataclass(frozen=True)
class CentringCheck:
    error_px: float
    limit_px: float
    feature_px: tuple[float, float]


@dataclass(frozen=True)
class Settle:
    """How one frame after a move was taken: the time from the move to the settled frame, whether the
    picture settled (two consecutive frames within the noise floor, the picture changed from before
    the move) before the ceiling, and the frames grabbed."""

    seconds: float
    settled: bool
    changed: bool
    frames: int


@dataclass
class Context:
    """What the stages share: the mount, the grabber, the settings and how to report progress.

    `frame()` waits for the picture to settle after a move instead of for a fixed time: it grabs frames
    until two consecutive ones differ by no more than the camera's noise floor (measured on the first
    frames, with the mount still) AND the picture differs from the one before the move (waited for up
    to half of `settle_max_s`: a lagging camera), or until `settle_max_s`; `settle_s` is only a floor.
    Each wait is kept in `settles`.
    """

    mount: Mount
    grab: Grab
    settings: Settings = field(default_factory=Settings)
    progress: Progress = lambda _msg: None
    frame_size: tuple[int, int] | None = None  # (width, height), set by the first frame
    noise_floor: float | None = None  # mean grey change between two frames of a still mount (0..1)
    settles: list[Settle] = field(default_factory=list)
    clock: Callable[[], float] = time.monotonic
    sleep: Callable[[float], None] = time.sleep
    _last: tuple[Any, np.ndarray] | None = None  # (pose, frame) of the last frame taken

    def frame(self) -> np.ndarray:
        """A frame of the picture as it stands after the last move (see the class)."""
        s = self.settings
        t0 = self.clock()
        pose = self._pose()
        if s.settle_s > 0:
            self.sleep(s.settle_s)
        img = self._grab_checked()
        if self.noise_floor is None:
            self.noise_floor = self._measure_noise(img)
        moved = self._last is not None and pose != self._last[0]
        if moved:
            before = self._last[1]
            limit = self.settle_threshold()
            frames, settled, changed = 1, False, False
            while True:
                changed = changed or image_difference(before, img) > limit
                if self.clock() - t0 >= s.settle_max_s:
                    break
                self.sleep(s.settle_poll_s)
                nxt = self._grab_checked()
                frames += 1
                still = image_difference(img, nxt) <= limit
                img = nxt
                changed = changed or image_difference(before, img) > limit
                # A still picture that never changed from before the move is waited on for half the
                # ceiling (a camera that lags the mount); then it counts as settled, unchanged.
                if still and (changed or self.clock() - t0 >= s.settle_max_s / 2):
                    settled = True
                    break
            self.settles.append(Settle(self.clock() - t0, settled, changed, frames))
        self._last = (pose, img)
        return img

    def settle_threshold(self) -> float:
        """The change two frames of a still picture stay within: twice the measured noise floor."""
        return max(2.0 * (self.noise_floor or 0.0), 1e-4)

    def last_settle(self) -> Settle | None:
        return self.settles[-1] if self.settles else None

    def timing_hint(self) -> str:
        """What to say before blaming a motor when the picture did not change: the camera may lag."""
        last = self.last_settle()
        waited = f"{last.seconds:.2f} s" if last else f"{self.settings.settle_max_s:g} s"
        floor = max(self.settings.settle_s, 0.3) + 0.2
        return (f"the picture did not change within {waited} of the move: the camera may lag the mount "
                f"(try --settle {floor:.1f}); if it still does not, ")

    def _pose(self) -> Any:
        try:
            return self.mount.position()
        except Exception:  # a mount that cannot say: every frame counts as after a move
            return object()

    def _measure_noise(self, first: np.ndarray) -> float:
        """The noise floor: the smallest change among a few consecutive frames of the still mount (the
        smallest, so a frame still arriving from before is not taken for noise)."""
        frames = [first]
        for _ in range(3):
            self.sleep(self.settings.settle_poll_s)
            frames.append(self._grab_checked())
        return min(image_difference(a, b) for a, b in itertools.pairwise(frames))

    def _grab_checked(self) -> np.ndarray:
        img = self.grab()
        if not isinstance(img, np.ndarray) or img.ndim not in (2, 3) or img.size == 0:
            raise CalibrationError(f"the camera returned no image ({type(img).__name__}): check --camera")
        size = (img.shape[1], img.shape[0])
        if self.frame_size is None:
            self.frame_size = size
        elif size != self.frame_size:
            raise CalibrationError(f"the camera changed frame size from {self.frame_size} to {size} mid-run")
        return img

    def settle_report(self) -> str:
        """One line: how long the picture took to settle after the moves (measured), floor and ceiling."""
        if not self.settles:
            return "settle: no frame after a move"
        times = sorted(x.seconds for x in self.settles)
        late = sum(not x.settled for x in self.settles)
        ceiling = self.settings.settle_max_s
        tail = f"; {late} of {len(times)} did not settle within the ceiling ({ceiling:g} s)" if late else ""
        return (f"settle: the picture settled {times[len(times) // 2]:.2f} s after a move (median of "
                f"{len(times)}, longest {times[-1]:.2f} s; floor --settle {self.settings.settle_s:g} s, "
                f"noise floor {self.noise_floor or 0.0:.4f}){tail}")

    def move_to(self, pan: float | None = None, tilt: float | None = None, zoom: float | None = None) -> None:
        self.mount.move_to(pan, tilt, zoom, timeout=self.settings.move_timeout_s)


def retrying(what: str, attempts: int, progress: Progress, fn: Callable[[], Any]) -> Any:
    """Run a measurement up to `attempts` times while it fails on a residual (MeasurementError)."""
    for attempt in range(1, attempts + 1):
        try:
            return fn()
        except FeaturelessScene as exc:
            raise CalibrationError(f"{what}: {exc}") from None
        except MeasurementError as exc:
            if attempt == attempts:
                raise CalibrationError(f"{what} failed after {attempts} attempts: {exc}") from None
            progress(f"  {what}: {exc}; retrying ({attempt + 1}/{attempts})")
    raise AssertionError("unreachable")
