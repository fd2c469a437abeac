"""Execution providers side by side: the same bundle(s), frames and instructions through each provider
list, per-stage time (vision, prefill, one decode step) at each thread count, and the tokens checked
against the first provider's (the reference, normally `cpu`).

    python bench/bench_providers.py --bundle /tmp/small-int8 --bundle /tmp/small-fp32 \
        --providers cpu --providers "openvino:precision=FP32,cpu" --threads 1 --threads 2 --reps 3

Frames are episodes from `edge.sim.episodes` (the eval split's scenes, rendered by the virtual
camera). OpenVINO needs `onnxruntime-openvino` in place of `onnxruntime` (a separate venv: see
tests/test_device_install.py); run with PYTHONPATH=. from the repository root. Prints a markdown
table and, with --json, the raw rows.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

from edge.inference.runtime import Runtime


def episode_frames(count: int, size: tuple[int, int]) -> list[tuple[object, str]]:
    """(BGR frame, instruction) for `count` eval episodes rendered at `size` (width, height)."""
    from edge.sim.episodes import EpisodeSettings, make_episodes

    settings = EpisodeSettings.from_spec(f"sim:generate?w={size[0]}&h={size[1]}&hfov=58")
    episodes = make_episodes(seed=0, count=count, settings=settings)
    return [(ep.start_frame(), ep.instruction) for ep in episodes]


def measure(bundle: str, providers: str, threads: int, frames, reps: int) -> dict:
    """Median stage times (ms) over `reps` passes over `frames` (after one warm-up), and the tokens."""
    t0 = time.perf_counter()
    rt = Runtime.load(bundle, threads=threads, providers=providers, verify=False)
    load_s = time.perf_counter() - t0
    rt.decide(frames[0][0], frames[0][1])  # warm-up (OpenVINO compiles on the first run)
    vision, prefill, step, total, tokens = [], [], [], [], []
    for _ in range(reps):
        for frame, instruction in frames:
            d = rt.decide(frame, instruction)
            vision.append(d.timings.vision_ms)
            prefill.append(d.timings.prefill_ms)
            step.append(d.timings.decode_ms / max(d.decoder_calls - 1, 1))
            total.append(d.timings.total_ms)
            tokens.append(d.tokens)
    med = statistics.median
    return {"bundle": bundle, "providers": providers, "threads": threads, "load_s": round(load_s, 2),
            "vision_ms": round(med(vision), 1), "prefill_ms": round(med(prefill), 1),
            "decode_step_ms": round(med(step), 2), "total_ms": round(med(total), 1),
            "placement": {k: v["nodes"] for k, v in rt.providers_in_use.items()},
            "tokens": tokens[:len(frames)]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", action="append", required=True)
    ap.add_argument("--providers", action="append", help="a provider list (repeat); the first is the "
                    "reference for the tokens  [default: cpu]")
    ap.add_argument("--threads", action="append", type=int)
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    providers = args.providers or ["cpu"]
    rows = []
    for bundle in args.bundle:
        from edge.inference.bundle import Bundle

        pre = Bundle.load(bundle, verify_hashes=False).preprocess
        frames = episode_frames(args.frames, (pre.width, pre.height))
        for threads in args.threads or [1]:
            ref = None
            for spec in providers:
                try:
                    row = measure(bundle, spec, threads, frames, args.reps)
                except Exception as exc:  # a provider option this build rejects: report it, go on
                    print(f"{bundle} {spec} threads={threads}: {exc}", file=sys.stderr)
                    continue
                ref = ref or row["tokens"]
                same = sum(a == b for a, b in zip(row["tokens"], ref, strict=True))
                row["same_tokens"] = f"{same}/{len(ref)}"
                rows.append(row)
                print(json.dumps({k: v for k, v in row.items() if k != "tokens"}), file=sys.stderr)
    print("| bundle | providers | threads | vision ms | prefill ms | decode step ms | decision ms | "
          "same tokens as first | load s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['bundle']} | `{r['providers']}` | {r['threads']} | {r['vision_ms']} | "
              f"{r['prefill_ms']} | {r['decode_step_ms']} | {r['total_ms']} | {r['same_tokens']} | "
              f"{r['load_s']} |")
    if args.json:
        print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
