"""What a recording holds: the MCAP channels of one look, their schemas, and reading them back.

Every message is JSON with a JSON-Schema schema record (MCAP's `jsonschema` / `json` encodings). The
frames, the boxes and the mount's pose use Foxglove's well-known schemas (`foxglove.CompressedImage`,
`foxglove.ImageAnnotations`, `foxglove.FrameTransform`, `foxglove.Log`), so a stock Foxglove or
Lichtblick layout draws them without a plugin (an Image panel on /camera/before with the annotation
topic ticked; the Log panel; the transform tree mount -> camera). The decision itself is
`eyevla.Look`, one message a look, which also names the frames' log times so a reader can join them.

Channels (log times in ns since the epoch, UTC):
    /camera/before               foxglove.CompressedImage   the frame the model saw, PNG (lossless:
                                                            replay feeds the model the same pixels)
    /camera/before/annotations   foxglove.ImageAnnotations  the model's box in frame pixels + the
                                                            instruction, at the before frame's time
    /camera/after                foxglove.CompressedImage   the frame after the move, JPEG
    /mount/pose                  foxglove.FrameTransform    mount -> camera at the before and after frames
    /eyevla/look                 eyevla.Look                instruction, decision, poses, timings, bundle
    /eyevla/log                  foxglove.Log               one readable line per look

`run --live HOST:PORT` (edge.daemon.live) publishes the same messages, built by the same
`look_messages`, over the Foxglove WebSocket protocol, plus /camera/live (the latest frame, JPEG).

The `mcap` package (the `record` extra) is imported only inside functions: the device install without
it still imports this module.
"""

from __future__ import annotations

import base64
import json
import math
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

RECORD_EXTRA_HINT = "recording needs the `record` extra: pip install 'eyevla-edge[record]' (mcap)"
PROFILE = ""  # no ROS profile: JSON messages with JSON-Schema schemas
LOOK_SCHEMA_NAME = "eyevla.Look"

_TIME = {"type": "object", "title": "time", "properties": {"sec": {"type": "integer", "minimum": 0},
                                                            "nsec": {"type": "integer", "minimum": 0}}}
_COLOR = {"type": "object", "title": "foxglove.Color",
          "properties": {k: {"type": "number"} for k in ("r", "g", "b", "a")}}
_POINT2 = {"type": "object", "title": "foxglove.Point2",
           "properties": {"x": {"type": "number"}, "y": {"type": "number"}}}
_VECTOR3 = {"type": "object", "title": "foxglove.Vector3",
            "properties": {k: {"type": "number"} for k in ("x", "y", "z")}}
_QUATERNION = {"type": "object", "title": "foxglove.Quaternion",
               "properties": {k: {"type": "number"} for k in ("x", "y", "z", "w")}}

SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.CompressedImage": {
        "title": "foxglove.CompressedImage", "description": "A compressed image", "type": "object",
        "properties": {"timestamp": _TIME, "frame_id": {"type": "string"},
                       "data": {"type": "string", "contentEncoding": "base64"},
                       "format": {"type": "string"}}},
    "foxglove.ImageAnnotations": {
        "title": "foxglove.ImageAnnotations", "description": "Array of annotations for a 2D image",
        "type": "object",
        "properties": {
            "circles": {"type": "array", "items": {"type": "object", "title": "foxglove.CircleAnnotation",
                        "properties": {"timestamp": _TIME, "position": _POINT2,
                                       "diameter": {"type": "number"},
                                       "thickness": {"type": "number"}, "fill_color": _COLOR,
                                       "outline_color": _COLOR}}},
            "points": {"type": "array", "items": {"type": "object", "title": "foxglove.PointsAnnotation",
                       "properties": {"timestamp": _TIME,
                                      "type": {"title": "foxglove.PointsAnnotationType",
                                               "oneOf": [{"title": n, "const": i} for i, n in enumerate(
                                                   ("UNKNOWN", "POINTS", "LINE_LOOP", "LINE_STRIP",
                                                    "LINE_LIST"))]},
                                      "points": {"type": "array", "items": _POINT2},
                                      "outline_color": _COLOR,
                                      "outline_colors": {"type": "array", "items": _COLOR},
                                      "fill_color": _COLOR, "thickness": {"type": "number"}}}},
            "texts": {"type": "array", "items": {"type": "object", "title": "foxglove.TextAnnotation",
                      "properties": {"timestamp": _TIME, "position": _POINT2, "text": {"type": "string"},
                                     "font_size": {"type": "number"}, "text_color": _COLOR,
                                     "background_color": _COLOR}}}}},
    "foxglove.FrameTransform": {
        "title": "foxglove.FrameTransform",
        "description": "A transform between two reference frames in 3D space", "type": "object",
        "properties": {"timestamp": _TIME, "parent_frame_id": {"type": "string"},
                       "child_frame_id": {"type": "string"}, "translation": _VECTOR3,
                       "rotation": _QUATERNION}},
    "foxglove.Log": {
        "title": "foxglove.Log", "description": "A log message", "type": "object",
        "properties": {"timestamp": _TIME,
                       "level": {"title": "foxglove.LogLevel",
                                 "oneOf": [{"title": n, "const": i} for i, n in enumerate(
                                     ("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"))]},
                       "message": {"type": "string"}, "name": {"type": "string"},
                       "file": {"type": "string"}, "line": {"type": "integer", "minimum": 0}}},
    LOOK_SCHEMA_NAME: {
        "title": LOOK_SCHEMA_NAME, "type": "object",
        "description": "One look of the EyeVLA daemon: instruction, decision (box in camera-frame pixels, "
                       "action, tokens, timings), mount poses, bundle; before_ns/after_ns are the log "
                       "times of its frames on /camera/before and /camera/after",
        "required": ["look_id", "instruction", "decision", "start_pose", "before_ns"],
        "properties": {"look_id": {"type": "string"}, "request_id": {"type": "integer"},
                       "instruction": {"type": "string"}, "decision": {"type": "object"},
                       "limits": {"type": "object"}, "start_pose": {"type": "object"},
                       "final_pose": {"type": "object"}, "executed": {"type": "boolean"},
                       "move": {"type": ["object", "null"]}, "timings_ms": {"type": "object"},
                       "before_ns": {"type": "integer"}, "after_ns": {"type": ["integer", "null"]},
                       "frame_size": {"type": "array", "items": {"type": "integer"}},
                       "bundle": {"type": "object"}, "camera_model": {"type": ["object", "null"]},
                       "verdict": {"type": ["object", "null"]}}},
}

# topic -> schema name
CHANNELS: dict[str, str] = {
    "/camera/before": "foxglove.CompressedImage",
    "/camera/before/annotations": "foxglove.ImageAnnotations",
    "/camera/after": "foxglove.CompressedImage",
    "/mount/pose": "foxglove.FrameTransform",
    "/eyevla/look": LOOK_SCHEMA_NAME,
    "/eyevla/log": "foxglove.Log",
}
CAMERA_FRAME_ID = "camera"
MOUNT_FRAME_ID = "mount"
BOX_COLOR = {"r": 1.0, "g": 0.2, "b": 0.2, "a": 1.0}  # the model's box: red, as `infer --overlay`
TEXT_COLOR = {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0}
TEXT_BACKGROUND = {"r": 0.0, "g": 0.0, "b": 0.0, "a": 0.6}


def stamp(ns: int) -> dict[str, int]:
    """A Foxglove time {sec, nsec} from ns since the epoch."""
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def stamp_ns(t: dict[str, int]) -> int:
    return int(t["sec"]) * 1_000_000_000 + int(t["nsec"])


def compressed_image(ns: int, data: bytes, fmt: str) -> dict[str, Any]:
    return {"timestamp": stamp(ns), "frame_id": CAMERA_FRAME_ID, "format": fmt,
            "data": base64.b64encode(data).decode("ascii")}


def box_annotations(ns: int, bbox: Sequence[float] | None, instruction: str) -> dict[str, Any]:
    """The model's box (x1, y1, x2, y2 in frame pixels) as a closed line loop, and the instruction."""
    points = []
    if bbox:
        x1, y1, x2, y2 = (float(v) for v in bbox)
        points.append({"timestamp": stamp(ns), "type": 2,  # LINE_LOOP
                       "points": [{"x": x1, "y": y1}, {"x": x2, "y": y1}, {"x": x2, "y": y2},
                                  {"x": x1, "y": y2}],
                       "outline_color": BOX_COLOR, "outline_colors": [],
                       "fill_color": {**BOX_COLOR, "a": 0.0},
                       "thickness": 2.0})
    label = {"timestamp": stamp(ns), "position": {"x": 4.0, "y": 14.0}, "text": instruction,
             "font_size": 12.0, "text_color": TEXT_COLOR, "background_color": TEXT_BACKGROUND}
    return {"circles": [], "points": points, "texts": [label]}


def pose_quaternion(pan_deg: float, tilt_deg: float) -> dict[str, float]:
    """The camera's orientation in the mount frame: pan about +z (positive to the right, so a negative
    yaw in a right-handed z-up frame), then tilt about the panned y (positive up)."""
    yaw, pitch = math.radians(-pan_deg) / 2, math.radians(-tilt_deg) / 2
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    return {"x": -sy * sp, "y": cy * sp, "z": sy * cp, "w": cy * cp}


def frame_transform(ns: int, pose: dict[str, float]) -> dict[str, Any]:
    return {"timestamp": stamp(ns), "parent_frame_id": MOUNT_FRAME_ID, "child_frame_id": CAMERA_FRAME_ID,
            "translation": {"x": 0.0, "y": 0.0, "z": 0.0},
            "rotation": pose_quaternion(pose["pan_deg"], pose["tilt_deg"])}


def log_line(ns: int, text: str) -> dict[str, Any]:
    return {"timestamp": stamp(ns), "level": 2, "message": text, "name": "eyevla-edge", "file": "", "line": 0}


def schema_data(name: str) -> bytes:
    """The bytes of schema `name` as a recording's schema record (and a live channel) carries them."""
    return json.dumps(SCHEMAS[name]).encode()


_ENCODE_LOCK = threading.Lock()  # the recorder and the live publisher encode a look once between them


def look_messages(look: Any, bundle: dict[str, Any]) -> list[tuple[str, int, bytes]]:
    """A look's messages as (topic, log time ns, JSON bytes), the one encoding `run --record` writes and
    `run --live` publishes: the before frame as PNG, the after frame as JPEG (quality 90), the box, the
    poses, the eyevla.Look decision and the log line.

    `look` is an `edge.daemon.record.LookToRecord` (its answer, frames, limits, times and look_id). The
    result is kept on it, so a recorder and a live publisher that both take the look encode it once."""
    with _ENCODE_LOCK:
        cached = getattr(look, "_encoded", None)
        if cached is None or cached[0] != (look.look_id, bundle):
            cached = ((look.look_id, dict(bundle)), _encode_look(look, bundle))
            look._encoded = cached
        return cached[1]


def _encode_look(look: Any, bundle: dict[str, Any]) -> list[tuple[str, int, bytes]]:
    import cv2

    a = look.answer
    t0 = look.before_ns
    ok, png = cv2.imencode(".png", look.before_bgr)
    if not ok:
        raise ValueError("could not encode the before frame as PNG")
    height, width = look.before_bgr.shape[:2]
    decision = a["decision"]
    cam = look.camera_model
    data = {"look_id": look.look_id, "request_id": a.get("id"), "instruction": a["instruction"],
            "decision": decision, "limits": limits_to_json(look.limits), "start_pose": a["start_pose"],
            "final_pose": a.get("final_pose"), "executed": a.get("executed", False),
            "move": a.get("move"),
            "timings_ms": a.get("timings_ms", {}), "before_ns": t0, "after_ns": None,
            "frame_size": [int(width), int(height)], "bundle": bundle,
            "camera_model": cam.to_dict() if hasattr(cam, "to_dict") else None, "verdict": None}
    out = [("/camera/before", t0, compressed_image(t0, png.tobytes(), "png")),
           ("/camera/before/annotations", t0,
            box_annotations(t0, decision.get("bbox"), a["instruction"])),
           ("/mount/pose", t0, frame_transform(t0, a["start_pose"]))]
    if look.after_bgr is not None and look.after_ns is not None:
        ok, jpg = cv2.imencode(".jpg", look.after_bgr, [cv2.IMWRITE_JPEG_QUALITY, 90])
        if not ok:
            raise ValueError("could not encode the after frame as JPEG")
        data["after_ns"] = look.after_ns
        after = compressed_image(look.after_ns, jpg.tobytes(), "jpeg")
        out.append(("/camera/after", look.after_ns, after))
        out.append(("/mount/pose", look.after_ns, frame_transform(look.after_ns, a["final_pose"])))
    act = decision.get("action") or {}
    text = (f"look {look.look_id}: {a['instruction']!r} -> box {decision.get('bbox')}, action pan "
            f"{act.get('pan_deg', 0):+.1f} tilt {act.get('tilt_deg', 0):+.1f} "
            f"zoom {act.get('zoom_units', 0):+.0f}"
            f"{'' if a.get('executed') else ' (not executed)'}")
    out.append(("/eyevla/look", t0, data))
    out.append(("/eyevla/log", t0, log_line(t0, text)))
    return [(topic, t, message_bytes(msg)) for topic, t, msg in out]


def message_bytes(message: dict[str, Any]) -> bytes:
    """A message's JSON bytes, as recordings and live channels carry them (compact separators)."""
    return json.dumps(message, separators=(",", ":")).encode()


def limits_to_json(limits: Any) -> dict[str, list[float | None] | None]:
    """ActionLimits (or None) as JSON: each axis [lo, hi] with None for an infinite side."""
    out: dict[str, list[float | None] | None] = {}
    for axis in ("pan", "tilt", "zoom"):
        interval = None if limits is None else getattr(limits, axis)
        out[axis] = None if interval is None else [None if math.isinf(v) else float(v) for v in interval]
    return out


def limits_from_json(data: dict[str, Any] | None) -> Any:
    """The ActionLimits a look was decided under (None when it had none)."""
    if not data or all(v is None for v in data.values()):
        return None
    from edge.inference.grammar import ActionLimits

    def interval(v: Any) -> tuple[float, float] | None:
        if v is None:
            return None
        lo, hi = v
        return (-math.inf if lo is None else float(lo), math.inf if hi is None else float(hi))
    return ActionLimits(**{axis: interval(data.get(axis)) for axis in ("pan", "tilt", "zoom")})


# ---------------------------------------------------------------------- reading back
@dataclass
class RecordedLook:
    """One look read back: its eyevla.Look message (`data`), the JPEG/PNG bytes of its frames, and
    the recording it came from."""

    data: dict[str, Any]
    before: bytes | None
    before_format: str | None
    after: bytes | None
    annotations: dict[str, Any] | None
    path: Path

    @property
    def look_id(self) -> str:
        return str(self.data["look_id"])

    @property
    def instruction(self) -> str:
        return str(self.data["instruction"])

    @property
    def bbox(self) -> list[float] | None:
        return self.data["decision"].get("bbox")

    def before_bgr(self) -> Any:
        return _decode(self.before)

    def after_bgr(self) -> Any:
        return _decode(self.after)


def _decode(data: bytes | None) -> Any:
    if data is None:
        return None
    import cv2
    import numpy as np

    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)


@dataclass
class Recording:
    """Everything a file (or its readable part) holds: schemas by name, channels by topic, messages
    as (topic, log_time_ns, decoded JSON) in file order, and whether the file ended early (a crash:
    no footer, or a record cut in the middle)."""

    path: Path
    schemas: dict[str, Any] = field(default_factory=dict)
    channels: dict[str, Any] = field(default_factory=dict)
    messages: list[tuple[str, int, dict[str, Any]]] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    truncated: bool = False
    error: str | None = None

    def topic(self, name: str) -> list[tuple[int, dict[str, Any]]]:
        return [(t, m) for topic, t, m in self.messages if topic == name]

    def looks(self) -> Iterator[RecordedLook]:
        """The looks in file order, each joined with its frames and annotations by log time."""
        images = {(topic, t): m for topic, t, m in self.messages
                  if topic in ("/camera/before", "/camera/after", "/camera/before/annotations")}
        for _t, look in self.topic("/eyevla/look"):
            before = images.get(("/camera/before", look["before_ns"]))
            after = images.get(("/camera/after", look.get("after_ns")))
            yield RecordedLook(look, _bytes(before), before.get("format") if before else None,
                               _bytes(after), images.get(("/camera/before/annotations", look["before_ns"])),
                               self.path)


def _bytes(image: dict[str, Any] | None) -> bytes | None:
    return None if image is None else base64.b64decode(image["data"])


def read_recording(path: str | Path) -> Recording:
    """Read an MCAP recording with the mcap library's streaming reader, up to its last complete record.

    A file the daemon finished has a footer and reads whole; one cut by a crash (kill -9, power loss)
    reads up to its last complete chunk (the daemon ends a chunk after every look) and comes back with
    `truncated` set. Raises ImportError (with the extra to install) without the `mcap` package."""
    try:
        from mcap.exceptions import McapError
        from mcap.records import Channel, Footer, Message, Metadata, Schema
        from mcap.stream_reader import StreamReader
    except ImportError as exc:  # pragma: no cover - the extra is missing
        raise ImportError(RECORD_EXTRA_HINT) from exc

    rec = Recording(Path(path))
    schemas: dict[int, Any] = {}
    channels: dict[int, Any] = {}
    saw_footer = False
    with open(path, "rb") as stream:
        try:
            for record in StreamReader(stream, validate_crcs=True).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                    rec.schemas[record.name] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                    rec.channels[record.topic] = record
                elif isinstance(record, Message):
                    topic = channels[record.channel_id].topic
                    rec.messages.append((topic, record.log_time, json.loads(record.data)))
                elif isinstance(record, Metadata):
                    rec.metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Footer):
                    saw_footer = True
        except (McapError, EOFError, ValueError, OSError) as exc:
            rec.error = f"{type(exc).__name__}: {exc}"
    rec.truncated = not saw_footer
    return rec


def recordings_in(paths: Sequence[str | Path]) -> list[Path]:
    """The .mcap files named, a directory standing for every .mcap file in it (oldest name first)."""
    out: list[Path] = []
    for p in map(Path, paths):
        out.extend(sorted(p.glob("*.mcap")) if p.is_dir() else [p])
    return out
