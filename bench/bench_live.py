"""Look latency on a `run --live` daemon without a viewer and with one that never reads, in one run.

One daemon (mock firmware, virtual camera, the reference bundle, live on a free loopback port): first
`--looks` looks with nobody connected, then as many with a viewer that subscribes to every channel and
then stops reading (a websockets client whose application never calls recv: it holds one message and
the socket's buffers fill). Prints each phase's look total, decision and the rest (start move, frames,
move) side by side, and what the live publisher counted.

    .venv/bin/python bench/bench_live.py [--looks 3] [--frame-hz 2] [--bundle reference]
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import time
from pathlib import Path

from websockets.sync.client import connect
from websockets.typing import Subprotocol

from edge.cli.run import assemble
from edge.daemon.api import ApiClient
from edge.daemon.config import load_config
from edge.daemon.live import LIVE_CHANNELS, SUBPROTOCOL

INSTRUCTIONS = ["Where is the red cup?", "Find the book.", "What is the brand of the pen?"]


def cpu_name() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return "unknown CPU"


def looks(client: ApiClient, n: int) -> list[dict[str, float]]:
    out = []
    for i in range(n):
        t = client.look(INSTRUCTIONS[i % len(INSTRUCTIONS)])["timings_ms"]
        out.append({"total": t["total"], "decide": t["decide"], "rest": t["total"] - t["decide"]})
    return out


def stalled_viewer(url: str):
    """Connect, subscribe to every channel, return the connection: the caller never reads it."""
    ws = connect(url, subprotocols=[Subprotocol(SUBPROTOCOL)], max_size=None, max_queue=1,
                 ping_interval=None, open_timeout=10).__enter__()
    ids: dict[str, int] = {}
    while set(ids) != set(LIVE_CHANNELS):
        msg = json.loads(ws.recv(timeout=10))
        if msg["op"] == "advertise":
            ids.update({ch["topic"]: ch["id"] for ch in msg["channels"]})
    ws.send(json.dumps({"op": "subscribe", "subscriptions": [
        {"id": i, "channelId": ids[t]} for i, t in enumerate(LIVE_CHANNELS, 1)]}))
    return ws


def column(samples: list[dict[str, float]], key: str) -> str:
    ms = sorted(s[key] for s in samples)
    return f"{statistics.median(ms):8.0f} {ms[-1]:8.0f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--looks", type=int, default=3, help="looks per phase")
    parser.add_argument("--frame-hz", type=float, default=2.0, help="live_frame_hz (/camera/live)")
    parser.add_argument("--bundle", default="reference")
    parser.add_argument("--threads", type=int, default=0, help="onnxruntime threads (0 = auto)")
    args = parser.parse_args()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    config = load_config(None, {
        "port": "sim://?fast=1", "camera": "sim:generate?seed=1", "bundle": args.bundle,
        "listen": "127.0.0.1:0", "start_pose": "home", "settle_ms": 0.0, "threads": args.threads,
        "live": f"127.0.0.1:{port}", "live_frame_hz": args.frame_hz,
    }, default_path=Path("/nonexistent/edge.toml"))
    daemon = assemble(config)
    client = ApiClient(daemon.server.address, timeout_s=300)
    try:
        alone = looks(client, args.looks)
        ws = stalled_viewer(daemon.live.address)
        try:
            end = time.monotonic() + 10
            while daemon.service.status()["live"]["viewers"] < 1 and time.monotonic() < end:
                time.sleep(0.05)
            watched = looks(client, args.looks)
            daemon.live.wait_idle(30)
            live = daemon.service.status()["live"]
        finally:
            ws.close()
    finally:
        daemon.stop()
    print(f"bench_live: {args.looks} looks per phase, bundle {args.bundle}, live_frame_hz {args.frame_hz:g}, "
          f"{cpu_name()}")
    print(f"{'ms (median, max)':<18} {'no viewer':>17}   {'a viewer that never reads':>26}")
    for key, name in (("total", "look total"), ("decide", "  decision"), ("rest", "  the rest")):
        print(f"{name:<18} {column(alone, key)}   {column(watched, key):>26}")
    print(f"live publisher: looks published {live['looks_published']}, dropped {live['looks_dropped']}, "
          f"not watched {live['looks_unwatched']}, frames {live['frames_published']}, viewer outbox "
          f"overflows {live['viewer_overflows']}")


if __name__ == "__main__":
    main()
