"""`eyevla-edge run` (the daemon), `eyevla-edge look` (its client) and `eyevla-edge demo`.

Nothing heavy is imported at module level: `eyevla-edge --help` stays fast.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import click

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

    def stop(self) -> None:
        """Abort/park/close through the service (requests still arriving get 503 "shutting down" and
        the one in flight its answer), then stop the API and close the camera. Idempotent."""
        self.service.shutdown()
        self.server.stop()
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
    """The model runtime for config.bundle (verifies the bundle)."""
    from edge.inference.runtime import Runtime

    options: dict[str, Any] = {"threads": config.threads}
    if config.providers:
        options["providers"] = list(config.providers)
    return Runtime.load(config.bundle, **options)


def assemble(config: Any, runtime: Any = None, notifier: Any = None, *, warm: bool = True) -> Daemon:
    """Start-up: verify the bundle, read the calibration, open the mount and the camera, home if
    needed, warm the model, start the worker and the API. Raises click.ClickException on failure."""
    from edge.camera.open import open_camera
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
    if runtime is None:
        if not config.bundle:
            raise click.ClickException("no model bundle: pass --bundle DIR or set bundle in edge.toml "
                                       "(build one with `eyevla-export build`)")
        notifier.status("verifying the bundle")
        t0 = time.monotonic()
        try:
            runtime = load_runtime(config)
        except (BundleError, ValueError, OSError) as exc:
            raise click.ClickException(f"bundle {config.bundle}: {exc}") from None
        log_event("bundle_loaded", bundle=config.bundle, ms=(time.monotonic() - t0) * 1000)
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

    def mount_factory():
        return open_mount(config.port, bridge=config.bridge, limits=limits)

    service_box: list[Any] = []
    camera = None
    try:
        service = Service(config, mount_factory, lambda: grab(), runtime, camera_model=camera_model,
                          notifier=notifier,
                          fault_injector=_inject_sim_fault if config.debug_faults else None)
        service_box.append(service)
        service.open_mount()
        notifier.status("opening the camera")
        is_sim = str(config.camera).startswith("sim:")
        camera = open_camera(config.camera, pose_source=_pose_source(service) if is_sim else None)
        if camera_model is None and is_sim:
            service.camera_model = camera.camera_model  # no calibration: the virtual camera's truth

        def grab():
            # A frame exposed after this call began: one captured while the mount still moved would
            # show the wrong view (a background reader may hold a frame up to one period old).
            return camera.read_fresh().image

        service.start(home=config.home_on_start, warm=warm)
        server = ApiServer(service, config)
        server.start()
    except (MountError, ServiceError, CameraError, ValueError, OSError) as exc:
        if service_box:
            service_box[0].shutdown(park=False)
        if camera is not None:
            camera.close()
        raise click.ClickException(f"start-up failed: {exc}") from None
    return Daemon(config, service, server, camera, notifier)


def _config_from(config_path: str | None, options: dict[str, Any]) -> Any:
    from edge.daemon.config import ConfigError, load_config

    try:
        return load_config(config_path, options)
    except ConfigError as exc:
        raise click.ClickException(str(exc)) from None


# ---------------------------------------------------------------------- eyevla-edge run
@click.command("run")
@click.option("--port", help="Mount port: /dev/ttyUSB0, /dev/serial/by-id/..., a pty, or sim:// (mock).")
@click.option("--bridge", type=click.Choice(["grbl", "modbus"]), help="Firmware bridge [grbl].")
@click.option("--camera", help="Camera: index, device, file, URL, GStreamer pipeline or sim:... [0].")
@click.option("--bundle", type=click.Path(file_okay=False), help="Model bundle directory.")
@click.option("--calibration", type=click.Path(dir_okay=False), help="Calibration JSON (limits, camera).")
@click.option("--listen", help="API address HOST:PORT or unix:PATH [127.0.0.1:8765].")
@click.option("--config", "config_path", type=click.Path(dir_okay=False),
              help="TOML config [/etc/eyevla/edge.toml when it exists].")
@click.option("--start-pose", type=click.Choice(["home", "wide", "current"]), help="Pose a look starts from.")
@click.option("--home-on-start", type=click.Choice(["auto", "always", "never"]), help="Home at start-up.")
@click.option("--action-source", type=click.Choice(["model", "geometry", "check"]), help="Default source.")
@click.option("--park/--no-park", default=None, help="Park at home_pose on shutdown [park].")
@click.option("--threads", type=int, help="onnxruntime intra-op threads [1].")
@click.option("--queue-size", type=int, help="Requests that may wait for the mount [4].")
@click.option("--deadline-s", type=float, help="Longest time a request may take, seconds [30].")
@click.option("--settle-ms", type=float, help="Wait after a move before the after-frame, ms [100].")
@click.option("--log-level", type=click.Choice(["debug", "info", "warning", "error"]), help="[info]")
@click.option("--debug-faults", is_flag=True, default=None, help="Allow POST /v1/debug/fault (sim:// only).")
def run(config_path: str | None, **options: Any) -> None:
    """Run the daemon: camera -> model -> mount, serving the local HTTP API."""
    from edge.daemon.logs import log_event, setup_logging

    config = _config_from(config_path, options)
    setup_logging(config.log_level)
    stop = threading.Event()
    received: list[str] = []

    def on_signal(signum: int, _frame: Any) -> None:
        received.append(signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    log_event("starting", port=config.port, camera=config.camera, bundle=config.bundle, listen=config.listen)
    from edge.daemon.sdnotify import Notifier

    notifier = Notifier()
    try:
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


# ---------------------------------------------------------------------- eyevla-edge look
def _client_from(api: str | None, token: str | None, config_path: str | None, timeout_s: float) -> Any:
    from edge.daemon.api import ApiClient
    from edge.daemon.config import DEFAULT_CONFIG_PATH, ConfigError, read_config_file

    values: dict[str, Any] = {}
    path = config_path or (DEFAULT_CONFIG_PATH if DEFAULT_CONFIG_PATH.exists() else None)
    if path is not None and (api is None or token is None):
        try:
            values = read_config_file(path)
        except ConfigError as exc:
            raise click.ClickException(str(exc)) from None
    address = api or values.get("listen", "127.0.0.1:8765")
    if address.startswith(("0.0.0.0:", "[::]:")):
        address = "127.0.0.1:" + address.rpartition(":")[2]
    return ApiClient(address, token=token or values.get("token"), timeout_s=timeout_s)


@click.command("look")
@click.argument("instruction")
@click.option("--api", help="Daemon address HOST:PORT or unix:PATH [listen from the config].")
@click.option("--token", help="Bearer token [token from the config].")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), help="TOML config to read.")
@click.option("--no-execute", is_flag=True, help="Decide only; do not move.")
@click.option("--start-pose", type=click.Choice(["home", "wide", "current"]), help="[the daemon's default]")
@click.option("--action-source", type=click.Choice(["model", "geometry", "check"]))
@click.option("--save", type=click.Path(dir_okay=False), help="Save the after-frame (JPEG) here.")
@click.option("--json", "as_json", is_flag=True, help="Print the daemon's whole JSON answer.")
@click.option("--timeout-s", type=float, default=60.0, show_default=True)
def look(instruction: str, api: str | None, token: str | None, config_path: str | None, no_execute: bool,
         start_pose: str | None, action_source: str | None, save: str | None, as_json: bool,
         timeout_s: float) -> None:
    """Send one instruction to the running daemon and print what it decided and did."""
    from edge.daemon.errors import ServiceError

    client = _client_from(api, token, config_path, timeout_s)
    body: dict[str, Any] = {"execute": not no_execute}
    if start_pose:
        body["start_pose"] = start_pose
    if action_source:
        body["action_source"] = action_source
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


def describe_look(got: dict[str, Any]) -> str:
    """A few human lines for one /v1/look answer."""
    d = got["decision"]
    a = d.get("action", {})
    lines = [f"box      {_box(d.get('bbox'))} (camera-frame pixels)",
             f"action   pan {a.get('pan_deg', 0):+.1f}°  tilt {a.get('tilt_deg', 0):+.1f}°  "
             f"zoom {a.get('zoom_units', 0):+.0f} units"]
    if got.get("executed"):
        clamped = got["move"].get("clamped") or []
        note = f"  ({'; '.join(clamped)})" if clamped else ""
        lines.append(f"moved to {_pose(got['final_pose'])}{note}")
    else:
        lines.append(f"not moved; pose {_pose(got['final_pose'])}")
    t = got.get("timings_ms", {})
    lines.append("timings  " + "  ".join(f"{k} {v:.0f} ms" for k, v in t.items()))
    return "\n".join(lines)


def _box(bbox: Any) -> str:
    if not bbox:
        return "none"
    return "(" + ", ".join(f"{v:.0f}" for v in bbox) + ")"


def _pose(p: dict[str, float]) -> str:
    return f"pan {p['pan_deg']:+.1f}°  tilt {p['tilt_deg']:+.1f}°  zoom {p['zoom_units']:.0f}"


# ---------------------------------------------------------------------- eyevla-edge demo
DEMO_INSTRUCTIONS = ("What is the brand of the {label}?", "Zoom in on the {label}.",
                     "Read the text on the {label}.")
DEMO_IMAGE_SIZE = (448, 336)  # model input (and virtual camera frame) width, height in pixels


def demo_cache_dir() -> Path:
    import os

    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "eyevla-edge"


def demo_bundle(cache: Path, say) -> Path:
    """The demo bundle: built once from a random tiny checkpoint, then reused.

    The build runs `eyevla-export` in a child process: edge never imports the export side (torch,
    transformers), so a device install without the export extra still runs everything else.
    """
    import os
    import shutil
    import subprocess
    from importlib.metadata import version

    bundle = cache / f"demo-bundle-{version('eyevla-edge')}"
    if (bundle / "manifest.json").exists():
        say(f"reusing the demo bundle {bundle}")
        return bundle
    cache.mkdir(parents=True, exist_ok=True)
    checkpoint = cache / "demo-checkpoint"
    shutil.rmtree(checkpoint, ignore_errors=True)
    w, h = DEMO_IMAGE_SIZE
    steps = [["tiny", "--out", str(checkpoint), "--size", "tiny", "--seed", "0"],
             ["build", "--model", str(checkpoint), "--out", str(bundle), "--quantize", "int8",
              "--image-size", f"{w}x{h}", "--force", "--threads", "1"]]
    say("building the demo bundle once (a random tiny checkpoint -> ONNX int8, with eyevla-export) ...")
    t0 = time.monotonic()
    env = {**os.environ, "HF_HUB_DISABLE_PROGRESS_BARS": "1", "HF_HUB_OFFLINE": "1",
           "TRANSFORMERS_VERBOSITY": "error"}
    try:
        for args in steps:
            done = subprocess.run([sys.executable, "-m", "export.cli", *args], env=env,
                                  capture_output=True, text=True)
            if done.returncode != 0:
                tail = (done.stderr or done.stdout).strip().splitlines()[-1:] or ["(no output)"]
                hint = (" (install the export extra: scripts/setup-venv)"
                        if "No module named" in tail[0] else "")
                raise click.ClickException(f"building the demo bundle failed at `eyevla-export {args[0]}`: "
                                           f"{tail[0]}{hint}; or pass --bundle DIR")
    finally:
        shutil.rmtree(checkpoint, ignore_errors=True)
    say(f"built {bundle} in {time.monotonic() - t0:.1f} s")
    return bundle


@click.command("demo")
@click.option("--bundle", type=click.Path(file_okay=False), help="Use this bundle instead of the demo one.")
@click.option("--out", type=click.Path(file_okay=False), default="eyevla-demo", show_default=True,
              help="Where the before/after frames go.")
@click.option("--seed", type=int, default=1, show_default=True, help="Generated scene.")
@click.option("-n", "n_looks", type=int, default=3, show_default=True, help="Instructions to send.")
@click.option("--action-source", type=click.Choice(["model", "geometry", "check"]), default="model",
              show_default=True)
def demo(bundle: str | None, out: str, seed: int, n_looks: int, action_source: str) -> None:
    """With nothing connected: mock firmware + virtual camera + demo model, a few looks via the API."""
    from edge.daemon.api import ApiClient
    from edge.daemon.config import load_config
    from edge.daemon.errors import ServiceError
    from edge.daemon.logs import setup_logging

    setup_logging("warning")
    say = click.echo
    say("eyevla-edge demo: mock GRBL firmware on a pty, a virtual PTZ camera on a generated scene, "
        "the daemon and its HTTP API on loopback.")
    if bundle is None:
        bundle = str(demo_bundle(demo_cache_dir(), say))
        say("NOTE: the demo model has RANDOM weights (no trained reference model exists yet): its boxes "
            "and actions are noise. The demo shows the pipeline, the timings and the scoring, not "
            "EyeVLA's accuracy.")
    w, h = DEMO_IMAGE_SIZE
    camera_spec = f"sim:generate?seed={seed}&w={w}&h={h}&hfov=58"
    config = load_config(None, {
        "port": "sim://?fast=1", "camera": camera_spec, "bundle": bundle, "listen": "127.0.0.1:0",
        "start_pose": "home", "settle_ms": 0.0, "action_source": action_source, "park": True,
        "threads": 1,
    }, default_path=Path("/nonexistent"))
    t0 = time.monotonic()
    daemon = assemble(config)
    say(f"daemon ready on {daemon.server.address} in {time.monotonic() - t0:.1f} s "
        f"(bundle verified, mock homed, model warm)")
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    client = ApiClient(daemon.server.address, timeout_s=60)
    camera = daemon.camera
    labels = _visible_labels(camera)
    verdicts = []
    try:
        for i in range(n_looks):
            label = labels[i % len(labels)]
            instruction = DEMO_INSTRUCTIONS[i % len(DEMO_INSTRUCTIONS)].format(label=label)
            say(f"\n[{i + 1}/{n_looks}] POST /v1/look {json.dumps({'instruction': instruction})}")
            try:
                got = client.look(instruction)
            except ServiceError as exc:
                say(f"  error: {exc.message}")
                continue
            start = tuple(got["start_pose"].values())
            truth = camera.targets(start).get(label)
            say(f"  target   {label} at {_box(truth)} in the start frame (truth from the scene)")
            say("  " + describe_look(got).replace("\n", "\n  "))
            for key, name in (("before_frame_url", "before"), ("after_frame_url", "after")):
                if got.get(key):
                    path = out_dir / f"look{i + 1}-{name}.jpg"
                    path.write_bytes(client.frame(got[key]))
            if truth is not None:  # what a correct box would have given: checks geometry and scoring
                say("  " + _reference_line(camera, label, truth, start))
            try:
                verdict = camera.score(label)
                verdicts.append(verdict.ok)
                say(f"  completion ({label}): {'MET' if verdict.ok else 'not met'}  "
                    f"({_verdict_text(verdict)})")
            except ValueError as exc:  # the target is behind the camera after the move
                verdicts.append(False)
                say(f"  completion ({label}): not met ({exc})")
            say(f"  frames   {out_dir}/look{i + 1}-before.jpg, {out_dir}/look{i + 1}-after.jpg")
    finally:
        daemon.stop()
    met = sum(verdicts)
    say(f"\ncompletion criterion met {met}/{len(verdicts)} (random weights: expect about 0). "
        f"Mount parked. Frames in {out_dir}/.")
    if len(verdicts) < n_looks:
        sys.exit(1)


def _verdict_text(verdict: Any) -> str:
    dx, dy = verdict.centre_offset
    return (f"inside frame {'yes' if verdict.inside else 'no'}, centre offset {dx:.0%}/{dy:.0%} (<= 10%), "
            f"fill {verdict.fill:.0%} (>= 35%)")


def _visible_labels(camera: Any) -> list[str]:
    """Scene objects wholly in view from the home pose first, then the rest."""
    boxes = camera.targets((0.0, 0.0, 0.0))
    w, h = camera.camera_model.width_px, camera.camera_model.height_px
    seen = [k for k, b in boxes.items()
            if b is not None and b[0] >= 0 and b[1] >= 0 and b[2] <= w and b[3] <= h]
    return seen + [k for k in boxes if k not in seen]


def _reference_line(camera: Any, label: str, truth: Any, start: tuple[float, float, float]) -> str:
    """The geometric action from the TRUE box, and whether it would meet the completion criterion."""
    from edge.geometry import bbox_to_action

    try:
        ideal = bbox_to_action(truth, camera.camera_model, start)
        end = (start[0] + ideal.pan_deg, start[1] + ideal.tilt_deg, start[2] + ideal.zoom_units)
        met = camera.score(label, pose=end).ok
    except ValueError as exc:
        return f"reference: no geometric action from the true box ({exc})"
    return (f"reference: from the TRUE box the geometry gives pan {ideal.pan_deg:+.1f}°  tilt "
            f"{ideal.tilt_deg:+.1f}°  zoom {ideal.zoom_units:+.0f} -> completion "
            f"{'MET' if met else 'not met'} (not executed)")
