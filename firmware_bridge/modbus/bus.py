"""Named-register reads and writes to Modbus drives over pymodbus (`DriveBus`)."""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Sequence
from typing import Any
from urllib.parse import urlsplit

from firmware_bridge.errors import (
    ConnectionLost,
    FirmwareError,
    MountConfigError,
    MountTimeout,
    PortBusy,
)
from firmware_bridge.modbus.profile import DriveProfile, Reg, to_int32
from firmware_bridge.ports import busy_message, permission_hint, port_holders

# ---- register access ------------------------------------------------------------------------------
MODBUS_EXCEPTIONS = {
    1: "illegal function",
    2: "illegal data address",
    3: "illegal data value",
    4: "slave device failure",
    6: "slave device busy",
}


class DriveBus:
    """Named-register reads and writes to the drives behind one Modbus link (thread-safe).

    url: `tcp://HOST:PORT` or a serial device / pty path (RTU). timeout_s is per request;
    retries: how many times a request that got no reply is re-sent, each after `_resync`.
    Errors: `MountTimeout` (no reply),
    `ConnectionLost` (link gone), `FirmwareError` (Modbus exception reply); each names the port,
    the slave and the register.
    """

    def __init__(
        self,
        url: str,
        profile: DriveProfile,
        *,
        timeout_s: float = 0.3,
        retries: int = 1,
        baudrate: int | None = None,
        parity: str | None = None,
        stopbits: int | None = None,
        bytesize: int | None = None,
    ) -> None:
        from pymodbus.client import ModbusSerialClient, ModbusTcpClient

        # pymodbus logs its own errors; without a handler they reach stderr through logging's
        # last resort and repeat what our exceptions already say. A NullHandler keeps them for
        # applications that configure logging and silent otherwise (the library convention).
        logger = logging.getLogger("pymodbus")
        if not any(isinstance(h, logging.NullHandler) for h in logger.handlers):
            logger.addHandler(logging.NullHandler())
        self.url = url
        self.profile = profile
        self._lock = threading.Lock()
        serial = dict(profile.serial)
        for key, value in (
            ("baudrate", baudrate),
            ("parity", parity),
            ("stopbits", stopbits),
            ("bytesize", bytesize),
        ):
            if value is not None:
                serial[key] = value
        self.baudrate = int(serial.get("baudrate", 115200))
        if url.startswith("tcp://"):
            parts = urlsplit(url)
            if not parts.hostname or not parts.port:
                raise MountConfigError(
                    f"Modbus TCP URL {url!r} needs a host and a port, e.g. tcp://127.0.0.1:502"
                )
            self.transport = "tcp"
            self._client = ModbusTcpClient(parts.hostname, port=parts.port, timeout=timeout_s, retries=0)
            self.describe = url
        else:
            self.transport = "rtu"
            self._client = ModbusSerialClient(
                url,
                baudrate=self.baudrate,
                parity=str(serial.get("parity", "N")),
                stopbits=int(serial.get("stopbits", 1)),
                bytesize=int(serial.get("bytesize", 8)),
                timeout=timeout_s,
                retries=0,  # DriveBus retries itself, resynchronising first (see _resync)
            )
            self.describe = f"{url} at {self.baudrate} baud"
        self.timeout_s = timeout_s
        self.retries = max(0, int(retries))
        self._stale = False  # a request timed out: resynchronise before the next one
        self._closed = False
        self.last_reply = time.monotonic()  # when a drive last answered (an exception reply counts)

    def connect(self) -> None:
        """Open the link; ConnectionLost (naming the port and the fix) when it cannot be opened."""
        self._closed = False
        self.last_reply = time.monotonic()
        if not self._client.connect():
            if self.transport == "rtu" and port_holders(self.url):  # pymodbus opens RTU ports exclusively
                raise PortBusy(f"cannot open Modbus link: {busy_message(self.url)}", port=self.url)
            readable = os.access(self.url, os.R_OK | os.W_OK)
            if self.transport == "rtu" and os.path.exists(self.url) and not readable:
                raise ConnectionLost(f"cannot open Modbus link: {permission_hint(self.url)}", port=self.url)
            hint = (
                "is the drive/gateway up and the port right?"
                if self.transport == "tcp"
                else ("does the port exist, and is another program using it? (eyevla-edge find-port)")
            )
            raise ConnectionLost(f"cannot open Modbus link {self.describe}: {hint}", port=self.url)

    def close(self) -> None:
        """Close the link (idempotent). Later requests raise ConnectionLost: pymodbus would reopen the
        port for them, and a closed mount's reader (a status request racing the close) would then hold
        an RTU port's exclusive lock against the mount that replaces it."""
        with self._lock:
            self._closed = True
            self._client.close()

    def _resync(self) -> None:
        """After a timeout, a late reply may still arrive and be taken for the answer to the next
        request (seen with pymodbus 3.16 on TCP; RTU frames carry no request id at all). So drop
        the link, let the line go quiet, reconnect and discard whatever arrived meanwhile."""
        self._client.close()
        if self.transport == "rtu":
            time.sleep(self.timeout_s)  # a new TCP socket cannot receive the old one's replies
        if not self._client.connect():
            raise ConnectionLost(
                f"Modbus link {self.describe} could not be reopened after a timeout", port=self.url
            )
        port = getattr(self._client, "socket", None)
        if self.transport == "rtu" and port is not None:
            port.reset_input_buffer()
        self._stale = False

    def _call(self, what: str, slave: int, fn: Any, *args: Any, retries: int | None = None,
              **kwargs: Any) -> Any:
        from pymodbus.exceptions import ConnectionException, ModbusException, ModbusIOException

        retries = self.retries if retries is None else retries
        with self._lock:
            if self._closed:
                raise ConnectionLost(f"Modbus link {self.describe} is closed (while {what}, slave {slave})",
                                     port=self.url)
            for attempt in range(retries + 1):
                if self._stale:
                    self._resync()
                try:
                    reply = fn(*args, device_id=slave, **kwargs)
                    break
                except ConnectionException as exc:
                    raise ConnectionLost(
                        f"Modbus link {self.describe} lost while {what} (slave {slave}): {exc}; "
                        "check the cable/adapter, then reopen the mount",
                        port=self.url,
                    ) from None
                except ModbusIOException:
                    self._stale = True  # and retry, bounded, after resynchronising
                    if attempt == retries:
                        raise MountTimeout(
                            f"no reply from Modbus slave {slave} on {self.describe} within "
                            f"{self.timeout_s:g} s ({attempt + 1} tries) while {what}: "
                            "check the wiring, slave id and baud rate",
                            port=self.url,
                        ) from None
                except (ModbusException, OSError) as exc:
                    raise ConnectionLost(
                        f"Modbus link {self.describe} failed while {what}: {exc}", port=self.url
                    ) from None
            self.last_reply = time.monotonic()
        if reply.isError():
            code = getattr(reply, "exception_code", None)
            text = MODBUS_EXCEPTIONS.get(code, "error reply")
            raise FirmwareError(
                f"Modbus slave {slave} on {self.describe} refused {what}: exception {code} ({text}); "
                f"is profile {self.profile.name!r} right for this drive?",
                code=code,
                line=what,
                port=self.url,
            )
        return reply

    def read(self, slave: int, reg: Reg, count: int = 1, *, retries: int | None = None) -> list[int]:
        """Read `count` holding registers starting at a named register (`retries`: this once, not the
        bus's own number)."""
        address = self.profile.address(reg)
        reply = self._call(
            f"reading {reg.value} ({address:#06x})",
            slave,
            self._client.read_holding_registers,
            address,
            count=count,
            retries=retries,
        )
        if len(reply.registers) != count:
            raise FirmwareError(
                f"Modbus slave {slave} on {self.describe} sent {len(reply.registers)} registers for "
                f"{reg.value}, expected {count}",
                port=self.url,
            )
        return list(reply.registers)

    def read_int32(self, slave: int, high: Reg) -> int:
        """Read a signed 32-bit value stored high word first at `high`."""
        hi, lo = self.read(slave, high, 2)
        return to_int32(hi, lo)

    def write(self, slave: int, reg: Reg, value: int) -> None:
        """Write one holding register (function 6)."""
        address = self.profile.address(reg)
        self._call(
            f"writing {reg.value} ({address:#06x}) = {value:#06x}",
            slave,
            self._client.write_register,
            address,
            value & 0xFFFF,
        )

    def write_block(self, slave: int, first: Reg, values: Sequence[int]) -> None:
        """Write consecutive holding registers starting at a named register (function 16)."""
        address = self.profile.address(first)
        self._call(
            f"writing {len(values)} registers from {first.value} ({address:#06x})",
            slave,
            self._client.write_registers,
            address,
            [v & 0xFFFF for v in values],
        )
