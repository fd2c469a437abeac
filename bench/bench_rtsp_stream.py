"""The RTSP stream's timings through the capture layer, on the mock RTSP server on loopback.

    .venv/bin/python bench/bench_rtsp_stream.py [--runs 3] [--timeout 2]

Per run: open a Digest-protected stream to its first frame; mute it (connection open, no frames) and
time until the reader reports it lost; unmute, then stop it (connections cut) and time until lost;
start it again and time until frames come back (the reader retries every 0.5 s). Prints min-max.
"""

from __future__ import annotations

import argparse
import platform
import time

import cv2
import numpy as np

from edge.camera.capture import OpenCVCamera
from firmware_bridge.mock.rtsp_server import MockRtspServer


def _until(predicate) -> float:
    t0 = time.monotonic()
    while not predicate():
        time.sleep(0.02)
    return time.monotonic() - t0


def one_run(timeout_s: float) -> dict[str, float]:
    jpeg = cv2.imencode(".jpg", np.full((240, 320, 3), 90, np.uint8))[1].tobytes()
    with MockRtspServer(lambda: jpeg, password="pw", fps=10) as server:
        t0 = time.monotonic()
        camera = OpenCVCamera(server.url, user="admin", password="pw", stream_timeout_s=timeout_s,
                              reconnect_interval_s=0.5)
        try:
            camera.read_fresh(timeout_s=10)
            out = {"open to first frame": time.monotonic() - t0}
            server.mute()
            out[f"muted to lost (timeout {timeout_s:g} s)"] = _until(lambda: camera.lost)
            server.unmute()
            _until(lambda: not camera.lost)
            camera.read_fresh(timeout_s=10)
            server.stop()
            out["stopped to lost"] = _until(lambda: camera.lost)
            server.start()
            out["back to frames"] = _until(lambda: not camera.lost)
        finally:
            camera.close()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--timeout", type=float, default=2.0, help="stream_timeout_s (s)")
    args = parser.parse_args()
    runs = [one_run(args.timeout) for _ in range(args.runs)]
    print(f"{platform.processor() or platform.machine()}, OpenCV {cv2.__version__}, {args.runs} runs")
    for name in runs[0]:
        values = [run[name] for run in runs]
        print(f"{name}: {min(values):.2f}-{max(values):.2f} s")


if __name__ == "__main__":
    main()
