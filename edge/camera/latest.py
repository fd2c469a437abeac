"""The newest frame of a live source, shared between its reader thread and the callers.

A reader thread `publish`es each frame (or `fail`s with the error that stopped it); `wait` hands callers
the newest frame no older than they accept, so a decision never gets a stale buffered one.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from edge.frames import DEFAULT_TIMEOUT_S, CameraError, CameraLost, CameraTimeout, Frame, FrameSource


class LatestFrame:
    """The newest frame (or the reader's error) behind a lock and a condition."""

    def __init__(self, name: str):
        self.name = name
        self._cond = threading.Condition()
        self._latest: Frame | None = None
        self._error: CameraError | None = None
        self._seq = 0
        self._closed = False

    def publish(self, image: np.ndarray) -> None:
        """A new frame from the reader: it replaces the last one and clears an error."""
        with self._cond:
            self._seq += 1
            self._latest = Frame(image, time.monotonic(), self._seq)
            self._error = None
            self._cond.notify_all()

    def fail(self, error: CameraError) -> None:
        """The reader lost the source: callers get `error` until the next `publish`."""
        with self._cond:
            self._error = error
            self._cond.notify_all()

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def lost(self) -> bool:
        with self._cond:
            return self._error is not None

    def wait(self, max_age_ms: float | None, timeout_s: float, hint: str) -> Frame:
        """The newest frame no older than `max_age_ms` (None: any), waiting up to `timeout_s`.

        CameraLost while the reader reports an error, CameraTimeout (ending in `hint`) when none comes,
        CameraError once closed."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                if self._closed:
                    raise CameraError(f"{self.name} is closed; open it again")
                if self._error is not None:
                    raise CameraLost(str(self._error))
                frame = self._latest
                if frame is not None and (max_age_ms is None or frame.age_ms <= max_age_ms):
                    return frame
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    what = "no frame" if max_age_ms is None else f"no frame newer than {max_age_ms:g} ms"
                    raise CameraTimeout(f"{self.name}: {what} within {timeout_s:g} s; {hint}")
                self._cond.wait(remaining)


class ReaderThreadSource(FrameSource):
    """A live source read by a background thread into a `LatestFrame` (`self._frames`).

    Subclasses set `self._frames`, `self._stop` (a threading.Event the reader watches) and
    `self._thread`, and `_timeout_hint` (what to check when no frame comes)."""

    _frames: LatestFrame
    _stop: threading.Event
    _thread: threading.Thread
    _timeout_hint = "is the camera streaming?"

    @property
    def lost(self) -> bool:
        """True while the reader reports the source lost (until frames come back)."""
        return self._frames.lost

    def read_latest(self, max_age_ms: float | None = None, timeout_s: float = DEFAULT_TIMEOUT_S) -> Frame:
        return self._frames.wait(max_age_ms, timeout_s, self._timeout_hint)

    def close(self) -> None:
        self._stop.set()
        self._frames.close()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
