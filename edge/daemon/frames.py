"""What the daemon keeps of frames and decisions for its API: the JPEG frame store, decisions as JSON.
"""

from __future__ import annotations

import itertools
import threading
from collections import OrderedDict
from typing import Any

import numpy as np

from edge.daemon.errors import ServiceError


class FrameStore:
    """The latest frame and the last `keep` before/after frames as JPEG bytes, by id."""

    def __init__(self, keep: int = 16, quality: int = 90):
        self._keep = keep
        self._quality = quality
        self._frames: OrderedDict[int, bytes] = OrderedDict()
        self._ids = itertools.count(1)
        self._lock = threading.Lock()
        self._latest: int | None = None

    def put(self, frame_bgr: np.ndarray) -> int:
        import cv2

        ok, buf = cv2.imencode(".jpg", frame_bgr, [cv2.IMWRITE_JPEG_QUALITY, self._quality])
        if not ok:
            raise ServiceError("could not encode the frame as JPEG", code="frame")
        with self._lock:
            frame_id = next(self._ids)
            self._frames[frame_id] = buf.tobytes()
            self._latest = frame_id
            while len(self._frames) > self._keep:
                self._frames.popitem(last=False)
        return frame_id

    def get(self, frame_id: int | None = None) -> bytes | None:
        """JPEG bytes of frame `frame_id` (the latest when None); None when unknown or dropped."""
        with self._lock:
            key = self._latest if frame_id is None else frame_id
            return None if key is None else self._frames.get(key)


def decision_to_dict(decision: Any) -> dict[str, Any]:
    """A Decision as JSON-ready data, whatever extra fields the runtime adds."""
    if hasattr(decision, "to_dict"):
        return decision.to_dict()
    import dataclasses

    data = dataclasses.asdict(decision) if dataclasses.is_dataclass(decision) else dict(vars(decision))
    return jsonable(data)


def jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value
