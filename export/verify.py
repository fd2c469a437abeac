"""Parity of a bundle with its checkpoint: transformers (PyTorch) against onnxruntime, graph by graph.

For each synthetic prompt (a generated image at the bundle's model input size + an instruction):
- vision: the same `pixel_values` (from transformers' own image processor) through the PyTorch vision
  tower and through vision.onnx -> max abs difference of the image features;
- embed: the prompt ids through both embeddings;
- prefill: the whole prompt through the PyTorch model (which computes its own 3-D rope positions) and
  through decoder.onnx with edge.inference.preprocess's positions -> last hidden state and every present;
- decode: `steps` greedy steps, PyTorch's cache against the bundle's presents, hidden state per step;
- greedy tokens: `model.generate(do_sample=False)` against the bundle's greedy loop (full lm_head);
- grammar: the bbox + action decoded under edge.inference.grammar's constraints by PyTorch (fp32, generate()
  with the grammar mask) and by the device's own path, `edge.inference.runtime.Runtime.decide` on the BGR
  frame (a minimal loop here, `ort_greedy`, if edge.inference.runtime is absent);
- fidelity (what quantization tools report): along transformers' own constrained answer (teacher-forced,
  so one early difference does not decide the rest), at every choice the grammar leaves open, the
  next-token distributions of both sides over the legal tokens: mean KL(transformers || bundle), top-1
  agreement, and top-1 agreement where transformers' choice is clear (its top-1 logit ahead of the
  second by at least `CLEAR_MARGIN` nats). A random-weight checkpoint's near-ties move the exact
  bbox + action (reported, not judged) but not these.

- decisions (what the camera does): the bundle's own decision (the device's path, free-running) against
  transformers' constrained one, per prompt: box IoU against the reference's box and |delta| of pan, tilt
  and zoom. Judged on the prompts transformers decided clearly (every choice clear, or its runner-up
  there would move the decision no further than the tolerances: `decided_clearly`; a near-tie that
  could move it further lets the bundle flip it through no fault of the format): at least
  `min_clear_decisions` of them within the tolerances (`DecisionStats`); the rest are reported.

The reference runs first for every prompt, then the bundle. In fp32 (the default) transformers stays
loaded for the graph diffs; in bf16 (`reference_dtype="bf16"`, half the memory: a 7B checkpoint in about
15 GB) it is freed before the bundle loads, graph diffs are not compared, fp32 greedy identity is not
required, and the KL bound grows by `BF16_KL_ALLOWANCE` for the reference's own rounding.

`verify_bundle` returns a VerifyReport; `eyevla-export verify` prints it and exits non-zero when fp32
parity is worse than `max_diff`, fp32 greedy tokens differ, the mean KL is above `max_kl`, the
clear-margin top-1 agreement is below `min_clear_agreement`, or too few clear decisions agree (`judge`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from edge.inference import bundle as fmt
from export.verify_judge import (  # noqa: F401  (verify's public names, re-exported)
    CLEAR_MARGIN,
    MAX_DELTA_DEG,
    MAX_DELTA_ZOOM_UNITS,
    MIN_CLEAR_DECISIONS,
    MIN_DECISION_IOU,
    ChoiceStats,
    DecisionDelta,
    DecisionStats,
    choice_points,
    decided_clearly,
    failure_hints,
    is_clear,
    judge,
    parse_or_none,
)

INSTRUCTIONS = (
    "What is the brand of the pen?", "Read the label on the bottle.", "Look at the red cup.",
    "Zoom into the clock on the left.", "What is the title of the book?", "Find the price tag.",
    "Which logo is on the laptop?", "Show me the small plant near the window.",
)


# The longest constrained output: a 21-token box, a 25-token action (29.9, 29.9, 999), end of turn.
GRAMMAR_MAX_TOKENS = 64

# Fidelity thresholds (see the module doc; CLEAR_MARGIN, what makes a choice clear, is in
# export.verify_decisions). Set from measurements (docs/bundle.md,
# "Fidelity"; 40 prompts, AMD EPYC AVX2 without VNNI): on the reference model, mean KL 0.0005 for int8
# with 7-bit weights, 0.0001 nbits8, 0 fp32, and 0.0035 for int8 with full-range 8-bit weights, whose
# saturating AVX2 kernel this threshold is there to catch; the tiny random checkpoint: ~0 for all.
MAX_MEAN_KL = 0.002
MIN_CLEAR_AGREEMENT = 0.98


def synthetic_image(index: int, width: int, height: int) -> np.ndarray:
    """A deterministic RGB uint8 [height, width, 3] test image: a gradient and a few coloured boxes."""
    rng = np.random.default_rng(index)
    yy, xx = np.mgrid[0:height, 0:width]
    img = np.stack([xx * 255 // max(width - 1, 1), yy * 255 // max(height - 1, 1),
                    np.full_like(xx, (index * 37) % 256)], axis=-1).astype(np.uint8)
    for _ in range(3):
        w, h = rng.integers(width // 8, width // 2), rng.integers(height // 8, height // 2)
        x, y = rng.integers(0, width - w), rng.integers(0, height - h)
        img[y:y + h, x:x + w] = rng.integers(0, 256, size=3, dtype=np.uint8)
    return img


# ---------------------------------------------------------------------------- the bundle side
class OrtBundle:
    """The three graphs of a bundle in onnxruntime sessions, plus its lm_head (one thread by default)."""

    def __init__(self, bundle: fmt.Bundle, threads: int = 1):
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3

        def session(path: Path):
            return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])

        self.bundle = bundle
        self.vision = session(bundle.vision_path)
        self.embed = session(bundle.embed_path)
        self.decoder = session(bundle.decoder_path)
        self.lm_head = bundle.lm_head()
        self.text = bundle.text
        self.past_names = [i.name for i in self.decoder.get_inputs()][3:]

    def image_features(self, pixel_values: np.ndarray) -> np.ndarray:
        return self.vision.run(None, {"pixel_values": pixel_values.astype(np.float32)})[0]

    def embeddings(self, input_ids: np.ndarray) -> np.ndarray:
        return self.embed.run(None, {"input_ids": input_ids.astype(np.int64).reshape(1, -1)})[0]

    def empty_past(self) -> list[np.ndarray]:
        shape = (1, self.text.num_kv_heads, 0, self.text.head_dim)
        return [np.zeros(shape, np.float32) for _ in self.past_names]

    def step(self, embeds: np.ndarray, positions: np.ndarray, past: list[np.ndarray]
             ) -> tuple[np.ndarray, list[np.ndarray]]:
        """One decoder call on `embeds [1, k, hidden]` at `positions [3, 1, k]`.

        Returns the last position's hidden state [hidden] and the presents."""
        total = past[0].shape[2] + embeds.shape[1]
        feeds = {"inputs_embeds": embeds.astype(np.float32),
                 "attention_mask": np.ones((1, total), np.int64),
                 "position_ids": positions.astype(np.int64), **dict(zip(self.past_names, past, strict=True))}
        out = self.decoder.run(None, feeds)
        return out[0][0, -1], out[1:]



@dataclass
class Prompt:
    """One prompt ready for both sides."""

    input_ids: np.ndarray  # int64 [seq]
    pixel_values: np.ndarray  # float32 [n_patches, patch_dim]
    grid_thw: tuple[int, int, int]
    positions: np.ndarray  # int64 [3, seq] (edge.inference.preprocess)
    rope_delta: int


def make_prompt(bundle: fmt.Bundle, tokenizer, image_rgb: np.ndarray, instruction: str) -> Prompt:
    """Reference pixel_values from transformers' PIL image processor; ids and positions from edge."""
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    from edge.inference.preprocess import rope_position_ids

    s = bundle.preprocess
    pixels = s.width * s.height
    processor = Qwen2VLImageProcessorPil(min_pixels=pixels, max_pixels=pixels, patch_size=s.patch_size,
                                         merge_size=s.merge_size, temporal_patch_size=s.temporal_patch_size,
                                         image_mean=list(s.image_mean), image_std=list(s.image_std))
    from PIL import Image

    out = processor(images=[Image.fromarray(image_rgb)], return_tensors="np")
    grid = tuple(int(v) for v in np.asarray(out["image_grid_thw"])[0])
    if grid != s.grid_thw:
        raise ValueError(f"the image processor made grid {grid}, the bundle was exported for {s.grid_thw}")
    text = bundle.prompt.render(instruction, s.n_image_tokens)
    ids = np.asarray(tokenizer(text, add_special_tokens=False)["input_ids"], dtype=np.int64)
    positions, delta = rope_position_ids(ids, bundle.prompt.token_ids["image_pad"], grid, s.merge_size)
    return Prompt(ids, np.asarray(out["pixel_values"], dtype=np.float32), grid, positions, delta)


def _embed_prompt(ort_model: OrtBundle, prompt: Prompt, image_pad_id: int) -> np.ndarray:
    """Token embeddings with the image features written over the image pad positions: [1, seq, hidden]."""
    embeds = ort_model.embeddings(prompt.input_ids).copy()
    features = ort_model.image_features(prompt.pixel_values)
    embeds[0, prompt.input_ids == image_pad_id] = features
    return embeds


def prefill(ort_model: OrtBundle, prompt: Prompt) -> tuple[np.ndarray, list[np.ndarray]]:
    """The prompt through the decoder as the runtime feeds it: the fixed head (up to the first image
    pad) in one call, the rest in a second (edge.inference.runtime.Runtime._prompt_head)."""
    pad = ort_model.bundle.prompt.token_ids["image_pad"]
    embeds = _embed_prompt(ort_model, prompt, pad)
    h = int(np.argmax(prompt.input_ids == pad))
    past = ort_model.empty_past()
    if h > 0:
        _, past = ort_model.step(embeds[:, :h], prompt.positions[:, None, :h], past)
    return ort_model.step(embeds[:, h:], prompt.positions[:, None, h:], past)


def _next_positions(prompt: Prompt, start: int, k: int) -> np.ndarray:
    """Positions [3, 1, k] of generated tokens at sequence indices start..start+k-1."""
    return np.broadcast_to(np.arange(start, start + k) + prompt.rope_delta, (3, 1, k)).astype(np.int64)


def ort_greedy(ort_model: OrtBundle, prompt: Prompt, steps: int, grammar=None) -> list[int]:
    """Greedy tokens from the bundle: full-vocabulary argmax, or under `grammar` (edge.inference.grammar) with
    logits only for the allowed rows and forced runs appended several tokens per decoder call."""
    eos = set(ort_model.text.eos_token_ids)
    hidden, past = prefill(ort_model, prompt)
    out: list[int] = []
    state = grammar.initial_state() if grammar is not None else None
    while len(out) < steps:
        if grammar is None:
            new = [int(np.argmax(ort_model.lm_head.logits(hidden)))]
        else:
            if grammar.is_done(state):
                break
            new = grammar.forced_run(state)
            if not new:
                allowed = grammar.allowed_ids(state)
                new = [int(allowed[int(np.argmax(ort_model.lm_head.logits(hidden, allowed)))])]
            for t in new:
                state = grammar.advance(state, t)
        new = new[:steps - len(out)]
        out.extend(new)
        if (grammar is None and new[-1] in eos) or len(out) >= steps:
            break
        start = len(prompt.input_ids) + len(out) - len(new)
        embeds = ort_model.embeddings(np.asarray(new, np.int64))
        hidden, past = ort_model.step(embeds, _next_positions(prompt, start, len(new)), past)
    return out


# ---------------------------------------------------------------------------- the PyTorch side
def _torch_inputs(model, prompt: Prompt) -> dict[str, Any]:
    import torch

    ids = torch.from_numpy(prompt.input_ids)[None]
    pixels = torch.from_numpy(prompt.pixel_values).to(model.dtype)  # a bf16 reference takes bf16 pixels
    return {"input_ids": ids, "pixel_values": pixels,
            "image_grid_thw": torch.tensor([prompt.grid_thw]),
            "mm_token_type_ids": (ids == model.config.image_token_id).long(),
            "attention_mask": torch.ones_like(ids)}


def torch_greedy(model, prompt: Prompt, steps: int, grammar=None) -> list[int]:
    """`model.generate(do_sample=False)` tokens (edge.inference.grammar's mask as logits processor)."""
    import torch
    from transformers import LogitsProcessor, LogitsProcessorList

    n_prompt = len(prompt.input_ids)
    processors = LogitsProcessorList()
    if grammar is not None:
        # The grammar's own hook: advances incrementally, and once the output is done allows only the
        # end-of-turn token (so a checkpoint whose eos list lacks it cannot run on unconstrained).
        mask_for = grammar.logits_mask_fn(int(model.lm_head.weight.shape[0]))

        class GrammarMask(LogitsProcessor):
            def __call__(self, input_ids, scores):
                allowed = torch.from_numpy(mask_for(input_ids[0, n_prompt:].tolist()))
                return scores.masked_fill(~allowed[None, :scores.shape[1]], float("-inf"))
        processors.append(GrammarMask())
    with torch.no_grad():
        out = model.generate(**_torch_inputs(model, prompt), max_new_tokens=steps, do_sample=False,
                             logits_processor=processors, pad_token_id=model.config.text_config.pad_token_id)
    return [int(t) for t in out[0, n_prompt:]]


def graph_diffs(model, ort_model: OrtBundle, prompt: Prompt, decode_steps: int) -> dict[str, float]:
    """Max abs difference per graph: vision, embed, prefill (hidden + presents), decode (k steps)."""
    import torch

    pad = ort_model.bundle.prompt.token_ids["image_pad"]
    inputs = _torch_inputs(model, prompt)
    diffs: dict[str, float] = {}
    with torch.no_grad():
        ref_feat = model.model.get_image_features(inputs["pixel_values"], inputs["image_grid_thw"])
        ref_feat = ref_feat.pooler_output[0].numpy()
        diffs["vision"] = float(np.abs(ref_feat - ort_model.image_features(prompt.pixel_values)).max())
        ref_emb = model.model.get_input_embeddings()(inputs["input_ids"]).numpy()
        diffs["embed"] = float(np.abs(ref_emb - ort_model.embeddings(prompt.input_ids)).max())

        ref = model.model(**inputs, use_cache=True)
        hidden, past = ort_model.step(_embed_prompt(ort_model, prompt, pad), prompt.positions[:, None, :],
                                      ort_model.empty_past())
        ref_kv = [t.numpy() for layer in ref.cache.layers for t in (layer.keys, layer.values)]
        diffs["prefill"] = max(float(np.abs(ref.last_hidden_state[0, -1].numpy() - hidden).max()),
                               *(float(np.abs(a - b).max()) for a, b in zip(ref_kv, past, strict=True)))
        cache, worst = ref.cache, 0.0
        token = int(np.argmax(ort_model.lm_head.logits(hidden)))
        seq = len(prompt.input_ids)
        for i in range(decode_steps):
            # transformers derives 3-D positions from its stored rope deltas: an independent check of
            # ours. (No attention_mask here: with one, it would make positions for the whole mask.)
            step = model.model(input_ids=torch.tensor([[token]]), cache=cache, use_cache=True)
            cache = step.cache
            hidden, past = ort_model.step(ort_model.embeddings(np.asarray([token])),
                                          _next_positions(prompt, seq + i, 1), past)
            worst = max(worst, float(np.abs(step.last_hidden_state[0, -1].numpy() - hidden).max()))
            token = int(np.argmax(ort_model.lm_head.logits(hidden)))
        diffs["decode"] = worst
    return diffs


# ---------------------------------------------------------------------------- fidelity
def torch_choice_logits(model, prompt: Prompt, answer: list[int], at: list[int], steps: list[np.ndarray]
                        ) -> list[np.ndarray]:
    """transformers' logits (fp32) over the legal tokens at each choice, teacher-forced on `answer`."""
    import torch

    if not at:
        return []
    n = len(prompt.input_ids)
    used = answer[:at[-1]]  # the tokens fed before the last choice
    ids = np.concatenate([prompt.input_ids, np.asarray(used, np.int64)])
    full = Prompt(ids, prompt.pixel_values, prompt.grid_thw, prompt.positions, prompt.rope_delta)
    with torch.no_grad():
        logits = model(**_torch_inputs(model, full)).logits[0].float().numpy()
    return [logits[n - 1 + j][allowed] for j, allowed in zip(at, steps, strict=True)]


def ort_choice_logits(ort_model: OrtBundle, prompt: Prompt, answer: list[int], at: list[int],
                      steps: list[np.ndarray]) -> list[np.ndarray]:
    """The bundle's logits over the legal tokens at each choice, teacher-forced on `answer` (the prompt,
    then the answer up to each choice: the graph gives the last position's state)."""
    if not at:
        return []
    n = len(prompt.input_ids)
    hidden, past = prefill(ort_model, prompt)
    out, fed = [], 0
    for j, allowed in zip(at, steps, strict=True):
        if j > fed:
            run = np.asarray(answer[fed:j], np.int64)
            positions = _next_positions(prompt, n + fed, len(run))
            hidden, past = ort_model.step(ort_model.embeddings(run), positions, past)
            fed = j
        out.append(np.asarray(ort_model.lm_head.logits(hidden, allowed), dtype=np.float32))
    return out


def choice_logits(model, ort_model: OrtBundle, prompt: Prompt, grammar, answer: list[int]
                  ) -> list[tuple[np.ndarray, np.ndarray]]:
    """(transformers' logits, the bundle's logits) over the legal tokens at each open grammar choice of
    `answer` (transformers' constrained output), both sides teacher-forced on it."""
    at, steps = choice_points(grammar, answer)
    return list(zip(torch_choice_logits(model, prompt, answer, at, steps),
                    ort_choice_logits(ort_model, prompt, answer, at, steps), strict=True))


# ---------------------------------------------------------------------------- the report
@dataclass
class VerifyReport:
    """What `verify_bundle` measured; `passed` is False when a threshold failed (see `failures`)."""

    quantization: str
    n_prompts: int
    steps: int
    graph_diffs: dict[str, float] = field(default_factory=dict)  # worst over prompts
    greedy_prompt_agreement: float = 0.0  # share of prompts whose greedy tokens are all identical
    greedy_token_agreement: float = 0.0  # share of token positions before the first divergence
    grammar_agreement: float | None = None  # share of prompts with identical bbox + action
    grammar_path: str = ""  # which bundle-side decoder produced them
    failures: list[str] = field(default_factory=list)
    weight_format: str = ""  # the decoder's (bundle.weight_format): int8, nbits8, nbits4, fp32
    choices: ChoiceStats = field(default_factory=ChoiceStats)  # the fidelity figures (module doc)
    max_kl: float = MAX_MEAN_KL
    min_clear_agreement: float = MIN_CLEAR_AGREEMENT
    decisions: DecisionStats = field(default_factory=DecisionStats)  # bundle's decisions vs reference's
    min_clear_decisions: float = MIN_CLEAR_DECISIONS
    reference_dtype: str = "fp32"  # what transformers ran in: fp32, or bf16 (REFERENCE_DTYPES)
    kl_allowance: float = 0.0  # added to max_kl for a bf16 reference's own rounding

    @property
    def passed(self) -> bool:
        return not self.failures

    def format(self) -> str:
        kind = self.quantization if self.weight_format in ("", self.quantization) else \
            f"{self.quantization} (weights {self.weight_format})"
        lines = [f"bundle: {kind}, {self.n_prompts} prompts, {self.steps} greedy tokens each; reference: "
                 f"transformers in {self.reference_dtype}"]
        lines += [f"  max abs diff {name:8s} {value:.3g}" for name, value in self.graph_diffs.items()]
        if not self.graph_diffs:
            lines.append(f"  graph diffs: not compared (a {self.reference_dtype} reference; they need fp32)")
        lines.append(f"  greedy tokens identical: {self.greedy_prompt_agreement:.1%} of prompts, "
                     f"{self.greedy_token_agreement:.1%} of tokens before the first divergence")
        if self.grammar_agreement is not None:
            lines.append(f"  bbox + action under the grammar identical: {self.grammar_agreement:.1%} "
                         f"of prompts (bundle side: {self.grammar_path}; reported, not judged)")
        d = self.decisions
        lines.append(d.format_line("all"))
        clear = d.summary(only_clear=True)
        judged = (f"pass >= {self.min_clear_decisions:.0%} within IoU >= {d.min_iou:g}, |d pan|, |d tilt| "
                  f"<= {d.max_deg:g} deg, |d zoom| <= {d.max_zoom:g} units" if clear["n"]
                  else "no prompt was decided clearly: not judged")
        lines.append(d.format_line("where the reference decided clearly (no near-tie that could move it "
                                   "past the tolerances)", only_clear=True) + f" ({judged})")
        c = self.choices
        kl_pass = f"{self.max_kl:g}" if not self.kl_allowance else \
            f"{self.max_kl:g} + {self.kl_allowance:g} for the {self.reference_dtype} reference's rounding"
        lines.append(f"  fidelity over {c.n} grammar choices: mean KL {c.mean_kl:.4f} "
                     f"(pass <= {kl_pass}), "
                     f"top-1 agreement {c.top1_agreement:.1%}; where the reference's choice is clear "
                     f"(margin >= {CLEAR_MARGIN:g} nats, {c.n_clear} choices): {c.clear_agreement:.1%} "
                     f"(pass >= {self.min_clear_agreement:.0%})")
        lines.append("  PASS" if self.passed else "  FAIL: " + "; ".join(self.failures))
        return "\n".join(lines)


def _agreement(a: list[int], b: list[int]) -> int:
    n = 0
    for x, y in zip(a, b, strict=False):
        if x != y:
            break
        n += 1
    return n


def make_grammar(bundle: fmt.Bundle):
    """edge.inference.grammar's OutputGrammar for this bundle's tokenizer, vocabulary and model input size."""
    from edge.inference.grammar import OutputGrammar, corner_separator_tokens
    from edge.inference.tokenizer import BundleTokenizer

    tokenizer = BundleTokenizer.from_file(bundle.tokenizer_path)
    separator = corner_separator_tokens(tokenizer.tokens)
    p = bundle.prompt.tokens
    return OutputGrammar(tokenizer.vocabulary(), bundle.vocabulary(), bundle.preprocess.width,
                         bundle.preprocess.height,
                         box_start=p["box_start"], box_end=p["box_end"], end_of_turn=p["end_of_turn"],
                         corner_separator=separator)


REFERENCE_DTYPES = ("fp32", "bf16")
# A bf16 reference rounds its own logits: KL(bf16 transformers || fp32 bundle) is not 0 even for an exact
# fp32 bundle. Measured on the reference checkpoint and its fp32 bundle (8 prompts, 206 choices, AMD EPYC,
# docs/bundle.md "Fidelity"): mean KL 0.0010, against 0.0000 with the fp32 reference. The allowance is
# 1.5 times that, so the bound (0.0035) still catches int8 with full-range weights (0.0035 against an
# fp32 reference, plus the rounding). Clear choices (>= 1 nat) stay judged as in fp32; at 7B bf16's
# rounding has not been measured (--max-kl moves the bound).
BF16_KL_ALLOWANCE = 0.0015


@dataclass
class _Reference:
    """What transformers said for one prompt (computed before the bundle is loaded)."""

    prompt: Prompt
    image: np.ndarray
    instruction: str
    greedy: list[int]
    answer: list[int]
    decision: Any
    at: list[int]
    steps: list[np.ndarray]
    logits: list[np.ndarray]


def load_reference(model_dir, dtype: str, checkpoint=None):
    """The checkpoint in `dtype` (fp32 or bf16). A given fp32 `checkpoint` is used as it is for fp32 and
    copied for bf16 (it may be shared)."""
    import copy
    import dataclasses

    import torch

    from export.onnx_export import load_checkpoint

    if dtype not in REFERENCE_DTYPES:
        raise ValueError(f"reference dtype {dtype!r}: use one of {', '.join(REFERENCE_DTYPES)}")
    torch_dtype = torch.float32 if dtype == "fp32" else torch.bfloat16
    if checkpoint is None:
        return load_checkpoint(model_dir, dtype=torch_dtype)
    if checkpoint.model.dtype == torch_dtype:
        return checkpoint
    return dataclasses.replace(checkpoint, model=copy.deepcopy(checkpoint.model).to(torch_dtype))


def verify_bundle(model_dir: str | Path, bundle_dir: str | Path, *, n_prompts: int = 20, steps: int = 24,
                  decode_steps: int = 4, max_diff: float = 1e-4, max_kl: float = MAX_MEAN_KL,
                  min_clear_agreement: float = MIN_CLEAR_AGREEMENT,
                  min_clear_decisions: float = MIN_CLEAR_DECISIONS, min_iou: float = MIN_DECISION_IOU,
                  max_delta_deg: float = MAX_DELTA_DEG, max_delta_zoom: float = MAX_DELTA_ZOOM_UNITS,
                  reference_dtype: str = "fp32", threads: int = 1, checkpoint=None,
                  progress=None) -> VerifyReport:
    """Run `n_prompts` synthetic prompts through the checkpoint and the bundle; see the module doc.

    The reference side runs first, for every prompt; with `reference_dtype="bf16"` the model is then
    freed before the bundle loads, and the bundle's graphs before the device's Runtime loads it again
    for the decisions, so the peak is the largest of the three, not their sum (graph diffs, which need
    both at once and fp32, are then not compared). `progress(line)`, when given, hears of
    the load and of each prompt as it finishes (a real checkpoint takes minutes).
    """
    import gc

    say = progress or (lambda _line: None)
    bundle = fmt.Bundle.load(bundle_dir)
    say(f"loading {model_dir} ({reference_dtype}) ...")
    ckpt = load_reference(model_dir, reference_dtype, checkpoint)
    model, tokenizer = ckpt.model, ckpt.tokenizer
    if int(model.lm_head.weight.shape[0]) != bundle.text.vocab_size:
        raise ValueError(f"{bundle_dir} has lm_head of {bundle.text.vocab_size} rows but {model_dir} has "
                         f"{model.lm_head.weight.shape[0]}: the bundle was not exported from this checkpoint")
    allowance = BF16_KL_ALLOWANCE if reference_dtype == "bf16" else 0.0
    report = VerifyReport(bundle.quantization, n_prompts, steps, weight_format=bundle.weight_format,
                          max_kl=max_kl, min_clear_agreement=min_clear_agreement,
                          decisions=DecisionStats(min_iou=min_iou, max_deg=max_delta_deg,
                                                  max_zoom=max_delta_zoom),
                          min_clear_decisions=min_clear_decisions, reference_dtype=reference_dtype,
                          kl_allowance=allowance)
    grammar = make_grammar(bundle)
    s = bundle.preprocess
    refs: list[_Reference] = []
    for i in range(n_prompts):  # the reference side, every prompt
        image = synthetic_image(i, s.width, s.height)
        instruction = INSTRUCTIONS[i % len(INSTRUCTIONS)]
        prompt = make_prompt(bundle, tokenizer, image, instruction)
        answer = torch_greedy(model, prompt, GRAMMAR_MAX_TOKENS, grammar)
        at, points = choice_points(grammar, answer)
        refs.append(_Reference(prompt, image, instruction, torch_greedy(model, prompt, steps), answer,
                               parse_or_none(grammar, answer), at, points,
                               torch_choice_logits(model, prompt, answer, at, points)))
        say(f"reference [{i + 1}/{n_prompts}] {instruction!r}")
    keep_model = reference_dtype == "fp32"  # graph diffs compare fp32 tensors, both sides at once
    if not keep_model:
        del model, ckpt
        checkpoint = None
        gc.collect()
        say(f"reference done ({n_prompts} prompts); transformers freed, loading the bundle ...")
    ort_model = OrtBundle(bundle, threads=threads)
    same_prompts = same_tokens = total_tokens = 0
    greedy: list[list[int]] = []
    for ref in refs:  # the bundle's graphs, as transformers' were run
        if keep_model:
            for name, value in graph_diffs(model, ort_model, ref.prompt, decode_steps).items():
                report.graph_diffs[name] = max(report.graph_diffs.get(name, 0.0), value)
        got = ort_greedy(ort_model, ref.prompt, steps)
        greedy.append(got)
        same_prompts += ref.greedy == got
        same_tokens += _agreement(ref.greedy, got)
        total_tokens += len(ref.greedy)
        for ref_logits, got_logits in zip(ref.logits, ort_choice_logits(ort_model, ref.prompt, ref.answer,
                                                                        ref.at, ref.steps), strict=True):
            report.choices.add(ref_logits, got_logits)
    if not keep_model:  # one copy of the bundle at a time: the device's Runtime loads its own
        ort_model = None
        gc.collect()
    device = _device_decoder(bundle_dir, threads)
    if device is None and ort_model is None:  # no edge.inference.runtime: decide with the graphs here
        ort_model = OrtBundle(bundle, threads=threads)
    same_grammar = 0
    for i, ref in enumerate(refs):  # the decisions, by the device's own path
        t_prompt = time.perf_counter()
        if device is not None:  # edge.inference.runtime from the BGR frame
            decision = device.decide(ref.image[:, :, ::-1].copy(), ref.instruction)
            got_g = (tuple(decision.bbox_model), decision.model_action)
        else:
            got_g = parse_or_none(grammar, ort_greedy(ort_model, ref.prompt, GRAMMAR_MAX_TOKENS, grammar))
        same_grammar += ref.decision == got_g
        clear = decided_clearly(grammar, ref.answer, ref.decision, ref.at, ref.steps, ref.logits,
                                report.decisions)
        delta = DecisionDelta.between(ref.decision, got_g, clear=clear)
        report.decisions.deltas.append(delta)
        iou_text = "incomplete" if delta.iou is None else f"IoU {delta.iou:.2f}"
        say(f"[{i + 1}/{n_prompts}] {ref.instruction!r}: greedy tokens "
            f"{'same' if ref.greedy == greedy[i] else 'differ'}, bbox + action "
            f"{'same' if ref.decision == got_g else 'differ'} ({iou_text}"
            f"{', clear' if delta.clear else ''}; {time.perf_counter() - t_prompt:.1f} s)")
    report.greedy_prompt_agreement = same_prompts / n_prompts
    report.greedy_token_agreement = same_tokens / max(total_tokens, 1)
    report.grammar_agreement = same_grammar / n_prompts
    device_path = "edge.inference.runtime.Runtime.decide"
    report.grammar_path = device_path if device is not None else "export.verify.ort_greedy"
    judge(report, max_diff)
    return report


def _device_decoder(bundle_dir, threads: int):
    """The device's Runtime (edge.inference.runtime) on this bundle, or None without it."""
    try:
        from edge.inference.runtime import Runtime
    except ImportError:
        return None
    return Runtime.load(bundle_dir, threads=threads, providers="cpu")  # any target: verify runs on the CPU
