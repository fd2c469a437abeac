"""GStreamer pipelines without a GStreamer-enabled OpenCV: PyGObject's Gst and an appsink.

On a Jetson the camera is a CSI sensor read through GStreamer (`nvarguscamerasrc ! nvvidconv !
video/x-raw,format=BGRx ! videoconvert ! video/x-raw,format=BGR ! appsink`). The `opencv-python-headless`
wheel that the device install pulls is built without GStreamer, so `cv2.VideoCapture(pipeline)` can never
open such a pipeline. This source runs the pipeline with GStreamer's own Python bindings (PyGObject,
`gi`), which every distribution packages (`python3-gi gir1.2-gstreamer-1.0 gir1.2-gst-plugins-base-1.0`).

Where the venv itself cannot import `gi` (a venv made without `--system-site-packages`), the distribution's
copy is loaded when it was built for this Python version (`find_system_gi`), and nothing else of the
system's site-packages comes along. Reads run on a background thread that keeps only the latest frame,
like `edge.camera.capture.OpenCVCamera`; an error or end of stream marks the source lost and the pipeline
is restarted every `reconnect_interval_s`.
"""

from __future__ import annotations

import importlib.util
import sys
import sysconfig
import threading
from pathlib import Path
from typing import Any

import numpy as np

from edge.camera.latest import LatestFrame, ReaderThreadSource
from edge.frames import CameraError, CameraLost

SYSTEM_SITE_DIRS = ("/usr/lib/python3/dist-packages", f"/usr/lib/python{sys.version_info[0]}."
                    f"{sys.version_info[1]}/site-packages", "/usr/lib64/python3/site-packages")
INSTALL_HINT = ("install GStreamer's Python bindings from the system packages (Debian/Ubuntu/JetPack: "
                "`sudo apt install python3-gi gir1.2-gstreamer-1.0 gir1.2-gst-plugins-base-1.0 "
                "gstreamer1.0-plugins-base`) and make the venv with the system Python "
                "(`python3 -m venv --system-site-packages`), or use JetPack's OpenCV built with GStreamer")
# appsink caps format -> how to make BGR of it
_CONVERSIONS = {"BGR": (3, None), "BGRx": (4, "drop4"), "BGRA": (4, "drop4"), "RGB": (3, "rgb"),
                "RGBx": (4, "rgb4"), "RGBA": (4, "rgb4"), "GRAY8": (1, "gray")}


def opencv_has_gstreamer() -> bool:
    """Whether the installed OpenCV was built with GStreamer (its build information says YES)."""
    import cv2

    for line in cv2.getBuildInformation().splitlines():
        if line.strip().startswith("GStreamer:"):
            return "YES" in line.split(":", 1)[1]
    return False


def find_system_gi() -> Path | None:
    """The distribution's `gi` package if its compiled part fits this Python (same major.minor)."""
    suffix = sysconfig.get_config_var("EXT_SUFFIX") or ".so"
    for site in SYSTEM_SITE_DIRS:
        package = Path(site) / "gi"
        if (package / "__init__.py").is_file() and (package / f"_gi{suffix}").is_file():
            return package
    return None


def import_gst() -> Any:
    """GStreamer's `Gst` module, initialised; CameraError with what to install when it cannot be had."""
    if "gi" not in sys.modules:
        try:
            import gi  # a venv with --system-site-packages, or PyGObject from PyPI
        except ImportError:
            package = find_system_gi()
            if package is None:
                raise CameraError(f"GStreamer pipelines need GStreamer's Python bindings (gi), which this "
                                  f"Python cannot import: {INSTALL_HINT}") from None
            spec = importlib.util.spec_from_file_location("gi", package / "__init__.py",
                                                          submodule_search_locations=[str(package)])
            module = importlib.util.module_from_spec(spec)
            sys.modules["gi"] = module
            try:
                spec.loader.exec_module(module)
            except Exception as exc:
                del sys.modules["gi"]
                raise CameraError(f"the system's gi at {package} does not load in this Python ({exc}): "
                                  f"{INSTALL_HINT}") from exc
    import gi

    try:
        gi.require_version("Gst", "1.0")
        from gi.repository import Gst
    except (ValueError, ImportError) as exc:
        raise CameraError(f"GStreamer's introspection data (Gst 1.0) is missing ({exc}): "
                          f"{INSTALL_HINT}") from exc
    if not Gst.is_initialized():
        Gst.init(None)
    return Gst


def _to_bgr(data: bytes, width: int, height: int, stride: int, fmt: str) -> np.ndarray:
    channels, how = _CONVERSIONS[fmt]
    rows = np.frombuffer(data, np.uint8)[:stride * height].reshape(height, stride)
    pixels = rows[:, :width * channels].reshape(height, width, channels)
    if how is None:
        return pixels.copy()
    if how == "drop4":
        return np.ascontiguousarray(pixels[:, :, :3])
    if how == "rgb":
        return np.ascontiguousarray(pixels[:, :, ::-1])
    if how == "rgb4":
        return np.ascontiguousarray(pixels[:, :, 2::-1])
    return np.repeat(pixels, 3, axis=2)  # GRAY8


class GstAppsinkCamera(ReaderThreadSource):
    """A GStreamer pipeline ending in `appsink`, run with PyGObject; keeps only the latest frame.

    The appsink delivers BGR (also BGRx/BGRA/RGB/RGBx/RGBA/GRAY8, converted here); end the pipeline
    with `videoconvert ! video/x-raw,format=BGR ! appsink` to be sure. `max_failures` x 0.5 s without a
    sample, a pipeline error or the end of the stream mark the source lost; it restarts every
    `reconnect_interval_s` until frames come back.
    """

    _timeout_hint = "is the source streaming? try the pipeline with `gst-launch-1.0`"

    def __init__(self, pipeline: str, *, max_failures: int = 10, reconnect_interval_s: float = 1.0):
        if max_failures < 1:
            raise ValueError(f"max_failures = {max_failures} must be >= 1")
        if reconnect_interval_s <= 0:
            raise ValueError(f"reconnect_interval_s = {reconnect_interval_s} must be > 0")
        if "appsink" not in pipeline:
            raise CameraError(f"GStreamer pipeline {pipeline!r} must end in appsink (e.g. '… ! videoconvert "
                              f"! video/x-raw,format=BGR ! appsink')")
        self._gst = import_gst()
        self.pipeline_text = pipeline
        self.name = f"GStreamer pipeline {pipeline!r}"
        self.max_failures = max_failures
        self.reconnect_interval_s = reconnect_interval_s
        self.reconnects = 0
        self._frames = LatestFrame(self.name)
        self._size = (0, 0)
        self._stop = threading.Event()
        self._pipeline, self._sink = self._start()  # CameraError here: a pipeline that cannot start
        self._thread = threading.Thread(target=self._run, name=f"camera-reader {self.name}", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ pipeline handling
    def _start(self) -> tuple[Any, Any]:
        Gst = self._gst
        try:
            pipeline = Gst.parse_launch(self.pipeline_text)
        except Exception as exc:  # GLib.Error: an unknown element, bad caps syntax
            raise CameraError(f"{self.name} does not parse ({exc}); check the element names "
                              f"(`gst-inspect-1.0 NAME`) and try it with `gst-launch-1.0`") from exc
        sink = self._find_appsink(pipeline)
        sink.set_property("max-buffers", 1)  # keep only the newest frame; `sync` stays as the pipeline
        sink.set_property("drop", True)      # says (true: a file or test source plays at its frame rate)
        if pipeline.set_state(Gst.State.PLAYING) == Gst.StateChangeReturn.FAILURE:
            message = self._bus_error(pipeline) or "the pipeline refused to start"
            pipeline.set_state(Gst.State.NULL)
            raise CameraError(f"could not start {self.name}: {message}; check the device exists and is "
                              f"free, and try the pipeline with `gst-launch-1.0`")
        return pipeline, sink

    def _find_appsink(self, pipeline: Any) -> Any:
        iterator = pipeline.iterate_sinks()
        while True:
            ok, element = iterator.next()
            if ok != self._gst.IteratorResult.OK:
                break
            if element.get_factory() is not None and element.get_factory().get_name() == "appsink":
                return element
        pipeline.set_state(self._gst.State.NULL)
        raise CameraError(f"{self.name} has no appsink element; end it in '! appsink'")

    def _bus_error(self, pipeline: Any) -> str | None:
        Gst = self._gst
        message = pipeline.get_bus().timed_pop_filtered(0, Gst.MessageType.ERROR | Gst.MessageType.EOS)
        if message is None:
            return None
        if message.type == Gst.MessageType.EOS:
            return "end of stream"
        error, debug = message.parse_error()
        return f"{error.message}" + (f" ({debug.splitlines()[0]})" if debug else "")

    def _stop_pipeline(self) -> None:
        if self._pipeline is not None:
            self._pipeline.set_state(self._gst.State.NULL)
        self._pipeline = self._sink = None

    def _run(self) -> None:
        try:
            self._read_loop()
        except Exception as exc:  # a crash must surface at the reader, not as silent timeouts
            self._frames.fail(CameraError(f"{self.name}: the reader thread failed ({type(exc).__name__}: "
                                          f"{exc}); close and reopen the camera"))
        finally:
            self._stop_pipeline()

    def _read_loop(self) -> None:
        failures = 0
        while not self._stop.is_set():
            if self._pipeline is None:
                if self._stop.wait(self.reconnect_interval_s):
                    break
                try:
                    self._pipeline, self._sink = self._start()
                except CameraError:
                    continue
                self.reconnects += 1
                failures = 0
                continue
            sample = self._sink.emit("try-pull-sample", 500_000_000)  # 0.5 s, in ns
            problem = self._bus_error(self._pipeline)
            if sample is None and problem is None and self._sink.get_property("eos"):
                problem = "end of stream"  # appsink saw it; the bus message may not be posted yet
            if sample is not None:
                self._frames.publish(self._image(sample))
                failures = 0
            else:
                failures += 1
            if problem is not None or failures >= self.max_failures:
                why = problem or f"no frame for {failures * 0.5:g} s"
                self._frames.fail(CameraLost(f"{self.name}: {why}; the camera is lost (restarting every "
                                             f"{self.reconnect_interval_s:g} s)"))
                self._stop_pipeline()

    def _image(self, sample: Any) -> np.ndarray:
        caps = sample.get_caps().get_structure(0)
        fmt = caps.get_value("format")
        width, height = caps.get_value("width"), caps.get_value("height")
        if fmt not in _CONVERSIONS:
            raise CameraError(f"{self.name} delivers {fmt} frames; add 'videoconvert ! "
                              f"video/x-raw,format=BGR' before appsink")
        buffer = sample.get_buffer()
        ok, info = buffer.map(self._gst.MapFlags.READ)
        if not ok:
            raise CameraError(f"{self.name}: a buffer could not be read")
        try:
            channels = _CONVERSIONS[fmt][0]
            stride = len(info.data) // height if height else width * channels
            image = _to_bgr(bytes(info.data), width, height, max(stride, width * channels), fmt)
        finally:
            buffer.unmap(info)
        self._size = (width, height)
        return image

    # ------------------------------------------------------------------ API
    @property
    def frame_size(self) -> tuple[int, int]:
        """(width, height) of the last frame delivered ((0, 0) before the first)."""
        return self._size
