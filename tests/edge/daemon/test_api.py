"""The HTTP API over a real loopback socket: validation, 4xx/5xx answers, auth, busy, metrics.

The mount here is an in-memory `Mount` backend (instant motion, same base-class safety checks) and the
decision comes from a scripted runtime, so these tests are about the HTTP layer and the service loop;
tests/test_daemon_e2e.py runs the real daemon on the mock firmware and a real bundle.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass

import numpy as np
import pytest

from edge.actions import Action
from edge.daemon.api import ApiClient, ApiServer
from edge.daemon.config import EdgeConfig
from edge.daemon.service import Service
from firmware_bridge import Mount, MountState, MountStatus, Pose


class InstantMount(Mount):
    """A Mount whose moves finish at once; the base class still checks homing and limits."""

    def __init__(self):
        super().__init__("mem://test")
        self._pose = Pose()
        self.stops = 0
        self.moves: list[Pose] = []

    def _home_axes(self, axes, timeout):
        for a in axes:
            self._homed[a] = True
            self._pose = self._pose.with_axis(a, 0.0)

    def _move_to_checked(self, target, moving):
        self.moves.append(target)
        self._pose = target

    def wait_idle(self, timeout=30.0):
        return self._pose

    def position(self):
        return self._pose

    def status(self):
        return MountStatus(MountState.IDLE, self._pose, self.homed, port=self.port)

    def stop(self):
        self.stops += 1

    def close(self):
        pass


@dataclass
class FakeDecision:
    bbox: tuple[float, float, float, float]
    action: Action


class ScriptedRuntime:
    """Answers every decision with `action`; `gate` (when set) holds a decision until released."""

    def __init__(self, action: Action | None = None):
        self.action = action or Action(5.0, -2.0, 30.0)
        self.gate: threading.Event | None = None
        self.delay_s = 0.0  # how long each decision takes (a slow model)
        self.entered = threading.Semaphore(0)
        self.calls: list[tuple[str, object]] = []

    def decide(self, frame, instruction, limits=None, action_source="model", camera=None, pose=None):
        self.calls.append((instruction, limits))
        if instruction == "too long for the model":
            raise ValueError("instruction is 900 tokens; the limit is 512")
        self.entered.release()
        time.sleep(self.delay_s)
        if self.gate is not None:
            assert self.gate.wait(10), "test never released the gate"
        return FakeDecision((10, 20, 50, 60), self.action)


def frame():
    return np.full((48, 64, 3), 128, np.uint8)


@pytest.fixture
def daemon():
    made = []

    def make(**cfg):
        config = EdgeConfig(port="mem://", listen="127.0.0.1:0", settle_ms=0, **cfg)
        mount = InstantMount()
        runtime = ScriptedRuntime()
        svc = Service(config, lambda: mount, frame, runtime)
        svc.start(home="auto", warm=False)
        server = ApiServer(svc, config)
        server.start()
        made.append((svc, server))
        client = ApiClient(server.address, token=cfg.get("token"), timeout_s=10)
        return svc, mount, runtime, client
    yield make
    for svc, server in made:
        server.stop()
        svc.shutdown()


def test_look_moves_by_the_decided_action_within_live_limits(daemon):
    _, mount, runtime, client = daemon()
    mount.move_to(10, 0, 0)  # pan 10°: the live pan interval is the soft limits minus 10
    got = client.look("What is the brand of the pen?", start_pose="current")
    assert got["executed"] is True
    assert got["decision"]["action"] == {"pan_deg": 5.0, "tilt_deg": -2.0, "zoom_units": 30.0}
    assert got["final_pose"] == {"pan_deg": 15.0, "tilt_deg": -2.0, "zoom_units": 30.0}
    instruction, limits = runtime.calls[-1]
    assert instruction == "What is the brand of the pen?"
    assert limits.pan == (-180.0, 160.0) and limits.zoom == (0.0, 900.0)
    assert set(got["timings_ms"]) >= {"frame", "decide", "move", "after_frame", "total"}
    jpeg = client.frame(got["after_frame_url"])
    assert jpeg[:2] == b"\xff\xd8"


def test_execute_false_decides_without_moving(daemon):
    _, mount, _, client = daemon()
    before = len(mount.moves)
    got = client.look("find the cup", execute=False, start_pose="current")
    assert got["executed"] is False and got["move"] is None
    assert len(mount.moves) == before


def test_start_pose_wide_zooms_out_first(daemon):
    _, mount, _, client = daemon()
    mount.move_to(3, 4, 200)
    got = client.look("find the cup", execute=False, start_pose="wide")
    assert got["start_pose"] == {"pan_deg": 3.0, "tilt_deg": 4.0, "zoom_units": 0.0}


@pytest.mark.parametrize("method, path, raw, status, code", [
    ("POST", "/v1/look", b"{not json", 400, "bad_json"),
    ("POST", "/v1/look", b"[1, 2]", 400, "bad_json"),
    ("POST", "/v1/look", b'{"instruction": "   "}', 400, "bad_request"),
    ("POST", "/v1/look", b'{"instruction": 5}', 400, "bad_request"),
    ("POST", "/v1/look", b'{"instruction": "x", "colour": 1}', 400, "bad_request"),
    ("POST", "/v1/look", b'{"instruction": "x", "start_pose": "moon"}', 400, "bad_request"),
    ("POST", "/v1/look", b'{"instruction": "x", "execute": "yes"}', 400, "bad_request"),
    ("POST", "/v1/move", b'{}', 400, "bad_request"),
    ("POST", "/v1/move", b'{"pan_deg": "left"}', 400, "bad_request"),
    ("POST", "/v1/move", b'{"pan_deg": Infinity, "clamp": true}', 400, "bad_request"),
    ("POST", "/v1/move", b'{"pan_deg": 1, "relative": true, "deadline_s": -1}', 400, "bad_request"),
    ("POST", "/v1/home", b'{"deadline_s": 0}', 400, "bad_request"),
    ("POST", "/v1/look", b'{"instruction": "x", "deadline_s": NaN}', 400, "bad_request"),
    ("POST", "/v1/home", b'{"axes": ["roll"]}', 400, "bad_request"),
    ("GET", "/v1/look", None, 405, "method_not_allowed"),
    ("DELETE", "/v1/status", None, 405, "method_not_allowed"),
    ("GET", "/v2/anything", None, 404, "not_found"),
    ("POST", "/v1/debug/fault", b'{"fault": "alarm"}', 404, "not_found"),
    ("GET", "/v1/frame.jpg?id=abc", None, 400, "bad_request"),
    ("GET", "/v1/frame.jpg?id=999", None, 404, "not_found"),
])
def test_bad_requests_get_4xx_with_a_message(daemon, method, path, raw, status, code):
    _, _, _, client = daemon()
    got_status, headers, body = client.request(method, path, raw=raw)
    assert got_status == status
    assert headers["content-type"] == "application/json"
    payload = json.loads(body)
    assert payload["error"] == code and payload["message"]


def test_body_and_instruction_limits(daemon):
    _, _, runtime, client = daemon(max_body_bytes=1000, max_instruction_chars=20)
    status, _, body = client.request("POST", "/v1/look", raw=b" " * (1 << 20))  # 1 MB
    assert status == 413 and "limit is 1000" in json.loads(body)["message"]
    status, _, body = client.request("POST", "/v1/look", body={"instruction": "x" * 21})
    assert status == 400 and "limit is 20" in json.loads(body)["message"]
    assert runtime.calls == []  # nothing reached the model


def test_bearer_token(daemon):
    _, _, _, client = daemon(token="s3cret")
    assert client.call("GET", "/v1/status")["mount"]["state"] == "Idle"
    wrong = ApiClient(client.address, token="guess")
    status, headers, _ = wrong.request("GET", "/v1/status")
    assert status == 401 and headers["www-authenticate"].startswith("Bearer")
    status, _, _ = ApiClient(client.address).request("POST", "/v1/look", body={"instruction": "x"})
    assert status == 401
    assert ApiClient(client.address).request("GET", "/healthz")[0] == 200  # probes need no token
    status, _, _ = wrong.request("POST", "/v1/look", raw=b"{}", headers={"Content-Length": "two"})
    assert status == 401  # not a 500 from parsing the length of a body it refuses anyway


def test_move_home_stop_and_limits(daemon):
    _, mount, _, client = daemon()
    got = client.call("POST", "/v1/move", {"pan_deg": 20, "tilt_deg": -5})
    assert got["pose"]["pan_deg"] == 20.0 and got["pose"]["tilt_deg"] == -5.0
    got = client.call("POST", "/v1/move", {"pan_deg": 1, "relative": True})
    assert got["pose"]["pan_deg"] == 21.0
    status, _, body = client.request("POST", "/v1/move", body={"tilt_deg": 80})
    assert status == 422 and "tilt" in json.loads(body)["message"]
    assert mount.position().tilt_deg == -5.0  # nothing moved
    got = client.call("POST", "/v1/move", {"tilt_deg": 80, "clamp": True})
    assert got["pose"]["tilt_deg"] == 45.0 and got["clamped"]
    assert client.call("POST", "/v1/home", {"axes": ["pan"]})["pose"]["pan_deg"] == 0.0
    stops = mount.stops
    assert client.call("POST", "/v1/stop")["stopped"] is True
    assert mount.stops == stops + 1


def test_not_homed_says_home_first(daemon):
    _, mount, _, client = daemon()
    mount._homed["tilt"] = False  # as after an alarm
    status, _, body = client.request("POST", "/v1/look", body={"instruction": "find the cup"})
    payload = json.loads(body)
    assert status == 409 and payload["error"] == "not_homed" and "/v1/home" in payload["fix"]
    client.call("POST", "/v1/home")
    assert client.look("find the cup")["executed"]


def test_full_queue_answers_busy_at_once_and_nothing_is_lost(daemon):
    svc, _, runtime, client = daemon(queue_size=2)
    runtime.gate = threading.Event()
    results: list[tuple[int, dict]] = []
    lock = threading.Lock()

    def one():
        status, _, body = client.request("POST", "/v1/look", body={"instruction": "find the cup",
                                                                    "start_pose": "current"})
        with lock:
            results.append((status, json.loads(body)))

    first = threading.Thread(target=one)
    first.start()
    assert runtime.entered.acquire(timeout=5)  # the worker is inside the first decision
    queued = [threading.Thread(target=one) for _ in range(2)]
    for t in queued:
        t.start()
    for _ in range(100):
        if svc.status()["queue_depth"] == 2:
            break
        threading.Event().wait(0.02)
    assert svc.status()["queue_depth"] == 2
    one()  # the queue is full: answered at once, while the gate is still closed
    assert results == [(503, results[0][1])] and results[0][1]["error"] == "busy"
    runtime.gate.set()
    for t in [first, *queued]:
        t.join(10)
    assert sorted(s for s, _ in results) == [200, 200, 200, 503]
    metrics = client.request("GET", "/metrics")[2].decode()
    assert "eyevla_busy_total 1" in metrics
    assert 'eyevla_requests_total{kind="look",outcome="ok"} 3' in metrics
    assert "eyevla_look_seconds_bucket{le=\"+Inf\"} 3" in metrics
    assert "# TYPE eyevla_queue_depth gauge" in metrics


def test_deadline_in_the_queue(daemon):
    _, _, runtime, client = daemon(queue_size=2)
    runtime.gate = threading.Event()
    out = {}
    t = threading.Thread(target=lambda: out.setdefault("a", client.look("a", start_pose="current")))
    t.start()
    assert runtime.entered.acquire(timeout=5)
    t2 = threading.Thread(target=lambda: out.setdefault("b", client.request(
        "POST", "/v1/look", body={"instruction": "b", "deadline_s": 0.05})))
    t2.start()
    threading.Event().wait(0.3)  # b's deadline passes while a holds the worker
    runtime.gate.set()
    t.join(10)
    t2.join(10)
    status, _, body = out["b"]
    assert status == 504 and json.loads(body)["error"] == "deadline"


def test_unix_socket_listen(tmp_path):
    path = str(tmp_path / "api.sock")
    config = EdgeConfig(port="mem://", listen=f"unix:{path}", settle_ms=0)
    mount = InstantMount()
    svc = Service(config, lambda: mount, frame, ScriptedRuntime())
    svc.start(warm=False)
    server = ApiServer(svc, config)
    server.start()
    try:
        client = ApiClient(f"unix:{path}", timeout_s=10)
        assert client.call("GET", "/healthz")["ok"] is True
        assert client.look("find the cup", start_pose="current")["executed"]
    finally:
        server.stop()
        svc.shutdown()
    assert not (tmp_path / "api.sock").exists()


def test_refuses_to_listen_beyond_localhost_unless_allowed():
    config = EdgeConfig(port="mem://", listen="0.0.0.0:0")
    with pytest.raises(Exception, match="allow_remote"):
        ApiServer(None, config)


def test_shutdown_parks_and_refuses_new_work(daemon):
    svc, mount, _, client = daemon()
    client.call("POST", "/v1/move", {"pan_deg": 30, "zoom_units": 100})
    svc.shutdown()
    assert mount.position() == Pose(0.0, 0.0, 0.0)  # parked at home_pose
    status, _, body = client.request("POST", "/v1/look", body={"instruction": "x"})
    assert status == 503 and json.loads(body)["error"] == "shutting_down"


@pytest.fixture
def watchdog(tmp_path):
    """(notifier, drain): a Notifier that pings every 50 ms into a real datagram socket, and
    drain() -> how many WATCHDOG=1 arrived since the last call."""
    import socket

    from edge.daemon.sdnotify import Notifier

    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.setblocking(False)

    def drain() -> int:
        n = 0
        while True:
            try:
                n += sock.recv(4096) == b"WATCHDOG=1\n"
            except BlockingIOError:
                return n

    yield Notifier(env={"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "100000"}), drain
    sock.close()


def test_watchdog_pings_only_while_the_loop_goes_round(watchdog):
    """A loop stuck inside a request sends no WATCHDOG=1 (systemd then restarts the daemon)."""
    notifier, drain = watchdog
    config = EdgeConfig(port="mem://", listen="127.0.0.1:0", settle_ms=0)
    runtime = ScriptedRuntime()
    runtime.gate = threading.Event()
    svc = Service(config, InstantMount, frame, runtime, notifier=notifier)
    svc.start(warm=False)
    try:
        deadline = time.monotonic() + 5
        while drain() == 0:  # idle: the loop wakes at least every 0.5 s and pings
            assert time.monotonic() < deadline, "no watchdog ping from an idle loop"
            time.sleep(0.05)
        job = svc.submit("look", {"instruction": "x", "execute": False, "start_pose": "current",
                                  "action_source": "model"})
        assert runtime.entered.acquire(timeout=5)
        drain()  # pings up to the moment it got stuck
        time.sleep(1.0)  # 20 intervals: a healthy loop would have pinged
        assert drain() == 0
        runtime.gate.set()
        assert job.done.wait(5) and job.error is None
        deadline = time.monotonic() + 5
        while drain() == 0:
            assert time.monotonic() < deadline, "pings did not resume"
            time.sleep(0.05)
    finally:
        runtime.gate.set()
        svc.shutdown()


def test_a_slow_model_gets_the_time_its_warm_up_took_and_the_watchdog_waits_that_long(watchdog):
    """A decision of a minute (7B on a Jetson) must not fail the 30 s default deadline nor starve the
    watchdog; a decision far past what the warm-up measured still stops the pings."""
    notifier, drain = watchdog
    config = EdgeConfig(port="mem://", listen="127.0.0.1:0", settle_ms=0, deadline_s=0.3)
    runtime = ScriptedRuntime()
    runtime.delay_s = 0.6  # twice the whole request deadline
    svc = Service(config, InstantMount, frame, runtime, notifier=notifier)
    svc.start(warm=True)
    try:
        allowance = svc.decision_allowance_s()
        assert allowance >= 1.2  # 2x the warm-up decision
        look = {"instruction": "x", "execute": True, "start_pose": "current", "action_source": "model"}
        assert svc.call("look", look)["executed"] is True
        runtime.delay_s, runtime.gate = 0.0, threading.Event()
        job = svc.submit("look", look)
        assert runtime.entered.acquire(timeout=5)
        time.sleep(0.8)
        assert drain() >= 1  # vouched for while the decision is within its allowance
        time.sleep(allowance)
        drain()
        time.sleep(0.8)
        assert drain() == 0  # past it: stuck, and systemd would restart the daemon
    finally:
        runtime.gate = runtime.gate or threading.Event()
        runtime.gate.set()
        svc.shutdown()
    assert job.done.wait(5)


def test_connection_cap_answers_503_without_a_thread():
    import socket

    config = EdgeConfig(port="mem://", listen="127.0.0.1:0", settle_ms=0)
    svc = Service(config, InstantMount, frame, ScriptedRuntime())
    svc.start(warm=False)
    server = ApiServer(svc, config, max_connections=2)
    server.start()
    host, port = server.address.rsplit(":", 1)
    idle = [socket.create_connection((host, int(port)), timeout=5) for _ in range(2)]
    try:
        client = ApiClient(server.address, timeout_s=5)
        for _ in range(50):  # the two idle connections take both slots once accepted
            status, headers, body = client.request("GET", "/healthz")
            if status == 503:
                break
            threading.Event().wait(0.02)
        assert status == 503 and json.loads(body)["error"] == "busy" and headers["retry-after"] == "1"
        for s in idle:
            s.close()
        for _ in range(100):  # their slots come back once the handlers see the close
            status, _, _ = client.request("GET", "/healthz")
            if status == 200:
                break
            threading.Event().wait(0.05)
        assert status == 200
    finally:
        server.stop()
        svc.shutdown()


def test_a_request_the_model_refuses_is_a_400_and_the_loop_carries_on(daemon):
    _, _, _, client = daemon()
    status, _, body = client.request("POST", "/v1/look", body={"instruction": "too long for the model"})
    payload = json.loads(body)
    assert status == 400 and "512" in payload["message"]
    assert client.look("find the cup", start_pose="current")["executed"]


@pytest.mark.skipif(not __import__("socket").has_ipv6, reason="no IPv6 on this machine")
def test_ipv6_loopback_listen():
    config = EdgeConfig(port="mem://", listen="[::1]:0", settle_ms=0)
    svc = Service(config, InstantMount, frame, ScriptedRuntime())
    svc.start(warm=False)
    server = ApiServer(svc, config)
    server.start()
    try:
        assert server.address.startswith("[::1]:")
        assert ApiClient(server.address, timeout_s=5).call("GET", "/healthz")["ok"] is True
    finally:
        server.stop()
        svc.shutdown()


def test_shutdown_aborts_the_current_look_even_if_its_abort_flag_is_cleared():
    """The race: a shutdown's abort lands just before the worker clears the flag for a new job. The
    look must still stop before its move (the daemon is closing), not run it and then park."""
    config = EdgeConfig(port="mem://", listen="127.0.0.1:0", settle_ms=0)
    mount = InstantMount()
    runtime = ScriptedRuntime(Action(5.0, -2.0, 30.0))
    runtime.gate = threading.Event()
    svc = Service(config, lambda: mount, frame, runtime)
    svc.start(warm=False)
    job = svc.submit("look", {"instruction": "x", "execute": True, "start_pose": "current",
                              "action_source": "model"})
    assert runtime.entered.acquire(timeout=5)
    stopper = threading.Thread(target=svc.shutdown)
    stopper.start()
    try:
        deadline = time.monotonic() + 5
        while mount.stops == 0:  # shutdown has set the abort flag and stopped the mount
            assert time.monotonic() < deadline, "shutdown never stopped the mount"
            time.sleep(0.01)
        svc._abort.clear()  # what _serve's clear does when it runs after the shutdown's set
    finally:
        runtime.gate.set()
        stopper.join(10)
    assert job.done.wait(5) and job.error is not None and job.error.code == "stopped"
    assert Pose(5.0, -2.0, 30.0) not in mount.moves
    assert mount.position() == Pose(0.0, 0.0, 0.0)  # parked


# ---------------------------------------------------------------------- issue 12: field findings
def _raw_http(address: str, request: bytes) -> tuple[int, dict]:
    """Send `request` as bytes (no client library adding headers) and parse the JSON answer."""
    import socket

    host, _, port = address.rpartition(":")
    with socket.create_connection((host, int(port)), timeout=10) as sock:
        sock.sendall(request)  # with "Connection: close": the answer ends where the stream does
        data = b""
        while chunk := sock.recv(65536):
            data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    return int(head.split()[1]), json.loads(body)


BARE_POST = b"POST /v1/%s HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n"  # no body, no length


def test_stop_and_home_with_no_body_and_no_content_length(daemon):
    """`curl -X POST localhost:8765/v1/stop` sends neither a body nor a Content-Length."""
    _, mount, _, client = daemon()
    stops = mount.stops
    status, payload = _raw_http(client.address, BARE_POST % b"stop")
    assert status == 200 and payload["stopped"] is True and mount.stops == stops + 1
    mount._homed["pan"] = False
    status, payload = _raw_http(client.address, BARE_POST % b"home")
    assert status == 200 and mount.homed["pan"]
    status, payload = _raw_http(client.address, BARE_POST % b"look")
    assert status == 400 and "instruction" in payload["message"] and payload["fix"]


def test_a_body_that_stalls_is_408_and_the_connection_closes(daemon, monkeypatch):
    """A client that sends fewer bytes than Content-Length and stops: 408, and the socket is closed
    (the rest of that body must never be parsed as the next request)."""
    from edge.daemon import api

    monkeypatch.setattr(api._Handler, "timeout", 0.5)
    _, mount, _, client = daemon()
    stops = mount.stops
    stalled = b"POST /v1/stop HTTP/1.1\r\nHost: x\r\nContent-Length: 10\r\n\r\n{}"  # 2 of 10 bytes
    status, payload = _raw_http(client.address, stalled)  # returns only once the daemon closes
    assert status == 408 and payload["error"] == "timeout" and payload["fix"]
    assert mount.stops == stops  # a request whose body never came is not acted on


def test_a_stop_that_lands_before_the_move_is_sent_aborts_it_without_motion(daemon):
    """The stop came after the job was taken but before its move line: nothing may move."""
    from edge.daemon.errors import Aborted
    from edge.daemon.job import Job

    svc, mount, _, _ = daemon()
    moves = len(mount.moves)
    job = Job("move", {}, time.monotonic() + 5)
    svc._abort.set()  # as stop_motion() does
    with pytest.raises(Aborted, match="stopped before its move"):
        svc._execute_move(job, mount, False, 10.0, None, None, clamp=False)
    assert len(mount.moves) == moves and not job.moved


BAD = [("POST", "/v1/look", b'{"instruction": "x", "execute": "yes"}'),
       ("POST", "/v1/move", b'{}'), ("POST", "/v1/move", b'{"pan_deg": "left"}'),
       ("POST", "/v1/move", b'{"pan_deg": 1, "deadline_s": -1}'), ("POST", "/v1/home", b'{"axes": ["roll"]}'),
       ("POST", "/v1/look", b"[1]"), ("GET", "/v1/frame.jpg?id=abc", None),
       ("POST", "/v1/move", b'{"tilt_deg": 80}'), ("POST", "/v1/debug/fault", b"{}")]


@pytest.mark.parametrize("method, path, raw", BAD)
def test_every_error_answer_carries_a_fix(daemon, method, path, raw):
    _, _, _, client = daemon()
    status, _, body = client.request(method, path, raw=raw)
    payload = json.loads(body)
    assert status >= 400 and payload["error"] and payload["message"] and payload["fix"], payload


def test_every_status_code_the_api_uses_is_in_the_guides_table():
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[3]
    used = set()
    for path in (root / "edge" / "daemon").glob("*.py"):
        text = path.read_text(encoding="utf-8")
        used |= {int(c) for c in re.findall(r"http_status\s*=\s*(\d{3})", text)}
        used |= {int(c) for c in re.findall(r"_json\((\d{3})", text)}
        used |= {int(c) for c in re.findall(r"HTTP/1\.1 (\d{3}) ", text)}
    guide = (root / "docs" / "guide.md").read_text(encoding="utf-8")
    section = guide.split("### The local API", 1)[1].split("\n## ", 1)[0]
    listed = {int(c) for c in re.findall(r"\b([45]\d\d)\b", section)}
    used = {c for c in used if c >= 400}
    assert used >= {400, 401, 404, 405, 409, 413, 422, 500, 502, 503, 504}  # the scan finds them
    assert used <= listed, f"status codes used but not in the guide's API section: {sorted(used - listed)}"


def test_status_poses_have_no_float_noise(daemon):
    _, mount, _, client = daemon()
    mount._pose = Pose(-48.867999999999995, 1.0000000000000002, 12.3456789)
    pose = client.call("GET", "/v1/status")["mount"]["pose"]
    assert pose == {"pan_deg": -48.868, "tilt_deg": 1.0, "zoom_units": 12.346}


def test_healthz_is_not_ok_with_the_mount_disconnected(daemon):
    svc, _, _, client = daemon()
    assert client.call("GET", "/healthz") == {"ok": True, "loop_ok": True, "mount_connected": True,
                                              "reason": "ok"}
    svc._mark_lost("the cable was pulled")
    status, _, body = client.request("GET", "/healthz")
    payload = json.loads(body)
    assert status == 503 and payload["ok"] is False and payload["loop_ok"] is True
    assert "cable was pulled" in payload["reason"] and "/v1/home" in payload["fix"]


def test_a_lost_link_is_logged_when_it_happens(daemon, caplog):
    svc, _, _, _ = daemon()
    with caplog.at_level("INFO", logger="eyevla"):
        svc._mark_lost("the cable was pulled")
    lines = [r.getMessage() for r in caplog.records if "event=mount_lost" in r.getMessage()]
    assert len(lines) == 1 and "level=error" in lines[0] and "port=mem://test" in lines[0]
    assert "cable was pulled" in lines[0]


def test_a_limit_error_speaks_json_not_python(daemon):
    _, _, _, client = daemon()
    status, _, body = client.request("POST", "/v1/move", body={"tilt_deg": 80})
    payload = json.loads(body)
    assert status == 422 and "tilt target 80 is outside the soft limits [-45, 45]" in payload["message"]
    assert "clamp=True" not in body.decode() and "--clamp" not in body.decode()
    assert '"clamp": true' in payload["fix"]
