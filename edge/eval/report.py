"""The evaluation report: `report.json`, `report.md` and PNGs drawn with OpenCV (error histograms per
axis, a contact sheet of the worst episodes' before/after views with the boxes drawn)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from edge.eval.misses import markdown as misses_markdown
from edge.eval.misses import where_missed
from edge.eval.score import AXES, EpisodeResult, table

WORST = 8
_TILE = (320, 240)  # one view in the contact sheet, pixels
GREEN, RED, YELLOW = (60, 200, 60), (40, 40, 230), (0, 215, 255)
LEGEND = (("true box (before)", GREEN), ("model's box (before)", RED), ("true box (after)", YELLOW))
_LEGEND_H = 28  # the legend strip above the rows, pixels


def write_report(out_dir: str | Path, options: dict[str, Any], summary: dict[str, Any],
                 results: Sequence[EpisodeResult], extra: dict[str, Any] | None = None) -> list[Path]:
    """Write the report files into `out_dir` (created); returns their paths. `options["input_width"]`,
    where given, names the size rows of "where the misses are" in model-input pixels too."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    extra = {**(extra or {}), "misses": where_missed(results)}
    data = {"options": options, "summary": summary, **extra,
            "episodes": [r.to_dict() for r in results]}
    paths = [out / "report.json", out / "report.md"]
    paths[0].write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")
    for name, key in AXES:
        path = out / f"hist_{name}.png"
        unit = "units" if name == "zoom" else "degrees"
        _write_png(path, histogram([r.abs_error[key] for r in results], f"|{name} error| ({unit})"))
        paths.append(path)
    worst = worst_episodes(results)
    sheet = out / "worst.png"
    _write_png(sheet, contact_sheet(worst))
    paths.append(sheet)
    paths[1].write_text(_markdown(options, summary, worst, extra), encoding="utf-8")
    return paths


def worst_episodes(results: Sequence[EpisodeResult], n: int = WORST) -> list[EpisodeResult]:
    """Not completed first, then by pan + tilt error."""
    def badness(r: EpisodeResult) -> tuple[bool, float]:
        return (r.completed, -(r.abs_error["pan_deg"] + r.abs_error["tilt_deg"]))
    return sorted(results, key=badness)[:n]


def histogram(values: Sequence[float], title: str, bins: int = 20,
              size: tuple[int, int] = (480, 240)) -> np.ndarray:
    """A bar chart of `values` (BGR image)."""
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    top = max(max(values, default=0.0), 1e-6)
    counts, edges = np.histogram(values, bins=bins, range=(0.0, top))
    peak = max(int(counts.max()), 1)
    left, bottom, plot_h = 10, h - 30, h - 60
    bar_w = (w - 2 * left) / bins
    for i, c in enumerate(counts):
        x1 = int(left + i * bar_w)
        y1 = int(bottom - plot_h * c / peak)
        cv2.rectangle(img, (x1, y1), (int(x1 + bar_w) - 2, bottom), (180, 120, 40), -1)
    cv2.putText(img, title, (left, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"0 .. {edges[-1]:.3g}   n={len(values)}  peak={peak}", (left, h - 10),
                cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def contact_sheet(results: Sequence[EpisodeResult]) -> np.ndarray:
    """Before (true box green, model box red) and after (true box yellow) views, one row an episode,
    under a legend strip naming the colours."""
    tw, th = _TILE
    rows = []
    for r in results:
        cam = r.episode.open_camera()
        before = _boxed(cam.render(r.episode.start_pose), [(r.episode.truth_box, GREEN), (r.box, RED)])
        end = r.poses[-1]
        after = _boxed(cam.render(end), [(cam.targets(end)[r.episode.label], YELLOW)])
        row = np.hstack([cv2.resize(before, (tw, th)), cv2.resize(after, (tw, th))])
        text = f"#{r.episode.index} {r.episode.label} {'MET' if r.completed else 'not met'}"
        cv2.putText(row, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 2, cv2.LINE_AA)
        rows.append(row)
    body = np.vstack(rows) if rows else np.full((th, 2 * tw, 3), 255, np.uint8)
    return np.vstack([legend_strip(body.shape[1]), body])


def legend_strip(width: int) -> np.ndarray:
    """A white strip naming the contact sheet's box colours (left view: before, right view: after)."""
    strip = np.full((_LEGEND_H, width, 3), 255, np.uint8)
    x = 8
    for text, colour in LEGEND:
        cv2.rectangle(strip, (x, 8), (x + 16, 20), colour, 2)
        cv2.putText(strip, text, (x + 22, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
        x += 30 + cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.42, 1)[0][0]
    return strip


def _boxed(img: np.ndarray, boxes: Sequence[tuple[Any, tuple[int, int, int]]]) -> np.ndarray:
    img = img.copy()
    for box, colour in boxes:
        if box is not None:
            x1, y1, x2, y2 = (round(v) for v in box)
            cv2.rectangle(img, (x1, y1), (x2, y2), colour, 2)
    return img


def _write_png(path: Path, img: np.ndarray) -> None:
    if not cv2.imwrite(str(path), img):
        raise OSError(f"could not write {path}")


def _markdown(options: dict[str, Any], summary: dict[str, Any], worst: Sequence[EpisodeResult],
              extra: dict[str, Any]) -> str:
    lines = ["# eyevla-edge eval", "", "```", table([(options["action_source"], summary)],
                                                     options.get("max_looks", 1)), "```", "",
             "Options: " + ", ".join(f"`{k}={v}`" for k, v in options.items()), ""]
    if "compare" in extra:
        c = extra["compare"]["agreement"]
        lines += [f"Agreement with `{extra['compare']['bundle']}`: same box (within {c['box_px']:g} px) "
                  f"{c['same_box']:.1%}, same action tokens {c['same_tokens']:.1%}, same verdict "
                  f"{c['same_verdict']:.1%}", ""]
    lines += ["| stage | p50 ms | p95 ms |", "|---|---|---|"]
    lines += [f"| {k} | {v['p50']} | {v['p95']} |" for k, v in summary["latency_ms"].items()]
    lines += ["", *misses_markdown(extra["misses"], options.get("input_width"))]
    lines += ["## Worst episodes (worst.png)", "",
              "| # | instruction | IoU | pan error ° | tilt error ° | met |", "|---|---|---|---|---|---|"]
    lines += [f"| {r.episode.index} | {r.episode.instruction} | {r.iou:.2f} | {r.abs_error['pan_deg']:.2f} | "
              f"{r.abs_error['tilt_deg']:.2f} | {'yes' if r.completed else 'no'} |" for r in worst]
    lines += ["", "Histograms: hist_pan.png, hist_tilt.png, hist_zoom.png.", ""]
    return "\n".join(lines)
