"""`eyevla-edge demo` and `eyevla-edge look` through click, on the mock firmware and the tiny bundle."""

from __future__ import annotations

import cv2
import pytest
from click.testing import CliRunner

from edge.cli.main import main

pytestmark = pytest.mark.slow


def test_demo_prints_each_look_and_saves_frames(tmp_path, tiny_bundle_int8):
    out = tmp_path / "frames"
    result = CliRunner().invoke(main, ["demo", "--bundle", str(tiny_bundle_int8), "-n", "2",
                                       "--out", str(out)])
    assert result.exit_code == 0, result.output
    text = result.output
    for word in ("POST /v1/look", "target ", "reference: ", "  box  ", "  action  ", "moved to",
                 "  timings  ",
                 "completion ("):
        assert text.count(word) == 2, (word, text)
    assert "Mount parked" in text
    for i in (1, 2):
        for name in ("before", "after"):
            img = cv2.imread(str(out / f"look{i}-{name}.jpg"))
            assert img is not None and img.shape == (480, 640, 3)  # the reference camera


def test_look_client_and_its_errors(tmp_path, tiny_bundle_int8):
    from edge.cli.run import assemble
    from edge.daemon.config import load_config

    daemon = assemble(load_config(None, {
        "port": "sim://?fast=1", "camera": "sim:generate?seed=2&w=224&h=168", "bundle": str(tiny_bundle_int8),
        "listen": "127.0.0.1:0", "settle_ms": 0.0, "token": "t0k", "zoom_limits_units": [2, 900],
    }, default_path=tmp_path / "none.toml"))
    try:
        address = daemon.server.address
        runner = CliRunner()
        save = tmp_path / "after.jpg"
        result = runner.invoke(main, ["look", "Find the cup.", "--api", address, "--token", "t0k",
                                      "--save", str(save)])
        assert result.exit_code == 0, result.output
        assert "action " in result.output and "moved to" in result.output
        assert cv2.imread(str(save)) is not None
        result = runner.invoke(main, ["look", "Find the cup.", "--api", address, "--token", "nope"])
        assert result.exit_code == 1 and "bearer token" in result.output
        assert "Traceback" not in result.output
        result = runner.invoke(main, ["look", "   ", "--api", address, "--token", "t0k"])
        assert result.exit_code == 2 and "INSTRUCTION is empty" in result.output  # a usage error, not sent
    finally:
        daemon.stop()
    result = CliRunner().invoke(main, ["look", "Find the cup.", "--api", address])
    assert result.exit_code == 1 and "cannot reach" in result.output and "running" in result.output


def test_run_refuses_bad_settings_with_one_line(tmp_path, tiny_bundle_int8):
    bad = tmp_path / "edge.toml"
    bad.write_text('port = "sim://"\nstart_pose = "sideways"\n')
    result = CliRunner().invoke(main, ["run", "--config", str(bad)])
    assert result.exit_code == 1
    assert str(bad) in result.output and "start_pose" in result.output and "'home'" in result.output
    result = CliRunner().invoke(main, ["run", "--config", str(tmp_path / "missing.toml")])
    assert result.exit_code == 1 and "does not exist" in result.output
    good = tmp_path / "ok.toml"
    good.write_text('port = "sim://"\n')
    result = CliRunner().invoke(main, ["run", "--config", str(good)])
    assert result.exit_code == 1 and "no model bundle" in result.output
    result = CliRunner().invoke(main, ["run", "--config", str(good), "--bundle", str(tmp_path)])
    assert result.exit_code == 1 and "bundle" in result.output and "Traceback" not in result.output
    result = CliRunner().invoke(main, ["run", "--config", str(good), "--bundle", str(tiny_bundle_int8),
                                       "--camera", str(tmp_path / "missing.png")])
    assert result.exit_code == 1 and "missing.png" in result.output, result.output
