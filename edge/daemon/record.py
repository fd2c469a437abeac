"""`run --record DIR`: every look to a rotating MCAP file, written off the control loop.

The worker thread hands each finished look to `Recorder.submit`, which only queues it (a full queue
drops the look with a warning: recording never slows a look). The recorder's own thread encodes the
frames, writes the look's messages (`edge.daemon.record_format`) and then ends the chunk and fsyncs
the file, so a crash or a power loss loses at most the look being written: the file up to its last
complete chunk reads back (`read_recording`).

Disk use is capped before anything is written: a file is closed and a new one begun when the look
would take it past `file_bytes` or it is older than `file_s`; the oldest recordings
(`eyevla-*.mcap` in DIR, nothing else) are deleted until every file together, the look and the
summary still to be written fit in `max_bytes`; and while the disk's free space minus the look would
fall below `min_free_bytes`, recording pauses (one warning, and one line when it resumes), never
filling the disk. Labels (`labels.jsonl`) beside the recordings are never deleted.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import queue
import shutil
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from edge.daemon.labels import LabelError, append_label, check_label
from edge.daemon.logs import log_event
from edge.daemon.record_format import CHANNELS, RECORD_EXTRA_HINT, SCHEMAS, look_messages, schema_data

FILE_PREFIX = "eyevla-"
# Bytes a file's summary section takes beyond its schemas: statistics, offsets, footer, and per chunk
# its index (measured ~110 bytes with six channels): kept free under the caps for the close.
SUMMARY_BASE_BYTES = 2048
SUMMARY_PER_CHUNK_BYTES = 256
MESSAGE_OVERHEAD_BYTES = 64  # record header, message index entry
KNOWN_LOOKS = 100_000  # looks of this run that POST /v1/label can name (frame size and box each)


@dataclass(frozen=True)
class RecordCaps:
    """Disk caps of a recording directory, bytes and seconds."""

    max_bytes: int = 4 << 30         # every eyevla-*.mcap in the directory together
    file_bytes: int = 256 << 20      # one file
    file_s: float = 3600.0           # one file's age
    min_free_bytes: int = 1 << 30    # the disk's free space below which recording pauses


@dataclass
class LookToRecord:
    """What the worker hands over: the look's API answer, its frames (BGR arrays) and context."""

    answer: dict[str, Any]
    before_bgr: Any
    after_bgr: Any
    limits: Any
    before_ns: int
    after_ns: int | None
    camera_model: Any
    look_id: str = ""


def wait_drained(q: queue.Queue[Any], timeout_s: float) -> bool:
    """Wait until a worker queue's every item is done (task_done); False if that took too long."""
    end = time.monotonic() + timeout_s
    while q.unfinished_tasks and time.monotonic() < end:
        time.sleep(0.01)
    return not q.unfinished_tasks


def bundle_identity(runtime: Any) -> dict[str, Any]:
    """The bundle a look ran on: its directory, model id, weight format and the sha256 of its
    manifest (which holds the sha256 of every file, so it names the bundle's exact bytes)."""
    bundle = getattr(runtime, "bundle", None)
    if bundle is None:
        return {}
    manifest = Path(bundle.path) / "manifest.json"
    out: dict[str, Any] = {"path": str(bundle.path), "model_id": bundle.model_id}
    with contextlib.suppress(OSError):
        out["sha256"] = hashlib.sha256(manifest.read_bytes()).hexdigest()
    with contextlib.suppress(Exception):
        out["weights"] = bundle.weight_format
    return out


class Recorder:
    """Writes looks to DIR/eyevla-<UTC time>-<n>.mcap under `caps`. `submit` from the worker,
    `close` once at shutdown (writes the open file's summary and footer)."""

    def __init__(self, directory: str | Path, caps: RecordCaps | None = None, *,
                 bundle: dict[str, Any] | None = None, queue_size: int = 8,
                 disk_free: Callable[[Path], int] | None = None):
        try:
            import mcap.writer  # noqa: F401 - fail at start-up, not at the first look
        except ImportError as exc:
            raise ImportError(RECORD_EXTRA_HINT) from exc
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.caps = caps or RecordCaps()
        self.bundle = bundle or {}
        self._disk_free = disk_free or (lambda p: shutil.disk_usage(p).free)
        self._queue: queue.Queue[LookToRecord | None] = queue.Queue(maxsize=queue_size)
        self._session = time.strftime("%Y%m%dT%H%M%S", time.gmtime()) + f"-{os.getpid():x}"
        self._n_looks = 0
        self._n_files = 0
        self._lock = threading.Lock()
        self._writer: Any = None
        self._stream: Any = None
        self._path: Path | None = None
        self._opened_at = 0.0
        self._chunks = 0
        self._channel_ids: dict[str, int] = {}
        # look_id -> (frame width, height; the model's box) of the looks this run recorded
        self._known: OrderedDict[str, tuple[tuple[int, int], Any]] = OrderedDict()
        self._schema_bytes = sum(len(schema_data(name)) for name in SCHEMAS)
        self.written = 0
        self.dropped = 0
        self.paused: str | None = None
        self.last_error: str | None = None
        self._thread = threading.Thread(target=self._run, name="eyevla-record", daemon=True)
        self._thread.start()
        log_event("recording", dir=str(self.directory), max_bytes=self.caps.max_bytes,
                  file_bytes=self.caps.file_bytes, file_s=self.caps.file_s,
                  min_free_bytes=self.caps.min_free_bytes)

    # ------------------------------------------------------------------ the worker's side
    def submit(self, look: LookToRecord) -> str | None:
        """Queue a look (never blocks); its look_id, or None when the queue was full (dropped)."""
        with self._lock:
            self._n_looks += 1
            look.look_id = f"{self._session}-{self._n_looks:05d}"
            height, width = look.before_bgr.shape[:2]
            self._known[look.look_id] = ((int(width), int(height)), look.answer["decision"].get("bbox"))
            while len(self._known) > KNOWN_LOOKS:
                self._known.popitem(last=False)
        try:
            self._queue.put_nowait(look)
        except queue.Full:
            self._forget(look.look_id)
            self.dropped += 1
            log_event("record_dropped", level="warning", look_id=look.look_id,
                      reason="the recorder is behind (disk too slow?)")
            return None
        return look.look_id

    def _forget(self, look_id: str) -> None:
        with self._lock:
            self._known.pop(look_id, None)

    def label(self, look_id: Any, box: Any, verdict: Any) -> dict[str, Any]:
        """`POST /v1/label`: a person's verdict on a look this run recorded, appended to DIR/labels.jsonl
        (edge.daemon.labels). LabelError (400, or 404 for a look it does not know)."""
        with self._lock:
            known = self._known.get(look_id) if isinstance(look_id, str) else None
        if known is None:
            raise LabelError(f"look_id {look_id!r} is not a look this daemon recorded since it started "
                             f"(or it was dropped)", code="unknown_look", http_status=404,
                             fix=f"use the look_id a look answered; label a look of an earlier run with "
                                 f"`eyevla-edge label {self.directory} --look ID`")
        frame_size, model_box = known
        label = check_label(look_id, box, verdict, frame_size, model_box, source="api")
        path = append_label(self.directory, label)
        log_event("labelled", look_id=look_id, verdict=label.verdict, box=label.to_dict()["box"])
        return {"label": label.to_dict(), "file": str(path)}

    def status(self) -> dict[str, Any]:
        return {"dir": str(self.directory), "file": str(self._path) if self._path else None,
                "looks_written": self.written, "looks_dropped": self.dropped, "paused": self.paused,
                "bytes": self.total_bytes(), "max_bytes": self.caps.max_bytes, "last_error": self.last_error}

    def wait_idle(self, timeout_s: float = 30.0) -> bool:
        """Wait until every submitted look is written (or dropped); False if that took too long."""
        return wait_drained(self._queue, timeout_s)

    def close(self) -> None:
        """Write what is queued, finish the open file (summary + footer), stop the thread."""
        if not self._thread.is_alive():
            return
        self._queue.put(None)
        self._thread.join(timeout=60)
        self._close_file()

    # ------------------------------------------------------------------ the recorder's thread
    def _run(self) -> None:
        while True:
            item = self._queue.get()
            try:
                if item is None:
                    return
                self._write_look(item)
            except Exception as exc:  # a full disk or a bad frame must not stop the daemon
                self.last_error = f"{type(exc).__name__}: {exc}"
                self.dropped += 1
                self._forget(item.look_id)
                log_event("record_failed", level="error", error=self.last_error)
                self._close_file()
            finally:
                self._queue.task_done()

    def _write_look(self, look: LookToRecord) -> None:
        messages = look_messages(look, self.bundle)
        need = sum(len(m) + MESSAGE_OVERHEAD_BYTES for _, _, m in messages) + SUMMARY_PER_CHUNK_BYTES
        need += need // 100  # zstd on incompressible PNG/JPEG adds a little
        if not self._make_room(need, look.look_id):
            self.dropped += 1
            self._forget(look.look_id)
            return
        if self._writer is None:
            self._open_file()
        for topic, t, data in messages:
            self._writer.add_message(self._channel_ids[topic], log_time=t, data=data, publish_time=t)
        self._writer.flush()  # ends the chunk: a crash from here on keeps this look
        os.fsync(self._stream.fileno())
        self._chunks += 1
        self.written += 1

    def _reserve(self) -> int:
        """Bytes the open file's summary will still take at close."""
        return self._schema_bytes + SUMMARY_BASE_BYTES + SUMMARY_PER_CHUNK_BYTES * self._chunks

    def _files(self) -> list[Path]:
        return sorted(p for p in self.directory.glob(f"{FILE_PREFIX}*.mcap") if p.is_file())

    def total_bytes(self) -> int:
        total = 0
        for p in self._files():
            with contextlib.suppress(OSError):
                total += p.stat().st_size
        return total

    def _current_bytes(self) -> int:
        return self._stream.tell() if self._stream is not None else 0

    def _make_room(self, need: int, look_id: str) -> bool:
        """Rotate and delete under the caps so that `need` more bytes fit; False (look dropped) when the
        free-disk floor is reached or one look is larger than the caps."""
        caps = self.caps
        opening = self._schema_bytes * 2 + SUMMARY_BASE_BYTES + 512  # a new file's header + schemas
        if need + opening > min(caps.max_bytes, caps.file_bytes):
            log_event("record_dropped", level="warning", look_id=look_id, bytes=need,
                      reason=f"one look is larger than the caps (max_bytes {caps.max_bytes}, "
                             f"file_bytes {caps.file_bytes})")
            return False
        free = self._disk_free(self.directory)
        if free - need < caps.min_free_bytes:
            if self.paused is None:
                log_event("recording_paused", level="warning", dir=str(self.directory), free_bytes=free,
                          min_free_bytes=caps.min_free_bytes,
                          fix="free disk space or lower record_min_free_bytes; recording resumes by itself")
            self.paused = f"free disk {free} bytes is below the floor of {caps.min_free_bytes}"
            return False
        if self.paused is not None:
            log_event("recording_resumed", dir=str(self.directory), free_bytes=free)
            self.paused = None
        if self._writer is not None and (
                self._current_bytes() + self._reserve() + need > caps.file_bytes
                or time.monotonic() - self._opened_at > caps.file_s):
            self._close_file()
        extra = opening if self._writer is None else self._reserve()
        while self.total_bytes() + extra + need > caps.max_bytes:
            closed = [p for p in self._files() if p != self._path]
            if closed:
                oldest = closed[0]
                size = oldest.stat().st_size
                oldest.unlink()
                log_event("record_deleted", path=str(oldest), bytes=size, reason="max_bytes")
            elif self._writer is not None:
                self._close_file()  # the open file alone is too full: it becomes the oldest
                extra = opening
            else:
                break
        return True

    def _open_file(self) -> None:
        from mcap.writer import CompressionType, Writer

        try:
            import zstandard  # noqa: F401
            compression = CompressionType.ZSTD
        except ImportError:  # pragma: no cover - mcap installs it
            compression = CompressionType.NONE
        self._n_files += 1
        path = self.directory / f"{FILE_PREFIX}{self._session}-{self._n_files:04d}.mcap"
        self._stream = open(path, "wb")  # noqa: SIM115 - closed in _close_file
        # chunks end at every look (flush), never by size
        writer = Writer(self._stream, chunk_size=1 << 40, compression=compression)
        writer.start(profile="", library="eyevla-edge")
        schema_ids = {name: writer.register_schema(name, "jsonschema", schema_data(name))
                      for name in SCHEMAS}
        self._channel_ids = {topic: writer.register_channel(topic, "json", schema_ids[name])
                             for topic, name in CHANNELS.items()}
        writer.add_metadata("eyevla", {"session": self._session, "bundle": json.dumps(self.bundle),
                                       "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
        self._writer, self._path, self._opened_at, self._chunks = writer, path, time.monotonic(), 0
        with contextlib.suppress(OSError):  # the new name survives a power loss too
            fd = os.open(self.directory, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        log_event("record_file", path=str(path))

    def _close_file(self) -> None:
        writer, stream, path = self._writer, self._stream, self._path
        self._writer = self._stream = self._path = None
        if writer is None:
            return
        try:
            writer.finish()
            stream.flush()
            os.fsync(stream.fileno())
        except Exception as exc:  # the file still reads back to its last chunk
            log_event("record_close_failed", level="warning", path=str(path), error=repr(exc))
        finally:
            with contextlib.suppress(OSError):
                stream.close()


def open_recorder(config: Any, runtime: Any) -> Recorder:
    """The recorder `run --record` uses: config.record's directory under the config's caps.
    ImportError (one line naming the extra) without the `mcap` package; OSError for a bad directory."""
    caps = RecordCaps(max_bytes=config.record_max_bytes, file_bytes=config.record_file_bytes,
                      file_s=config.record_file_s, min_free_bytes=config.record_min_free_bytes)
    return Recorder(config.record, caps, bundle=bundle_identity(runtime))
