"""`eyevla-edge run`'s options against edge.toml's keys, waiting for the mount's device, and `look`
without the daemon's config file (issue 12 §2, §3)."""

from __future__ import annotations

import dataclasses

import click
import pytest
from click.testing import CliRunner

from edge.cli import run as run_cli
from edge.cli.main import main
from edge.daemon.config import EdgeConfig

RUN_ONLY = {"config_path", "wait_for_port_s"}  # command-line only: which file, how long to wait


def test_run_has_an_option_for_every_config_key():
    keys = {f.name for f in dataclasses.fields(EdgeConfig)}
    options = {p.name for p in run_cli.run.params if isinstance(p, click.Option)} - {"help"}
    assert keys - options == set(), f"edge.toml keys without a `run` option: {sorted(keys - options)}"
    assert options - keys == RUN_ONLY, f"`run` options that are no edge.toml key: {options - keys - RUN_ONLY}"
    for p in run_cli.run.params:  # the option is the key with dashes: key foo_bar = --foo-bar
        if p.name in keys:
            assert f"--{p.name.replace('_', '-')}" in p.opts, p.opts


def test_the_new_options_reach_the_config(monkeypatch, tmp_path):
    seen = {}

    from edge.daemon.config import load_config

    def config_from(path, options):
        seen["config"] = load_config(path, options, default_path=tmp_path / "none.toml")
        raise click.ClickException("stop here")

    monkeypatch.setattr(run_cli, "_config_from", config_from)
    result = CliRunner().invoke(main, [
        "run", "--port", "sim://", "--providers", "CUDAExecutionProvider,CPUExecutionProvider",
        "--token", "t", "--allow-remote", "--listen", "0.0.0.0:8765", "--home-pose", "10,-5,0",
        "--pan-limits-deg", "-90,90", "--tilt-limits-deg=-30:30", "--zoom-limits-units", "0,500",
        "--move-timeout-s", "12.5", "--max-body-bytes", "2048", "--max-instruction-chars", "100",
        "--frames-kept", "4"])
    assert "stop here" in result.output, result.output
    c = seen["config"]
    assert c.providers == ("CUDAExecutionProvider", "CPUExecutionProvider") and c.token == "t"
    assert c.allow_remote and c.home_pose == (10.0, -5.0, 0.0) and c.pan_limits_deg == (-90.0, 90.0)
    assert c.tilt_limits_deg == (-30.0, 30.0) and c.zoom_limits_units == (0.0, 500.0)
    assert c.move_timeout_s == 12.5 and c.max_body_bytes == 2048 and c.max_instruction_chars == 100
    assert c.frames_kept == 4
    bad = CliRunner().invoke(main, ["run", "--home-pose", "1,2"])
    assert bad.exit_code == 2 and "3 comma-separated numbers" in bad.output


def test_wait_for_port_says_what_it_waits_for_and_returns_when_it_appears(tmp_path):
    port = tmp_path / "eyevla-mount"
    said, sleeps = [], []

    def sleep(_s):  # the device node appears after the third poll: no real waiting in the test
        sleeps.append(_s)
        if len(sleeps) == 3:
            port.write_text("")

    run_cli.wait_for_port(str(port), 120, said.append, sleep=sleep, clock=lambda: 0.0)
    assert len(sleeps) == 3 and said == [f"waiting for {port} (up to 120 s)"]


def test_wait_for_port_gives_up_naming_the_udev_rule(tmp_path):
    port = str(tmp_path / "eyevla-mount")
    now = [0.0]

    def sleep(s):
        now[0] += s

    with pytest.raises(click.ClickException, match=r"did not appear in 5 s.*99-eyevla.rules.*find-port"):
        run_cli.wait_for_port(port, 5, lambda _m: None, sleep=sleep, clock=lambda: now[0])
    assert now[0] >= 5
    run_cli.wait_for_port("sim://?fast=1", 5, pytest.fail)  # URLs are not waited for
    run_cli.wait_for_port(port, 0, pytest.fail)             # nor is anything without --wait-for-port


def test_run_waits_for_the_port_before_start_up(monkeypatch, tmp_path):
    said = []
    monkeypatch.setattr("edge.daemon.sdnotify.Notifier.status", lambda self, text: said.append(text))
    cfg = tmp_path / "edge.toml"
    cfg.write_text(f'port = "{tmp_path / "absent"}"\n')
    clock = iter(range(0, 10_000, 10))
    wait = run_cli.wait_for_port
    monkeypatch.setattr(run_cli, "wait_for_port", lambda *a, **k: wait(*a, **k, sleep=lambda _s: None,
                                                                        clock=lambda: float(next(clock))))
    result = CliRunner().invoke(main, ["run", "--config", str(cfg), "--wait-for-port", "30"])
    assert result.exit_code == 1 and "did not appear in 30 s" in result.output
    assert said[0].startswith(f"waiting for {tmp_path / 'absent'}")


def test_look_with_api_does_not_read_the_default_config(monkeypatch, tmp_path):
    unreadable = tmp_path / "edge.toml"
    unreadable.mkdir()  # exists but cannot be read as a file, as /etc/eyevla/edge.toml for a normal user
    monkeypatch.setattr("edge.daemon.config.DEFAULT_CONFIG_PATH", unreadable)
    result = CliRunner().invoke(main, ["look", "find the cup", "--api", "127.0.0.1:9"])
    assert result.exit_code == 1 and "cannot reach" in result.output and "edge.toml" not in result.output
    result = CliRunner().invoke(main, ["look", "find the cup"])
    assert result.exit_code == 1 and "cannot be read" in result.output and "--api" in result.output


def test_the_demo_prints_no_fill_for_a_target_outside_the_frame():
    from edge.cli.demo import _verdict_text
    from edge.geometry import Completion

    outside = _verdict_text(Completion(False, (0.7, 0.1), 0.31))
    assert "31%" not in outside and "not wholly in the frame" in outside and "inside frame no" in outside
    assert "fill 40%" in _verdict_text(Completion(True, (0.05, 0.02), 0.40))


def test_look_with_an_empty_instruction_says_what_to_type_not_a_json_body():
    for empty in ("", "   "):
        got = CliRunner().invoke(main, ["look", empty, "--api", "127.0.0.1:9"])  # nothing listens there
        assert got.exit_code == 2 and "INSTRUCTION is empty" in got.output, got.output
        assert 'eyevla-edge look "What is the brand of the pen?"' in got.output and "{" not in got.output


def test_a_bundle_error_names_its_path_once():
    from edge.cli.options import bundle_failure
    from edge.inference.bundle import BundleError

    named = bundle_failure("/srv/b", BundleError("/srv/b/tokenizer.json: sha256 does not match"))
    assert named.message == "/srv/b/tokenizer.json: sha256 does not match"
    assert bundle_failure("/srv/b", OSError("disk full")).message == "bundle /srv/b: disk full"
