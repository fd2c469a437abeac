"""`eyevla-edge run` (the daemon) and `eyevla-edge look` (its client); the demo is in `edge.cli.demo`.

Nothing heavy is imported at module level: `eyevla-edge --help` stays fast.
"""

from __future__ import annotations

import json
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import click

from edge.cli.infer import THREADS_HELP, check_lines, clamp_lines
from edge.cli.options import action_source_option, bundle_failure, joined, providers_option

WARM_INSTRUCTION = "Look at the object in the centre."


# ---------------------------------------------------------------------- assembling the daemon
@dataclass
class Daemon:
    """The parts of a running daemon, built from an EdgeConfig by `assemble`."""

    config: Any
    service: Any
    server: Any
    camera: Any
    notifier: Any
    recorder: Any = None  # `--record`: edge.daemon.record.Recorder
    live: Any = None  # `--live`: edge.daemon.live.LivePublisher

    def stop(self) -> None:
        """Abort/park/close through the service (requests still arriving get 503 "shutting down" and
        the one in flight its answer), then stop the API and close the camera. Idempotent."""
        self.service.shutdown()
        self.server.stop()
        if self.recorder is not None:  # after the last look: its file gets its summary and footer
            self.recorder.close()
        if self.live is not None:  # before the camera: it reads /camera/live's frames
            self.live.close()
        self.camera.close()
        self.notifier.close()


def _simulator_of(service: Any) -> Any:
    mount = service.mount
    return getattr(mount, "simulator", None) if mount is not None else None


def _pose_source(service: Any):
    """For the virtual camera: the mock's physical pose (backlash included) when the mount is the
    in-process simulator, else the firmware's position."""
    last = [(0.0, 0.0, 0.0)]

    def pose() -> tuple[float, float, float]:
        sim = _simulator_of(service)
        try:
            last[0] = sim.physical_pose() if sim is not None else service.pose_tuple()
        except Exception:  # a lost link: the optics still point where they did
            pass
        return last[0]
    return pose


def _inject_sim_fault(mount: Any, fault: str) -> None:
    """Debug faults for `sim://`: a hard-limit alarm (ALARM:1) or a pulled cable."""
    sim = getattr(mount, "simulator", None)
    if sim is None:
        raise click.ClickException("fault injection needs the in-process simulator (--port sim://)")
    if fault == "alarm":
        sim.trip_limit("pan")
    elif fault == "disconnect":
        sim.disconnect()


def load_runtime(config: Any) -> Any:
    """The model runtime for config.bundle ("reference": the shipped model; verifies the bundle)."""
    from edge.inference.reference import resolve_bundle
    from edge.inference.runtime import Runtime

    options: dict[str, Any] = {"threads": config.threads}
    if config.providers:
        options["providers"] = list(config.providers)
    return Runtime.load(resolve_bundle(config.bundle), **options)


def assemble(config: Any, runtime: Any = None, notifier: Any = None, *, warm: bool = True) -> Daemon:
    """Start-up: verify the bundle, read the calibration, open the mount and the camera, home if
    needed, warm the model, start the worker and the API. Raises click.ClickException on failure."""
    from edge.camera.open import open_camera
    from edge.cli.mount import port_bridge_problem
    from edge.daemon.api import ApiServer
    from edge.daemon.errors import ServiceError
    from edge.daemon.logs import log_event
    from edge.daemon.sdnotify import Notifier
    from edge.daemon.service import Service
    from edge.frames import CameraError
    from edge.inference.bundle import BundleError
    from firmware_bridge import MountError, open_mount

    notifier = notifier or Notifier()
    if not config.port:
        raise click.ClickException("no mount port: pass --port /dev/ttyUSB0 (or sim://) or set port in "
                                   "/etc/eyevla/edge.toml")
    if port_bridge_problem(config.port, config.bridge):
        raise click.ClickException(str(port_bridge_problem(config.port, config.bridge)))
    if runtime is None:
        if not config.bundle:
            raise click.ClickException("no model bundle: pass --bundle DIR or set bundle in edge.toml "
                                       "(build one with `eyevla-export build`); --bundle reference runs "
                                       "the shipped reference model, trained on generated scenes only")
        notifier.status("verifying the bundle")
        t0 = time.monotonic()
        try:
            runtime = load_runtime(config)
        except (BundleError, ValueError, OSError) as exc:
            raise bundle_failure(config.bundle, exc) from None
        log_event("bundle_loaded", bundle=config.bundle, ms=(time.monotonic() - t0) * 1000)
    recorder = None
    if config.record:
        from edge.daemon.record import open_recorder

        try:
            recorder = open_recorder(config, runtime)
        except ImportError as exc:  # one line: which extra to install
            raise click.ClickException(str(exc)) from None
        except OSError as exc:
            raise click.ClickException(f"--record {config.record}: {exc}") from None
    live = None
    if config.live:  # before the mount: a missing SDK or a port in use fails at once, not after homing
        try:
            live = open_live(config, runtime)
        except click.ClickException:
            if recorder is not None:
                recorder.close()
            raise
    limits = camera_model = None
    if config.calibration:
        from edge.calibration.file import CalibrationFileError, load_calibration

        try:
            cal = load_calibration(config.calibration)
            limits, camera_model = cal.limits(), cal.camera_model()
        except (CalibrationFileError, ValueError, OSError) as exc:
            raise click.ClickException(f"calibration {config.calibration}: {exc}") from None
        log_event("calibration_loaded", path=config.calibration, unit=cal.unit_id)

    limits = config.soft_limits(limits)
    mount_opts: dict[str, Any] = {}
    if config.bridge == "onvif":  # the password never travels in the config object or the command line
        mount_opts["password_file"] = config.password_file
        if config.calibration and cal.units:
            mount_opts["units"] = cal.units

    def mount_factory():
        return open_mount(config.port, bridge=config.bridge, limits=limits, **mount_opts)

    service_box: list[Any] = []
    camera = server = None
    try:
        service = Service(config, mount_factory, lambda: grab(), runtime, camera_model=camera_model,
                          notifier=notifier,
                          fault_injector=_inject_sim_fault if config.debug_faults else None)
        service_box.append(service)
        log_event("max_looks_default", looks=service.max_looks_default, why=service.max_looks_why)
        service.recorder = recorder
        service.live = live
        # listening from the start: during start-up homing /healthz answers 503 "homing" with progress
        server = ApiServer(service, config)
        server.start()
        service.set_stage("opening")
        service.open_mount()
        notifier.status("opening the camera")
        is_sim = str(config.camera).startswith("sim:")
        if str(config.camera).startswith("onvif"):
            camera = _onvif_camera(service, config)
        else:
            camera = open_camera(config.camera, pose_source=_pose_source(service) if is_sim else None)
        if camera_model is None and is_sim:
            service.camera_model = camera.camera_model  # no calibration: the virtual camera's truth
        service.camera_source = camera  # GET /v1/status: its name (never a password) and whether lost
        log_event("camera_open", camera=camera.name)
        if getattr(camera, "stream_error", None):  # `--camera onvif` on snapshots: say why
            log_event("camera_stream_fallback", level="warning", camera=camera.name, why=camera.stream_error)

        def grab():
            # A frame exposed after this call began: one captured while the mount still moved would
            # show the wrong view (a background reader may hold a frame up to one period old).
            return camera.read_fresh().image

        if live is not None:  # /camera/live: the newest frame, never one the look waits for
            live.frame_source = camera.read_latest
        service.start(home=config.home_on_start, warm=warm)
    except (MountError, ServiceError, CameraError, ValueError, OSError) as exc:
        if server is not None:
            server.stop()
        _close_all(service_box, camera, recorder, live)
        raise click.ClickException(f"start-up failed: {exc}") from None
    return Daemon(config, service, server, camera, notifier, recorder, live)


def _onvif_camera(service: Any, config: Any) -> Any:
    """`--camera onvif` (the profile's RTSP stream, else its snapshots) or `onvif:snapshot`."""
    from edge.camera.onvif import open_onvif_camera
    from firmware_bridge.onvif.address import read_password

    if config.camera not in ("onvif", "onvif:snapshot"):
        raise ValueError(f"camera {config.camera!r}: use onvif (stream, else snapshots) or onvif:snapshot")
    link = getattr(service.mount, "link", None)
    if link is None:
        raise ValueError("--camera onvif needs --bridge onvif (the camera's picture comes from its mount)")
    password = read_password(config.password_file)
    return open_onvif_camera(link, password, prefer_stream=config.camera == "onvif")


def _close_all(service_box: list[Any], camera: Any, recorder: Any, live: Any) -> None:
    """What a failed start-up had opened, closed in reverse."""
    if service_box:
        service_box[0].shutdown(park=False)
    if live is not None:
        live.close()
    if camera is not None:
        camera.close()
    if recorder is not None:
        recorder.close()


def open_live(config: Any, runtime: Any) -> Any:
    """`--live`: the Foxglove WebSocket publisher (edge.daemon.live). ClickException in one line for a
    missing SDK (naming the extra) or an address it cannot bind."""
    from edge.daemon.live import open_live_publisher

    try:
        return open_live_publisher(config, runtime)
    except ImportError as exc:  # one line: which extra to install
        raise click.ClickException(str(exc)) from None
    except (OSError, RuntimeError) as exc:
        raise click.ClickException(f"--live {config.live}: {exc}; is another daemon publishing there? Give "
                                   f"live another port") from None


def _config_from(config_path: str | None, options: dict[str, Any]) -> Any:
    from edge.daemon.config import ConfigError, load_config

    try:
        return load_config(config_path, options)
    except ConfigError as exc:
        raise click.ClickException(str(exc)) from None


# ---------------------------------------------------------------------- eyevla-edge run
class _Numbers(click.ParamType):
    """`1,2` (or `1:2`) -> (1.0, 2.0): exactly `n` numbers; the config checks their meaning."""

    def __init__(self, n: int):
        self.n = n
        self.name = ",".join(["N"] * n)

    def convert(self, value: Any, param: Any, ctx: Any) -> Any:
        if isinstance(value, tuple):
            return value
        parts = str(value).replace(":", ",").split(",")
        try:
            numbers = tuple(float(p) for p in parts)
        except ValueError:
            numbers = ()
        if len(numbers) != self.n:
            self.fail(f"{value!r} is not {self.n} comma-separated numbers, e.g. "
                      f"{','.join(['0'] * self.n)}", param, ctx)
        return numbers


@click.command("run")
@click.option("--port", help="Mount port: /dev/ttyUSB0, /dev/serial/by-id/..., a pty, or sim:// (mock).")
@click.option("--bridge", type=click.Choice(["grbl", "modbus", "onvif"]),
              help="Firmware bridge (onvif: --port onvif://USER@HOST:PORT)  [default: grbl]")
@click.option("--password-file", type=click.Path(dir_okay=False),
              help="--bridge onvif: file whose first line is the camera's password  [default: "
                   "$EYEVLA_ONVIF_PASSWORD, else none]")
@click.option("--camera", help="Camera: index, device, file, URL, GStreamer pipeline, sim:..., onvif (the "
                               "ONVIF mount's stream, else its snapshots), onvif:snapshot  [default: 0]")
@click.option("--bundle", type=click.Path(file_okay=False),
              help="Model bundle directory, or 'reference' (the shipped model, trained on generated scenes).")
@click.option("--calibration", type=click.Path(dir_okay=False), help="Calibration JSON (limits, camera).")
@click.option("--listen", help="API address HOST:PORT or unix:PATH  [default: 127.0.0.1:8765]")
@click.option("--config", "config_path", type=click.Path(dir_okay=False),
              help="TOML config  [default: /etc/eyevla/edge.toml when it exists]")
@click.option("--start-pose", type=click.Choice(["home", "wide", "current"]), help="Pose a look starts from.")
@click.option("--home-on-start", type=click.Choice(["auto", "always", "never"]), help="Home at start-up.")
@action_source_option(help="Default action source  [default: model]")
@click.option("--park/--no-park", default=None, help="Park at home_pose on shutdown  [default: park]")
@click.option("--reconnect/--no-reconnect", default=None,
              help="Reopen a lost mount by itself, homing again where the board was reset  "
                   "[default: reconnect]")
@click.option("--threads", type=int, help=THREADS_HELP + "  [default: 0]")
@click.option("--max-looks", type=click.IntRange(0, 10),
              help="Looks a request gets when it names none (the closed loop); 0 = auto: the count the "
                   "measured figures pick on the shipped reference bundle, 1 elsewhere  [default: 0]")
@click.option("--queue-size", type=int, help="Requests that may wait for the mount  [default: 4]")
@click.option("--deadline-s", type=float, help="Longest time a request may take, seconds  [default: 30]")
@click.option("--settle-ms", type=float, help="Wait after a move before the after-frame, ms  [default: 100]")
@click.option("--log-level", type=click.Choice(["debug", "info", "warning", "error"]),
              help="Log level  [default: info]")
@click.option("--debug-faults", is_flag=True, default=None, help="Allow POST /v1/debug/fault (sim:// only).")
@providers_option
@click.option("--token", help="Bearer token the API requires  [default: none]")
@click.option("--allow-remote/--no-allow-remote", default=None,
              help="Allow --listen beyond localhost  [default: no]")
@click.option("--home-pose", type=_Numbers(3), help="Home/park pose PAN,TILT,ZOOM  [default: 0,0,0]")
@click.option("--pan-limits-deg", type=_Numbers(2), help="Pan soft limits MIN,MAX  [default: calibration]")
@click.option("--tilt-limits-deg", type=_Numbers(2), help="Tilt soft limits MIN,MAX  [default: calibration]")
@click.option("--zoom-limits-units", type=_Numbers(2),
              help="Zoom soft limits MIN,MAX  [default: calibration]")
@click.option("--move-timeout-s", type=float, help="Longest single move, seconds  [default: see edge.toml]")
@click.option("--max-body-bytes", type=int, help="Largest request body  [default: 16384]")
@click.option("--max-instruction-chars", type=int, help="Longest instruction  [default: 500]")
@click.option("--frames-kept", type=int, help="Before/after frames kept for /v1/frame.jpg?id=  [default: 16]")
@click.option("--record", type=click.Path(file_okay=False),
              help="Record every look to rotating MCAP files in DIR (the `record` extra)  [default: off]")
@click.option("--record-max-bytes", type=int, help="All recordings in DIR together  [default: 4 GiB]")
@click.option("--record-file-bytes", type=int, help="One recording file, then the next  [default: 256 MiB]")
@click.option("--record-file-s", type=float, help="One recording file's age, seconds  [default: 3600]")
@click.option("--record-min-free-bytes", type=int,
              help="Recording pauses while the disk has less free  [default: 1 GiB]")
@click.option("--live", metavar="HOST:PORT",
              help="Publish the looks and the latest frame live over the Foxglove WebSocket protocol (the "
                   "`record` extra); beyond localhost only with --live-allow-remote  [default: off]")
@click.option("--live-frame-hz", type=float, help="/camera/live: the latest frame at most this often, 0 = "
                                                  "none  [default: 2]")
@click.option("--live-allow-remote/--no-live-allow-remote", default=None,
              help="Allow --live beyond localhost (the protocol has no authentication)  [default: no]")
@click.option("--wait-for-port", "wait_for_port_s", type=click.FloatRange(min=0), default=0.0,
              show_default=True, help="Wait up to this many seconds for a device --port to appear (a "
                                      "mount powered after boot); 0 fails at once.")
def run(config_path: str | None, wait_for_port_s: float, **options: Any) -> None:
    """Run the daemon: camera -> model -> mount, serving the local HTTP API."""
    from edge.daemon.logs import log_event, setup_logging

    options["providers"] = joined(options.get("providers"))  # None: the config file's, or the CPU
    config = _config_from(config_path, options)
    setup_logging(config.log_level)
    stop = threading.Event()
    received: list[str] = []

    def on_signal(signum: int, _frame: Any) -> None:
        received.append(signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    from edge.camera.stream_url import redact

    log_event("starting", port=config.port, camera=redact(str(config.camera)), bundle=config.bundle,
              listen=config.listen)
    from edge.daemon.sdnotify import Notifier

    notifier = Notifier()
    try:
        wait_for_port(config.port, wait_for_port_s, notifier.status, beat=notifier.watchdog_if_due)
        daemon = assemble(config, notifier=notifier)
    except click.ClickException as exc:
        log_event("start_failed", level="error", error=exc.message)
        notifier.status(f"start-up failed: {exc.message}")
        raise
    address = daemon.server.address
    if not stop.is_set():  # a SIGTERM during start-up (homing can take a minute): never claim READY
        log_event("ready", listen=address)
        daemon.notifier.ready(f"serving on {address}")
    try:
        while not stop.wait(0.5):
            pass
    finally:
        log_event("stopping", signal=received[0] if received else None)
        daemon.notifier.stopping("parking and closing")
        daemon.stop()
        log_event("stopped")


def wait_for_port(port: str | None, timeout_s: float, status: Any, sleep: Any = time.sleep,
                  clock: Any = time.monotonic, beat: Any = None) -> None:
    """Wait for a device path `port` to exist (a mount powered up after the service started), saying so
    through `status` (systemd's STATUS=); ClickException naming the udev rule when it never comes.
    URLs (sim://, tcp://) and a zero timeout return at once."""
    import os

    from edge.daemon.logs import log_event

    if not timeout_s or not port or not port.startswith("/") or os.path.exists(port):
        return
    status(f"waiting for {port} (up to {timeout_s:.0f} s)")
    log_event("waiting_for_port", port=port, timeout_s=timeout_s)
    end = clock() + timeout_s
    while not os.path.exists(port):
        if clock() >= end:
            raise click.ClickException(
                f"{port} did not appear in {timeout_s:.0f} s: is the mount powered and plugged in? The "
                f"udev rule (/etc/udev/rules.d/99-eyevla.rules) must match its serial number "
                f"(`eyevla-edge find-port` lists the ports), or set port in /etc/eyevla/edge.toml")
        if beat is not None:
            beat()  # systemd's watchdog must not kill a service that is only waiting
        sleep(0.5)
    log_event("port_appeared", port=port)


# ---------------------------------------------------------------------- eyevla-edge look
def _client_from(api: str | None, token: str | None, config_path: str | None, timeout_s: float) -> Any:
    from edge.daemon.api import ApiClient
    from edge.daemon.config import DEFAULT_CONFIG_PATH, ConfigError, read_config_file

    values: dict[str, Any] = {}
    # With --api the default config is none of our business (a normal user cannot read it); an
    # explicit --config is still read for its token.
    path = config_path or (DEFAULT_CONFIG_PATH if api is None and DEFAULT_CONFIG_PATH.exists() else None)
    if path is not None and (api is None or token is None):
        try:
            values = read_config_file(path)
        except ConfigError as exc:
            hint = "" if config_path else " (or pass --api HOST:PORT and --token to skip it)"
            raise click.ClickException(f"{exc}{hint}") from None
    address = api or values.get("listen", "127.0.0.1:8765")
    if address.startswith(("0.0.0.0:", "[::]:")):
        address = "127.0.0.1:" + address.rpartition(":")[2]
    return ApiClient(address, token=token or values.get("token"), timeout_s=timeout_s)


@click.command("look")
@click.argument("instruction")
@click.option("--api", help="Daemon address HOST:PORT or unix:PATH  [default: listen from the config]")
@click.option("--token", help="Bearer token  [default: token from the config]")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), help="TOML config to read.")
@click.option("--no-execute", is_flag=True, help="Decide only; do not move.")
@click.option("--start-pose", type=click.Choice(["home", "wide", "current"]),
              help="Pose the look starts from  [default: the daemon's start_pose]")
@action_source_option(help="Action from the model, from its box by the geometry, or both compared (check "
                           "prints both and their difference)  [default: the daemon's action_source]")
@click.option("--save", type=click.Path(dir_okay=False), help="Save the after-frame (JPEG) here.")
@click.option("--json", "as_json", is_flag=True, help="Print the daemon's whole JSON answer.")
@click.option("--timeout-s", type=float, default=60.0, show_default=True,
              help="Seconds to wait for the daemon's answer (a look that homes first takes longer).")
@click.option("--max-looks", type=int, help="Look again from the after-pose, up to K looks  [default: the "
                                           "daemon's, GET /v1/status max_looks_default]")
def look(instruction: str, api: str | None, token: str | None, config_path: str | None, no_execute: bool,
         start_pose: str | None, action_source: str | None, save: str | None, as_json: bool,
         timeout_s: float, max_looks: int | None) -> None:
    """Send one instruction to the running daemon and print what it decided and did."""
    from edge.daemon.errors import ServiceError

    if not instruction.strip():  # the daemon's own answer would suggest a JSON body
        raise click.UsageError('INSTRUCTION is empty: say what to look at, e.g. '
                               'eyevla-edge look "What is the brand of the pen?"')
    client = _client_from(api, token, config_path, timeout_s)
    body: dict[str, Any] = {"execute": not no_execute}
    if start_pose:
        body["start_pose"] = start_pose
    if action_source:
        body["action_source"] = action_source
    if max_looks is not None:
        body["max_looks"] = max_looks
    try:
        got = client.look(instruction, **body)
        if save:
            url = got.get("after_frame_url") or got.get("before_frame_url")
            Path(save).write_bytes(client.frame(url))
    except ServiceError as exc:
        raise click.ClickException(f"{exc.message}" + (f" ({exc.fix})" if exc.fix else "")) from None
    if as_json:
        click.echo(json.dumps(got, indent=2))
    else:
        click.echo(describe_look(got))
    if save:
        click.echo(f"saved {save}")


STOPPED_BY = {"criterion": "the model's own box met the completion criterion, so it did not move again",
              "max_looks": "--max-looks reached; the last look moved"}


def describe_look(got: dict[str, Any]) -> str:
    """A few human lines for one /v1/look answer; for a re-look each look's box, action and pose, then
    the sequence's verdict."""
    looks = got.get("looks")
    if not looks:
        lines = _one_look(got)
    else:
        lines = []
        for i, one in enumerate(looks, 1):
            lines.append(f"look {i}/{len(looks)}")
            lines += ["  " + line for line in _one_look(one)]
        stopped = got.get("stopped_by", "")
        lines.append(f"looks    {got['n_looks']} (stopped by {stopped}: {STOPPED_BY.get(stopped, stopped)}); "
                     f"final pose {_pose(got['final_pose'])}")
    t = got.get("timings_ms", {})
    lines.append("timings  " + "  ".join(f"{k} {v:.0f} ms" for k, v in t.items()))
    if got.get("look_id"):  # recorded (run --record): the id `label --look` and POST /v1/label take
        lines.append(f"look id  {got['look_id']}  (label it: eyevla-edge label REC_DIR --look "
                     f"{got['look_id']} --confirm, or POST /v1/label)")
    return "\n".join(lines)


def _one_look(got: dict[str, Any]) -> list[str]:
    d = got["decision"]
    a = d.get("action", {})
    lines = [f"box      {_box(d.get('bbox'))} (camera-frame pixels)",
             f"action   pan {a.get('pan_deg', 0):+.1f}°  tilt {a.get('tilt_deg', 0):+.1f}°  "
             f"zoom {a.get('zoom_units', 0):+.0f} units"]
    if d.get("action_source") == "geometry":
        lines += clamp_lines(d.get("geometry_wanted"), d.get("geometry_clamped"), width=9)
    if d.get("action_source") == "check":  # as `infer` prints it: both actions and their difference
        lines += check_lines(d.get("model_action"), d.get("geometry_action"), d.get("action_delta"),
                             d.get("disagreement") or (), width=9, wanted=d.get("geometry_wanted"),
                             clamped=d.get("geometry_clamped") or ())
    if got.get("executed"):
        clamped = got["move"].get("clamped") or []
        note = f"  ({'; '.join(clamped)})" if clamped else ""
        lines.append(f"moved to {_pose(got['final_pose'])}{note}")
    else:
        lines.append(f"not moved; pose {_pose(got['final_pose'])}")
    return lines


def _box(bbox: Any) -> str:
    if not bbox:
        return "none"
    return "(" + ", ".join(f"{v:.0f}" for v in bbox) + ")"


def _pose(p: dict[str, float]) -> str:
    return f"pan {p['pan_deg']:+.1f}°  tilt {p['tilt_deg']:+.1f}°  zoom {p['zoom_units']:.0f}"
