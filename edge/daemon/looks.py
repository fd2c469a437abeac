"""The closed-loop re-look (beyond the paper): one look, then look again from the after-pose.

After a look's move, the runtime looks at the new view with the same instruction: if the model's own
box there already meets EYEVLA.md's completion criterion, the sequence stops without moving; otherwise
that decision's action is executed, up to `max_looks` looks (1 = the paper's single pass). The daemon
never sees the truth: only the model's box decides. Every step is the service's single look (its
live limits, checks and timings), and the request's one deadline covers the whole sequence.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from edge.daemon.errors import BadRequest
from edge.geometry import completion

MAX_LOOKS = 10  # a sequence longer than this is a request for a loop, not a look


def check_max_looks(value: Any) -> int:
    """`max_looks` as an int in 1..MAX_LOOKS; BadRequest names the bad value."""
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= MAX_LOOKS:
        raise BadRequest(f"max_looks = {value!r} must be a whole number from 1 to {MAX_LOOKS}",
                         fix="send max_looks 1 (a single look) or up to 10 looks")
    return value


def default_max_looks(configured: int, manifest: Path | None) -> tuple[int, str]:
    """The `max_looks` a look gets when its request names none, and why.

    `configured` (edge.toml's max_looks, `run --max-looks`) wins when it is not 0. 0 is auto: on a
    bundle whose closed loop was measured (the shipped reference model's `edge/reference_eval.json`,
    checked against the running bundle's manifest) the figure MAX_LOOKS_RULE picks; on any other bundle
    1, the paper's single pass, since no figure says what more looks would buy there.
    """
    from edge.inference.reference import MAX_LOOKS_RULE, choose_max_looks, load_reference_eval

    if configured:
        return check_max_looks(configured), "max_looks in the settings"
    figures = load_reference_eval()
    if figures is None or manifest is None or not figures.describes(manifest):
        return 1, "the paper's single pass: no closed-loop figures were measured on this bundle"
    chosen = choose_max_looks(figures.closed_loop)
    if chosen is None:
        return 1, "the paper's single pass: this bundle's figures have no closed-loop measurement"
    measured = ", ".join(f"CR@{f.max_looks} {f.cr:.1%} at {f.looks_mean:.2f} looks"
                         for f in figures.closed_loop)
    return chosen.max_looks, (f"{MAX_LOOKS_RULE}, measured on this bundle over {figures.episodes} "
                              f"held-out episodes: {measured}")


def box_meets_criterion(bbox: Sequence[float], frame: np.ndarray) -> bool:
    """The model's box (frame pixels) already meets the completion criterion in `frame`."""
    try:
        return completion(bbox, frame.shape[1], frame.shape[0]).ok
    except ValueError:  # an empty box meets nothing
        return False


def look_sequence(job: Any, look_once: Callable[[Any], dict[str, Any]]) -> dict[str, Any]:
    """Run `look_once(job)` (the service's single look) up to `job.params["max_looks"]` times.

    Steps after the first start from the current pose and stop before moving when the model's box
    meets the criterion (`stop_if_met`). The answer is the last look's, with the first look's
    start_pose and before-frame, `looks` (each look's answer: box, action, timings) and `stopped_by`
    ("criterion": the model's box met it; "max_looks": the last look moved).
    """
    params = job.params
    max_looks = check_max_looks(params.get("max_looks", 1))
    if max_looks == 1 or not params["execute"]:
        return look_once(job)
    looks: list[dict[str, Any]] = []
    try:
        for step in range(max_looks):
            job.params = {**params, "start_pose": params["start_pose"] if step == 0 else "current",
                          "stop_if_met": step > 0}
            looks.append(look_once(job))
            if not looks[-1]["executed"]:
                break
    finally:
        job.params = params
    answer = dict(looks[-1])
    moved = [look for look in looks if look["executed"]]
    answer.update(start_pose=looks[0]["start_pose"], before_frame_url=looks[0]["before_frame_url"],
                  executed=bool(moved), looks=looks, n_looks=len(looks),
                  stopped_by="max_looks" if looks[-1]["executed"] else "criterion")
    if moved:
        answer.update(after_frame_url=moved[-1]["after_frame_url"], move=moved[-1]["move"])
    answer["timings_ms"] = {**looks[-1]["timings_ms"],
                            "total": round(sum(look["timings_ms"]["total"] for look in looks), 3)}
    return answer
