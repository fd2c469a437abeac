"""The learning curve: held-out IoU > 0.5 and CR@1 against samples seen, every run a `train-log.json`
keeps (the runs it continued, under `history`, then its own sittings), one plot.

`python -m export.train.curve RUN/train-log.json [--also OTHER/train-log.json ...] [--out
docs/reference-model-curve.png]`: `--also` adds the runs of other logs (e.g. a recipe compared side by
side and not shipped), each run drawn once even where two logs share it in their history.

Samples seen is the data position (train-split episodes drawn, the few skipped ones included), so a run
continued from another's checkpoint goes on from where that one stopped. Older logs' evals carry only
their step; their samples are read off the nearest logged step. CR@1 is the in-run eval's (the decoded
action applied to the start pose, `export.train.heldout.completes`); runs logged before it have none.

`plot_loss` draws one run's loss.png as it trains: the losses by step, held-out IoU > 0.5 beside them.
"""

from __future__ import annotations

import argparse
import bisect
import json
from pathlib import Path
from typing import Any

TARGET = 0.9  # the target for both IoU > 0.5 and CR@1


def _samples_at(entry: dict[str, Any], train: list[dict[str, Any]]) -> float | None:
    if "samples" in entry:
        return entry["samples"]
    steps = [e["step"] for e in train]
    if not steps:
        return None
    i = min(bisect.bisect_left(steps, entry["step"]), len(steps) - 1)
    return train[i]["samples"] * entry["step"] / max(1, train[i]["step"])


def series(log: dict[str, Any]) -> list[dict[str, Any]]:
    """[{name, samples, iou50, cr1 (None where not measured)}] for each run in `log`, oldest first."""
    out_dir = log.get("config", {}).get("out")  # the run's directory: its name, not where it lay
    runs = [*log.get("history", []), {"name": Path(out_dir).name if out_dir else "this run",
                                      "train": log.get("train", []), "eval": log.get("eval", [])}]
    out = []
    for run in runs:
        points = [(_samples_at(e, run["train"]), e) for e in run["eval"]]
        points = [(x, e) for x, e in points if x is not None]
        if points:
            out.append({"name": run["name"], "samples": [x for x, _ in points],
                        "iou50": [e["iou50"] for _, e in points], "cr1": [e.get("cr1") for _, e in points],
                        "n": points[-1][1].get("n")})
    return out


def compared(log: dict[str, Any], also: list[dict[str, Any]] | tuple[dict[str, Any], ...] = ()
             ) -> list[dict[str, Any]]:
    """`series(log)`, then the runs of each log in `also` that no earlier log holds (by name)."""
    runs = series(log)
    for other in also:
        drawn = {run["name"] for run in runs}
        runs += [run for run in series(other) if run["name"] not in drawn]
    return runs


def plot(log: dict[str, Any], path: Path, title: str | None = None,
         also: list[dict[str, Any]] | tuple[dict[str, Any], ...] = ()) -> Path:
    """Draw `log`'s curve, and the runs of the logs in `also` it does not hold, to `path` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=100)
    for i, run in enumerate(compared(log, also)):
        colour = f"C{i}"
        ax.plot(run["samples"], run["iou50"], "o-", color=colour, ms=3,
                label=f"{run['name']}: IoU>0.5 ({run['n']} held-out ep.)")
        cr = [(x, y) for x, y in zip(run["samples"], run["cr1"], strict=True) if y is not None]
        if cr:
            ax.plot([x for x, _ in cr], [y for _, y in cr], "s--", color=colour, ms=3, alpha=0.8,
                    label=f"{run['name']}: CR@1")
    for sitting in log.get("runs", [])[1:]:
        ax.axvline(sitting["start_samples"], color="grey", lw=0.6, ls=":")
    ax.axhline(TARGET, color="k", lw=0.8, ls="--", label="target (both)")
    ax.set_xlabel("samples seen (train-split episodes)")
    ax.set_ylabel("held-out share")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title(title or "reference model: held-out IoU > 0.5 and CR@1 by samples seen", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


_NOT_LOSSES = ("step", "samples", "recorded", "lr", "elapsed_s", "stage", "text")


def plot_loss(path: Path, log: dict[str, Any]) -> Path | None:
    """`path` (a run's loss.png): training loss (and the auxiliary parts) by step; the held-out IoU > 0.5
    on a second axis."""
    entries = log["train"]
    if not entries:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    steps = [e["step"] for e in entries]
    ax.plot(steps, [e["text"] for e in entries], label="answer loss")
    for part in [k for k in entries[-1] if k not in _NOT_LOSSES]:
        ax.plot(steps, [e.get(part, float("nan")) for e in entries], label=f"{part} loss", lw=0.8)
    ax.set_xlabel("step"), ax.set_ylabel("loss"), ax.set_yscale("log"), ax.grid(alpha=0.3)
    if log["eval"]:
        ax2 = ax.twinx()
        ax2.plot([e["step"] for e in log["eval"]], [e["iou50"] for e in log["eval"]], "o-", color="C3",
                 label="held-out IoU>0.5")
        ax2.set_ylim(0, 1), ax2.set_ylabel("held-out share")
        ax2.legend(loc="upper center")
    ax.legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m export.train.curve", description=__doc__.split("\n")[0])
    parser.add_argument("log", type=Path, help="a run's train-log.json")
    parser.add_argument("--out", type=Path, default=Path("docs/reference-model-curve.png"))
    parser.add_argument("--also", type=Path, action="append", default=[],
                        help="another run's train-log.json to draw beside it (repeatable)")
    parser.add_argument("--title", default=None)
    args = parser.parse_args(argv)
    log, *also = (json.loads(p.read_text(encoding="utf-8")) for p in (args.log, *args.also))
    print(f"wrote {plot(log, args.out, args.title, also)}")


if __name__ == "__main__":
    main()
