"""The API's first-run rough edges: /metrics without the token (as the README says), a bad JSON body's
fix showing the path's own fields, and every daemon log line in one logfmt format."""

from __future__ import annotations

import io
import json
import logging

import pytest
from test_api import daemon  # noqa: F401 - the fixture: a Service on an instant mount behind the API


def test_metrics_answer_without_the_token_and_everything_else_needs_it(daemon):  # noqa: F811
    _, _, _, client = daemon(token="s3cret")
    from edge.daemon.api import ApiClient

    anonymous = ApiClient(client.address)
    client.call("GET", "/v1/status")  # one counted request
    status, headers, body = anonymous.request("GET", "/metrics")
    assert status == 200 and headers["content-type"].startswith("text/plain")
    assert b'eyevla_http_requests_total{code="200",path="/v1/status"} 1' in body
    assert anonymous.request("GET", "/v1/status")[0] == 401
    assert anonymous.request("POST", "/v1/stop", raw=b"")[0] == 401


@pytest.mark.parametrize("path, field", [("/v1/move", "pan_deg"), ("/v1/look", "instruction"),
                                         ("/v1/home", "axes")])
def test_a_bad_json_body_is_answered_with_an_example_for_its_own_path(daemon, path, field):  # noqa: F811
    _, _, _, client = daemon()
    status, _, body = client.request("POST", path, raw=b"{not json")
    answer = json.loads(body)
    assert status == 400 and answer["error"] == "bad_json"
    assert f'"{field}"' in answer["fix"]
    if path != "/v1/look":
        assert "instruction" not in answer["fix"]


LINE = (r"^ts=\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z level=(debug|info|warning|error) event=\S+"
        r"( \w+=(\"[^\"]*\"|\S+))*$")


@pytest.fixture
def log_stream():
    from edge.daemon.logs import setup_logging

    stream = io.StringIO()
    setup_logging("info", stream)
    yield stream
    setup_logging("warning")


def test_every_line_the_daemon_logs_is_one_logfmt_format(log_stream, daemon):  # noqa: F811
    import re

    from edge.daemon.logs import log_event
    from edge.inference.providers import log_fields
    from edge.inference.runtime import provider_fields

    log_event("starting", port="sim://", camera="sim:generate")
    log_fields(logging.INFO, "providers", **provider_fields(
        {"vision": {"providers": ["CPUExecutionProvider"], "nodes": {}},
         "decoder": {"providers": ["CUDAExecutionProvider", "CPUExecutionProvider"],
                     "nodes": {"CUDAExecutionProvider": 40, "CPUExecutionProvider": 2}, "kv_cache": "cuda"}}))
    logging.getLogger("firmware_bridge.grbl").warning("setting $21=0 temporarily (x = 1)")
    _, _, _, client = daemon()
    client.look("What is the brand of the pen?", start_pose="current")
    lines = log_stream.getvalue().splitlines()
    assert len(lines) >= 4
    for line in lines:
        assert re.match(LINE, line), line
    providers = next(line for line in lines if "event=providers" in line)
    assert "{" not in providers and "decoder=cuda,cpu" in providers and "decoder_kv_cache=cuda" in providers
    assert any('event=log logger=firmware_bridge.grbl message="setting $21=0' in line for line in lines)
    look = next(line for line in lines if "event=look_done" in line)
    assert 'instruction="What is the brand of the pen?"' in look
