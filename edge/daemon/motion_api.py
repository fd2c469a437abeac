"""The API's continuous-move and preset requests: their bodies checked, then handed to the service.

POST /v1/continuous {pan, tilt, zoom, timeout_s}   velocities in [-1, 1], dead-man timeout_s
POST /v1/presets {name}                             save the current pose
POST /v1/presets/NAME/goto, DELETE /v1/presets/NAME
"""

from __future__ import annotations

from typing import Any

from edge.daemon.api_fields import ApiError, _fields, _number
from firmware_bridge.continuous import DEFAULT_DEADMAN_S, MAX_DEADMAN_S
from firmware_bridge.presets import NAME_PATTERN

AXES = ("pan", "tilt", "zoom")


def parse_continuous(body: dict[str, Any]) -> dict[str, Any]:
    """{pan, tilt, zoom, timeout_s} of a /v1/continuous body (missing velocities are 0)."""
    _fields(body, {"pan", "tilt", "zoom", "timeout_s", "deadline_s"}, "continuous")
    params: dict[str, Any] = {}
    for axis in AXES:
        value = _number(body, axis) or 0.0
        if abs(value) > 1:
            raise ApiError(
                f"{axis} = {value:g} is not a velocity in [-1, 1]",
                code="bad_request",
                http_status=400,
                fix="send a fraction of the axis's top speed, e.g. 0.5 or -0.2",
            )
        params[axis] = value
    timeout_s = _number(body, "timeout_s")
    if timeout_s is not None and not 0 < timeout_s <= MAX_DEADMAN_S:
        raise ApiError(
            f"timeout_s = {timeout_s:g} must be above 0 and at most {MAX_DEADMAN_S:g}",
            code="bad_request",
            http_status=400,
            fix="renew the move (send it again) before timeout_s passes to keep it going",
        )
    params["timeout_s"] = timeout_s if timeout_s is not None else DEFAULT_DEADMAN_S
    return params


def preset_name(name: Any) -> str:
    if not isinstance(name, str) or not NAME_PATTERN.match(name):
        raise ApiError(
            f"preset name {name!r} is not allowed",
            code="bad_request",
            http_status=400,
            fix="use 1-64 letters, digits, '_', '.' or '-', starting with a letter or digit",
        )
    return name


def preset_request(
    service: Any, method: str, path: str, body: dict[str, Any], deadline_s: float | None
) -> dict[str, Any]:
    """POST /v1/presets, POST /v1/presets/NAME/goto, DELETE /v1/presets/NAME."""
    if path == "/v1/presets":
        _fields(body, {"name", "deadline_s"}, "presets")
        return service.call("preset_save", {"name": preset_name(body.get("name"))}, deadline_s)
    rest = path.removeprefix("/v1/presets/")
    name, _, action = rest.partition("/")
    name = preset_name(name)
    if (method, action) == ("POST", "goto"):
        _fields(body, {"deadline_s"}, "goto")
        return service.call("preset_goto", {"name": name}, deadline_s)
    if (method, action) == ("DELETE", ""):
        return service.delete_preset(name)
    raise ApiError(
        f"{method} is not allowed on {path}",
        code="method_not_allowed",
        http_status=405,
        fix="POST /v1/presets/NAME/goto or DELETE /v1/presets/NAME",
    )
