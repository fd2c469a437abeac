"""The daemon's local HTTP + JSON API (http.server), and a small client for it.

    POST /v1/look        {instruction, execute=true, start_pose, action_source, max_looks, deadline_s}
    GET  /v1/frame.jpg   the latest camera frame; ?id=N one of the recent before/after frames
    GET  /v1/status      mount state, pose, limits, queue, stage, link events
    POST /v1/home        {axes: ["pan", ...]}  (reopens a lost link first)
    POST /v1/move        {pan_deg, tilt_deg, zoom_units, relative=false, clamp=false}
    POST /v1/stop        stop now; aborts the current request (and ends a continuous move)
    POST /v1/continuous  {pan, tilt, zoom (velocities, fractions of top speed in [-1, 1]), timeout_s=1}
                         moves until the soft limits, stop, or timeout_s without a renewal (dead-man)
    GET  /v1/presets     the saved poses; POST /v1/presets {name} saves the current pose
    POST /v1/presets/NAME/goto   move there (clamped to today's soft limits); DELETE /v1/presets/NAME
    POST /v1/label       {look_id, box: [x1, y1, x2, y2] | null, verdict}  a recorded look's label
    GET  /healthz        200 while the loop runs, the mount is connected and not homing (no token needed)
    GET  /metrics        Prometheus text (no token needed)

It listens on 127.0.0.1:8765 by default or on a Unix socket (`unix:/run/eyevla/api.sock`); the config
must say `allow_remote = true` to listen beyond localhost. Bodies are capped (`max_body_bytes`), so is
the instruction (`max_instruction_chars`). Every error is JSON `{"error", "message", "fix"}` with a 4xx
or 5xx status; a full queue is 503 "busy" with Retry-After.
"""

from __future__ import annotations

import contextlib
import hmac
import http.client
import json
import os
import socket
import stat
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any
from urllib.parse import parse_qs, urlsplit

from edge.daemon.api_fields import ApiError, _bool, _choice, _deadline, _fields, _number
from edge.daemon.config import ACTION_SOURCES, START_POSES, EdgeConfig, Listen
from edge.daemon.errors import BadRequest, Busy, ServiceError
from edge.daemon.logs import log_event
from edge.daemon.looks import check_max_looks
from edge.daemon.motion_api import parse_continuous, preset_request

AXES = ("pan", "tilt", "zoom")
MOVE_KEYS = {"pan_deg", "tilt_deg", "zoom_units"}
# Paths answered without the bearer token: the health probe and the Prometheus scrape (a scraper
# rarely carries the API token; both only read counters and state, neither moves anything).
OPEN_PATHS = frozenset({"/healthz", "/metrics"})
# The body a fix shows for each path that takes one (a bad JSON body is answered with its own path's).
BODY_EXAMPLES = {"/v1/look": '{"instruction": "What is the brand of the pen?"}',
                 "/v1/move": '{"pan_deg": 10, "tilt_deg": 0, "zoom_units": 0, "clamp": true}',
                 "/v1/home": '{"axes": ["pan", "tilt"]}, or no body at all',
                 "/v1/stop": "{}, or no body at all",
                 "/v1/continuous": '{"pan": 0.5, "tilt": 0, "zoom": 0, "timeout_s": 1}',
                 "/v1/presets": '{"name": "door"}',
                 "/v1/label": '{"look_id": "…", "box": null, "verdict": "confirmed"}'}
FAULTS = ("alarm", "disconnect")
_DRAIN_LIMIT_BYTES = 4 * 1024 * 1024  # read and drop an oversized body up to this, so the client sees 413


class Api:
    """Request parsing and routing, independent of the socket type; `handle` returns
    (status, content type, body bytes, extra headers)."""

    def __init__(self, service: Any, config: EdgeConfig):
        self.service = service
        self.config = config

    # ------------------------------------------------------------------ validation
    def parse_look(self, body: dict[str, Any]) -> tuple[dict[str, Any], float | None]:
        _fields(body, {"instruction", "execute", "start_pose", "action_source", "max_looks", "deadline_s"},
                "look")
        instruction = body.get("instruction")
        if not isinstance(instruction, str) or not instruction.strip():
            raise ApiError("instruction must be a non-empty string", code="bad_request", http_status=400,
                           fix='send {"instruction": "What is the brand of the pen?"}')
        instruction = instruction.strip()
        limit = self.config.max_instruction_chars
        if len(instruction) > limit:
            raise ApiError(f"instruction is {len(instruction)} characters; the limit is {limit}",
                           code="bad_request", http_status=400, fix="shorten it (max_instruction_chars)")
        params = {
            "instruction": instruction,
            "execute": _bool(body, "execute", True),
            "start_pose": _choice(body, "start_pose", START_POSES, self.config.start_pose),
            "action_source": _choice(body, "action_source", ACTION_SOURCES, self.config.action_source),
            # the re-look (edge.daemon.looks); unnamed: the daemon's default (measured figures, or max_looks)
            "max_looks": check_max_looks(body.get("max_looks",
                                                  getattr(self.service, "max_looks_default", 1))),
        }
        return params, _deadline(body)

    def parse_move(self, body: dict[str, Any]) -> dict[str, Any]:
        _fields(body, MOVE_KEYS | {"relative", "clamp", "deadline_s"}, "move")
        params: dict[str, Any] = {k: _number(body, k) for k in MOVE_KEYS}
        if all(v is None for v in params.values()):
            raise ApiError("move: give at least one of pan_deg, tilt_deg, zoom_units", code="bad_request",
                           http_status=400, fix='e.g. {"pan_deg": 10, "relative": true}')
        params["relative"] = _bool(body, "relative", False)
        params["clamp"] = _bool(body, "clamp", False)
        return params

    def parse_home(self, body: dict[str, Any]) -> dict[str, Any]:
        _fields(body, {"axes", "deadline_s"}, "home")
        axes = body.get("axes")
        if axes is not None and (not isinstance(axes, list) or not axes
                                 or any(a not in AXES for a in axes)):
            raise ApiError(f"axes = {axes!r} must be a non-empty list of {list(AXES)}", code="bad_request",
                           http_status=400, fix='e.g. {"axes": ["pan"]}, or an empty body for every axis')
        return {"axes": axes}

    # ------------------------------------------------------------------ routing
    def handle(self, method: str, path: str, query: dict[str, list[str]], body: dict[str, Any] | None
               ) -> tuple[int, str, bytes, dict[str, str]]:
        svc = self.service
        route = (method, path)
        if route == ("GET", "/healthz"):
            return self._health()
        if route == ("GET", "/metrics"):
            return 200, "text/plain; version=0.0.4; charset=utf-8", svc.metrics.render().encode(), {}
        if route == ("GET", "/v1/status"):
            return _json(200, svc.status())
        if route == ("GET", "/v1/frame.jpg"):
            return self._frame(query)
        body = body or {}
        if route == ("POST", "/v1/look"):
            params, deadline = self.parse_look(body)
            return _json(200, svc.call("look", params, deadline))
        if route == ("POST", "/v1/move"):
            params = self.parse_move(body)
            return _json(200, svc.call("move", params, _deadline(body)))
        if route == ("POST", "/v1/home"):
            return _json(200, svc.call("home", self.parse_home(body), _deadline(body)))
        if route == ("POST", "/v1/stop"):
            _fields(body, set(), "stop")
            return _json(200, svc.stop_motion())
        if route == ("POST", "/v1/label"):
            return _json(200, self.label(body))
        if route == ("POST", "/v1/continuous"):
            return _json(200, svc.call("continuous", parse_continuous(body), _deadline(body)))
        if route == ("GET", "/v1/presets"):
            return _json(200, svc.presets())
        if route == ("POST", "/v1/presets") or path.startswith("/v1/presets/"):
            return _json(200, preset_request(svc, method, path, body, _deadline(body)))
        if route == ("POST", "/v1/debug/fault") and self.config.debug_faults:
            _fields(body, {"fault"}, "fault")
            return _json(200, svc.arm_fault(_choice(body, "fault", FAULTS, "alarm")))
        if path == "/v1/debug/fault" and not self.config.debug_faults:
            raise ApiError("fault injection is off", code="not_found", http_status=404,
                           fix="only with --port sim:// and debug_faults = true")
        allowed = [m for (m, p) in ROUTES if p == path]
        if allowed:
            raise ApiError(f"{method} is not allowed on {path}", code="method_not_allowed", http_status=405,
                           fix=f"use {', '.join(allowed)}")
        raise ApiError(f"no such endpoint: {path}", code="not_found", http_status=404,
                       fix="see GET /v1/status, POST /v1/look, GET /healthz")

    def label(self, body: dict[str, Any]) -> dict[str, Any]:
        """A person's verdict on a recorded look (edge.daemon.labels), stored beside the recording.
        Not a queued job: it touches neither the mount nor the model."""
        _fields(body, {"look_id", "box", "verdict"}, "label")
        recorder = getattr(self.service, "recorder", None)
        if recorder is None:
            raise ApiError("this daemon is not recording, so it has no looks to label", code="not_recording",
                           http_status=409, fix="start it with --record DIR (record = in edge.toml)")
        return recorder.label(body.get("look_id"), body.get("box"), body.get("verdict"))

    def _health(self) -> tuple[int, str, bytes, dict[str, str]]:
        """200 only while the service loop runs, the mount is connected and no homing runs (503 with
        `reason` "homing" and `progress` during one); `loop_ok` tells a liveness probe whether
        restarting the daemon would help (it would not for an unplugged mount). See `Service.health`."""
        body = self.service.health()
        return _json(200 if body["ok"] else 503, body)

    def _frame(self, query: dict[str, list[str]]) -> tuple[int, str, bytes, dict[str, str]]:
        frame_id: int | None = None
        if "id" in query:
            try:
                frame_id = int(query["id"][0])
            except ValueError:
                raise ApiError(f"id = {query['id'][0]!r} must be a whole number", code="bad_request",
                               http_status=400, fix="use the frame URL a look answered") from None
            data = self.service.frames.get(frame_id)
            if data is None:
                raise ApiError(f"frame {frame_id} is gone (only the last {self.config.frames_kept} are "
                               f"kept)", code="not_found", http_status=404, fix="GET /v1/frame.jpg")
        else:
            data = self.service.snapshot_jpeg()
        return 200, "image/jpeg", data, {"Cache-Control": "no-store"}


ROUTES = [("GET", "/healthz"), ("GET", "/metrics"), ("GET", "/v1/status"), ("GET", "/v1/frame.jpg"),
          ("POST", "/v1/look"), ("POST", "/v1/move"), ("POST", "/v1/home"), ("POST", "/v1/stop"),
          ("POST", "/v1/continuous"), ("GET", "/v1/presets"), ("POST", "/v1/presets"),
          ("POST", "/v1/label"), ("POST", "/v1/debug/fault")]


def _fallback_fix(status: int) -> str:
    """The fix an error answer carries when the code that raised it named none."""
    if status >= 500:
        return "see GET /v1/status and the daemon's log (journalctl -u eyevla-edge)"
    return "see the request table of the local API in docs/guide.md"


def _rounded(data: Any) -> Any:
    """Floats to 3 decimals (1/1000 of a degree or zoom unit): no -48.867999999999995 in an answer."""
    if isinstance(data, float):
        return round(data, 3)
    if isinstance(data, dict):
        return {k: _rounded(v) for k, v in data.items()}
    if isinstance(data, (list, tuple)):
        return [_rounded(v) for v in data]
    return data


def _json(status: int, data: Any) -> tuple[int, str, bytes, dict[str, str]]:
    return status, "application/json", (json.dumps(_rounded(data)) + "\n").encode(), {}


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    server_version = "eyevla-edge"
    timeout = 15  # seconds a client may take to send its request (slow clients must not hold threads)
    server: _ApiServerMixin

    def do_GET(self) -> None:
        self._dispatch("GET")

    def do_POST(self) -> None:
        self._dispatch("POST")

    def do_PUT(self) -> None:
        self._dispatch("PUT")

    def do_DELETE(self) -> None:
        self._dispatch("DELETE")

    def do_PATCH(self) -> None:
        self._dispatch("PATCH")

    def _read_body(self, limit: int, path: str = "/v1/look") -> dict[str, Any] | None:
        if self.headers.get("Transfer-Encoding"):
            self.close_connection = True
            raise ApiError("chunked bodies are not accepted", code="length_required", http_status=411,
                           fix="send Content-Length")
        length_text = self.headers.get("Content-Length")
        if length_text is None:
            return None  # no length, no chunks: an empty body (RFC 9112 §6.3), as `curl -X POST` sends
        try:
            length = int(length_text)
            if length < 0:
                raise ValueError
        except ValueError:
            self.close_connection = True
            raise ApiError(f"Content-Length {length_text!r} is not a byte count", code="bad_request",
                           http_status=400, fix="send the body's length in bytes") from None
        if length > limit:
            self._drain(length)
            raise ApiError(f"body is {length} bytes; the limit is {limit}", code="too_large", http_status=413,
                           fix="send a smaller request (max_body_bytes)")
        try:
            raw = self.rfile.read(length) if length else b""
        except OSError:  # TimeoutError included: a client that stalls mid-body
            self.close_connection = True  # the rest of that body must not be read as the next request
            raise ApiError(f"the body's {length} bytes did not arrive in time", code="timeout",
                           http_status=408, fix="send the whole body, as Content-Length says") from None
        if len(raw) < length:
            self.close_connection = True
            raise ApiError("the body ended before Content-Length bytes", code="bad_request", http_status=400,
                           fix="send as many bytes as Content-Length says")
        if not raw.strip():
            return None
        try:
            body = json.loads(raw)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ApiError(f"body is not valid JSON: {exc}", code="bad_json", http_status=400,
                           fix=_json_fix(path)) from None
        if not isinstance(body, dict):
            raise ApiError(f"body must be a JSON object, got {type(body).__name__}", code="bad_json",
                           http_status=400, fix=_json_fix(path))
        return body

    def _drain(self, length: int) -> None:
        """Read (and drop) an oversized body so the client gets our 413 and not a reset."""
        self.close_connection = True
        left = min(length, _DRAIN_LIMIT_BYTES)
        while left > 0:
            chunk = self.rfile.read(min(left, 65536))
            if not chunk:
                break
            left -= len(chunk)

    def _authorised(self) -> bool:
        token = self.server.api.config.token
        if not token:
            return True
        got = self.headers.get("Authorization", "")
        scheme, _, value = got.partition(" ")
        return scheme.lower() == "bearer" and hmac.compare_digest(value.strip().encode(), token.encode())

    def _dispatch(self, method: str) -> None:
        api: Api = self.server.api
        split = urlsplit(self.path)
        path = split.path
        status = 500
        try:
            if path not in OPEN_PATHS and not self._authorised():
                # Read (and drop) the body so the connection stays in a sane state.
                length = self.headers.get("Content-Length") or "0"
                self._drain(int(length) if length.isdigit() else 0)
                raise ApiError("missing or wrong bearer token", code="unauthorized", http_status=401,
                               fix="send 'Authorization: Bearer <token>' with the token from edge.toml")
            body = self._read_body(api.config.max_body_bytes, path)
            status, ctype, data, headers = api.handle(method, path, parse_qs(split.query), body)
        except ServiceError as exc:
            status, ctype, data, headers = _json(exc.http_status, {"fix": _fallback_fix(exc.http_status),
                                                                   **exc.to_dict()})
            if isinstance(exc, Busy):
                headers = {"Retry-After": "1"}
            if exc.http_status == 401:
                headers = {"WWW-Authenticate": 'Bearer realm="eyevla-edge"'}
        except Exception as exc:  # never a traceback to the client; the log has it
            self.close_connection = True  # whatever is left of this request on the socket is unknown
            log_event("api_crashed", level="error", path=path, error=repr(exc))
            err = ServiceError(f"internal error: {type(exc).__name__}: {exc}",
                               fix="see the daemon's log (journalctl -u eyevla-edge)")
            status, ctype, data, headers = _json(500, err.to_dict())
        api.service.metrics.inc("eyevla_http_requests_total", path=_path_label(path), code=status)
        try:
            self.send_response(status)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(data)))
            for k, v in headers.items():
                self.send_header(k, v)
            if self.close_connection:
                self.send_header("Connection", "close")
            self.end_headers()
            self.wfile.write(data)
        except (BrokenPipeError, ConnectionResetError):
            self.close_connection = True  # the client left; nothing to answer

    def log_message(self, format: str, *args: Any) -> None:
        log_event("http", level="debug", line=format % args)

    def address_string(self) -> str:
        return str(self.client_address[0]) if self.client_address else "unix"


def _path_label(path: str) -> str:
    if path.startswith("/v1/presets/"):
        return "/v1/presets/NAME"
    return path if any(path == p for _, p in ROUTES) else "other"


MAX_CONNECTIONS = 64  # handler threads at once; more connections get 503 without a thread


class _ApiServerMixin:
    api: Api
    daemon_threads = True
    block_on_close = False
    _slots: threading.BoundedSemaphore  # set per server by ApiServer

    def process_request(self, request: Any, client_address: Any) -> None:
        if not self._slots.acquire(blocking=False):
            body = b'{"error": "busy", "message": "too many open connections", "fix": "retry shortly"}\n'
            with contextlib.suppress(OSError):
                request.sendall(b"HTTP/1.1 503 Service Unavailable\r\nContent-Type: application/json\r\n"
                                b"Retry-After: 1\r\nConnection: close\r\nContent-Length: "
                                + str(len(body)).encode() + b"\r\n\r\n" + body)
            self.shutdown_request(request)  # type: ignore[attr-defined]
            return
        super().process_request(request, client_address)  # type: ignore[misc]

    def process_request_thread(self, request: Any, client_address: Any) -> None:
        try:
            super().process_request_thread(request, client_address)  # type: ignore[misc]
        finally:
            self._slots.release()


class _TcpServer(_ApiServerMixin, ThreadingHTTPServer):
    pass


class _Tcp6Server(_ApiServerMixin, ThreadingHTTPServer):
    address_family = socket.AF_INET6


class _UnixServer(_ApiServerMixin, ThreadingHTTPServer):
    address_family = socket.AF_UNIX

    def server_bind(self) -> None:
        path = self.server_address
        assert isinstance(path, str)
        try:
            if stat.S_ISSOCK(os.stat(path).st_mode):
                os.unlink(path)  # a stale socket from a previous run
        except FileNotFoundError:
            pass
        self.socket.bind(path)
        os.chmod(path, 0o660)
        self.server_name, self.server_port = "localhost", 0

    def get_request(self) -> tuple[socket.socket, Any]:
        conn, _ = self.socket.accept()
        return conn, ("unix", 0)


class ApiServer:
    """The API on its listen address, served from a background thread."""

    def __init__(self, service: Any, config: EdgeConfig, listen: Listen | None = None,
                 max_connections: int = MAX_CONNECTIONS):
        listen = listen or config.listen_address
        if not listen.is_loopback and not config.allow_remote:
            raise ServiceError(f"refusing to listen on {listen}: set allow_remote = true to go beyond "
                               f"localhost", code="config")
        self.listen = listen
        api = Api(service, config)
        try:
            if listen.is_unix:
                self.httpd: ThreadingHTTPServer = _UnixServer(listen.path, _Handler)
            else:
                cls = _Tcp6Server if ":" in (listen.host or "") else _TcpServer
                self.httpd = cls((listen.host, listen.port), _Handler)
        except OSError as exc:
            raise ServiceError(f"cannot listen on {listen}: {exc.strerror}", code="listen",
                               fix="pick another --listen address or stop what holds this one") from None
        self.httpd.api = api  # type: ignore[attr-defined]
        self.httpd._slots = threading.BoundedSemaphore(max_connections)  # type: ignore[attr-defined]
        self._thread: threading.Thread | None = None

    @property
    def address(self) -> str:
        """Where it actually listens (the real port when 0 was asked for)."""
        if self.listen.is_unix:
            return f"unix:{self.listen.path}"
        host, port = self.httpd.server_address[:2]
        return f"{host}:{port}" if ":" not in str(host) else f"[{host}]:{port}"

    def start(self) -> None:
        self._thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="eyevla-api", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
        if self.listen.is_unix and self.listen.path:
            try:
                os.unlink(self.listen.path)
            except FileNotFoundError:
                pass


# ---------------------------------------------------------------------- client
class _UnixConnection(http.client.HTTPConnection):
    def __init__(self, path: str, timeout: float):
        super().__init__("localhost", timeout=timeout)
        self._path = path

    def connect(self) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.settimeout(self.timeout)
        self.sock.connect(self._path)


def _json_fix(path: str) -> str:
    """The fix for a body that is not a JSON object: an example for this path's own fields."""
    return f"send a JSON object, e.g. {BODY_EXAMPLES.get(path, '{}')}"


class ApiClient:
    """A blocking client for the API at `address` (`HOST:PORT`, `http://HOST:PORT` or `unix:PATH`)."""

    def __init__(self, address: str, token: str | None = None, timeout_s: float = 60.0):
        address = address.removeprefix("http://").rstrip("/")
        self.address = address
        self.token = token
        self.timeout_s = timeout_s

    def _connection(self) -> http.client.HTTPConnection:
        if self.address.startswith("unix:"):
            return _UnixConnection(self.address[5:], self.timeout_s)
        host, _, port = self.address.rpartition(":")
        return http.client.HTTPConnection(host.strip("[]"), int(port), timeout=self.timeout_s)

    def request(self, method: str, path: str, body: Any = None, raw: bytes | None = None,
                headers: dict[str, str] | None = None) -> tuple[int, dict[str, str], bytes]:
        """(status, headers, body bytes). `body` is sent as JSON; `raw` as given."""
        conn = self._connection()
        try:
            hdrs = dict(headers or {})
            if self.token:
                hdrs.setdefault("Authorization", f"Bearer {self.token}")
            data = raw if raw is not None else (json.dumps(body).encode() if body is not None else None)
            if data is not None:
                hdrs.setdefault("Content-Type", "application/json")
            elif method == "POST":
                data = b""
            conn.request(method, path, body=data, headers=hdrs)
            resp = conn.getresponse()
            return resp.status, {k.lower(): v for k, v in resp.getheaders()}, resp.read()
        finally:
            conn.close()

    def call(self, method: str, path: str, body: Any = None) -> dict[str, Any]:
        """JSON in, JSON out; raises ServiceError with the API's message on any non-2xx answer."""
        try:
            status, _, data = self.request(method, path, body)
        except (OSError, http.client.HTTPException) as exc:
            raise ServiceError(f"cannot reach eyevla-edge at {self.address}: {exc}", code="unreachable",
                               fix="is the daemon running? (systemctl status eyevla-edge)") from None
        try:
            payload = json.loads(data) if data else {}
        except json.JSONDecodeError:
            payload = {"error": "bad_reply", "message": data[:200].decode(errors="replace")}
        if status >= 300:
            raise ServiceError(str(payload.get("message", payload)), fix=str(payload.get("fix", "")),
                               code=str(payload.get("error", "error")), http_status=status)
        return payload

    def look(self, instruction: str, **options: Any) -> dict[str, Any]:
        return self.call("POST", "/v1/look", {"instruction": instruction, **options})

    def frame(self, url_path: str = "/v1/frame.jpg") -> bytes:
        status, _, data = self.request("GET", url_path)
        if status != 200:
            raise BadRequest(f"GET {url_path} answered {status}: {data[:200].decode(errors='replace')}")
        return data
