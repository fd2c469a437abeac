"""The small JSON files the GRBL bridge keeps between processes (homing record, motion journal): where
they live, and reading and writing them so a crash or power loss leaves the old file or the new one."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any


def default_state_dir() -> Path:
    """`$STATE_DIRECTORY` (its first entry) under systemd, else ~/.local/share/eyevla-edge."""
    state = os.environ.get("STATE_DIRECTORY", "").split(":")[0]
    return Path(state) if state else Path.home() / ".local" / "share" / "eyevla-edge"


def read_json(path: Path) -> dict[str, Any]:
    """The file's JSON object; {} when it is missing, unreadable or not an object."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Write `data` to a temporary file beside `path`, fsync it and rename it over `path` (OSError
    when the directory cannot be written)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}-", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(data, f, indent=1)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
