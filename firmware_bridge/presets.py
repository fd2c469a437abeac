"""Named poses kept in the state directory, one JSON file for every mount, surviving restarts.

    {"format": "eyevla-presets", "version": 1,
     "mounts": {"/dev/ttyUSB0": {"door": {"pan_deg": 12.0, "tilt_deg": -3.0, "zoom_units": 200.0}}}}

Keyed by the mount's port (its URL without secrets), so two rigs on one machine keep their own. Writes
are atomic (`grbl.state_file.write_json`): a power cut leaves the old file or the new one.
"""

from __future__ import annotations

import json
import os
import re
import threading
from pathlib import Path
from typing import Any

from firmware_bridge.errors import MountConfigError
from firmware_bridge.grbl.state_file import default_state_dir, write_json
from firmware_bridge.mount import Mount, MoveResult, Pose

FILE_NAME = "presets.json"
FORMAT = "eyevla-presets"
VERSION = 1
NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def check_name(name: Any) -> str:
    """A preset name: 1-64 of letters, digits, `_.-`, starting with a letter or digit (it goes in URLs)."""
    if not isinstance(name, str) or not NAME_PATTERN.match(name):
        raise MountConfigError(
            f"preset name {name!r} is not allowed: use 1-64 letters, digits, '_', '.' or "
            f"'-', starting with a letter or digit (e.g. door-1)"
        )
    return name


class PresetStore:
    """The presets file for one mount (`port`), in `state_dir` (default: $STATE_DIRECTORY or
    ~/.local/share/eyevla-edge)."""

    def __init__(self, port: str, state_dir: str | os.PathLike[str] | None = None) -> None:
        self.port = port
        self.path = Path(state_dir if state_dir is not None else default_state_dir()) / FILE_NAME
        self._lock = threading.Lock()

    def all(self) -> dict[str, Pose]:
        """Every preset of this mount, by name."""
        with self._lock:
            return {name: Pose.from_dict(p) for name, p in self._read().get(self.port, {}).items()}

    def get(self, name: str) -> Pose:
        found = self.all().get(check_name(name))
        if found is None:
            raise KeyError(name)
        return found

    def save(self, name: str, pose: Pose) -> None:
        check_name(name)
        with self._lock:
            mounts = self._read()
            mounts.setdefault(self.port, {})[name] = pose.to_dict()
            self._write(mounts)

    def delete(self, name: str) -> bool:
        """Remove one; False when there was none of that name."""
        check_name(name)
        with self._lock:
            mounts = self._read()
            if name not in mounts.get(self.port, {}):
                return False
            del mounts[self.port][name]
            self._write(mounts)
            return True

    def _read(self) -> dict[str, dict[str, Any]]:
        try:
            data = json.loads(self.path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            return {}
        except (OSError, ValueError) as exc:
            raise MountConfigError(
                f"presets file {self.path} cannot be read ({exc}): fix or remove it"
            ) from None
        if (
            not isinstance(data, dict)
            or data.get("format") != FORMAT
            or not isinstance(data.get("mounts"), dict)
        ):
            raise MountConfigError(f"presets file {self.path} is not an {FORMAT} file: fix or remove it")
        try:
            for poses in data["mounts"].values():
                for pose in poses.values():
                    Pose.from_dict(pose)
        except (AttributeError, KeyError, TypeError, ValueError):
            raise MountConfigError(
                f"presets file {self.path} holds a pose without pan_deg, tilt_deg and "
                f"zoom_units numbers: fix or remove it"
            ) from None
        return data["mounts"]

    def _write(self, mounts: dict[str, Any]) -> None:
        try:
            write_json(self.path, {"format": FORMAT, "version": VERSION, "mounts": mounts})
        except OSError as exc:
            raise MountConfigError(
                f"presets file {self.path} cannot be written ({exc}): check the state directory's permissions"
            ) from None


def store_of(mount: Mount) -> PresetStore:
    """The `PresetStore` of a mount (kept on it; in its `state_dir` when it has one)."""
    store = getattr(mount, "_preset_store", None)
    if store is None:
        store = PresetStore(mount.port, getattr(mount, "state_dir", None))
        mount._preset_store = store  # type: ignore[attr-defined]
    return store


def save_preset(mount: Mount, name: str) -> Pose:
    """Keep the mount's current pose under `name` (replacing one of that name); returns the pose.
    Refused (LimitError) outside the soft limits: a preset is a pose a look may start from."""
    check_name(name)
    pose = mount.position()
    mount.check_target(pose)
    store_of(mount).save(name, pose)
    return pose


def goto_preset(mount: Mount, name: str, *, wait: bool = True, timeout: float | None = None) -> MoveResult:
    """Move to a saved preset, clamped to the soft limits of now (they may have narrowed since it was
    saved; the result says what was clamped). MountConfigError naming the presets when unknown."""
    store = store_of(mount)
    try:
        pose = store.get(check_name(name))
    except KeyError:
        known = ", ".join(sorted(store.all())) or "none saved yet"
        raise MountConfigError(
            f"no preset {name!r} for {mount.port} (presets: {known})", port=mount.port
        ) from None
    return mount.move_to(*pose.as_tuple(), clamp=True, wait=wait, timeout=timeout)
