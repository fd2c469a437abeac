"""GStreamer pipelines through GStreamer's own Python bindings (edge.camera.gstreamer), for real:
videotestsrc pipelines run by the installed GStreamer, read through the daemon's camera layer
(`edge.camera.open.open_camera`). .ci/run installs GStreamer and PyGObject from the distribution's
packages; where they are missing these tests skip and say so.

Not collected by the main run: tests/edge/camera/test_gstreamer.py runs this file in a child
interpreter, because libgstreamer and torch's ONNX exporter crash one process that loads both (measured:
SIGSEGV/SIGABRT in torch.onnx.export after Gst.init). The device side never loads torch."""

from __future__ import annotations

import time

import numpy as np
import pytest

from edge.camera.gstreamer import GstAppsinkCamera, _to_bgr, import_gst, opencv_has_gstreamer
from edge.camera.open import open_camera
from edge.frames import CameraError, CameraLost


def _gst_or_skip():
    try:
        return import_gst()
    except CameraError as exc:
        pytest.skip(f"GStreamer's Python bindings are not installed here ({exc})")


def test_a_videotestsrc_pipeline_gives_frames_through_the_camera_layer():
    _gst_or_skip()
    spec = ("videotestsrc pattern=smpte ! video/x-raw,width=320,height=240,framerate=30/1 ! videoconvert "
            "! video/x-raw,format=BGR ! appsink")
    camera = open_camera(spec)
    try:
        if not opencv_has_gstreamer():  # the wheel's OpenCV: the bindings' path must have been taken
            assert isinstance(camera, GstAppsinkCamera)
        first = camera.read_fresh(timeout_s=10)
        assert first.image.shape == (240, 320, 3) and first.image.dtype == np.uint8
        # SMPTE bars: the top-left bar is light grey-white (B, G, R all high), the next yellow (B low)
        assert first.image[10, 10].min() > 150 and first.image[10, 60, 0] < 60 < first.image[10, 60, 2]
        second = camera.read_fresh(timeout_s=10)
        assert second.seq > first.seq and camera.frame_size == (320, 240)
    finally:
        camera.close()
    with pytest.raises(CameraError, match="closed"):
        camera.read_latest()


def test_rgb_frames_are_converted_to_bgr():
    _gst_or_skip()
    spec = ("videotestsrc pattern=red ! video/x-raw,format=RGBx,width=64,height=48,framerate=30/1 "
            "! appsink")
    with GstAppsinkCamera(spec) as camera:
        image = camera.read_fresh(timeout_s=10).image
    assert image.shape == (48, 64, 3) and image[0, 0].tolist() == [0, 0, 255]  # red, in BGR order


def test_end_of_stream_marks_the_camera_lost_and_it_restarts():
    _gst_or_skip()
    spec = "videotestsrc num-buffers=3 ! video/x-raw,format=BGR,width=32,height=24,framerate=30/1 ! appsink"
    camera = GstAppsinkCamera(spec, reconnect_interval_s=1.0)  # lost for 1 s: long enough to see
    try:
        camera.read_fresh(timeout_s=10)
        deadline = time.monotonic() + 10
        while not camera.lost and time.monotonic() < deadline:
            time.sleep(0.02)
        assert camera.lost
        with pytest.raises(CameraLost, match="end of stream"):
            camera.read_latest(timeout_s=0.1)
        while camera.reconnects == 0 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert camera.reconnects >= 1  # restarted: frames come again
    finally:
        camera.close()


@pytest.mark.parametrize(("spec", "message"), [
    ("nosuchelement ! appsink", "does not parse"),
    ("videotestsrc ! fakesink", "must end in appsink"),
])
def test_bad_pipelines_get_one_clear_error(spec, message):
    _gst_or_skip()
    with pytest.raises(CameraError, match=message):
        GstAppsinkCamera(spec)


def test_stride_padding_is_dropped():
    rows = np.arange(2 * 8, dtype=np.uint8).reshape(2, 8)  # 2 rows of 2 BGR pixels + 2 padding bytes
    image = _to_bgr(rows.tobytes(), width=2, height=2, stride=8, fmt="BGR")
    assert image.tolist() == [[[0, 1, 2], [3, 4, 5]], [[8, 9, 10], [11, 12, 13]]]
