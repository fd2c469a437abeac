"""Action sources for evaluation only: `oracle` acts on the TRUE box through the geometry.

`TruthRuntime` wraps the real runtime with the same `decide` signature, so the daemon's `Service`
takes it unchanged and runs its own look: for `action_source="oracle"` it returns a Decision built
from the episode's true box at the pose the frame was taken (the upper bound that the camera model and
the mount allow, no model run); every other source goes to the wrapped runtime. The daemon never gets
this object: truth stays on the evaluation side.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from edge.actions import Action
from edge.geometry import BBox
from edge.inference.runtime import Decision, Timings

ORACLE = "oracle"
EVAL_SOURCES = ("model", "geometry", "check", ORACLE)


class TruthRuntime:
    """`runtime` plus the `oracle` source. `truth_box()` returns the target's true box in the frame
    just grabbed (None: behind the camera); set it per episode."""

    def __init__(self, runtime: Any, truth_box: Callable[[], BBox | None] | None = None):
        self.runtime = runtime
        self.truth_box = truth_box

    def decide(self, frame_bgr: np.ndarray, instruction: str, *, limits: Any = None,
               action_source: str = "model", camera: Any = None, pose: Any = (0.0, 0.0, 0.0),
               **options: Any) -> Any:
        """Decision from the truth box for `oracle`, else the wrapped runtime's decision."""
        if action_source != ORACLE:
            return self.runtime.decide(frame_bgr, instruction, limits=limits, action_source=action_source,
                                       camera=camera, pose=pose, **options)
        if camera is None:
            raise ValueError("action_source 'oracle' needs a camera model")
        box = self.truth_box() if self.truth_box is not None else None
        if box is None:
            raise ValueError("the target is behind the camera: no true box to act on")
        size = (frame_bgr.shape[1], frame_bgr.shape[0])
        action = self.oracle_action(box, camera, size, pose, limits)
        return truth_decision(box, action, size)

    def oracle_action(self, box: BBox, camera: Any, frame_size: tuple[int, int], pose: Any,
                      limits: Any) -> Action:
        """The runtime's own geometric action for `box` (rounded to the codec, inside `limits`)."""
        return self.runtime.geometric_action(box, camera, frame_size, pose, limits)


def truth_decision(box: BBox, action: Action, frame_size: tuple[int, int]) -> Decision:
    """A Decision for a box and an action that no model produced (no tokens, no decoder calls)."""
    zero = Timings(0.0, 0.0, 0.0, 0.0, 0.0)
    return Decision(bbox=tuple(float(v) for v in box), bbox_model=(0, 0, 0, 0), action=action,  # type: ignore[arg-type]
                    action_source=ORACLE, model_action=action, geometry_action=action, action_delta=None,
                    disagreement=(), tokens=(), text="", decoder_calls=0, sampled_tokens=0, forced_tokens=0,
                    prompt_tokens=0, frame_size=frame_size, input_size=frame_size, resized=False,
                    timings=zero)
