"""A simulated set of Modbus stepper drives (one slave per axis) behind a real pymodbus server.

`DriveSimulator(profile, axes).start("rtu")` serves Modbus RTU on a pseudo-terminal (the server and
the client each open a pty with pyserial; a relay thread joins the two pty masters like a cable),
`start("tcp")` serves Modbus TCP on 127.0.0.1 at an ephemeral port. Either returns the URL to open
with `open_mount(url, bridge="modbus")`.

Each `DriveSim` follows the profile's register map (`firmware_bridge.modbus.profile.Reg`): the PR0 block
and its trigger, homing (seek the negative limit switch, set zero there, pull off), quick stop,
alarm reset, MOTION_STATUS bits, ALARM_CODE and the position counter. Motion has a speed and an
acceleration, so moves take real time and the position changes while they run. Limit switches
sit at both ends of travel: running into one stops the drive with an alarm.

Fault injection for tests: `inject_alarm(axis, code, after_s, on_next_move=)`, `trip_limit(axis)`,
`set_stalled(axis)` (the motor stops turning; the closed-loop drive raises a following-error
alarm), `refuse_homing(axis)` (switch never found), `response_delay_s` (replies come late: client
timeouts), `trigger_lag_s` (a drive slow to start after a trigger), `power_cycle(axis)` (homing
lost), `mute` (every drive stays silent, the link itself up: drives rebooting after a reset) and
`disconnect()` (the server goes away: TCP connections close, the pty closes).

`link=` (RTU): the URL is a symlink to the client's pty, as a udev by-id link names a USB adapter. The
link goes with `stop()` and comes back with the next `start()`, pointing at that start's new pty (a
pulled and replugged adapter, under a new /dev/pts node), while the drives keep their state.

`physical_pose()` is what the optics see, in mount units; `firmware_pose()` what the drives report.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import select
import threading
import time
import tty
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from firmware_bridge.mock.modbus_drive import FOLLOWING_ALARM, LIMIT_ALARM, DriveSim
from firmware_bridge.modbus.profile import (
    AxisDrive,
    DriveProfile,
    Reg,
    load_profile,
)
from firmware_bridge.mount import AXES

__all__ = ["DriveSimulator"]


async def _absent_slave(*_args: Any) -> None:
    from pymodbus.exceptions import NoSuchIdException

    raise NoSuchIdException("no such slave on this bus")


class DriveSimulator:
    """Three simulated drives behind one pymodbus server (RTU on a pty, or TCP on 127.0.0.1).

    start_units: the physical pose at power-up per axis (mount units; default 0 for every axis);
    pulloff_units: how far homing backs off the switch; stall_alarm_s: how long a stalled motor
    runs before the following-error alarm; response_delay_s: added to every reply; trigger_lag_s:
    how long a drive keeps its old status bits and stands still after a move or homing trigger;
    link: (RTU) a symlink to the client's pty, re-pointed at each start's pty (the URL then is the link).
    """

    baudrate = 115200

    def __init__(
        self,
        profile: DriveProfile | None = None,
        axes: Mapping[str, AxisDrive] | None = None,
        *,
        start_units: Mapping[str, float] | None = None,
        pulloff_units: float = 1.0,
        stall_alarm_s: float = 0.1,
        response_delay_s: float = 0.0,
        trigger_lag_s: float = 0.0,
        link: str | os.PathLike[str] | None = None,
    ) -> None:
        self.profile = profile or load_profile()
        self.link = Path(link) if link else None
        self.axes_config = dict(axes or self.profile.axes)
        start = dict(start_units or {})
        self.drives: dict[str, DriveSim] = {
            axis: DriveSim(
                self.profile,
                self.axes_config[axis],
                start_units=float(start.get(axis, 0.0)),
                pulloff_units=pulloff_units,
                stall_alarm_s=stall_alarm_s,
                trigger_lag_s=trigger_lag_s,
            )
            for axis in AXES
        }
        self.response_delay_s = response_delay_s
        self.mute = False  # no drive answers (the client times out); the server and the link stay up
        self.requests = 0  # Modbus requests served, for tests
        self.writes = 0  # of which register writes (function 6 or 16)
        self.url = ""
        self._by_slave = {self.axes_config[a].slave_id: self.drives[a] for a in AXES}
        self._by_address = {self.profile.address(reg): reg for reg in Reg}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: Any = None
        self._thread: threading.Thread | None = None
        self._relay: _PtyRelay | None = None

    # ---- faults and views for tests ----------------------------------------------------------------
    def axis(self, name: str) -> DriveSim:
        """The simulated drive of one axis."""
        return self.drives[name]

    def inject_alarm(
        self, axis: str, code: int = FOLLOWING_ALARM, after_s: float = 0.0, *, on_next_move: bool = False
    ) -> None:
        """Make one drive raise an alarm (it stops and loses homing) `after_s` seconds from now, or
        with on_next_move=True `after_s` seconds after its next move starts (a fault mid-move)."""
        drive = self.drives[axis]
        with drive.lock:
            drive.advance()
            if on_next_move:
                drive._on_next_move.append((after_s, code))
            else:
                drive._scheduled.append((time.monotonic() + after_s, code))

    def trip_limit(self, axis: str) -> None:
        """A limit switch trips now on one axis (the same call as `GrblSimulator.trip_limit`)."""
        self.inject_alarm(axis, LIMIT_ALARM)

    def set_stalled(self, axis: str, stalled: bool = True) -> None:
        """The motor stops turning (a jam); a running move ends in a following-error alarm."""
        self.drives[axis].set_stalled(stalled)

    def refuse_homing(self, axis: str, refused: bool = True) -> None:
        """The home switch is never found: homing ends in a homing alarm."""
        with self.drives[axis].lock:
            self.drives[axis].homing_refused = refused

    def power_cycle(self, axis: str | None = None) -> None:
        """Restart one drive (or all): counter 0 where it stands, homing lost, alarm cleared."""
        for name in [axis] if axis else AXES:
            with self.drives[name].lock:
                self.drives[name].advance()
                self.drives[name]._power_up()

    def physical_pose(self) -> tuple[float, float, float]:
        """What the optics see: (pan_deg, tilt_deg, zoom_units) from the simulated physical positions
        (a virtual camera's pose source; same shape as `GrblSimulator.physical_pose`)."""
        values = []
        for axis in AXES:
            drive = self.drives[axis]
            with drive.lock:
                drive.advance()
                values.append(drive.drive.home_units + drive.phys / drive.drive.pulses_per_unit)
        return (values[0], values[1], values[2])

    def firmware_pose(self) -> tuple[float, float, float]:
        """What the drives' counters report, in mount units (differs from the physical pose before
        homing, and after a power cycle)."""
        values = []
        for axis in AXES:
            drive = self.drives[axis]
            with drive.lock:
                drive.advance()
                values.append(drive.drive.pulses_to_units(drive.counter()))
        return (values[0], values[1], values[2])

    # ---- the pymodbus action hook --------------------------------------------------------------------
    async def _action(
        self,
        slave: int,
        function_code: int,
        start_address: int,
        address: int,
        count: int,
        registers: list[int],
        set_values: list[int] | list[bool] | None,
    ) -> Any:
        from pymodbus.constants import ExcCodes

        self.requests += 1
        if self.mute:
            await _absent_slave()
        if self.response_delay_s:
            await asyncio.sleep(self.response_delay_s)
        drive = self._by_slave[slave]
        with drive.lock:
            drive.advance()
            if set_values is not None and function_code in (6, 16):
                self.writes += 1
                written = {self._by_address[address + i]: int(v) for i, v in enumerate(set_values)}
                if not drive.write(written):
                    return ExcCodes.ILLEGAL_VALUE
            for reg, value in drive.outputs().items():
                registers[self.profile.address(reg) - start_address] = value
            for reg in (Reg.PR_CONTROL, Reg.PR0_TRIGGER):  # trigger registers read back 0
                registers[self.profile.address(reg) - start_address] = 0
        return None

    def _devices(self) -> list[Any]:
        """One pymodbus SimDevice per drive: exactly the profile's registers, the rest invalid."""
        from functools import partial

        from pymodbus.simulator import DataType, SimData, SimDevice

        devices = []
        for slave, drive in self._by_slave.items():
            data = [
                SimData(
                    spec.address,
                    values=drive.regs[reg],
                    datatype=DataType.REGISTERS,
                    readonly=spec.access == "r",
                )
                for reg, spec in self.profile.registers.items()
            ]
            devices.append(SimDevice(id=slave, simdata=data, action=partial(self._action, slave)))
        # Any other slave id stays silent, as on a real bus (the client times out). pymodbus 3.16
        # only honours ignore_missing_devices for NoSuchIdException, which its own SimCore does not
        # raise (a KeyError becomes a "device failure" reply), so a catch-all device raises it.
        every_address = SimData(0, count=0x10000, datatype=DataType.REGISTERS)
        devices.append(SimDevice(id=0, simdata=[every_address], action=_absent_slave))
        return devices

    # ---- serving -------------------------------------------------------------------------------------
    def start(self, transport: str = "rtu", port: int = 0) -> str:
        """Start serving ("rtu": on a pty; "tcp": on 127.0.0.1, `port` or an ephemeral one); returns the
        URL. After `stop()` it may start again: the drives keep their state (a server restart, not a
        power cycle)."""
        if transport not in ("rtu", "tcp"):
            raise ValueError(f"transport must be 'rtu' or 'tcp', got {transport!r}")
        if self._thread is not None:
            raise RuntimeError(f"simulator already serving on {self.url}")
        if transport == "rtu":
            self._relay = _PtyRelay()
        ready = threading.Event()
        failure: list[BaseException] = []

        def serve() -> None:
            loop = asyncio.new_event_loop()
            self._loop = loop
            try:
                loop.run_until_complete(self._serve(transport, ready, port))
            except BaseException as exc:  # reported to start() below
                failure.append(exc)
                ready.set()
            finally:
                loop.close()

        self._thread = threading.Thread(target=serve, name=f"modbus-sim-{transport}", daemon=True)
        self._thread.start()
        if not ready.wait(5.0) or failure:
            self.stop()
            raise RuntimeError(f"Modbus simulator did not start: {failure[0] if failure else 'timed out'}")
        return self.url

    async def _serve(self, transport: str, ready: threading.Event, port: int = 0) -> None:
        from pymodbus.server import ModbusSerialServer, ModbusTcpServer

        if transport == "tcp":
            server = ModbusTcpServer(self._devices(), address=("127.0.0.1", port),
                                     ignore_missing_devices=True)
            await server.serve_forever(background=True)
            host, port = server.transport.sockets[0].getsockname()[:2]
            self.url = f"tcp://{host}:{port}"
        else:
            assert self._relay is not None
            server = ModbusSerialServer(
                self._devices(),
                port=self._relay.server_path,
                baudrate=self.baudrate,
                ignore_missing_devices=True,
            )
            await server.serve_forever(background=True)
            self.url = self._relay.client_path
            if self.link is not None:
                self._remove_link()
                self.link.symlink_to(self.url)
                self.url = str(self.link)
        self._server = server
        ready.set()
        await server.serving

    def stop(self) -> None:
        """Stop serving and release the pty/port (idempotent)."""
        if self._server is not None and self._loop is not None and self._loop.is_running():
            try:
                asyncio.run_coroutine_threadsafe(self._server.shutdown(), self._loop).result(2.0)
            except Exception:
                pass  # the loop is going away anyway
        if self._thread is not None:
            self._thread.join(2.0)
        if self._relay is not None:
            self._relay.close()
            self._remove_link()
        self._server = self._thread = self._relay = None

    def _remove_link(self) -> None:
        if self.link is not None:
            with contextlib.suppress(FileNotFoundError):
                self.link.unlink()

    def disconnect(self) -> None:
        """A sudden disconnect: the server stops, connections and the pty close mid-whatever."""
        if self._relay is not None:
            self._relay.close()  # the pty goes first, like a pulled USB adapter
        self.stop()

    def __enter__(self) -> DriveSimulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


class _PtyRelay:
    """Two pseudo-terminals joined master-to-master by a thread: a null-modem cable. The server
    opens `server_path`, the client `client_path`, both with plain pyserial."""

    def __init__(self) -> None:
        self._masters, self._slaves = [], []
        for _ in range(2):
            master, slave = os.openpty()
            tty.setraw(slave)
            self._masters.append(master)
            self._slaves.append(slave)  # kept open so the masters never see a hang-up
        self.server_path, self.client_path = (os.ttyname(s) for s in self._slaves)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="modbus-sim-pty", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        a, b = self._masters
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([a, b], [], [], 0.05)
                for fd in ready:
                    data = os.read(fd, 4096)
                    os.write(b if fd == a else a, data)
            except OSError:
                return  # closed under us: the cable is cut

    def close(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(1.0)
        for fd in self._masters + self._slaves:
            try:
                os.close(fd)
            except OSError:
                pass
