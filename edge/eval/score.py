"""Scoring: per episode and in total, shaped like the paper's table (EYEVLA.md, "Metrics").

- grounding: IoU of the model's box with the true box (clipped to the start frame: the part the model
  can see); the share with IoU > 0.5;
- action error: |pan|, |tilt| (degrees), |zoom| (units) of the EXECUTED first action (the firmware's
  pose after the first look minus its pose before) against the truth action — the paper's MAE columns;
- completion: EYEVLA.md's criterion on the target's TRUE box in the after view: CR@1 after the first
  look, CR@K after the last (the scorer may use truth; the runtime never does);
- parse rate, decoder calls, looks per episode, latency p50/p95 per stage.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from edge.geometry import BBox
from edge.sim.episodes import Episode

AXES = (("pan", "pan_deg"), ("tilt", "tilt_deg"), ("zoom", "zoom_units"))
DECISION_STAGES = ("preprocess_ms", "vision_ms", "prefill_ms", "decode_ms", "total_ms")
LOOK_STAGES = ("frame", "decide", "move", "after_frame", "total")
IOU_HIT = 0.5


@dataclass
class EpisodeResult:
    """One episode's outcome and scores (`to_dict` for the report)."""

    episode: Episode
    error: str | None
    box: BBox | None  # the model's box in the start frame (first look)
    tokens: tuple[int, ...]
    action: dict[str, float]  # the executed first action (firmware poses)
    abs_error: dict[str, float]  # |executed - truth| per axis
    iou: float
    completed_first: bool
    completed: bool  # after the last look
    looks: int
    decoder_calls: int
    poses: list[tuple[float, float, float]]  # start, then after each look that moved
    decision_ms: list[dict[str, float]] = field(default_factory=list)
    look_ms: list[dict[str, float]] = field(default_factory=list)
    wall_ms: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return {"episode": self.episode.to_dict(), "error": self.error,
                "box": None if self.box is None else [round(v, 2) for v in self.box],
                "tokens": list(self.tokens), "action": self.action, "abs_error": self.abs_error,
                "iou": round(self.iou, 4), "completed_first": self.completed_first,
                "completed": self.completed,
                "looks": self.looks, "decoder_calls": self.decoder_calls,
                "poses": [list(p) for p in self.poses], "decision_ms": self.decision_ms,
                "look_ms": self.look_ms, "wall_ms": round(self.wall_ms, 3)}


def iou(a: Sequence[float], b: Sequence[float]) -> float:
    """Intersection over union of two (x1, y1, x2, y2) boxes; 0 when either is empty."""
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def clip_box(box: BBox, width: int, height: int) -> BBox:
    """`box` clipped to a width x height frame."""
    x1, y1, x2, y2 = box
    return (min(max(x1, 0.0), width), min(max(y1, 0.0), height), min(max(x2, 0.0), width),
            min(max(y2, 0.0), height))


def _pose(d: dict[str, float]) -> tuple[float, float, float]:
    return (d["pan_deg"], d["tilt_deg"], d["zoom_units"])


def _met(camera: Any, label: str, pose: Any = None) -> bool:
    try:
        return camera.score(label, pose=pose).ok
    except ValueError:  # behind the camera
        return False


def score_episode(episode: Episode, answer: dict[str, Any] | None, camera: Any, *, error: str | None = None,
                  wall_ms: float = 0.0) -> EpisodeResult:
    """Score one look answer (None: the look failed; the mount stayed at the start pose)."""
    truth = episode.truth_action.as_dict()
    cm = episode.camera
    truth_seen = clip_box(episode.truth_box, cm.width_px, cm.height_px)
    if answer is None:
        zero = {k: 0.0 for _, k in AXES}
        return EpisodeResult(episode, error, None, (), zero, {k: abs(truth[k]) for _, k in AXES}, 0.0,
                             False, False, 0, 0, [episode.start_pose], wall_ms=wall_ms)
    looks = answer.get("looks", [answer])
    first = looks[0]
    start = _pose(first["start_pose"])
    end1 = _pose(first["final_pose"])
    action = {k: round(e - s, 6) for (_, k), s, e in zip(AXES, start, end1, strict=True)}
    decision = first["decision"]
    box = tuple(decision["bbox"])
    poses = [start] + [_pose(look["final_pose"]) for look in looks if look["executed"]]
    # The last view is scored where the optics physically point now; an earlier one at its pose.
    completed = _met(camera, episode.label)
    completed_first = completed if len(looks) == 1 else _met(camera, episode.label, end1)
    return EpisodeResult(
        episode, error, box, tuple(decision.get("tokens", ())), action,
        {k: round(abs(action[k] - truth[k]), 6) for _, k in AXES}, iou(box, truth_seen),
        completed_first, completed, len(looks),
        sum(look["decision"].get("decoder_calls", 0) for look in looks), poses,
        [look["decision"].get("timings", {}) for look in looks], [look["timings_ms"] for look in looks],
        wall_ms)


# ---------------------------------------------------------------------------------- the totals
def _pct(values: Sequence[float], q: float) -> float | None:
    return round(float(np.percentile(values, q)), 3) if len(values) else None


def summarise(results: Sequence[EpisodeResult], *, model_decoded: bool = True) -> dict[str, Any]:
    """The run's totals: MAE per axis, CR@1 and CR@K, IoU, parse rate, decoder calls, latency."""
    n = len(results)
    mae = {name: round(sum(r.abs_error[k] for r in results) / n, 4) for name, k in AXES}
    ious = [r.iou for r in results if r.box is not None]
    latency: dict[str, dict[str, float | None]] = {}
    for stage in LOOK_STAGES:
        vals = [t[stage] for r in results for t in r.look_ms if stage in t]
        latency[f"look.{stage}"] = {"p50": _pct(vals, 50), "p95": _pct(vals, 95)}
    for stage in DECISION_STAGES:
        vals = [t[stage] for r in results for t in r.decision_ms if stage in t]
        latency[f"decision.{stage}"] = {"p50": _pct(vals, 50), "p95": _pct(vals, 95)}
    decided = [r for r in results if r.error is None]
    return {
        "episodes": n,
        "mae": mae,
        "cr_first": round(sum(r.completed_first for r in results) / n, 4),
        "cr": round(sum(r.completed for r in results) / n, 4),
        "iou_mean": round(sum(ious) / len(ious), 4) if ious else 0.0,
        "iou_hit": round(sum(v > IOU_HIT for v in ious) / n, 4),
        # Under the output grammar every decoded answer parses: the grammar allows nothing else.
        "parse_rate": round(len(decided) / n, 4) if model_decoded else None,
        "failed": n - len(decided),
        "decoder_calls_mean": round(sum(r.decoder_calls for r in results) / n, 3),
        "looks_mean": round(sum(r.looks for r in results) / n, 3),
        "visible_wholly": round(sum(r.episode.wholly_visible for r in results) / n, 4),
        "latency_ms": latency,
        "episode_wall_ms_mean": round(sum(r.wall_ms for r in results) / n, 3),
    }


def table(rows: Sequence[tuple[str, dict[str, Any]]], max_looks: int = 1) -> str:
    """The paper-shaped table: one row per (name, summary)."""
    head = ["source", "episodes", "pan MAE °", "tilt MAE °", "zoom MAE", "CR", "IoU>0.5", "p50 ms"]
    if max_looks > 1:
        head[5:6] = ["CR@1", f"CR@{max_looks}", "looks"]
    lines = []
    for name, s in rows:
        p50 = s["latency_ms"]["look.total"]["p50"]
        cells = [name, str(s["episodes"]), f"{s['mae']['pan']:.2f}", f"{s['mae']['tilt']:.2f}",
                 f"{s['mae']['zoom']:.1f}", f"{s['cr_first']:.1%}", f"{s['iou_hit']:.1%}",
                 "-" if p50 is None else f"{p50:.0f}"]
        if max_looks > 1:
            cells[5:6] = [f"{s['cr_first']:.1%}", f"{s['cr']:.1%}", f"{s['looks_mean']:.2f}"]
        lines.append(cells)
    widths = [max(len(r[i]) for r in [head, *lines]) for i in range(len(head))]
    fmt = "  ".join(f"{{:<{w}}}" if i == 0 else f"{{:>{w}}}" for i, w in enumerate(widths))
    return "\n".join(fmt.format(*r) for r in [head, *lines])


def agreement(a: Sequence[EpisodeResult], b: Sequence[EpisodeResult], box_px: float = 2.0) -> dict[str, Any]:
    """How far two runs on the same episodes agree: same box within `box_px`, same action tokens,
    same completion verdict (shares of episodes)."""
    if [r.episode.index for r in a] != [r.episode.index for r in b]:
        raise ValueError("agreement needs two runs over the same episodes")
    n = len(a)

    def same_box(x: EpisodeResult, y: EpisodeResult) -> bool:
        return x.box is not None and y.box is not None and \
            max(abs(p - q) for p, q in zip(x.box, y.box, strict=True)) <= box_px

    return {"episodes": n, "box_px": box_px,
            "same_box": round(sum(same_box(x, y) for x, y in zip(a, b, strict=True)) / n, 4),
            "same_tokens": round(sum(x.tokens == y.tokens for x, y in zip(a, b, strict=True)) / n, 4),
            "same_verdict": round(sum(x.completed == y.completed for x, y in zip(a, b, strict=True)) / n, 4)}


def finite_or_none(value: float) -> float | None:
    return value if math.isfinite(value) else None
