"""The picture of an ONVIF mount's profile: its RTSP stream, else its snapshots (a factory above both).

`--camera onvif` asks the profile for GetStreamUri and opens the stream through OpenCV (its FFmpeg
backend: RTSP over TCP, the camera's Basic or Digest challenge answered with the ONVIF user and
password); where that fails, GetSnapshotUri (one JPEG a read). `--camera onvif:snapshot` goes straight
to snapshots. The password is handed to the source that needs it and never shown: names, errors,
`stream_error` and the daemon's status carry the URL without it.
"""

from __future__ import annotations

from typing import Any

from edge.camera.capture import OpenCVCamera
from edge.camera.snapshot import SnapshotCamera
from edge.camera.stream_url import split_credentials
from edge.frames import CameraError, FrameSource


def open_onvif_camera(link: Any, password: str | None, prefer_stream: bool = True) -> FrameSource:
    """The camera of an ONVIF mount's profile. `link` is the mount's `OnvifLink` (its address gives the
    user and the request timeout, which also bounds opening the stream and each of its reads).

    A snapshot camera opened because the stream would not has `stream_error` set to why (else None);
    CameraError when neither opens, with both reasons."""
    address = link.address
    errors: list[str] = []
    if prefer_stream:
        try:
            uri = link.stream_uri()
        except Exception as exc:  # a camera without streams: snapshots below
            uri, errors = "", [f"GetStreamUri: {exc}"]
        if uri:
            shown_uri, user, secret = _credentials(uri, address.user, password)
            try:
                return OpenCVCamera(shown_uri, user=user, password=secret, stream_timeout_s=address.timeout_s,
                                    name=f"camera {shown_uri} (ONVIF stream)")
            except CameraError as exc:
                errors.append(str(exc))
        elif not errors:
            errors.append("GetStreamUri named no URI")
    try:
        snapshot = link.snapshot_uri()
    except Exception as exc:
        errors.append(f"GetSnapshotUri: {exc}")
        snapshot = ""
    if not snapshot:
        raise CameraError(f"{address.url} offers no picture this runtime can read ({'; '.join(errors)})")
    try:
        camera = SnapshotCamera(*_credentials(snapshot, address.user, password), address.timeout_s)
    except CameraError as exc:
        raise CameraError(f"{address.url} offers no picture this runtime can read "
                          f"({'; '.join([*errors, str(exc)])})") from None
    camera.stream_error = "; ".join(errors) or None  # type: ignore[attr-defined]
    return camera


def _credentials(uri: str, user: str, password: str | None) -> tuple[str, str, str | None]:
    """(uri without credentials, user, password): the ONVIF user's where one is set, else those that
    some cameras write into the URIs they hand out."""
    bare, in_user, in_password = split_credentials(uri)
    return (bare, user, password) if user else (bare, in_user, in_password)
