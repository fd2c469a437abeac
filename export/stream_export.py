"""The streamed export: a safetensors checkpoint -> a bundle, in memory that does not grow with the model.

`build_bundle_streamed(model_dir, out_dir, weights="nbits4")` writes the same bundle as
export/onnx_export.py's `build_bundle` (docs/bundle.md), but never loads the language model:
- embed.onnx and decoder.onnx are written node by node (export/decoder_builder.py), each weight read
  from the shards as stored (bf16), converted to its format (export/weights.py) and appended to the
  graph's data file before the next is read: peak memory is about one weight matrix and its
  temporaries (a few hundred MB for 7B), independent of the number of layers;
- lm_head is converted a few thousand rows at a time into a memory-mapped .npy;
- vision.onnx is traced from the vision tower alone (fp32, loaded from the `visual.*` tensors), the
  same VisionGraph as the traced export; it is ~8% of a 7B model.
No temporary copy of any graph is written: free disk beyond the bundle is ~0.
"""

from __future__ import annotations

import gc
import json
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from edge.inference import bundle as fmt
from export.checks import ExportError, check_output, read_checkpoint_config, read_tokenizer
from export.decoder_builder import build_decoder, build_embed, text_shape
from export.progress import Meter
from export.safetensors_stream import CheckpointFormatError, SafetensorsReader
from export.weights import DEFAULT_BLOCK, EMBED_FORMATS, INT8_WEIGHT_BITS, LINEAR_FORMATS, check_block_size

VISION_FORMATS = ("fp32", "int8")
DEFAULT_EMBED = {"fp32": "fp32", "int8": "int8", "nbits8": "int8", "nbits4": "int4"}
LM_ROWS = 4096


@dataclass(frozen=True)
class Target:
    """What one bundle target's provider runs natively: weight formats (the first is the default),
    embedding tables and vision graphs, and why the others are refused (one line each)."""

    weights: tuple[str, ...]
    embeds: tuple[str, ...] = EMBED_FORMATS
    visions: tuple[str, ...] = VISION_FORMATS
    refused: dict[str, str] = field(default_factory=dict)


def _vision_int8(why: str) -> str:
    return (f"the static int8 vision graph's linear layers are com.microsoft QGemm ({why}), so they would "
            f"run on the CPU; use --vision fp32")


_TRT_WEIGHTS = ("TensorRT's ONNX parser has no MatMulNBits, MatMulInteger or DynamicQuantizeLinear; it "
                "takes --weights fp32 (the default for tensorrt), from which it builds an fp16 engine")
TARGETS = {
    # CPU EP: every format has an MLAS kernel; int8 (DynamicQuantizeLinear + MatMulInteger, fused to
    # DynamicQuantizeMatMul) stays the default, as before targets.
    "cpu": Target(("int8", "nbits8", "nbits4", "fp32")),
    # OpenVINO EP (data_ops.cc): DynamicQuantizeLinear, MatMulInteger and MatMulNBits all convert.
    "openvino": Target(("int8", "nbits8", "nbits4", "fp32"), visions=("fp32",),
                       refused={"vision int8": _vision_int8("not in the OpenVINO EP's op list")}),
    # CUDA EP: MatMulNBits has 4-bit and (onnxruntime >= 1.22) 8-bit kernels; DynamicQuantizeLinear has
    # none (CUDA's MatMulInteger takes int8 x int8, DynamicQuantizeLinear gives uint8). nbits8 is the
    # default: on the reference model it agrees with fp32 as often as int8 does, nbits4 in ~60% of
    # decisions (docs/bundle.md, Targets); nbits4 is for models whose weight bytes bound the step.
    "cuda": Target(("nbits8", "nbits4", "fp32"), visions=("fp32",), refused={
        "weights int8": "the CUDA EP has no DynamicQuantizeLinear kernel (its MatMulInteger takes "
                        "int8 x int8; the dynamic int8 weights feed it uint8), so every linear layer "
                        "would run on the CPU; use --weights nbits8 (the default for cuda) or nbits4 "
                        "(MatMulNBits, CUDA kernels)",
        "vision int8": _vision_int8("and its patch Conv QLinearConv: the CUDA EP has neither")}),
    # TensorRT's ONNX parser has no MatMulNBits, MatMulInteger or DynamicQuantizeLinear, and its int8 is
    # symmetric (the int8/int4 tables' Gather + Cast is not its pattern): fp32 throughout, from which
    # it builds an fp16 engine (trt_fp16_enable); the manifest holds its shape profiles.
    "tensorrt": Target(("fp32",), embeds=("fp32",), visions=("fp32",), refused={
        **{f"weights {w}": _TRT_WEIGHTS for w in ("int8", "nbits8", "nbits4")},
        **{f"embed {e}": "TensorRT takes the fp32 table only; drop --embed" for e in ("int8", "int4")},
        "vision int8": _vision_int8("TensorRT's parser has no com.microsoft op")}),
}


def resolve_target(target: str, weights: str | None, embed: str | None, vision: str) -> tuple[str, str]:
    """(weights, embed) for `target`, defaults filled in; ExportError, one line naming the option and
    why, for a format the target's provider does not run natively (docs/bundle.md, "Targets")."""
    if target not in TARGETS:
        raise ExportError(f"target {target!r} is not one of {', '.join(TARGETS)}")
    t = TARGETS[target]
    weights = weights or t.weights[0]
    embed = embed or DEFAULT_EMBED.get(weights, "fp32")
    for kind, value, allowed in (("weights", weights, t.weights), ("embed", embed, t.embeds),
                                 ("vision", vision, t.visions)):
        if value not in allowed:
            why = t.refused.get(f"{kind} {value}", f"it takes {'/'.join(allowed)}")
            raise ExportError(f"--target {target} does not take --{kind} {value}: {why}")
    return weights, embed


def check_target_ops(directory: Path, target: str) -> None:
    """ExportError naming the graph and the op types when a written graph of a `target` bundle holds
    an op its provider has no kernel for (the kept lists of edge.inference.providers.TARGET_OPS)."""
    from edge.inference.providers import TARGET_OPS, onnx_op_types, unsupported_ops

    if target not in TARGET_OPS:
        return
    for name in (fmt.VISION, fmt.EMBED, fmt.DECODER):
        bad = unsupported_ops(onnx_op_types(directory / name), target)
        if bad:
            ops = ", ".join(f"{n} {op}" for op, n in sorted(bad.items()))
            raise ExportError(f"{name} of the {target} bundle has ops its provider cannot run ({ops}); "
                              f"this is a writer bug: report it with the command line")


def target_record(target: str, graphs: dict[str, Any], n_image_tokens: int) -> dict[str, Any]:
    """The manifest's target fields: "target", and for tensorrt its engine settings (fp16) and the
    shape profiles of every dynamic input (edge.inference.providers.tensorrt_profiles)."""
    from edge.inference.providers import KV_MARGIN, tensorrt_profiles

    if target != "tensorrt":
        return {"target": target}
    return {"target": target, "tensorrt": {
        "fp16": True, "kv_capacity": n_image_tokens + KV_MARGIN,
        "profiles": tensorrt_profiles(graphs, n_image_tokens)}}


def quantization_record(weights: str, embed: str, block_size: int, lm_head: dict,
                        vision: Any = "fp32") -> dict[str, Any]:
    """The manifest's `quantization` block: `mode` (lm_head fp32/int8) plus the weight formats."""
    decoder: Any = "fp32"
    if weights == "int8":
        decoder = {"method": "DynamicQuantizeLinear + MatMulInteger (written directly)",
                   "weight_type": "QInt8", "op_types": ["MatMul"], "per_channel": True,
                   "weight_bits": INT8_WEIGHT_BITS}
    elif weights.startswith("nbits"):
        decoder = {"method": "com.microsoft MatMulNBits (written directly)", "bits": int(weights[5:]),
                   "block_size": block_size, "symmetric": True, "accuracy_level": 4, "op_types": ["MatMul"]}
    embed_rec: Any = "fp32" if embed == "fp32" else {
        "method": "Gather of quantized rows, dequantized after the lookup",
        "bits": 8 if embed == "int8" else 4,
        "scales": "per row" if embed == "int8" else f"per block of {block_size}"}
    return {"mode": "fp32" if weights == "fp32" else "int8", "weight_format": weights, "embed_format": embed,
            "decoder": decoder, "embed": embed_rec, "vision": vision, "lm_head": lm_head}


def write_lm_head_streamed(ck: SafetensorsReader, name: str, directory: Path, mode: str,
                           progress=None) -> dict[str, Any]:
    """lm_head as fp32 or per-row int8 .npy files, converted LM_ROWS rows at a time."""
    rows, hidden = ck.info(name).shape
    meter = Meter("lm_head", 1, ck.info(name).nbytes, progress or (lambda _msg: None), every=5.0)
    b0 = ck.bytes_read

    def read(s: int) -> np.ndarray:
        out = ck.read(name, slice(s, s + LM_ROWS))
        done = ck.bytes_read - b0
        meter.update(int(done >= meter.total_bytes), done, f"rows {min(s + LM_ROWS, rows)}/{rows}")
        return out
    if mode == "fp32":
        out = np.lib.format.open_memmap(directory / fmt.LM_HEAD_FP32, "w+", np.float32, (rows, hidden))
        for s in range(0, rows, LM_ROWS):
            out[s:s + LM_ROWS] = read(s)
        out.flush()
        del out
        return {"file": fmt.LM_HEAD_FP32, "dtype": "float32", "shape": [rows, hidden]}
    q = np.lib.format.open_memmap(directory / fmt.LM_HEAD_INT8, "w+", np.int8, (rows, hidden))
    scale = np.empty(rows, dtype=np.float32)
    for s in range(0, rows, LM_ROWS):
        q[s:s + LM_ROWS], scale[s:s + LM_ROWS] = fmt.quantize_rows_int8(read(s))
    q.flush()
    del q
    np.save(directory / fmt.LM_HEAD_SCALE, scale)
    return {"file": fmt.LM_HEAD_INT8, "scale_file": fmt.LM_HEAD_SCALE, "dtype": "int8",
            "scheme": "symmetric per row: W = q * scale[:, None]", "shape": [rows, hidden]}


def export_vision_streamed(model_dir: Path, ck: SafetensorsReader, settings: fmt.PreprocessSettings,
                           path: Path, opset: int, progress=None) -> dict:
    """Trace vision.onnx from the vision tower alone (fp32), as export/onnx_export.py does."""
    import torch
    from transformers import Qwen2_5_VLConfig
    from transformers.models.qwen2_5_vl.modeling_qwen2_5_vl import Qwen2_5_VisionTransformerPretrainedModel

    from export.onnx_export import export_vision

    config = Qwen2_5_VLConfig.from_pretrained(model_dir)
    vc = config.vision_config
    vc._attn_implementation = "eager"
    visual = Qwen2_5_VisionTransformerPretrainedModel._from_config(vc, dtype=torch.float32)
    names = [n for n in ck.tensors if n.startswith("visual.")]
    state = {n[len("visual."):]: torch.from_numpy(ck.read(n)) for n in names}
    missing, unexpected = visual.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise ExportError(f"{model_dir}: vision tensors do not match the vision config (missing "
                          f"{missing[:3]}, unexpected {unexpected[:3]})")
    del state
    shim = SimpleNamespace(model=SimpleNamespace(visual=visual.eval()),
                           config=SimpleNamespace(text_config=config.text_config))
    return export_vision(shim, settings, path, opset, "torchscript", progress=progress)


def _eos_ids(model_dir: Path, config: dict[str, Any]) -> tuple[int, ...]:
    gen = model_dir / "generation_config.json"
    eos = json.loads(gen.read_text(encoding="utf-8")).get("eos_token_id") if gen.is_file() else None
    eos = eos if eos is not None else config["text_config"].get("eos_token_id")
    return tuple(int(e) for e in (eos if isinstance(eos, list) else [eos]) if e is not None)


def build_bundle_streamed(model_dir: str | Path, out_dir: str | Path, *, weights: str | None = "nbits4",
                          embed: str | None = None, block_size: int = DEFAULT_BLOCK,
                          image_size: tuple[int, int] = (448, 336), opset: int = 17, force: bool = False,
                          actions: str | Path | None = None, vision: str = "fp32", target: str = "cpu",
                          progress=None) -> Path:
    """Export `model_dir` (safetensors) to a bundle at `out_dir` without loading the language model.

    vision: "fp32" (traced), or "int8": then statically quantized (export.vision_quant, calibrated on
    16 train-split frames of the reference camera; the faster CPU option of bench/bench_vision.py).

    target: the provider family the bundle is for (TARGETS; recorded as the manifest's "target"): it
    limits the formats to those its provider runs natively, and each written graph is checked against
    the target's kept kernel list. weights: the decoder's linear layers (export/weights.py
    LINEAR_FORMATS; None = the target's default); embed: the table's format (default: int4 for nbits4,
    int8 for int8/nbits8, fp32 for fp32); lm_head is int8 per row unless weights is fp32.
    Returns `out_dir`; each stage reports its time and the bundle's stage sizes."""
    from edge.actions import ActionVocabulary
    from export.onnx_export import (
        _checkpoint_vocabulary,
        _publish,
        _versions,
        find_action_vocabulary,
        preprocess_settings,
        read_image_settings,
        special_token_ids,
    )

    say = progress or (lambda _msg: None)
    if vision not in VISION_FORMATS:
        raise ExportError(f"vision format {vision!r} is not one of {VISION_FORMATS}")
    if weights is not None and weights not in LINEAR_FORMATS:
        raise ExportError(f"weight format {weights!r} is not one of {LINEAR_FORMATS}")
    if embed is not None and embed not in EMBED_FORMATS:
        raise ExportError(f"embedding format {embed!r} is not one of {EMBED_FORMATS}")
    weights, embed = resolve_target(target, weights, embed, vision)
    try:
        check_block_size(block_size)
    except ValueError as exc:
        raise ExportError(str(exc)) from exc
    root, out = Path(model_dir), Path(out_dir)
    check_output(out, force)
    config = read_checkpoint_config(root)
    settings = preprocess_settings(read_image_settings(root), image_size)
    vocabulary = ActionVocabulary.load(actions) if actions else _checkpoint_vocabulary(root)
    tokenizer = read_tokenizer(root)
    vocabulary = find_action_vocabulary(tokenizer, vocabulary)
    ids = special_token_ids(tokenizer)
    try:
        ck = SafetensorsReader(root)
    except CheckpointFormatError as exc:
        raise ExportError(str(exc)) from exc
    rows = ck.info("lm_head.weight").shape[0]
    vocab = tokenizer.get_vocab()
    beyond = [t for t in [*vocabulary.all_tokens, *fmt.SPECIAL_TOKEN_NAMES.values()] if vocab[t] >= rows]
    if beyond:
        raise ExportError(f"{root}: tokens {beyond[:5]} have ids beyond the model's {rows} lm_head rows; the "
                          f"checkpoint's embeddings were not resized after adding them")
    s = text_shape(config)
    t0 = time.perf_counter()
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    stages: dict[str, float] = {}
    n_stages = 6 if vision == "int8" else 5
    try:
        def stage(label: str, fn):
            t = time.perf_counter()
            say(f"[{len(stages) + 1}/{n_stages}] {label} ...")
            result = fn()
            stages[label] = round(time.perf_counter() - t, 2)
            say(f"[{len(stages)}/{n_stages}] {label}: {stages[label]:.1f} s")
            return result

        stage(f"embed.onnx ({embed})",
              lambda: build_embed(ck, config, tmp / fmt.EMBED, embed, block_size, progress=say))
        stage(f"decoder.onnx ({weights})",
              lambda: build_decoder(ck, config, tmp / fmt.DECODER, weights, block_size, progress=say))
        lm_mode = "fp32" if weights == "fp32" else "int8"
        lm = stage(f"lm_head ({lm_mode})",
                   lambda: write_lm_head_streamed(ck, "lm_head.weight", tmp, lm_mode, progress=say))
        vision_graph = stage("vision.onnx (fp32, traced)",
                       lambda: export_vision_streamed(root, ck, settings, tmp / fmt.VISION, opset,
                                                              progress=say))
        graphs = {fmt.VISION: vision_graph}
        vision_rec: Any = "fp32"
        if vision == "int8":
            vision_rec = stage("vision.onnx (int8, static)", lambda: _quantize_vision(tmp, settings))
        gc.collect()
        check_target_ops(tmp, target)
        graphs.update(_text_graph_records(s))
        stage("settings + manifest", lambda: _write_settings(
            tmp, root, tokenizer, vocabulary, settings, ids, config, lm, graphs, opset,
            quantization_record(weights, embed, block_size, lm, vision_rec), _versions(), stages, target))
        _publish(tmp, out, force)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    say(f"bundle ready: {out} ({time.perf_counter() - t0:.1f} s)")
    return out


def _quantize_vision(tmp: Path, settings) -> dict[str, Any]:
    """vision.onnx in `tmp` replaced by its static int8 copy; returns the manifest record."""
    from export.vision_quant import calibration_frames, quantize_vision_static

    # The fp32 graph moves aside with its external data file (a 7B tower's), whose name the graph holds.
    aside = tmp / "vision.fp32"
    aside.mkdir()
    for name in (fmt.VISION, fmt.VISION + ".data"):
        if (tmp / name).exists():
            (tmp / name).replace(aside / name)
    record = quantize_vision_static(aside / fmt.VISION, tmp / fmt.VISION, calibration_frames(settings, 16))
    shutil.rmtree(aside)
    return record


def _text_graph_records(s: dict[str, Any]) -> dict[str, Any]:
    kv_in = ["batch", s["kv_heads"], "past", s["head_dim"]]
    kv_out = ["batch", s["kv_heads"], "past_plus_seq", s["head_dim"]]
    pairs = [(i, kv) for i in range(s["layers"]) for kv in ("key", "value")]
    past = {f"past_key_values.{i}.{kv}": ["float32", kv_in] for i, kv in pairs}
    present = {f"present.{i}.{kv}": ["float32", kv_out] for i, kv in pairs}
    return {fmt.EMBED: {"inputs": {"input_ids": ["int64", ["batch", "seq"]]},
                        "outputs": {"inputs_embeds": ["float32", ["batch", "seq", s["hidden"]]]}},
            fmt.DECODER: {"inputs": {"inputs_embeds": ["float32", ["batch", "seq", s["hidden"]]],
                                     "attention_mask": ["int64", ["batch", "past_plus_seq"]],
                                     "position_ids": ["int64", [3, "batch", "seq"]], **past},
                          "outputs": {"hidden_states": ["float32", ["batch", 1, s["hidden"]]], **present}}}


def _write_settings(tmp: Path, root: Path, tokenizer, vocabulary, settings, ids, config, lm, graphs, opset,
                    quant, versions, stages, target: str = "cpu") -> None:
    s = text_shape(config)
    shutil.copyfile(root / fmt.TOKENIZER, tmp / fmt.TOKENIZER)
    vocabulary.save(tmp / fmt.ACTIONS)
    (tmp / fmt.PREPROCESS).write_text(json.dumps(settings.to_dict(), indent=2) + "\n", encoding="utf-8")
    prompt = fmt.PromptSettings(tokens=dict(fmt.SPECIAL_TOKEN_NAMES), token_ids=ids)
    (tmp / fmt.PROMPT).write_text(json.dumps(prompt.to_dict(), indent=2) + "\n", encoding="utf-8")
    text = fmt.TextSettings(hidden_size=s["hidden"], num_layers=s["layers"], num_kv_heads=s["kv_heads"],
                            head_dim=s["head_dim"], vocab_size=int(lm["shape"][0]),
                            eos_token_ids=_eos_ids(root, config))
    fmt.write_manifest(tmp, {
        "model_id": root.resolve().name,
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        **target_record(target, graphs, settings.n_image_tokens),
        "quantization": quant,
        "versions": versions,
        "image": {**settings.to_dict(), "grid_thw": list(settings.grid_thw),
                  "n_image_tokens": settings.n_image_tokens, "source": "preprocessor_config.json"},
        "text": text.to_dict(),
        "graphs": graphs,
        "exporter": {"tool": "eyevla-export build (streamed: decoder/embed written node by node; vision "
                             "torch.onnx.export torchscript)", "opset": opset, "stage_seconds": dict(stages)},
    })
