"""Open a frame source from a camera spec: OpenCV, a still image, or the virtual PTZ camera.

    0, "2", "/dev/video0"               an OpenCV device (index or path)
    "clip.mp4", "rtsp://…", "http://…"  an OpenCV file or stream
    "v4l2src ! … ! appsink"             a GStreamer pipeline (any spec with " ! "): OpenCV's GStreamer
                                        backend where OpenCV has one, else GStreamer's own Python
                                        bindings (`edge.camera.gstreamer`)
    "still.png", "image:still.raw.jpg"  a still image file
    "sim:generate?seed=1", "sim:scene.png?hfov=58&units_per_x=85"   the virtual PTZ camera
    "sim:generate?pose_file=/tmp/pose.json"   ... posed by `eyevla-edge mock --pose-file` (another process)

This factory stands above what it builds (`edge.camera.capture`, `edge.sim.virtual_camera`), so the
sources themselves import no opener.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from edge.camera.capture import IMAGE_SUFFIXES, ImageFileSource, OpenCVCamera
from edge.camera.gstreamer import GstAppsinkCamera, opencv_has_gstreamer
from edge.frames import FrameSource
from edge.sim.virtual_camera import VirtualPTZCamera


# ---------------------------------------------------------------------------------- opening by spec
def open_camera(spec: int | str, pose_source: Callable[[], Any] | None = None, **options: Any) -> FrameSource:
    """Open a frame source from a spec (see the module docstring).

    `pose_source() -> (pan_deg, tilt_deg, zoom_units)` (or a `Pose`) is used by the virtual camera only.
    `options` go to the source's constructor (OpenCV: width, height, fps, fourcc, max_failures, …).
    """
    if isinstance(spec, bool) or not isinstance(spec, (int, str)):
        raise ValueError(f"camera spec {spec!r} must be an index, a path, a URL or 'sim:…'")
    if isinstance(spec, str):
        spec = spec.strip()
        if not spec:
            raise ValueError("camera spec is empty; use e.g. 0, /dev/video0, still.png or sim:generate")
    try:
        if isinstance(spec, str) and spec.startswith("sim:"):
            spec, pose_file = _split_pose_file(spec)
            if pose_file is not None:  # the mock's optics (backlash included) beat the firmware's count
                pose_source = _pose_file_source(pose_file)
            return VirtualPTZCamera.from_spec(spec, pose_source=pose_source, **options)
        if pose_source is not None:
            raise ValueError(f"pose_source is only used by the virtual camera, not by {spec!r}")
        if isinstance(spec, str) and spec.startswith("image:"):
            return ImageFileSource(spec[len("image:"):], **options)
        if isinstance(spec, str) and spec.isdigit():
            return OpenCVCamera(int(spec), **options)
        if isinstance(spec, str) and " ! " in spec and not opencv_has_gstreamer():
            return GstAppsinkCamera(spec, **options)
        if isinstance(spec, str) and Path(spec).suffix.lower() in IMAGE_SUFFIXES and " ! " not in spec \
                and "://" not in spec:
            return ImageFileSource(spec, **options)
        return OpenCVCamera(spec, **options)
    except TypeError as exc:  # an option the source does not take
        raise ValueError(f"camera {spec!r}: {exc}") from exc


def _split_pose_file(spec: str) -> tuple[str, str | None]:
    """`sim:…?pose_file=PATH&…` -> (the spec without it, PATH); (spec, None) without one."""
    from urllib.parse import parse_qsl, urlencode

    head, _, query = spec.partition("?")
    pairs = parse_qsl(query, keep_blank_values=True)
    paths = [v for k, v in pairs if k == "pose_file"]
    if not paths:
        return spec, None
    rest = urlencode([(k, v) for k, v in pairs if k != "pose_file"])
    return (f"{head}?{rest}" if rest else head), paths[-1]


def _pose_file_source(path: str) -> Callable[[], tuple[float, float, float]]:
    """A pose source reading the JSON pose that `eyevla-edge mock --pose-file` keeps up to date."""
    import json

    def pose() -> tuple[float, float, float]:
        try:
            data = json.loads(Path(path).read_text())
            return float(data["pan_deg"]), float(data["tilt_deg"]), float(data["zoom_units"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"pose_file {path} cannot be read ({exc}): start `eyevla-edge mock "
                             f"--pose-file {path}` first") from None
    return pose
