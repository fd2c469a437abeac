"""The streamed export (issue 13): stand-in writer, safetensors reader, weight formats, the decoder
written node by node, parity with transformers, and memory that does not grow with the layer count."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from edge.inference import bundle as fmt

TINY_TEXT = dict(hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4,
                 num_key_value_heads=2, vocab_size=563,
                 rope_parameters={"rope_type": "default", "rope_theta": 1e6, "mrope_section": [2, 3, 3]})
TINY_VISION = dict(depth=2, hidden_size=32, intermediate_size=64, num_heads=2, fullatt_block_indexes=[1])


@pytest.fixture(scope="module")
def standin_tiny(tmp_path_factory) -> Path:
    from export.standin import write_standin

    return write_standin(tmp_path_factory.mktemp("standin") / "ckpt", text=TINY_TEXT, vision=TINY_VISION,
                         shard_bytes=200_000)


def test_standin_is_a_sharded_bf16_checkpoint_transformers_loads_whole(standin_tiny):
    from transformers import Qwen2_5_VLForConditionalGeneration

    index = json.loads((standin_tiny / "model.safetensors.index.json").read_text())
    assert len(set(index["weight_map"].values())) >= 2  # sharded, as Hugging Face ships 7B
    model, info = Qwen2_5_VLForConditionalGeneration.from_pretrained(standin_tiny, output_loading_info=True)
    assert not info["missing_keys"] and not info["unexpected_keys"] and not info["mismatched_keys"]
    assert str(model.dtype) == "torch.bfloat16"
    assert model.lm_head.weight.shape[0] == 563 + 43  # the action rows, untied from the embedding
    assert not model.config.tie_word_embeddings


def test_7b_standin_config_has_the_real_shape():
    from export.standin import TEXT_7B, VISION_7B, config_dict, parameter_count
    from export.tiny import build_tokenizer

    config = config_dict(TEXT_7B, VISION_7B, build_tokenizer())
    t = config["text_config"]
    assert (t["hidden_size"], t["num_hidden_layers"], t["num_attention_heads"], t["num_key_value_heads"],
            t["intermediate_size"], t["vocab_size"]) == (3584, 28, 28, 4, 18944, 152064 + 43)
    assert config["vision_config"]["depth"] == 32 and config["vision_config"]["out_hidden_size"] == 3584
    assert 8.25e9 < parameter_count(config) < 8.35e9  # 16.6 GB of bf16


def test_reader_widens_bf16_exactly_and_reads_row_ranges(standin_tiny):
    import torch
    from safetensors.torch import load_file

    from export.safetensors_stream import SafetensorsReader

    reader = SafetensorsReader(standin_tiny)
    name = "model.embed_tokens.weight"
    shard = json.loads((standin_tiny / "model.safetensors.index.json").read_text())["weight_map"][name]
    ref = load_file(standin_tiny / shard)[name].to(torch.float32).numpy()
    np.testing.assert_array_equal(reader.read(name), ref)
    np.testing.assert_array_equal(reader.read(name, slice(10, 20)), ref[10:20])


@pytest.mark.parametrize("fmt_name,bits", [("nbits4", 4), ("nbits8", 8)])
def test_matmulnbits_weights_compute_x_times_the_dequantized_weight(tmp_path, fmt_name, bits):
    import onnxruntime as ort

    from export.onnx_writer import GraphWriter, value_info
    from export.weights import dequantize_blocks, emit_linear, quantize_blocks

    rng = np.random.default_rng(0)
    w = rng.standard_normal((48, 96)).astype(np.float32)
    b = rng.standard_normal(48).astype(np.float32)
    with GraphWriter(tmp_path / "lin.onnx") as g:
        g.op("Identity", [emit_linear(g, "x", w, b, "lin", fmt_name, 32, accuracy_level=0)], ["y"])
        g.finish([value_info("x", np.float32, [2, 96])], [value_info("y", np.float32, [2, 48])], "lin")
    x = rng.standard_normal((2, 96)).astype(np.float32)
    y = ort.InferenceSession(str(tmp_path / "lin.onnx")).run(None, {"x": x})[0]
    deq = dequantize_blocks(*quantize_blocks(w, bits, 32), bits, 96)
    np.testing.assert_allclose(y, x @ deq.T + b, rtol=0, atol=1e-4)  # the packing, exactly
    assert np.abs(deq - w).max() <= np.abs(w).max() / (7 if bits == 4 else 127)  # half a step per block


@pytest.mark.parametrize("embed", ["int8", "int4"])
def test_quantized_embedding_matches_the_table_within_its_step(tmp_path, embed):
    import onnxruntime as ort

    from export.onnx_writer import GraphWriter, value_info
    from export.weights import ROWS, emit_embedding

    rng = np.random.default_rng(1)
    table = rng.standard_normal((ROWS + 70, 64)).astype(np.float32)  # two pieces: the chunked write
    with GraphWriter(tmp_path / "e.onnx") as g:
        out = emit_embedding(g, "ids", lambda r: table[r], table.shape[0], 64, embed, 32)
        g.op("Identity", [out], ["emb"])
        g.finish([value_info("ids", np.int64, ["b", "s"])],
                 [value_info("emb", np.float32, ["b", "s", 64])], "e")
    ids = np.array([[0, 5, ROWS + 69], [ROWS, 1, 2]], dtype=np.int64)
    got = ort.InferenceSession(str(tmp_path / "e.onnx")).run(None, {"ids": ids})[0]
    step = np.abs(table).max() / (127 if embed == "int8" else 7)
    assert np.abs(got - table[ids]).max() <= step / 2 + 1e-6
    assert np.abs(got - table[ids]).max() > 0  # it is quantized, not a copy


def test_bad_block_size_is_refused_naming_it(tiny_checkpoint, tmp_path):
    from export.checks import ExportError
    from export.stream_export import build_bundle_streamed

    with pytest.raises(ExportError, match=r"block size 24 must be a power of two >= 16"):
        build_bundle_streamed(tiny_checkpoint, tmp_path / "b", block_size=24)
    assert not (tmp_path / "b").exists()


def test_streamed_fp32_bundle_matches_transformers_per_graph_and_in_greedy_tokens(_tiny_loaded, tmp_path):
    from export.stream_export import build_bundle_streamed
    from export.verify import verify_bundle

    out = build_bundle_streamed(_tiny_loaded.path, tmp_path / "b", weights="fp32", image_size=(224, 168))
    bundle = fmt.Bundle.load(out)
    assert bundle.weight_format == "fp32" and bundle.quantization == "fp32"
    report = verify_bundle(_tiny_loaded.path, out, n_prompts=3, steps=8, checkpoint=_tiny_loaded)
    assert report.passed, report.format()
    assert report.greedy_prompt_agreement == 1.0


@pytest.mark.parametrize("weights,embed", [("nbits4", "int4"), ("nbits8", "int8"), ("int8", "int8")])
def test_streamed_quantized_bundle_records_its_format_and_decides(tiny_checkpoint, tmp_path, weights, embed):
    from edge.inference.runtime import Runtime
    from export.stream_export import build_bundle_streamed

    out = build_bundle_streamed(tiny_checkpoint, tmp_path / "b", weights=weights, image_size=(224, 168))
    bundle = fmt.Bundle.load(out)
    quant = bundle.manifest["quantization"]
    assert (bundle.weight_format, quant["embed_format"], bundle.quantization) == (weights, embed, "int8")
    ops = _op_types(out / fmt.DECODER)
    assert ("MatMulNBits" in ops) == weights.startswith("nbits")
    assert ("MatMulInteger" in ops) == (weights == "int8")
    assert "MatMul" not in ops or weights == "int8" or _only_attention_matmuls(out / fmt.DECODER)
    runtime = Runtime.load(out, threads=1)
    image = np.zeros((168, 224, 3), dtype=np.uint8)
    assert runtime.decide(image, "Look at the red cup.") is not None


def test_old_bundle_without_a_weight_format_record_still_loads(tiny_bundle_int8, tiny_bundle_fp32):
    assert fmt.Bundle.load(tiny_bundle_int8).weight_format == "int8"
    assert fmt.Bundle.load(tiny_bundle_fp32).weight_format == "fp32"


def _op_types(path: Path) -> set[str]:
    import onnx

    return {n.op_type for n in onnx.load(str(path), load_external_data=False).graph.node}


def _only_attention_matmuls(path: Path) -> bool:
    import onnx

    graph = onnx.load(str(path), load_external_data=False).graph
    weights = {t.name for t in graph.initializer}
    return all(not set(n.input) & weights for n in graph.node if n.op_type == "MatMul")


_PEAK_CHILD = textwrap.dedent("""
    import json, sys
    from pathlib import Path
    from export.decoder_builder import build_decoder
    from export.safetensors_stream import SafetensorsReader
    ckpt, out = Path(sys.argv[1]), Path(sys.argv[2])
    config = json.loads((ckpt / "config.json").read_text())
    build_decoder(SafetensorsReader(ckpt), config, out / "decoder.onnx", sys.argv[3])
    # VmHWM, not ru_maxrss: ru_maxrss keeps the forking parent's peak across exec.
    hwm = [line for line in open("/proc/self/status") if line.startswith("VmHWM:")][0]
    print(int(hwm.split()[1]) * 1024)
""")


def test_decoder_export_memory_does_not_grow_with_the_layer_count(tmp_path):
    from export.standin import write_standin

    width = dict(hidden_size=512, intermediate_size=2048, num_attention_heads=8, num_key_value_heads=2,
                 vocab_size=1000)
    peaks, layer_bytes = {}, 0
    for layers in (2, 8):
        rope = {**TINY_TEXT["rope_parameters"], "mrope_section": [8, 12, 12]}
        text = {**TINY_TEXT, **width, "num_hidden_layers": layers, "rope_parameters": rope}
        ckpt = write_standin(tmp_path / f"c{layers}", text=text, vision=TINY_VISION)
        (tmp_path / f"o{layers}").mkdir()
        cmd = [sys.executable, "-c", _PEAK_CHILD, str(ckpt), str(tmp_path / f"o{layers}"), "fp32"]
        run = subprocess.run(cmd, capture_output=True, text=True, check=True)
        peaks[layers] = int(run.stdout.split()[-1])
        data = (tmp_path / f"o{layers}" / "decoder.onnx.data").stat().st_size
        layer_bytes = data // layers
    extra_weights = 6 * layer_bytes  # the fp32 weights of the 6 extra layers: ~100 MB
    # Materialising the graph would add at least those 100 MB; streaming adds (almost) nothing.
    assert peaks[8] - peaks[2] < 0.25 * extra_weights, (peaks, extra_weights)
