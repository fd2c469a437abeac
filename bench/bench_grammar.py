"""How long one constrained-decoding step costs: prints ns per mask step.

Builds the grammar over a Qwen2.5-VL-sized vocabulary (151,936 ids + the 43 action tokens, Qwen's
real ids for digits, punctuation and special tokens), records the states of many random outputs,
then times, per step: `allowed_ids` (the cached id array: the step the runtime needs), `mask` into
a preallocated bool buffer of the full vocabulary, `advance`, and `forced_run`.

    .venv/bin/python bench/bench_grammar.py [--outputs 2000] [--repeat 5]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from edge.actions import DEFAULT_VOCABULARY
from edge.inference.grammar import ActionLimits, OutputGrammar

QWEN_VOCAB = 151_936  # Qwen2.5-VL's embedding rows; the action tokens are appended after
QWEN_IDS = {"(": 7, ",": 11, ")": 8, **{str(d): 15 + d for d in range(10)}, "<|endoftext|>": 151643,
            "<|im_start|>": 151644, "<|im_end|>": 151645, "<|box_start|>": 151648, "<|box_end|>": 151649}


def token_to_id() -> dict[str, int]:
    ids = dict(QWEN_IDS)
    ids.update({t: QWEN_VOCAB + k for k, t in enumerate(DEFAULT_VOCABULARY.all_tokens)})
    ids.update({f"junk{k}": 1000 + k for k in range(5000)})  # a big mapping, like a real tokenizer's
    return ids


def collect_steps(g: OutputGrammar, outputs: int, seed: int) -> list[tuple[object, int]]:
    """(state, chosen token) for every step of `outputs` random outputs."""
    rng = np.random.default_rng(seed)
    steps = []
    for _ in range(outputs):
        state = g.initial_state()
        while not g.is_done(state):
            ids = g.allowed_ids(state)
            tid = int(ids[rng.integers(len(ids))])
            steps.append((state, tid))
            state = g.advance(state, tid)
    return steps


def ns_per(fn, items, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter_ns()
        for item in items:
            fn(item)
        best = min(best, (time.perf_counter_ns() - t0) / len(items))
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--outputs", type=int, default=2000, help="random outputs to replay")
    parser.add_argument("--repeat", type=int, default=5, help="timing repeats (best is printed)")
    args = parser.parse_args()

    vocab_size = QWEN_VOCAB + len(DEFAULT_VOCABULARY)
    t0 = time.perf_counter()
    base = OutputGrammar(token_to_id(), DEFAULT_VOCABULARY, 448, 336)
    build_ms = (time.perf_counter() - t0) * 1e3
    print(f"grammar build: {build_ms:.1f} ms (448x336 input, vocab {vocab_size})")
    buf = np.empty(vocab_size, dtype=bool)
    for name, g in (("no limits", base),
                    ("live limits", base.with_limits(ActionLimits(pan=(-7.3, 12.1), tilt=(-3, 0.4),
                                                                  zoom=(0, 250))))):
        steps = collect_steps(g, args.outputs, seed=0)
        states = [s for s, _ in steps]
        print(f"[{name}] {len(steps)} steps over {args.outputs} outputs "
              f"({len(steps) / args.outputs:.1f} tokens each)")
        # First pass fills the caches (as the first decisions of a session would); then time warm.
        for s, t in steps:
            g.allowed_ids(s)
            g.advance(s, t)
        fill = lambda s, g=g: g.mask(s, vocab_size, out=buf)  # noqa: E731
        step = lambda st, g=g: g.advance(*st)  # noqa: E731
        print(f"  allowed_ids      {ns_per(g.allowed_ids, states, args.repeat):9.0f} ns/step   <- mask step")
        print(f"  mask(out=buf)    {ns_per(fill, states, args.repeat):9.0f} ns/step   "
              f"(fills a {vocab_size}-entry bool mask)")
        print(f"  advance          {ns_per(step, steps, args.repeat):9.0f} ns/step")
        print(f"  forced_run       {ns_per(g.forced_run, states, args.repeat):9.0f} ns/step")


if __name__ == "__main__":
    main()
