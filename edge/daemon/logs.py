"""Observability: key=value log lines on stderr, and the Prometheus metrics registry.

The journal keeps stderr lines as they are, and `journalctl -u eyevla-edge | grep event=look_done` or
a logfmt parser reads them back. Library code only calls `log_event`; the CLI calls `setup_logging`
once (a library must not configure logging itself).
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from typing import Any, TextIO

LOGGER_NAME = "eyevla"
_logger = logging.getLogger(LOGGER_NAME)


def _format_value(value: Any) -> str:
    text = f"{value:.6g}" if isinstance(value, float) else str(value)
    if text == "" or any(c in text for c in ' "=\n\t'):
        text = '"' + text.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    return text


def format_event(event: str, level: str = "info", **fields: Any) -> str:
    """One logfmt line (no trailing newline); None values are left out."""
    now = time.time()  # one reading: two could straddle a second and log a time ~1 s early
    ts = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(now)) + f".{int(now * 1000) % 1000:03d}Z"
    parts = [f"ts={ts}", f"level={level}", f"event={_format_value(event)}"]
    parts.extend(f"{k}={_format_value(v)}" for k, v in fields.items() if v is not None)
    return " ".join(parts)


def log_event(event: str, level: str = "info", **fields: Any) -> None:
    """Log one event with key=value fields at `level` (debug, info, warning, error)."""
    lvl = logging.getLevelName(level.upper())
    if _logger.isEnabledFor(lvl):
        _logger.log(lvl, format_event(event, level, **fields))


class LogfmtFormatter(logging.Formatter):
    """Every record as one `format_event` line: `log_event`'s lines as they are; a lower layer's event
    (`extra={"event": NAME, "fields": {...}}`, e.g. `edge.inference.providers.log_fields`) from its
    fields; any other message (the firmware bridge's notes) as `event=log logger=... message="..."`."""

    def format(self, record: logging.LogRecord) -> str:
        level = record.levelname.lower()
        event, fields = getattr(record, "event", None), getattr(record, "fields", None)
        if isinstance(event, str) and isinstance(fields, dict):
            return format_event(event, level, **fields)
        message = record.getMessage()
        if message.startswith("ts="):
            return message
        if record.exc_info:
            message += " " + self.formatException(record.exc_info).replace("\n", " | ")
        return format_event("log", level, logger=record.name, message=message)


# The loggers the daemon's stderr carries besides its own (their records keep propagating).
OTHER_LOGGERS = ("firmware_bridge",)


def setup_logging(level: str = "info", stream: TextIO | None = None) -> None:
    """Send the `eyevla` logger's lines (and the firmware bridge's) to stderr (or `stream`) at `level`
    and above, every line in the one key=value format of `format_event`."""
    handler = logging.StreamHandler(stream or sys.stderr)
    handler.setFormatter(LogfmtFormatter())
    for name in (LOGGER_NAME, *OTHER_LOGGERS):
        logger = logging.getLogger(name)
        for old in [h for h in logger.handlers if getattr(h, "_eyevla", False)]:
            logger.removeHandler(old)
    for old in list(_logger.handlers):
        _logger.removeHandler(old)
    handler._eyevla = True  # type: ignore[attr-defined]  # ours, to replace on the next call
    _logger.addHandler(handler)
    _logger.setLevel(level.upper())
    _logger.propagate = False
    for name in OTHER_LOGGERS:
        logging.getLogger(name).addHandler(handler)
        logging.getLogger(name).setLevel(level.upper())  # at `level` too, whatever set it before


# Prometheus text exposition: counters, gauges and histograms, with labels, thread-safe.
DEFAULT_BUCKETS_S = (0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)


class Metrics:
    """Counters, gauges and histograms for `GET /metrics` (Prometheus text format 0.0.4)."""

    def __init__(self, buckets_s: tuple[float, ...] = DEFAULT_BUCKETS_S):
        self._buckets = tuple(sorted(buckets_s))
        self._lock = threading.Lock()
        self._counters: dict[tuple[str, tuple[tuple[str, str], ...]], float] = {}
        self._gauges: dict[tuple[str, tuple[tuple[str, str], ...]], float] = {}
        self._hists: dict[tuple[str, tuple[tuple[str, str], ...]], list[float]] = {}
        self._help: dict[str, str] = {
            "eyevla_requests_total": "Requests answered, by kind and outcome.",
            "eyevla_errors_total": "Requests that failed, by kind and error code.",
            "eyevla_decisions_total": "Model decisions made, by action source.",
            "eyevla_busy_total": "Requests refused at once because the queue was full.",
            "eyevla_queue_depth": "Requests waiting for the mount.",
            "eyevla_look_seconds": "End-to-end latency of a look (start pose to after-frame).",
            "eyevla_request_seconds": "Time the worker spent on a request, by kind.",
            "eyevla_http_requests_total": "HTTP requests, by path and status code.",
        }

    @staticmethod
    def _key(name: str, labels: dict[str, Any]) -> tuple[str, tuple[tuple[str, str], ...]]:
        return name, tuple(sorted((k, str(v)) for k, v in labels.items()))

    def inc(self, name: str, amount: float = 1.0, **labels: Any) -> None:
        key = self._key(name, labels)
        with self._lock:
            self._counters[key] = self._counters.get(key, 0.0) + amount

    def set_gauge(self, name: str, value: float, **labels: Any) -> None:
        with self._lock:
            self._gauges[self._key(name, labels)] = float(value)

    def observe(self, name: str, value_s: float, **labels: Any) -> None:
        """Add one observation (seconds) to a histogram."""
        key = self._key(name, labels)
        with self._lock:
            h = self._hists.setdefault(key, [0.0] * (len(self._buckets) + 3))  # buckets, +Inf, sum, count
            for i, edge in enumerate(self._buckets):
                if value_s <= edge:
                    h[i] += 1
            h[len(self._buckets)] += 1
            h[-2] += value_s
            h[-1] += 1

    def counter(self, name: str, **labels: Any) -> float:
        with self._lock:
            return self._counters.get(self._key(name, labels), 0.0)

    def render(self) -> str:
        """The whole registry as Prometheus text."""
        lines: list[str] = []
        with self._lock:
            groups: dict[str, list[str]] = {}
            kinds: dict[str, str] = {}
            for (name, labels), value in sorted(self._counters.items()):
                kinds[name] = "counter"
                groups.setdefault(name, []).append(f"{name}{_labels(labels)} {_num(value)}")
            for (name, labels), value in sorted(self._gauges.items()):
                kinds[name] = "gauge"
                groups.setdefault(name, []).append(f"{name}{_labels(labels)} {_num(value)}")
            for (name, labels), h in sorted(self._hists.items()):
                kinds[name] = "histogram"
                out = groups.setdefault(name, [])
                for edge, count in zip((*self._buckets, float("inf")), h, strict=False):
                    le = "+Inf" if edge == float("inf") else _num(edge)
                    out.append(f"{name}_bucket{_labels((*labels, ('le', le)))} {_num(count)}")
                out.append(f"{name}_sum{_labels(labels)} {_num(h[-2])}")
                out.append(f"{name}_count{_labels(labels)} {_num(h[-1])}")
        for name in sorted(groups):
            if name in self._help:
                lines.append(f"# HELP {name} {self._help[name]}")
            lines.append(f"# TYPE {name} {kinds[name]}")
            lines.extend(groups[name])
        return "\n".join(lines) + "\n"


def _labels(labels: tuple[tuple[str, str], ...]) -> str:
    if not labels:
        return ""
    body = ",".join(f'{k}="{v.replace(chr(92), chr(92) * 2).replace(chr(34), chr(92) + chr(34))}"'
                    for k, v in labels)
    return "{" + body + "}"


def _num(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else repr(float(value))


def ms_since(t0: float) -> float:
    """Milliseconds since `t0` (a time.monotonic() reading), rounded to the microsecond."""
    return round((time.monotonic() - t0) * 1000, 3)


def pose_text(pose: Any) -> str:
    """A pose (pan, tilt, zoom) as one log value: "12.00,-3.50,200.0", or "unknown"."""
    if pose is None:
        return "unknown"
    return f"{pose.pan_deg:.2f},{pose.tilt_deg:.2f},{pose.zoom_units:.1f}"
