"""The rules `eyevla-export verify` judges a bundle by: its figures and its verdict.

- choices (one token the grammar leaves open): `ChoiceStats` sums KL(transformers || bundle) and top-1
  agreement over them; a choice is clear when transformers' best legal logit leads the second by
  `CLEAR_MARGIN` nats;
- decisions (the box and the action a whole answer gives): the bundle's agrees with the reference's
  within box IoU and per-axis tolerances (`DecisionDelta`, `DecisionStats`), judged only where the
  reference decided clearly (`decided_clearly`);
- `judge` appends every threshold a report misses; `failure_hints` says what each means.

`export.verify` runs both sides and builds the VerifyReport; this module holds no model code.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

# A choice is clear when transformers' best legal token leads the second by CLEAR_MARGIN nats of logit
# (p1/p2 >= e); export.verify's fidelity thresholds say where it was set from.
CLEAR_MARGIN = 1.0


def is_clear(ref_logits: np.ndarray) -> bool:
    """The reference's choice is clear: its best legal logit leads the second by >= CLEAR_MARGIN."""
    top2 = np.sort(np.asarray(ref_logits, np.float64))[-2:]
    return len(top2) < 2 or top2[1] - top2[0] >= CLEAR_MARGIN


def parse_or_none(grammar, ids: list[int]):
    """The decoded (bbox, action) of a finished constrained output, or the raw ids if unfinished."""
    try:
        out = grammar.parse(ids)
    except ValueError:
        return tuple(ids)
    return out.bbox, out.action


# A decision of the bundle agrees with the reference's when its box overlaps the reference's box by
# IoU >= MIN_DECISION_IOU and each action axis is within MAX_DELTA_DEG / MAX_DELTA_ZOOM_UNITS. Judged on
# the prompts the reference decided clearly (`decided_clearly`: no near-tie whose runner-up would move
# its decision past these tolerances; such a near-tie lets the bundle flip it with no fault of the
# format); MIN_CLEAR_DECISIONS of those must agree.
# The box: the eval's IoU > 0.5 hit; the action: 10 steps of the 0.1-degree pan/tilt resolution (the
# vocabulary's smallest place), and 5% of the 999-unit zoom range.
MIN_DECISION_IOU = 0.5
MAX_DELTA_DEG = 1.0
MAX_DELTA_ZOOM_UNITS = 50.0
MIN_CLEAR_DECISIONS = 0.9


@dataclass
class DecisionDelta:
    """One prompt's decision on both sides: box IoU and |delta| per action axis (None when either side
    gave no complete box + action), and whether the reference decided it clearly (every choice clear)."""

    iou: float | None
    pan_deg: float | None
    tilt_deg: float | None
    zoom_units: float | None
    clear: bool

    @classmethod
    def between(cls, ref, got, clear: bool) -> DecisionDelta:
        """`ref`, `got`: (bbox, Action) or the raw ids of an output that did not parse."""
        from edge.eval.score import iou

        if not _is_decision(ref) or not _is_decision(got):
            return cls(None, None, None, None, clear)
        (rb, ra), (gb, ga) = ref, got
        return cls(iou([float(v) for v in rb], [float(v) for v in gb]), abs(ra.pan_deg - ga.pan_deg),
                   abs(ra.tilt_deg - ga.tilt_deg), abs(ra.zoom_units - ga.zoom_units), clear)

    def agrees(self, min_iou: float, max_deg: float, max_zoom: float) -> bool:
        return (self.iou is not None and self.iou >= min_iou and self.pan_deg <= max_deg
                and self.tilt_deg <= max_deg and self.zoom_units <= max_zoom)


def _is_decision(side) -> bool:
    return isinstance(side, tuple) and len(side) == 2 and hasattr(side[1], "pan_deg")


@dataclass
class DecisionStats:
    """Decision-level deltas over prompts (the bundle's own decode against the reference's)."""

    deltas: list[DecisionDelta] = field(default_factory=list)
    min_iou: float = MIN_DECISION_IOU
    max_deg: float = MAX_DELTA_DEG
    max_zoom: float = MAX_DELTA_ZOOM_UNITS

    def summary(self, only_clear: bool = False) -> dict[str, Any]:
        """n, incomplete, mean IoU, IoU >= min share, mean and max |delta| per axis, share agreeing."""
        chosen = [d for d in self.deltas if d.clear or not only_clear]
        done = [d for d in chosen if d.iou is not None]
        out: dict[str, Any] = {"n": len(chosen), "incomplete": len(chosen) - len(done)}
        if done:
            out["mean_iou"] = float(np.mean([d.iou for d in done]))
            out["iou_hit"] = sum(d.iou >= self.min_iou for d in done) / len(done)
            for axis in ("pan_deg", "tilt_deg", "zoom_units"):
                values = [getattr(d, axis) for d in done]
                out[f"mean_{axis}"], out[f"max_{axis}"] = float(np.mean(values)), float(np.max(values))
        out["agree"] = (sum(d.agrees(self.min_iou, self.max_deg, self.max_zoom) for d in chosen) / len(chosen)
                        if chosen else None)
        return out

    def format_line(self, label: str, only_clear: bool = False) -> str:
        s = self.summary(only_clear)
        if not s["n"]:
            return f"  decisions, {label}: none"
        if "mean_iou" not in s:
            return f"  decisions, {label} ({s['n']} prompts): none complete on both sides"
        return (f"  decisions, {label} ({s['n']} prompts): box IoU mean {s['mean_iou']:.3f}, "
                f">= {self.min_iou:g} on {s['iou_hit']:.0%}; |d pan| mean {s['mean_pan_deg']:.2f} "
                f"max {s['max_pan_deg']:.2f} deg, |d tilt| mean {s['mean_tilt_deg']:.2f} max "
                f"{s['max_tilt_deg']:.2f} deg, |d zoom| mean {s['mean_zoom_units']:.1f} max "
                f"{s['max_zoom_units']:.1f} units; within tolerance {s['agree']:.0%}"
                + (f"; {s['incomplete']} incomplete" if s["incomplete"] else ""))


def decided_clearly(grammar, answer: list[int], decision, at: list[int], steps: list[np.ndarray],
                    logits: list[np.ndarray], stats: DecisionStats) -> bool:
    """Did transformers decide this prompt clearly? Every choice it made is clear, or its runner-up
    there would have moved the decision no further than the tolerances (a near-tie between two last
    digits is not a doubt about where to look). A runner-up the grammar cannot finish the rest of the
    answer after counts as a doubt."""
    if not _is_decision(decision):
        return False
    for j, allowed, ref_logits in zip(at, steps, logits, strict=True):
        if is_clear(ref_logits):
            continue
        order = np.argsort(np.asarray(ref_logits, np.float64))
        swapped = [*answer[:j], int(allowed[order[-2]]), *answer[j + 1:]]
        other = parse_or_none(grammar, swapped)
        if not DecisionDelta.between(decision, other, clear=True).agrees(stats.min_iou, stats.max_deg,
                                                                         stats.max_zoom):
            return False
    return True


# ---------------------------------------------------------------------------- choices
@dataclass
class ChoiceStats:
    """Per grammar choice (a position with more than one legal token), summed over prompts."""

    n: int = 0
    kl_sum: float = 0.0
    same_top1: int = 0
    n_clear: int = 0
    same_top1_clear: int = 0

    def add(self, ref_logits: np.ndarray, got_logits: np.ndarray) -> None:
        """One choice: both sides' logits over the same legal tokens."""
        p_log = _log_softmax(ref_logits.astype(np.float64))
        q_log = _log_softmax(got_logits.astype(np.float64))
        self.n += 1
        self.kl_sum += float(np.sum(np.exp(p_log) * (p_log - q_log)))
        same = int(np.argmax(ref_logits)) == int(np.argmax(got_logits))
        self.same_top1 += same
        top2 = np.sort(ref_logits)[-2:]
        if top2[1] - top2[0] >= CLEAR_MARGIN:
            self.n_clear += 1
            self.same_top1_clear += same

    @property
    def mean_kl(self) -> float:
        return self.kl_sum / self.n if self.n else 0.0

    @property
    def top1_agreement(self) -> float:
        return self.same_top1 / self.n if self.n else 1.0

    @property
    def clear_agreement(self) -> float:
        return self.same_top1_clear / self.n_clear if self.n_clear else 1.0


def _log_softmax(x: np.ndarray) -> np.ndarray:
    x = x - x.max()
    return x - np.log(np.exp(x).sum())


def choice_points(grammar, answer: list[int]) -> tuple[list[int], list[np.ndarray]]:
    """(answer positions, legal ids there) of every open grammar choice along `answer`."""
    at: list[int] = []
    steps: list[np.ndarray] = []
    state = grammar.initial_state()
    for j, token in enumerate(answer):
        if grammar.is_done(state):
            break
        allowed = grammar.allowed_ids(state)
        if len(allowed) > 1:
            steps.append(allowed)
            at.append(j)
        state = grammar.advance(state, token)
    return at, steps


# ---------------------------------------------------------------------------- the verdict
def judge(report: Any, max_diff: float = 1e-4) -> None:
    """Append to `report.failures` (an export.verify.VerifyReport) every threshold the measured figures
    miss (see the module doc)."""
    c = report.choices
    bound = report.max_kl + report.kl_allowance
    if c.mean_kl > bound:
        report.failures.append(f"mean KL {c.mean_kl:.4f} > {bound:g}")
    if c.clear_agreement < report.min_clear_agreement:
        report.failures.append(f"clear-margin top-1 agreement {c.clear_agreement:.1%} "
                               f"< {report.min_clear_agreement:.0%}")
    clear = report.decisions.summary(only_clear=True)
    if clear["n"] and clear["agree"] < report.min_clear_decisions:
        report.failures.append(f"decisions within tolerance on {clear['agree']:.0%} of the {clear['n']} "
                               f"clear prompts < {report.min_clear_decisions:.0%}")
    if report.quantization == "fp32":
        for name, value in report.graph_diffs.items():
            if value > max_diff:
                report.failures.append(f"{name} max abs diff {value:.3g} > {max_diff:g}")
        if report.greedy_prompt_agreement < 1.0 and report.reference_dtype == "fp32":  # bf16 rounds ties
            report.failures.append(f"fp32 greedy tokens differ on {1 - report.greedy_prompt_agreement:.0%} "
                                   f"of prompts")


def failure_hints(report: Any) -> list[str]:
    """What each failed threshold means and what to try, one line each."""
    hints = []
    text = " ".join(report.failures)
    if "KL" in text or "top-1" in text:
        hints.append("fidelity: the bundle's next-token distributions move away from transformers' where "
                     "the model decides; `eyevla-edge doctor` says which formats are exact on this CPU; "
                     "try `eyevla-export build --weights nbits8` (or --weights fp32) and verify again")
    if "max abs diff" in text:
        hints.append("graph diff: an fp32 graph computes something else than PyTorch; rebuild with "
                     "another --exporter (streamed/torchscript/dynamo) and compare; report it with the "
                     "manifest's versions")
    if "decisions within tolerance" in text:
        hints.append("decisions: where transformers decides clearly, the bundle's box or action lands "
                     "elsewhere; the format moves what the camera does: try `--weights nbits8` or fp32")
    if "greedy tokens differ" in text:
        hints.append("greedy tokens: near-tie logits flip a free-text token; it matters only if "
                     "bbox + action disagree too")
    return hints
