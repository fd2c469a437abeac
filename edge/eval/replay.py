"""`eyevla-edge replay`: recorded looks re-run through a bundle, compared with what was decided then.

Each look of a recording (`run --record`) is decided again from its before frame (stored lossless),
its instruction, the live limits, action source, camera model and start pose it was decided under,
with no mount. Without `compare`, the new decisions are compared with the recorded ones; with it, the
second bundle's decisions are compared with the first's (the check before rolling a new bundle out:
`replay REC --bundle current --compare candidate`). Per look: box IoU, whether the action (pan,
tilt, zoom) and the whole output (tokens) are the same, and whether both parsed under the grammar;
summed: the share of looks that agree on each. The report: `replay.json`, `replay.md` and
`disagreements.png`, a contact sheet of the looks that disagree most (before frame, the reference
box green, the new box red).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from edge.daemon.record_format import RecordedLook, limits_from_json, read_recording, recordings_in
from edge.eval.report import GREEN, RED, _write_png
from edge.eval.score import iou
from edge.geometry import CameraModel

AXES = ("pan_deg", "tilt_deg", "zoom_units")
ACTION_TOLERANCE = 1e-6  # actions are decoded from tokens: equal or not
WORST = 8
_TILE = (320, 240)
_CAPTION = 58  # pixels of text under each tile


@dataclass
class Outcome:
    """One decision as replay compares it: the box (frame pixels), the action, the tokens, or the
    error that stopped it (`parsed` False)."""

    bbox: list[float] | None
    action: dict[str, float] | None
    tokens: list[int] | None
    error: str | None = None

    @property
    def parsed(self) -> bool:
        return self.error is None and self.bbox is not None

    @classmethod
    def of(cls, decision: dict[str, Any]) -> Outcome:
        """From a decision as JSON (`Decision.to_dict`, as recorded): the action is the one executed
        (from the look's action source: the model's tokens, or the geometry of the model's box)."""
        return cls(decision.get("bbox"), decision.get("action"), decision.get("tokens"))


@dataclass
class LookDiff:
    """One look: the reference outcome (recorded, or the first bundle's) against the new one."""

    look_id: str
    instruction: str
    reference: Outcome
    new: Outcome
    recording: str
    frame: bytes | None = field(default=None, repr=False)  # the before frame (PNG), for the sheet
    recorded_bundle: dict[str, Any] = field(default_factory=dict)  # edge.daemon.record.bundle_identity
    iou: float = 0.0
    action_delta: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        both = self.reference.parsed and self.new.parsed
        self.iou = iou(self.reference.bbox, self.new.bbox) if both else 0.0
        if both and self.reference.action and self.new.action:
            new, ref = self.new.action, self.reference.action
            self.action_delta = {a: float(new.get(a, 0.0)) - float(ref.get(a, 0.0)) for a in AXES}

    @property
    def same_parse(self) -> bool:
        return self.reference.parsed == self.new.parsed

    @property
    def same_action(self) -> bool:
        return bool(self.action_delta) and all(abs(v) <= ACTION_TOLERANCE for v in self.action_delta.values())

    @property
    def same_tokens(self) -> bool:
        return self.reference.tokens is not None and self.reference.tokens == self.new.tokens

    @property
    def badness(self) -> float:
        """Larger = more different: a parse that differs, then 1 - IoU, then the action's size."""
        if not self.same_parse:
            return 10.0
        act = sum(abs(v) / (100.0 if a == "zoom_units" else 10.0) for a, v in self.action_delta.items())
        return (1.0 - self.iou) + min(act, 1.0) + (0.0 if self.same_tokens else 0.01)

    def to_dict(self) -> dict[str, Any]:
        def out(o: Outcome) -> dict[str, Any]:
            return {"bbox": o.bbox, "action": o.action, "parsed": o.parsed, "error": o.error}
        return {"look_id": self.look_id, "instruction": self.instruction, "recording": self.recording,
                "iou": round(self.iou, 4), "same_action": self.same_action, "same_tokens": self.same_tokens,
                "same_parse": self.same_parse, "action_delta": self.action_delta,
                "reference": out(self.reference), "new": out(self.new)}


def decide_again(runtime: Any, look: RecordedLook) -> Outcome:
    """The look decided by `runtime` under the conditions it was recorded with."""
    d = look.data
    frame = look.before_bgr()
    if frame is None:
        return Outcome(None, None, None, "the recording has no before frame for this look")
    decision = d["decision"]
    source = decision.get("action_source", "model")
    camera = CameraModel.from_dict(d["camera_model"]) if d.get("camera_model") else None
    if camera is None and source != "model":
        source = "model"
    start = d["start_pose"]
    try:
        got = runtime.decide(frame, d["instruction"], limits=limits_from_json(d.get("limits")),
                             action_source=source, camera=camera,
                             pose=(start["pan_deg"], start["tilt_deg"], start["zoom_units"]))
    except ValueError as exc:  # the grammar refused or the input cannot be used
        return Outcome(None, None, None, f"{type(exc).__name__}: {exc}")
    return Outcome.of(got.to_dict())


def replay(paths: Sequence[str | Path], runtime: Any, compare: Any = None,
           progress: Callable[[LookDiff], None] | None = None,
           notes: list[str] | None = None) -> list[LookDiff]:
    """Every look of the recordings `paths` (files or directories) through `runtime` (and `compare`).
    A recording that ends early (a crash) gives its complete looks, and a line in `notes`."""
    diffs = []
    for path in recordings_in(paths):
        rec = read_recording(path)
        if rec.truncated and notes is not None:
            notes.append(f"{path} ends early (its writer did not close it): its complete looks are used")
        for look in rec.looks():
            first = decide_again(runtime, look)
            reference, new = (Outcome.of(look.data["decision"]), first) if compare is None else (
                first, decide_again(compare, look))
            diff = LookDiff(look.look_id, look.instruction, reference, new, str(path), look.before,
                            dict(look.data.get("bundle") or {}))
            diffs.append(diff)
            if progress is not None:
                progress(diff)
    return diffs


def bundle_notes(diffs: Sequence[LookDiff], runtimes: dict[str, Any]) -> list[str]:
    """Which bundle(s) recorded the looks (by their manifest's sha256) and whether each of `runtimes`
    (name -> Runtime) is one of them, byte for byte."""
    from edge.daemon.record import bundle_identity

    recorded: dict[str, tuple[str, int]] = {}
    for d in diffs:
        key = d.recorded_bundle.get("sha256", "unknown")
        where, n = recorded.get(key, (d.recorded_bundle.get("path", "?"), 0))
        recorded[key] = (where, n + 1)
    notes = [f"recorded with {where} (manifest sha256 {sha[:12]}): {n} look(s)"
             for sha, (where, n) in recorded.items()]
    for name, runtime in runtimes.items():
        sha = bundle_identity(runtime).get("sha256")
        same = "the bundle that recorded them" if sha in recorded else "not the bundle that recorded them"
        notes.append(f"{name}: manifest sha256 {str(sha)[:12]}, {same}")
    return notes


def summarise(diffs: Sequence[LookDiff]) -> dict[str, Any]:
    n = len(diffs)
    ious = [d.iou for d in diffs if d.reference.parsed and d.new.parsed]

    def share(flag: Callable[[LookDiff], bool]) -> float | None:
        return None if not n else round(sum(map(flag, diffs)) / n, 4)
    deltas = {a: [abs(d.action_delta[a]) for d in diffs if d.action_delta] for a in AXES}
    return {"looks": n, "same_tokens": share(lambda d: d.same_tokens),
            "same_action": share(lambda d: d.same_action), "same_parse": share(lambda d: d.same_parse),
            "box_iou_mean": round(float(np.mean(ious)), 4) if ious else None,
            "box_iou_min": round(float(np.min(ious)), 4) if ious else None,
            "box_iou_below_0.5": sum(v < 0.5 for v in ious),
            "action_abs_delta_mean": {a: round(float(np.mean(v)), 4) if v else None
                                      for a, v in deltas.items()},
            "new_parse_failures": sum(not d.new.parsed for d in diffs),
            "reference_parse_failures": sum(not d.reference.parsed for d in diffs)}


def contact_sheet(diffs: Sequence[LookDiff], n: int = WORST) -> np.ndarray:
    """The `n` looks that disagree most, two a row: the before frame with the reference box (green,
    wide, drawn first) and the new box (red, narrow, on top: a box both agree on shows as red inside
    green), and a caption strip below it (instruction, IoU, action delta)."""
    tw, th = _TILE
    tiles = []
    for d in sorted(diffs, key=lambda d: -d.badness)[:n]:
        img = cv2.imdecode(np.frombuffer(d.frame, np.uint8), cv2.IMREAD_COLOR) if d.frame else None
        if img is None:
            img = np.full((th, tw, 3), 128, np.uint8)
        scale = (tw / img.shape[1], th / img.shape[0])
        tile = cv2.resize(img, (tw, th), interpolation=cv2.INTER_AREA)
        for box, colour, width in ((d.reference.bbox, GREEN, 5), (d.new.bbox, RED, 2)):
            if box is not None:
                x1, y1, x2, y2 = (round(v) for v in _scaled(box, scale))
                cv2.rectangle(tile, (x1, y1), (x2, y2), colour, width)
        lines = [f"{d.look_id[-14:]}: {d.instruction[:34]}",
                 f"IoU {d.iou:.2f}  action {'same' if d.same_action else 'differs'}  tokens "
                 f"{'same' if d.same_tokens else 'differ'}" + ("" if d.same_parse else "  PARSE DIFFERS")]
        if d.action_delta:
            lines.append("new - ref: " + "  ".join(f"{a.split('_')[0]} {v:+.1f}"
                                                   for a, v in d.action_delta.items()))
        caption = np.full((_CAPTION, tw, 3), 255, np.uint8)
        for i, text in enumerate(lines):
            cv2.putText(caption, text, (6, 16 + 17 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1,
                        cv2.LINE_AA)
        tiles.append(np.vstack([tile, caption]))
    blank = np.full((th + _CAPTION, tw, 3), 255, np.uint8)
    if not tiles:
        tiles = [blank]
    if len(tiles) % 2:
        tiles.append(blank)
    body = np.vstack([np.hstack([tiles[i], np.full((th + _CAPTION, 4, 3), 255, np.uint8), tiles[i + 1]])
                      for i in range(0, len(tiles), 2)])
    legend = np.full((28, body.shape[1], 3), 255, np.uint8)
    cv2.rectangle(legend, (8, 8), (24, 20), GREEN, 3)
    cv2.putText(legend, "reference box", (30, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.rectangle(legend, (150, 8), (166, 20), RED, 2)
    cv2.putText(legend, "new box", (172, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    return np.vstack([legend, body])


def _scaled(box: Any, scale: tuple[float, float]) -> Any:
    sx, sy = scale
    return None if box is None else (box[0] * sx, box[1] * sy, box[2] * sx, box[3] * sy)


def write_report(out_dir: str | Path, options: dict[str, Any], diffs: Sequence[LookDiff]) -> list[Path]:
    """replay.json (summary + every look), replay.md and disagreements.png in `out_dir`."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarise(diffs)
    paths = [out / "replay.json", out / "replay.md", out / "disagreements.png"]
    data = {"options": options, "summary": summary, "looks": [d.to_dict() for d in diffs]}
    paths[0].write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")
    paths[1].write_text(markdown(options, summary, diffs), encoding="utf-8")
    _write_png(paths[2], contact_sheet(diffs))
    return paths


def summary_lines(summary: dict[str, Any]) -> list[str]:
    def pct(v: float | None) -> str:
        return "n/a" if v is None else f"{100 * v:.1f} %"
    iou_mean = summary["box_iou_mean"]
    deltas = summary["action_abs_delta_mean"]
    return [f"looks            {summary['looks']}",
            f"same output      {pct(summary['same_tokens'])} (every token)",
            f"same action      {pct(summary['same_action'])}",
            f"same parse       {pct(summary['same_parse'])} (new failures {summary['new_parse_failures']})",
            f"box IoU          mean {'n/a' if iou_mean is None else f'{iou_mean:.3f}'}, min "
            f"{summary['box_iou_min']}, {summary['box_iou_below_0.5']} below 0.5",
            "mean |delta|     " + ", ".join(f"{a} {'n/a' if v is None else f'{v:.2f}'}"
                                            for a, v in deltas.items())]


def markdown(options: dict[str, Any], summary: dict[str, Any], diffs: Sequence[LookDiff]) -> str:
    lines = ["# Replay", "", f"reference: {options.get('reference')}  ", f"new: {options.get('new')}  ",
             f"recordings: {', '.join(options.get('recordings', []))}", "",
             *(f"- {n}" for n in options.get("notes", [])), "", "```", *summary_lines(summary),
             "```", "", "| look | instruction | IoU | action | tokens | parse |", "|---|---|---|---|---|---|"]
    for d in sorted(diffs, key=lambda d: -d.badness):
        lines.append(f"| {d.look_id} | {d.instruction} | {d.iou:.3f} | "
                     f"{'same' if d.same_action else 'differs'} | {'same' if d.same_tokens else 'differ'} | "
                     f"{'same' if d.same_parse else 'differs'} |")
    lines += ["", "![the largest disagreements](disagreements.png)", ""]
    return "\n".join(lines)

