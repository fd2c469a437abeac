"""`run --live`: a real daemon on the mock firmware and the virtual camera publishes its looks over the
Foxglove WebSocket protocol to real WebSocket clients (the `websockets` package): the recording's
channels and bytes, the latest frame; a viewer that never reads slows no look; the address rules; the
missing SDK.
"""

from __future__ import annotations

import base64
import json
import socket
import sys
import time
from pathlib import Path

import click
import numpy as np
import pytest

pytest.importorskip("foxglove", reason="the `record` extra")
pytest.importorskip("mcap", reason="the `record` extra")
pytest.importorskip("websockets", reason="the `test` extra")

import cv2
from click.testing import CliRunner
from mcap.reader import make_reader
from websockets.client import ClientProtocol
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect
from websockets.typing import Subprotocol
from websockets.uri import parse_uri

from edge.cli.main import main
from edge.cli.run import assemble
from edge.daemon.api import ApiClient
from edge.daemon.config import ConfigError, load_config
from edge.daemon.live import (
    LIVE_CHANNELS,
    LIVE_EXTRA_HINT,
    LIVE_FRAME_TOPIC,
    SUBPROTOCOL,
    LivePublisher,
    decode_message_data,
)
from edge.daemon.record import LookToRecord
from edge.daemon.record_format import recordings_in, schema_data

pytestmark = pytest.mark.slow
CAMERA = "sim:generate?seed=1"
NO_DEFAULT = {"default_path": Path("/nonexistent/edge.toml")}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_daemon(**overrides):
    config = load_config(None, {
        "port": "sim://?fast=1", "camera": CAMERA, "bundle": "reference", "listen": "127.0.0.1:0",
        "start_pose": "home", "settle_ms": 0.0, "threads": 1, "max_looks": 1,  # one look per request
        "live": f"127.0.0.1:{free_port()}",
        **overrides}, **NO_DEFAULT)
    return assemble(config)


class Viewer:
    """A Foxglove WebSocket client: serverInfo, the advertised channels, subscriptions, messageData."""

    def __init__(self, ws):
        self.ws = ws
        assert self.ws.subprotocol == SUBPROTOCOL
        self.server_info = json.loads(self.ws.recv(timeout=10))
        assert self.server_info["op"] == "serverInfo"
        self.channels: dict[str, dict] = {}
        while set(self.channels) != set(LIVE_CHANNELS):
            msg = json.loads(self.ws.recv(timeout=10))
            if msg["op"] == "advertise":
                self.channels.update({ch["topic"]: ch for ch in msg["channels"]})
        self.topic_of: dict[int, str] = {}

    def subscribe(self, topics) -> None:
        subs = [{"id": i, "channelId": self.channels[t]["id"]} for i, t in enumerate(topics, 1)]
        self.topic_of = {s["id"]: t for s, t in zip(subs, topics, strict=True)}
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def until(self, done, timeout_s: float = 60.0) -> list[tuple[str, int, bytes]]:
        """(topic, log time, payload bytes) of every messageData frame until done(received) is true."""
        got: list[tuple[str, int, bytes]] = []
        end = time.monotonic() + timeout_s
        while not done(got):
            frame = self.ws.recv(timeout=max(end - time.monotonic(), 0.01))
            if isinstance(frame, bytes):
                sub, t, _payload = decode_message_data(frame)
                got.append((self.topic_of[sub], t, frame[13:]))
        return got



def viewer_connection(url: str):
    return connect(url, subprotocols=[Subprotocol(SUBPROTOCOL)], max_size=None, ping_interval=None,
                   open_timeout=10)


def never_reading_viewer(url: str, topics) -> socket.socket:
    """A viewer that subscribes to `topics` and then never reads: a 4 KiB receive buffer, the handshake
    and the subscribe frame written through websockets' sans-I/O protocol, nothing read after."""
    proto = ClientProtocol(parse_uri(url), subprotocols=[Subprotocol(SUBPROTOCOL)], max_size=None)
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect(("127.0.0.1", parse_uri(url).port))
    sock.settimeout(10)
    proto.send_request(proto.connect())
    sock.sendall(b"".join(proto.data_to_send()))
    channels: dict[str, int] = {}
    while set(channels) != set(LIVE_CHANNELS):
        proto.receive_data(sock.recv(65536))
        for event in proto.events_received():
            if getattr(event, "opcode", None) is not None and event.opcode.name == "TEXT":
                msg = json.loads(event.data)
                if msg["op"] == "advertise":
                    channels.update({ch["topic"]: ch["id"] for ch in msg["channels"]})
    proto.send_text(json.dumps({"op": "subscribe", "subscriptions": [
        {"id": i, "channelId": channels[t]} for i, t in enumerate(topics, 1)]}).encode())
    sock.sendall(b"".join(proto.data_to_send()))
    return sock


def test_a_viewer_gets_the_looks_the_recording_holds_and_the_live_frame(tmp_path):
    daemon = make_daemon(record=str(tmp_path / "rec"), live_frame_hz=5.0)
    client = ApiClient(daemon.server.address, timeout_s=120)
    url = daemon.live.address
    try:
        with connect(url, subprotocols=[Subprotocol("foxglove.websocket.v1")],  # the old name: served too
                     open_timeout=10) as old_name:
            assert old_name.subprotocol == "foxglove.websocket.v1"
            assert json.loads(old_name.recv(timeout=10))["op"] == "serverInfo"
        with pytest.raises(InvalidStatus), connect(url, subprotocols=[Subprotocol("some.other.v1")],
                                                   open_timeout=10):
            pass  # a name neither: the SDK's own refusal comes through the door
        with viewer_connection(url) as ws:
            viewer = Viewer(ws)
            assert viewer.server_info["name"] == "eyevla-edge"
            for topic, name in LIVE_CHANNELS.items():  # the recording's schemas, byte for byte
                ch = viewer.channels[topic]
                assert (ch["encoding"], ch["schemaName"], ch["schemaEncoding"]) == (
                    "json", name, "jsonschema")
                assert ch["schema"] == schema_data(name).decode()
            viewer.subscribe(list(LIVE_CHANNELS))
            deadline = time.monotonic() + 20
            while daemon.service.status()["live"]["viewers"] != 1:
                assert time.monotonic() < deadline, "the subscription never reached the daemon"
                time.sleep(0.05)
            answer = client.look("Where is the red cup?")
            assert answer["executed"]
            got = viewer.until(lambda g: {"/eyevla/log", "/camera/after", LIVE_FRAME_TOPIC}
                               <= {t for t, _, _ in g})  # the log line is a look's last message
            status = daemon.service.status()["live"]
    finally:
        daemon.stop()
    by_topic: dict[str, list[tuple[int, bytes]]] = {}
    for topic, t, payload in got:
        by_topic.setdefault(topic, []).append((t, payload))
    (look_t, look_bytes), = by_topic["/eyevla/look"]
    look = json.loads(look_bytes)
    assert look["look_id"] == answer["look_id"] and look["decision"]["bbox"] == answer["decision"]["bbox"]
    # the decision's box over the before frame, in its pixels, at its time
    (ann_t, ann_bytes), = by_topic["/camera/before/annotations"]
    ann = json.loads(ann_bytes)
    x1, y1, x2, y2 = answer["decision"]["bbox"]
    (loop,) = ann["points"]
    assert [(p["x"], p["y"]) for p in loop["points"]] == [(x1, y1), (x2, y1), (x2, y2), (x1, y2)]
    assert ann_t == look_t == look["before_ns"]
    (before_t, before_bytes), = by_topic["/camera/before"]
    before = json.loads(before_bytes)
    assert before_t == look_t and before["format"] == "png"
    img = cv2.imdecode(np.frombuffer(base64.b64decode(before["data"]), np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (480, 640, 3)
    _t, live_bytes = by_topic[LIVE_FRAME_TOPIC][0]
    frame = json.loads(live_bytes)
    assert frame["format"] == "jpeg" and frame["frame_id"] == "camera"
    assert cv2.imdecode(np.frombuffer(base64.b64decode(frame["data"]), np.uint8), 1).shape == (480, 640, 3)
    assert status["looks_published"] == 1 and status["looks_dropped"] == 0 and status["frames_published"] >= 1
    # the same bytes the recorder wrote, message for message
    (path,) = recordings_in([tmp_path / "rec"])
    with open(path, "rb") as f:
        recorded = sorted((ch.topic, msg.log_time, msg.data)
                          for _s, ch, msg in make_reader(f).iter_messages())
    live = sorted((topic, t, payload) for topic, t, payload in got if topic != LIVE_FRAME_TOPIC)
    assert [m[:2] for m in live] == [m[:2] for m in recorded]
    assert live == recorded


def test_a_viewer_that_never_reads_slows_no_look():
    daemon = make_daemon(live_frame_hz=30.0)  # the most the config allows: the viewer falls behind fast
    client = ApiClient(daemon.server.address, timeout_s=120)
    try:
        sock = never_reading_viewer(daemon.live.address, list(LIVE_CHANNELS))
        answers = []
        end = time.monotonic() + 90  # the SDK says so at most once every 30 s per process
        while daemon.service.status()["live"]["viewer_overflows"] == 0:
            assert time.monotonic() < end, f"the viewer's outbox never overflowed: {daemon.service.status()}"
            answers.append(client.look("Find the book."))
        answers.append(client.look("Where is the red cup?"))
        assert daemon.live.wait_idle(30)
        status = daemon.service.status()
        sock.close()
    finally:
        daemon.stop()
    live = status["live"]
    assert live["viewers"] == 1 and live["viewer_overflows"] >= 1 and live["looks_dropped"] == 0
    assert live["looks_published"] == len(answers)
    # each look took what a look takes: its decision and moves, never the viewer's pace
    limit_ms = (daemon.config.deadline_s + daemon.service.decision_allowance_s()) * 1000
    for answer in answers:
        assert answer["timings_ms"]["total"] < limit_ms
        assert answer["timings_ms"]["total"] - answer["timings_ms"]["decide"] < 10_000


def _look(i: int) -> LookToRecord:
    frame = np.zeros((48, 64, 3), np.uint8)
    answer = {"id": i, "instruction": "Find the cup.", "decision": {"bbox": [1, 2, 30, 40]},
              "start_pose": {"pan_deg": 0.0, "tilt_deg": 0.0, "zoom_units": 0.0}, "executed": False}
    return LookToRecord(answer, frame, None, None, time.time_ns(), None, None)


def test_a_publisher_behind_drops_and_counts_looks_without_blocking(monkeypatch):
    import threading

    release = threading.Event()
    monkeypatch.setattr(LivePublisher, "_publish_look", lambda self, look: release.wait(30))
    pub = LivePublisher("127.0.0.1", 0, frame_hz=0, queue_size=2)
    try:
        t0 = time.monotonic()
        accepted = [pub.submit(_look(i)) for i in range(6)]  # one in the thread, two queued, three dropped
        assert time.monotonic() - t0 < 0.5
        assert accepted.count(False) >= 3 and pub.status()["looks_dropped"] == accepted.count(False)
        release.set()
        assert pub.wait_idle(10)
    finally:
        release.set()
        pub.close()
    assert pub.status()["address"] == f"ws://127.0.0.1:{pub.port}"


def test_live_beyond_localhost_needs_an_explicit_opt_in():
    base = {"port": "sim://", "bundle": "reference"}
    with pytest.raises(ConfigError, match="live_allow_remote = true") as err:
        load_config(None, {**base, "live": "0.0.0.0:8766"}, **NO_DEFAULT)
    assert "no authentication" in str(err.value) and "ssh -L 8766:127.0.0.1:8766" in str(err.value)
    with pytest.raises(ConfigError, match="beyond localhost"):
        load_config(None, {**base, "live": "camera-box.local:8766"}, **NO_DEFAULT)  # a name may be anything
    # an API token does not open it: the viewer has no way to send one
    with pytest.raises(ConfigError, match="live_allow_remote"):
        load_config(None, {**base, "live": "0.0.0.0:8766", "listen": "0.0.0.0:8765", "allow_remote": True,
                           "token": "t0k"}, **NO_DEFAULT)
    cfg = load_config(None, {**base, "live": "0.0.0.0:8766", "live_allow_remote": True}, **NO_DEFAULT)
    assert cfg.live_address.port == 8766
    assert load_config(None, {**base, "live": ":8766"}, **NO_DEFAULT).live_address.host == "127.0.0.1"
    for bad, words in [("unix:/run/x.sock", "TCP only"), ("127.0.0.1", "HOST:PORT"),
                       ("127.0.0.1:99999", "outside"), ("127.0.0.1:8765", "same port")]:
        with pytest.raises(ConfigError, match=words):
            load_config(None, {**base, "live": bad}, **NO_DEFAULT)
    for hz in (-1, 31):
        with pytest.raises(ConfigError, match="live_frame_hz"):
            load_config(None, {**base, "live": ":8766", "live_frame_hz": hz}, **NO_DEFAULT)
    # the command line says so in one line, before anything starts
    result = CliRunner().invoke(main, ["run", "--port", "sim://", "--bundle", "reference",
                                       "--live", "0.0.0.0:8766", "--config", "/dev/null"])
    assert result.exit_code == 1 and "live_allow_remote" in result.output and "Traceback" not in result.output


def test_live_without_the_sdk_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "foxglove", None)  # `import foxglove` raises ImportError
    config = load_config(None, {"port": "sim://?fast=1", "camera": CAMERA, "bundle": "reference",
                                "listen": "127.0.0.1:0", "live": f"127.0.0.1:{free_port()}"}, **NO_DEFAULT)
    with pytest.raises(click.ClickException) as err:
        assemble(config, warm=False)
    assert err.value.message == LIVE_EXTRA_HINT
    assert "pip install 'eyevla-edge[record]'" in err.value.message and "\n" not in err.value.message


def test_live_on_a_port_in_use_says_so_before_the_mount_opens():
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        config = load_config(None, {"port": "sim://?fast=1", "camera": CAMERA, "bundle": "reference",
                                    "listen": "127.0.0.1:0", "live": f"127.0.0.1:{port}"}, **NO_DEFAULT)
        with pytest.raises(click.ClickException) as err:
            assemble(config, warm=False)
    assert f"--live 127.0.0.1:{port}" in err.value.message and "in use" in err.value.message
    assert "another port" in err.value.message and "\n" not in err.value.message
