"""decoder.onnx and embed.onnx of Qwen2.5-VL's text model, written node by node from the safetensors.

No tracing and no model in memory: the graph follows transformers' Qwen2.5-VL text model (eager
attention) operation by operation, and each weight is read from the checkpoint (export/
safetensors_stream.py), converted to its format (export/weights.py) and appended to the graph's data
file before the next one is read. The I/O contract is docs/bundle.md's, the same as the traced export:
inputs_embeds, a 0/1 attention mask (the causal mask built inside), 3-D mrope position ids and flat
past key/values in; the last position's hidden state (after the final norm) and the presents out.

Why not onnxruntime-genai's model builder: it emits GroupQueryAttention/MRotaryEmbedding with its own
KV-cache layout and position inputs (QWEN25VL-NOTES.md), not this contract, and is not installed on
the device side; this module is ~250 lines we can check op by op against transformers.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from export.onnx_writer import GraphWriter, value_info
from export.progress import Meter
from export.safetensors_stream import SafetensorsReader
from export.weights import DEFAULT_BLOCK, emit_embedding, emit_linear

Progress = Callable[[str], None]
FLOAT_MIN = float(np.finfo(np.float32).min)  # the additive mask value transformers uses


def text_shape(config: dict[str, Any]) -> dict[str, Any]:
    """The decoder sizes from config.json's text_config."""
    t = config["text_config"]
    heads = t["num_attention_heads"]
    rope = t.get("rope_parameters") or {}
    return {"hidden": t["hidden_size"], "layers": t["num_hidden_layers"], "heads": heads,
            "kv_heads": t["num_key_value_heads"], "head_dim": t.get("head_dim") or t["hidden_size"] // heads,
            "eps": float(t.get("rms_norm_eps", 1e-6)),
            "theta": float(rope.get("rope_theta", t.get("rope_theta", 1e6))),
            "mrope_section": list(rope.get("mrope_section")
                                  or (t.get("rope_scaling") or {}).get("mrope_section") or [16, 24, 24]),
            "vocab": t["vocab_size"]}


def _rms_norm(g: GraphWriter, x: str, weight: np.ndarray, eps: float, name: str) -> str:
    var = g.op("ReduceMean", [g.op("Mul", [x, x])], axes=[-1], keepdims=1)
    inv = g.op("Reciprocal", [g.op("Sqrt", [g.op("Add", [var, g.const(eps, np.float32)])])])
    return g.op("Mul", [g.op("Mul", [x, inv]), g.weight(f"{name}.weight", weight)])


def _rope_tables(g: GraphWriter, s: dict[str, Any]) -> tuple[str, str]:
    """cos, sin [batch, 1, seq, head_dim] for the 3-D position ids (Qwen2.5-VL's mrope).

    Dimension j of the rotary half uses position row section(j) (0 = time, 1 = height, 2 = width):
    the mrope_section split; the second half repeats the first, as rotate_half pairs them."""
    d = s["head_dim"]
    inv = 1.0 / (s["theta"] ** (np.arange(0, d, 2, dtype=np.float32) / d))
    section = np.concatenate([np.full(n, i % 3) for i, n in enumerate(s["mrope_section"])])
    if len(section) != d // 2:
        raise ValueError(f"mrope_section {s['mrope_section']} does not sum to head_dim/2 = {d // 2}")
    rows = g.op("Gather", ["position_ids", g.const(np.concatenate([section, section]))], axis=0)
    pos = g.op("Transpose", [g.op("Cast", [rows], to=1)], perm=[1, 2, 0])  # [batch, seq, head_dim]
    freqs = g.op("Mul", [pos, g.const(np.concatenate([inv, inv]).astype(np.float32), np.float32)])
    return (g.op("Unsqueeze", [g.op("Cos", [freqs]), g.const([1])]),
            g.op("Unsqueeze", [g.op("Sin", [freqs]), g.const([1])]))


def _rotate(g: GraphWriter, x: str, cos: str, sin: str, half: int) -> str:
    first, second = g.op("Split", [x, g.const([half, half])], outputs=2, axis=-1)
    rotated = g.op("Concat", [g.op("Neg", [second]), first], axis=-1)
    return g.op("Add", [g.op("Mul", [x, cos]), g.op("Mul", [rotated, sin])])


def _mask(g: GraphWriter) -> str:
    """Additive mask [batch, 1, 1, seq, total]: causal with the past offset, AND the 0/1 padding mask."""
    seq = g.op("Squeeze", [g.op("Slice", [g.op("Shape", ["inputs_embeds"]), g.const([1]), g.const([2])]),
                           g.const([0])])
    total = g.op("Squeeze", [g.op("Slice", [g.op("Shape", ["attention_mask"]), g.const([1]), g.const([2])]),
                             g.const([0])])
    q_pos = g.op("Add", [g.op("Range", [g.const(0), seq, g.const(1)]), g.op("Sub", [total, seq])])
    k_pos = g.op("Range", [g.const(0), total, g.const(1)])
    causal = g.op("LessOrEqual", [g.op("Unsqueeze", [k_pos, g.const([0])]),
                                  g.op("Unsqueeze", [q_pos, g.const([1])])])  # [seq, total]
    pad = g.op("Unsqueeze", [g.op("Greater", ["attention_mask", g.const(0)]), g.const([1, 2, 3])])
    allowed = g.op("And", [causal, pad])  # [batch, 1, 1, seq, total]
    return g.op("Where", [allowed, g.const(0.0, np.float32), g.const(FLOAT_MIN, np.float32)])


def _attention(g: GraphWriter, h: str, i: int, ck: SafetensorsReader, s: dict, cos: str, sin: str,
               mask: str, fmt: str, block: int) -> str:
    p = f"model.layers.{i}.self_attn."
    d, heads, kv = s["head_dim"], s["heads"], s["kv_heads"]
    proj = {}
    for name, n in (("q", heads), ("k", kv), ("v", kv)):
        y = emit_linear(g, h, ck.read(p + f"{name}_proj.weight"), ck.read(p + f"{name}_proj.bias"),
                        f"layers.{i}.{name}_proj", fmt, block)
        proj[name] = g.op("Transpose", [g.op("Reshape", [y, g.const([0, 0, n, d])])], perm=[0, 2, 1, 3])
    q = _rotate(g, proj["q"], cos, sin, d // 2)
    k = _rotate(g, proj["k"], cos, sin, d // 2)
    key = g.op("Concat", [f"past_key_values.{i}.key", k], [f"present.{i}.key"], axis=2)
    value = g.op("Concat", [f"past_key_values.{i}.value", proj["v"]], [f"present.{i}.value"], axis=2)
    # Grouped heads without repeating K/V: q [b, kv, rep, seq, d] against k [b, kv, 1, total, d].
    q5 = g.op("Reshape", [q, g.const([0, kv, heads // kv, -1, d])])
    k5 = g.op("Transpose", [g.op("Unsqueeze", [key, g.const([2])])], perm=[0, 1, 2, 4, 3])
    scores = g.op("Add", [g.op("Mul", [g.op("MatMul", [q5, k5]), g.const(d ** -0.5, np.float32)]), mask])
    probs = g.op("Softmax", [scores], axis=-1)
    out = g.op("MatMul", [probs, g.op("Unsqueeze", [value, g.const([2])])])  # [b, kv, rep, seq, d]
    out = g.op("Reshape", [out, g.const([0, heads, -1, d])])
    out = g.op("Reshape", [g.op("Transpose", [out], perm=[0, 2, 1, 3]), g.const([0, 0, heads * d])])
    return emit_linear(g, out, ck.read(p + "o_proj.weight"), None, f"layers.{i}.o_proj", fmt, block)


def _mlp(g: GraphWriter, h: str, i: int, ck: SafetensorsReader, fmt: str, block: int) -> str:
    p = f"model.layers.{i}.mlp."
    gate = emit_linear(g, h, ck.read(p + "gate_proj.weight"), None, f"layers.{i}.gate_proj", fmt, block)
    up = emit_linear(g, h, ck.read(p + "up_proj.weight"), None, f"layers.{i}.up_proj", fmt, block)
    act = g.op("Mul", [g.op("Mul", [gate, g.op("Sigmoid", [gate])]), up])
    return emit_linear(g, act, ck.read(p + "down_proj.weight"), None, f"layers.{i}.down_proj", fmt, block)


def decoder_io(s: dict[str, Any]) -> tuple[list, list]:
    """decoder.onnx's inputs and outputs (docs/bundle.md)."""
    kv_in = ["batch", s["kv_heads"], "past", s["head_dim"]]
    kv_out = ["batch", s["kv_heads"], "past_plus_seq", s["head_dim"]]
    inputs = [value_info("inputs_embeds", np.float32, ["batch", "seq", s["hidden"]]),
              value_info("attention_mask", np.int64, ["batch", "past_plus_seq"]),
              value_info("position_ids", np.int64, [3, "batch", "seq"])]
    outputs = [value_info("hidden_states", np.float32, ["batch", 1, s["hidden"]])]
    for i in range(s["layers"]):
        for kv in ("key", "value"):
            inputs.append(value_info(f"past_key_values.{i}.{kv}", np.float32, kv_in))
            outputs.append(value_info(f"present.{i}.{kv}", np.float32, kv_out))
    return inputs, outputs


def build_decoder(ck: SafetensorsReader, config: dict[str, Any], path: Path, fmt: str = "fp32",
                  block_size: int = DEFAULT_BLOCK, progress: Progress | None = None) -> dict[str, Any]:
    """Write decoder.onnx (+ .data) from the checkpoint, layer by layer; returns the graph's stats."""
    say = progress or (lambda _msg: None)
    s = text_shape(config)
    names = [n for n in ck.tensors if n.startswith("model.layers.") and int(n.split(".")[2]) < s["layers"]]
    names.append("model.norm.weight")
    meter = Meter("decoder", len(names), ck.total_bytes(names), say)
    t0, b0 = ck.tensors_read, ck.bytes_read
    with GraphWriter(path) as g:
        mask = _mask(g)
        cos, sin = _rope_tables(g, s)
        x = "inputs_embeds"
        for i in range(s["layers"]):
            h = _rms_norm(g, x, ck.read(f"model.layers.{i}.input_layernorm.weight"), s["eps"],
                          f"layers.{i}.input_layernorm")
            x = g.op("Add", [x, _attention(g, h, i, ck, s, cos, sin, mask, fmt, block_size)])
            h = _rms_norm(g, x, ck.read(f"model.layers.{i}.post_attention_layernorm.weight"), s["eps"],
                          f"layers.{i}.post_attention_layernorm")
            x = g.op("Add", [x, _mlp(g, h, i, ck, fmt, block_size)])
            if i + 1 < s["layers"]:  # the last line comes after the final norm
                meter.update(ck.tensors_read - t0, ck.bytes_read - b0,
                             f"layer {i + 1}/{s['layers']}, {g.bytes_written / 1e9:.2f} GB written")
        last = g.op("Slice", [x, g.const([-1]), g.const([np.iinfo(np.int64).max]), g.const([1])])
        norm = _rms_norm(g, last, ck.read("model.norm.weight"), s["eps"], "norm")
        meter.update(ck.tensors_read - t0, ck.bytes_read - b0,
                     f"layer {s['layers']}/{s['layers']}, {g.bytes_written / 1e9:.2f} GB written")
        g.op("Identity", [norm], ["hidden_states"])
        g.finish(*decoder_io(s), "decoder")
        return {"tensors": g.tensors_written, "bytes": g.bytes_written}


def build_embed(ck: SafetensorsReader, config: dict[str, Any], path: Path, fmt: str = "fp32",
                block_size: int = DEFAULT_BLOCK, progress: Progress | None = None) -> dict[str, Any]:
    """Write embed.onnx (+ .data): input_ids -> inputs_embeds with the table in `fmt`."""
    s = text_shape(config)
    name = "model.embed_tokens.weight"
    rows = ck.info(name).shape[0]
    meter = Meter("embed", 1, ck.info(name).nbytes, progress or (lambda _msg: None), every=5.0)
    b0 = ck.bytes_read

    def table_rows(r: slice) -> np.ndarray:
        out = ck.read(name, r)
        done = ck.bytes_read - b0
        meter.update(int(done >= meter.total_bytes), done, f"rows {min(r.stop, rows)}/{rows}")
        return out
    with GraphWriter(path) as g:
        out = emit_embedding(g, "input_ids", table_rows, rows, s["hidden"], fmt, block_size)
        g.op("Identity", [out], ["inputs_embeds"])
        g.finish([value_info("input_ids", np.int64, ["batch", "seq"])],
                 [value_info("inputs_embeds", np.float32, ["batch", "seq", s["hidden"]])], "embed")
        return {"tensors": g.tensors_written, "bytes": g.bytes_written}
