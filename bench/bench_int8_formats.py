"""int8 MatMulInteger weight formats side by side on this CPU: speed and error of one linear layer.

    .venv/bin/python bench/bench_int8_formats.py [--shape 256x3584x4096] [--shape 1x3584x18944]

The graph is the bundle's int8 linear layer (DynamicQuantizeLinear -> MatMulInteger -> scale), with
the weights stored three ways:
- `s8`: int8 per output channel, full range (-127..127): the format before 7-bit weights;
- `s8-7bit`: the same with 7-bit codes (-63..63), today's default (export/weights.py INT8_WEIGHT_BITS);
- `u8`: uint8 weights with zero point 128 (onnxruntime's u8u8 kernels).
Activations get outlier channels (x20 on 8 of K), as LLM activations have. Per format and thread count:
best-of-3 ms, GOPS, and the error against float32 (max abs / max |ref|, and relative L2). On x86
without VNNI the `s8` max error is several times the others: MLAS's AVX2 u8s8 kernel sums pairs of
products in saturating int16 lanes. The CPU line names the flags that decide it.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper

from edge.inference.cpu import detect

FORMATS = ("s8", "s8-7bit", "u8")


def linear_graph(w: np.ndarray, fmt: str) -> bytes:
    """An ONNX model computing x @ w.T with `w` [N, K] quantized per output channel in `fmt`."""
    n, k = w.shape
    top = 63 if fmt == "s8-7bit" else 127
    scale = (np.abs(w).max(axis=1) / top).astype(np.float32)
    codes = np.clip(np.rint(w / scale[:, None]), -top, top)
    if fmt == "u8":
        wq, zp = (codes + 128).astype(np.uint8), np.full(n, 128, np.uint8)
    else:
        wq, zp = codes.astype(np.int8), np.zeros(n, np.int8)
    inits = [numpy_helper.from_array(np.ascontiguousarray(wq.T), "wq"), numpy_helper.from_array(zp, "wzp"),
             numpy_helper.from_array(scale, "ws")]
    nodes = [helper.make_node("DynamicQuantizeLinear", ["x"], ["xq", "xs", "xzp"]),
             helper.make_node("MatMulInteger", ["xq", "wq", "xzp", "wzp"], ["acc"]),
             helper.make_node("Cast", ["acc"], ["accf"], to=TensorProto.FLOAT),
             helper.make_node("Mul", ["xs", "ws"], ["s"]), helper.make_node("Mul", ["accf", "s"], ["y"])]
    graph = helper.make_graph(nodes, "linear",
                              [helper.make_tensor_value_info("x", TensorProto.FLOAT, [None, k])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [None, n])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    return model.SerializeToString()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shape", action="append", help="MxKxN (default: a 7B prefill and decode shape)")
    parser.add_argument("--threads", type=int, action="append")
    args = parser.parse_args()
    shapes = [tuple(int(v) for v in s.split("x")) for s in (args.shape or ["256x3584x4096", "1x3584x18944"])]
    print(f"cpu: {detect().summary()}; onnxruntime {ort.__version__}")
    rng = np.random.default_rng(0)
    for m, k, n in shapes:
        w = (rng.standard_normal((n, k)) * 0.02).astype(np.float32)
        x = rng.standard_normal((m, k)).astype(np.float32)
        x[:, :8] *= 20
        ref = x @ w.T
        for threads in args.threads or [1, 2]:
            for fmt in FORMATS:
                opts = ort.SessionOptions()
                opts.intra_op_num_threads = threads
                opts.log_severity_level = 3
                session = ort.InferenceSession(linear_graph(w, fmt), opts, providers=["CPUExecutionProvider"])
                y = session.run(None, {"x": x})[0]
                times = []
                for _ in range(3):
                    t0 = time.perf_counter()
                    session.run(None, {"x": x})
                    times.append(time.perf_counter() - t0)
                best = min(times)
                peak_err = np.abs(y - ref).max() / np.abs(ref).max()
                print(f"M={m:4d} K={k} N={n} threads={threads} {fmt:8s} {best * 1e3:8.1f} ms "
                      f"{2 * m * k * n / best / 1e9:6.1f} GOPS  max err {peak_err:.4f}"
                      f"  rel L2 {np.linalg.norm(y - ref) / np.linalg.norm(ref):.4f}")


if __name__ == "__main__":
    main()
