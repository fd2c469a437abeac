"""A 7B decision stage by stage, against the floors this CPU sets, measured in the same run.

    .venv/bin/python bench/bench_7b.py --workdir DIR [--bundle NAME[=WEIGHTS]]... [--threads 1,2]
                                       [--repeats 2] [--image-size 448x336]

`DIR/ckpt` is the 7B-shaped stand-in (`eyevla-export standin`, 16.6 GB bf16; made when missing) and
`DIR/NAME` a bundle built from it (`eyevla-export build`, with `--weights WEIGHTS` when given, else
build's default for `--target cpu`; made when missing). Default: one bundle `int8` in the default format.

Per bundle and thread count, in a child process of its own (the bundle's RSS is ~9 GiB):
- one decision (after a warm-up) with the prompt-head cache on and off, median of `--repeats`: vision,
  the prompt head (33 positions; 0 when cached), prefill (the rest), decode per decoder call, whole
  decision, peak RSS;
- the floors, measured right after in the same process at the same thread count: the best of
  onnxruntime's fp32 MatMul and int8 MatMulInteger (7-bit weights, the bundle's format) at the
  prefill's and the vision tower's GEMM shapes -> the seconds their multiply-adds need at that rate;
  numpy read bandwidth -> the ms one decode call needs to read the decoder's weights once.
Then `onnxruntime-genai`'s prefill and step where it is installed and `DIR/genai` holds a model built
by its model builder from the same checkpoint (otherwise it says so).

The table names the CPU (model, ISA flags) and onnxruntime's version. Not a test: a first run builds
for ~20 minutes and needs ~30 GB of disk and ~12 GiB of RAM; later runs reuse DIR.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
from bench_runtime import INSTRUCTION, _timed, frame_bgr, read_bandwidth_gbs  # noqa: E402

HEAD_POSITIONS = 33  # system prompt through <|vision_start|>: the prompt head the runtime caches


# ------------------------------------------------------------------------------------------- shapes
def linear_params(config: dict) -> dict[str, list[tuple[int, int]]]:
    """The (in, out) shapes of every linear layer of the text decoder and the vision tower."""
    t = config.get("text_config", config)
    h, inter, layers = t["hidden_size"], t["intermediate_size"], t["num_hidden_layers"]
    kv = t["num_key_value_heads"] * (h // t["num_attention_heads"])
    text = [(h, h), (h, kv), (h, kv), (h, h), (h, inter), (h, inter), (inter, h)] * layers
    v = config["vision_config"]
    vh, vi, depth = v["hidden_size"], v["intermediate_size"], v["depth"]
    merge = v.get("spatial_merge_size", 2)
    vision = [(vh, 3 * vh), (vh, vh), (vh, vi), (vh, vi), (vi, vh)] * depth
    vision += [(vh * merge * merge, vh * merge * merge), (vh * merge * merge, v.get("out_hidden_size", h))]
    return {"text": text, "vision": vision}


def gemm_ops(shapes: list[tuple[int, int]], rows: int) -> float:
    """Multiply-adds x 2 of `rows` positions through every layer in `shapes`."""
    return 2.0 * rows * sum(k * n for k, n in shapes)


# ------------------------------------------------------------------------------------------- floors
def gemm_gops(m: int, k: int, n: int, fmt: str, threads: int) -> float:
    """Best-of-3 GOPS of one [m x k] x [k x n] layer in onnxruntime: `fmt` "int8" (the bundle's
    DynamicQuantizeLinear -> MatMulInteger, 7-bit weights) or "fp32" (MatMul)."""
    import onnxruntime as ort
    from bench_int8_formats import linear_graph
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(0)
    w = (rng.standard_normal((n, k)) * 0.02).astype(np.float32)
    if fmt == "int8":
        graph = linear_graph(w, "s8-7bit")
    else:
        node = helper.make_node("MatMul", ["x", "w"], ["y"])
        g = helper.make_graph([node], "fp32",
                              [helper.make_tensor_value_info("x", TensorProto.FLOAT, [None, k])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [None, n])],
                              [numpy_helper.from_array(np.ascontiguousarray(w.T), "w")])
        model = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
        model.ir_version = 8
        graph = model.SerializeToString()
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.log_severity_level = 3
    session = ort.InferenceSession(graph, opts, providers=["CPUExecutionProvider"])
    x = rng.standard_normal((m, k)).astype(np.float32)
    session.run(None, {"x": x})
    best = min(_timed(lambda: session.run(None, {"x": x})) for _ in range(3))
    return 2.0 * m * k * n / best / 1e9


def peak_rss_gib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 2**20
    return float("nan")


# ------------------------------------------------------------------------------------------- child
def child(bundle_dir: Path, config: dict, threads: int, repeats: int) -> dict:
    """One bundle at one thread count: stages with the prompt-head cache on and off, then floors."""

    from edge.inference.runtime import Runtime
    from edge.inference.threads import auto_threads

    t = time.perf_counter()
    rt = Runtime.load(bundle_dir, threads=threads)
    load_s = time.perf_counter() - t
    frame = frame_bgr()
    rt.decide(frame, INSTRUCTION)  # warm-up: sessions, arenas, the head's KV
    out: dict = {"threads": threads, "load_s": load_s, "auto": auto_threads(bundle_dir)[1]}
    for cache in (True, False):
        rt.prompt_cache = cache
        rt._head_cache = None if not cache else rt._head_cache
        runs = [rt.decide(frame, INSTRUCTION) for _ in range(repeats)]
        med = sorted(runs, key=lambda d: d.timings.total_ms)[len(runs) // 2]
        tm = med.timings
        head_ms = tm.total_ms - tm.preprocess_ms - tm.vision_ms - tm.prefill_ms - tm.decode_ms
        out["cache" if cache else "nocache"] = {
            "vision_s": tm.vision_ms / 1e3, "head_s": max(head_ms, 0.0) / 1e3,
            "prefill_s": tm.prefill_ms / 1e3,
            "decode_ms_per_call": tm.decode_ms / max(med.decoder_calls - 1, 1),
            "decoder_calls": med.decoder_calls, "prompt_tokens": med.prompt_tokens,
            "decision_s": tm.total_ms / 1e3, "tokens": list(med.tokens),
            "all_s": [round(d.timings.total_ms / 1e3, 2) for d in runs]}
    out["same_tokens_cache_vs_not"] = out["cache"]["tokens"] == out["nocache"]["tokens"]
    out["peak_rss_gib"] = peak_rss_gib()
    quantization = json.loads((bundle_dir / "manifest.json").read_text()).get("quantization", {})
    out["weights"], out["vision_format"] = quantization.get("weight_format"), quantization.get("vision")
    out["weight_bits"] = quantization.get("decoder", {}).get("weight_bits", 8)
    decoder_bytes = sum(p.stat().st_size for p in bundle_dir.iterdir() if p.name.startswith("decoder.onnx"))
    head_bytes = sum(p.stat().st_size for p in bundle_dir.iterdir() if p.name.startswith("lm_head"))
    del rt

    shapes = linear_params(config)
    t_cfg = config.get("text_config", config)
    prefill_rows = out["cache"]["prompt_tokens"] - HEAD_POSITIONS  # what a cached decision prefills
    h, inter = t_cfg["hidden_size"], t_cfg["intermediate_size"]
    v = config["vision_config"]
    patches = _image_tokens(bundle_dir) * v.get("spatial_merge_size", 2) ** 2
    floors = {}
    for fmt in ("int8", "fp32"):
        floors[f"prefill_{fmt}_gops"] = gemm_gops(prefill_rows, h, inter, fmt, threads)
        floors[f"vision_{fmt}_gops"] = gemm_gops(patches, v["hidden_size"], v["intermediate_size"], fmt,
                                                 threads)
    best_text = max(floors["prefill_int8_gops"], floors["prefill_fp32_gops"])
    best_vision = max(floors["vision_int8_gops"], floors["vision_fp32_gops"])
    floors["prefill_s"] = gemm_ops(shapes["text"], prefill_rows) / best_text / 1e9
    floors["head_s"] = gemm_ops(shapes["text"], HEAD_POSITIONS) / best_text / 1e9
    floors["vision_s"] = gemm_ops(shapes["vision"], patches) / best_vision / 1e9
    floors["bandwidth_gbs"] = read_bandwidth_gbs(threads, mb=1024)
    floors["decode_ms"] = (decoder_bytes + head_bytes) / floors["bandwidth_gbs"] / 1e6
    floors["decoder_gb"] = (decoder_bytes + head_bytes) / 1e9
    out["floors"] = floors
    out["prefill_rows"], out["patches"] = prefill_rows, patches
    return out


def _image_tokens(bundle_dir: Path) -> int:
    image = json.loads((bundle_dir / "manifest.json").read_text())["image"]
    return int(image["n_image_tokens"])


def genai_child(model_dir: Path, threads: int, prompt_tokens: int) -> dict:
    """onnxruntime-genai on a model its builder made: prefill of `prompt_tokens` and the step after."""
    import onnxruntime_genai as og

    config = og.Config(str(model_dir))
    config.clear_providers()
    model = og.Model(config)
    params = og.GeneratorParams(model)
    params.set_search_options(max_length=prompt_tokens + 16, do_sample=False)
    os.environ["OMP_NUM_THREADS"] = str(threads)
    gen = og.Generator(model, params)
    ids = np.random.default_rng(0).integers(100, 20000, prompt_tokens).astype(np.int32)
    t = time.perf_counter()
    gen.append_tokens(ids)
    prefill_s = time.perf_counter() - t
    steps = []
    for _ in range(8):
        t = time.perf_counter()
        gen.generate_next_token()
        steps.append((time.perf_counter() - t) * 1e3)
    return {"prefill_s": prefill_s, "step_ms": statistics.median(steps)}


# ------------------------------------------------------------------------------------------- parent
def ensure(work: Path, bundles: list[tuple[str, str | None]], image_size: str) -> None:
    def export(*args: str) -> None:
        print("  $ eyevla-export", " ".join(args), flush=True)
        t = time.perf_counter()
        subprocess.run([sys.executable, "-m", "export.cli", *args], cwd=ROOT, check=True)
        print(f"    {time.perf_counter() - t:.0f} s", flush=True)

    if not (work / "ckpt" / "config.json").exists():
        export("standin", "--out", str(work / "ckpt"))
    for name, weights in bundles:
        if not (work / name / "manifest.json").exists():
            export("build", "--model", str(work / "ckpt"), "--out", str(work / name),
                   "--image-size", image_size, *(["--weights", weights] if weights else []), "--force")


def run_child(args: list[str], threads: int) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), TOKENIZERS_PARALLELISM="false")
    out = subprocess.run([sys.executable, __file__, *args], cwd=ROOT, env=env, capture_output=True, text=True)
    if out.returncode:
        raise SystemExit(f"child {args} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def table(results: list[dict], cpu: str, ort_version: str) -> str:
    rows = [f"cpu: {cpu}; onnxruntime {ort_version}", "",
            "| bundle | threads | cache | vision s | head s | prefill s | decode ms/call | calls "
            "| decision s | RSS GiB |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        for key in ("cache", "nocache"):
            s = r[key]
            rows.append(f"| {r['bundle']} | {r['threads']} | {'on' if key == 'cache' else 'off'} "
                        f"| {s['vision_s']:.2f} | {s['head_s']:.2f} | {s['prefill_s']:.2f} "
                        f"| {s['decode_ms_per_call']:.0f} | {s['decoder_calls']} | {s['decision_s']:.2f} "
                        f"| {r['peak_rss_gib']:.2f} |")
    rows += ["", "floors (measured in the same child, same threads):", "",
             "| bundle | threads | GEMM GOPS prefill int8 / fp32 | vision int8 / fp32 | bandwidth GB/s "
             "| vision s: got / floor | prefill s: got / floor | decode ms: got / floor |",
             "|---|---|---|---|---|---|---|---|"]
    for r in results:
        f, s = r["floors"], r["cache"]
        rows.append(
            f"| {r['bundle']} | {r['threads']} | {f['prefill_int8_gops']:.0f} / {f['prefill_fp32_gops']:.0f} "
            f"| {f['vision_int8_gops']:.0f} / {f['vision_fp32_gops']:.0f} | {f['bandwidth_gbs']:.1f} "
            f"| {s['vision_s']:.2f} / {f['vision_s']:.2f} ({s['vision_s'] / f['vision_s']:.2f}x) "
            f"| {s['prefill_s']:.2f} / {f['prefill_s']:.2f} ({s['prefill_s'] / f['prefill_s']:.2f}x) "
            f"| {s['decode_ms_per_call']:.0f} / {f['decode_ms']:.0f} "
            f"({s['decode_ms_per_call'] / f['decode_ms']:.2f}x) |")
    by = {(r["bundle"], r["threads"]): r for r in results}
    rows.append("")
    for r in results:
        one = by.get((r["bundle"], 1))
        if one is not None and r["threads"] != 1:
            ratio = one["nocache"]["decision_s"] / r["cache"]["decision_s"]
            rows.append(f"{r['bundle']}: {r['threads']} threads + head cache vs 1 thread without it "
                        f"(the old default): {ratio:.2f}x faster")
        rows.append(f"{r['bundle']} @ {r['threads']}: same tokens with and without the head cache: "
                    f"{r['same_tokens_cache_vs_not']}; threads = 0 (auto) picks {r['auto']}")
    return "\n".join(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", type=Path, required=True)
    parser.add_argument("--bundle", action="append", help="NAME or NAME=WEIGHTS (default: int8)")
    parser.add_argument("--threads", default="1,2")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--image-size", default="448x336")
    parser.add_argument("--json", type=Path, help="also write the results here")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    parser.add_argument("--genai", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--prompt-tokens", type=int, default=246, help=argparse.SUPPRESS)
    args = parser.parse_args()
    work = args.workdir
    config = json.loads((work / "ckpt" / "config.json").read_text()) if (work / "ckpt").exists() else {}
    if args.child:
        threads = int(args.threads)
        result = (genai_child(Path(args.child), threads, args.prompt_tokens) if args.genai
                  else child(work / args.child, config, threads, args.repeats))
        print(json.dumps(result))
        return

    import onnxruntime as ort

    from edge.inference.cpu import detect

    bundles = [(b.split("=")[0], b.split("=")[1] if "=" in b else None) for b in (args.bundle or ["int8"])]
    ensure(work, bundles, args.image_size)
    config = json.loads((work / "ckpt" / "config.json").read_text())
    results = []
    for name, _ in bundles:
        for threads in (int(t) for t in args.threads.split(",")):
            print(f"  {name} at {threads} threads ...", flush=True)
            r = run_child(["--child", name, "--workdir", str(work), "--threads", str(threads),
                           "--repeats", str(args.repeats)], threads)
            r["bundle"] = name
            results.append(r)
    print(table(results, detect().summary(), ort.__version__))
    try:
        import onnxruntime_genai  # noqa: F401
        genai = work / "genai"
        if genai.is_dir():
            for threads in (int(t) for t in args.threads.split(",")):
                g = run_child(["--child", str(genai), "--genai", "--workdir", str(work), "--threads",
                               str(threads), "--prompt-tokens", str(results[0]["cache"]["prompt_tokens"])],
                              threads)
                print(f"onnxruntime-genai ({genai}), {threads} threads: prefill {g['prefill_s']:.2f} s, "
                      f"step {g['step_ms']:.0f} ms")
        else:
            print(f"onnxruntime-genai installed, but {genai} holds no model from its builder: skipped")
    except ImportError:
        print("onnxruntime-genai not installed: its prefill and step not measured")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
