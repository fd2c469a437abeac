"""`eyevla-edge doctor`: check a device install before filing a bug (or before the service starts).

One line per check, ok / warn / fail with the fix (`edge.cli.doctor_checks`); exit 1 when any check
fails. Settings come from the options, else from the config file (`/etc/eyevla/edge.toml` when it
exists). `--quick` is for the unit's ExecStartPre: Python, packages, the config and the bundle's
files (no hashes: the daemon verifies them), nothing that waits on hardware.
"""

from __future__ import annotations

import json
from pathlib import Path

import click

from edge.cli import doctor_checks as checks

DEFAULT_LOCK = Path(__file__).resolve().parents[2] / "constraints" / "device.txt"  # a source checkout


@click.command("doctor")
@click.option("--config", "config_path", type=click.Path(dir_okay=False),
              help="The daemon's config file (default /etc/eyevla/edge.toml when it exists).")
@click.option("--bundle", help="Bundle directory or 'reference' (default: the config's, else reference).")
@click.option("--camera", help="Camera spec to open (default: the config's; none: not opened).")
@click.option("--port", help="Mount port to check (default: the config's).")
@click.option("--user", help="Check the port for this user, e.g. the service's 'eyevla' (default: you).")
@click.option("--lock", "lock_path", type=click.Path(dir_okay=False),
              help="The tested lock to compare versions with (default: constraints/device.txt of a "
                   "source checkout).")
@click.option("--quick", is_flag=True, help="Only what needs no hardware and no hashing (ExecStartPre).")
@click.option("--json", "as_json", is_flag=True, help="One JSON object instead of lines.")
def doctor(config_path: str | None, bundle: str | None, camera: str | None, port: str | None,
           user: str | None, lock_path: str | None, quick: bool, as_json: bool) -> None:
    """Check Python, packages, CPU, bundle, camera, port, config and service; exit 1 on a failure."""
    from edge.daemon.config import DEFAULT_CONFIG_PATH

    config = Path(config_path) if config_path else (DEFAULT_CONFIG_PATH if DEFAULT_CONFIG_PATH.exists()
                                                    else None)
    lock = Path(lock_path) if lock_path else (DEFAULT_LOCK if DEFAULT_LOCK.is_file() else None)
    config_checks, values = checks.check_config(config)

    def named(what: str, given: str | None, option: str, check):
        if given is None and values is None:  # the config names it, and did not parse
            return [checks.unknown_from_config(config, what, option)]
        return check(given if given is not None else values.get(what))

    found = [*checks.check_python(), *checks.check_dependencies(lock), *checks.check_onnxruntime(),
             *checks.check_cpu(), *config_checks,
             *named("bundle", bundle, "--bundle", lambda b: checks.check_bundle(b, quick))]
    if not quick:
        found += [*named("camera", camera, "--camera", checks.check_camera),
                  *named("port", port, "--port", lambda p: checks.check_port(p, user)),
                  *checks.check_systemd()]
    failed = [c for c in found if c.level == checks.FAIL]
    if as_json:
        click.echo(json.dumps({"ok": not failed, "checks": [c.__dict__ for c in found]}, indent=2))
    else:
        for check in found:
            click.echo(check.line())
        warned = sum(c.level == checks.WARN for c in found)
        click.echo(f"{len(found)} checks: {len(failed)} failed, {warned} warnings")
    if failed:
        raise SystemExit(1)
