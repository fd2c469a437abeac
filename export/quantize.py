"""Weights after the graphs: lm_head as numpy, and int8 quantization of the decoder and embedding.

int8 bundles (docs/bundle.md):
- decoder.onnx: `onnxruntime.quantization.quantize_dynamic`, weights QInt8 for MatMul (every linear
  layer: q/k/v/o projections and the MLP), per output channel; activations are quantized on the fly.
- embed.onnx: the embedding table's Gather, QInt8 (a 7B table is 2 GB in fp32, read a row at a time).
- lm_head.int8.npy + lm_head.scale.npy: symmetric per-row int8
  (`edge.inference.bundle.quantize_rows_int8`), so the runtime dequantizes only the rows the grammar allows.
- vision.onnx stays fp32: it runs once per decision on a few hundred patches. MatMul int8 on the tiny
  model moved the image features by 1.1% of their peak, and its effect on a real model's bbox is not
  measured, so it is not "measured harmless".

Graphs over 256 MiB are quantized in a child process (see `quantize_graph`): bench/bench_export.py
measured the quantizer at ~3x the decoder's size, on top of the exporting process's torch model.
"""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from edge.inference import bundle as fmt
from export.weights import INT8_WEIGHT_BITS

DECODER_OPS = ("MatMul",)
EMBED_OPS = ("Gather",)
INT8_METHODS = ("dynamic", "nbits8")
NBITS_BLOCK = 32  # weights per scale along K for nbits8


# Graphs above this are quantized in a fresh process: the quantizer alone peaks at ~3x the graph, and
# the exporting process still holds the torch model (and dynamo's caches keep it alive).
CHILD_PROCESS_BYTES = 256 << 20


def quantize_graph(path: Path, op_types: tuple[str, ...], per_channel: bool, method: str = "dynamic") -> None:
    """Replace the ONNX graph at `path` (and its external data, if any) by its int8 version.

    method: "dynamic" (quantize_dynamic: int8 weights, activations quantized per tensor at run time,
    MatMulInteger) or "nbits8" (MatMul only: MatMulNBits, 8-bit symmetric weights in blocks of
    NBITS_BLOCK along K, int8 compute per block, accuracy_level 4).

    Large graphs (weights over CHILD_PROCESS_BYTES) are quantized in a child Python process, so the
    peak RAM of an export is the larger of the two, not their sum.
    """
    external = path.with_name(path.name + ".data")
    size = path.stat().st_size + (external.stat().st_size if external.exists() else 0)
    if method not in INT8_METHODS:
        raise ValueError(f"int8 method {method!r} is not one of {INT8_METHODS}")
    if size <= CHILD_PROCESS_BYTES:
        _quantize_in_place(path, op_types, per_channel, method)
        return
    # A plain child interpreter (not multiprocessing's spawn, which re-imports the caller's __main__).
    cmd = [sys.executable, "-m", "export.quantize", str(path), ",".join(op_types), str(int(per_channel)),
           method]
    root = str(Path(__file__).resolve().parents[1])  # this checkout, installed or not
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p)}
    try:
        result = subprocess.run(cmd, check=False, env=env)
    except OSError as exc:
        raise RuntimeError(f"cannot start the quantizer process for {path} ({exc})") from exc
    if result.returncode != 0:
        raise RuntimeError(f"quantizing {path} failed in its child process (exit code {result.returncode}); "
                           f"see the error above")


def _quantize_in_place(path: Path, op_types: tuple[str, ...], per_channel: bool, method: str) -> None:
    from onnxruntime.quantization import QuantType, quantize_dynamic

    external = path.with_name(path.name + ".data")
    work = Path(tempfile.mkdtemp(prefix=f".q-{path.stem}-", dir=path.parent))
    root = logging.getLogger()
    root.addFilter(_drop_preprocess_hint)
    try:
        out = work / path.name
        if method == "nbits8":
            import onnx
            from onnxruntime.quantization.matmul_nbits_quantizer import MatMulNBitsQuantizer

            quantizer = MatMulNBitsQuantizer(onnx.load(str(path)), bits=8, block_size=NBITS_BLOCK,
                                             is_symmetric=True, accuracy_level=4,
                                             op_types_to_quantize=op_types)
            quantizer.process()
            quantizer.model.save_model_to_file(str(out), use_external_data_format=external.exists())
        else:
            # reduce_range: 7-bit weights, exact on CPUs without VNNI too (export/weights.py,
            # INT8_WEIGHT_BITS); the embedding's Gather table is dequantized in float and keeps 8.
            quantize_dynamic(str(path), str(out), op_types_to_quantize=list(op_types),
                             per_channel=per_channel, weight_type=QuantType.QInt8,
                             reduce_range="MatMul" in op_types,
                             use_external_data_format=external.exists())
        if external.exists():
            external.unlink()
        for produced in work.iterdir():  # the graph, and its .data file when external
            os.replace(produced, path.parent / produced.name)
    finally:
        root.removeFilter(_drop_preprocess_hint)
        shutil.rmtree(work, ignore_errors=True)


def _drop_preprocess_hint(record: logging.LogRecord) -> bool:
    # quantize_dynamic logs a hint to run ORT's shape-inference pre-processing on every call; it is
    # meant for static (calibrated) quantization of CNNs and is noise here.
    return "pre-processing before quantization" not in record.getMessage()


def write_lm_head(weight: np.ndarray, directory: Path, mode: str) -> dict[str, Any]:
    """lm_head `[vocab, hidden]` as lm_head.npy (fp32) or lm_head.int8.npy + lm_head.scale.npy."""
    w = np.ascontiguousarray(weight, dtype=np.float32)
    if mode == "fp32":
        np.save(directory / fmt.LM_HEAD_FP32, w)
        return {"file": fmt.LM_HEAD_FP32, "dtype": "float32", "shape": list(w.shape)}
    q, scale = fmt.quantize_rows_int8(w)
    np.save(directory / fmt.LM_HEAD_INT8, q)
    np.save(directory / fmt.LM_HEAD_SCALE, scale)
    return {"file": fmt.LM_HEAD_INT8, "scale_file": fmt.LM_HEAD_SCALE, "dtype": "int8",
            "scheme": "symmetric per row: W = q * scale[:, None]", "shape": list(w.shape)}


def quantize_graphs(directory: Path, mode: str, lm_head: dict[str, Any],
                    progress: Callable[[str], None] | None = None, method: str = "dynamic") -> dict[str, Any]:
    """For int8, quantize decoder.onnx (with `method`, see quantize_graph) and embed.onnx in place.

    `lm_head` is write_lm_head's record. Returns the manifest's `quantization` record.
    """
    say = progress or (lambda _msg: None)
    if mode not in fmt.QUANTIZATIONS:
        raise ValueError(f"quantization {mode!r} is not one of {fmt.QUANTIZATIONS}")
    info: dict[str, Any] = {"mode": mode, "vision": "fp32", "lm_head": lm_head}
    if mode == "fp32":
        info.update(decoder="fp32", embed="fp32")
        return info
    say(f"  quantizing decoder.onnx (MatMul weights -> int8, {method}) ...")
    quantize_graph(directory / fmt.DECODER, DECODER_OPS, per_channel=True, method=method)
    say("  quantizing embed.onnx (Gather table -> int8) ...")
    quantize_graph(directory / fmt.EMBED, EMBED_OPS, per_channel=False)
    if method == "nbits8":
        info["decoder"] = {"method": "onnxruntime MatMulNBitsQuantizer", "bits": 8, "block_size": NBITS_BLOCK,
                           "symmetric": True, "accuracy_level": 4, "op_types": list(DECODER_OPS)}
    else:
        info["decoder"] = {"method": "onnxruntime.quantization.quantize_dynamic", "weight_type": "QInt8",
                           "op_types": list(DECODER_OPS), "per_channel": True, "reduce_range": True,
                           "weight_bits": INT8_WEIGHT_BITS}
    info["embed"] = {"method": "onnxruntime.quantization.quantize_dynamic", "weight_type": "QInt8",
                     "op_types": list(EMBED_OPS), "per_channel": False}
    return info


if __name__ == "__main__":  # the child process of quantize_graph: PATH OP,OP PER_CHANNEL(0/1) METHOD
    _quantize_in_place(Path(sys.argv[1]), tuple(sys.argv[2].split(",")), sys.argv[3] == "1", sys.argv[4])
