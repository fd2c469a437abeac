"""Opening a mount by URL (`open_mount`), `sim://` included: the factory above every backend and mock.

The one module that imports both a backend (`grbl`, `modbus`) and a simulator (`mock`): a `sim://`
URL starts an in-process simulator and opens the backend on it. Backends and simulators are
imported when a mount is opened, so `import firmware_bridge` stays light.
"""

from __future__ import annotations

import urllib.parse
from dataclasses import replace
from typing import TYPE_CHECKING, Any
from urllib.parse import parse_qsl, urlsplit

from firmware_bridge.errors import MountConfigError
from firmware_bridge.mount import Mount, SoftLimits

if TYPE_CHECKING:
    from firmware_bridge.grbl.mount import GrblMount
    from firmware_bridge.modbus.mount import ModbusMount
    from firmware_bridge.modbus.profile import AxisDrive, DriveProfile

__all__ = ["open_grbl_mount", "open_modbus_mount", "open_mount", "open_onvif_mount"]


def open_mount(url: str, bridge: str = "grbl", limits: SoftLimits | None = None, **opts: Any) -> Mount:
    """Open a mount by port URL.

    url: a device path (`/dev/ttyUSB0`, `/dev/serial/by-id/...`), a pseudo-terminal path, any
    pyserial URL, or `sim://` (GRBL bridge only: an in-process mock firmware on a pty; its query
    string sets mock options, e.g. `sim://?rate=60000&accel=20000`; the mount's `.simulator` is the
    mock). bridge: "grbl", "modbus" (Modbus URLs are defined by `firmware_bridge.modbus`) or "onvif"
    (`onvif://[USER@]HOST[:PORT]`, an ONVIF PTZ camera: `open_onvif_mount`).
    opts: backend options (e.g. baudrate, timeouts); unknown ones raise MountConfigError.
    """
    if bridge == "grbl":
        return open_grbl_mount(url, limits=limits, **opts)
    if bridge == "modbus":
        return open_modbus_mount(url, limits=limits, **opts)
    if bridge == "onvif":
        return open_onvif_mount(url, limits=limits, **opts)
    raise MountConfigError(f"unknown bridge {bridge!r}: use 'grbl', 'modbus' or 'onvif'")


# ---- GRBL ------------------------------------------------------------------------------------------
def open_grbl_mount(url: str, limits: SoftLimits | None = None, **opts: Any) -> GrblMount:
    """Open a Grbl mount (what `open_mount(url, bridge="grbl")` calls): `GrblMount.open`, and for
    `sim://?options` first a started `GrblSimulator` (`mock.simulator_from_query`), owned by the mount."""
    from firmware_bridge.grbl.mount import GrblMount

    if not url.startswith("sim://"):
        return GrblMount.open(url, limits=limits, **opts)
    from firmware_bridge.mock.grbl_query import simulator_from_query

    query = urllib.parse.parse_qs(urllib.parse.urlsplit(url).query, keep_blank_values=True)
    simulator = simulator_from_query(query).start()
    try:
        return GrblMount.open(url, limits=limits, **{**opts, "simulator": simulator, "owns_simulator": True})
    except BaseException:
        simulator.close()  # safe twice: GrblMount.open closes it itself once it owns it
        raise


# ---- ONVIF -----------------------------------------------------------------------------------------
ONVIF_OPTS = ("password_file", "password", "units", "state_dir")


def open_onvif_mount(url: str, limits: SoftLimits | None = None, **opts: Any) -> Mount:
    """Open an ONVIF PTZ camera (what `open_mount(url, bridge="onvif")` calls).

    url: `onvif://[USER@]HOST[:PORT][?profile=TOKEN&timeout_s=5]` (`firmware_bridge.onvif.address`).
    opts: password_file (its first line is the password; else $EYEVLA_ONVIF_PASSWORD), password (for
    callers that hold it already; never from a command line), units (a calibration's `units` map), state_dir.
    """
    from firmware_bridge.onvif.address import parse_onvif_url, read_password
    from firmware_bridge.onvif.link import OnvifLink
    from firmware_bridge.onvif.mount import OnvifMount

    unknown = sorted(set(opts) - set(ONVIF_OPTS))
    if unknown:
        raise MountConfigError(f"unknown ONVIF option(s) {unknown}: use {', '.join(ONVIF_OPTS)}")
    address = parse_onvif_url(url)
    password = opts.get("password")
    if password is None:
        password = read_password(opts.get("password_file"))
    link = OnvifLink(address, password)
    link.connect()
    return OnvifMount(link, limits=limits, units=opts.get("units"), state_dir=opts.get("state_dir"))


# ---- Modbus ----------------------------------------------------------------------------------------
_MOUNT_OPTS = (
    "profile",
    "axes",
    "timeout_s",
    "retries",
    "poll_interval_s",
    "trigger_settle_s",
    "baudrate",
    "parity",
    "stopbits",
    "bytesize",
)


def open_modbus_mount(url: str, limits: SoftLimits | None = None, **opts: Any) -> ModbusMount:
    """Open a Modbus mount (what `open_mount(url, bridge="modbus")` calls) and connect to it.

    url: `tcp://HOST:PORT`, a serial/pty path (RTU), or `sim://[?transport=tcp&...]` for an
    in-process simulator (query options go to `mock.DriveSimulator`). opts: profile (name
    or path), axes ({"pan": {"slave_id": 4, ...}} overrides of the profile's axes), timeout_s,
    retries, poll_interval_s, trigger_settle_s (how long a drive may take to show a trigger in its
    status bits), and serial settings baudrate/parity/stopbits/bytesize.
    """
    from firmware_bridge.modbus.bus import DriveBus
    from firmware_bridge.modbus.mount import ModbusMount
    from firmware_bridge.modbus.profile import load_profile, merge_axes

    unknown = sorted(set(opts) - set(_MOUNT_OPTS))
    if unknown:
        raise MountConfigError(f"unknown Modbus option(s) {unknown}: use {', '.join(_MOUNT_OPTS)}")
    profile = load_profile(opts.pop("profile", None))
    axes = merge_axes(profile, opts.pop("axes", None) or {})
    poll = float(opts.pop("poll_interval_s", 0.01))
    settle = float(opts.pop("trigger_settle_s", 0.2))
    simulator = None
    if url.startswith("sim://"):
        simulator, url, axes = _start_simulator(url, profile, axes)
        opts.setdefault("baudrate", simulator.baudrate)
    try:
        bus = DriveBus(url, profile, **opts)
        mount = ModbusMount(
            bus, axes, limits=limits, poll_interval_s=poll, trigger_settle_s=settle, simulator=simulator
        )
    except BaseException:
        if simulator is not None:
            simulator.stop()
        raise
    try:
        mount.connect()
    except BaseException:
        mount.close()
        raise
    return mount


SIM_OPTIONS = {
    "delay": "response_delay_s",
    "pulloff": "pulloff_units",
    "stall": "stall_alarm_s",
    "lag": "trigger_lag_s",
}


def _start_simulator(url: str, profile: DriveProfile, axes: dict[str, AxisDrive]) -> tuple[Any, str, dict]:
    """Start the in-process simulator for a `sim://` URL; returns (simulator, its URL, axes).

    Query options: transport=rtu|tcp, fast=1 (10x speeds, for demos and tests), delay (reply delay,
    s), pulloff (homing pull-off, mount units), stall (s a stalled motor runs before its alarm),
    lag (s a drive takes to start, and to update its status bits, after a trigger).
    """
    from firmware_bridge.mock.modbus_server import DriveSimulator

    kwargs: dict[str, float] = {}
    transport = "rtu"
    for key, value in parse_qsl(urlsplit(url).query):
        if key == "transport":
            if value not in ("rtu", "tcp"):
                raise MountConfigError(f"sim:// option transport={value!r}: use rtu or tcp")
            transport = value
            continue
        try:
            number = float(value)
        except ValueError:
            raise MountConfigError(f"sim:// option {key}={value!r} must be a number") from None
        if key == "fast":
            if number:
                axes = {a: _fast(d) for a, d in axes.items()}
        elif key in SIM_OPTIONS:
            kwargs[SIM_OPTIONS[key]] = number
        else:
            raise MountConfigError(
                f"unknown sim:// option {key!r} for the Modbus simulator: use transport, fast, "
                f"{', '.join(SIM_OPTIONS)}"
            )
    simulator = DriveSimulator(profile, axes, **kwargs)
    return simulator, simulator.start(transport=transport), axes


def _fast(drive: AxisDrive) -> AxisDrive:
    """The same axis 10x faster (motion and homing), within the drive's rpm range."""
    return replace(
        drive,
        max_rate_units_s=min(drive.max_rate_units_s * 10, drive.units_per_rev * 60000 / 60),
        homing_high_rpm=min(drive.homing_high_rpm * 10, 60000),
        homing_low_rpm=min(drive.homing_low_rpm * 10, 60000),
        accel_ms=max(1, drive.accel_ms // 10),
    )
