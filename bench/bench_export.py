"""Export benchmark: the `small` checkpoint (Qwen2.5-0.5B's text shape, vocabulary 151,936 + 43) to an
fp32 and int8 bundles; prints export time, peak RSS, bundle sizes, the int8/fp32 size ratio, and each
int8 decoder's closeness to fp32 and decode-step time.

    .venv/bin/python bench/bench_export.py [--workdir DIR] [--image-size 448x336]
                                           [--exporters dynamo,torchscript]
                                           [--int8-methods dynamic,nbits8] [--keep]

Each phase runs `eyevla-export` in its own process (one torch thread), so its wall time and peak RSS
(the child's ru_maxrss from wait4, which includes the quantizer's own child) belong to that phase alone.
Takes ~15 minutes on 2 cores for both exporters and up to ~7 GB of RAM (the torchscript phases).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def dir_mb(path: Path) -> float:
    return sum(p.stat().st_size for p in path.iterdir() if p.is_file()) / 1e6


def run_phase(name: str, args: list[str]) -> tuple[float, float]:
    """Run `python -m export.cli ARGS`; returns (wall seconds, peak RSS in MB) of that process."""
    t = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "export.cli", *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    assert proc.stdout is not None
    for line in proc.stdout:
        if line.strip() and not any(w in line for w in ("Warning", "warn(", "torchvision", "[torch.onnx]")):
            print(f"    {name}: {line.rstrip()}", flush=True)
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode:
        raise SystemExit(f"{name} failed with exit code {proc.returncode}")
    return time.perf_counter() - t, usage.ru_maxrss / 1024  # Linux reports KiB


def decoder_quality(work: Path, exporter: str, modes: list[str], past: int = 300) -> None:
    """Each int8 decoder against the fp32 one on the same random decode step (one new token after
    `past` cached positions, one ORT thread): cosine and max abs difference of the hidden state, and
    the median step time of 10."""
    import numpy as np
    import onnxruntime as ort

    from edge.inference.bundle import Bundle

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    text = Bundle.load(work / f"bundle-{exporter}-fp32", verify_hashes=False).text
    rng = np.random.default_rng(0)
    feeds = {"inputs_embeds": rng.normal(0, 0.02, (1, 1, text.hidden_size)).astype(np.float32),
             "attention_mask": np.ones((1, past + 1), np.int64),
             "position_ids": np.full((3, 1, 1), past, np.int64)}
    for i in range(text.num_layers):
        for kv in ("key", "value"):
            feeds[f"past_key_values.{i}.{kv}"] = rng.normal(
                size=(1, text.num_kv_heads, past, text.head_dim)).astype(np.float32)
    ref = None
    for mode in modes:
        sess = ort.InferenceSession(str(work / f"bundle-{exporter}-{mode}" / "decoder.onnx"), opts)
        hidden = sess.run(None, feeds)[0].ravel()
        ref = hidden if ref is None else ref
        times = []
        for _ in range(10):
            t = time.perf_counter()
            sess.run(None, feeds)
            times.append((time.perf_counter() - t) * 1e3)
        cos = float(hidden @ ref / (np.linalg.norm(hidden) * np.linalg.norm(ref)))
        print(f"{exporter} {mode} decoder vs fp32: hidden cosine {cos:.5f}, max abs "
              f"{float(np.abs(hidden - ref).max()):.3f}; decode step at past {past}: "
              f"{sorted(times)[5]:.1f} ms (1 thread)", flush=True)
        del sess


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workdir", type=Path, default=None, help="Where to write (default: a temp dir).")
    parser.add_argument("--image-size", default="448x336")
    parser.add_argument("--exporters", default="dynamo,torchscript",
                        help="Comma-separated --exporter values to measure, each fp32 then int8.")
    parser.add_argument("--int8-methods", default="dynamic,nbits8",
                        help="Comma-separated --int8-method values to build and compare with fp32.")
    parser.add_argument("--keep", action="store_true", help="Keep the checkpoint and bundles.")
    args = parser.parse_args()

    work = args.workdir or Path(tempfile.mkdtemp(prefix="bench-export-"))
    work.mkdir(parents=True, exist_ok=True)
    ckpt = work / "small"
    try:
        if not (ckpt / "config.json").is_file():
            wall, rss = run_phase("tiny", ["tiny", "--size", "small", "--out", str(ckpt)])
            print(f"small checkpoint written: {wall:.1f} s, peak RSS {rss:.0f} MB", flush=True)
        ckpt_mb = dir_mb(ckpt)
        print(f"checkpoint: {ckpt_mb:.0f} MB on disk (fp32 safetensors)", flush=True)
        for exporter in args.exporters.split(","):
            sizes = {}
            for mode in ("fp32", *(f"int8-{m}" for m in args.int8_methods.split(","))):
                out = work / f"bundle-{exporter}-{mode}"
                quant = ["--quantize", "fp32"] if mode == "fp32" else \
                    ["--quantize", "int8", "--int8-method", mode.removeprefix("int8-")]
                wall, rss = run_phase(f"build {exporter} {mode}", [
                    "build", "--model", str(ckpt), "--out", str(out), *quant,
                    "--image-size", args.image_size, "--exporter", exporter, "--force"])
                sizes[mode] = dir_mb(out)
                files = ", ".join(f"{p.name} {p.stat().st_size / 1e6:.1f}" for p in sorted(out.iterdir())
                                  if p.stat().st_size > 1e6)
                print(f"export {exporter} {mode}: {wall:.1f} s wall, peak RSS {rss:.0f} MB "
                      f"({rss / ckpt_mb:.2f}x the checkpoint), bundle {sizes[mode]:.1f} MB ({files} MB)",
                      flush=True)
            for mode in sizes:
                if mode != "fp32":
                    print(f"{exporter}: {mode}/fp32 bundle size ratio {sizes[mode] / sizes['fp32']:.3f} "
                          f"({sizes[mode]:.1f} MB / {sizes['fp32']:.1f} MB)", flush=True)
            decoder_quality(work, exporter, list(sizes))
    finally:
        if not args.keep and args.workdir is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
