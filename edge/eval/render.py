"""A recording rendered from its MCAP files alone: every look's before frame with the annotations the
recording holds for it (`/camera/before/annotations`: the model's box as a line loop and the
instruction, foxglove.ImageAnnotations drawn as Foxglove draws them), its after frame, and a caption
(look id, action, executed or not, the decision's time, the label `labels.jsonl` beside the recording
gives it, if any: a corrected box drawn in green).

`python -m edge.eval.render REC… --out render.png` (or `scripts/render-recording`); needs the `record`
extra. Nothing here decides again: `eyevla-edge replay` does that.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

TILE = (320, 240)  # each frame's size on the sheet
CAPTION = 54
LABEL_GREEN = (60, 200, 60)  # BGR: a person's corrected box


def _bgr(color: dict[str, float] | None, default: tuple[int, int, int] = (255, 255, 255)) -> tuple[int, ...]:
    if not color:
        return default
    return tuple(round(255 * color.get(c, 0.0)) for c in ("b", "g", "r"))


def draw_annotations(img: np.ndarray, annotations: dict[str, Any] | None, scale: float) -> np.ndarray:
    """foxglove.ImageAnnotations (circles, points: 1 points / 2 line loop / 3 line strip / 4 line list,
    texts; coordinates in the frame's pixels) drawn on `img`, a copy of that frame scaled by `scale`."""
    if not annotations:
        return img
    for c in annotations.get("circles", []):
        centre = (round(c["position"]["x"] * scale), round(c["position"]["y"] * scale))
        cv2.circle(img, centre, max(1, round(c.get("diameter", 4) * scale / 2)), _bgr(c.get("outline_color")),
                   max(1, round(c.get("thickness", 1))), cv2.LINE_AA)
    for p in annotations.get("points", []):
        pts = np.array([[round(q["x"] * scale), round(q["y"] * scale)] for q in p.get("points", [])],
                       np.int32)
        if not len(pts):
            continue
        colour, width = _bgr(p.get("outline_color")), max(1, round(p.get("thickness", 1)))
        kind = p.get("type", 2)
        if kind == 1:
            for x, y in pts:
                cv2.circle(img, (int(x), int(y)), width, colour, -1)
        elif kind == 4:
            for a, b in zip(pts[::2], pts[1::2], strict=False):
                cv2.line(img, tuple(map(int, a)), tuple(map(int, b)), colour, width, cv2.LINE_AA)
        else:
            cv2.polylines(img, [pts], kind == 2, colour, width, cv2.LINE_AA)
    for t in annotations.get("texts", []):
        x, y = round(t["position"]["x"] * scale), round(t["position"]["y"] * scale)
        size = 0.4 * t.get("font_size", 12.0) / 12.0
        (w, h), base = cv2.getTextSize(t["text"], cv2.FONT_HERSHEY_SIMPLEX, size, 1)
        y = max(y, h + 2)  # a label scaled down with its frame stays inside it
        back = t.get("background_color")
        if back and back.get("a", 0) > 0:
            region = img[max(0, y - h - 2):y + base, max(0, x - 2):x + w + 2]
            region[:] = (region * (1 - back["a"]) + np.array(_bgr(back)) * back["a"]).astype(np.uint8)
        cv2.putText(img, t["text"], (x, y), cv2.FONT_HERSHEY_SIMPLEX, size, _bgr(t.get("text_color")), 1,
                    cv2.LINE_AA)
    return img


def _frame(data: Any) -> np.ndarray:
    tw, th = TILE
    if data is None:
        img = np.full((th, tw, 3), 128, np.uint8)
        cv2.putText(img, "no frame", (tw // 3, th // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1)
        return img
    return cv2.resize(data, (tw, th), interpolation=cv2.INTER_AREA)


def look_tile(look: Any, label: Any = None) -> np.ndarray:
    """One look: before (with its recorded annotations, and a corrected label's box) | after, a caption."""
    tw, th = TILE
    before = look.before_bgr()
    scale = tw / before.shape[1] if before is not None else 1.0
    left = draw_annotations(_frame(before), look.annotations, scale)
    if label is not None and label.box is not None and label.verdict == "corrected":
        x1, y1, x2, y2 = (round(v * scale) for v in label.box)
        cv2.rectangle(left, (x1, y1), (x2, y2), LABEL_GREEN, 2)
    d = look.data
    action = (d["decision"].get("action") or {})
    lines = [f"{look.look_id}  {'executed' if d.get('executed') else 'not executed'}"
             f"  decide {d.get('timings_ms', {}).get('decide', 0):.0f} ms"
             + (f"  label: {label.verdict}" if label is not None else ""),
             "action " + "  ".join(f"{k.split('_')[0]} {v:+.1f}" for k, v in action.items())
             + f"  box {[round(v) for v in look.bbox] if look.bbox else None}"]
    caption = np.full((CAPTION, 2 * tw + 4, 3), 255, np.uint8)
    for i, text in enumerate(lines):
        cv2.putText(caption, text, (6, 20 + 20 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1,
                    cv2.LINE_AA)
    row = np.hstack([left, np.full((th, 4, 3), 255, np.uint8), _frame(look.after_bgr())])
    return np.vstack([row, caption])


def render(paths: Sequence[str | Path]) -> tuple[np.ndarray, int]:
    """(the sheet, the number of looks): every look of the recordings `paths` (files or directories),
    one a row, in file order, under a header that says what is drawn."""
    from edge.daemon.labels import read_labels
    from edge.daemon.record_format import read_recording, recordings_in

    rows = []
    for path in recordings_in(paths):
        labels = read_labels(path.parent)
        rows += [look_tile(look, labels.get(look.look_id)) for look in read_recording(path).looks()]
    width = 2 * TILE[0] + 4
    header = np.full((28, width, 3), 255, np.uint8)
    cv2.putText(header, f"{len(rows)} look(s): before + recorded annotations (model box) | after; "
                "green: a corrected label", (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1,
                cv2.LINE_AA)
    gap = np.full((6, width, 3), 255, np.uint8)
    body = [part for r in rows for part in (r, gap)]
    return np.vstack([header, *body]), len(rows)


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m edge.eval.render REC… --out PNG`."""
    parser = argparse.ArgumentParser(prog="render-recording", description=__doc__.split("\n")[0])
    parser.add_argument("recordings", nargs="+", help=".mcap files or directories")
    parser.add_argument("--out", required=True, help="the PNG to write")
    args = parser.parse_args(argv)
    try:
        sheet, n = render(args.recordings)
    except OSError as exc:
        parser.error(str(exc))
    if n == 0:
        parser.error(f"no recorded look in {', '.join(args.recordings)}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(args.out, sheet):
        parser.error(f"could not write {args.out}")
    print(f"wrote {args.out}: {n} look(s), {sheet.shape[1]}x{sheet.shape[0]} px")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
