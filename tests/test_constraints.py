"""The device lock (constraints/device.txt) covers what a device installs: the runtime dependencies and
the `record` extra (run --record, run --live, replay), each pinned for every Python it supports."""

from __future__ import annotations

import re
from pathlib import Path

from edge.daemon.config import tomllib  # tomllib, or tomli on Python 3.10

ROOT = Path(__file__).resolve().parents[1]


def _name(requirement: str) -> str:
    return re.split(r"[<>=!~\[; ]", requirement, maxsplit=1)[0].lower().replace("_", "-")


def test_the_lock_pins_the_runtime_and_the_record_extra():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    lock = (ROOT / "constraints" / "device.txt").read_text()
    pinned = {_name(line) for line in lock.splitlines() if "==" in line and not line.startswith("#")}
    wanted = {_name(r) for r in [*project["dependencies"], *project["optional-dependencies"]["record"]]}
    assert wanted <= pinned, f"not in constraints/device.txt: {sorted(wanted - pinned)}"
    assert {"lz4", "zstandard"} <= pinned  # mcap's compressors come with it
    assert "--extra record" in lock.splitlines()[1]  # the remake command keeps them
