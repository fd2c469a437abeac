"""Real frame sources: an OpenCV capture (device, file, URL, GStreamer pipeline) and a still image file.

The OpenCV source reads on a background thread that keeps only the latest frame (behind a lock and a
condition), so a decision never gets a stale buffered frame. After `max_failures` consecutive failed
reads the source is marked lost: `read_latest` raises `CameraLost` until a reconnect (retried every
`reconnect_interval_s`) brings frames back. A network stream (RTSP, HTTP) is bounded in time as well:
opening it, and each read, may take `stream_timeout_s`; a read that runs out of it marks the stream
lost at once (a camera that hangs sends nothing, so counting failures would wait N timeouts). Its
user and password are kept apart from the URL that is shown (`edge.camera.stream_url`).
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path
from typing import Any

import cv2

from edge.camera.gstreamer import opencv_has_gstreamer
from edge.camera.latest import LatestFrame, ReaderThreadSource
from edge.camera.stream_url import is_network_url, redact, split_credentials, with_credentials
from edge.frames import DEFAULT_TIMEOUT_S, CameraError, CameraLost, Frame, FrameSource

_OPENCV_LOG_LOCK = threading.Lock()  # OpenCV's log level is one for the process
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".pgm", ".ppm")


# ---------------------------------------------------------------------------------- still image
class ImageFileSource(FrameSource):
    """A still frame from an image file; every read returns it with a fresh timestamp."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.name = f"image file {self.path}"
        if not self.path.is_file():
            raise CameraError(f"{self.name} does not exist; give the path of a PNG or JPEG image")
        image = cv2.imread(str(self.path), cv2.IMREAD_COLOR)
        if image is None:
            raise CameraError(f"{self.name} could not be decoded (corrupt, empty or not an image); "
                              f"re-save it as PNG or JPEG")
        self.image = image
        self._seq = 0

    def read_latest(self, max_age_ms: float | None = None, timeout_s: float = DEFAULT_TIMEOUT_S) -> Frame:
        self._seq += 1
        return Frame(self.image, time.monotonic(), self._seq)


# ---------------------------------------------------------------------------------- OpenCV capture
OPENCV_LOG_HINT = "OPENCV_LOG_LEVEL=WARNING shows OpenCV's own messages"


def quiet_opencv_log() -> None:
    """Silence OpenCV's C++ log ("[ WARN:0@0.233] global cap_v4l.cpp:915 open VIDEOIO…"): it writes
    straight to stderr and breaks the daemon's key=value lines, and a camera that fails raises
    CameraError with the fix instead. OPENCV_LOG_LEVEL, where the user set it, wins."""
    if "OPENCV_LOG_LEVEL" not in os.environ:
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)


def _describe(source: int | str) -> str:
    return f"camera index {source}" if isinstance(source, int) else f"camera {redact(source)!r}"


def _open_fix(source: int | str) -> str:
    if isinstance(source, int) or str(source).startswith("/dev/"):
        return ("check it is plugged in and that this user may read it (group 'video'); "
                "list devices with `v4l2-ctl --list-devices`")
    if " ! " in str(source):
        if not opencv_has_gstreamer():
            return ("this OpenCV was built without GStreamer (`cv2.getBuildInformation()`); open the "
                    "pipeline through edge.camera.open_camera, which runs it with GStreamer's own bindings")
        return "check the GStreamer pipeline ends in appsink; try it with `gst-launch-1.0`"
    if "://" in str(source):
        return "check the URL, the network and the credentials"
    return "check the path exists and is a video OpenCV can decode"


class OpenCVCamera(ReaderThreadSource):
    """An OpenCV `VideoCapture` read on a background thread that keeps only the latest frame.

    `source`: device index, device path, video file, RTSP/HTTP URL or GStreamer pipeline. `width`,
    `height`, `fps`, `fourcc` are requested from the device (it may pick others; see `frame_size`).
    A video file is paced at its own frame rate when `pace` is true (default for files) and does not
    loop: at its end the reads fail like an unplugged camera's. `max_failures` consecutive failed reads
    mark the source lost; it then reopens every `reconnect_interval_s` until frames come back.
    `backend`: a cv2.CAP_* API preference (default: GStreamer for pipelines, else automatic).
    A network URL's `user` and `password` (or the ones written in it) are used only to open it; `source`
    and `name` never hold the password. `stream_timeout_s` bounds opening a network stream and each read.
    """

    def __init__(self, source: int | str, *, width: int | None = None, height: int | None = None,
                 fps: float | None = None, fourcc: str | None = None, max_failures: int = 10,
                 reconnect_interval_s: float = 1.0, pace: bool | None = None, backend: int | None = None,
                 name: str | None = None, user: str = "", password: str | None = None,
                 stream_timeout_s: float = 10.0):
        if max_failures < 1:
            raise ValueError(f"max_failures = {max_failures} must be >= 1")
        if reconnect_interval_s <= 0:
            raise ValueError(f"reconnect_interval_s = {reconnect_interval_s} must be > 0")
        if fourcc is not None and len(fourcc) != 4:
            raise ValueError(f"fourcc {fourcc!r} must be 4 characters, e.g. 'MJPG' or 'YUYV'")
        if stream_timeout_s <= 0:
            raise ValueError(f"stream_timeout_s = {stream_timeout_s} must be > 0")
        self._stream = is_network_url(source)
        self._credentials: tuple[str, str | None] = (user, password)
        if self._stream:
            source, in_user, in_password = split_credentials(str(source))
            self._credentials = (user or in_user, password if password is not None else in_password)
        elif user or password is not None:
            raise ValueError(f"{_describe(source)}: a user and password are only for a network stream URL")
        self.source = source  # never with the password: errors, names and logs show this one
        self.stream_timeout_s = stream_timeout_s
        self.name = name or _describe(source)
        self.settings = {"width": width, "height": height, "fps": fps, "fourcc": fourcc}
        self.max_failures = max_failures
        self.reconnect_interval_s = reconnect_interval_s
        self._is_file = isinstance(source, str) and Path(source).is_file()
        self.pace = self._is_file if pace is None else pace
        if backend is None:  # a pipeline string needs the GStreamer backend; anything else: auto
            backend = cv2.CAP_GSTREAMER if isinstance(source, str) and " ! " in source else cv2.CAP_ANY
        self.backend = backend
        self._frames = LatestFrame(self.name)
        self._timeout_hint = f"is the camera streaming? {_open_fix(source)}"
        self._stop = threading.Event()
        self.reconnects = 0
        quiet_opencv_log()
        self._cap = self._open()
        if self._cap is None:
            raise CameraError(f"could not open {self.name}: {_open_fix(source)} ({OPENCV_LOG_HINT})")
        self._thread = threading.Thread(target=self._run, name=f"camera-reader {self.name}", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ device handling
    def _open(self) -> Any:
        cap = self._open_stream() if self._stream else cv2.VideoCapture(self.source, self.backend)
        if not cap.isOpened():
            cap.release()
            return None
        w, h, fps, fourcc = (self.settings[k] for k in ("width", "height", "fps", "fourcc"))
        if fourcc:
            cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*fourcc))
        if w:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, w)
        if h:
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, h)
        if fps:
            cap.set(cv2.CAP_PROP_FPS, fps)
        self._size = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        file_fps = cap.get(cv2.CAP_PROP_FPS)
        self._period_s = 1.0 / file_fps if file_fps and 0 < file_fps < 1000 else 1.0 / 30.0
        return cap

    def _open_stream(self) -> Any:
        """A network stream, with the timeouts FFmpeg honours; with credentials, OpenCV's log is off
        meanwhile: OPENCV_VIDEOIO_DEBUG would print the URL they are in ("trying capture filename=…")."""
        timeout_ms = int(self.stream_timeout_s * 1000)
        params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, timeout_ms, cv2.CAP_PROP_READ_TIMEOUT_MSEC, timeout_ms]
        url = with_credentials(str(self.source), *self._credentials)
        if url == self.source:
            return cv2.VideoCapture(url, self.backend, params)
        with _OPENCV_LOG_LOCK:
            before = cv2.utils.logging.getLogLevel()
            cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
            try:
                return cv2.VideoCapture(url, self.backend, params)
            finally:
                cv2.utils.logging.setLogLevel(before)

    def _run(self) -> None:
        try:
            self._read_loop()
        except Exception as exc:  # a crash must surface at the reader, not as silent timeouts
            self._frames.fail(CameraError(f"{self.name}: the reader thread failed ({type(exc).__name__}: "
                                          f"{exc}); close and reopen the camera"))
        finally:
            if self._cap is not None:
                self._cap.release()
                self._cap = None

    def _read_loop(self) -> None:
        """The reader thread: read, keep the newest frame, count failures, reconnect. No other logic."""
        failures = 0
        next_due = time.monotonic()
        while not self._stop.is_set():
            if self._cap is None:
                if self._stop.wait(self.reconnect_interval_s):
                    break
                self._cap = self._open()
                if self._cap is not None:
                    self.reconnects += 1
                    failures = 0
                continue
            started = time.monotonic()
            ok, image = self._cap.read()
            if ok and image is not None and image.size:
                failures = 0
                self._frames.publish(image)
                if self.pace:  # play a file at its frame rate, not as fast as it decodes
                    next_due = max(next_due + self._period_s, time.monotonic() - self._period_s)
                    self._stop.wait(max(0.0, next_due - time.monotonic()))
                continue
            failures += 1
            hung = self._stream and time.monotonic() - started >= 0.9 * self.stream_timeout_s
            if hung or failures >= self.max_failures:  # a hang is lost now, not after N more timeouts
                what = (f"no frame for {self.stream_timeout_s:g} s" if hung
                        else f"{failures} consecutive reads failed")
                self._frames.fail(CameraLost(
                    f"{self.name}: {what}; the camera is lost (retrying every "
                    f"{self.reconnect_interval_s:g} s): {_open_fix(self.source)}"))
                self._cap.release()
                self._cap = None
            else:
                self._stop.wait(0.01)

    # ------------------------------------------------------------------ API
    @property
    def frame_size(self) -> tuple[int, int]:
        """(width, height) pixels the device delivers (what it granted, not what was asked)."""
        return self._size
