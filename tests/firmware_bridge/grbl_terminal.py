"""A raw pyserial terminal on the Grbl simulator's pty, for the tests that speak to it byte by byte."""

from __future__ import annotations

import time

import serial


class Terminal:
    """A raw pyserial client: send bytes, collect reply lines until a predicate holds."""

    def __init__(self, path: str) -> None:
        self.port = serial.Serial(path, 115200, timeout=0.02)
        self.lines: list[str] = []
        self._buf = b""

    def send(self, data: bytes) -> None:
        self.port.write(data)

    def _read(self) -> None:
        self._buf += self.port.read(4096)
        *done, self._buf = self._buf.split(b"\n")
        self.lines += [d.strip(b"\r").decode() for d in done if d.strip(b"\r")]

    def read_until(self, predicate, timeout: float = 3.0) -> list[str]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self._read()
            if predicate(self.lines):
                out, self.lines = self.lines, []
                return out
        raise AssertionError(f"timed out; got {self.lines!r}")

    def ask(self, data: bytes, until: str = "ok", timeout: float = 3.0) -> list[str]:
        self.send(data)
        return self.read_until(lambda lines: any(line.startswith(until) for line in lines), timeout)

    def quiet_for(self, seconds: float) -> list[str]:
        """Everything that arrives within `seconds` (and is taken out of the buffer)."""
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self._read()
        out, self.lines = self.lines, []
        return out
