"""The link watchdog: notice a dead mount link while nothing else talks to it, for every backend.

A pulled cable must be seen while the daemon idles, not when the next request touches the mount.
`LinkWatchdog` runs one thread that asks the current mount `check_link()` a few times a second (Grbl:
a `?` status poll, the rate real senders use; Modbus: the status registers) and reports the first
failure of each mount to `on_lost(mount, reason)`. What to do then (health, events, reconnecting)
is the owner's business; `Backoff` is the delay schedule its reconnect attempts follow.

The watchdog never commands motion and never reconnects by itself: a reconnect may home, and homing
is motion, which belongs to whoever owns the mount (in the daemon: its worker thread).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

from firmware_bridge.mount import Mount

log = logging.getLogger(__name__)

# Poll period and the reply wait of one probe: dead within DEAD_AFTER_S (a backend's own bound, see
# `Mount.check_link`) plus one period, under the 2 s a user notices.
POLL_S = 0.25
PROBE_TIMEOUT_S = 0.5


class LinkWatchdog:
    """Polls `get_mount()` (None: nothing to watch) every `period_s`; calls `on_lost(mount, reason)`
    once per mount object whose `check_link` names a reason. Start with `start()`, end with `close()`."""

    def __init__(self, get_mount: Callable[[], Mount | None], on_lost: Callable[[Mount, str], None], *,
                 period_s: float = POLL_S, probe_timeout_s: float = PROBE_TIMEOUT_S) -> None:
        self._get_mount = get_mount
        self._on_lost = on_lost
        self.period_s = period_s
        self.probe_timeout_s = probe_timeout_s
        self.polls = 0  # probes sent (all mounts): for /metrics and tests
        self._stop = threading.Event()
        self._reported: Mount | None = None  # the mount already reported lost
        self._thread: threading.Thread | None = None

    def start(self) -> LinkWatchdog:
        """Start the polling thread (idempotent). Returns self."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="mount-watchdog", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        """Stop polling (waits for a probe in flight). Safe to call twice."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2 * self.probe_timeout_s + 1.0)

    def check_once(self) -> str | None:
        """One probe of the current mount; the reason it is lost, or None (also when there is none)."""
        mount = self._get_mount()
        if mount is None or mount is self._reported:
            return None
        self.polls += 1
        try:
            reason = mount.check_link(self.probe_timeout_s)
        except Exception as exc:  # a backend's probe must never kill the watchdog: count it as a failure
            reason = f"the link check failed: {type(exc).__name__}: {exc}"
        if reason is None or self._get_mount() is not mount:
            return None
        self._reported = mount
        try:
            self._on_lost(mount, reason)
        except Exception:  # the owner's handler failing must not stop the watch of the next mount
            log.exception("mount watchdog: the lost-link handler failed")
        return reason

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            self.check_once()


class Backoff:
    """Delays between reconnect attempts: `first_s`, doubling, at most `max_s`; `reset()` after a success."""

    def __init__(self, first_s: float = 0.5, max_s: float = 4.0) -> None:
        if not (0 < first_s <= max_s):
            raise ValueError(f"backoff needs 0 < first_s <= max_s, got {first_s}, {max_s}")
        self.first_s, self.max_s = first_s, max_s
        self.attempts = 0

    def next_delay_s(self) -> float:
        """The wait before the next attempt (counts the attempt)."""
        delay = min(self.first_s * (2 ** self.attempts), self.max_s)
        self.attempts += 1
        return delay

    def reset(self) -> None:
        self.attempts = 0
