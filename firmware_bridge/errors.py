"""The firmware bridge's exception tree.

Every error names the port (when there is one) and says what to do about it. Catch `MountError`
for "anything the mount said no to"; the subclasses let callers react to one cause.

    MountError
    ├── MountConfigError (also ValueError)   bad URL, option, limits file
    ├── LimitError (also ValueError)         a target outside the soft limits; nothing was sent
    ├── NotHomedError                        an axis has not been homed since the firmware started
    ├── FirmwareError                        the firmware refused one line (`error:N`)
    ├── FirmwareAlarm                        the firmware is in an alarm (`ALARM:N`); position may be lost
    │   └── HomingError                      the homing cycle failed (ALARM:6..9) or is refused
    ├── ConnectionLost                       the port went away (cable pulled, pty closed)
    ├── AuthenticationFailed                 a network device refused the user or password (ONVIF)
    └── MountTimeout (also TimeoutError)     no reply / not idle in time
        └── NoResponse                       nothing firmware-like answered at all
"""

from __future__ import annotations

from collections.abc import Sequence


class MountError(Exception):
    """Base of every firmware bridge error. `port` names the device (may be empty)."""

    def __init__(self, message: str, *, port: str = "") -> None:
        super().__init__(message)
        self.port = port


class MountConfigError(MountError, ValueError):
    """A bad port URL, bridge option or limits/settings value; the message names it and the fix."""


class LimitError(MountError, ValueError):
    """A requested target lies outside an axis's soft limits. Raised before anything is sent."""

    def __init__(self, axis: str, requested: float, allowed: tuple[float, float], *, port: str = "") -> None:
        lo, hi = allowed
        super().__init__(
            f"{axis} target {requested:g} is outside the soft limits [{lo:g}, {hi:g}]: "
            f"request a target inside the range (or pass clamp=True / --clamp)",
            port=port,
        )
        self.axis = axis
        self.requested = requested
        self.allowed = allowed


class NotHomedError(MountError):
    """One or more axes have not been homed since the firmware started (or since an alarm)."""

    def __init__(self, axes: Sequence[str], *, port: str = "") -> None:
        names = ", ".join(axes)
        where = f" on {port}" if port else ""
        super().__init__(
            f"axis {names}{where} is not homed: home first (`eyevla-edge home --port {port or 'PORT'}`, "
            f"--home on `eyevla-edge jog/move`, or POST /v1/home to the daemon)",
            port=port,
        )
        self.axes = tuple(axes)


class FirmwareError(MountError):
    """The firmware answered a line with an error code (GRBL `error:N`)."""

    def __init__(self, message: str, *, code: int | None = None, line: str = "", port: str = "") -> None:
        super().__init__(message, port=port)
        self.code = code
        self.line = line


class FirmwareAlarm(MountError):
    """The firmware raised an alarm. After a reset the position is re-read and axes are un-homed."""

    def __init__(self, message: str, *, code: int | None = None, port: str = "") -> None:
        super().__init__(message, port=port)
        self.code = code


class HomingError(FirmwareAlarm):
    """The homing cycle failed (switch not found, pull-off failed) or homing is disabled."""


class ConnectionLost(MountError):
    """The serial link went away. No position is reported as current after this."""


class AuthenticationFailed(MountError):
    """A network mount (an ONVIF camera) refused the user or the password. Never names the password."""


class PortBusy(ConnectionLost):
    """Another program holds the serial port (an exclusive lock): the message names it and the fix."""


class MountTimeout(MountError, TimeoutError):
    """The firmware did not reply, or the mount did not become idle, within the timeout."""


class NoResponse(MountTimeout):
    """Nothing on the port answered like the expected firmware (wrong port, baud or bridge)."""
