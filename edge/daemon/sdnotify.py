"""The systemd notify protocol: READY=1, STATUS=, WATCHDOG=1, STOPPING=1 and EXTEND_TIMEOUT_USEC=
as datagrams.

systemd (with `Type=notify`) passes the path of a Unix datagram socket in `$NOTIFY_SOCKET`; a name
starting with `@` is in the abstract namespace (the `@` stands for a leading NUL byte). Each message
is one datagram of newline-separated `KEY=value` lines. With `WatchdogSec=` systemd also sets
`$WATCHDOG_USEC` (and `$WATCHDOG_PID`): the service must send `WATCHDOG=1` more often than that, and
the usual rule is every half interval. Without `$NOTIFY_SOCKET` every call is a no-op, so the daemon
runs the same from a terminal.
"""

from __future__ import annotations

import os
import socket
import threading
import time
from collections.abc import Callable, Mapping


class Notifier:
    """Sends notify messages to `$NOTIFY_SOCKET` (or `socket_path`); a no-op when there is none.

    `watchdog_interval_s` is half of `$WATCHDOG_USEC` in seconds (None when no watchdog is asked
    for, or when `$WATCHDOG_PID` names another process).
    """

    def __init__(self, socket_path: str | None = None, env: Mapping[str, str] | None = None,
                 clock: Callable[[], float] = time.monotonic):
        env = os.environ if env is None else env
        self._clock = clock
        self.socket_path = socket_path if socket_path is not None else env.get("NOTIFY_SOCKET") or None
        self.watchdog_interval_s = _watchdog_interval_s(env)
        self._sock: socket.socket | None = None
        self._lock = threading.Lock()
        self._last_watchdog: float | None = None
        self.last_error: str | None = None

    @property
    def enabled(self) -> bool:
        return self.socket_path is not None

    def _address(self) -> str | bytes:
        assert self.socket_path is not None
        if self.socket_path.startswith("@"):
            return b"\0" + self.socket_path[1:].encode()
        if not self.socket_path.startswith("/"):
            raise ValueError(f"NOTIFY_SOCKET={self.socket_path!r} is neither an absolute path nor an "
                             f"abstract '@name'")
        return self.socket_path

    def notify(self, **fields: str | int) -> bool:
        """Send one datagram of KEY=value lines; True when sent, False when there is no socket or
        it cannot be reached (`last_error` says why): a missing manager must not stop the daemon."""
        if not self.enabled:
            return False
        lines = []
        for key, value in fields.items():
            text = str(value)
            if "\n" in text:  # one field a line: a newline would start a forged field
                text = text.replace("\n", " ")
            lines.append(f"{key}={text}")
        payload = ("\n".join(lines) + "\n").encode()
        with self._lock:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            try:
                self._sock.sendto(payload, self._address())
            except OSError as exc:
                self.last_error = f"NOTIFY_SOCKET={self.socket_path}: {exc.strerror or exc}"
                return False
        return True

    def ready(self, status: str | None = None) -> bool:
        """Start-up is complete (sent once, after the model is warm and the mount homed)."""
        fields: dict[str, str | int] = {"READY": 1}
        if status:
            fields["STATUS"] = status
        fields["MAINPID"] = os.getpid()
        return self.notify(**fields)

    def status(self, text: str) -> bool:
        """A one-line status that `systemctl status` shows."""
        return self.notify(STATUS=text)

    def stopping(self, status: str | None = None) -> bool:
        fields: dict[str, str | int] = {"STOPPING": 1}
        if status:
            fields["STATUS"] = status
        return self.notify(**fields)

    def extend_timeout(self, seconds: float, status: str | None = None) -> bool:
        """Ask systemd for `seconds` more, from now, on the start-up or stop timeout in force
        (EXTEND_TIMEOUT_USEC, systemd >= 236): sent before motion whose derived deadline may outlast
        TimeoutStartSec/TimeoutStopSec (a start-up homing, the park on SIGTERM)."""
        fields: dict[str, str | int] = {"EXTEND_TIMEOUT_USEC": max(1, round(seconds * 1e6))}
        if status:
            fields["STATUS"] = status
        return self.notify(**fields)

    def watchdog(self) -> bool:
        """Send WATCHDOG=1 now (prefer `watchdog_if_due` from a loop)."""
        self._last_watchdog = self._clock()
        return self.notify(WATCHDOG=1)

    def watchdog_if_due(self) -> bool:
        """Send WATCHDOG=1 when half the watchdog interval has passed since the last one.

        Call it from the loop whose health it vouches for, never from a timer thread of its own: a
        stuck loop then stops the pings and systemd restarts the service.
        """
        if self.watchdog_interval_s is None or not self.enabled:
            return False
        last = self._last_watchdog
        if last is not None and self._clock() - last < self.watchdog_interval_s:
            return False
        return self.watchdog()

    def close(self) -> None:
        with self._lock:
            if self._sock is not None:
                self._sock.close()
                self._sock = None


def _watchdog_interval_s(env: Mapping[str, str]) -> float | None:
    """Half of $WATCHDOG_USEC in seconds, or None (unset, invalid, zero, or meant for another pid)."""
    usec = env.get("WATCHDOG_USEC")
    if not usec:
        return None
    pid = env.get("WATCHDOG_PID")
    if pid and pid.strip() != str(os.getpid()):
        return None
    try:
        value = int(usec)
    except ValueError:
        return None
    if value <= 0:
        return None
    return value / 2 / 1e6
