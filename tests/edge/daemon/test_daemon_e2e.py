"""End to end: `eyevla-edge run` as a subprocess on the mock firmware (a real pty, opened by path like
/dev/ttyUSB0) and the virtual camera, with the tiny int8 bundle.

The test owns the firmware simulator (so it can trip a limit switch or pull the cable in the middle of
a request, and read where the optics physically point after shutdown) and the notify socket (so it
sees READY=1, WATCHDOG=1 and STOPPING=1 as systemd would).
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from edge.daemon.api import ApiClient
from firmware_bridge.mock import GrblSimulator

pytestmark = pytest.mark.slow
TOKEN = "e2e-token"
LIMITS = {"pan": (-30.0, 30.0), "tilt": (-20.0, 20.0), "zoom": (2.0, 900.0)}
RATE_DEG_MIN = 1200.0  # 20 deg/s: a 20-degree move lasts about a second, long enough to interrupt


class Notifications:
    """The systemd side of the notify protocol: a datagram socket the daemon writes to."""

    def __init__(self, path: Path):
        self.path = str(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.messages: list[dict[str, str]] = []
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while True:
            try:
                data = self.sock.recv(4096)
            except OSError:
                return
            fields = dict(line.split("=", 1) for line in data.decode().splitlines() if "=" in line)
            with self._lock:
                self.messages.append(fields)

    def wait_for(self, key: str, timeout: float, proc: subprocess.Popen | None = None) -> dict[str, str]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                for m in self.messages:
                    if key in m:
                        return m
            if proc is not None and proc.poll() is not None:
                raise AssertionError(f"daemon exited with {proc.returncode} before {key}")
            time.sleep(0.05)
        raise AssertionError(f"no {key} within {timeout} s; got {self.messages}")

    def count(self, key: str) -> int:
        with self._lock:
            return sum(key in m for m in self.messages)

    def close(self) -> None:
        self.sock.close()


def decode(jpeg: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None, "not a JPEG"
    return img


def pose_of(d: dict) -> tuple[float, float, float]:
    return (d["pan_deg"], d["tilt_deg"], d["zoom_units"])


def start_sim(link: Path) -> GrblSimulator:
    return GrblSimulator(fast=True, rate_mm_min=RATE_DEG_MIN, link=link).start()


@pytest.fixture
def daemon(tmp_path, tiny_bundle_int8):
    link = tmp_path / "ttyEYEVLA0"
    sims = [start_sim(link)]
    notes = Notifications(tmp_path / "notify.sock")
    config = tmp_path / "edge.toml"
    config.write_text("\n".join([
        f'port = "{link}"',
        'camera = "sim:generate?seed=1&w=224&h=168&hfov=58"',
        f'bundle = "{tiny_bundle_int8}"',
        'listen = "127.0.0.1:0"',
        f'token = "{TOKEN}"',
        f"pan_limits_deg = {list(LIMITS['pan'])}",
        f"tilt_limits_deg = {list(LIMITS['tilt'])}",
        f"zoom_limits_units = {list(LIMITS['zoom'])}",
        'start_pose = "home"',
        "settle_ms = 0",
        "deadline_s = 20",
        "move_timeout_s = 10",
        "max_body_bytes = 8192",
        "park = true",
        "log_level = \"info\"",
    ]) + "\n")
    env = dict(os.environ, NOTIFY_SOCKET=notes.path, WATCHDOG_USEC="1000000", OMP_NUM_THREADS="1")
    env.pop("WATCHDOG_PID", None)
    stderr = open(tmp_path / "daemon.log", "w+")  # noqa: SIM115 - closed below
    proc = subprocess.Popen([sys.executable, "-m", "edge.cli", "run", "--config", str(config)],
                            env=env, stdout=subprocess.DEVNULL, stderr=stderr)
    try:
        yield proc, notes, sims, link, tmp_path / "daemon.log"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        stderr.close()
        notes.close()
        for sim in sims:
            sim.close()


def look_in_thread(client: ApiClient, out: dict, **body) -> threading.Thread:
    def go():
        out["answer"] = client.request("POST", "/v1/look", body={"instruction": "Find the pen.", **body})
    t = threading.Thread(target=go)
    t.start()
    return t


def interrupt_mid_move(client: ApiClient, sim: GrblSimulator, fault) -> tuple[int, dict]:
    """Put the mount 20° off home, then send a look that starts with a move home, and fire `fault`
    while that move runs."""
    client.call("POST", "/v1/move", {"pan_deg": 20.0})
    out: dict = {}
    t = look_in_thread(client, out, start_pose="home")
    assert sim.wait_until(lambda s: s.state == "Run", timeout=10), "the look never moved the mount"
    fault()
    t.join(30)
    status, _, body = out["answer"]
    return status, json.loads(body)


def test_daemon_end_to_end(daemon):
    proc, notes, sims, link, log_path = daemon

    # ---- start-up: READY only after the bundle, the mount (homed) and the warm decision
    ready = notes.wait_for("READY", timeout=120, proc=proc)
    address = re.search(r"serving on (\S+)", ready["STATUS"]).group(1)
    assert notes.count("STATUS") >= 3  # verifying, homing, warming, ...
    client = ApiClient(address, token=TOKEN, timeout_s=40)
    assert client.call("GET", "/healthz")["ok"] is True
    notes.wait_for("WATCHDOG", timeout=10)  # the service loop pings at half of WATCHDOG_USEC

    # ---- a look: the mount moved by the decided action, inside the limits; the view changed
    got = client.look("What is the brand of the pen?")
    action = pose_of(got["decision"]["action"])
    start, final = pose_of(got["start_pose"]), pose_of(got["final_pose"])
    assert start == pytest.approx((0.0, 0.0, 2.0), abs=0.01)  # home_pose, zoom clamped to its limit
    assert any(abs(v) > 0 for v in action), "the tiny model's action is pinned non-zero here"
    expected = tuple(s + a for s, a in zip(start, action, strict=True))
    assert final == pytest.approx(expected, abs=0.02), f"start {start} + action {action} -> {final}: {got}"
    for axis, value in zip(("pan", "tilt", "zoom"), final, strict=True):
        lo, hi = LIMITS[axis]
        assert lo - 1e-6 <= value <= hi + 1e-6
    before = decode(client.frame(got["before_frame_url"]))
    after = decode(client.frame(got["after_frame_url"]))
    assert before.shape == after.shape == (168, 224, 3)
    assert np.abs(before.astype(int) - after.astype(int)).mean() > 2.0
    physical = sims[0].physical_pose()
    assert physical == pytest.approx(final, abs=0.02), f"optics at {physical}, daemon says {final}"

    # ---- a firmware alarm in the middle of a move: a clear error, daemon up, home, then fine
    status, err = interrupt_mid_move(client, sims[0], lambda: sims[0].trip_limit("pan"))
    assert status == 502 and err["error"] == "alarm" and "/v1/home" in err["fix"], err
    assert client.call("GET", "/healthz")["ok"] is True
    status, _, body = client.request("POST", "/v1/look", body={"instruction": "Find the pen."})
    assert status == 409 and "home" in json.loads(body)["fix"]
    client.call("POST", "/v1/home")
    assert client.look("Find the pen.")["executed"]

    # ---- the cable pulled in the middle of a move, then plugged back in (a new board on the same path)
    status, err = interrupt_mid_move(client, sims[0], sims[0].disconnect)
    assert status == 503 and err["error"] == "mount_unavailable" and "/v1/home" in err["fix"], err
    assert client.call("GET", "/v1/status")["mount"] is None
    status, _, body = client.request("GET", "/healthz")  # the loop runs, the mount is gone: not ok
    assert status == 503 and json.loads(body)["loop_ok"] is True and not json.loads(body)["mount_connected"]
    sims.append(start_sim(link))
    assert client.call("POST", "/v1/home")["reopened"] is True
    assert client.look("Find the pen.")["executed"]

    # ---- bad requests get 4xx and reach neither the model nor the mount
    for raw, code in ((b'{"instruction": ', 400), (b"x" * (1 << 20), 413), (b'{"instruction": ""}', 400)):
        status, _, body = client.request("POST", "/v1/look", raw=raw)
        assert status == code and json.loads(body)["message"]
    status, _, _ = ApiClient(address, token="wrong").request("POST", "/v1/look", body={"instruction": "x"})
    assert status == 401
    metrics = client.request("GET", "/metrics")[2].decode()
    assert 'eyevla_errors_total{error="alarm",kind="look"} 1' in metrics

    # ---- SIGTERM in the middle of a move: the move is aborted and answered, the mount parked, exit 0
    client.call("POST", "/v1/move", {"pan_deg": 20.0, "tilt_deg": 5.0})
    out: dict = {}
    t = look_in_thread(client, out, start_pose="home")
    assert sims[1].wait_until(lambda s: s.state == "Run", timeout=10)
    proc.send_signal(signal.SIGTERM)
    t.join(30)
    status, _, body = out["answer"]
    assert status in (409, 503) and json.loads(body)["error"] in ("stopped", "shutting_down"), body
    assert proc.wait(30) == 0
    notes.wait_for("STOPPING", timeout=1)
    assert sims[1].physical_pose() == pytest.approx((0.0, 0.0, 2.0), abs=0.02)  # parked at home_pose
    log = log_path.read_text()
    assert "event=parked" in log and "event=stopped" in log and "Traceback" not in log
