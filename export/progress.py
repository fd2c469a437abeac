"""Progress lines for the long export stages: tensors and bytes done of the total, elapsed time, ETA.

`Meter(label, total_tensors, total_bytes, say)` prints lines like
`  decoder: 120/339 tensors, 5.31/15.23 GB, 1m02s elapsed, ETA 1m56s (layer 10/28)`;
the ETA assumes the rest goes at the average rate so far, by bytes (the stages are I/O and
conversion bound, so bytes predict time better than tensor counts).
"""

from __future__ import annotations

import time
from collections.abc import Callable


def format_seconds(seconds: float) -> str:
    """12 -> '12s', 125 -> '2m05s', 3725 -> '1h02m'."""
    s = round(max(seconds, 0.0))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{s % 3600 // 60:02d}m"


class Meter:
    """One stage's progress; `update(tensors, nbytes)` prints a line at most every `every` seconds
    (and always the last one, when `nbytes` reaches the total)."""

    def __init__(self, label: str, total_tensors: int, total_bytes: int, say: Callable[[str], None],
                 every: float = 0.0, clock: Callable[[], float] = time.monotonic):
        self.label, self.total_tensors, self.total_bytes = label, total_tensors, total_bytes
        self.say, self.every, self.clock = say, every, clock
        self.start = clock()
        self._last: float | None = None

    def line(self, tensors: int, nbytes: int, note: str = "") -> str:
        """The progress line for `tensors` and `nbytes` done."""
        elapsed = self.clock() - self.start
        if nbytes >= self.total_bytes:
            eta = "done"
        elif nbytes > 0 and elapsed > 0:
            eta = "ETA " + format_seconds(elapsed * (self.total_bytes - nbytes) / nbytes)
        else:
            eta = "ETA ?"
        extra = f" ({note})" if note else ""
        return (f"  {self.label}: {tensors}/{self.total_tensors} tensors, {nbytes / 1e9:.2f}/"
                f"{self.total_bytes / 1e9:.2f} GB, {format_seconds(elapsed)} elapsed, {eta}{extra}")

    def update(self, tensors: int, nbytes: int, note: str = "") -> None:
        now = self.clock()
        final = nbytes >= self.total_bytes
        if final or self._last is None or now - self._last >= self.every:
            self._last = now
            self.say(self.line(tensors, nbytes, note))
