"""Open a frame source from a camera spec: OpenCV, a still image, or the virtual PTZ camera.

    0, "2", "/dev/video0"               an OpenCV device (index or path)
    "clip.mp4", "rtsp://…", "http://…"  an OpenCV file or stream
    "v4l2src ! … ! appsink"             a GStreamer pipeline (any spec with " ! ")
    "still.png", "image:still.raw.jpg"  a still image file
    "sim:generate?seed=1", "sim:scene.png?hfov=58&units_per_x=85"   the virtual PTZ camera

This factory stands above what it builds (`edge.camera.capture`, `edge.sim.virtual_camera`), so the
sources themselves import no opener.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from edge.camera.capture import IMAGE_SUFFIXES, ImageFileSource, OpenCVCamera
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
            return VirtualPTZCamera.from_spec(spec, pose_source=pose_source, **options)
        if pose_source is not None:
            raise ValueError(f"pose_source is only used by the virtual camera, not by {spec!r}")
        if isinstance(spec, str) and spec.startswith("image:"):
            return ImageFileSource(spec[len("image:"):], **options)
        if isinstance(spec, str) and spec.isdigit():
            return OpenCVCamera(int(spec), **options)
        if isinstance(spec, str) and Path(spec).suffix.lower() in IMAGE_SUFFIXES and " ! " not in spec \
                and "://" not in spec:
            return ImageFileSource(spec, **options)
        return OpenCVCamera(spec, **options)
    except TypeError as exc:  # an option the source does not take
        raise ValueError(f"camera {spec!r}: {exc}") from exc
