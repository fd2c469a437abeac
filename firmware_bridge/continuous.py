"""The dead-man timer of continuous moves: motion stops unless the caller renews it in time.

`Mount.continuous(...)` arms it; every renewal (another `continuous` call) re-arms it; when it runs
out it calls the stop it was given, on its own thread. A continuous move also heads for the soft
limit in each moving axis's direction, so even a dead-man that never fires (the process killed)
leaves the mount inside its limits.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable

from firmware_bridge.errors import MountConfigError

log = logging.getLogger(__name__)

MAX_DEADMAN_S = 10.0  # the longest a continuous move may run between renewals
DEFAULT_DEADMAN_S = 1.0


def check_velocities(pan: float, tilt: float, zoom: float, timeout_s: float) -> dict[str, float]:
    """{axis: velocity} after checking each is a number in [-1, 1] and the dead-man's timeout_s is in
    (0, MAX_DEADMAN_S]; MountConfigError naming the value otherwise."""
    velocities = {"pan": pan, "tilt": tilt, "zoom": zoom}
    for axis, v in velocities.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or abs(v) > 1:
            raise MountConfigError(
                f"{axis} velocity {v!r} must be a number in [-1, 1] (a fraction of the axis's top speed)"
            )
    if (
        isinstance(timeout_s, bool)
        or not isinstance(timeout_s, (int, float))
        or not 0 < timeout_s <= MAX_DEADMAN_S
    ):
        raise MountConfigError(
            f"continuous timeout_s {timeout_s!r} must be above 0 and at most "
            f"{MAX_DEADMAN_S:g} s: renew the move (send it again) to keep it going"
        )
    return {axis: float(v) for axis, v in velocities.items()}


class DeadMan:
    """A renewable one-shot timer: `arm(seconds, on_expiry)`, `disarm()`, `active`."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._expires = 0.0
        self._on_expiry: Callable[[], None] | None = None
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self.expired_count = 0  # how many continuous moves the timer has ended (status, tests)

    @property
    def active(self) -> bool:
        with self._lock:
            return self._on_expiry is not None

    def arm(self, seconds: float, on_expiry: Callable[[], None]) -> None:
        with self._lock:
            self._expires = time.monotonic() + seconds
            self._on_expiry = on_expiry
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(target=self._watch, name="eyevla-deadman", daemon=True)
                self._thread.start()
        self._wake.set()

    def disarm(self) -> bool:
        """Forget the pending expiry; True when one was armed."""
        with self._lock:
            was, self._on_expiry = self._on_expiry is not None, None
        self._wake.set()
        return was

    def _watch(self) -> None:
        while True:
            with self._lock:
                callback, left = self._on_expiry, self._expires - time.monotonic()
                if callback is None:
                    self._thread = None
                    return
                if left <= 0:
                    self._on_expiry = None
                    self.expired_count += 1
            if left <= 0:
                try:
                    callback()
                except Exception as exc:  # the timer must outlive a failed stop; the log says so
                    log.error("dead-man stop failed: %s", exc)
                continue
            self._wake.wait(left)
            self._wake.clear()
