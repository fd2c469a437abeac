"""The serial link to a Grbl board: bytes out, and a reader thread that splits lines (`GrblLink`)."""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time
from typing import Any

import serial

from firmware_bridge.errors import (
    ConnectionLost,
)

log = logging.getLogger(__name__)

_LOST = object()  # queued by the reader when the port goes away
_MAX_LINE = 512  # bytes without a newline before the reader gives up on a line (garbage)


class GrblLink:
    """One open serial port: writes bytes, and a reader thread that only reads lines and queues
    them (`lines`); when the port fails it queues `_LOST` and keeps the exception in `lost`.
    `last_rx` is the `time.monotonic()` of the last byte received (the link's opening before any):
    the watchdog's measure of silence."""

    def __init__(self, port: serial.SerialBase, name: str) -> None:
        self._port = port
        self.name = name
        self.lines: queue.Queue[Any] = queue.Queue()
        self.lost: BaseException | None = None
        self.last_rx = time.monotonic()
        self._closing = False
        self._write_lock = threading.Lock()
        self._thread = threading.Thread(target=self._read_loop, name=f"grbl-reader {name}", daemon=True)
        self._thread.start()

    def _read_loop(self) -> None:
        buf = bytearray()
        while not self._closing:
            try:
                data = self._port.read(max(1, self._port.in_waiting))
            except Exception as exc:  # pyserial raises SerialException, OSError or TypeError on close
                if not self._closing:
                    self.lost = exc
                    self.lines.put(_LOST)
                return
            if not data:
                continue
            self.last_rx = time.monotonic()
            buf += data
            while True:
                end = buf.find(b"\n")
                if end < 0:
                    if len(buf) > _MAX_LINE:
                        self.lines.put(buf.decode("ascii", "replace"))
                        buf.clear()
                    break
                text = bytes(buf[:end]).strip(b"\r").decode("ascii", "replace")
                del buf[: end + 1]
                if text:
                    self.lines.put(text)

    def write(self, data: bytes) -> None:
        """Write bytes now; a failure raises ConnectionLost naming the port."""
        with self._write_lock:
            try:
                self._port.write(data)
            except Exception as exc:
                self.lost = self.lost or exc
                raise ConnectionLost(
                    f"lost the link to {self.name} while writing: {exc}", port=self.name
                ) from None

    def close(self) -> None:
        self._closing = True
        with contextlib.suppress(Exception):
            self._port.close()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)


def keep_dtr_on_close(port: serial.SerialBase) -> None:
    """Clear HUPCL on a POSIX serial port, so closing it does not drop DTR.

    An Arduino-based Grbl board resets on a DTR edge and forgets its homing. Linux drops DTR on
    close while HUPCL is set (the default) and raises it on the next open: every reconnect (a CLI
    call, a daemon restart) would reset the board. With HUPCL cleared DTR stays up between opens;
    the first open after plugging the board in still resets it (nothing in software prevents that).
    """
    fileno = getattr(port, "fileno", None)
    if fileno is None:
        return  # a pyserial URL handler (socket://, loop://): no modem lines
    try:
        import termios

        fd = fileno()
        attrs = termios.tcgetattr(fd)
        if attrs[2] & termios.HUPCL:
            attrs[2] &= ~termios.HUPCL
            termios.tcsetattr(fd, termios.TCSANOW, attrs)
    except (ImportError, OSError, ValueError, AttributeError) as exc:  # not a tty, or not POSIX
        log.debug("%s: HUPCL left as it is (%s)", getattr(port, "port", "?"), exc)
