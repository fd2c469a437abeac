"""Mount units (pan/tilt degrees, zoom units) <-> an ONVIF camera's absolute position spaces.

Linear per axis: `mount = (camera - centre) * per_unit`, with pan and tilt in degrees per camera unit
and zoom in zoom units per camera unit (zoom: `mount = (camera - min) * per_unit`, so the widest zoom
is 0 zoom units). Until calibrated the default stretches the camera's generic space over the default
soft limits (pan ±170°, tilt ±45°, zoom 0..900 units); a degree space (its URI says Degrees) is taken
as it is, 1° a unit around 0. A calibration file's `units` object replaces the default
(`OnvifUnits.from_dict`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

from firmware_bridge.errors import MountConfigError
from firmware_bridge.mount import DEFAULT_AXIS_LIMITS, AxisLimits, Pose, SoftLimits
from firmware_bridge.onvif.link import Range, Spaces

KEYS = (
    "pan_deg_per_unit",
    "pan_centre",
    "tilt_deg_per_unit",
    "tilt_centre",
    "zoom_units_per_unit",
    "zoom_min",
)


@dataclass(frozen=True)
class OnvifUnits:
    """The linear map of each axis (see the module docstring); `source` says where it came from."""

    pan_deg_per_unit: float
    pan_centre: float
    tilt_deg_per_unit: float
    tilt_centre: float
    zoom_units_per_unit: float
    zoom_min: float
    source: str = "default"

    @classmethod
    def default(cls, spaces: Spaces) -> OnvifUnits:
        """The uncalibrated map: a degree space as it is (1 degree a unit, centred on 0); a generic space
        stretched over the default soft limits, centred on its middle."""
        zoom = spaces.zoom or Range(0.0, 1.0)
        zoom_map = (DEFAULT_AXIS_LIMITS["zoom"].max / (zoom.max - zoom.min), zoom.min)
        if "degrees" in spaces.pan_tilt_uri.lower():
            return cls(1.0, 0.0, 1.0, 0.0, *zoom_map)

        def per_unit(space: Range, axis: str) -> float:
            return DEFAULT_AXIS_LIMITS[axis].max / ((space.max - space.min) / 2)

        pan, tilt = spaces.pan, spaces.tilt
        return cls(per_unit(pan, "pan"), (pan.min + pan.max) / 2, per_unit(tilt, "tilt"),
                   (tilt.min + tilt.max) / 2, *zoom_map)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "calibration") -> OnvifUnits:
        """Read `to_dict()` output (a calibration file's `units`); errors name the key."""
        if not isinstance(data, Mapping):
            raise MountConfigError(f"{source}: units must be an object with {', '.join(KEYS)}")
        values = {}
        for key in KEYS:
            value = data.get(key)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise MountConfigError(f"{source}: units.{key} must be a finite number, got {value!r}")
            values[key] = float(value)
        for key in ("pan_deg_per_unit", "tilt_deg_per_unit", "zoom_units_per_unit"):
            if values[key] == 0:
                raise MountConfigError(f"{source}: units.{key} must not be 0")
        return cls(**values, source=source)

    def to_dict(self) -> dict[str, float]:
        out = asdict(self)
        out.pop("source")
        return out

    # ---- conversions ---------------------------------------------------------------------------
    def to_camera(self, pose: Pose) -> tuple[float, float, float]:
        """(x, y, zoom) in the camera's absolute spaces for a pose in mount units."""
        return (
            self.pan_centre + pose.pan_deg / self.pan_deg_per_unit,
            self.tilt_centre + pose.tilt_deg / self.tilt_deg_per_unit,
            self.zoom_min + pose.zoom_units / self.zoom_units_per_unit,
        )

    def to_pose(self, x: float, y: float, zoom: float | None) -> Pose:
        """The pose in mount units of a camera position (zoom None: a camera without zoom, 0 units)."""
        return Pose(
            (x - self.pan_centre) * self.pan_deg_per_unit,
            (y - self.tilt_centre) * self.tilt_deg_per_unit,
            0.0 if zoom is None else (zoom - self.zoom_min) * self.zoom_units_per_unit,
        )

    def device_limits(self, spaces: Spaces) -> SoftLimits:
        """The camera's whole space in mount units: no soft limit may reach past it."""
        lo = self.to_pose(spaces.pan.min, spaces.tilt.min, spaces.zoom.min if spaces.zoom else None)
        hi = self.to_pose(spaces.pan.max, spaces.tilt.max, spaces.zoom.max if spaces.zoom else None)
        zoom = AxisLimits(*sorted((lo.zoom_units, hi.zoom_units))) if spaces.zoom else AxisLimits(0.0, 1e-6)
        return SoftLimits(
            AxisLimits(*sorted((lo.pan_deg, hi.pan_deg))),
            AxisLimits(*sorted((lo.tilt_deg, hi.tilt_deg))),
            zoom,
        )


def inside(limits: SoftLimits, device: SoftLimits) -> tuple[SoftLimits, tuple[str, ...]]:
    """`limits` narrowed to `device` on each axis, and one note per axis that was narrowed."""
    axes, notes = {}, []
    for axis in ("pan", "tilt", "zoom"):
        want, can = limits.axis(axis), device.axis(axis)
        lo, hi = max(want.min, can.min), min(want.max, can.max)
        if lo >= hi:  # the soft limits miss the camera's space altogether: the camera's space wins
            lo, hi = can.min, can.max
        if (lo, hi) != (want.min, want.max):
            notes.append(
                f"{axis} soft limits [{want.min:g}, {want.max:g}] narrowed to the camera's space "
                f"[{lo:g}, {hi:g}]"
            )
        axes[axis] = AxisLimits(lo, hi)
    return SoftLimits(**axes), tuple(notes)
