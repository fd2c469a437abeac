"""Runtime benchmark (issue 5): one decision, same image and instruction, three ways, 1 and 2 threads.

    (a) transformers eager fp32 `generate()` with the output grammar as a logits processor
    (b) edge.inference.runtime on the fp32 bundle
    (c) edge.inference.runtime on the int8 bundle

Prints, side by side: end-to-end decision latency (median of --repeats after one warm-up) and peak RSS
(each configuration runs in its own process: its VmHWM), the ratios a/c and b/c, decoder calls per
decision with and without forced runs against the sampled-token count, and ms per decode step of the
int8 decoder against the floor its weight bytes set at the memory bandwidth measured in the same run
(in the int8 process, right after the steps, with the same thread count).

    .venv/bin/python bench/bench_runtime.py --workdir /tmp/bench-runtime [--image-size 448x336]
        [--threads 1,2] [--repeats 3]

The workdir holds (or gets, built with eyevla-export, several minutes) `ckpt/` (the `small`
checkpoint: Qwen2.5-0.5B's text shape, vocabulary 151,936 + 43), `b32/` and `b8/`. Needs ~8 GB RAM.
Random weights: the numbers are speed, not quality. On a shared machine run it when the CPUs are idle.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
INSTRUCTION = "What is the brand of the pen on the table?"


def frame_bgr(width: int = 640, height: int = 480) -> np.ndarray:
    """The benchmark's camera frame: a deterministic pattern with noise (BGR uint8)."""
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:height, 0:width]
    base = np.stack([xx * 255 / width, yy * 255 / height, ((xx // 32 + yy // 32) % 2) * 200], axis=-1)
    return np.clip(base + rng.integers(-30, 31, (height, width, 3)), 0, 255).astype(np.uint8)


def peak_rss_mb() -> float:
    """This process's peak resident set in MB: VmHWM (reset by exec, unlike ru_maxrss, which a child
    inherits from the parent it was forked from)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024  # kB
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


# ---------------------------------------------------------------------------------------------- children
def child_transformers(work: Path, threads: int, repeats: int) -> dict:
    import torch
    from PIL import Image
    from transformers import LogitsProcessor, LogitsProcessorList
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    from edge.inference.bundle import Bundle
    from export.onnx_export import load_checkpoint
    from export.verify import make_grammar

    torch.set_num_threads(threads)
    bundle = Bundle.load(work / "b32", verify_hashes=False)
    loaded = load_checkpoint(work / "ckpt")  # fp32, eager attention
    model, tok = loaded.model, loaded.tokenizer
    pre = bundle.preprocess
    grammar = make_grammar(bundle)  # the runtime's grammar: same tokens, corner separator, bounds
    proc = Qwen2VLImageProcessorPil(min_pixels=pre.min_pixels, max_pixels=pre.max_pixels)
    frame = frame_bgr()

    def decide() -> list[int]:
        image = Image.fromarray(np.ascontiguousarray(frame[:, :, ::-1])).resize(
            (pre.width, pre.height), Image.Resampling.BICUBIC)
        pixels = proc(images=image, return_tensors="pt")
        text = bundle.prompt.render(INSTRUCTION, pre.n_image_tokens)
        ids = torch.tensor([tok.encode(text, add_special_tokens=False)])
        mask_for = grammar.logits_mask_fn(model.config.text_config.vocab_size)
        n = ids.shape[1]

        class Grammar(LogitsProcessor):
            def __call__(self, input_ids, scores):
                allowed = torch.from_numpy(mask_for(input_ids[0, n:].tolist()))
                return scores.masked_fill(~allowed[None, :scores.shape[1]], float("-inf"))

        with torch.no_grad():
            out = model.generate(input_ids=ids, attention_mask=torch.ones_like(ids),
                                 mm_token_type_ids=(ids == model.config.image_token_id).int(),
                                 pixel_values=pixels["pixel_values"], image_grid_thw=pixels["image_grid_thw"],
                                 max_new_tokens=96, do_sample=False,
                                 logits_processor=LogitsProcessorList([Grammar()]))
        tokens = out[0, n:].tolist()
        grammar.parse(tokens)
        return tokens

    tokens = decide()  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        tokens = decide()
        times.append((time.perf_counter() - t) * 1e3)
    return {"decision_ms": statistics.median(times), "tokens": tokens, "peak_rss_mb": peak_rss_mb(),
            "decoder_calls": len(tokens)}  # generate(): one forward per output token (the last unused)


def child_runtime(bundle_dir: Path, threads: int, repeats: int, spin: bool = True) -> dict:
    from edge.inference.runtime import Runtime

    rt = Runtime.load(bundle_dir, threads=threads, spin=spin)
    frame = frame_bgr()
    d = rt.decide(frame, INSTRUCTION)  # warm-up
    runs = []
    for _ in range(repeats):
        runs.append(rt.decide(frame, INSTRUCTION))
    med = sorted(runs, key=lambda r: r.timings.total_ms)[len(runs) // 2]
    off = rt.decide(frame, INSTRUCTION, forced_runs=False)
    # Pure decoder step: one new token at the decision's past length, timed directly.
    dec, emb = rt._decoder, rt._embed
    tid = int(rt.grammar.all_ids[0])
    steps = []
    for _ in range(8):
        pos = dec.positions_buffer(1)
        pos[:] = dec.length
        x = emb.run([tid])
        t = time.perf_counter()
        dec.run(x, pos)
        steps.append((time.perf_counter() - t) * 1e3)
    t = med.timings
    rss = peak_rss_mb()  # before the bandwidth probe's buffer
    # The floor's bandwidth, measured here, right after the steps, with the same thread count.
    bandwidth = read_bandwidth_gbs(threads)
    return {"decision_ms": t.total_ms, "bandwidth_gbs": bandwidth, "preprocess_ms": t.preprocess_ms,
            "vision_ms": t.vision_ms,
            "prefill_ms": t.prefill_ms, "decode_ms": t.decode_ms, "tokens": list(d.tokens),
            "decoder_calls": med.decoder_calls, "sampled_tokens": med.sampled_tokens,
            "forced_tokens": med.forced_tokens, "calls_without_forced_runs": off.decoder_calls,
            "decode_ms_without_forced_runs": off.timings.decode_ms,
            "step_ms_loop": off.timings.decode_ms / max(off.decoder_calls - 1, 1),
            "step_ms_decoder": statistics.median(steps), "past_length": dec.length - len(steps),
            "peak_rss_mb": rss}


# ---------------------------------------------------------------------------------------------- parent
def read_bandwidth_gbs(threads: int = 1, mb: int = 512) -> float:
    """Best-of-5 read bandwidth in GB/s: numpy sums over `mb` MB of float32, split over `threads`
    Python threads (numpy releases the GIL inside the reduction)."""
    from concurrent.futures import ThreadPoolExecutor

    a = np.ones(mb * 1024 * 1024 // 4, dtype=np.float32)
    parts = np.array_split(a, threads)
    with ThreadPoolExecutor(threads) as pool:
        def once() -> None:
            list(pool.map(np.sum, parts))

        once()
        best = min(_timed(once) for _ in range(5))
    return a.nbytes / best / 1e9


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def decoder_weight_bytes(bundle_dir: Path) -> int:
    return sum(p.stat().st_size for p in bundle_dir.iterdir() if p.name.startswith("decoder.onnx"))


def ensure_artifacts(work: Path, image_size: str) -> None:
    def export(*args: str) -> None:
        print("  $ eyevla-export", " ".join(args), flush=True)
        subprocess.run([sys.executable, "-m", "export.cli", *args], cwd=ROOT, check=True)

    if not (work / "ckpt").exists():
        export("tiny", "--size", "small", "--out", str(work / "ckpt"))
    for name, quant in (("b32", "fp32"), ("b8", "int8")):
        if not (work / name / "manifest.json").exists():
            export("build", "--model", str(work / "ckpt"), "--out", str(work / name), "--quantize", quant,
                   "--image-size", image_size, "--force")


def run_child(kind: str, work: Path, threads: int, repeats: int, spin: bool = True) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), OPENBLAS_NUM_THREADS=str(threads),
               MKL_NUM_THREADS=str(threads), TOKENIZERS_PARALLELISM="false")
    cmd = [sys.executable, __file__, "--child", kind, "--workdir", str(work), "--threads", str(threads),
           "--repeats", str(repeats), *([] if spin else ["--no-spin"])]
    out = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    if out.returncode:
        raise SystemExit(f"{kind} ({threads} threads) failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/bench-runtime"))
    ap.add_argument("--image-size", default="448x336", help="model input WxH for bundles built here")
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-spin", action="store_true",
                    help="runtime: idle ORT threads sleep (fairer on a host whose cores others use)")
    ap.add_argument("--child", choices=["transformers", "fp32", "int8"], help=argparse.SUPPRESS)
    args = ap.parse_args()
    work = args.workdir
    if args.child:
        sys.path.insert(0, str(ROOT))
        threads = int(args.threads)
        if args.child == "transformers":
            result = child_transformers(work, threads, args.repeats)
        else:
            result = child_runtime(work / ("b32" if args.child == "fp32" else "b8"), threads, args.repeats,
                                   spin=not args.no_spin)
        print(json.dumps(result))
        return

    work.mkdir(parents=True, exist_ok=True)
    ensure_artifacts(work, args.image_size)
    thread_counts = [int(t) for t in args.threads.split(",")]
    weight_bytes = decoder_weight_bytes(work / "b8")
    results: dict[tuple[str, int], dict] = {}
    for threads in thread_counts:
        for kind in ("transformers", "fp32", "int8"):
            print(f"  running {kind} with {threads} thread(s) ...", flush=True)
            results[kind, threads] = run_child(kind, work, threads, args.repeats, spin=not args.no_spin)

    from edge.inference.bundle import Bundle

    bw = {t: results["int8", t]["bandwidth_gbs"] for t in thread_counts}
    bound_ms = {t: weight_bytes / (bw[t] * 1e9) * 1e3 for t in thread_counts}
    b = Bundle.load(work / "b8", verify_hashes=False)
    print(f"\nsmall checkpoint, model input {b.preprocess.width}x{b.preprocess.height} "
          f"({b.preprocess.n_image_tokens} image tokens), instruction {INSTRUCTION!r}, "
          f"median of {args.repeats} after a warm-up; CPU: {os.cpu_count()} logical cores; ORT threads "
          f"{'sleep' if args.no_spin else 'spin'} when idle\n")
    head = f"{'':22}" + "".join(f"{f'{t} thread' + ('s' if t > 1 else ''):>16}" for t in thread_counts)
    print(head)
    labels = {"transformers": "(a) transformers fp32", "fp32": "(b) runtime fp32", "int8": "(c) runtime int8"}
    for kind, label in labels.items():
        print(f"{label:22}" + "".join(f"{results[kind, t]['decision_ms']:>13.0f} ms" for t in thread_counts))
    for kind in labels:
        print(f"{'peak RSS ' + kind:22}" + "".join(f"{results[kind, t]['peak_rss_mb']:>13.0f} MB"
                                                 for t in thread_counts))
    for num in ("transformers", "fp32"):
        name = "a/c" if num == "transformers" else "b/c"
        ratios = [results[num, t]["decision_ms"] / results["int8", t]["decision_ms"] for t in thread_counts]
        print(f"{'ratio ' + name:22}" + "".join(f"{x:>15.2f}x" for x in ratios))
    for kind in ("fp32", "int8"):
        print(f"{'split ' + kind:22}" + "".join(
            f"{'':3}pre {r['preprocess_ms']:.0f} vis {r['vision_ms']:.0f} fill {r['prefill_ms']:.0f} "
            f"dec {r['decode_ms']:.0f}" for r in (results[kind, t] for t in thread_counts)))
    ref = results["transformers", thread_counts[0]]["tokens"]
    same = {k: all(results[k, t]["tokens"] == ref for t in thread_counts) for k in ("fp32", "int8")}
    print(f"\nsame output tokens as (a): fp32 {same['fp32']}, int8 {same['int8']} "
          f"(output: {len(ref)} tokens)")
    r = results["int8", thread_counts[0]]
    met = r["decoder_calls"] <= r["sampled_tokens"] + 1
    print(f"decoder calls per decision: {r['decoder_calls']} with forced runs, "
          f"{r['calls_without_forced_runs']} without ({r['sampled_tokens']} sampled + {r['forced_tokens']} "
          f"forced tokens); target <= sampled + 1 = {r['sampled_tokens'] + 1}: {'met' if met else 'MISSED'}")
    print(f"int8 decoder weights {weight_bytes / 1e6:.0f} MB (decoder.onnx + .data); output "
          f"{len(results['int8', thread_counts[0]]['tokens'])} tokens")
    for t in thread_counts:
        r = results["int8", t]
        print(f"int8 decode step, {t} thread(s), past ~{r['past_length']}: decoder alone "
              f"{r['step_ms_decoder']:.1f} ms, whole loop {r['step_ms_loop']:.1f} ms per token; "
              f"read bandwidth ({t} thread(s), numpy sum) {bw[t]:.1f} GB/s -> floor {bound_ms[t]:.1f} ms: "
              f"{r['step_ms_decoder'] / bound_ms[t]:.2f}x the floor")
    best = min(thread_counts, key=lambda t: results["int8", t]["decision_ms"])
    speedup = results["transformers", best]["decision_ms"] / results["int8", best]["decision_ms"]
    worst = max(results["int8", t]["step_ms_decoder"] / bound_ms[t] for t in thread_counts)
    print(f"\ntargets: c >= 4x faster than a: {speedup:.2f}x at {best} thread(s) "
          f"({'met' if speedup >= 4 else 'MISSED'}); decode step within 1.5x of the floor: "
          f"worst {worst:.2f}x ({'met' if worst <= 1.5 else 'MISSED'})")


if __name__ == "__main__":
    main()
