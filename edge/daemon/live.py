"""`run --live HOST:PORT`: the recording's channels, live, over the Foxglove WebSocket protocol.

The worker hands each finished look to `LivePublisher.submit`, which only queues it: a full queue drops
the look and counts it (`looks_dropped`), so publishing never slows a look. The publisher's own thread
encodes the look with `edge.daemon.record_format.look_messages` (the bytes `run --record` writes, on
the same channels and schemas) and logs them to the foxglove SDK's WebSocket server; between looks it
publishes the camera's newest frame on /camera/live (JPEG) at most `frame_hz` times a second. Nothing
is encoded for channels no viewer subscribed to.

A slow viewer costs the daemon nothing either: the SDK keeps a bounded outbox per viewer
(`VIEWER_BACKLOG_MESSAGES`) and drops that viewer's oldest messages when it is full, never blocking the
publisher. The SDK counts no dropped messages; it says "outbox for client ... full" in a log line, at
most once every 30 s for the whole process (one throttle, whichever viewer), which this module counts
(`viewer_overflows`: some viewer was losing messages, not how many) and logs as
`event=live_viewer_behind`.

The protocol has no authentication (no token; the SDK offers TLS but no client check): config.py
refuses a non-loopback address unless `live_allow_remote = true`. The SDK speaks subprotocol
`foxglove.sdk.v1` only, the renamed `foxglove.websocket.v1` with the same messages; its server listens
on a loopback port of its own behind `edge.daemon.live_door.SubprotocolDoor`, which owns the address
the user gave and serves both names (`@foxglove/ws-protocol` and older Lichtblick offer the old one).

The `foxglove-sdk` package (the `record` extra) is imported only when a publisher starts.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

from edge.daemon.live_door import SDK_SUBPROTOCOL, SUBPROTOCOLS, SubprotocolDoor
from edge.daemon.logs import log_event
from edge.daemon.record import LookToRecord, bundle_identity, wait_drained
from edge.daemon.record_format import CHANNELS, compressed_image, look_messages, message_bytes, schema_data

LIVE_EXTRA_HINT = "--live needs the `record` extra: pip install 'eyevla-edge[record]' (foxglove-sdk)"
SUBPROTOCOL = SDK_SUBPROTOCOL  # what the SDK's own server speaks; the door serves SUBPROTOCOLS
LIVE_FRAME_TOPIC = "/camera/live"
LIVE_CHANNELS: dict[str, str] = {**CHANNELS, LIVE_FRAME_TOPIC: "foxglove.CompressedImage"}
VIEWER_BACKLOG_MESSAGES = 32  # per viewer, in the SDK: about 30 MB at most with 640x480 PNG frames
LIVE_JPEG_QUALITY = 80
_STOP = object()


class LivePublisher:
    """The Foxglove WebSocket server of `run --live` and its publishing thread. `submit` from the
    worker, `frame_source` (a `FrameSource.read_latest`) once the camera is open, `close` at shutdown."""

    def __init__(self, host: str, port: int, *, bundle: dict[str, Any] | None = None,
                 frame_source: Callable[..., Any] | None = None, frame_hz: float = 2.0,
                 queue_size: int = 8, backlog: int = VIEWER_BACKLOG_MESSAGES):
        try:
            import foxglove
        except ImportError as exc:
            raise ImportError(LIVE_EXTRA_HINT) from exc
        self.bundle = bundle or {}
        self.frame_source = frame_source
        self.frame_hz = float(frame_hz)
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=queue_size)
        self._session = time.strftime("%Y%m%dT%H%M%S", time.gmtime()) + "-live"
        self._n_looks = 0
        self._lock = threading.Lock()
        self._viewers: dict[int, set[int]] = {}  # client id -> subscribed channel ids
        self.looks_published = 0
        self.looks_dropped = 0
        self.looks_unwatched = 0  # no viewer subscribed: nothing encoded
        self.frames_published = 0
        self.viewer_overflows = 0
        self.last_error: str | None = None
        self._frame_failing = False
        self._context = foxglove.Context()
        self._channels = {
            topic: foxglove.Channel(topic, schema=foxglove.Schema(name=name, encoding="jsonschema",
                                                                  data=schema_data(name)),
                                    message_encoding="json", context=self._context)
            for topic, name in LIVE_CHANNELS.items()}
        _watch_sdk_log(foxglove)
        self._server = foxglove.start_server(  # loopback only: viewers come in through the door
            name="eyevla-edge", host="127.0.0.1", port=0, context=self._context,
            server_listener=_Viewers(self), message_backlog_size=backlog)  # RuntimeError: cannot bind
        try:
            self._door = SubprotocolDoor(host, port, backend_port=self._server.port)  # OSError: in use
        except OSError:
            self._server.stop()
            for channel in self._channels.values():
                channel.close()
            raise
        self.host, self.port = host, self._door.port
        with _OPEN_LOCK:
            _OPEN.append(self)
        self._thread = threading.Thread(target=self._run, name="eyevla-live", daemon=True)
        self._thread.start()
        log_event("live", address=self.address, frame_hz=self.frame_hz, protocols=",".join(SUBPROTOCOLS))

    @property
    def address(self) -> str:
        """The URL a viewer opens (Foxglove: Open connection -> Foxglove WebSocket)."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    # ------------------------------------------------------------------ the worker's side
    def submit(self, look: LookToRecord) -> bool:
        """Queue a finished look (never blocks); False when the queue was full and it was dropped."""
        with self._lock:
            self._n_looks += 1
            if not look.look_id:  # not recorded: a name of this run for the eyevla.Look message
                look.look_id = f"{self._session}-{self._n_looks:05d}"
        try:
            self._queue.put_nowait(look)
        except queue.Full:
            with self._lock:
                self.looks_dropped += 1
            log_event("live_dropped", level="warning", look_id=look.look_id, dropped=self.looks_dropped,
                      reason="the live publisher is behind (the CPU is busy?)")
            return False
        return True

    def status(self) -> dict[str, Any]:
        """For GET /v1/status: the address, viewers, what was published and dropped."""
        with self._lock:
            viewers = sum(1 for subs in self._viewers.values() if subs)
            return {"address": self.address, "protocols": list(SUBPROTOCOLS), "viewers": viewers,
                    "looks_published": self.looks_published, "looks_dropped": self.looks_dropped,
                    "looks_unwatched": self.looks_unwatched, "frames_published": self.frames_published,
                    "frame_hz": self.frame_hz, "viewer_overflows": self.viewer_overflows,
                    "last_error": self.last_error}

    def wait_idle(self, timeout_s: float = 30.0) -> bool:
        """Wait until every submitted look is published (or dropped); False if that took too long."""
        return wait_drained(self._queue, timeout_s)

    def close(self) -> None:
        """Publish what is queued, stop the thread and the server (viewers are disconnected). Idempotent."""
        if self._thread.is_alive():
            self._queue.put(_STOP)
            self._thread.join(timeout=30)
        with _OPEN_LOCK:
            if self in _OPEN:
                _OPEN.remove(self)
            else:
                return
        self._door.close()
        self._server.stop()
        for channel in self._channels.values():
            channel.close()
        log_event("live_stopped", address=self.address, looks_published=self.looks_published,
                  looks_dropped=self.looks_dropped, frames_published=self.frames_published)

    # ------------------------------------------------------------------ the publisher's thread
    def _run(self) -> None:
        next_frame = time.monotonic()
        while True:
            period = 1.0 / self.frame_hz if self.frame_hz > 0 else None
            wait = 0.5 if period is None else max(0.0, next_frame - time.monotonic())
            try:
                item = self._queue.get(timeout=wait)
            except queue.Empty:
                item = None
            if item is _STOP:
                self._queue.task_done()
                return
            if item is not None:
                try:
                    self._publish_look(item)
                except Exception as exc:  # a bad frame must not stop the publisher
                    self.last_error = f"{type(exc).__name__}: {exc}"
                    log_event("live_failed", level="error", look_id=item.look_id, error=self.last_error)
                finally:
                    self._queue.task_done()
            if period is not None and time.monotonic() >= next_frame:
                next_frame = time.monotonic() + period  # a late frame never makes the next ones bunch up
                try:
                    self._publish_frame()
                except Exception as exc:
                    self.last_error = f"{type(exc).__name__}: {exc}"
                    log_event("live_failed", level="error", topic=LIVE_FRAME_TOPIC, error=self.last_error)

    def _publish_look(self, look: LookToRecord) -> None:
        if not any(self._channels[topic].has_sinks() for topic in CHANNELS):
            with self._lock:
                self.looks_unwatched += 1
            return
        for topic, t, data in look_messages(look, self.bundle):
            channel = self._channels[topic]
            if channel.has_sinks():
                channel.log(data, log_time=t)
        with self._lock:
            self.looks_published += 1

    def _publish_frame(self) -> None:
        import cv2

        from edge.frames import CameraError

        source, channel = self.frame_source, self._channels[LIVE_FRAME_TOPIC]
        if source is None or not channel.has_sinks():
            return
        try:
            frame = source(max_age_ms=None, timeout_s=1.0)  # FrameSource.read_latest: the newest, any age
        except CameraError as exc:
            if not self._frame_failing:  # once per outage, not twice a second
                log_event("live_frame_failed", level="warning", error=str(exc))
            self._frame_failing = True
            return
        if self._frame_failing:
            log_event("live_frame_resumed")
            self._frame_failing = False
        ok, jpg = cv2.imencode(".jpg", frame.image, [cv2.IMWRITE_JPEG_QUALITY, LIVE_JPEG_QUALITY])
        if not ok:
            raise ValueError("could not encode the live frame as JPEG")
        # the frame's capture time on the wall clock (Frame.timestamp_s is monotonic)
        ns = time.time_ns() - int(max(0.0, time.monotonic() - frame.timestamp_s) * 1e9)
        channel.log(message_bytes(compressed_image(ns, jpg.tobytes(), "jpeg")), log_time=ns)
        with self._lock:
            self.frames_published += 1

    # ------------------------------------------------------------------ the SDK's callbacks
    def _subscribed(self, client_id: int, channel_id: int, on: bool) -> None:
        with self._lock:
            subs = self._viewers.setdefault(client_id, set())
            (subs.add if on else subs.discard)(channel_id)
            if not subs:
                del self._viewers[client_id]

    def _overflow(self, message: str) -> None:
        with self._lock:
            self.viewer_overflows += 1
        log_event("live_viewer_behind", level="warning", sdk=message, overflows=self.viewer_overflows,
                  fix="a viewer reads slower than the daemon publishes: its oldest messages are dropped; "
                      "lower live_frame_hz or give the viewer a faster link")


class _Viewers:
    """The SDK's ServerListener: which viewer subscribed to which channel."""

    def __init__(self, publisher: LivePublisher):
        self._publisher = publisher

    def on_subscribe(self, client: Any, channel: Any) -> None:
        self._publisher._subscribed(client.id, channel.id, True)

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        self._publisher._subscribed(client.id, channel.id, False)


# The SDK logs through Python's logging once enabled (one switch per process). Its lines go to this
# module's handler only: it counts the outbox notices and passes the rest on as key=value events.
_OPEN: list[LivePublisher] = []
_OPEN_LOCK = threading.Lock()
_SDK_LOGGER = "foxglove"
_watching = False


class _SdkLog(logging.Handler):
    def emit(self, record: logging.LogRecord) -> None:
        message = record.getMessage()
        if record.name.endswith("send_lossy") and "full" in message:
            with _OPEN_LOCK:
                publishers = list(_OPEN)
            for publisher in publishers:
                publisher._overflow(message)
        else:
            level = ("warning" if record.levelno >= logging.WARNING
                     else "info" if record.levelno >= logging.INFO else "debug")
            log_event("live_sdk", level=level, logger=record.name, message=message)


def _watch_sdk_log(foxglove: Any) -> None:
    global _watching
    with _OPEN_LOCK:
        if _watching:
            return
        _watching = True
    logger = logging.getLogger(_SDK_LOGGER)
    logger.addHandler(_SdkLog())
    logger.setLevel(logging.INFO)
    logger.propagate = False
    root = logging.getLogger()
    guard = logging.NullHandler() if not root.handlers else None
    if guard is not None:  # set_log_level calls logging.basicConfig: the daemon's root stays as it was
        root.addHandler(guard)
    try:
        foxglove.set_log_level("INFO")
    finally:
        if guard is not None:
            root.removeHandler(guard)


def open_live_publisher(config: Any, runtime: Any) -> LivePublisher:
    """The publisher `run --live` uses, on config.live's address at config.live_frame_hz. ImportError
    (one line naming the extra) without the SDK; OSError for an address it cannot bind."""
    address = config.live_address
    return LivePublisher(address.host, address.port, bundle=bundle_identity(runtime),
                         frame_hz=config.live_frame_hz)


def decode_message_data(frame: bytes) -> tuple[int, int, dict[str, Any]]:
    """A binary messageData frame (opcode 0x01, subscription id u32 LE, log time u64 LE, payload) ->
    (subscription id, log time ns, the JSON payload); ValueError for another frame."""
    if len(frame) < 13 or frame[0] != 0x01:
        raise ValueError(f"not a messageData frame (opcode {frame[:1].hex() or 'none'}, {len(frame)} bytes)")
    return (int.from_bytes(frame[1:5], "little"), int.from_bytes(frame[5:13], "little"),
            json.loads(frame[13:]))
