"""Checkpoint -> the three ONNX graphs of the bundle (vision, embed, decoder) and the bundle itself.

`build_bundle(model_dir, out_dir, quantize="int8", image_size=(448, 336))` is the whole export:
it loads a Qwen2.5-VL checkpoint, finds the action tokens in its tokenizer, exports each graph with
`torch.onnx.export` (one graph at a time, weights streamed to an external data file when large),
quantizes (see export/quantize.py), writes the settings files and `manifest.json` (edge/bundle.py) in a
temporary directory next to the output, and renames it into place only when complete, so an
interrupted export never leaves a half bundle that looks whole.

The graphs follow docs/bundle.md:
- vision: `pixel_values [n_patches, patch_dim]` -> `image_features [n_patches / merge^2, hidden]` for
  the one image grid chosen at export. The grid's window/position/cu_seqlens tensors are computed here
  with `transformers.vision_utils` and frozen into the graph (they are data-dependent on the grid).
- embed: `input_ids [batch, seq]` -> `inputs_embeds [batch, seq, hidden]`.
- decoder: inputs_embeds, a 2-D 0/1 attention mask, 3-D mrope `position_ids [3, batch, seq]` and the
  past key/values -> the LAST position's hidden state (after the final norm) and the presents. The
  causal mask is built inside the graph. lm_head is not in the graph: it ships as a numpy file.

Two exporters give the same graphs (same names, shapes, and parity with PyTorch; export/verify.py):
- torchscript (`dynamo=False`): about a second for the tiny model, but it holds ~2.5x the checkpoint
  in RAM (constant-folded weight copies + the serialized protobuf);
- dynamo (`torch.export` + onnxscript): minutes for a 0.5B decoder, but weights stream to the external
  data file, so peak RAM stays near the weights' size: the one to use for 7B.
`--exporter auto` (the default) uses torchscript up to 1 GiB of weights and dynamo above.
"""

from __future__ import annotations

import gc
import json
import os
import shutil
import tempfile
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from edge.actions import DEFAULT_VOCABULARY, ActionVocabulary
from edge.inference import bundle as fmt
from export.checks import ExportError, check_output, check_replaceable, read_checkpoint_config, read_tokenizer

DEFAULT_IMAGE_SIZE = (448, 336)  # width, height in pixels: 4:3 like most PTZ cameras, 192 image tokens
DEFAULT_OPSET = 17
EXPORTERS = ("auto", "torchscript", "dynamo")
AUTO_DYNAMO_BYTES = 1 << 30  # `auto` switches to the dynamo exporter above 1 GiB of weights

Progress = Callable[[str], None]


@dataclass
class Checkpoint:
    """A loaded Qwen2.5-VL checkpoint: model (eval, fp32, eager attention), tokenizer, image settings."""

    path: Path
    model: Any
    tokenizer: Any
    image_settings: dict[str, Any]


# ---------------------------------------------------------------------------- loading and checks
def read_image_settings(model_dir: str | Path) -> dict[str, Any]:
    """Image mean/std, patch, merge, temporal patch and min/max pixels from preprocessor_config.json."""
    from export.tiny import QWEN_IMAGE_MEAN, QWEN_IMAGE_STD, QWEN_MAX_PIXELS, QWEN_MIN_PIXELS

    path = Path(model_dir) / "preprocessor_config.json"
    data: dict[str, Any] = {}
    if path.is_file():
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise ExportError(f"{path}: not valid JSON ({exc})") from exc
    size = data.get("size") or {}
    return {
        "image_mean": [float(v) for v in data.get("image_mean", QWEN_IMAGE_MEAN)],
        "image_std": [float(v) for v in data.get("image_std", QWEN_IMAGE_STD)],
        "patch_size": int(data.get("patch_size", 14)),
        "merge_size": int(data.get("merge_size", 2)),
        "temporal_patch_size": int(data.get("temporal_patch_size", 2)),
        "min_pixels": int(data.get("min_pixels", size.get("shortest_edge", QWEN_MIN_PIXELS))),
        "max_pixels": int(data.get("max_pixels", size.get("longest_edge", QWEN_MAX_PIXELS))),
        "source": path.name if path.is_file() else "Qwen2.5-VL defaults (no preprocessor_config.json)",
    }


def load_checkpoint(model_dir: str | Path, dtype=None) -> Checkpoint:
    """Load model (fp32 unless `dtype`, a torch dtype; eager attention, eval) and tokenizer; ExportError
    for a non-Qwen2.5-VL dir."""
    import torch
    from transformers import AutoTokenizer, Qwen2_5_VLForConditionalGeneration

    root = Path(model_dir)
    read_checkpoint_config(root)
    try:
        tokenizer = AutoTokenizer.from_pretrained(root)
    except Exception as exc:  # transformers raises many types here; all mean "no usable tokenizer"
        raise ExportError(f"{root}: cannot load its tokenizer ({type(exc).__name__}: {exc})") from exc
    if not getattr(tokenizer, "is_fast", False):
        raise ExportError(f"{root}: the tokenizer is not a fast (tokenizer.json) tokenizer; the bundle needs "
                          f"tokenizer.json")
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(root, dtype=dtype or torch.float32,
                                                               attn_implementation="eager")
    return Checkpoint(root, model.eval(), tokenizer, read_image_settings(root))


def find_action_vocabulary(tokenizer, vocabulary: ActionVocabulary = DEFAULT_VOCABULARY) -> ActionVocabulary:
    """`vocabulary`, after checking every one of its tokens is a single token of `tokenizer`.

    Raises ExportError listing the missing tokens (a checkpoint that names them differently needs an
    actions.json with its names: `eyevla-export build --actions FILE`).
    """
    vocab = tokenizer.get_vocab()
    missing = [t for t in vocabulary.all_tokens if t not in vocab]
    if missing:
        raise ExportError(f"the checkpoint's tokenizer lacks {len(missing)} of the {len(vocabulary)} action "
                          f"tokens, e.g. {missing[:5]}; is this an EyeVLA checkpoint? If it names its action "
                          f"tokens differently, pass an actions.json with its names (--actions FILE)")
    return vocabulary


def special_token_ids(tokenizer) -> dict[str, int]:
    """Ids of the prompt/grammar special tokens (fmt.SPECIAL_TOKEN_NAMES); ExportError if one is missing."""
    vocab = tokenizer.get_vocab()
    missing = [s for s in fmt.SPECIAL_TOKEN_NAMES.values() if s not in vocab]
    if missing:
        raise ExportError(f"the checkpoint's tokenizer lacks Qwen2.5-VL special tokens {missing}")
    return {name: int(vocab[s]) for name, s in fmt.SPECIAL_TOKEN_NAMES.items()}


def parse_image_size(text: str) -> tuple[int, int]:
    """'448x336' -> (448, 336); ValueError naming the text otherwise."""
    parts = text.lower().split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise ValueError(f"image size {text!r} is not WIDTHxHEIGHT, e.g. 448x336")
    return int(parts[0]), int(parts[1])


def preprocess_settings(image_settings: dict[str, Any], image_size: tuple[int, int]
                        ) -> fmt.PreprocessSettings:
    """The bundle's preprocess settings for one model input size, checked against the processor limits."""
    width, height = image_size
    s = {k: v for k, v in image_settings.items() if k != "source"}
    settings = fmt.PreprocessSettings(
        width=width, height=height, image_mean=tuple(s["image_mean"]), image_std=tuple(s["image_std"]),
        patch_size=s["patch_size"], merge_size=s["merge_size"], temporal_patch_size=s["temporal_patch_size"],
        min_pixels=s["min_pixels"], max_pixels=s["max_pixels"])
    if not settings.min_pixels <= width * height <= settings.max_pixels:
        raise ValueError(f"image size {width}x{height} ({width * height} pixels) is outside the checkpoint's "
                         f"[{settings.min_pixels}, {settings.max_pixels}] pixels")
    return settings


# ---------------------------------------------------------------------------- the three graphs
def _torch_modules():
    """The wrapper classes, defined lazily so importing this module does not import torch."""
    import torch
    from transformers import vision_utils
    from transformers.cache_utils import DynamicCache

    class VisionGraph(torch.nn.Module):
        """The vision tower + merger for ONE fixed grid; grid tensors are constants of the graph."""

        def __init__(self, visual, grid_thw: tuple[int, int, int]):
            super().__init__()
            self.visual = visual
            grid = torch.tensor([grid_thw], dtype=torch.long)
            merge = visual.spatial_merge_size
            self.grid = grid
            self.fixed = {
                "position_ids": vision_utils.get_vision_position_ids(grid, merge),
                "cu_seqlens": vision_utils.get_vision_attention_seqlens(grid, visual.config)[0],
            }
            window_index, cu_window_seqlens = vision_utils.get_vision_window_index(
                grid, merge, visual.window_size, visual.patch_size)
            self.fixed.update(window_index=window_index, cu_window_seqlens=cu_window_seqlens)

        def forward(self, pixel_values):
            # The helpers pop their keys from kwargs, so hand over a fresh dict each call.
            out = self.visual(pixel_values, grid_thw=self.grid, **dict(self.fixed))
            return out.pooler_output

    class EmbedGraph(torch.nn.Module):
        def __init__(self, embed_tokens):
            super().__init__()
            self.embed_tokens = embed_tokens

        def forward(self, input_ids):
            return self.embed_tokens(input_ids)

    class DecoderGraph(torch.nn.Module):
        """One decoder call: prefill (past 0) or k new tokens; returns last hidden state + presents."""

        def __init__(self, language_model):
            super().__init__()
            self.lm = language_model
            self.n_layers = language_model.config.num_hidden_layers

        def forward(self, inputs_embeds, attention_mask, position_ids, *past):
            seq = inputs_embeds.shape[1]
            total = attention_mask.shape[1]
            # Causal mask with the past offset, AND the 0/1 padding mask; additive, [batch, 1, seq, total].
            q_pos = torch.arange(seq, device=inputs_embeds.device)[:, None] + (total - seq)
            k_pos = torch.arange(total, device=inputs_embeds.device)[None, :]
            allowed = (k_pos <= q_pos)[None, None] & (attention_mask[:, None, None, :] > 0)
            neg = torch.finfo(inputs_embeds.dtype).min
            mask = torch.zeros(allowed.shape, dtype=inputs_embeds.dtype).masked_fill(~allowed, neg)
            pairs = [(past[2 * i], past[2 * i + 1]) for i in range(self.n_layers)]
            cache = DynamicCache(ddp_cache_data=pairs)
            out = self.lm(inputs_embeds=inputs_embeds, attention_mask={"full_attention": mask},
                          position_ids=position_ids, cache=cache, use_cache=True)
            presents = []
            for layer in out.cache.layers:
                presents.extend((layer.keys, layer.values))
            return (out.last_hidden_state[:, -1:, :], *presents)

    return VisionGraph, EmbedGraph, DecoderGraph


def decoder_io_names(n_layers: int) -> tuple[list[str], list[str]]:
    """Input and output names of decoder.onnx."""
    past = [f"past_key_values.{i}.{kv}" for i in range(n_layers) for kv in ("key", "value")]
    present = [f"present.{i}.{kv}" for i in range(n_layers) for kv in ("key", "value")]
    return ["inputs_embeds", "attention_mask", "position_ids", *past], ["hidden_states", *present]


def choose_exporter(model, exporter: str = "auto") -> str:
    """"torchscript" or "dynamo": `auto` picks dynamo once the weights pass AUTO_DYNAMO_BYTES.

    TorchScript is fast (about a second for the tiny model) but holds ~2.5x the checkpoint in RAM
    (constant-folded weight copies plus the serialized protobuf); dynamo is slower (minutes for a
    0.5B decoder) but streams weights to external data, so a large export stays near 1x.
    """
    if exporter not in EXPORTERS:
        raise ExportError(f"exporter {exporter!r} is not one of {EXPORTERS}")
    if exporter != "auto":
        return exporter
    weights = sum(p.numel() * p.element_size() for p in model.parameters())
    return "dynamo" if weights > AUTO_DYNAMO_BYTES else "torchscript"


def _torch_export(module, args: tuple, path: Path, input_names: list[str], output_names: list[str],
                  dynamic_axes: dict[str, dict[int, str]], opset: int, exporter: str = "torchscript",
                  n_named: int | None = None, progress: Progress | None = None) -> int:
    """torch.onnx.export of `module(*args)` into `path`; returns the opset used.

    torchscript: a graph under protobuf's 2 GiB limit is one file; above it the exporter writes one
    file per tensor, which are streamed into a single `path.name + ".data"` (consolidate_external_data).
    dynamo: `n_named` leading args are named inputs, the rest one varargs tuple (the past key/values);
    every axis named in `dynamic_axes` is dynamic (Dim.AUTO); weights over 1 GiB go to `path.name.data`.
    """
    import torch

    work = Path(tempfile.mkdtemp(prefix=f".{path.stem}-", dir=path.parent))
    try:
        raw = work / path.name
        with torch.no_grad(), warnings.catch_warnings():
            # Tracer warnings about Python ints are expected: the vision grid is fixed on purpose.
            warnings.simplefilter("ignore")
            if exporter == "dynamo":
                opset = max(opset, 18)  # the dynamo exporter's minimum
                auto = torch.export.Dim.AUTO
                shapes = [{ax: auto for ax in dynamic_axes.get(name, {})} or None
                          for name in input_names[:len(args)]]
                n = len(args) if n_named is None else n_named
                dynamic = (*shapes[:n], tuple(shapes[n:])) if n < len(args) else tuple(shapes)
                program = torch.onnx.export(module, args, input_names=input_names, output_names=output_names,
                                            dynamic_shapes=dynamic if dynamic_axes else None,
                                            opset_version=opset, dynamo=True, optimize=True, verbose=False)
                weights = sum(p.numel() * p.element_size() for p in module.parameters())
                program.save(str(path), external_data=weights > (1 << 30))
                return opset
            torch.onnx.export(module, args, str(raw), input_names=input_names, output_names=output_names,
                              dynamic_axes=dynamic_axes, opset_version=opset, dynamo=False,
                              do_constant_folding=True)
        if any(p.name != raw.name for p in work.iterdir()):
            consolidate_external_data(raw, path, delete_sources=True, progress=progress)
        else:
            os.replace(raw, path)
        return opset
    finally:
        shutil.rmtree(work, ignore_errors=True)


def consolidate_external_data(src: Path, dst: Path, chunk_bytes: int = 1 << 24, delete_sources: bool = False,
                              progress: Progress | None = None) -> None:
    """Rewrite the ONNX model `src` (external data in any files next to it) as `dst` + `dst.name`.data.

    Tensor bytes are copied in 16 MiB chunks, so memory stays at the size of the graph structure,
    not of the weights (a 7B decoder's weights are tens of GB). delete_sources: remove each source
    file once its last tensor is copied, so the disk holds the weights ~once, not twice (the 7B
    vision tower: 2.7 GB in one file per tensor from torchscript).
    """
    import onnx
    from onnx.external_data_helper import _get_all_tensors, uses_external_data

    from export.progress import Meter

    proto = onnx.load(str(src), load_external_data=False)
    data_name = dst.name + ".data"
    tensors = [t for t in _get_all_tensors(proto) if uses_external_data(t)]
    infos = [{e.key: e.value for e in t.external_data} for t in tensors]
    uses: dict[str, int] = {}
    for info in infos:
        uses[info["location"]] = uses.get(info["location"], 0) + 1
    total = sum((src.parent / loc).stat().st_size for loc in uses)
    meter = Meter(dst.name, len(tensors), total, progress or (lambda _msg: None), every=5.0)
    offset = 0
    with open(dst.parent / data_name, "wb") as out:
        for n, (tensor, info) in enumerate(zip(tensors, infos, strict=True), 1):
            source = src.parent / info["location"]
            start = int(info.get("offset", 0))
            length = int(info["length"]) if "length" in info else None
            with open(source, "rb") as fh:
                fh.seek(start)
                left = length if length is not None else (os.fstat(fh.fileno()).st_size - start)
                size = left
                while left > 0:
                    block = fh.read(min(chunk_bytes, left))
                    if not block:
                        raise ExportError(f"{source}: ends early; export again")
                    out.write(block)
                    left -= len(block)
            uses[info["location"]] -= 1
            if delete_sources and not uses[info["location"]] and source != src:
                source.unlink()
            del tensor.external_data[:]  # (onnx's set_external_data insists on raw_data in memory)
            for key, value in (("location", data_name), ("offset", str(offset)), ("length", str(size))):
                entry = tensor.external_data.add()
                entry.key, entry.value = key, value
            offset += size
            meter.update(n, min(offset, total))
    onnx.save_model(proto, str(dst))


def export_vision(model, settings: fmt.PreprocessSettings, path: Path, opset: int = DEFAULT_OPSET,
                  exporter: str = "torchscript", progress: Progress | None = None) -> dict:
    """Write vision.onnx for the grid of `settings`; returns its I/O record for the manifest."""
    import torch

    VisionGraph, _, _ = _torch_modules()
    visual = model.model.visual
    if visual.patch_size != settings.patch_size or visual.spatial_merge_size != settings.merge_size:
        raise ExportError(f"preprocessor patch/merge {settings.patch_size}/{settings.merge_size} disagree "
                          f"with the vision config {visual.patch_size}/{visual.spatial_merge_size}")
    module = VisionGraph(visual, settings.grid_thw).eval()
    pixel_values = torch.zeros(settings.n_patches, settings.patch_dim)
    _torch_export(module, (pixel_values,), path, ["pixel_values"], ["image_features"], {}, opset, exporter,
                  progress=progress)
    hidden = model.config.text_config.hidden_size
    return {"inputs": {"pixel_values": ["float32", [settings.n_patches, settings.patch_dim]]},
            "outputs": {"image_features": ["float32", [settings.n_image_tokens, hidden]]},
            "grid_thw": list(settings.grid_thw)}


def export_embed(model, path: Path, opset: int = DEFAULT_OPSET, exporter: str = "torchscript") -> dict:
    """Write embed.onnx (token id -> embedding); returns its I/O record."""
    import torch

    _, EmbedGraph, _ = _torch_modules()
    module = EmbedGraph(model.model.language_model.embed_tokens).eval()
    ids = torch.zeros(2, 3, dtype=torch.long)
    axes = {"input_ids": {0: "batch", 1: "seq"}, "inputs_embeds": {0: "batch", 1: "seq"}}
    _torch_export(module, (ids,), path, ["input_ids"], ["inputs_embeds"], axes, opset, exporter)
    hidden = model.config.text_config.hidden_size
    return {"inputs": {"input_ids": ["int64", ["batch", "seq"]]},
            "outputs": {"inputs_embeds": ["float32", ["batch", "seq", hidden]]}}


def text_settings(model) -> fmt.TextSettings:
    cfg = model.config.text_config
    head_dim = getattr(cfg, "head_dim", None) or cfg.hidden_size // cfg.num_attention_heads
    eos = model.generation_config.eos_token_id if model.generation_config is not None else None
    eos = eos if eos is not None else cfg.eos_token_id
    eos_ids = tuple(int(e) for e in (eos if isinstance(eos, (list, tuple)) else [eos]) if e is not None)
    return fmt.TextSettings(hidden_size=cfg.hidden_size, num_layers=cfg.num_hidden_layers,
                            num_kv_heads=cfg.num_key_value_heads, head_dim=head_dim,
                            vocab_size=int(model.lm_head.weight.shape[0]), eos_token_ids=eos_ids)


def export_decoder(model, path: Path, opset: int = DEFAULT_OPSET, exporter: str = "torchscript") -> dict:
    """Write decoder.onnx (dynamic batch, seq and past); returns its I/O record."""
    import torch

    _, _, DecoderGraph = _torch_modules()
    text = text_settings(model)
    module = DecoderGraph(model.model.language_model).eval()
    # Trace with batch 2, seq 3, past 4 so no size is mistaken for a constant 0 or 1.
    batch, seq, past = 2, 3, 4
    embeds = torch.zeros(batch, seq, text.hidden_size)
    mask = torch.ones(batch, past + seq, dtype=torch.long)
    pos = torch.arange(past, past + seq).view(1, 1, -1).expand(3, batch, -1).contiguous()
    kv = [torch.zeros(batch, text.num_kv_heads, past, text.head_dim) for _ in range(2 * text.num_layers)]
    inputs, outputs = decoder_io_names(text.num_layers)
    axes: dict[str, dict[int, str]] = {"inputs_embeds": {0: "batch", 1: "seq"},
                                       "attention_mask": {0: "batch", 1: "past_plus_seq"},
                                       "position_ids": {1: "batch", 2: "seq"}, "hidden_states": {0: "batch"}}
    axes.update({n: {0: "batch", 2: "past"} for n in inputs[3:]})
    axes.update({n: {0: "batch", 2: "past_plus_seq"} for n in outputs[1:]})
    _torch_export(module, (embeds, mask, pos, *kv), path, inputs, outputs, axes, opset, exporter, n_named=3)
    kv_shape = ["batch", text.num_kv_heads, "past", text.head_dim]
    return {"inputs": {"inputs_embeds": ["float32", ["batch", "seq", text.hidden_size]],
                       "attention_mask": ["int64", ["batch", "past_plus_seq"]],
                       "position_ids": ["int64", [3, "batch", "seq"]],
                       **{n: ["float32", kv_shape] for n in inputs[3:]}},
            "outputs": {"hidden_states": ["float32", ["batch", 1, text.hidden_size]],
                        **{n: ["float32", ["batch", text.num_kv_heads, "past_plus_seq", text.head_dim]]
                           for n in outputs[1:]}}}


# ---------------------------------------------------------------------------- the bundle
def _versions() -> dict[str, str]:
    from importlib import metadata

    out = {}
    for dist in ("torch", "transformers", "onnx", "onnxruntime", "eyevla-edge"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = "not installed"
    return out


def _publish(tmp: Path, out_dir: Path, force: bool) -> None:
    """Rename the finished bundle into place (replacing an old bundle only when forced)."""
    if out_dir.exists():
        if not force:
            raise ExportError(f"{out_dir} appeared during the export; not replacing it (use --force)")
        check_replaceable(out_dir)  # again: it may have changed during the export
        old = out_dir.with_name(f".{out_dir.name}.old-{os.getpid()}")
        os.replace(out_dir, old)
        os.replace(tmp, out_dir)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, out_dir)


def build_bundle(model_dir: str | Path, out_dir: str | Path, *, quantize: str = "int8",
                 image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE, opset: int = DEFAULT_OPSET,
                 exporter: str = "auto", int8_method: str = "dynamic",
                 force: bool = False, actions: str | Path | None = None, checkpoint: Checkpoint | None = None,
                 progress: Progress | None = None) -> Path:
    """Export `model_dir` to a complete, verified-on-load bundle at `out_dir`; returns `out_dir`.

    quantize: "int8" (decoder MatMul weights and the embedding table int8, lm_head int8 per row; the
    vision graph stays fp32) or "fp32". int8_method: how the decoder's MatMuls become int8
    ("dynamic" or "nbits8", see export/quantize.py). `checkpoint` lets a caller that already loaded
    the model reuse it.
    """
    from export import quantize as q

    say = progress or (lambda _msg: None)
    if quantize not in fmt.QUANTIZATIONS:
        raise ExportError(f"quantization {quantize!r} is not one of {fmt.QUANTIZATIONS}")
    if int8_method not in q.INT8_METHODS:
        raise ExportError(f"int8 method {int8_method!r} is not one of {q.INT8_METHODS}")
    out = Path(out_dir)
    check_output(out, force)
    read_checkpoint_config(model_dir)
    # Cheap checks first, so a bad option fails before minutes of loading.
    settings = preprocess_settings(read_image_settings(model_dir), image_size)
    vocabulary = ActionVocabulary.load(actions) if actions else _checkpoint_vocabulary(Path(model_dir))
    if checkpoint is None:  # tokenizer.json alone answers these in a second, before a multi-GB load
        quick = read_tokenizer(model_dir)
        find_action_vocabulary(quick, vocabulary)
        special_token_ids(quick)
    t0 = time.perf_counter()
    ckpt = checkpoint or load_checkpoint(model_dir)
    vocabulary = find_action_vocabulary(ckpt.tokenizer, vocabulary)
    ids = special_token_ids(ckpt.tokenizer)
    rows = int(ckpt.model.lm_head.weight.shape[0])
    vocab = ckpt.tokenizer.get_vocab()
    beyond = [t for t in [*vocabulary.all_tokens, *fmt.SPECIAL_TOKEN_NAMES.values()] if vocab[t] >= rows]
    if beyond:
        raise ExportError(f"{ckpt.path}: tokens {beyond[:5]} have ids beyond the model's {rows} embedding "
                          f"rows; the checkpoint's embeddings were not resized after adding them")
    say(f"loaded {ckpt.path} ({time.perf_counter() - t0:.1f} s)")

    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes it 0700; the bundle is read by the service user
    try:
        graphs: dict[str, Any] = {}
        tool = choose_exporter(ckpt.model, exporter)
        if tool == "dynamo":
            opset = max(opset, 18)
        say(f"exporter: {tool}, opset {opset}")
        steps = [(fmt.VISION, lambda p: export_vision(ckpt.model, settings, p, opset, tool)),
                 (fmt.EMBED, lambda p: export_embed(ckpt.model, p, opset, tool)),
                 (fmt.DECODER, lambda p: export_decoder(ckpt.model, p, opset, tool))]
        for i, (name, step) in enumerate(steps, 1):
            t = time.perf_counter()
            say(f"[{i}/{len(steps) + 1}] exporting {name} ...")
            graphs[name] = step(tmp / name)
            say(f"[{i}/{len(steps) + 1}] exported {name} ({time.perf_counter() - t:.1f} s)")
        t = time.perf_counter()
        say(f"[4/4] writing lm_head and settings ({quantize}) ...")
        lm_head = q.write_lm_head(ckpt.model.lm_head.weight.detach().cpu().numpy(), tmp, quantize)
        text = text_settings(ckpt.model)
        if checkpoint is None:
            # Our own model: let it go before the quantizer loads the fp32 graphs (peak RAM).
            ckpt.model = None
            gc.collect()
        quant_info = q.quantize_graphs(tmp, quantize, lm_head, progress=say, method=int8_method)
        ckpt.tokenizer.backend_tokenizer.save(str(tmp / fmt.TOKENIZER))
        vocabulary.save(tmp / fmt.ACTIONS)
        (tmp / fmt.PREPROCESS).write_text(json.dumps(settings.to_dict(), indent=2) + "\n", encoding="utf-8")
        prompt = fmt.PromptSettings(tokens=dict(fmt.SPECIAL_TOKEN_NAMES), token_ids=ids)
        (tmp / fmt.PROMPT).write_text(json.dumps(prompt.to_dict(), indent=2) + "\n", encoding="utf-8")
        fmt.write_manifest(tmp, {
            "model_id": ckpt.path.resolve().name,
            "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "quantization": quant_info,
            "versions": _versions(),
            "image": {**settings.to_dict(), "grid_thw": list(settings.grid_thw),
                      "n_image_tokens": settings.n_image_tokens, "source": ckpt.image_settings["source"]},
            "text": text.to_dict(),
            "graphs": graphs,
            "exporter": {"tool": f"torch.onnx.export ({tool})", "opset": opset},
        })
        say(f"[4/4] wrote weights and settings ({time.perf_counter() - t:.1f} s)")
        _publish(tmp, out, force)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    say(f"bundle ready: {out} ({time.perf_counter() - t0:.1f} s)")
    return out


def _checkpoint_vocabulary(model_dir: Path) -> ActionVocabulary:
    """The checkpoint's own actions.json if it ships one, else the 43-token default."""
    path = model_dir / fmt.ACTIONS
    if path.is_file():
        try:
            return ActionVocabulary.load(path)
        except ValueError as exc:
            raise ExportError(str(exc)) from exc
    return DEFAULT_VOCABULARY
