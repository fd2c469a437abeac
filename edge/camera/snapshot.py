"""A camera read one JPEG at a time over HTTP: an ONVIF camera's GetSnapshotUri, where no stream opens.

Each `read_latest` fetches a new snapshot (so every frame is exposed after the call began). HTTP Digest
auth with the camera's user and password where it asks for it (most ONVIF cameras), else Basic. A
failed fetch or an undecodable body is a `CameraError` naming the URL (never the password).
"""

from __future__ import annotations

import time
import urllib.error
import urllib.request

import cv2
import numpy as np

from edge.frames import DEFAULT_TIMEOUT_S, CameraError, Frame, FrameSource


class SnapshotCamera(FrameSource):
    """Frames from a snapshot URL (JPEG), fetched on every read."""

    def __init__(self, url: str, user: str = "", password: str | None = None, timeout_s: float = 5.0):
        self.url = url
        self.name = f"snapshot {url}"
        self.timeout_s = timeout_s
        handlers: list[urllib.request.BaseHandler] = []
        if user or password:
            passwords = urllib.request.HTTPPasswordMgrWithDefaultRealm()
            passwords.add_password(None, url, user, password or "")
            handlers += [
                urllib.request.HTTPDigestAuthHandler(passwords),
                urllib.request.HTTPBasicAuthHandler(passwords),
            ]
        self._opener = urllib.request.build_opener(*handlers)
        self._seq = 0
        self.read_latest()  # fail at open, not at the first look

    def read_latest(self, max_age_ms: float | None = None, timeout_s: float = DEFAULT_TIMEOUT_S) -> Frame:
        started = time.monotonic()
        try:
            with self._opener.open(self.url, timeout=min(self.timeout_s, timeout_s)) as reply:
                body = reply.read()
        except urllib.error.HTTPError as exc:
            raise CameraError(
                f"{self.name} answered HTTP {exc.code}: check the camera's user and password "
                f"and that snapshots are enabled"
            ) from None
        except (OSError, urllib.error.URLError) as exc:
            raise CameraError(
                f"{self.name} could not be fetched ({exc}): check the camera is reachable"
            ) from None
        image = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            raise CameraError(
                f"{self.name} sent {len(body)} bytes that are not an image (a JPEG was expected)"
            )
        self._seq += 1
        return Frame(image, started, self._seq)

    def read_fresh(self, timeout_s: float = DEFAULT_TIMEOUT_S) -> Frame:
        return self.read_latest(timeout_s=timeout_s)  # every fetch starts after the call began

    def close(self) -> None:
        pass
