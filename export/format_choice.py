"""Which weight format the reference bundle ships in, chosen by measurement.

The rule (issue 22): of the bundles built from one checkpoint, ship the one whose completion rate after
one look (CR@1) stays within one point of the fp32 bundle's, at the lowest decision time. Both figures
come from `eyevla-edge eval --json` reports on the same held-out episodes, run one after another on an
otherwise idle CPU:

    python -m export.format_choice fp32=fp32.json int8=int8.json nbits8=nbits8.json

prints one line per format and, last, the chosen format's name (what `scripts/ship-reference-model`
reads). fp32 is the reference and always a candidate: on a model as small as the reference one the
quantized matmuls may save nothing, and then the exact format is the fastest that qualifies.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REFERENCE = "fp32"
CR_TOLERANCE = 0.01  # one point of CR@1
_EPS = 1e-9  # CR@1 is a share of episodes: 0.395 - 0.01 must admit 0.385


@dataclass(frozen=True)
class Measured:
    """One bundle format's figures from its eval report."""

    name: str
    cr_first: float
    iou_hit: float
    decision_p50_ms: float
    episodes: int
    seed: int

    @classmethod
    def from_report(cls, name: str, report: dict[str, Any]) -> Measured:
        """Read an `eyevla-edge eval --json` report; ValueError when it lacks a figure the rule needs."""
        try:
            summary, options = report["summary"], report["options"]
            return cls(name=name, cr_first=float(summary["cr_first"]), iou_hit=float(summary["iou_hit"]),
                       decision_p50_ms=float(summary["latency_ms"]["decision.total_ms"]["p50"]),
                       episodes=int(options["episodes"]), seed=int(options["seed"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{name}: not an eval --json report with CR@1 and decision times "
                             f"({exc!r})") from None


@dataclass(frozen=True)
class Choice:
    """The chosen format and, per format, whether it kept CR@1 within the tolerance of fp32."""

    chosen: str
    qualified: dict[str, bool]


def choose_format(measured: list[Measured], tolerance: float = CR_TOLERANCE) -> Choice:
    """The format with the lowest decision time among those whose CR@1 is at least fp32's minus
    `tolerance`. Every report must be of the same episodes (count and seed), fp32's among them."""
    by_name = {m.name: m for m in measured}
    if REFERENCE not in by_name:
        raise ValueError(f"the rule compares against {REFERENCE}: give its report as {REFERENCE}=FILE")
    if len({(m.episodes, m.seed) for m in measured}) != 1:
        raise ValueError("the reports are of different episodes: "
                         + ", ".join(f"{m.name} {m.episodes} (seed {m.seed})" for m in measured))
    floor = by_name[REFERENCE].cr_first - tolerance - _EPS
    qualified = {m.name: m.cr_first >= floor for m in measured}
    chosen = min((m for m in measured if qualified[m.name]), key=lambda m: m.decision_p50_ms)
    return Choice(chosen=chosen.name, qualified=qualified)


def format_table(measured: list[Measured], choice: Choice) -> str:
    """One line per format: CR@1, IoU > 0.5, decision p50 and its ratio to fp32's, the verdict."""
    ref = next(m for m in measured if m.name == REFERENCE)
    lines = []
    for m in measured:
        verdict = "chosen" if m.name == choice.chosen else (
            "within 1 point, slower" if choice.qualified[m.name] else "CR@1 more than 1 point under fp32")
        ratio = m.decision_p50_ms / ref.decision_p50_ms
        lines.append(f"{m.name:7s} CR@1 {m.cr_first:6.1%}  IoU>0.5 {m.iou_hit:6.1%}  decision p50 "
                     f"{m.decision_p50_ms:6.1f} ms ({ratio:.2f}x fp32)  {verdict}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("reports", nargs="+", metavar="NAME=REPORT", help="a format's eval --json report")
    parser.add_argument("--tolerance", type=float, default=CR_TOLERANCE, help="CR@1 below fp32's allowed")
    args = parser.parse_args(argv)
    measured = []
    try:
        for item in args.reports:
            name, sep, path = item.partition("=")
            if not sep or not name or not path:
                raise ValueError(f"{item!r}: expected NAME=REPORT, e.g. int8=int8.json")
            measured.append(Measured.from_report(name, json.loads(Path(path).read_text(encoding="utf-8"))))
        choice = choose_format(measured, args.tolerance)
    except (OSError, ValueError) as exc:
        print(f"format_choice: {exc}", file=sys.stderr)
        return 2
    print(format_table(measured, choice), file=sys.stderr)
    print(choice.chosen)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
