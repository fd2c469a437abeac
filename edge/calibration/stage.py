"""What every calibration stage shares: the settings, the results, the run context and the retry rule.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from edge.calibration.measure import (
    FeaturelessScene,
    MeasurementError,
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
    settle_s: float = 0.0  # wait after each move before grabbing (a real camera's exposure lag)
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


@dataclass
class Context:
    """What the stages share: the mount, the grabber, the settings and how to report progress."""

    mount: Mount
    grab: Grab
    settings: Settings = field(default_factory=Settings)
    progress: Progress = lambda _msg: None
    frame_size: tuple[int, int] | None = None  # (width, height), set by the first frame

    def frame(self) -> np.ndarray:
        if self.settings.settle_s > 0:
            time.sleep(self.settings.settle_s)
        img = self.grab()
        if not isinstance(img, np.ndarray) or img.ndim not in (2, 3) or img.size == 0:
            raise CalibrationError(f"the camera returned no image ({type(img).__name__}): check --camera")
        size = (img.shape[1], img.shape[0])
        if self.frame_size is None:
            self.frame_size = size
        elif size != self.frame_size:
            raise CalibrationError(f"the camera changed frame size from {self.frame_size} to {size} mid-run")
        return img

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
