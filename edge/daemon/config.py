"""The daemon's settings: defaults, then a TOML file, then command-line options.

Every `eyevla-edge run` option is a top-level key of the same name (dashes become underscores) in the
TOML file, `/etc/eyevla/edge.toml` by default when it exists (see `systemd/edge.toml`). Every value is
checked when loaded; an error names the file, the key and what is allowed, and related values are
checked against each other (a listen address beyond localhost needs `allow_remote = true`).
"""

from __future__ import annotations

import dataclasses
import ipaddress
import math
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

DEFAULT_CONFIG_PATH = Path("/etc/eyevla/edge.toml")
START_POSES = ("home", "wide", "current")
HOME_ON_START = ("auto", "always", "never")
ACTION_SOURCES = ("model", "geometry", "check")
BRIDGES = ("grbl", "modbus", "onvif")
LOG_LEVELS = ("debug", "info", "warning", "error")


class ConfigError(ValueError):
    """A setting that cannot be used; the message names the file (or option), the key and the fix."""


@dataclass(frozen=True)
class Listen:
    """Where the API listens: TCP `host:port`, or a Unix socket `path`."""

    host: str | None = None
    port: int | None = None
    path: str | None = None

    @property
    def is_unix(self) -> bool:
        return self.path is not None

    @property
    def is_loopback(self) -> bool:
        if self.is_unix:
            return True
        if self.host == "localhost":
            return True
        try:
            return ipaddress.ip_address(self.host or "").is_loopback
        except ValueError:
            return False  # a host name: it may resolve to anything

    def __str__(self) -> str:
        if self.is_unix:
            return f"unix:{self.path}"
        host = f"[{self.host}]" if self.host and ":" in self.host else self.host
        return f"{host}:{self.port}"


def parse_listen(text: str) -> Listen:
    """`HOST:PORT`, `[v6]:PORT`, `:PORT` (= 127.0.0.1) or `unix:PATH` -> Listen; ValueError otherwise."""
    text = text.strip()
    if text.startswith("unix:"):
        path = text[5:]
        if not path.startswith("/"):
            raise ValueError(f"listen {text!r}: a Unix socket needs an absolute path, e.g. "
                             f"unix:/run/eyevla/api.sock")
        return Listen(path=path)
    host, sep, port_text = text.rpartition(":")
    if not sep:
        raise ValueError(f"listen {text!r}: expected HOST:PORT (e.g. 127.0.0.1:8765) or unix:PATH")
    host = host.strip("[]") or "127.0.0.1"
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"listen {text!r}: port {port_text!r} is not a number") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"listen {text!r}: port {port} is outside 0..65535")
    return Listen(host=host, port=port)


def parse_live(text: str) -> Listen:
    """`run --live`'s `HOST:PORT` (`:PORT` = 127.0.0.1) -> Listen; ValueError otherwise (no Unix socket:
    Foxglove and Lichtblick connect over TCP only)."""
    if text.strip().startswith("unix:"):
        raise ValueError(f"live {text!r}: the Foxglove WebSocket server listens on TCP only; give "
                         f"HOST:PORT, e.g. 127.0.0.1:8766")
    try:
        return parse_listen(text)
    except ValueError as exc:
        raise ValueError(str(exc).replace("listen ", "live ", 1).replace(" or unix:PATH", "")) from None


@dataclass(frozen=True)
class EdgeConfig:
    """All settings of `eyevla-edge run`. Units are in the names: seconds, milliseconds, bytes."""

    port: str | None = None                  # mount URL: /dev/ttyUSB0, /dev/serial/by-id/..., sim://
    bridge: str = "grbl"                     # one of BRIDGES
    # bridge "onvif": a file whose first line is the camera's password (else $EYEVLA_ONVIF_PASSWORD)
    password_file: str | None = None
    camera: str = "0"                        # camera spec for edge.camera.open.open_camera
    bundle: str | None = None                # bundle directory
    calibration: str | None = None           # calibration JSON (soft limits + camera model)
    listen: str = "127.0.0.1:8765"           # HOST:PORT or unix:PATH
    allow_remote: bool = False               # must be true to listen beyond localhost
    token: str | None = None                 # bearer token the API requires (None = no token)
    start_pose: str = "wide"                 # one of START_POSES: the pose a look starts from
    home_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)  # pan deg, tilt deg, zoom units
    # Soft limits [min, max] per axis; override the calibration file's (None = calibration or defaults).
    pan_limits_deg: tuple[float, float] | None = None
    tilt_limits_deg: tuple[float, float] | None = None
    zoom_limits_units: tuple[float, float] | None = None
    home_on_start: str = "auto"              # one of HOME_ON_START
    reconnect: bool = True                   # reopen a lost mount by itself (and re-home where needed)
    park: bool = True                        # move to home_pose on shutdown
    queue_size: int = 4                      # requests waiting behind the current one
    deadline_s: float = 30.0                 # default (and largest) time a request may take
    # Motion deadlines come from the firmware's rates, accelerations and homing settings (estimate x 1.5
    # + 2 s, firmware_bridge.deadlines); move_timeout_s, when set, is a floor under each of them.
    move_timeout_s: float | None = None
    settle_ms: float = 100.0                 # wait after the mount is idle before the after-frame
    max_body_bytes: int = 16384
    max_instruction_chars: int = 500
    action_source: str = "model"             # one of ACTION_SOURCES
    # /v1/look's max_looks when a request names none; 0 = auto: the figure-chosen count on a bundle whose
    # closed loop was measured (the reference model's edge/reference_eval.json), else 1 (edge.daemon.looks)
    max_looks: int = 0
    threads: int = 0                         # onnxruntime intra-op threads; 0 = auto (edge.inference.threads)
    providers: tuple[str, ...] = ()          # onnxruntime execution providers (empty = CPU)
    frames_kept: int = 16                    # after-frames kept for /v1/frame.jpg?id=
    log_level: str = "info"                  # one of LOG_LEVELS
    debug_faults: bool = False               # POST /v1/debug/fault; only honoured with sim://
    # `run --record DIR`: every look to rotating MCAP files in DIR (edge.daemon.record; None = off)
    record: str | None = None
    record_max_bytes: int = 4 << 30          # every recording in DIR together
    record_file_bytes: int = 256 << 20       # one file, then the next
    record_file_s: float = 3600.0            # one file's age, then the next
    record_min_free_bytes: int = 1 << 30     # recording pauses while the disk's free space is below
    # `run --live HOST:PORT`: the recording's channels live over the Foxglove WebSocket protocol
    # (edge.daemon.live; None = off). The protocol has no authentication: beyond localhost only with
    # live_allow_remote = true.
    live: str | None = None
    live_frame_hz: float = 2.0               # /camera/live: the latest frame at most this often (0 = none)
    live_allow_remote: bool = False          # must be true to publish live beyond localhost

    def __post_init__(self) -> None:
        try:
            parse_listen(self.listen)
            if self.live is not None:
                parse_live(self.live)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None

    @property
    def listen_address(self) -> Listen:
        return parse_listen(self.listen)

    def check(self, source: str = "settings") -> EdgeConfig:
        """Cross-checks between values; ConfigError naming `source` and the key. Returns self."""
        listen = self.listen_address
        if not listen.is_loopback and not self.allow_remote:
            raise ConfigError(f"{source}: listen = {self.listen!r} is beyond localhost; set "
                              f"allow_remote = true (and a token) if other machines must reach the API")
        if self.allow_remote and not listen.is_loopback and not self.token:
            raise ConfigError(f"{source}: listen = {self.listen!r} with allow_remote needs a token")
        self._check_live(source, listen)
        if self.camera.startswith("onvif") and self.bridge != "onvif":
            raise ConfigError(f"{source}: camera = {self.camera!r} is the ONVIF mount's own picture; it "
                              f"needs bridge = 'onvif' (got {self.bridge!r})")
        if self.debug_faults and not (self.port or "").startswith("sim://"):
            raise ConfigError(f"{source}: debug_faults = true is only allowed with port = 'sim://...' "
                              f"(got port = {self.port!r})")
        return self

    @property
    def live_address(self) -> Listen | None:
        """Where `run --live` publishes (None: off)."""
        return None if self.live is None else parse_live(self.live)

    def _check_live(self, source: str, listen: Listen) -> None:
        live = self.live_address
        if live is None:
            return
        if not live.is_loopback and not self.live_allow_remote:
            raise ConfigError(
                f"{source}: live = {self.live!r} is beyond localhost, and the Foxglove WebSocket protocol "
                f"has no authentication (whoever reaches the port sees every frame and decision; the API's "
                f"token does not cover it); set live_allow_remote = true to publish to other machines, or "
                f"keep live on 127.0.0.1 and tunnel to it (ssh -L {live.port}:127.0.0.1:{live.port} DEVICE)")
        if (not listen.is_unix and live.port and live.port == listen.port
                and (live.host == listen.host or "0.0.0.0" in (live.host, listen.host))):
            raise ConfigError(f"{source}: live = {self.live!r} and listen = {self.listen!r} are the same "
                              f"port; give live another one, e.g. {live.host}:{live.port + 1}")

    def soft_limits(self, base: Any = None) -> Any:
        """`base` (a firmware_bridge SoftLimits, or the defaults) with this config's axis overrides."""
        from firmware_bridge import AxisLimits, SoftLimits

        limits = base if base is not None else SoftLimits()
        overrides = {axis: AxisLimits(*value) for axis, value in
                     (("pan", self.pan_limits_deg), ("tilt", self.tilt_limits_deg),
                      ("zoom", self.zoom_limits_units)) if value is not None}
        return dataclasses.replace(limits, **overrides) if overrides else limits

    def as_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        if out["token"]:
            out["token"] = "***"
        return out


_FIELDS = {f.name: f for f in dataclasses.fields(EdgeConfig)}
_CHOICES = {"bridge": BRIDGES, "start_pose": START_POSES, "home_on_start": HOME_ON_START,
            "action_source": ACTION_SOURCES, "log_level": LOG_LEVELS}
_POSITIVE = {"queue_size", "deadline_s", "move_timeout_s", "max_body_bytes", "max_instruction_chars",
             "frames_kept"}
_NON_NEGATIVE = {"settle_ms", "threads", "max_looks"}  # threads = 0, max_looks = 0: auto


_POSITIVE |= {"record_max_bytes", "record_file_bytes", "record_file_s"}  # the recorder's caps
_NON_NEGATIVE |= {"record_min_free_bytes"}
LIVE_FRAME_HZ_MAX = 30.0  # /camera/live: a frame more often than this is a video stream, not a view


def _coerce(key: str, value: Any, where: str) -> Any:
    """One value checked and converted to the field's type; ConfigError naming `where` and `key`."""
    kind = _FIELDS[key].type
    def bad(expected: str) -> ConfigError:
        return ConfigError(f"{where}: {key} = {value!r} is not allowed; expected {expected}")

    def number(v: Any) -> bool:  # TOML has inf and nan: an infinite soft limit is no limit at all
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

    if key in _CHOICES:
        if value not in _CHOICES[key]:
            raise bad("one of " + ", ".join(repr(c) for c in _CHOICES[key]))
        return value
    if kind == "bool":
        if not isinstance(value, bool):
            raise bad("true or false")
        return value
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad("a whole number")
    elif kind in ("float", "float | None"):
        if not number(value):
            raise bad("a finite number")
        value = float(value)
    elif kind in ("str", "str | None"):
        if not isinstance(value, str) or (kind == "str | None" and not value.strip()):
            raise bad("a non-empty string")
    elif key == "home_pose":
        if (not isinstance(value, (list, tuple)) or len(value) != 3
                or not all(number(v) for v in value)):
            raise bad("[pan_deg, tilt_deg, zoom_units], three finite numbers")
        return tuple(float(v) for v in value)
    elif key.endswith(("_limits_deg", "_limits_units")):
        if (not isinstance(value, (list, tuple)) or len(value) != 2
                or not all(number(v) for v in value) or not float(value[0]) < float(value[1])):
            raise bad("[min, max], two finite numbers with min < max")
        return (float(value[0]), float(value[1]))
    elif key == "providers":
        from edge.inference.providers import ProviderError, parse_providers

        if isinstance(value, str):
            value = [value]
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
            raise bad("a list of providers, e.g. ['cuda:device_id=0', 'cpu']")
        try:
            parse_providers(value, where=f"{where}: providers")
        except ProviderError as exc:
            raise ConfigError(str(exc)) from None
        return tuple(value)
    if key in _POSITIVE and value <= 0:
        raise bad("a number above 0")
    if key in _NON_NEGATIVE and value < 0:
        raise bad("a number >= 0")
    if key == "listen":
        try:
            parse_listen(value)
        except ValueError as exc:
            raise ConfigError(f"{where}: {exc}") from None
    if key == "live":
        try:
            parse_live(value)
        except ValueError as exc:
            raise ConfigError(f"{where}: {exc}") from None
    if key == "max_looks" and value > 10:  # edge.daemon.looks.MAX_LOOKS
        raise bad("0 (auto) or a whole number of looks from 1 to 10")
    if key == "live_frame_hz" and not 0 <= value <= LIVE_FRAME_HZ_MAX:
        raise bad(f"a rate from 0 (no live frames) to {LIVE_FRAME_HZ_MAX:g} frames a second")
    return value


def read_config_file(path: str | Path) -> dict[str, Any]:
    """The checked values of a TOML config file (only the keys it sets)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"config file {path} does not exist; pass --config with an existing file") from None
    except OSError as exc:
        raise ConfigError(f"config file {path} cannot be read: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path} is not valid TOML: {exc}") from None
    out = {}
    for key, value in data.items():
        if key not in _FIELDS:
            raise ConfigError(f"{path}: unknown key {key!r}; {_did_you_mean(key)}")
        out[key] = _coerce(key, value, str(path))
    return out


def load_config(path: str | Path | None = None, overrides: Mapping[str, Any] | None = None,
                default_path: Path = DEFAULT_CONFIG_PATH) -> EdgeConfig:
    """Defaults, then the file (`path`, or `default_path` when it exists), then `overrides`.

    `overrides` are command-line values; a None value means "not given" and is skipped.
    """
    values: dict[str, Any] = {}
    source = "command line"
    if path is None and default_path.exists():
        path = default_path
    if path is not None:
        values.update(read_config_file(path))
        source = f"{path} + command line"
    for key, value in (overrides or {}).items():
        if value is None:
            continue
        if key not in _FIELDS:
            raise ConfigError(f"unknown setting {key!r}")
        values[key] = _coerce(key, value, f"option --{key.replace('_', '-')}")
    return EdgeConfig(**values).check(source)


def _did_you_mean(key: str) -> str:
    """The closest known keys to a misspelt one, or where the list is (not all 35 keys in one line)."""
    import difflib

    close = difflib.get_close_matches(key, sorted(_FIELDS), n=3, cutoff=0.6)
    if close:
        return "did you mean " + " or ".join(repr(k) for k in close) + "?"
    return "systemd/edge.toml lists every key with its meaning"
