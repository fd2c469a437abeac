"""Frames and frame sources: the `Frame` record, the `FrameSource` interface every camera implements,
and the camera errors (`CameraError`, `CameraLost`, `CameraTimeout`).

A source's `read_latest(max_age_ms)` returns the newest `Frame` (BGR uint8), or raises a `CameraError`
that names the source and the fix. The real sources are in `edge.camera`, the virtual PTZ camera in
`edge.sim.virtual_camera`; `edge.camera.open.open_camera(spec)` opens one from a spec.
"""

from __future__ import annotations

import abc
import time
from dataclasses import dataclass

import numpy as np

DEFAULT_TIMEOUT_S = 2.0


class CameraError(RuntimeError):
    """A camera that cannot be opened or read; the message names the source and the fix."""


class CameraLost(CameraError):
    """Too many consecutive failed reads; the source keeps trying to reconnect."""


class CameraTimeout(CameraError):
    """No frame fresh enough arrived in time."""


@dataclass(frozen=True)
class Frame:
    """One camera frame: BGR uint8 H×W×3, when it was captured (time.monotonic() seconds), its number
    since the source opened, and for the virtual camera the pose it was rendered at."""

    image: np.ndarray
    timestamp_s: float
    seq: int
    pose: tuple[float, float, float] | None = None

    @property
    def age_ms(self) -> float:
        """Milliseconds since capture."""
        return (time.monotonic() - self.timestamp_s) * 1000.0

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) pixels."""
        return (int(self.image.shape[1]), int(self.image.shape[0]))


class FrameSource(abc.ABC):
    """A source of BGR frames. Use as a context manager, or call `close()`."""

    name: str = "camera"

    @abc.abstractmethod
    def read_latest(self, max_age_ms: float | None = None, timeout_s: float = DEFAULT_TIMEOUT_S) -> Frame:
        """The newest frame, waiting up to `timeout_s` for one no older than `max_age_ms` (None: any).

        Raises `CameraTimeout` when none comes in time, `CameraLost` while the source is down.
        """

    def read(self) -> np.ndarray:
        """The newest frame's image (BGR uint8)."""
        return self.read_latest().image

    def read_fresh(self, timeout_s: float = DEFAULT_TIMEOUT_S) -> Frame:
        """A frame captured after this call began, never one exposed before it (e.g. while the mount
        was still moving); `CameraTimeout` when none arrives within `timeout_s`."""
        asked = time.monotonic()
        deadline = asked + timeout_s
        while True:
            frame = self.read_latest(timeout_s=max(deadline - time.monotonic(), 0.001))
            if frame.timestamp_s >= asked:
                return frame
            if time.monotonic() >= deadline:
                raise CameraTimeout(f"{self.name}: no frame captured after the request within "
                                    f"{timeout_s:g} s (the newest is {frame.age_ms:.0f} ms old); "
                                    f"is the camera streaming?")
            time.sleep(0.003)

    def close(self) -> None:  # noqa: B027 - sources without resources need nothing
        """Release the device; safe to call twice."""

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
