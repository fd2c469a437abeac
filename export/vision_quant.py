"""Static int8 quantization of a bundle's vision graph (issue 16: a faster vision tower on CPU).

    frames = calibration_frames(bundle.preprocess, count=16)          # train-split episodes, preprocessed
    quantize_vision_static("bundle/vision.onnx", "out/vision.onnx", frames)

Calibration inputs are what the runtime feeds vision.onnx: frames of generated scenes from the
*train* split of `edge.sim.episodes` (never an eval scene), resized and patchified by
`edge.inference.preprocess.prepare_image` exactly as `Runtime.prepare` does.

The graph is first folded (onnxruntime's `quant_pre_process`: the exporter's Constant nodes become
initializers, so the quantizer sees constant weights and biases), then quantized: by default in
QOperator form (QGemm / QLinearConv / QLinearMatMul; measured 1.9x faster than fp32 on the `small`
vision tower at 1 thread, QDQ 1.4x: bench/bench_vision.py), weights int8 symmetric per output
channel, activations uint8 from MinMax ranges over the calibration frames.
Only products with a constant weight (the linear layers and the patch Conv) are quantized: the
attention's activation x activation MatMuls (QK^T, PV) stay fp32, since per-tensor uint8 ranges
on attention scores cost far more accuracy than those small products cost time.
"""

from __future__ import annotations

import logging
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

FORMATS = ("qoperator", "qdq")

QUANTIZED_OPS = ("MatMul", "Gemm", "Conv")
# onnxruntime's quantizer reads these; see onnxruntime.quantization.quantize_static's extra_options.
_EXTRA_OPTIONS = {"MatMulConstBOnly": True, "WeightSymmetric": True, "ActivationSymmetric": False}


class VisionQuantError(ValueError):
    """The vision graph or the calibration frames cannot be used as given."""


def calibration_frames(preprocess: Any, count: int = 16, seed: int = 0,
                       frame_size: tuple[int, int] | None = None,
                       camera_spec: str | None = None) -> list[np.ndarray]:
    """`count` vision inputs (float32 [n_patches, patch_dim]) from train-split episodes.

    `preprocess`: the bundle's `PreprocessSettings` (or an `ImageSettings` with width/height);
    `frame_size`: the rendered camera frame (width, height), default the model input size;
    `camera_spec`: the episodes' camera template, default the reference model's
    (`edge.inference.reference.REFERENCE_CAMERA_SPEC`: appearance scenes)."""
    from edge.inference.preprocess import prepare_image
    from edge.inference.reference import REFERENCE_CAMERA_SPEC
    from edge.sim.episodes import EpisodeSettings, make_episodes

    if count < 1:
        raise VisionQuantError(f"count = {count}: calibration needs at least 1 frame (16 is a good start)")
    w, h = frame_size or (preprocess.width, preprocess.height)
    spec = camera_spec or REFERENCE_CAMERA_SPEC
    spec += ("&" if "?" in spec else "?") + f"w={w}&h={h}&hfov=58"
    settings = EpisodeSettings.from_spec(spec, split="train")
    return [prepare_image(ep.start_frame(), preprocess).pixel_values
            for ep in make_episodes(seed=seed, count=count, settings=settings)]


class _Frames:
    """onnxruntime's CalibrationDataReader protocol over a list of vision inputs."""

    def __init__(self, input_name: str, frames: Sequence[np.ndarray]):
        self._it: Iterator[dict[str, np.ndarray]] = iter([{input_name: f} for f in frames])

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self._it, None)


def _checked_frames(model_input: Any, frames: Iterable[np.ndarray], path: Path) -> list[np.ndarray]:
    want = [d.dim_value if d.HasField("dim_value") else None for d in model_input.type.tensor_type.shape.dim]
    out = [np.ascontiguousarray(f, dtype=np.float32) for f in frames]
    if not out:
        raise VisionQuantError("no calibration frames; pass some (see calibration_frames)")
    for i, f in enumerate(out):
        if f.ndim != len(want) or any(w is not None and w != s for w, s in zip(want, f.shape, strict=True)):
            raise VisionQuantError(f"calibration frame {i} has shape {list(f.shape)}, but {path} takes "
                                   f"{model_input.name} {want}; preprocess frames with the bundle's "
                                   f"preprocess.json (calibration_frames does)")
        if not np.isfinite(f).all():
            raise VisionQuantError(f"calibration frame {i} holds NaN or inf values")
    return out


def quantize_vision_static(vision_path: str | Path, out_path: str | Path,
                           frames: Iterable[np.ndarray], *, per_channel: bool = True,
                           fmt: str = "qoperator") -> dict[str, Any]:
    """Write a statically quantized (int8 QDQ) copy of `vision_path` to `out_path`, calibrated on
    `frames` (vision inputs as `calibration_frames` makes them). The output is one self-contained
    .onnx file, or, when the input keeps its weights in external data (a 7B vision tower's fp32 graph is
    2.7 GB, past protobuf's 2 GB), `out_path` plus `out_path.data` beside it (which must not be the
    input's own data file). `fmt`: "qoperator" (fused int8 operators, the faster on the CPU EP) or "qdq".
    Returns the manifest record (`quantization.vision`) describing what was done."""
    import onnx
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    src, dst = Path(vision_path), Path(out_path)
    if fmt not in FORMATS:
        raise VisionQuantError(f"fmt = {fmt!r}; use one of {FORMATS}")
    if not src.is_file():
        raise VisionQuantError(f"{src}: no such vision graph; give a bundle's vision.onnx")
    if src.resolve() == dst.resolve():
        raise VisionQuantError(f"{dst}: the output would overwrite its input; write elsewhere")
    model = onnx.load(str(src), load_external_data=False)
    if len(model.graph.input) != 1:
        raise VisionQuantError(f"{src}: expected one input (pixel_values), found "
                               f"{[i.name for i in model.graph.input]}")
    data = _checked_frames(model.graph.input[0], frames, src)
    # Past 2 GB every intermediate (the folded graph, the calibrator's augmented copy) and the output
    # must keep their weights in external data too, or protobuf refuses to write them.
    large = any(t.data_location == onnx.TensorProto.EXTERNAL for t in model.graph.initializer)
    if large and (dst.parent / (dst.name + ".data")).resolve() in _external_files(model, src):
        raise VisionQuantError(f"{dst}: its data file would overwrite the input's external data; write "
                               f"elsewhere")
    dst.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=dst.parent) as tmp:
        folded = Path(tmp) / "vision.folded.onnx"
        quant_pre_process(str(src), str(folded), skip_symbolic_shape=True, save_as_external_data=large,
                          all_tensors_to_one_file=True, external_data_location=folded.name + ".data")
        _quantize(quantize_static, folded, dst, _Frames(model.graph.input[0].name, data),
                  quant_format=QuantFormat.QOperator if fmt == "qoperator" else QuantFormat.QDQ,
                  per_channel=per_channel, activation_type=QuantType.QUInt8,
                  weight_type=QuantType.QInt8, calibrate_method=CalibrationMethod.MinMax,
                  use_external_data_format=large)
    weights = "int8 symmetric" + (" per channel" if per_channel else " per tensor")
    return {"format": f"int8-static-{fmt}", "weights": weights,
            "activations": "uint8 MinMax", "ops": list(QUANTIZED_OPS), "const_weight_only": True,
            "calibration_frames": len(data), "calibration": "edge.sim.episodes train split"}


def _external_files(model: Any, path: Path) -> set[Path]:
    """The external data files `model` (loaded from `path` without its data) reads."""
    out = set()
    for t in model.graph.initializer:
        if t.data_location == t.EXTERNAL:
            location = next((e.value for e in t.external_data if e.key == "location"), None)
            if location:
                out.add((path.parent / location).resolve())
    return out


def _quantize(quantize_static, src: Path, dst: Path, reader: _Frames, **kwargs: Any) -> None:
    # The quantizer logs a warning per node it has an opinion on (dozens); keep the build's output clean.
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)
    try:
        quantize_static(str(src), str(dst), reader, op_types_to_quantize=list(QUANTIZED_OPS),
                        extra_options=dict(_EXTRA_OPTIONS), calibration_providers=["CPUExecutionProvider"],
                        **kwargs)
    finally:
        root.setLevel(level)
