"""One queued request of the daemon (`Job`): its kind, parameters, deadline and outcome."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Any

from edge.daemon.errors import ServiceError


@dataclass
class Job:
    """One queued request. The worker fills `result` or `error` and sets `done`."""

    kind: str  # "look", "home", "move"
    params: dict[str, Any]
    deadline: float  # time.monotonic() by which it must be answered
    id: int = 0
    enqueued: float = field(default_factory=time.monotonic)
    done: threading.Event = field(default_factory=threading.Event)
    result: dict[str, Any] | None = None
    error: ServiceError | None = None
    moved: bool = False  # motion was sent: a failure owes a stop (a 422/409 sends no stray hold)
    # the client's own deadline_s (None: the default): motion needing more than it is refused; it may
    # exceed the config's deadline_s (the cap of everything else) for motion that needs the time
    requested_deadline_s: float | None = None

    def remaining_s(self) -> float:
        return self.deadline - time.monotonic()
