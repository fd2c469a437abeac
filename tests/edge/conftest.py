"""Fixtures of tests/edge: a recording made by a real daemon (`run --record`), shared by the tests of
what is done with recordings (replay, dataset).

- `daemon_recording`: a directory with one MCAP file of 3 looks that a daemon on the mock firmware
  (`sim://?fast=1`) and the virtual camera recorded with the reference bundle (the second look not
  executed). Read-only: copy it before writing labels beside it.
- `recording_daemon`: a function (record_dir, **config) -> a started daemon recording there.
"""

from __future__ import annotations

from pathlib import Path

import pytest

RECORDED_CAMERA = "sim:generate?seed=1"
RECORDED_INSTRUCTIONS = ("Where is the red cup?", "Find the book.", "What is the brand of the pen?")


def start_recording_daemon(record_dir: Path, **overrides):
    """A daemon (edge.cli.run.assemble) recording to `record_dir`; stop it with `.stop()`."""
    from edge.cli.run import assemble
    from edge.daemon.config import load_config

    config = load_config(None, {
        "port": "sim://?fast=1", "camera": RECORDED_CAMERA, "bundle": "reference", "listen": "127.0.0.1:0",
        "start_pose": "home", "settle_ms": 0.0, "threads": 1, "record": str(record_dir),
        "max_looks": 1,  # one recorded look per request (the reference bundle's auto default re-looks)
        **overrides,
    }, default_path=Path("/nonexistent/edge.toml"))
    return assemble(config)


@pytest.fixture(scope="session")
def daemon_recording(tmp_path_factory) -> Path:
    pytest.importorskip("mcap", reason="the `record` extra")
    from edge.daemon.api import ApiClient

    out = tmp_path_factory.mktemp("recording") / "rec"
    daemon = start_recording_daemon(out)
    try:
        client = ApiClient(daemon.server.address, timeout_s=120)
        for i, text in enumerate(RECORDED_INSTRUCTIONS):
            client.look(text, execute=i != 1)
    finally:
        daemon.stop()
    return out


@pytest.fixture
def recording_daemon():
    pytest.importorskip("mcap", reason="the `record` extra")
    return start_recording_daemon
