"""A random-weight checkpoint of any Qwen2.5-VL shape, written tensor by tensor (no model in memory).

`write_standin(out_dir, size="7b")` writes what Hugging Face ships for Qwen2.5-VL-7B-Instruct plus the
EyeVLA action tokens: `config.json` with the real keys (hidden 3584, 28 layers, 28 heads, 4 KV heads,
intermediate 18944, vocab 152064 + 43 action rows, untied `lm_head`, the 7B vision tower),
bf16 tensors in sharded safetensors files with `model.safetensors.index.json`, the tokenizer and
`preprocessor_config.json` of export/tiny.py (a small BPE vocabulary; the embedding keeps the real row
count, as `tiny --size small` does). Each tensor is generated and written in chunks of CHUNK_ELEMENTS,
so memory stays at a few hundred MB whatever the model size (the 7B stand-in is 16.6 GB on disk).

`text`/`vision` overrides give other shapes of the same layout (tests use tiny widths).
"""

from __future__ import annotations

import json
import struct
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from edge.actions import DEFAULT_VOCABULARY

CHUNK_ELEMENTS = 1 << 24  # 16M values (32 MB bf16) per write
SHARD_BYTES = 4 << 30  # the real 7B repository's shards are ~3.9 GB each
INIT_STD = 0.02  # Qwen2.5's initializer_range

TEXT_7B = dict(hidden_size=3584, intermediate_size=18944, num_hidden_layers=28, num_attention_heads=28,
               num_key_value_heads=4, vocab_size=152064, max_position_embeddings=128000,
               rope_parameters={"rope_type": "default", "rope_theta": 1e6, "mrope_section": [16, 24, 24]},
               rms_norm_eps=1e-6)
VISION_7B = dict(depth=32, hidden_size=1280, intermediate_size=3420, num_heads=16, out_hidden_size=3584,
                 fullatt_block_indexes=[7, 15, 23, 31], window_size=112, patch_size=14, spatial_merge_size=2,
                 temporal_patch_size=2, in_channels=3, tokens_per_second=2)
STANDIN_SIZES = {"7b": (TEXT_7B, VISION_7B)}

Progress = Callable[[str], None]


def config_dict(text: dict[str, Any], vision: dict[str, Any], tokenizer) -> dict[str, Any]:
    """config.json of a Qwen2.5-VL checkpoint with `text`/`vision` settings and the tokenizer's ids.

    The embedding has `text["vocab_size"]` + 43 rows (the fine-tune added the action tokens)."""
    from transformers import Qwen2_5_VLConfig

    from export.tiny import QWEN_SPECIAL_TOKENS

    ids = {t: tokenizer.convert_tokens_to_ids(t) for t in QWEN_SPECIAL_TOKENS}
    text = {**text, "vocab_size": int(text["vocab_size"]) + len(DEFAULT_VOCABULARY),
            "bos_token_id": ids["<|endoftext|>"], "eos_token_id": ids["<|im_end|>"],
            "pad_token_id": ids["<|endoftext|>"]}
    vision = {**vision, "out_hidden_size": text["hidden_size"]}
    config = Qwen2_5_VLConfig(text_config=text, vision_config=vision, tie_word_embeddings=False,
                              image_token_id=ids["<|image_pad|>"], video_token_id=ids["<|video_pad|>"],
                              vision_start_token_id=ids["<|vision_start|>"],
                              vision_end_token_id=ids["<|vision_end|>"])
    out = config.to_dict()
    out["dtype"] = "bfloat16"
    out.setdefault("architectures", ["Qwen2_5_VLForConditionalGeneration"])
    return out


def tensor_specs(config: dict[str, Any]) -> list[tuple[str, tuple[int, ...]]]:
    """(name, shape) of every tensor of a Qwen2.5-VL checkpoint, as Hugging Face names them."""
    t, v = config["text_config"], config["vision_config"]
    h, inter, heads, kv = t["hidden_size"], t["intermediate_size"], t["num_attention_heads"], \
        t["num_key_value_heads"]
    d = t.get("head_dim") or h // heads
    specs: list[tuple[str, tuple[int, ...]]] = [("model.embed_tokens.weight", (t["vocab_size"], h))]
    for i in range(t["num_hidden_layers"]):
        p = f"model.layers.{i}."
        specs += [(p + "input_layernorm.weight", (h,)), (p + "post_attention_layernorm.weight", (h,)),
                  (p + "self_attn.q_proj.weight", (heads * d, h)),
                  (p + "self_attn.q_proj.bias", (heads * d,)),
                  (p + "self_attn.k_proj.weight", (kv * d, h)), (p + "self_attn.k_proj.bias", (kv * d,)),
                  (p + "self_attn.v_proj.weight", (kv * d, h)), (p + "self_attn.v_proj.bias", (kv * d,)),
                  (p + "self_attn.o_proj.weight", (h, heads * d)),
                  (p + "mlp.gate_proj.weight", (inter, h)), (p + "mlp.up_proj.weight", (inter, h)),
                  (p + "mlp.down_proj.weight", (h, inter))]
    specs += [("model.norm.weight", (h,)), ("lm_head.weight", (t["vocab_size"], h))]
    vh, vi, merge = v["hidden_size"], v["intermediate_size"], v["spatial_merge_size"]
    specs.append(("visual.patch_embed.proj.weight",
                  (vh, v["in_channels"], v["temporal_patch_size"], v["patch_size"], v["patch_size"])))
    for i in range(v["depth"]):
        p = f"visual.blocks.{i}."
        specs += [(p + "norm1.weight", (vh,)), (p + "norm2.weight", (vh,)),
                  (p + "attn.qkv.weight", (3 * vh, vh)), (p + "attn.qkv.bias", (3 * vh,)),
                  (p + "attn.proj.weight", (vh, vh)), (p + "attn.proj.bias", (vh,))]
        for name, shape in (("gate_proj", (vi, vh)), ("up_proj", (vi, vh)), ("down_proj", (vh, vi))):
            specs += [(p + f"mlp.{name}.weight", shape), (p + f"mlp.{name}.bias", (shape[0],))]
    wide = vh * merge ** 2
    specs += [("visual.merger.ln_q.weight", (vh,)), ("visual.merger.mlp.0.weight", (wide, wide)),
              ("visual.merger.mlp.0.bias", (wide,)),
              ("visual.merger.mlp.2.weight", (v["out_hidden_size"], wide)),
              ("visual.merger.mlp.2.bias", (v["out_hidden_size"],))]
    return specs


def _bf16_chunks(name: str, shape: tuple[int, ...], rng: np.random.Generator) -> Iterator[bytes]:
    """The bytes of one random bf16 tensor, CHUNK_ELEMENTS values at a time.

    Norm weights are 1 (as initialised), biases and matrices N(0, INIT_STD). bf16 is the top half of
    a float32 (truncation; the values are random anyway)."""
    n = int(np.prod(shape))
    for start in range(0, n, CHUNK_ELEMENTS):
        count = min(CHUNK_ELEMENTS, n - start)
        if "norm" in name or name.endswith("ln_q.weight"):
            values = np.ones(count, dtype=np.float32)
        else:
            values = rng.standard_normal(count, dtype=np.float32) * np.float32(INIT_STD)
        yield (values.view(np.uint32) >> 16).astype(np.uint16).tobytes()


def _shards(specs: list[tuple[str, tuple[int, ...]]], shard_bytes: int) -> list[list[tuple[str, tuple]]]:
    shards: list[list[tuple[str, tuple]]] = [[]]
    size = 0
    for name, shape in specs:
        nbytes = 2 * int(np.prod(shape))
        if shards[-1] and size + nbytes > shard_bytes:
            shards.append([])
            size = 0
        shards[-1].append((name, shape))
        size += nbytes
    return shards


def write_safetensors_streamed(path: Path, tensors: list[tuple[str, tuple]], rng: np.random.Generator,
                               on_tensor: Callable[[str, int], None] | None = None) -> int:
    """One safetensors file of random bf16 `tensors`, written chunk by chunk; returns its data bytes.

    The format: an 8-byte little-endian header length, a JSON header (name -> dtype, shape,
    data_offsets; padded with spaces to 8 bytes), then the tensors' bytes back to back."""
    header: dict[str, Any] = {"__metadata__": {"format": "pt"}}
    offset = 0
    for name, shape in tensors:
        nbytes = 2 * int(np.prod(shape))
        header[name] = {"dtype": "BF16", "shape": list(shape), "data_offsets": [offset, offset + nbytes]}
        offset += nbytes
    raw = json.dumps(header, separators=(",", ":")).encode()
    raw += b" " * (-len(raw) % 8)
    with open(path, "wb") as fh:
        fh.write(struct.pack("<Q", len(raw)))
        fh.write(raw)
        for name, shape in tensors:
            for block in _bf16_chunks(name, shape, rng):
                fh.write(block)
            if on_tensor:
                on_tensor(name, 2 * int(np.prod(shape)))
    return offset


def write_standin(out_dir: str | Path, size: str = "7b", seed: int = 0, *, text: dict | None = None,
                  vision: dict | None = None, shard_bytes: int = SHARD_BYTES,
                  progress: Progress | None = None) -> Path:
    """Write a random bf16 Qwen2.5-VL checkpoint of `size` (STANDIN_SIZES) to the new `out_dir`.

    `text`/`vision` override the size's settings (e.g. fewer layers). Returns the directory."""
    from export.tiny import (
        QWEN_IMAGE_MEAN,
        QWEN_IMAGE_STD,
        QWEN_MAX_PIXELS,
        QWEN_MIN_PIXELS,
        build_tokenizer,
        new_checkpoint_dir,
    )

    if size not in STANDIN_SIZES:
        raise ValueError(f"unknown stand-in size {size!r}; expected one of {sorted(STANDIN_SIZES)}")
    out = new_checkpoint_dir(out_dir)
    say = progress or (lambda _msg: None)
    base_text, base_vision = STANDIN_SIZES[size]
    tokenizer = build_tokenizer()
    config = config_dict({**base_text, **(text or {})}, {**base_vision, **(vision or {})}, tokenizer)
    specs = tensor_specs(config)
    total = sum(2 * int(np.prod(s)) for _, s in specs)
    shards = _shards(specs, shard_bytes)
    rng = np.random.default_rng(seed)
    weight_map: dict[str, str] = {}
    done = [0, 0]

    def tick(name: str, nbytes: int) -> None:
        done[0] += 1
        done[1] += nbytes
        if done[0] % 50 == 0 or done[0] == len(specs):
            say(f"  tensors {done[0]}/{len(specs)}, {done[1] / 1e9:.2f}/{total / 1e9:.2f} GB")

    for i, tensors in enumerate(shards, 1):
        fname = f"model-{i:05d}-of-{len(shards):05d}.safetensors"
        write_safetensors_streamed(out / fname, tensors, rng, tick)
        weight_map.update({name: fname for name, _ in tensors})
    index = {"metadata": {"total_size": total}, "weight_map": weight_map}
    (out / "model.safetensors.index.json").write_text(json.dumps(index, indent=2) + "\n", encoding="utf-8")
    (out / "config.json").write_text(json.dumps(config, indent=2) + "\n", encoding="utf-8")
    generation = {"do_sample": False, "bos_token_id": config["text_config"]["bos_token_id"],
                  "eos_token_id": config["text_config"]["eos_token_id"],
                  "pad_token_id": config["text_config"]["pad_token_id"]}
    (out / "generation_config.json").write_text(json.dumps(generation, indent=2) + "\n", encoding="utf-8")
    tokenizer.save_pretrained(out)
    preprocessor = {
        "image_processor_type": "Qwen2VLImageProcessor", "do_resize": True, "do_rescale": True,
        "rescale_factor": 1 / 255, "do_normalize": True, "do_convert_rgb": True,
        "image_mean": list(QWEN_IMAGE_MEAN), "image_std": list(QWEN_IMAGE_STD),
        "min_pixels": QWEN_MIN_PIXELS, "max_pixels": QWEN_MAX_PIXELS,
        "patch_size": config["vision_config"]["patch_size"],
        "merge_size": config["vision_config"]["spatial_merge_size"],
        "temporal_patch_size": config["vision_config"]["temporal_patch_size"],
    }
    (out / "preprocessor_config.json").write_text(json.dumps(preprocessor, indent=2) + "\n", encoding="utf-8")
    return out


def parameter_count(config: dict[str, Any]) -> int:
    """How many parameters a checkpoint of `config` holds."""
    return sum(int(np.prod(s)) for _, s in tensor_specs(config))
