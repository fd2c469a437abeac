"""Finding serial ports: what is plugged in, with stable `/dev/serial/by-id/...` names.

Used by `eyevla-edge find-port`. Opening a port by URL is `open_mount(url)` (see connect.py).
"""

from __future__ import annotations

import glob
import os
from dataclasses import dataclass


@dataclass(frozen=True)
class PortInfo:
    """One serial port: the device node, a stable path to it (by-id link when there is one),
    the USB description and serial number (empty when unknown)."""

    device: str
    stable_path: str
    description: str
    serial_number: str
    hwid: str


def _by_id_links() -> dict[str, str]:
    """realpath of a device -> its /dev/serial/by-id link (stable across reboots and re-plugging)."""
    links: dict[str, str] = {}
    for link in sorted(glob.glob("/dev/serial/by-id/*")):
        links.setdefault(os.path.realpath(link), link)
    return links


def list_ports() -> list[PortInfo]:
    """Every serial port pyserial can see, sorted by device."""
    from serial.tools import list_ports as lp

    by_id = _by_id_links()
    out = []
    for p in sorted(lp.comports(), key=lambda p: p.device):
        out.append(
            PortInfo(
                device=p.device,
                stable_path=by_id.get(os.path.realpath(p.device), p.device),
                description=p.description if p.description and p.description != "n/a" else "",
                serial_number=p.serial_number or "",
                hwid=p.hwid if p.hwid and p.hwid != "n/a" else "",
            )
        )
    return out


def describe_ports(ports: list[PortInfo]) -> str:
    """A table: device, description, serial number, stable path."""
    rows = [("device", "description", "serial", "stable path")]
    rows += [(p.device, p.description or "-", p.serial_number or "-", p.stable_path) for p in ports]
    widths = [max(len(r[i]) for r in rows) for i in range(3)]
    return "\n".join(
        "  ".join(cell.ljust(widths[i]) if i < 3 else cell for i, cell in enumerate(r)).rstrip() for r in rows
    )
