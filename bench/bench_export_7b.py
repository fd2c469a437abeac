"""7B-shaped export benchmark (issue 13): stand-in checkpoint -> streamed bundle -> one decision.

    .venv/bin/python bench/bench_export_7b.py --workdir DIR [--weights nbits4] [--keep]
                                              [--skip-standin] [--image IMAGE]
                                              [--verify N] [--skip-formats] [--skip-build]

Phases, each a child process: `eyevla-export standin` (16.6 GB bf16, skipped when DIR/ckpt exists and
--skip-standin), `eyevla-export build --weights W` (the streamed export; skipped when DIR/bundle-W
exists and --skip-build), `eyevla-edge infer --json`,
then `formats`: one decoder layer and the embedding table written in every weight format (x layers =
the decoder size per format, measured rather than computed); with `--verify N`, `eyevla-export verify
--reference-dtype bf16 --n N` after `infer` (how a 32 GB workstation checks a 7B bundle). For each it
prints wall time, the peak of the whole process tree's RSS (sampled every 0.2 s from /proc) and the
lowest free disk seen, so "disk needed beyond checkpoint + bundle" = free before - lowest free - bundle
size.
Not a test: it needs ~22 GB of disk and ~15 minutes on 2 cores. Deletes everything unless --keep.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


def tree_rss(pid: int) -> int:
    """Sum of VmRSS over `pid` and all its descendants, in bytes."""
    children: dict[int, list[int]] = {}
    rss: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/status") as fh:
                fields = dict(line.split(":", 1) for line in fh if ":" in line)
        except OSError:
            continue
        p = int(entry)
        children.setdefault(int(fields["PPid"].strip()), []).append(p)
        rss[p] = int(fields.get("VmRSS", "0 kB").split()[0]) * 1024
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        total += rss.get(p, 0)
        todo.extend(children.get(p, []))
    return total


def run_phase(name: str, cmd: list[str], disk: Path, check: bool = True) -> dict:
    t0 = time.perf_counter()
    free0 = shutil.disk_usage(disk).free
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    peak, low, lines = 0, free0, []
    os.set_blocking(proc.stdout.fileno(), False)
    while proc.poll() is None:
        peak = max(peak, tree_rss(proc.pid))
        low = min(low, shutil.disk_usage(disk).free)
        for line in iter(proc.stdout.readline, ""):
            lines.append(line.rstrip())
            print(f"  {name}| {line.rstrip()}", flush=True)
        time.sleep(0.2)
    for line in proc.stdout.read().splitlines():
        lines.append(line)
        print(f"  {name}| {line}", flush=True)
    if proc.returncode and check:
        raise SystemExit(f"{name} failed (exit {proc.returncode})")
    result = {"phase": name, "exit": proc.returncode, "wall_s": round(time.perf_counter() - t0, 1),
              "peak_tree_rss_gib": round(peak / 2**30, 2),
              "free_before_gb": round(free0 / 1e9, 2), "lowest_free_gb": round(low / 1e9, 2)}
    print(f"phase done: {json.dumps(result)}", flush=True)  # kept even if a later phase is stopped
    return {**result, "lines": lines}


FORMATS_CHILD = """
import json, shutil, sys
from pathlib import Path
from export.decoder_builder import build_decoder, build_embed, text_shape
from export.safetensors_stream import SafetensorsReader
ckpt, out = Path(sys.argv[1]), Path(sys.argv[2])
config = json.loads((ckpt / "config.json").read_text())
layers = text_shape(config)["layers"]
one = {**config, "text_config": {**config["text_config"], "num_hidden_layers": 1}}
ck, sizes = SafetensorsReader(ckpt), {}
for w, e in (("fp32", "fp32"), ("int8", "int8"), ("nbits8", "int8"), ("nbits4", "int4")):
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    layer = build_decoder(ck, one, out / "d.onnx", w)["bytes"]
    table = build_embed(ck, config, out / "e.onnx", e)["bytes"]
    sizes[w] = {"decoder": round(layer * layers / 1e9, 3), "embed_" + e: round(table / 1e9, 3)}
shutil.rmtree(out, ignore_errors=True)
for w in sizes:
    sizes[w]["decoder_vs_fp32"] = round(sizes[w]["decoder"] / sizes["fp32"]["decoder"], 3)
print(json.dumps(sizes))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workdir", required=True, type=Path)
    ap.add_argument("--weights", default="nbits4")
    ap.add_argument("--image", default=None, help="image for `infer` (default: a generated scene)")
    ap.add_argument("--skip-standin", action="store_true")
    ap.add_argument("--keep", action="store_true")
    ap.add_argument("--verify", type=int, default=0, metavar="N",
                    help="also run `verify --reference-dtype bf16` over N prompts")
    ap.add_argument("--skip-formats", action="store_true", help="leave out the per-format size phase")
    ap.add_argument("--skip-build", action="store_true", help="reuse DIR/bundle-W where it exists")
    args = ap.parse_args()
    work = args.workdir
    work.mkdir(parents=True, exist_ok=True)
    ckpt, bundle = work / "ckpt", work / f"bundle-{args.weights}"
    results = []
    if not (args.skip_standin and ckpt.is_dir()):
        results.append(run_phase("standin", [PY, "-m", "export.cli", "standin", "--out", str(ckpt)], work))
    build = [PY, "-m", "export.cli", "build", "--model", str(ckpt), "--out", str(bundle),
             "--weights", args.weights, "--force", "--threads", "2"]
    if not (args.skip_build and (bundle / "manifest.json").is_file()):
        results.append(run_phase("build", build, work))
    sizes = {p.name: round(p.stat().st_size / 1e9, 3) for p in sorted(bundle.iterdir())}
    image = args.image
    if image is None:
        image = str(work / "scene.png")
        from PIL import Image
        Image.new("RGB", (640, 480), (90, 120, 160)).save(image)
    infer = [PY, "-m", "edge.cli", "infer", "--bundle", str(bundle), "--image", image,
             "--instruction", "Look at the red cup.", "--json"]
    results.append(run_phase("infer", infer, work))
    report = {"weights": args.weights, "bundle_files_gb": sizes}
    if args.verify:
        # verify exits 1 on a failed threshold; its report is what we want either way, so keep going
        verify = [PY, "-m", "export.cli", "verify", "--model", str(ckpt), "--bundle", str(bundle),
                  "--reference-dtype", "bf16", "--n", str(args.verify), "--threads", "2"]
        results.append(run_phase("verify", verify, work, check=False))
    if not args.skip_formats:
        formats = [PY, "-c", FORMATS_CHILD, str(ckpt), str(work / "formats")]
        results.append(run_phase("formats", formats, work))
        report["formats_gb"] = json.loads(results[-1]["lines"][-1])
    manifest = json.loads((bundle / "manifest.json").read_text())
    report.update({"stage_seconds": manifest["exporter"]["stage_seconds"],
                   "bundle_gb": round(sum(sizes.values()), 3),
                   "phases": [{k: v for k, v in r.items() if k != "lines"} for r in results]})
    built = next((r for r in results if r["phase"] == "build"), None)
    if built:
        report["disk_beyond_bundle_gb"] = round(built["free_before_gb"] - built["lowest_free_gb"]
                                                - report["bundle_gb"], 2)
    print(json.dumps(report, indent=2))
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
