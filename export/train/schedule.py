"""The learning-rate schedule and the training clock, both surviving stops.

- `lr_factor`: a linear warm-up over the run's first steps, then a cosine decay to 10% of the peak.
- `SampleSchedule`: the schedule's progress counted in samples from where it started (`--samples N`), so
  a run stopped and resumed, on a faster or slower machine, continues the same curve where it stopped
  instead of bending a new cosine over whatever `--minutes` the next sitting is given. The state keeps
  it (`to_dict` / `from_dict`).
- `TrainingClock`: seconds spent training, not wall time: an interval in which the process was stopped
  (SIGSTOP, Ctrl-Z, a suspended machine, the `SIGCONT` that ends it tells) counts as a typical step
  instead of its wall time, so `--minutes` and the time-based schedule lose nothing to a pause.
"""

from __future__ import annotations

import math
import signal
import statistics
import time
from collections import deque
from dataclasses import dataclass
from typing import Any


def lr_factor(step: int, progress: float, warmup_steps: int) -> float:
    """Linear warm-up over `warmup_steps`, then cosine decay to 10% by the end of the run (progress 1)."""
    warm = min(1.0, (step + 1) / max(1, warmup_steps))
    return warm * (0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress))))


@dataclass(frozen=True)
class SampleSchedule:
    """A schedule over `samples` training samples from data position `start_samples`."""

    start_samples: int
    samples: int

    def __post_init__(self) -> None:
        if self.samples < 1:
            raise ValueError(f"a schedule needs at least one sample, got {self.samples}")

    def progress(self, position: int) -> float:
        """The share of the schedule done at data position `position` (0..1, and past 1 at its end)."""
        return max(0.0, (position - self.start_samples) / self.samples)

    @property
    def end(self) -> int:
        """The data position where the schedule (and the run) ends."""
        return self.start_samples + self.samples

    def to_dict(self) -> dict[str, int]:
        return {"start_samples": self.start_samples, "samples": self.samples}

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> SampleSchedule | None:
        return cls(int(data["start_samples"]), int(data["samples"])) if data else None


class TrainingClock:
    """Training seconds since `start` (plus `before`), pauses excluded: call `tick()` once per step."""

    def __init__(self, before: float = 0.0):
        self.before = before
        self._spent = 0.0
        self._last = time.monotonic()
        self._recent: deque[float] = deque(maxlen=50)
        self._paused = False
        self.paused_s = 0.0  # wall time left out, for the log
        self._previous = None
        if hasattr(signal, "SIGCONT"):
            try:
                self._previous = signal.signal(signal.SIGCONT, self._continued)
            except ValueError:  # not the main thread: no pause detection
                self._previous = None

    def _continued(self, _number, _frame) -> None:
        self._paused = True

    def tick(self) -> float:
        """End one interval (a step, an eval): count it, or a typical step's time if it held a pause."""
        now = time.monotonic()
        wall = now - self._last
        self._last = now
        if self._paused:
            self._paused = False
            typical = statistics.median(self._recent) if self._recent else 0.0
            self.paused_s += max(0.0, wall - typical)
            wall = min(wall, typical)
        else:
            self._recent.append(wall)
        self._spent += wall
        return self.total

    @property
    def sitting(self) -> float:
        """Training seconds in this sitting, up to the last tick."""
        return self._spent

    @property
    def total(self) -> float:
        """Training seconds of the whole run, up to the last tick."""
        return self.before + self._spent

    def close(self) -> None:
        """Give SIGCONT back to whatever handled it before."""
        if self._previous is not None:
            signal.signal(signal.SIGCONT, self._previous)
            self._previous = None
