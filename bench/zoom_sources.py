"""Where an eval's zoom error comes from: the box's size, or zoom tokens that do not follow the box.

    PYTHONPATH=. .venv/bin/python bench/zoom_sources.py REPORT.json

Reads the per-episode records of `eyevla-edge eval --json --report DIR` (DIR/report.json: each first
look's box, its executed action, the episode's truth box, camera and start pose). For every look with a
box it computes the *own-box zoom*: the zoom `edge.geometry.bbox_to_action` (the rule the episodes'
truth action comes from) gives for the model's OWN box. Then:
- |written - truth| against |own-box - truth|: if the own-box zoom is as wrong as the written one, the
  box's size is off (a size signal on the box is the lever); |written - own-box| large with the own-box
  zoom right: the zoom tokens do not follow the box (a weight on the zoom tokens is);
- `flipped`: looks whose box has the other side as its longer one than the truth's; the rule takes the
  longer side's share of its frame side (w/W if w >= h, else h/H), so in a 4:3 frame a near-square box
  jumps by 4/3 in magnification when its aspect crosses 1;
- counterfactual completions of the same looks: the executed pan/tilt with the truth zoom, with the
  own-box zoom, and the truth pan/tilt with the executed zoom (the completion criterion applied to the
  truth box moved by the action in the episode's own camera; it reproduces the eval's verdicts);
- the relative size error log(w / w_truth), log(h / h_truth) of good boxes (IoU >= 0.5) per target size.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import statistics

from edge.actions import Action
from edge.eval.misses import SIZE_EDGES as MISSES_EDGES
from edge.geometry import CameraModel, bbox_to_action, completion, predict_bbox

SIZE_EDGES = (0.0, *MISSES_EDGES, math.inf)  # target side / frame width: eval --report's rows


def _row(e: dict) -> dict | None:
    ep = e["episode"]
    if e["box"] is None:
        return None
    cam, pose = CameraModel.from_dict(ep["camera"]), ep["start_pose"]
    start, end = e["poses"][0], e["poses"][1]
    done = Action(*(b - a for a, b in zip(start, end, strict=True)))
    truth, own = ep["truth_action"], bbox_to_action(e["box"], cam, pose)

    def completes(action: Action) -> bool:
        try:
            moved = predict_bbox(ep["truth_box"], action, cam, pose)
            return completion(moved, cam.width_px, cam.height_px).ok
        except ValueError:  # behind the camera
            return False

    (tx1, ty1, tx2, ty2), (x1, y1, x2, y2) = ep["truth_box"], e["box"]
    return {"good": e["iou"] >= 0.5, "done": e["completed_first"], "simulated": completes(done),
            "written": done.zoom_units - truth["zoom_units"], "own": own.zoom_units - truth["zoom_units"],
            "follow": done.zoom_units - own.zoom_units,
            "flipped": (tx2 - tx1 >= ty2 - ty1) != (x2 - x1 >= y2 - y1),
            "log_w": math.log((x2 - x1) / (tx2 - tx1)), "log_h": math.log((y2 - y1) / (ty2 - ty1)),
            "side": math.sqrt((tx2 - tx1) * (ty2 - ty1)) / cam.width_px,
            "with truth zoom": completes(Action(done.pan_deg, done.tilt_deg, truth["zoom_units"])),
            "with own-box zoom": completes(Action(done.pan_deg, done.tilt_deg, round(own.zoom_units))),
            "with truth pan/tilt": completes(Action(truth["pan_deg"], truth["tilt_deg"], done.zoom_units))}


def _med(values: list[float]) -> str:
    return f"{statistics.median(values):6.1f}" if values else "     -"


def _q(values: list[float], p: float) -> float:
    return sorted(values)[round(p * (len(values) - 1))]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("report", help="an eval's report.json (eyevla-edge eval --json --report DIR)")
    with open(parser.parse_args().report, encoding="utf-8") as f:
        rows = [r for r in map(_row, json.load(f)["episodes"]) if r is not None]
    agree = sum(r["simulated"] == r["done"] for r in rows)
    print(f"{len(rows)} first looks with a box; the simulated verdict matches the eval's on {agree}")
    groups = {"all looks with a box": rows, "IoU >= 0.5": [r for r in rows if r["good"]],
              "IoU >= 0.5, completed": [r for r in rows if r["good"] and r["done"]],
              "IoU >= 0.5, not completed": [r for r in rows if r["good"] and not r["done"]],
              "  of all: box's longer side flipped": [r for r in rows if r["flipped"]],
              "  of all: not flipped": [r for r in rows if not r["flipped"]]}
    print(f"{'median zoom units':38s}    n  |written-truth|  |own-box-truth|  |written-own-box|  "
          f"written-truth  written-own-box  mean |written-truth|, |own-box-truth|")
    for name, sub in groups.items():
        print(f"{name:38s} {len(sub):4d}  {_med([abs(r['written']) for r in sub]):>15s}  "
              f"{_med([abs(r['own']) for r in sub]):>15s}  {_med([abs(r['follow']) for r in sub]):>17s}  "
              f"{_med([r['written'] for r in sub]):>13s}  {_med([r['follow'] for r in sub]):>15s}  "
              f"{statistics.mean(abs(r['written']) for r in sub):6.1f}, "
              f"{statistics.mean(abs(r['own']) for r in sub):6.1f}")
    for name in ("IoU >= 0.5", "IoU >= 0.5, not completed"):
        sub = groups[name]
        print(f"{name}: completed {sum(r['done'] for r in sub)} of {len(sub)}; with the executed "
              f"pan/tilt and the truth zoom {sum(r['with truth zoom'] for r in sub)}, the own-box zoom "
              f"{sum(r['with own-box zoom'] for r in sub)}; the truth pan/tilt and the executed zoom "
              f"{sum(r['with truth pan/tilt'] for r in sub)}")
    print("good boxes' relative size error, log(box / truth): median [p10, p90] per target side / frame "
          "width")
    for low, high in itertools.pairwise(SIZE_EDGES):
        sub = [r for r in rows if r["good"] and low <= r["side"] < high]
        if sub:
            w, h = [r["log_w"] for r in sub], [r["log_h"] for r in sub]
            print(f"  {low:5.3f}-{high:5.3f} n {len(sub):3d}  width {_q(w, .5):+.3f} [{_q(w, .1):+.3f}, "
                  f"{_q(w, .9):+.3f}]  height {_q(h, .5):+.3f} [{_q(h, .1):+.3f}, {_q(h, .9):+.3f}]  "
                  f"median |zoom| written {_med([abs(r['written']) for r in sub]).strip()}, own-box "
                  f"{_med([abs(r['own']) for r in sub]).strip()}")


if __name__ == "__main__":
    main()
