#!/usr/bin/env bash
# Issue 16's GPU check, prepared for a session that is lent a GPU (not yet run: none was lent so far).
# It builds a `cuda` and a `tensorrt` bundle of the `small` stand-in and of the reference model,
# then prints the per-stage times and the token check against the CPU bundle per provider list.
# A GPU-resident KV cache shows in `decoder kv_cache=cuda` of the event=providers log line.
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
    EYEVLA_LOG_LEVEL=info PYTHONPATH=. "$py" bench/bench_providers.py \
        --bundle "$work/$name-cpu" --providers cpu --threads 1 --frames 3 --reps 3
    PYTHONPATH=. "$py" bench/bench_providers.py --bundle "$work/$name-cuda" \
        --providers cuda --providers "cuda,cpu" --threads 1 --frames 3 --reps 5
    PYTHONPATH=. "$py" bench/bench_providers.py --bundle "$work/$name-tensorrt" \
        --providers "tensorrt:cache=$work/trt-cache,cuda" --threads 1 --frames 3 --reps 5 || true
done
