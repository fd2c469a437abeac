"""Simulated firmware for CI and the demo: a Grbl 1.1 board on a pty, and Modbus drives behind pymodbus.

Modules: `grbl_sim` (`GrblSimulator` on a pty) and `grbl_query` (`simulator_from_query` for
`sim://`), with its `grbl_model` (constants, `Faults`), `grbl_gcode` (the line interpreter) and
`grbl_motion` (motion, switches, homing); `modbus_drive` (one simulated drive, `DriveSim`) and `modbus_server`
(`DriveSimulator`: three drives behind a pymodbus server, RTU on a pty or TCP).
Simulators import protocol modules (`grbl.protocol`, `modbus.profile`), never a backend.
"""

from firmware_bridge.mock.grbl_model import AXES, BANNER, FAST_SETTINGS, VERSION, Faults
from firmware_bridge.mock.grbl_query import simulator_from_query
from firmware_bridge.mock.grbl_sim import GrblSimulator
from firmware_bridge.mock.modbus_drive import (
    FOLLOWING_ALARM,
    HOMING_ALARM,
    LIMIT_ALARM,
    DriveSim,
    plan_motion,
)
from firmware_bridge.mock.modbus_server import DriveSimulator

__all__ = [
    "AXES",
    "BANNER",
    "FAST_SETTINGS",
    "FOLLOWING_ALARM",
    "HOMING_ALARM",
    "LIMIT_ALARM",
    "VERSION",
    "DriveSim",
    "DriveSimulator",
    "Faults",
    "GrblSimulator",
    "plan_motion",
    "simulator_from_query",
]
