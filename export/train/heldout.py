"""The in-run held-out eval: grammar-constrained greedy decoding on eval-split episodes, and the
completion criterion applied without a mount (`eyevla-edge eval` executes the same actions on the mock)."""

from __future__ import annotations

import copy

import numpy as np

from edge.eval.score import iou
from edge.sim.episodes import Episode
from export.train.data import Sample, SampleEncoder


def evaluate(model, encoder: SampleEncoder, samples: list[Sample]) -> dict[str, float]:
    """Grammar-constrained greedy decoding (export.verify.torch_greedy, on a CPU copy of the model) on
    held-out samples: parse rate, IoU > 0.5 share, mean IoU, distinct boxes, action exact-match share,
    the decoded action's mean absolute error per axis against the truth action, and `cr1`: the share
    whose decoded action, applied to the start pose (within the soft limits), meets the completion
    criterion (`eyevla-edge eval`'s CR@1 executes it on the mock mount; this is the same criterion
    without the mount). An unparsed answer counts as a miss, with the truth action as its error."""
    from edge.inference.preprocess import rope_position_ids
    from export.verify import GRAMMAR_MAX_TOKENS, Prompt, torch_greedy

    cpu = copy.deepcopy(model).to("cpu").eval()
    pad = encoder.token_ids["<|image_pad|>"]
    parsed, hits, ious, boxes, actions, completed = 0, 0, [], set(), 0, 0
    errors: dict[str, list[float]] = {"pan": [], "tilt": [], "zoom": []}
    for s in samples:
        ids = s.input_ids[:s.answer_start]
        positions, delta = rope_position_ids(ids, pad, s.grid_thw, 2)
        tokens = torch_greedy(cpu, Prompt(ids, s.pixel_values, s.grid_thw, positions, delta),
                              GRAMMAR_MAX_TOKENS, encoder.grammar)
        try:
            out = encoder.grammar.parse(tokens)
        except ValueError:
            ious.append(0.0)
            for axis in errors:
                errors[axis].append(abs(s.episode.truth_action.value(axis)))
            continue
        parsed += 1
        v = iou(out.bbox, s.box)
        ious.append(v)
        hits += v > 0.5
        boxes.add(out.bbox)
        actions += out.action == encoder.vocabulary.decode(encoder.vocabulary.encode(s.episode.truth_action))
        for axis in errors:
            errors[axis].append(abs(out.action.value(axis) - s.episode.truth_action.value(axis)))
        completed += completes(s.episode, out.action)
    n = max(1, len(samples))
    return {"n": len(samples), "parse": parsed / n, "iou50": hits / n, "mean_iou": float(np.mean(ious)),
            "distinct_boxes": len(boxes), "action_exact": actions / n, "cr1": completed / n,
            **{f"{axis}_mae": float(np.mean(v)) if v else None for axis, v in errors.items()}}


def completes(episode: Episode, action) -> bool:
    """Whether `action` (an edge.actions.Action) from the episode's start pose, clamped to its soft
    limits, meets the completion criterion for its target (False when the target is behind the camera)."""
    moved = (episode.start_pose[0] + action.pan_deg, episode.start_pose[1] + action.tilt_deg,
             episode.start_pose[2] + action.zoom_units)
    limits = list(episode.settings.limits)
    limits[2] = (max(limits[2][0], 0.0), min(limits[2][1], episode.camera.zoom_max_units))
    pose = tuple(min(max(v, lo), hi) for v, (lo, hi) in zip(moved, limits, strict=True))
    cam = episode.open_camera()
    try:
        return bool(cam.score(episode.label, pose=pose).ok)
    except ValueError:  # behind the camera
        return False
    finally:
        cam.close()
