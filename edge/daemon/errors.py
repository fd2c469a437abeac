"""What a request that could not be served answers: the `ServiceError` tree (HTTP status, a short code
and a fix for the caller) and how a firmware bridge error maps onto it.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from firmware_bridge import (
    AuthenticationFailed,
    ConnectionLost,
    FirmwareAlarm,
    LimitError,
    MountConfigError,
    MountError,
    MountTimeout,
    NotHomedError,
)

FrameGrabber = Callable[[], np.ndarray]



class ServiceError(Exception):
    """A request that could not be served. `http_status`, a short `code` and a `fix` for the caller."""

    http_status = 500
    code = "internal"

    def __init__(self, message: str, *, fix: str = "", code: str | None = None,
                 http_status: int | None = None):
        super().__init__(message)
        self.message = message
        self.fix = fix
        if code is not None:
            self.code = code
        if http_status is not None:
            self.http_status = http_status

    def to_dict(self) -> dict[str, str]:
        out = {"error": self.code, "message": self.message}
        if self.fix:
            out["fix"] = self.fix
        return out


class Busy(ServiceError):
    http_status = 503
    code = "busy"


class DeadlineExceeded(ServiceError):
    http_status = 504
    code = "deadline"


class NeedsHoming(ServiceError):
    http_status = 409
    code = "not_homed"


class MountUnavailable(ServiceError):
    http_status = 503
    code = "mount_unavailable"


class Aborted(ServiceError):
    http_status = 409
    code = "stopped"


class BadRequest(ServiceError):
    http_status = 400
    code = "bad_request"


class NotFound(ServiceError):
    http_status = 404
    code = "not_found"


class ShuttingDown(ServiceError):
    http_status = 503
    code = "shutting_down"


def service_error_from(exc: MountError) -> ServiceError:
    """A firmware bridge error as the API answers it."""
    if isinstance(exc, NotHomedError):
        err: ServiceError = NeedsHoming(str(exc), fix="POST /v1/home, then retry")
    elif isinstance(exc, LimitError):  # in the API's words, not the Python/CLI ones of the message
        lo, hi = exc.allowed
        err = ServiceError(f"{exc.axis} target {exc.requested:g} is outside the soft limits [{lo:g}, {hi:g}]",
                           code="limits", http_status=422,
                           fix='stay inside the limits of GET /v1/status, or send "clamp": true')
    elif isinstance(exc, MountConfigError):
        err = ServiceError(str(exc), code="limits", http_status=422, fix="stay inside GET /v1/status limits")
    elif isinstance(exc, AuthenticationFailed):
        err = MountUnavailable(f"the mount refused our credentials: {exc}",
                               fix="fix the password file, then POST /v1/home to reconnect")
    elif isinstance(exc, ConnectionLost):
        err = MountUnavailable(f"lost the link to the mount: {exc}",
                               fix="check the cable, then POST /v1/home to reconnect and home")
    elif isinstance(exc, FirmwareAlarm):
        err = ServiceError(f"firmware alarm: {exc}", code="alarm", http_status=502,
                           fix="clear the cause, then POST /v1/home (the position is lost until then)")
    elif isinstance(exc, MountTimeout):
        err = ServiceError(f"the mount did not finish in time: {exc}", code="mount_timeout", http_status=504,
                           fix="check the mount for a stall; POST /v1/home if it lost steps")
    else:
        err = ServiceError(f"the mount refused: {exc}", code="mount", http_status=502,
                           fix="see GET /v1/status")
    err.__cause__ = exc
    return err
