"""`onvif://[USER@]HOST[:PORT][?profile=TOKEN&timeout_s=5]` and where the password comes from.

The password is never part of the URL (it would show in `ps`, in shell history and in every log line
that names the port): it comes from a file (`--password-file`, mode 600) or from the environment
variable EYEVLA_ONVIF_PASSWORD. A URL with `user:password@` is refused with that fix.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import parse_qsl, unquote, urlsplit

from firmware_bridge.errors import MountConfigError

PASSWORD_ENV = "EYEVLA_ONVIF_PASSWORD"
DEFAULT_HTTP_PORT = 80
DEFAULT_TIMEOUT_S = 5.0
QUERY_KEYS = ("profile", "timeout_s")


@dataclass(frozen=True)
class OnvifAddress:
    """Where the camera's ONVIF device service is: host, HTTP port, user (may be empty), the media
    profile to drive (None: the first profile with a PTZ configuration) and the request timeout."""

    host: str
    port: int = DEFAULT_HTTP_PORT
    user: str = ""
    profile: str | None = None
    timeout_s: float = DEFAULT_TIMEOUT_S

    @property
    def url(self) -> str:
        """The URL without any secret, as logs and status show it."""
        user = f"{self.user}@" if self.user else ""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"onvif://{user}{host}:{self.port}"

    @property
    def device_service(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/onvif/device_service"


def parse_onvif_url(url: str) -> OnvifAddress:
    """Read an `onvif://` URL; MountConfigError naming the part that is wrong and the fix."""
    parts = urlsplit(url)
    if parts.scheme != "onvif":
        raise MountConfigError(f"{url!r} is not an onvif:// URL: use onvif://[USER@]HOST[:PORT]")
    if parts.password is not None:
        raise MountConfigError(
            f"onvif://{parts.username}:***@{parts.hostname}: a password in the URL would show in logs and "
            f"`ps`: put it in a file given with --password-file (chmod 600), or in ${PASSWORD_ENV}"
        )
    if not parts.hostname:
        raise MountConfigError(
            f"{url!r} names no host: use onvif://[USER@]HOST[:PORT], e.g. onvif://admin@192.0.2.10"
        )
    try:
        port = parts.port or DEFAULT_HTTP_PORT
    except ValueError:
        raise MountConfigError(f"{url!r}: the port must be a number from 1 to 65535") from None
    query = dict(parse_qsl(parts.query, keep_blank_values=True))
    unknown = sorted(set(query) - set(QUERY_KEYS))
    if unknown:
        raise MountConfigError(f"{url!r}: unknown option(s) {unknown}: use {', '.join(QUERY_KEYS)}")
    timeout_s = DEFAULT_TIMEOUT_S
    if "timeout_s" in query:
        try:
            timeout_s = float(query["timeout_s"])
        except ValueError:
            timeout_s = -1.0
        if not 0 < timeout_s <= 120:
            raise MountConfigError(f"{url!r}: timeout_s must be a number of seconds in (0, 120]")
    profile = query.get("profile") or None
    return OnvifAddress(parts.hostname, port, unquote(parts.username or ""), profile, timeout_s)


def read_password(
    password_file: str | os.PathLike[str] | None = None, env: Mapping[str, str] | None = None
) -> str | None:
    """The camera's password: the first line of `password_file`, else $EYEVLA_ONVIF_PASSWORD, else None
    (a camera without authentication). A named file that cannot be read is an error, never a silent
    fall-back to no password."""
    if password_file is not None:
        path = Path(password_file)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise MountConfigError(
                f"--password-file {path}: {exc.strerror or exc}: give a readable file "
                f"holding the camera's password on its first line"
            ) from None
        lines = text.splitlines()
        if not lines or not lines[0]:
            raise MountConfigError(f"--password-file {path} is empty: write the password on its first line")
        return lines[0]
    value = (os.environ if env is None else env).get(PASSWORD_ENV)
    return value if value else None
