"""export.vision_quant: static int8 vision graphs that onnxruntime runs, close to fp32, that a Runtime
decides with. The tiny bundle's weights are random, so agreement of whole decisions would be weak
evidence; the feature bound is the check of the quantization itself."""

from __future__ import annotations

import json
import shutil
from collections import Counter

import numpy as np
import onnx
import onnxruntime as ort
import pytest

from edge.inference.bundle import MANIFEST, Bundle, write_manifest
from edge.inference.runtime import Runtime
from export.vision_quant import VisionQuantError, calibration_frames, quantize_vision_static

# Feature error allowed on held-out frames: RMS as a share of the fp32 features' RMS, and the
# largest error as a share of the largest fp32 feature (measured on the tiny bundle with 16
# calibration frames: both ~3%; with 4 or 8 frames the largest reaches 20%, from ranges not yet seen).
RMS_BOUND = 0.06
MAX_BOUND = 0.10


@pytest.fixture(scope="module")
def frames(tiny_bundle_fp32):
    pre = Bundle.load(tiny_bundle_fp32, verify_hashes=False).preprocess
    textured = "sim:generate"  # the scenes the bounds above were measured on (random weights)
    return (calibration_frames(pre, count=16, camera_spec=textured),
            calibration_frames(pre, count=2, seed=7, camera_spec=textured))


def _features(path, inputs):
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return [sess.run(None, {sess.get_inputs()[0].name: x})[0] for x in inputs]


@pytest.mark.parametrize("fmt", ["qoperator", "qdq"])
def test_quantized_vision_runs_close_to_fp32(tiny_bundle_fp32, frames, tmp_path, fmt):
    calib, held_out = frames
    out = tmp_path / "vision.int8.onnx"
    record = quantize_vision_static(tiny_bundle_fp32 / "vision.onnx", out, calib, fmt=fmt)
    ops = Counter(n.op_type for n in onnx.load(str(out)).graph.node)
    int8_ops = {"qoperator": ("QGemm", "QLinearMatMul", "QLinearConv"), "qdq": ("QuantizeLinear",)}[fmt]
    assert any(ops[op] for op in int8_ops), f"no int8 operators in the output: {ops}"
    assert record["format"] == f"int8-static-{fmt}" and record["calibration_frames"] == 16
    ref, got = _features(tiny_bundle_fp32 / "vision.onnx", held_out), _features(out, held_out)
    for r, g in zip(ref, got, strict=True):
        assert g.shape == r.shape and g.dtype == np.float32
        assert np.sqrt(np.mean((g - r) ** 2)) <= RMS_BOUND * np.sqrt(np.mean(r ** 2))
        assert np.abs(g - r).max() <= MAX_BOUND * np.abs(r).max()
        assert np.abs(g - r).max() > 0  # really quantized, not a copy


def test_runtime_decides_with_quantized_vision(tiny_bundle_fp32, frames, tmp_path):
    bundle = tmp_path / "bundle"
    shutil.copytree(tiny_bundle_fp32, bundle)
    quantize_vision_static(tiny_bundle_fp32 / "vision.onnx", bundle / "vision.onnx", frames[0])
    fields = {k: v for k, v in json.loads((bundle / MANIFEST).read_text()).items()
              if k not in ("format", "files")}
    write_manifest(bundle, fields)  # the new vision.onnx's hash, so the bundle verifies
    rt = Runtime.load(bundle, threads=1)
    frame = np.full((168, 224, 3), 90, np.uint8)
    frame[40:120, 60:160] = (20, 200, 240)
    d = rt.decide(frame, "Find the yellow box.")
    assert d.tokens and d.bbox_model[0] <= d.bbox_model[2] and d.bbox_model[1] <= d.bbox_model[3]
    assert d.input_size == (224, 168)


def test_bad_inputs_are_named(tiny_bundle_fp32, frames, tmp_path):
    src = tiny_bundle_fp32 / "vision.onnx"
    with pytest.raises(VisionQuantError, match=r"shape \[10, 3\].*preprocess"):
        quantize_vision_static(src, tmp_path / "v.onnx", [np.zeros((10, 3), np.float32)])
    with pytest.raises(VisionQuantError, match="no calibration frames"):
        quantize_vision_static(src, tmp_path / "v.onnx", [])
    with pytest.raises(VisionQuantError, match="NaN"):
        quantize_vision_static(src, tmp_path / "v.onnx", [np.full_like(frames[0][0], np.nan)])
    with pytest.raises(VisionQuantError, match="fmt"):
        quantize_vision_static(src, tmp_path / "v.onnx", frames[0], fmt="int4")
    with pytest.raises(VisionQuantError, match="overwrite"):
        quantize_vision_static(src, src, frames[0])
    with pytest.raises(VisionQuantError, match="no such vision graph"):
        quantize_vision_static(tmp_path / "missing.onnx", tmp_path / "v.onnx", frames[0])
    with pytest.raises(VisionQuantError, match="at least 1 frame"):
        calibration_frames(Bundle.load(tiny_bundle_fp32, verify_hashes=False).preprocess, count=0)


def test_a_vision_graph_with_external_data_quantizes_as_a_7b_one_must(tiny_bundle_fp32, frames, tmp_path):
    """A 7B tower's fp32 graph (2.7 GB) keeps its weights in vision.onnx.data: the quantizer's
    intermediates and output must too, and the same weights give the same int8 graph."""
    calib, held_out = frames
    src = tmp_path / "fp32" / "vision.onnx"
    src.parent.mkdir()
    onnx.save_model(onnx.load(str(tiny_bundle_fp32 / "vision.onnx")), str(src), save_as_external_data=True,
                    all_tensors_to_one_file=True, location="vision.onnx.data", size_threshold=0)
    out = tmp_path / "int8" / "vision.onnx"
    quantize_vision_static(src, out, calib)
    assert (out.parent / "vision.onnx.data").is_file()  # the weights beside the graph, as the input's
    inline = tmp_path / "inline.onnx"
    quantize_vision_static(tiny_bundle_fp32 / "vision.onnx", inline, calib)
    for a, b in zip(_features(out, held_out), _features(inline, held_out), strict=True):
        np.testing.assert_array_equal(a, b)
    renamed = src.with_name("vision.fp32.onnx")  # a graph renamed beside its data file keeps its name
    src.replace(renamed)
    with pytest.raises(VisionQuantError, match="overwrite the input's external data"):
        quantize_vision_static(renamed, src, calib)
