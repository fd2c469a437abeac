"""Checking the fields of an API request body: each bad value is a 400 naming the field and the fix."""

from __future__ import annotations

import math
from typing import Any

from edge.daemon.errors import ServiceError


class ApiError(ServiceError):
    """A request the API refuses before it reaches the service (4xx)."""


def _fields(body: dict[str, Any], allowed: set[str], where: str) -> None:
    unknown = sorted(set(body) - allowed)
    if unknown:
        raise ApiError(f"{where}: unknown field(s) {unknown}", code="bad_request", http_status=400,
                       fix=f"allowed fields: {sorted(allowed)}")


def _choice(body: dict[str, Any], key: str, allowed: tuple[str, ...], default: str) -> str:
    value = body.get(key, default)
    if value not in allowed:
        raise ApiError(f"{key} = {value!r} is not allowed", code="bad_request", http_status=400,
                       fix=f"use one of {list(allowed)}")
    return value


def _bool(body: dict[str, Any], key: str, default: bool) -> bool:
    value = body.get(key, default)
    if not isinstance(value, bool):
        raise ApiError(f"{key} = {value!r} must be true or false", code="bad_request", http_status=400,
                       fix=f'send "{key}": true or "{key}": false')
    return value


def _number(body: dict[str, Any], key: str) -> float | None:
    value = body.get(key)
    if value is None:
        return None
    # json.loads reads NaN and Infinity; with clamp=true an infinite target would run to a limit.
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ApiError(f"{key} = {value!r} must be a finite number", code="bad_request", http_status=400,
                       fix=f'send a JSON number, e.g. "{key}": 1.5')
    return float(value)


def _deadline(body: dict[str, Any]) -> float | None:
    deadline = _number(body, "deadline_s")
    if deadline is not None and deadline <= 0:
        raise ApiError(f"deadline_s = {deadline} must be above 0", code="bad_request", http_status=400,
                       fix="send a positive number of seconds, or leave deadline_s out")
    return deadline
