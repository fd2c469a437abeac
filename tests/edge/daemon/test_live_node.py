"""`run --live` watched by a client nobody here wrote: `@foxglove/ws-protocol`'s FoxgloveClient under
node (tests/node/foxglove_viewer.js), which offers the protocol's old name `foxglove.websocket.v1` as
Lichtblick and most ws-protocol clients do. It subscribes to every channel the daemon advertises and
must get a message on each; the before frame it got decodes to the camera's image.

Needs node and the npm packages in tests/node/node_modules (`npm install --prefix tests/node`, which
.ci/run does); skips, saying which is missing, elsewhere. Nothing here calls the network.
"""

from __future__ import annotations

import base64
import json
import shutil
import socket
import subprocess
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("foxglove", reason="the `record` extra")

from edge.cli.run import assemble
from edge.daemon.api import ApiClient
from edge.daemon.config import load_config
from edge.daemon.live import LIVE_CHANNELS

pytestmark = pytest.mark.slow
NODE_DIR = Path(__file__).resolve().parents[2] / "node"
VIEWER = NODE_DIR / "foxglove_viewer.js"


def node_or_skip() -> str:
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed here (the Foxglove client test runs under node)")
    for package in ("@foxglove/ws-protocol", "ws"):
        if not (NODE_DIR / "node_modules" / package / "package.json").is_file():
            pytest.skip(f"npm package {package} is not installed in {NODE_DIR / 'node_modules'}: "
                        f"`npm install --prefix tests/node` (what .ci/run does) puts it there")
    return node


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_daemon():
    """A daemon on the mock firmware and the virtual camera, publishing live on a free loopback port."""
    config = load_config(None, {
        "port": "sim://?fast=1", "camera": "sim:generate?seed=1", "bundle": "reference",
        "listen": "127.0.0.1:0",
        "start_pose": "home", "settle_ms": 0.0, "threads": 1, "max_looks": 1,  # one look per request
        "live": f"127.0.0.1:{free_port()}", "live_frame_hz": 5.0},
        default_path=Path("/nonexistent/edge.toml"))
    return assemble(config)


def test_foxglove_ws_protocol_client_subscribes_to_every_channel_and_decodes_the_frame():
    node = node_or_skip()
    daemon = make_daemon()
    viewer = None
    try:
        viewer = subprocess.Popen([node, str(VIEWER), daemon.live.address, *LIVE_CHANNELS], cwd=NODE_DIR,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = viewer.stdout.readline()
        assert line, viewer.stderr.read()
        assert json.loads(line)["subscribed"] == sorted(LIVE_CHANNELS)
        deadline = time.monotonic() + 20
        while daemon.service.status()["live"]["viewers"] != 1:
            assert time.monotonic() < deadline, "the subscriptions never reached the daemon"
            time.sleep(0.05)
        answer = ApiClient(daemon.server.address, timeout_s=120).look("Where is the red cup?")
        assert answer["executed"]
        out, err = viewer.communicate(timeout=90)
        assert viewer.returncode == 0, err
    finally:
        if viewer is not None and viewer.poll() is None:
            viewer.kill()
            viewer.wait()
        daemon.stop()
    got = json.loads(out)
    assert got["subprotocol"] == "foxglove.websocket.v1" and got["server"] == "eyevla-edge"
    assert set(got["messages"]) == set(LIVE_CHANNELS)
    first = got["first"]
    assert first["/eyevla/look"]["look_id"].endswith("-live-00001")  # not recorded: named by the live view
    assert first["/eyevla/look"]["decision"]["bbox"] == answer["decision"]["bbox"]
    for topic, fmt in (("/camera/before", "png"), ("/camera/live", "jpeg")):
        assert first[topic]["format"] == fmt
        data = np.frombuffer(base64.b64decode(first[topic]["data"]), np.uint8)
        image = cv2.imdecode(data, cv2.IMREAD_COLOR)
        assert image is not None and image.shape == (480, 640, 3), topic
