#!/usr/bin/env bash
# Issue 16's GPU check, prepared for a session that is lent a GPU (not yet run: none was lent so far).
# It builds a `cuda` and a `tensorrt` bundle of the `small` stand-in and of the reference model,
# then prints per-stage times per provider list, tokens checked against the CPU provider on the same graphs.
# The providers per graph and where the decoder's KV cache lives (kv_cache: cuda = GPU-resident) are
# printed from `Runtime.providers_in_use` for each accelerator bundle.
# Usage (repository root, onnxruntime-gpu in place of onnxruntime):
#   bash bench/gpu_check.sh [WORKDIR]          # about 5 minutes on an H100
set -euo pipefail
work=${1:-/tmp/gpu-check}
py=${PYTHON:-.venv/bin/python}
mkdir -p "$work"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv || true
"$py" -c "import onnxruntime as o; print('onnxruntime', o.__version__, o.get_available_providers())"
[ -d "$work/small" ] || "$py" -m export.cli tiny --out "$work/small" --size small
for ckpt in "$work/small" export/reference_checkpoint; do
    name=$(basename "$ckpt")
    size=$([ "$name" = small ] && echo 448x336 || echo 224x168)
    for target in cpu cuda tensorrt; do
        weights=$([ "$target" = tensorrt ] && echo fp32 || echo "")
        "$py" -m export.cli build --model "$ckpt" --out "$work/$name-$target" --target "$target" \
            --image-size "$size" ${weights:+--weights $weights} --force > "$work/$name-$target.log"
    done
    for b in cuda tensorrt; do
        PYTHONPATH=. "$py" -c "import sys, json; from edge.inference.runtime import Runtime
print(sys.argv[1], json.dumps(Runtime.load(sys.argv[1], providers=sys.argv[2]).providers_in_use))" \
            "$work/$name-$b" "$([ $b = cuda ] && echo cuda || echo "tensorrt:cache=$work/trt-cache,cuda")" || true
    done
    PYTHONPATH=. "$py" bench/bench_providers.py \
        --bundle "$work/$name-cpu" --providers cpu --threads 1 --frames 3 --reps 3
    PYTHONPATH=. "$py" bench/bench_providers.py --bundle "$work/$name-cuda" \
        --providers cpu --providers cuda --providers "cuda,cpu" --threads 1 --frames 3 --reps 5
    PYTHONPATH=. "$py" bench/bench_providers.py --bundle "$work/$name-tensorrt" \
        --providers cpu --providers "tensorrt:cache=$work/trt-cache,cuda" --threads 1 --frames 3 --reps 5 || true
done
