"""The calibration file: what factory calibration measured on one unit, as JSON.

Everything else reads the unit's geometry and limits from here: the runtime's live limits and the
geometry action source (`camera`, a `CameraModel.to_dict()`), the mount (`soft_limits`, a
`SoftLimits.to_dict()`), and the virtual camera in tests.

    {
      "format": "eyevla-calibration", "version": 1,
      "unit_id": "PTZ-0042", "date": "2026-12-13T20:30:00Z",
      "firmware": {"identity": "Grbl 1.1h", "bridge": "grbl", "port": "/dev/ttyUSB0"},
      "camera": {...CameraModel.to_dict()...},
      "soft_limits": {"pan": {"min": -160, "max": 160}, "tilt": {...}, "zoom": {...}},
      "travel": {"pan": {"min": ..., "max": ...}, ...},       # usable travel before the margin
      "backlash": {"pan_deg": 0.3, "tilt_deg": 0.2},
      "measurements": {"hfov_deg": {"value": 58.1, "residual": 0.01, "unit": "deg", "samples": 7,
                                    "uncertainty": 0.02}, ...},   # uncertainty: 1-sigma, optional
      "methods": {"fov": {"method": "...", ...}, "zoom": {"method": "...", "measured_to_units": 310,
                  "extended_to_units": 400, "extension": "...", "steps_units": [...]}, ...},
      "zoom_samples": [{"zoom_units": 2, "magnification": 1.02, "fitted": 1.02, "step_scale": 1.0,
                        "residual_px": 0.0}, ...],
      "sweep_samples": [{"axis": "pan", "offset_deg": -3, "shift_px": -27.1, "residual_px": 0.01}, ...],
      "check": {"centring_error_px": 1.4, "limit_px": 19.2}
    }

Saving is atomic (a temp file in the same directory, fsync, rename) and keeps the previous file as
`<name>.bak`, so an interrupted calibration never leaves a half-written or missing file.
`default_calibration_path()` is `$STATE_DIRECTORY/calibration.json` under systemd, else a per-user
data directory.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

FILE_FORMAT = "eyevla-calibration"
FILE_VERSION = 1
FILE_NAME = "calibration.json"
APP_DIR = "eyevla-edge"


class CalibrationFileError(ValueError):
    """A calibration file is missing, unreadable or malformed; the message names the file and key."""


@dataclass(frozen=True)
class Measurement:
    """One measured value with its fit residual (same unit) and how many samples went into it."""

    value: float
    residual: float
    unit: str
    samples: int = 1
    uncertainty: float | None = None  # the stated 1-sigma uncertainty of `value` (same unit), if known

    def to_dict(self) -> dict[str, Any]:
        out = {"value": self.value, "residual": self.residual, "unit": self.unit, "samples": self.samples}
        if self.uncertainty is not None:
            out["uncertainty"] = self.uncertainty
        return out


@dataclass
class Calibration:
    """A unit's calibration. `camera` and `soft_limits` are kept as the dicts of `CameraModel` and
    `SoftLimits`; use `camera_model()` and `limits()` for the objects."""

    unit_id: str
    camera: dict[str, Any]
    soft_limits: dict[str, Any]
    firmware: dict[str, str] = field(default_factory=dict)
    date: str = field(default_factory=lambda: datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"))
    travel: dict[str, Any] = field(default_factory=dict)
    backlash: dict[str, float] = field(default_factory=dict)
    measurements: dict[str, Measurement] = field(default_factory=dict)
    zoom_samples: list[dict[str, float]] = field(default_factory=list)
    sweep_samples: list[dict[str, Any]] = field(default_factory=list)
    check: dict[str, float] = field(default_factory=dict)
    methods: dict[str, Any] = field(default_factory=dict)  # per stage: how it was measured, and extent
    # An ONVIF camera's map from its normalized spaces to mount units (firmware_bridge.onvif.units); {}
    # for stepper mounts, whose firmware counts in mount units already.
    units: dict[str, float] = field(default_factory=dict)

    def camera_model(self):
        """The lens model as an `edge.geometry.CameraModel`."""
        from edge.geometry import CameraModel

        return CameraModel.from_dict(self.camera)

    def limits(self):
        """The soft limits as a `firmware_bridge.mount.SoftLimits`."""
        from firmware_bridge import SoftLimits

        return SoftLimits.from_dict(self.soft_limits)

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FILE_FORMAT,
            "version": FILE_VERSION,
            "unit_id": self.unit_id,
            "date": self.date,
            "firmware": dict(self.firmware),
            "camera": self.camera,
            "soft_limits": self.soft_limits,
            "travel": self.travel,
            "backlash": dict(self.backlash),
            "measurements": {k: m.to_dict() for k, m in self.measurements.items()},
            "zoom_samples": list(self.zoom_samples),
            "sweep_samples": list(self.sweep_samples),
            "check": dict(self.check),
            "methods": dict(self.methods),
            **({"units": dict(self.units)} if self.units else {}),
        }

    @classmethod
    def from_dict(cls, data: Any, *, source: str = "calibration") -> Calibration:
        """Validate and read `to_dict()` output; errors name `source` and the offending key."""

        def fail(key: str, why: str) -> CalibrationFileError:
            return CalibrationFileError(
                f"{source}: {key} {why}; re-run `eyevla-edge calibrate` to rewrite it"
            )

        if not isinstance(data, Mapping):
            raise fail("top level", f"must be a JSON object, got {type(data).__name__}")
        if data.get("format") != FILE_FORMAT:
            raise fail("'format'", f"must be {FILE_FORMAT!r}, got {data.get('format')!r}")
        if data.get("version") != FILE_VERSION:
            raise fail(
                "'version'",
                f"must be {FILE_VERSION} (this eyevla-edge's format), got {data.get('version')!r}",
            )
        for key in ("unit_id", "date"):
            if not isinstance(data.get(key), str) or not data[key]:
                raise fail(f"'{key}'", "must be a non-empty string")
        for key in ("camera", "soft_limits"):
            if not isinstance(data.get(key), Mapping):
                raise fail(f"'{key}'", "must be an object")
        for key in ("firmware", "travel", "backlash", "measurements", "check", "methods", "units"):
            if not isinstance(data.get(key, {}), Mapping):
                raise fail(f"'{key}'", "must be an object")
        measurements: dict[str, Measurement] = {}
        for name, m in data.get("measurements", {}).items():
            try:
                sigma = m.get("uncertainty")
                measurements[name] = Measurement(
                    float(m["value"]),
                    float(m["residual"]),
                    str(m["unit"]),
                    int(m.get("samples", 1)),
                    None if sigma is None else float(sigma),
                )
            except (KeyError, TypeError, ValueError):
                raise fail(
                    f"'measurements.{name}'", "must be {value, residual, unit[, samples, uncertainty]}"
                ) from None
        for axis, value in data.get("backlash", {}).items():
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
                raise fail(f"'backlash.{axis}'", f"must be a finite number >= 0, got {value!r}")
        for key in ("zoom_samples", "sweep_samples"):
            rows = data.get(key, [])
            if not isinstance(rows, list) or not all(isinstance(r, Mapping) for r in rows):
                raise fail(f"'{key}'", "must be a list of objects")
        cal = cls(
            unit_id=data["unit_id"],
            date=data["date"],
            firmware={str(k): str(v) for k, v in data.get("firmware", {}).items()},
            camera=dict(data["camera"]),
            soft_limits=dict(data["soft_limits"]),
            travel=dict(data.get("travel", {})),
            backlash={str(k): float(v) for k, v in data.get("backlash", {}).items()},
            measurements=measurements,
            zoom_samples=[dict(r) for r in data.get("zoom_samples", [])],
            sweep_samples=[dict(r) for r in data.get("sweep_samples", [])],
            check=dict(data.get("check", {})),
            methods=dict(data.get("methods", {})),
            units=dict(data.get("units", {})),
        )
        # The nested objects are checked by their own classes, so a bad value fails at load time.
        for key, build in (("soft_limits", cal.limits), ("camera", cal.camera_model)):
            try:
                build()
            except ValueError as exc:
                raise fail(f"'{key}'", f"is invalid: {exc}") from None
        return cal


def default_calibration_path(env: Mapping[str, str] | None = None) -> Path:
    """Where the calibration file lives when no path is given.

    `$STATE_DIRECTORY/calibration.json` when run by systemd with `StateDirectory=` (the first entry
    if it lists several), else the per-user data directory: `$XDG_DATA_HOME/eyevla-edge` or
    `~/.local/share/eyevla-edge` (`~/Library/Application Support/eyevla-edge` on macOS,
    `%LOCALAPPDATA%\\eyevla-edge` on Windows).
    """
    env = os.environ if env is None else env
    state = env.get("STATE_DIRECTORY", "").split(":")[0]
    if state:
        return Path(state) / FILE_NAME
    if sys.platform == "darwin":
        base = Path.home() / "Library" / "Application Support"
    elif os.name == "nt":
        base = Path(env.get("LOCALAPPDATA") or Path.home() / "AppData" / "Local")
    else:
        base = Path(env.get("XDG_DATA_HOME") or Path.home() / ".local" / "share")
    return base / APP_DIR / FILE_NAME


def backup_path(path: str | os.PathLike[str]) -> Path:
    """The backup kept next to a calibration file: `<name>.bak`."""
    p = Path(path)
    return p.with_name(p.name + ".bak")


def load_calibration(path: str | os.PathLike[str] | None = None) -> Calibration:
    """Read and validate a calibration file (default: `default_calibration_path()`)."""
    p = Path(path) if path is not None else default_calibration_path()
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CalibrationFileError(
            f"calibration file {p} does not exist: run `eyevla-edge calibrate` or pass the file's path"
        ) from None
    except OSError as exc:
        raise CalibrationFileError(
            f"calibration file {p} cannot be read ({exc.strerror}): check its permissions"
        ) from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CalibrationFileError(
            f"calibration file {p} is not valid JSON (line {exc.lineno}: {exc.msg}): "
            f"restore {backup_path(p).name} or re-run `eyevla-edge calibrate`"
        ) from None
    return Calibration.from_dict(data, source=f"calibration file {p}")


def save_calibration(calibration: Calibration, path: str | os.PathLike[str] | None = None) -> Path:
    """Write the file atomically and keep the previous one as `<name>.bak`; returns the path.

    The new content goes to a temp file in the same directory, is flushed to disk, and only then
    renamed over the old file, so the old file stays whole until the new one is complete.
    """
    p = Path(path) if path is not None else default_calibration_path()
    # Validate what we are about to write, so a bad calibration never replaces a good one.
    Calibration.from_dict(calibration.to_dict(), source=f"calibration for {p}")
    text = json.dumps(calibration.to_dict(), indent=2, sort_keys=False) + "\n"
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    except OSError as exc:
        raise CalibrationFileError(
            f"cannot write calibration file {p} ({exc.strerror}): pass a writable --out path"
        ) from None
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        if p.exists():
            _atomic_copy(p, backup_path(p))
        os.replace(tmp, p)
    except OSError as exc:
        Path(tmp).unlink(missing_ok=True)
        raise CalibrationFileError(
            f"cannot write calibration file {p} ({exc.strerror}); the previous file is unchanged"
        ) from None
    except BaseException:  # e.g. KeyboardInterrupt: leave no temp file, keep the old file
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(p.parent)
    return p


def _atomic_copy(src: Path, dst: Path) -> None:
    """Copy src to dst through a temp file + rename, so dst is never half-written."""
    fd, tmp = tempfile.mkstemp(prefix=f".{dst.name}.", suffix=".tmp", dir=dst.parent)
    os.close(fd)
    try:
        shutil.copy2(src, tmp)
        os.replace(tmp, dst)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _fsync_dir(directory: Path) -> None:
    if os.name == "nt":  # directories cannot be opened for fsync on Windows
        return
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
