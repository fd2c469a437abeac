"""Training throughput side by side (issue 35): samples per second of wall time by precision, where the
samples are made (inline or in a worker process) and torch's intra-op threads, from the same state.

    PYTHONPATH=. nice -n 0 .venv/bin/python bench/bench_train.py --state export/reference_resume --steps 60

Each configuration resumes a fresh copy of `--state` (the shipped resume state: the reference model, its
optimizer and its data position) for `--steps` optimizer steps at batch 16 with the shipped run's recipe,
so every row trains on the very same samples from the same weights; nothing else should run on the
machine. Per row: samples/s over the steps after the first `--skip` (start-up, first-touch allocation
and the data worker's spawn excluded), the ratio to the first row (the last run's configuration: fp32, data
inline, 1 thread) measured in this same invocation, and the mean text loss over the last 10 steps (bf16 must
track fp32 over equal samples). The CPU is named from /proc/cpuinfo with its bf16/AMX/VNNI flags.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import tempfile
from pathlib import Path

from edge.inference.cpu import detect
from export.train import TrainConfig, train

# (precision, data_workers, threads): the last run's configuration first, then each lever and their sums.
CONFIGS = (("fp32", 0, 1), ("fp32", 1, 1), ("bf16", 0, 1), ("bf16", 1, 1), ("fp32", 0, 2), ("bf16", 0, 2),
           ("bf16", 1, 2))
RECIPE = dict(aux="dense", aux_layer=1, digit_weight=6.0, action_weight=4.0, relook_share=0.3, lr=2e-4,
              batch=16, eval_count=0, log_every=1, checkpoint_s=1e9, eval_s=1e9)


def cpu_line() -> str:
    return f"{detect().summary()}, {os.cpu_count()} logical CPUs"


def run_one(state: Path, precision: str, workers: int, threads: int, steps: int, skip: int) -> dict:
    with tempfile.TemporaryDirectory(prefix="bench-train-") as tmp:
        out = Path(tmp) / "run"
        shutil.copytree(state, out)
        first = int(json.loads((out / "train-log.json").read_text())["train"][-1]["step"])
        cfg = TrainConfig(out=str(out), steps=first + steps, precision=precision, data_workers=workers,
                          threads=threads, **RECIPE)
        log = train(cfg, resume=True, say=lambda _line: None)
    entries = [e for e in log["train"] if e["step"] > first]
    timed = entries[skip:]
    rate = ((timed[-1]["samples"] - entries[skip - 1]["samples"])
            / (timed[-1]["elapsed_s"] - entries[skip - 1]["elapsed_s"]))
    return {"rate": rate, "loss": statistics.mean(e["text"] for e in entries[-10:]),
            "samples": entries[-1]["samples"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--state", type=Path, default=Path("export/reference_resume"))
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--skip", type=int, default=5)
    ap.add_argument("--only", nargs="*", help="configurations as precision/workers/threads, e.g. bf16/1/1")
    args = ap.parse_args()
    configs = [c for c in CONFIGS if not args.only or "/".join(map(str, c)) in args.only]
    print(cpu_line())
    print(f"{args.steps} steps of batch 16 from {args.state}, timed after the first {args.skip}")
    print(f"{'precision':>9} {'data':>7} {'threads':>7} {'samples/s':>10} {'ratio':>6} {'loss(last 10)':>14}")
    base = None
    for precision, workers, threads in configs:
        got = run_one(args.state, precision, workers, threads, args.steps, args.skip)
        base = base or got["rate"]
        print(f"{precision:>9} {'worker' if workers else 'inline':>7} {threads:>7} {got['rate']:>10.1f} "
              f"{got['rate'] / base:>5.2f}x {got['loss']:>14.4f}", flush=True)


if __name__ == "__main__":
    main()
