"""A person's verdict on a recorded look: `labels.jsonl` beside the recordings.

A label says whether the model's box was right: `confirmed` (the model's box is the target: `box` is
sent as null and stored as the model's box), `corrected` (the target is `box`, x1, y1, x2, y2 in the
before frame's pixels) or `rejected` (no usable target: the instruction names nothing in the frame,
or the frame is unusable; `box` null). `POST /v1/label` (the daemon that recorded the look) and
`eyevla-edge label` (any recording, offline) write them; `eyevla-edge dataset` reads them.

The file is one JSON object a line, appended and fsync'd under an advisory lock (the daemon and the
CLI may write the same file); a look labelled again takes its last line. The recorder never deletes
it (it deletes only `eyevla-*.mcap`), so labels outlive the recordings they name.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from edge.daemon.errors import ServiceError

LABELS_FILE = "labels.jsonl"
VERDICTS = ("confirmed", "corrected", "rejected")
LABEL_EXAMPLE = '{"look_id": "…", "box": null, "verdict": "confirmed"}'


class LabelError(ServiceError):
    """A label that cannot be stored: its message and fix say why (400, or 404 for an unknown look)."""

    http_status = 400
    code = "bad_label"


@dataclass(frozen=True)
class Label:
    """One verdict on one look. `box`: the target in the before frame's pixels (None when rejected)."""

    look_id: str
    verdict: str
    box: tuple[float, float, float, float] | None
    labelled_at: str = ""
    source: str = ""

    @property
    def has_box(self) -> bool:
        return self.verdict in ("confirmed", "corrected") and self.box is not None

    def to_dict(self) -> dict[str, Any]:
        return {"look_id": self.look_id, "verdict": self.verdict,
                "box": None if self.box is None else [round(float(v), 2) for v in self.box],
                "labelled_at": self.labelled_at, "source": self.source}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Label:
        box = data.get("box")
        return cls(str(data["look_id"]), str(data["verdict"]),
                   None if box is None else tuple(float(v) for v in box),  # type: ignore[arg-type]
                   str(data.get("labelled_at", "")), str(data.get("source", "")))


def check_label(look_id: Any, box: Any, verdict: Any, frame_size: Sequence[int],
                model_box: Sequence[float] | None, source: str = "") -> Label:
    """The label of `look_id` after checking it against its look (`frame_size` = width, height of the
    before frame; `model_box` the box the model wrote). LabelError with a fix otherwise."""
    if not isinstance(look_id, str) or not look_id:
        raise LabelError(f"look_id = {look_id!r} must be a look's id", fix="send the look_id a look answered")
    if verdict not in VERDICTS:
        raise LabelError(f"verdict = {verdict!r} is not one of {list(VERDICTS)}",
                         fix='"confirmed" (the model\'s box is right, box null), "corrected" (box = the '
                             'right box) or "rejected" (no usable target, box null)')
    if verdict == "corrected":
        if box is None:
            raise LabelError("a corrected label needs the right box",
                             fix='send "box": [x1, y1, x2, y2] in the before frame\'s pixels')
        return Label(look_id, verdict, check_box(box, frame_size), _now(), source)
    if box is not None:
        raise LabelError(f"a {verdict} label takes no box (box = {box!r})",
                         fix='send "box": null, or "verdict": "corrected" with the right box')
    if verdict == "confirmed":
        if model_box is None:
            raise LabelError(f"look {look_id} has no model box to confirm",
                             fix='send "verdict": "corrected" with the right box')
        return Label(look_id, verdict, tuple(float(v) for v in model_box), _now(), source)  # type: ignore
    return Label(look_id, verdict, None, _now(), source)


def check_box(box: Any, frame_size: Sequence[int]) -> tuple[float, float, float, float]:
    """[x1, y1, x2, y2]: four finite numbers, x1 < x2, y1 < y2, inside the frame (width, height)."""
    width, height = frame_size
    fix = f"send [x1, y1, x2, y2] in pixels of the {width}x{height} before frame, x1 < x2 and y1 < y2"
    def number(v: Any) -> bool:
        return not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)
    if not isinstance(box, (list, tuple)) or len(box) != 4 or not all(map(number, box)):
        raise LabelError(f"box = {box!r} must be four finite numbers", fix=fix)
    x1, y1, x2, y2 = (float(v) for v in box)
    if not (x1 < x2 and y1 < y2):
        raise LabelError(f"box {[x1, y1, x2, y2]} is empty or inverted", fix=fix)
    if x1 < 0 or y1 < 0 or x2 > width or y2 > height:
        raise LabelError(f"box {[x1, y1, x2, y2]} leaves the {width}x{height} frame", fix=fix)
    return x1, y1, x2, y2


def parse_box(text: str) -> list[float]:
    """"x1,y1,x2,y2" (the CLI's --box) as four numbers; LabelError otherwise (checked further by
    `check_box`)."""
    try:
        values = [float(v) for v in text.replace(" ", "").split(",")]
    except ValueError:
        values = []
    if len(values) != 4:
        raise LabelError(f"box {text!r} is not x1,y1,x2,y2", fix="e.g. --box 120,80,260,200 (frame pixels)")
    return values


def labels_path(directory: str | Path) -> Path:
    return Path(directory) / LABELS_FILE


def append_label(directory: str | Path, label: Label) -> Path:
    """Append `label` to DIR/labels.jsonl (one line, under an advisory lock, fsync'd)."""
    path = labels_path(directory)
    line = (json.dumps(label.to_dict(), separators=(",", ":")) + "\n").encode()
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        with _locked(fd):
            os.write(fd, line)
            os.fsync(fd)
    finally:
        os.close(fd)
    return path


def read_labels(directory: str | Path) -> dict[str, Label]:
    """The labels of DIR by look_id (the last line of a look wins); a line cut by a crash is skipped."""
    path = labels_path(directory)
    out: dict[str, Label] = {}
    if not path.is_file():
        return out
    for text in path.read_text(encoding="utf-8").splitlines():
        try:
            label = Label.from_dict(json.loads(text))
        except (ValueError, KeyError, TypeError):
            continue
        if label.verdict in VERDICTS:
            out[label.look_id] = label
    return out


@contextlib.contextmanager
def _locked(fd: int):
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    fcntl.flock(fd, fcntl.LOCK_EX)
    try:
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
