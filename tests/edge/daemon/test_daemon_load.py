"""The daemon in-process on `sim://` (mock firmware on a pty) + the virtual camera + the tiny int8 bundle:
the debug fault endpoint, and a bounded loopback load test.

Load: 200 requests from 8 client threads against a queue of 4. Every request must be answered, with a
result or "busy", none lost, and the mount must stay inside its soft limits; the latencies are printed
(p50/p99), never asserted. Run `python tests/test_daemon_load.py` to print the figures on the demo
bundle without pytest.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from edge.cli.run import assemble
from edge.daemon.api import ApiClient
from edge.daemon.config import load_config

pytestmark = pytest.mark.slow
N_REQUESTS = 200
N_THREADS = 8
LIMITS = {"pan": (-30.0, 30.0), "tilt": (-20.0, 20.0), "zoom": (2.0, 900.0)}


def make_daemon(bundle: Path, **overrides):
    config = load_config(None, {
        "port": "sim://?fast=1", "camera": "sim:generate?seed=2&w=224&h=168&hfov=58",
        "bundle": str(bundle), "listen": "127.0.0.1:0", "settle_ms": 0.0, "threads": 1,
        "pan_limits_deg": list(LIMITS["pan"]), "tilt_limits_deg": list(LIMITS["tilt"]),
        "zoom_limits_units": list(LIMITS["zoom"]), **overrides,
    }, default_path=Path("/nonexistent/edge.toml"))
    return assemble(config)


@pytest.fixture
def sim_daemon(tiny_bundle_int8):
    daemons = []

    def make(**overrides):
        d = make_daemon(tiny_bundle_int8, **overrides)
        daemons.append(d)
        return d, ApiClient(d.server.address, timeout_s=60)
    yield make
    for d in daemons:
        d.stop()


def test_debug_faults_on_the_simulator(sim_daemon):
    # reconnect off: `home` reopens the lost mount (with it on, the daemon would race it to the reopen)
    d, client = sim_daemon(debug_faults=True, start_pose="home", reconnect=False)
    assert client.look("Find the cup.")["executed"]
    client.call("POST", "/v1/debug/fault", {"fault": "alarm"})
    status, _, body = client.request("POST", "/v1/look", body={"instruction": "Find the cup."})
    assert status == 502 and json.loads(body)["error"] == "alarm"
    client.call("POST", "/v1/home")
    client.call("POST", "/v1/debug/fault", {"fault": "disconnect"})
    status, _, body = client.request("POST", "/v1/look", body={"instruction": "Find the cup."})
    assert status == 503 and json.loads(body)["error"] == "mount_unavailable"
    old_sim = d.service.mount
    assert old_sim is None
    assert client.call("POST", "/v1/home")["reopened"] is True
    got = client.look("Find the cup.")
    assert got["executed"]
    # the virtual camera follows the new board: its view is rendered at the new mount's pose
    assert d.service.mount.simulator.physical_pose() == pytest.approx(
        tuple(got["final_pose"].values()), abs=0.02)
    frame = client.frame()
    assert frame[:2] == b"\xff\xd8"
    status, _, body = client.request("POST", "/v1/debug/fault", body={"fault": "fire"})
    assert status == 400


def test_stop_mid_move_aborts_the_look_and_keeps_the_position(sim_daemon):
    d, client = sim_daemon(port="sim://?fast=1&rate=1200", start_pose="home")  # 20 deg/s
    client.call("POST", "/v1/move", {"pan_deg": 25.0})
    out = {}
    t = threading.Thread(target=lambda: out.setdefault("r", client.request(
        "POST", "/v1/look", body={"instruction": "Find the cup."})))
    t.start()
    sim = d.service.mount.simulator
    assert sim.wait_until(lambda s: s.state == "Run", timeout=10)
    assert client.call("POST", "/v1/stop")["stopped"] is True
    t.join(30)
    status, _, body = out["r"]
    assert status == 409 and json.loads(body)["error"] == "stopped"
    st = client.call("GET", "/v1/status")["mount"]
    assert st["state"] == "Idle" and all(st["homed"].values())  # stopped, position still known
    assert 0.0 < st["pose"]["pan_deg"] < 25.0  # it stopped on the way home
    assert sim.physical_pose()[0] == pytest.approx(st["pose"]["pan_deg"], abs=0.05)
    assert client.look("Find the cup.")["executed"]  # and carries on without re-homing


def test_debug_faults_are_off_by_default(sim_daemon):
    _, client = sim_daemon()
    status, _, _ = client.request("POST", "/v1/debug/fault", body={"fault": "alarm"})
    assert status == 404


def run_load(client: ApiClient, n_requests: int = N_REQUESTS, n_threads: int = N_THREADS):
    """Send n_requests looks from n_threads threads; returns [(status, error code, seconds)]."""
    results: list[tuple[int, str, float]] = []
    lock = threading.Lock()
    counter = iter(range(n_requests))

    def worker():
        while True:
            with lock:
                i = next(counter, None)
            if i is None:
                return
            t0 = time.perf_counter()
            status, _, body = client.request("POST", "/v1/look", body={
                "instruction": f"Find object number {i}.", "start_pose": "current"})
            dt = time.perf_counter() - t0
            code = "" if status == 200 else json.loads(body).get("error", "?")
            with lock:
                results.append((status, code, dt))

    threads = [threading.Thread(target=worker) for _ in range(n_threads)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join(300)
    run_load.wall_s = time.perf_counter() - t0  # type: ignore[attr-defined]
    return results


def summary(results) -> str:
    def pct(values, q):
        return float(np.percentile(values, q)) * 1000 if values else float("nan")
    ok = [dt for s, _, dt in results if s == 200]
    busy = [dt for s, c, dt in results if c == "busy"]
    every = [dt for _, _, dt in results]
    return (f"load: {len(results)} requests, {N_THREADS} threads: {len(ok)} results, {len(busy)} busy, "
            f"{len(results) - len(ok) - len(busy)} other | all p50 {pct(every, 50):.1f} ms p99 "
            f"{pct(every, 99):.1f} ms | results p50 {pct(ok, 50):.1f} ms p99 {pct(ok, 99):.1f} ms | "
            f"busy p50 {pct(busy, 50):.1f} ms p99 {pct(busy, 99):.1f} ms | "
            f"wall {getattr(run_load, 'wall_s', float('nan')):.2f} s")


def test_load_every_request_answered(sim_daemon):
    d, client = sim_daemon(queue_size=4)
    results = run_load(client)
    print("\n" + summary(results))
    assert len(results) == N_REQUESTS  # none lost
    outcomes = {(s, c) for s, c, _ in results}
    assert outcomes <= {(200, ""), (503, "busy")}, outcomes
    assert any(s == 200 for s, _, _ in results) and any(c == "busy" for _, c, _ in results)
    # the daemon counted the same, and motion never left the soft limits
    m = d.service.metrics
    ok = sum(s == 200 for s, _, _ in results)
    assert m.counter("eyevla_requests_total", kind="look", outcome="ok") == ok
    assert m.counter("eyevla_busy_total") == N_REQUESTS - ok
    pose = d.service.mount.position()
    for axis, value in zip(("pan", "tilt", "zoom"), pose.as_tuple(), strict=True):
        assert LIMITS[axis][0] - 1e-6 <= value <= LIMITS[axis][1] + 1e-6
    assert client.call("GET", "/healthz")["ok"] is True


if __name__ == "__main__":  # figures on the reference bundle: python tests/edge/daemon/test_daemon_load.py
    from edge.inference.reference import REFERENCE_CAMERA_SPEC, resolve_bundle

    daemon = make_daemon(resolve_bundle("reference"), camera=f"{REFERENCE_CAMERA_SPEC}&seed=2")
    try:
        print(summary(run_load(ApiClient(daemon.server.address, timeout_s=60))))
    finally:
        daemon.stop()
