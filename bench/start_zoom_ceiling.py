"""What a start zoom the model cannot see costs: the completion rate of a PERFECT box when the action is
computed as if the look started at an assumed zoom instead of the true one.

    PYTHONPATH=. .venv/bin/python bench/start_zoom_ceiling.py [--episodes 200] [--draw 0 60]

A model sees one frame and the instruction, never the mount's pose. When episodes start at a zoom drawn
from a range, the same picture needs a different action per start zoom (pan/tilt per pixel and the zoom
step both scale with the magnification m(z0)), so even an exact box completes only where the guess is
close. Episodes: the eval split, seed 0, of the reference camera, with start zoom drawn from `--draw`;
the completion check is the in-run eval's (`export.train.heldout.completes`). Prints one row per assumed start
zoom (the true one last: 100% by construction).
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from edge.geometry import bbox_to_action
from edge.inference.reference import REFERENCE_CAMERA_SPEC
from edge.sim.episodes import EpisodeSettings, make_episode
from export.train.heldout import completes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--draw", type=float, nargs=2, default=(0.0, 60.0), metavar=("LO", "HI"),
                        help="the range start zooms are drawn from (units)")
    args = parser.parse_args()
    settings = dataclasses.replace(EpisodeSettings.from_spec(REFERENCE_CAMERA_SPEC, split="eval"),
                                   start_zoom=tuple(args.draw))
    episodes = [make_episode(0, i, settings) for i in range(args.episodes)]
    lo, hi = args.draw
    print(f"{args.episodes} eval episodes (seed 0) of {REFERENCE_CAMERA_SPEC}, start zoom drawn from "
          f"{lo:g}..{hi:g}; the action from the TRUE box, as if the look started at:")
    print(f"{'assumed start zoom':>20} {'pan MAE':>8} {'tilt MAE':>8} {'zoom MAE':>8} {'CR@1':>6}")
    for assumed in (lo, (lo + hi) / 2, hi, None):
        errors, done = [], 0
        for ep in episodes:
            z0 = ep.start_pose[2] if assumed is None else assumed
            action = bbox_to_action(ep.truth_box, ep.camera, (*ep.start_pose[:2], z0))
            truth = ep.truth_action
            errors.append([abs(action.pan_deg - truth.pan_deg), abs(action.tilt_deg - truth.tilt_deg),
                           abs(action.zoom_units - truth.zoom_units)])
            done += completes(ep, action)
        pan, tilt, zoom = np.mean(errors, axis=0)
        name = "the true one" if assumed is None else f"{assumed:g}"
        print(f"{name:>20} {pan:8.2f} {tilt:8.2f} {zoom:8.1f} {done / len(episodes):6.1%}")


if __name__ == "__main__":
    main()
