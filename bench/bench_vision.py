"""Faster vision tower options side by side (issue 16): time per decision and effect on the answer.

    PYTHONPATH=. .venv/bin/python bench/bench_vision.py --bundle /tmp/psmall-int8 \
        --small-bundle /tmp/psmall-int8-336 --ov-python /tmp/ovvenv/bin/python --threads 1 --threads 2

Options, each as the vision graph of the same Runtime (the `--bundle`'s decoder, embed and lm_head):
- `fp32`: today's vision.onnx on the CPU EP (the reference);
- `int8-qoperator`, `int8-qdq`: static int8 (export.vision_quant; calibrated on `--calib` train-split
  episode frames, preprocessed as the runtime does);
- `fp16`: fp16 weights and activations (onnxruntime.transformers.float16, fp32 I/O kept);
- `openvino-fp32`, `openvino-bf16`: the OpenVINO EP (in the `--ov-python` venv, onnxruntime-openvino),
  bf16 through `load_config` INFERENCE_PRECISION_HINT (its `precision=BF16` is refused on CPU:
  "CPU only supports FP32, ACCURACY", and ORT then falls back to the CPU EP with only a warning);
- `small-image`: `--small-bundle`, the same checkpoint exported for a smaller model input.

Per option and thread count: vision median ms over `--reps` passes over `--frames` eval-split frames
(448x336 camera frames), the max abs difference of its image features from fp32's, the decisions'
greedy tokens equal to fp32's (n/frames; for the OpenVINO rows, to the same venv's CPU-EP fp32, since
its onnxruntime differs), and the mean largest bbox corner shift from fp32's (frame pixels).
With a random-weight checkpoint, token agreement is weak evidence: such a model's answer barely
depends on the image, so only the feature difference measures the vision graph's error well.
"""

from __future__ import annotations

import argparse
import json
import logging
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from edge.inference.runtime import Runtime, session_options

FRAME_SIZE = (448, 336)  # the camera frames the episodes render (every option sees the same frames)
BF16_CONFIG = json.dumps({"CPU": {"INFERENCE_PRECISION_HINT": "bf16"}})


def eval_frames(count: int) -> list[tuple[np.ndarray, str]]:
    """(BGR frame, instruction) of `count` eval-split episodes (seed 0)."""
    from edge.sim.episodes import EpisodeSettings, make_episodes

    settings = EpisodeSettings.from_spec(f"sim:generate?w={FRAME_SIZE[0]}&h={FRAME_SIZE[1]}&hfov=58")
    episodes = make_episodes(seed=0, count=count, settings=settings)
    return [(ep.start_frame(), ep.instruction) for ep in episodes]


def measure(bundle: str, vision: str | None, providers: list, threads: int, frames, reps: int) -> dict:
    """Vision ms (median), features and decisions of one option; `vision` replaces the bundle's graph."""
    import onnxruntime as ort

    rt = Runtime.load(bundle, threads=threads, verify=False)
    if vision is not None:  # the option's graph in place of the bundle's (same input name and shape)
        rt._vision = ort.InferenceSession(vision, session_options(threads), providers=providers)
    prepared = [rt.prepare(f) for f, _ in frames]
    features = [rt.image_features(p) for p in prepared]  # also the warm-up (OpenVINO compiles here)
    times = []
    for _ in range(reps):
        for p in prepared:
            t0 = time.perf_counter()
            rt.image_features(p)
            times.append((time.perf_counter() - t0) * 1e3)
    decisions = [rt.decide(f, text) for f, text in frames]
    return {"vision_ms": statistics.median(times), "features": features,
            "tokens": [list(d.tokens) for d in decisions], "bbox": [list(d.bbox) for d in decisions],
            "providers": rt._vision.get_providers()}


def compare(row: dict, ref: dict) -> dict:
    """Effect on the answer of `row` against the fp32 reference `ref`."""
    diff = None
    if all(a.shape == b.shape for a, b in zip(row["features"], ref["features"], strict=True)):
        diff = max(float(np.abs(a - b).max()) for a, b in zip(row["features"], ref["features"], strict=True))
    same = sum(a == b for a, b in zip(row["tokens"], ref["tokens"], strict=True))
    shift = statistics.mean(float(np.abs(np.subtract(a, b)).max())
                            for a, b in zip(row["bbox"], ref["bbox"], strict=True))
    return {"feature_diff": diff, "same_tokens": f"{same}/{len(ref['tokens'])}", "bbox_shift_px": shift}


def build_options(bundle: str, work: Path, calib: int) -> dict[str, str]:
    """Write the quantized and fp16 vision graphs into `work`; their paths by option name."""
    import onnx
    from onnxruntime.transformers.float16 import convert_float_to_float16

    from edge.inference.bundle import Bundle
    from export.vision_quant import calibration_frames, quantize_vision_static

    b = Bundle.load(bundle, verify_hashes=False)
    frames = calibration_frames(b.preprocess, calib, frame_size=FRAME_SIZE)
    out = {}
    for fmt in ("qoperator", "qdq"):
        out[f"int8-{fmt}"] = str(work / f"vision.int8-{fmt}.onnx")
        if not Path(out[f"int8-{fmt}"]).exists():  # a 7B tower's calibration takes minutes: reuse it
            quantize_vision_static(b.vision_path, out[f"int8-{fmt}"], frames, fmt=fmt)
    out["fp16"] = str(work / "vision.fp16.onnx")
    if not Path(out["fp16"]).exists():
        # Past 2 GB (a 7B tower) the converter's shape inference cannot serialise the model: skip it,
        # and write the fp16 graph's weights (1.35 GB at 7B) beside it.
        large = Path(str(b.vision_path) + ".data").exists()
        model = convert_float_to_float16(onnx.load(str(b.vision_path)), keep_io_types=True,
                                         disable_shape_infer=large)
        onnx.save(model, out["fp16"], save_as_external_data=large, all_tensors_to_one_file=True,
                  location=Path(out["fp16"]).name + ".data")
    return out


def child_openvino(args) -> int:
    """In the OpenVINO venv: the OpenVINO options, compared with the parent's saved fp32 reference."""
    frames = eval_frames(args.frames)
    ref_all = json.loads(Path(args.child_ov, "ref.json").read_text())
    rows = []
    for threads in args.threads:
        ref = ref_all[str(threads)]
        ref["features"] = list(np.load(Path(args.child_ov, f"ref{threads}.npy")))
        # This venv's onnxruntime is another version: its own CPU-EP decisions are the token reference
        # for the OpenVINO rows (the decoder runs on its CPU EP), and are compared with the parent's.
        local = measure(args.bundle, None, ["CPUExecutionProvider"], threads, frames, args.reps)
        rows.append({"option": "fp32 (ort-openvino's CPU EP)", "threads": threads,
                     "vision_ms": local["vision_ms"], "providers": local["providers"], **compare(local, ref)})
        vision = str(Path(args.bundle) / "vision.onnx")
        for name, opts in (("openvino-fp32", {"precision": "FP32"}),
                           ("openvino-bf16", {"load_config": BF16_CONFIG})):
            opts = {"device_type": "CPU", "num_of_threads": str(threads), **opts}
            ov = [("OpenVINOExecutionProvider", opts)]
            row = measure(args.bundle, vision, ov, threads, frames, args.reps)
            effect = compare(row, ref)
            effect["same_tokens"] = compare(row, local)["same_tokens"]
            rows.append({"option": name, "threads": threads, "vision_ms": row["vision_ms"],
                         "providers": row["providers"], **effect})
    print(json.dumps(rows))
    return 0


def run_openvino(args, refs: dict[int, dict], work: Path) -> list[dict]:
    """The OpenVINO rows from a child process in `--ov-python` (it has onnxruntime-openvino)."""
    (work / "ref.json").write_text(json.dumps({str(t): {k: r[k] for k in ("tokens", "bbox")}
                                               for t, r in refs.items()}))
    for t, r in refs.items():
        np.save(work / f"ref{t}.npy", np.stack(r["features"]))
    cmd = [args.ov_python, __file__, "--child-ov", str(work), "--bundle", args.bundle,
           "--frames", str(args.frames), "--reps", str(args.reps)]
    for t in args.threads:
        cmd += ["--threads", str(t)]
    done = subprocess.run(cmd, capture_output=True, text=True, env={"PYTHONPATH": str(Path.cwd())})
    if done.returncode != 0:
        print(f"openvino child failed:\n{done.stderr[-2000:]}", file=sys.stderr)
        return []
    return json.loads(done.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", default="/tmp/psmall-int8")
    ap.add_argument("--small-bundle", help="the same checkpoint built with a smaller --image-size")
    ap.add_argument("--ov-python", help="python of a venv with onnxruntime-openvino")
    ap.add_argument("--threads", action="append", type=int)
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--calib", type=int, default=16, help="calibration frames (train split)")
    ap.add_argument("--work", default="/tmp/bench_vision")
    ap.add_argument("--child-ov", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    args.threads = args.threads or [1]
    logging.disable(logging.WARNING)
    if args.child_ov:
        return child_openvino(args)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    options = build_options(args.bundle, work, args.calib)
    frames = eval_frames(args.frames)
    cpu = ["CPUExecutionProvider"]
    rows, refs = [], {}
    for threads in args.threads:
        refs[threads] = ref = measure(args.bundle, None, cpu, threads, frames, args.reps)
        runs = [("fp32", args.bundle, None), *((k, args.bundle, v) for k, v in options.items())]
        if args.small_bundle:
            runs.append(("small-image", args.small_bundle, None))
        for name, bundle, vision in runs:
            row = ref if name == "fp32" else measure(bundle, vision, cpu, threads, frames, args.reps)
            rows.append({"option": name, "threads": threads, "vision_ms": row["vision_ms"],
                         "providers": row["providers"], **compare(row, ref)})
    if args.ov_python:
        rows += run_openvino(args, refs, work)
    base = {r["threads"]: r["vision_ms"] for r in rows if r["option"] == "fp32"}
    print("| option | threads | vision ms (median) | speed-up vs fp32 | max abs feature diff | "
          "same tokens as fp32 | bbox shift px (mean) |")
    print("|---|---|---|---|---|---|---|")
    for r in sorted(rows, key=lambda r: (r["threads"], r["option"] != "fp32")):
        diff = "n/a (other size)" if r["feature_diff"] is None else f"{r['feature_diff']:.4f}"
        print(f"| {r['option']} | {r['threads']} | {r['vision_ms']:.1f} | "
              f"{base[r['threads']] / r['vision_ms']:.2f}x | {diff} | {r['same_tokens']} | "
              f"{r['bbox_shift_px']:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
