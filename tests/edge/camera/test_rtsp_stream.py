"""An RTSP stream through the capture layer (OpenCV's FFmpeg backend) from the mock RTSP server on
loopback (`firmware_bridge.mock.rtsp_server`, RTP/JPEG over TCP, Digest auth): frames arrive and
follow the picture; a stream that dies or hangs is lost, with a clear error, and comes back; a URI that
does not answer fails within its timeout; the password is never shown, not even in OpenCV's debug log."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from test_camera import _wait_for

from edge.camera.capture import OpenCVCamera
from edge.camera.stream_url import redact, split_credentials, with_credentials
from edge.frames import CameraError, CameraLost
from firmware_bridge.mock.rtp_jpeg import JpegPayloadError, jpeg_parts
from firmware_bridge.mock.rtsp_server import MockRtspServer

PASSWORD = "s3cr@t:/pw%"  # characters a URL must escape, so the encoding is tested too
ROOT = Path(__file__).resolve().parents[3]


class Picture:
    """A frame callback whose grey level a test sets: what the stream shows, told apart by eye."""

    def __init__(self, level: int = 40):
        self.level = level

    def __call__(self) -> bytes:
        image = np.full((240, 320, 3), self.level, np.uint8)
        cv2.rectangle(image, (40, 40), (120, 120), (0, 0, 255), -1)
        return cv2.imencode(".jpg", image)[1].tobytes()


def _grey(camera: OpenCVCamera) -> float:
    return float(camera.read_fresh(timeout_s=10).image[200:230, 200:300].mean())


@pytest.fixture
def stream():
    picture = Picture()
    with MockRtspServer(picture, password=PASSWORD, fps=10) as server:
        server.picture = picture
        yield server


def test_a_stream_with_digest_auth_delivers_frames_that_follow_the_picture(stream):
    camera = OpenCVCamera(stream.url, user="admin", password=PASSWORD, stream_timeout_s=5)
    try:
        assert _grey(camera) == pytest.approx(40, abs=3)
        stream.picture.level = 200
        _wait_for(lambda: abs(_grey(camera) - 200) < 3, "the new picture on the stream", timeout_s=20)
        assert camera.frame_size == (320, 240)
    finally:
        camera.close()
    # FFmpeg was challenged once (401) and answered the Digest challenge, then played
    assert stream.refused == 1 and stream.requests[:5] == ["OPTIONS", "DESCRIBE", "DESCRIBE", "SETUP", "PLAY"]
    assert PASSWORD not in camera.name and PASSWORD not in str(camera.source)


def test_a_wrong_password_is_a_clear_error_that_does_not_show_it(stream, capfd):
    with pytest.raises(CameraError) as info:
        OpenCVCamera(stream.url, user="admin", password="not-the-one", stream_timeout_s=5)
    message = str(info.value)
    assert stream.url in message and "credentials" in message and "not-the-one" not in message
    printed = capfd.readouterr()  # what OpenCV and FFmpeg wrote to the process's stdout and stderr
    assert "not-the-one" not in printed.out + printed.err
    assert stream.refused >= 1 and "PLAY" not in stream.requests


def test_a_stream_that_dies_is_lost_with_a_clear_error_and_comes_back(stream):
    camera = OpenCVCamera(stream.url, user="admin", password=PASSWORD, stream_timeout_s=5,
                          reconnect_interval_s=0.5)
    try:
        camera.read_fresh(timeout_s=10)
        stream.stop()  # every connection cut, new ones refused
        t0 = time.monotonic()
        _wait_for(lambda: camera.lost, "the stream lost", timeout_s=20)
        lost_after = time.monotonic() - t0
        with pytest.raises(CameraLost, match="the camera is lost") as info:
            camera.read_latest(timeout_s=1)
        assert stream.url in str(info.value) and PASSWORD not in str(info.value)
        stream.start()  # the same port again
        _wait_for(lambda: not camera.lost, "frames again after the stream came back", timeout_s=20)
        assert camera.reconnects >= 1 and camera.read_fresh(timeout_s=10).image.shape == (240, 320, 3)
        assert lost_after < 5, f"lost {lost_after:.1f} s after the stream died"
    finally:
        camera.close()


def test_a_stream_that_hangs_is_lost_after_one_timeout_not_after_ten(stream):
    camera = OpenCVCamera(stream.url, user="admin", password=PASSWORD, stream_timeout_s=2)
    try:
        camera.read_fresh(timeout_s=10)
        stream.mute()  # the connection stays, no frame comes
        t0 = time.monotonic()
        _wait_for(lambda: camera.lost, "the hung stream lost", timeout_s=15)
        lost_after = time.monotonic() - t0
        with pytest.raises(CameraLost, match="no frame for 2 s"):
            camera.read_latest(timeout_s=1)
        # buffered frames drain first; then one 2 s read timeout (ten would be 20 s)
        assert lost_after < 8, f"lost {lost_after:.1f} s after the stream hung"
        stream.unmute()
        _wait_for(lambda: not camera.lost, "frames again once the stream sends", timeout_s=20)
    finally:
        camera.close()


def test_a_stream_uri_that_does_not_answer_fails_within_its_timeout():
    with socket.socket() as silent:  # accepts connections (the backlog), answers nothing
        silent.bind(("127.0.0.1", 0))
        silent.listen(4)
        url = f"rtsp://127.0.0.1:{silent.getsockname()[1]}/main"
        t0 = time.monotonic()
        with pytest.raises(CameraError, match="could not open camera") as info:
            OpenCVCamera(url, user="admin", password=PASSWORD, stream_timeout_s=2)
        took = time.monotonic() - t0
    assert url in str(info.value) and PASSWORD not in str(info.value)
    assert 1.5 < took < 6, f"gave up after {took:.1f} s (timeout 2 s; FFmpeg's own default is 30 s)"


def test_the_password_is_not_in_opencvs_debug_log(stream):
    """OPENCV_VIDEOIO_DEBUG makes OpenCV print every URL it opens; the capture layer mutes it while a
    URL with credentials opens, and the stream still plays."""
    script = ("import sys; from edge.camera.capture import OpenCVCamera\n"
              f"c = OpenCVCamera({stream.url!r}, user='admin', password=sys.stdin.readline().rstrip())\n"
              "print('frame', c.read_fresh(timeout_s=10).image.shape); c.close()\n")
    env = {**os.environ, "OPENCV_VIDEOIO_DEBUG": "1", "OPENCV_LOG_LEVEL": "VERBOSE",
           "OPENCV_FFMPEG_DEBUG": "1", "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, "-c", script], input=PASSWORD + "\n", capture_output=True,
                          text=True, env=env, timeout=120)
    out = done.stdout + done.stderr
    assert done.returncode == 0 and "frame (240, 320, 3)" in out, out[-2000:]
    assert "[OPENCV:FFMPEG" in out  # the debug log did run (FFmpeg's part of it)
    assert PASSWORD not in out and with_credentials("x://h", "admin", PASSWORD).split("@")[0][4:] not in out


def test_credentials_written_in_the_url_are_kept_apart_from_it():
    url = with_credentials("rtsp://10.0.0.9:554/Streaming/101", "admin", PASSWORD)
    assert split_credentials(url) == ("rtsp://10.0.0.9:554/Streaming/101", "admin", PASSWORD)
    assert "***" in redact(f"camera={url} x") and PASSWORD not in redact(f"camera={url} x")
    with pytest.raises(ValueError, match="only for a network stream"):  # a device has nothing to take them
        OpenCVCamera(0, user="admin", password=PASSWORD)


def test_the_payload_refuses_a_jpeg_it_cannot_carry():
    image = np.full((240, 320, 3), 90, np.uint8)
    parts = jpeg_parts(cv2.imencode(".jpg", image)[1].tobytes())
    assert (parts.type, parts.width, parts.height, len(parts.tables)) == (1, 320, 240, 128)
    progressive = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1].tobytes()
    with pytest.raises(JpegPayloadError, match="baseline"):
        jpeg_parts(progressive)
    with pytest.raises(JpegPayloadError, match="multiples of 8"):
        jpeg_parts(cv2.imencode(".jpg", image[:237])[1].tobytes())
