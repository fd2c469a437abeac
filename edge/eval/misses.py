"""Where the misses are: an eval's first looks split by failure mode and by the target's size.

A first look fails in one of three ways, each calling for a different lever: the box is on the wrong
object (IoU 0, or no box), on the right object but imprecise (0 < IoU < 0.5), or good with a wrong
action (IoU >= 0.5 but not completed). The size table says how completion depends on how large the
target is in the frame: its side (the square root of its area) as a share of the frame's width, so
the same row reads in model-input pixels for any input size (share x the input's width).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from edge.eval.score import EpisodeResult

#: Upper edges of the size rows, as the target's side over the frame's width (the last row is open).
SIZE_EDGES = (0.05, 0.075, 0.10, 0.15)
MODES = ("completed", "wrong_object", "imprecise", "good_box_missed")


def failure_mode(result: EpisodeResult) -> str:
    """One of MODES for `result`'s first look."""
    if result.completed_first:
        return "completed"
    if result.box is None or result.iou <= 0.0:
        return "wrong_object"
    return "imprecise" if result.iou < 0.5 else "good_box_missed"


def target_side_share(result: EpisodeResult) -> float:
    """The target's side (sqrt of its box's area in the start frame) over the frame's width."""
    x1, y1, x2, y2 = result.episode.truth_box
    return math.sqrt(max(0.0, x2 - x1) * max(0.0, y2 - y1)) / result.episode.camera.width_px


def where_missed(results: Sequence[EpisodeResult]) -> dict[str, Any]:
    """`modes`: first looks per failure mode; `by_size`: per size row, the episodes, first-look CR,
    IoU > 0.5 and the final CR (after every look)."""
    modes = dict.fromkeys(MODES, 0)
    for r in results:
        modes[failure_mode(r)] += 1
    rows = []
    lows = (0.0, *SIZE_EDGES)
    highs = (*SIZE_EDGES, None)
    sides = [(target_side_share(r), r) for r in results]  # computed once, used by every row
    for low, high in zip(lows, highs, strict=True):
        sub = [r for side, r in sides if low <= side and (high is None or side < high)]
        n = len(sub)
        rows.append({"side_share_from": low, "side_share_to": high, "episodes": n,
                     "cr_first": _share(sum(r.completed_first for r in sub), n),
                     "iou50": _share(sum(r.iou > 0.5 for r in sub), n),
                     "cr": _share(sum(r.completed for r in sub), n)})
    return {"episodes": len(results), "modes": modes, "by_size": rows}


def markdown(missed: dict[str, Any], input_width: int | None = None) -> list[str]:
    """report.md's section for `where_missed`'s figures; `input_width`: also name each size row in
    the model input's pixels."""
    n = max(missed["episodes"], 1)
    m = missed["modes"]
    lines = ["## Where the misses are (first looks)", "",
             f"completed {m['completed']}, wrong object (IoU 0) {m['wrong_object']}, imprecise "
             f"(0 < IoU < 0.5) {m['imprecise']}, good box but not completed {m['good_box_missed']} "
             f"(of {missed['episodes']}; {1 - m['completed'] / n:.1%} missed)", ""]
    px = f" | side at a {input_width}-px input" if input_width else ""
    lines += [f"| target side / frame width{px} | episodes | CR@1 | IoU > 0.5 | CR (all looks) |",
              "|---|" + ("---|" if input_width else "") + "---|---|---|---|"]
    for row in missed["by_size"]:
        lo, hi = row["side_share_from"], row["side_share_to"]
        span = f"{lo:.1%} – {hi:.1%}" if hi is not None else f"≥ {lo:.1%}"
        cell = ""
        if input_width:
            cell = (f" | {lo * input_width:.0f} – {hi * input_width:.0f} px" if hi is not None
                    else f" | ≥ {lo * input_width:.0f} px")
        lines.append(f"| {span}{cell} | {row['episodes']} | {_pct(row['cr_first'])} | "
                     f"{_pct(row['iou50'])} | {_pct(row['cr'])} |")
    return [*lines, ""]


def _share(k: int, n: int) -> float | None:
    return round(k / n, 4) if n else None


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{value:.0%}"
