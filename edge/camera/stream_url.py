"""Credentials of a stream URL (`rtsp://user:password@host/path`): kept apart from the URL that is shown.

FFmpeg's RTSP demuxer (OpenCV's FFmpeg backend) takes a camera's user and password only from the URL
it opens, and answers the camera's Basic or Digest challenge with them itself. So the capture layer
holds the URL without them (`split_credentials`), shows only that one, and adds them back
(`with_credentials`, percent-encoded) just for `cv2.VideoCapture`. `redact` hides a password in any
text that may hold such a URL (a camera spec in a log line).
"""

from __future__ import annotations

import re
from urllib.parse import quote, unquote, urlsplit, urlunsplit

_USERINFO = re.compile(r"(\b[a-zA-Z][a-zA-Z0-9+.-]*://[^/@\s:]*):[^/\s]*@")  # to the last @ of the host part


def is_network_url(source: object) -> bool:
    """Whether a camera source is a URL read over the network (rtsp://, http://, …; not a pipeline)."""
    return isinstance(source, str) and "://" in source and " ! " not in source \
        and not source.lower().startswith("file://")


def split_credentials(url: str) -> tuple[str, str, str | None]:
    """(the URL without user and password, user, password or None); a URL without them is kept as is."""
    parts = urlsplit(url)
    if parts.username is None and parts.password is None:
        return url, "", None
    host = parts.netloc.rpartition("@")[2]
    password = None if parts.password is None else unquote(parts.password)
    return urlunsplit(parts._replace(netloc=host)), unquote(parts.username or ""), password


def with_credentials(url: str, user: str, password: str | None) -> str:
    """`url` with `user:password@` in it, both percent-encoded (a password may hold `@`, `:` or `/`)."""
    if not user and password is None:
        return url
    parts = urlsplit(url)
    secret = "" if password is None else ":" + quote(password, safe="")
    return urlunsplit(parts._replace(netloc=f"{quote(user, safe='')}{secret}@{parts.netloc}"))


def redact(text: str) -> str:
    """`text` with the password of every URL in it replaced by `***`."""
    return _USERINFO.sub(r"\1:***@", text)
