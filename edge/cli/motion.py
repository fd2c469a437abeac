"""`eyevla-edge preset save|list|goto|delete`, `continuous` and `stop`: the daemon's motion verbs.

All go through the running daemon's API (`--api`, `--token`, `--config` as for `look`), which owns the
mount; the presets live in its state directory. Errors are one line with the fix, exit 1.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from typing import Any

import click

from edge.cli.run import _client_from, _pose


def _api_options(func: Callable[..., Any]) -> Callable[..., Any]:
    for option in (
        click.option("--json", "as_json", is_flag=True, help="Print the daemon's JSON answer."),
        click.option("--config", "config_path", type=click.Path(dir_okay=False), help="TOML config to read."),
        click.option("--token", help="Bearer token  [default: token from the config]"),
        click.option(
            "--api", help="Daemon address HOST:PORT or unix:PATH  [default: listen from the config]"
        ),
    ):
        func = option(func)
    return func


def _call(
    api: str | None,
    token: str | None,
    config_path: str | None,
    method: str,
    path: str,
    body: Any = None,
    timeout_s: float = 60.0,
) -> dict[str, Any]:
    from edge.daemon.errors import ServiceError

    client = _client_from(api, token, config_path, timeout_s)
    try:
        return client.call(method, path, body)
    except ServiceError as exc:
        raise click.ClickException(exc.message + (f" ({exc.fix})" if exc.fix else "")) from None


def _echo(got: dict[str, Any], as_json: bool, text: str) -> None:
    click.echo(json.dumps(got, indent=2) if as_json else text)


@click.group("preset")
def preset() -> None:
    """Named poses the daemon keeps in its state directory (they survive restarts)."""


@preset.command("save")
@click.argument("name")
@_api_options
def preset_save(
    name: str, api: str | None, token: str | None, config_path: str | None, as_json: bool
) -> None:
    """Save the mount's current pose as NAME (replacing one of that name)."""
    got = _call(api, token, config_path, "POST", "/v1/presets", {"name": name})
    _echo(got, as_json, f"saved {name}: {_pose(got['pose'])}")


@preset.command("list")
@_api_options
def preset_list(api: str | None, token: str | None, config_path: str | None, as_json: bool) -> None:
    """List the saved presets."""
    got = _call(api, token, config_path, "GET", "/v1/presets")
    lines = [f"{name:16s} {_pose(pose)}" for name, pose in got["presets"].items()] or ["no presets saved"]
    _echo(got, as_json, "\n".join(lines))


@preset.command("goto")
@click.argument("name")
@_api_options
def preset_goto(
    name: str, api: str | None, token: str | None, config_path: str | None, as_json: bool
) -> None:
    """Move to preset NAME (clamped to the soft limits of now; says so)."""
    got = _call(api, token, config_path, "POST", f"/v1/presets/{name}/goto")
    note = f"  ({'; '.join(got['clamped'])})" if got.get("clamped") else ""
    _echo(got, as_json, f"at {name}: {_pose(got['pose'])}{note}")


@preset.command("delete")
@click.argument("name")
@_api_options
def preset_delete(
    name: str, api: str | None, token: str | None, config_path: str | None, as_json: bool
) -> None:
    """Forget preset NAME."""
    got = _call(api, token, config_path, "DELETE", f"/v1/presets/{name}")
    _echo(got, as_json, f"deleted {name}")


@click.command("continuous")
@click.option("--pan", type=click.FloatRange(-1, 1), default=0.0, show_default=True,
              help="Pan velocity, a fraction of the axis's top speed (positive right).")
@click.option("--tilt", type=click.FloatRange(-1, 1), default=0.0, show_default=True,
              help="Tilt velocity, a fraction of the axis's top speed (positive up).")
@click.option("--zoom", type=click.FloatRange(-1, 1), default=0.0, show_default=True,
              help="Zoom velocity, a fraction of the axis's top speed (positive narrower).")
@click.option(
    "--for-s",
    "duration_s",
    type=click.FloatRange(min=0),
    default=1.0,
    show_default=True,
    help="Keep moving this long (renewing the dead-man), then stop.",
)
@_api_options
def continuous(
    pan: float,
    tilt: float,
    zoom: float,
    duration_s: float,
    api: str | None,
    token: str | None,
    config_path: str | None,
    as_json: bool,
) -> None:
    """Move at a velocity for --for-s seconds (never past the soft limits), then stop."""
    body = {"pan": pan, "tilt": tilt, "zoom": zoom, "timeout_s": 1.0}
    end = time.monotonic() + duration_s
    got = _call(api, token, config_path, "POST", "/v1/continuous", body)
    try:
        while time.monotonic() < end:  # renew at twice the dead-man's rate: one late answer is not a stop
            time.sleep(min(0.5, max(0.0, end - time.monotonic())))
            if time.monotonic() < end:
                got = _call(api, token, config_path, "POST", "/v1/continuous", body)
    finally:
        stopped = _call(api, token, config_path, "POST", "/v1/stop")
    _echo(
        {**got, "stop": stopped},
        as_json,
        f"moved for {duration_s:g} s towards {_pose(got['heading_for'])}; stopped",
    )


@click.command("stop")
@_api_options
def stop(api: str | None, token: str | None, config_path: str | None, as_json: bool) -> None:
    """Stop the mount now (ends a continuous move, aborts the current request)."""
    got = _call(api, token, config_path, "POST", "/v1/stop")
    _echo(got, as_json, "stopped")


COMMANDS = (preset, continuous, stop)
