"""Frame sources: the OpenCV latest-frame reader on a real video file, still images, open_camera."""

from __future__ import annotations

import os
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from edge.camera.capture import ImageFileSource, OpenCVCamera
from edge.camera.open import open_camera
from edge.frames import CameraError, CameraLost, CameraTimeout, Frame, FrameSource
from edge.sim.virtual_camera import VirtualPTZCamera

FPS = 25
N_FRAMES = 20  # 0.8 s of video, played at its own rate


def _level(i: int) -> int:
    return 20 + 10 * i


def _write_video(path: Path) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (160, 120))
    assert writer.isOpened(), "OpenCV cannot write MJPG/AVI here"
    for i in range(N_FRAMES):
        frame = np.full((120, 160, 3), _level(i), np.uint8)
        cv2.putText(frame, str(i), (50, 80), cv2.FONT_HERSHEY_SIMPLEX, 1.5, (255, 255, 255), 3)
        writer.write(frame)
    writer.release()
    return path


def _wait_for(predicate, what: str, timeout_s: float = 10.0):
    """Poll `predicate` until it returns a truthy value (a state change on the reader thread)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


def _frame_or_none(cam: OpenCVCamera, after_seq: int = 0):
    try:
        frame = cam.read_latest(timeout_s=0.05)
    except CameraError:
        return None
    return frame if frame.seq > after_seq else None


@pytest.fixture
def video(tmp_path) -> Path:
    return _write_video(tmp_path / "clip.avi")


def test_reads_the_latest_frame_of_a_video_file(video):
    with OpenCVCamera(str(video), max_failures=3, reconnect_interval_s=0.05) as cam:
        first = cam.read_latest(timeout_s=5)
        assert first.size == (160, 120) and first.image.dtype == np.uint8
        assert cam.frame_size == (160, 120)
        later = _wait_for(lambda: _frame_or_none(cam, first.seq + 3), "later frames")
        # Background reading keeps only the newest frame: its content is a frame of the file, later
        # than the first one we got.
        levels = [_level(i) for i in range(N_FRAMES)]
        first_level = min(levels, key=lambda v: abs(v - np.median(first.image)))
        later_level = min(levels, key=lambda v: abs(v - np.median(later.image)))
        assert abs(np.median(later.image) - later_level) < 4
        assert later_level > first_level
        assert later.timestamp_s > first.timestamp_s
        assert cam.read_latest(max_age_ms=10_000).seq >= later.seq


def test_stale_frame_is_refused_with_a_timeout(video):
    with OpenCVCamera(str(video), max_failures=1000, reconnect_interval_s=0.05) as cam:
        cam.read_latest(timeout_s=5)
        # After the file ends, no frame arrives; failures are still under the bound, so: timeout.
        _wait_for(lambda: cam.read_latest().age_ms > 200, "the file to end")
        with pytest.raises(CameraTimeout, match=r"no frame newer than 50 ms within 0.1 s"):
            cam.read_latest(max_age_ms=50, timeout_s=0.1)


def test_bounded_failures_then_clear_error_then_reconnect(video):
    moved = video.with_name("away.avi")
    cam = OpenCVCamera(str(video), max_failures=3, reconnect_interval_s=0.05)
    try:
        video.rename(moved)  # the open file keeps playing to its end; reopening it will then fail
        first = cam.read_latest(timeout_s=5)
        _wait_for(lambda: cam.lost, "the camera to be marked lost")
        with pytest.raises(CameraLost, match=r"clip\.avi.*3 consecutive reads failed.*check the path"):
            cam.read_latest(timeout_s=1)
        assert cam.reconnects == 0
        moved.rename(video)  # the camera comes back
        again = _wait_for(lambda: _frame_or_none(cam, first.seq), "frames after the reconnect")
        assert again.seq > first.seq and cam.reconnects >= 1 and not cam.lost
    finally:
        cam.close()
    with pytest.raises(CameraError, match="closed"):
        cam.read_latest()


def test_missing_device_is_a_clear_error(tmp_path):
    with pytest.raises(CameraError, match=r"could not open camera '/dev/video-missing'.*v4l2-ctl"):
        OpenCVCamera("/dev/video-missing")
    with pytest.raises(CameraError, match=r"could not open .*nothing\.mp4.*check the path"):
        open_camera(str(tmp_path / "nothing.mp4"))


@pytest.mark.parametrize(("kwargs", "match"), [({"max_failures": 0}, "max_failures"),
                                               ({"fourcc": "MJPEG"}, "4 characters"),
                                               ({"reconnect_interval_s": 0}, "reconnect_interval_s")])
def test_bad_settings_are_refused(video, kwargs, match):
    with pytest.raises(ValueError, match=match):
        OpenCVCamera(str(video), **kwargs)


def test_image_file_source(tmp_path):
    path = tmp_path / "still.png"
    cv2.imwrite(str(path), np.full((30, 40, 3), 77, np.uint8))
    with open_camera(str(path)) as cam:
        assert isinstance(cam, ImageFileSource)
        a, b = cam.read_latest(), cam.read_latest(max_age_ms=1)
        assert a.size == (40, 30) and (a.image == 77).all()
        assert b.seq == a.seq + 1 and b.timestamp_s >= a.timestamp_s
    raw = tmp_path / "still.data"
    raw.write_bytes(path.read_bytes())
    assert (open_camera(f"image:{raw}").read() == 77).all()


@pytest.mark.parametrize("content", [b"", b"\x89PNG\r\n\x1a\n\x00\x00garbage", b"hello"])
def test_broken_image_file_is_a_clear_error(tmp_path, content):
    path = tmp_path / "broken.jpg"
    path.write_bytes(content)
    with pytest.raises(CameraError, match=r"image file .*broken\.jpg could not be decoded.*PNG or JPEG"):
        open_camera(str(path))
    with pytest.raises(CameraError, match="does not exist"):
        open_camera(str(tmp_path / "missing.png"))


def test_open_camera_dispatch_and_errors(tmp_path):
    assert isinstance(open_camera("sim:generate?seed=2&objects=2&scene_scale=0.5"), VirtualPTZCamera)
    for bad in ["", "   ", None, 1.5, True]:
        with pytest.raises(ValueError, match="camera spec"):
            open_camera(bad)
    path = tmp_path / "x.png"
    cv2.imwrite(str(path), np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(ValueError, match="pose_source is only used by the virtual camera"):
        open_camera(str(path), pose_source=lambda: (0, 0, 0))
    with pytest.raises(ValueError, match=r"camera '.*x\.png'.*unexpected keyword.*width"):
        open_camera(str(path), width=640)


class _HeldFrameSource(FrameSource):
    """A reader holding one frame captured before any call (like a camera that stopped streaming)."""

    def __init__(self, captured_s: float):
        self.frame = Frame(np.zeros((4, 4, 3), np.uint8), captured_s, 1)

    def read_latest(self, max_age_ms=None, timeout_s=2.0):
        return self.frame


def test_read_fresh_waits_for_a_frame_captured_after_the_call(video):
    held = _HeldFrameSource(time.monotonic() - 0.01)  # 10 ms old: "fresh" by age, but predates the call
    with pytest.raises(CameraTimeout, match="no frame captured after the request"):
        held.read_fresh(timeout_s=0.05)
    with OpenCVCamera(str(video), max_failures=3, reconnect_interval_s=0.05) as cam:
        asked = time.monotonic()
        assert cam.read_fresh(timeout_s=5).timestamp_s >= asked
    path = Path(video).with_suffix(".png")
    cv2.imwrite(str(path), np.zeros((8, 8, 3), np.uint8))
    asked = time.monotonic()
    assert ImageFileSource(path).read_fresh().timestamp_s >= asked


def test_a_camera_that_does_not_open_writes_no_opencv_lines_into_the_log():
    """OpenCV's own "[ WARN:0@0.1] global cap_v4l.cpp…" lines would break the key=value log: silenced,
    and the error says how to see them (OPENCV_LOG_LEVEL, which wins where it is set)."""
    import subprocess
    import sys

    code = ("from edge.camera.capture import OpenCVCamera\n"
            "from edge.frames import CameraError\n"
            "try:\n    OpenCVCamera(97)\nexcept CameraError as exc:\n    print(exc)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          env={k: v for k, v in os.environ.items() if k != "OPENCV_LOG_LEVEL"})
    assert "could not open camera index 97" in done.stdout and "OPENCV_LOG_LEVEL" in done.stdout
    assert "WARN" not in done.stderr and "[" not in done.stderr, done.stderr
    loud = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "OPENCV_LOG_LEVEL": "WARNING"})
    assert "could not open camera index 97" in loud.stdout  # the user's level is kept (lines or not)
