"""Talk to the mount's stepper firmware: GRBL over serial, Modbus drives, and a mock firmware.

Start with `open_mount(url, bridge="grbl")`; everything a caller needs is re-exported here (the
names `firmware_bridge.mount.__all__` lists: the interface, its value types and the error tree;
the openers of `firmware_bridge.connect`; the port finder of `firmware_bridge.ports`). The
simulators live in `firmware_bridge.mock` and are not imported here.
Never imports `edge` (see ARCHITECTURE.md).
"""

from firmware_bridge import mount as _mount
from firmware_bridge.connect import open_grbl_mount, open_modbus_mount, open_mount
from firmware_bridge.mount import *  # noqa: F403  (the public names, listed once in mount.__all__)
from firmware_bridge.ports import PortInfo, describe_ports, list_ports

__all__ = [
    *_mount.__all__,
    "PortInfo",
    "describe_ports",
    "list_ports",
    "open_grbl_mount",
    "open_modbus_mount",
    "open_mount",
]
