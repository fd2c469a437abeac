"""Mount commands of `eyevla-edge`: find-port, home, jog, move, status, mock.

Each takes `--port` (a device path, /dev/serial/by-id/..., a pty path, or `sim://` for the
in-process mock firmware) and `--bridge grbl|modbus`. Errors are one line with the fix, exit 1.
Nothing heavy is imported at module import time.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

_port_option = click.option(
    "--port",
    envvar="EYEVLA_PORT",
    required=True,
    help="Mount port: /dev/ttyUSB0, /dev/serial/by-id/..., a pty path, or sim:// (mock firmware). "
    "Env: EYEVLA_PORT.",
)
_bridge_option = click.option(
    "--bridge", type=click.Choice(["grbl", "modbus", "onvif"]), default="grbl", show_default=True,
    help="Firmware protocol (onvif: --port onvif://USER@HOST:PORT, password in $EYEVLA_ONVIF_PASSWORD).",
)  # fmt: skip
_baud_option = click.option("--baud", type=int, default=None, help="Serial baud rate (GRBL default 115200).")
_limits_option = click.option(
    "--limits",
    "limits_file",
    type=click.Path(exists=True, dir_okay=False),
    help="Soft limits: a calibration file (its `soft_limits`) or a JSON {axis: {min, max}}.",
)


def mount_options(func: Callable[..., Any]) -> Callable[..., Any]:
    for option in (_limits_option, _baud_option, _bridge_option, _port_option):
        func = option(func)
    return func


def load_soft_limits(path: str | None) -> Any:
    """SoftLimits from a calibration file (key `soft_limits`) or a bare soft-limits JSON."""
    from firmware_bridge import MountConfigError, SoftLimits

    if path is None:
        return None
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise click.ClickException(f"cannot read soft limits from {path}: {exc}") from None
    if isinstance(data, dict) and "soft_limits" in data:
        data = data["soft_limits"]
    try:
        return SoftLimits.from_dict(data)
    except MountConfigError as exc:
        raise click.ClickException(f"{path}: {exc}") from None


def port_bridge_problem(port: str | None, bridge: str | None) -> str | None:
    """What is wrong with a port/bridge pair that the opener would only call an unknown protocol: a
    `tcp://` address is a Modbus TCP gateway, which needs `--bridge modbus`. None when they fit."""
    if port and port.lower().startswith("onvif://") and (bridge or "grbl") != "onvif":
        return (f"--port {port} is an ONVIF camera, but the bridge is {bridge or 'grbl'}; add --bridge onvif "
                f"(bridge = \"onvif\" in edge.toml)")
    if port and port.lower().startswith("tcp://") and (bridge or "grbl") != "modbus":
        return (f"--port {port} is a Modbus TCP address, but the bridge is {bridge or 'grbl'}; add "
                f"--bridge modbus (bridge = \"modbus\" in edge.toml), or give a serial port for Grbl")
    return None


def limit_message(exc: Any) -> str:
    """A LimitError in the command line's words (the firmware bridge's names the Python argument too)."""
    lo, hi = exc.allowed
    return (f"{exc.axis} target {exc.requested:g} is outside the soft limits [{lo:g}, {hi:g}]: request a "
            f"target inside the range, or pass --clamp")


def open_cli_mount(port: str, bridge: str, baud: int | None, limits_file: str | None) -> Any:
    """open_mount for a CLI command; MountError becomes a one-line ClickException."""
    from firmware_bridge import MountError, open_mount

    problem = port_bridge_problem(port, bridge)
    if problem:
        raise click.UsageError(problem)
    opts: dict[str, Any] = {}
    if baud is not None:
        opts["baudrate"] = baud
    try:
        return open_mount(port, bridge=bridge, limits=load_soft_limits(limits_file), **opts)
    except MountError as exc:
        raise click.ClickException(str(exc)) from None


def _run(
    port: str, bridge: str, baud: int | None, limits_file: str | None, action: Callable[[Any], None]
) -> None:
    from firmware_bridge import LimitError, MountError

    mount = open_cli_mount(port, bridge, baud, limits_file)
    try:
        with mount:
            action(mount)
    except LimitError as exc:
        raise click.ClickException(limit_message(exc)) from None
    except MountError as exc:
        raise click.ClickException(str(exc)) from None


def _pose_text(pose: Any) -> str:
    return f"pan {pose.pan_deg:.3f} deg, tilt {pose.tilt_deg:.3f} deg, zoom {pose.zoom_units:.3f} units"


@click.command("home")
@mount_options
@click.option("--timeout", type=float, default=None,
              help="Seconds for the cycle [default: from the firmware's homing settings].")
def home_command(port: str, bridge: str, baud: int | None, limits_file: str | None,
                 timeout: float | None) -> None:
    """Run the homing cycle on all axes and print the homed pose."""

    def action(mount: Any) -> None:
        click.echo(f"homed: {_pose_text(mount.home(timeout=timeout or mount.homing_deadline()))}")

    _run(port, bridge, baud, limits_file, action)


def _move_command(name: str, relative: bool) -> click.Command:
    what = "relative step" if relative else "absolute target"
    summary = "Step the mount relative to where it is" if relative else "Move the mount to an absolute pose"

    @click.command(name)
    @mount_options
    @click.option("--pan", type=float, default=None, help=f"Pan {what}, degrees (positive right).")
    @click.option("--tilt", type=float, default=None, help=f"Tilt {what}, degrees (positive up).")
    @click.option("--zoom", type=float, default=None, help=f"Zoom {what}, zoom units (larger is narrower).")
    @click.option("--clamp", is_flag=True, help="Clamp to the soft limits instead of refusing (says so).")
    @click.option("--home", "home_first", is_flag=True, help="Home first (a fresh connection is un-homed).")
    @click.option("--timeout", type=float, default=None,
                  help="Seconds for the move [default: from the firmware's rates and accelerations].")
    def command(
        port: str,
        bridge: str,
        baud: int | None,
        limits_file: str | None,
        pan: float | None,
        tilt: float | None,
        zoom: float | None,
        clamp: bool,
        home_first: bool,
        timeout: float | None,
    ) -> None:
        if pan is None and tilt is None and zoom is None:
            raise click.UsageError("give at least one of --pan, --tilt, --zoom")

        def action(mount: Any) -> None:
            if home_first:
                mount.home(timeout=mount.homing_deadline())
            if relative:
                result = mount.move_by(pan or 0.0, tilt or 0.0, zoom or 0.0, clamp=clamp, timeout=timeout)
            else:
                result = mount.move_to(pan, tilt, zoom, clamp=clamp, timeout=timeout)
            for note in result.clamped:
                click.echo(f"note: {note}", err=True)
            click.echo(f"at {_pose_text(result.pose)}")

        _run(port, bridge, baud, limits_file, action)

    command.help = f"{summary} within the soft limits (axes not given stay), then print the pose."
    return command


jog_command = _move_command("jog", relative=True)
move_command = _move_command("move", relative=False)


@click.command("status")
@mount_options
@click.option("--json", "as_json", is_flag=True, help="Print the status as JSON.")
def status_command(port: str, bridge: str, baud: int | None, limits_file: str | None, as_json: bool) -> None:
    """Print the mount's state, pose, homed axes, alarm and firmware identity."""

    def action(mount: Any) -> None:
        status = mount.status()
        if as_json:
            click.echo(json.dumps({**status.to_dict(), "limits": mount.limits.to_dict()}, indent=2))
            return
        homed = ", ".join(f"{a} {'yes' if h else 'no'}" for a, h in status.homed.items())
        click.echo(f"port:     {status.port} ({status.firmware})")
        click.echo(f"state:    {status.detail or status.state.value}")
        unreferenced = "" if status.all_homed else "  (firmware's count; not homed, so not referenced)"
        click.echo(f"pose:     {_pose_text(status.pose) + unreferenced if status.pose else 'unknown'}")
        click.echo(f"homed:    {homed}")
        if status.alarm:
            click.echo(f"alarm:    {status.alarm}")

    _run(port, bridge, baud, limits_file, action)


@click.command("find-port")
@click.option(
    "--interactive/--list", default=None,
    help="Find the mount by unplugging it (default when run in a terminal), or just list the ports.",
)  # fmt: skip
def find_port_command(interactive: bool | None) -> None:
    """List serial ports (device, stable by-id path, description, serial number); interactively,
    find the mount's port by unplugging it."""
    import sys

    from firmware_bridge.ports import describe_ports, list_ports

    if interactive is None:
        interactive = sys.stdin.isatty()
    before = list_ports()
    click.echo(describe_ports(before) if before else "no serial ports found")
    if not interactive:
        return
    click.prompt("Unplug the mount's USB cable and press Enter", default="", show_default=False)
    after = {p.device for p in list_ports()}
    gone = [p for p in before if p.device not in after]
    if len(gone) == 1:
        port = gone[0]
        click.echo(f"the mount is on {port.stable_path}  (plug it back in; use --port {port.stable_path})")
    elif not gone:
        raise click.ClickException("no port disappeared: was the cable connected? run find-port again")
    else:
        raise click.ClickException(
            f"several ports disappeared ({', '.join(p.device for p in gone)}): unplug only the mount"
        )


@click.command("mock")
@click.option("--bridge", type=click.Choice(["grbl", "modbus", "onvif"]), default="grbl", show_default=True,
              help="grbl: the Grbl 1.1 mock on a pty; modbus: three simulated Modbus drives; onvif: a mock "
                   "ONVIF PTZ camera on 127.0.0.1 (an optical head over the virtual camera's scene, its "
                   "picture as snapshots and on RTSP).")
@click.option("--transport", type=click.Choice(["rtu", "tcp"]), default="rtu", show_default=True,
              help="Modbus only: RTU on a pty, or TCP on 127.0.0.1 (an ephemeral port).")
@click.option("--link", type=click.Path(dir_okay=False), help="Also make this symlink to the pty.")
@click.option("--fast", is_flag=True, help="Grbl: test speeds, moves and homing in milliseconds.")
@click.option("--rate", type=float, help="Grbl: max rate of every axis, deg/min ($110-$112).")
@click.option("--accel", type=float, help="Grbl: acceleration of every axis, deg/s^2 ($120-$122).")
@click.option("--backlash", type=float, default=0.0, show_default=True,
              help="Grbl: backlash of every axis (deg / zoom units).")
@click.option("--pose-file", type=click.Path(dir_okay=False),
              help="Grbl: keep the simulated optics' pose (backlash included) in this JSON file, for a "
                   "virtual camera in another process: `--camera 'sim:generate?pose_file=FILE'`. Without "
                   "it such a camera sees the firmware's position, which has no backlash.")
@click.option("--password-file", type=click.Path(dir_okay=False),
              help="ONVIF: the camera's password (first line) for user admin; without it, no authentication.")
def mock_command(bridge: str, transport: str, link: str | None, fast: bool, rate: float | None,
                 accel: float | None, backlash: float, pose_file: str | None,
                 password_file: str | None) -> None:
    """Start mock firmware and print its port (a pty path, tcp://HOST:PORT or onvif://admin@HOST:PORT);
    Ctrl-C stops it."""
    if password_file and bridge != "onvif":
        raise click.UsageError("--password-file is for --bridge onvif")
    if bridge == "onvif":
        _serve_onvif(password_file)
    elif bridge == "modbus":
        grbl_only = {"--fast": fast, "--rate": rate, "--accel": accel, "--backlash": backlash or None,
                     "--pose-file": pose_file}
        given = [name for name, value in grbl_only.items() if value]
        if given:
            raise click.UsageError(f"{', '.join(given)} only apply to the Grbl mock; drop them or use "
                                   f"--bridge grbl")
        if link and transport == "tcp":
            raise click.UsageError("--link makes a symlink to a pty: use it with --transport rtu")
        _serve_modbus(transport, link)
    else:
        if transport != "rtu":
            raise click.UsageError("--transport is for --bridge modbus (the Grbl mock is a serial pty)")
        _serve_grbl(link, fast, rate, accel, backlash, pose_file)


def _wait_for_stop(every: Callable[[], None] | None = None) -> None:
    """Block until SIGTERM or Ctrl-C, calling `every()` about 20 times a second."""
    import signal
    import threading

    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    try:
        while not done.wait(0.05):
            if every is not None:
                every()
    except KeyboardInterrupt:
        pass


def write_pose_file(path: Path, pose: Any) -> None:
    """Replace `path` atomically with {"pan_deg", "tilt_deg", "zoom_units"}: a reader never sees half."""
    import os

    pan, tilt, zoom = pose
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps({"pan_deg": pan, "tilt_deg": tilt, "zoom_units": zoom}))
    os.replace(tmp, path)


def _serve_grbl(link: str | None, fast: bool, rate: float | None, accel: float | None, backlash: float,
                pose_file: str | None) -> None:
    from firmware_bridge import MountError
    from firmware_bridge.mock import AXES, GrblSimulator

    try:
        sim = GrblSimulator(
            fast=fast, rate_mm_min=rate, accel_mm_s2=accel, link=link,
            backlash=dict.fromkeys(AXES, backlash),
        )  # fmt: skip
    except (MountError, OSError) as exc:
        raise click.ClickException(f"cannot start the mock: {exc}") from None
    with sim:
        publish = None
        if pose_file:
            path = Path(pose_file)

            def publish() -> None:
                write_pose_file(path, sim.physical_pose())

            try:
                publish()
            except OSError as exc:
                raise click.ClickException(f"--pose-file {pose_file}: {exc.strerror}") from None
        click.echo(sim.path)
        where = f" (link {link})" if link else ""
        hint = f"try `eyevla-edge status --port {sim.path}`"
        click.echo(f"mock Grbl 1.1h on {sim.path}{where}: {hint}", err=True)
        if backlash and not pose_file:
            click.echo("note: a virtual camera in another process sees the firmware's position, not the "
                       "backlash; pass --pose-file FILE and give the camera sim:...?pose_file=FILE", err=True)
        _wait_for_stop(publish)


def _serve_modbus(transport: str, link: str | None) -> None:
    from firmware_bridge.mock import DriveSimulator

    with DriveSimulator() as sim:
        try:
            url = sim.start(transport)
        except (OSError, RuntimeError) as exc:
            raise click.ClickException(f"cannot start the simulated drives: {exc}") from None
        if link:
            link_path = Path(link)
            link_path.unlink(missing_ok=True)
            link_path.symlink_to(url)
        click.echo(url)
        where = f" (link {link})" if link else ""
        click.echo(f"simulated Modbus drives ({transport.upper()}) on {url}{where}: try `eyevla-edge "
                   f"status --bridge modbus --port {link or url}`", err=True)
        _wait_for_stop()


def _serve_onvif(password_file: str | None) -> None:
    from edge.sim.onvif_picture import optical_picture
    from firmware_bridge import MountError
    from firmware_bridge.mock.onvif_camera import MockOnvifCamera
    from firmware_bridge.onvif.address import read_password

    try:
        password = read_password(password_file, env={}) if password_file else None
    except MountError as exc:
        raise click.ClickException(str(exc)) from None
    with MockOnvifCamera(password=password, picture=optical_picture()) as camera:
        address = f"onvif://admin@127.0.0.1:{camera.port}"
        click.echo(address)
        g = camera.ptz.geometry
        click.echo(f"mock ONVIF PTZ camera on {address} (pan ±1 = ±{g.pan_deg_per_unit:g} deg, tilt ±1 = "
                   f"±{g.tilt_deg_per_unit:g} deg, magnification 1 + {g.mag_max - 1:g}·z^"
                   f"{g.zoom_exponent:g}; its picture on {camera.rtsp.url} and as snapshots: --camera "
                   f"onvif or onvif:snapshot)", err=True)
        _wait_for_stop()


COMMANDS = (find_port_command, home_command, jog_command, move_command, status_command, mock_command)
