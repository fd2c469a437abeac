"""The virtual ONVIF PTZ camera for tests and try-outs: ipycam's ONVIF service on loopback.

ipycam (PyPI, MIT; not written here) implements the ONVIF device, media and PTZ services and a digital
PTZ (a crop of a bigger picture). This runs only its SOAP handler and PTZ controller on 127.0.0.1 and a
free port: no WS-Discovery multicast, nothing on other interfaces. Its picture is a generated scene
(`scene_bgr`); `/snapshot.jpg` serves the crop its PTZ position sees. ipycam's own RTSP server needs an
`ffmpeg` binary (H.264) and does not run here; with `--rtsp` our mock RTSP server
(`rtsp_server.MockRtspServer`, RTP/JPEG, Digest auth) streams the same crop at the URI ipycam's
GetStreamUri answers, so the client's stream path runs against ipycam's answers. Without it that URI
names a port nobody listens on.

    python -m firmware_bridge.mock.onvif_peer [--password-file F] [--user admin] [--rtsp]

prints `PORT` on its first line once it answers, then serves until killed. Needs `pip install --no-deps
ipycam` (it asks for opencv-python; the opencv-python-headless we install serves it as well).
"""

from __future__ import annotations

import argparse
import http.server
import os
import socketserver
import sys
import threading
from typing import Any

import numpy as np


def scene_bgr(width: int, height: int, seed: int = 1) -> np.ndarray:
    """A picture with structure at every scale: a grid of coloured blocks with a checker on top."""
    rng = np.random.default_rng(seed)
    blocks = rng.integers(0, 256, size=(height // 40 + 1, width // 40 + 1, 3), dtype=np.uint8)
    image = np.repeat(np.repeat(blocks, 40, axis=0), 40, axis=1)[:height, :width].copy()
    yy, xx = np.mgrid[0:height, 0:width]
    image[((yy // 8 + xx // 8) % 2 == 0)] //= 2
    return image


class VirtualOnvifCamera:
    """ipycam's ONVIFService and PTZController behind ipycam's HTTP handler, on 127.0.0.1:`port`."""

    def __init__(
        self,
        user: str = "admin",
        password: str | None = None,
        port: int = 0,
        width: int = 320,
        height: int = 240,
        workdir: str | None = None,
        rtsp: bool = False,
    ) -> None:
        from ipycam.config import CameraConfig
        from ipycam.http import IPCameraHTTPHandler
        from ipycam.onvif import ONVIFService
        from ipycam.ptz import PTZController

        self.config = CameraConfig(
            local_ip="127.0.0.1",
            onvif_port=port,
            rtsp_port=_closed_port(),  # free a moment ago: our RTSP server's with `rtsp`, else nobody's
            main_width=width,
            main_height=height,
            sub_width=width,
            sub_height=height,
        )
        if password:
            self.config.set_credentials(user, password)
        if workdir is not None:  # ipycam keeps its presets in ./ptz_presets.json
            os.chdir(workdir)
        self.ptz = PTZController(width, height, max_zoom=4.0)
        self.onvif = ONVIFService(self.config, self.ptz)
        self.scene = scene_bgr(width * 2, height * 2)
        handler = type("Handler", (IPCameraHTTPHandler,), {"camera": self})
        self._server = _Server(("127.0.0.1", port), handler)
        self.port = self._server.server_address[1]
        self.config.onvif_port = self.port
        self._thread = threading.Thread(target=self._server.serve_forever, name="onvif-peer", daemon=True)
        self.rtsp = None
        if rtsp:
            from firmware_bridge.mock.rtsp_server import MockRtspServer

            self.rtsp = MockRtspServer(self._jpeg, user=user, password=password or None,
                                       port=self.config.rtsp_port, path=f"/{self.config.main_stream_name}")

    def _jpeg(self) -> bytes:
        """The stream's frame: ipycam's snapshot picture, as a JPEG (ipycam brings OpenCV along)."""
        import cv2

        return cv2.imencode(".jpg", self.get_snapshot_frame())[1].tobytes()

    def get_snapshot_frame(self) -> Any:
        """What ipycam's snapshot handler serves: the scene through the digital PTZ."""
        return self.ptz.apply_ptz(self.scene)

    def start(self) -> VirtualOnvifCamera:
        self._thread.start()
        if self.rtsp is not None:
            self.rtsp.start()
        return self

    def close(self) -> None:
        if self.rtsp is not None:
            self.rtsp.stop()
        self._server.shutdown()
        self._server.server_close()
        self.ptz.stop()


def _closed_port() -> int:
    """A loopback port that was free a moment ago (so a stream client is refused, not misrouted)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Server(socketserver.ThreadingMixIn, http.server.HTTPServer):
    daemon_threads = True
    allow_reuse_address = True


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--user", default="admin")
    parser.add_argument("--password-file", help="first line: the password (none: no authentication)")
    parser.add_argument("--port", type=int, default=0)
    parser.add_argument("--workdir", help="where ipycam keeps ptz_presets.json (default: the current dir)")
    parser.add_argument("--rtsp", action="store_true", help="stream the picture on GetStreamUri's URI")
    args = parser.parse_args(argv)
    password = None
    if args.password_file:
        with open(args.password_file, encoding="utf-8") as f:
            password = f.readline().rstrip("\n")
    camera = VirtualOnvifCamera(args.user, password, args.port, workdir=args.workdir, rtsp=args.rtsp).start()
    print(camera.port, flush=True)
    try:
        threading.Event().wait()
    except KeyboardInterrupt:
        pass
    finally:
        camera.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
