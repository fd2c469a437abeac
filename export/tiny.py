"""Offline stand-in checkpoints: a random-weight Qwen2.5-VL with the EyeVLA action tokens added.

`make_checkpoint(out_dir, size="tiny")` writes a Hugging Face checkpoint directory that loads with
`Qwen2_5_VLForConditionalGeneration.from_pretrained` and `AutoTokenizer.from_pretrained`, exactly as a
real fine-tuned EyeVLA checkpoint does: config, seeded random weights (safetensors), a byte-level BPE
tokenizer trained here on a small built-in corpus with Qwen's special tokens, the 43 action tokens of
`edge.actions.DEFAULT_VOCABULARY` added as special tokens and the embeddings resized, and a
`preprocessor_config.json` with Qwen's image settings. Nothing is downloaded.

Sizes:
  tiny   < 1M parameters, 2 decoder layers, 2 vision blocks (block 1 full attention): for tests.
  small  the text part of Qwen2.5-0.5B (hidden 896, 24 layers, 14 heads, 2 KV heads, intermediate
         4864) with the real vocabulary size 151,936 + 43 rows; a small vision tower: for benchmarks.
"""

from __future__ import annotations

import json
from pathlib import Path

from edge.actions import DEFAULT_VOCABULARY, ActionVocabulary
from edge.inference.preprocess import CLIP_MEAN, CLIP_STD, ImageSettings

# Qwen2.5-VL's special tokens, in Qwen's id order (they follow the BPE vocabulary there too).
QWEN_SPECIAL_TOKENS: tuple[str, ...] = (
    "<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|object_ref_start|>", "<|object_ref_end|>",
    "<|box_start|>", "<|box_end|>", "<|quad_start|>", "<|quad_end|>", "<|vision_start|>",
    "<|vision_end|>", "<|vision_pad|>", "<|image_pad|>", "<|video_pad|>",
)
# The image settings of Qwen2.5-VL's preprocessor_config.json (OpenAI CLIP mean/std), as in
# edge.inference.preprocess.
QWEN_IMAGE_MEAN, QWEN_IMAGE_STD = CLIP_MEAN, CLIP_STD
QWEN_MIN_PIXELS = ImageSettings.min_pixels
QWEN_MAX_PIXELS = ImageSettings.max_pixels
QWEN_CHAT_TEMPLATE = (
    "{% for message in messages %}{% if loop.first and message['role'] != 'system' %}"
    "<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n{% endif %}"
    "<|im_start|>{{ message['role'] }}\n{% if message['content'] is string %}{{ message['content'] }}"
    "{% else %}{% for content in message['content'] %}{% if content['type'] == 'image' %}"
    "<|vision_start|><|image_pad|><|vision_end|>{% elif content['type'] == 'text' %}{{ content['text'] }}"
    "{% endif %}{% endfor %}{% endif %}<|im_end|>\n{% endfor %}"
    "{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)

SIZES = ("tiny", "small")
REAL_BASE_VOCAB = 151_936  # Qwen2.5's embedding rows (padded beyond its 151,665 tokens)

_CORPUS_TEXT = (
    "what is the brand of the pen look at zoom into read the label on bottle cup book phone laptop "
    "keyboard mouse screen clock plant chair table door window sign logo text number price tag red "
    "green blue yellow black white small large left right top bottom centre center near far behind "
    "front object target camera please find show me where which colour color name title author "
    "a an of in on to and or is are this that these those with for from by it its"
)
_CORPUS_WORDS = tuple(_CORPUS_TEXT.split())


def _corpus() -> list[str]:
    """A small deterministic English-ish corpus: enough merges to make words multi-byte tokens."""
    words = _CORPUS_WORDS
    lines = []
    for i in range(len(words)):
        lines.append(" ".join(words[(i * k) % len(words)] for k in range(1, 12)))
        lines.append(f"The {words[i]} is at {i * 7 % 640}, {i * 13 % 480}.")
    return lines * 4


def build_tokenizer(vocabulary: ActionVocabulary = DEFAULT_VOCABULARY, bpe_vocab_size: int = 600):
    """A `PreTrainedTokenizerFast`: byte-level BPE, single digits, Qwen's special tokens, then the
    action tokens as added special tokens (ids right after Qwen's, as in a fine-tuned checkpoint).

    Punctuation is isolated before BPE so `(`, `,` and `)` are always their own tokens, and every digit
    is a token of its own (as in Qwen's tokenizer), which the bbox grammar relies on.
    """
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Digits(individual_digits=True),
        pre_tokenizers.Punctuation(behavior="isolated"),
        pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=True),
    ])
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=bpe_vocab_size, show_progress=False,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
                                  special_tokens=list(QWEN_SPECIAL_TOKENS))
    tok.train_from_iterator(_corpus(), trainer=trainer)
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, eos_token="<|im_end|>", pad_token="<|endoftext|>",
                                   unk_token=None, model_max_length=32768)
    fast.chat_template = QWEN_CHAT_TEMPLATE
    fast.add_tokens(vocabulary.all_tokens, special_tokens=True)
    for text in ("0", "1", "9", "(", ",", ")"):
        ids = fast.encode(text, add_special_tokens=False)
        if len(ids) != 1:  # a tokenizer the grammar cannot drive: fail here, not in a test far away
            raise RuntimeError(f"tiny tokenizer splits {text!r} into {ids}")
    return fast


def _config(size: str, tokenizer):
    from transformers import Qwen2_5_VLConfig

    ids = {t: tokenizer.convert_tokens_to_ids(t) for t in QWEN_SPECIAL_TOKENS}
    if size == "tiny":
        text = dict(hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4,
                    num_key_value_heads=2, vocab_size=len(tokenizer) - len(DEFAULT_VOCABULARY),
                    rope_parameters={"rope_type": "default", "rope_theta": 1e6, "mrope_section": [2, 3, 3]})
        vision = dict(depth=2, hidden_size=32, intermediate_size=64, num_heads=2, fullatt_block_indexes=[1])
    elif size == "small":
        text = dict(hidden_size=896, intermediate_size=4864, num_hidden_layers=24, num_attention_heads=14,
                    num_key_value_heads=2, vocab_size=REAL_BASE_VOCAB,
                    rope_parameters={"rope_type": "default", "rope_theta": 1e6,
                                     "mrope_section": [8, 12, 12]})
        vision = dict(depth=4, hidden_size=256, intermediate_size=512, num_heads=4, fullatt_block_indexes=[3])
    else:
        raise ValueError(f"unknown checkpoint size {size!r}; expected one of {SIZES}")
    text.update(max_position_embeddings=32768, rms_norm_eps=1e-6, bos_token_id=ids["<|endoftext|>"],
                eos_token_id=ids["<|im_end|>"], pad_token_id=ids["<|endoftext|>"])
    vision.update(patch_size=14, spatial_merge_size=2, temporal_patch_size=2, window_size=112,
                  out_hidden_size=text["hidden_size"], in_channels=3, tokens_per_second=2)
    return Qwen2_5_VLConfig(text_config=text, vision_config=vision, tie_word_embeddings=False,
                            image_token_id=ids["<|image_pad|>"], video_token_id=ids["<|video_pad|>"],
                            vision_start_token_id=ids["<|vision_start|>"],
                            vision_end_token_id=ids["<|vision_end|>"])


def new_checkpoint_dir(out_dir: str | Path) -> Path:
    """Create `out_dir` for a checkpoint; refuse one that holds anything already."""
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out} exists and is not empty; choose a new directory")
    out.mkdir(parents=True, exist_ok=True)
    return out


def make_checkpoint(out_dir: str | Path, size: str = "tiny", seed: int = 0) -> Path:
    """Write a random-weight EyeVLA-shaped Qwen2.5-VL checkpoint to `out_dir` (created; must be empty).

    The weights depend only on `seed` and `size`. Returns the directory.
    """
    import torch
    from transformers import Qwen2_5_VLForConditionalGeneration

    if size not in SIZES:
        raise ValueError(f"unknown checkpoint size {size!r}; expected one of {SIZES}")
    out = new_checkpoint_dir(out_dir)

    tokenizer = build_tokenizer()
    config = _config(size, tokenizer)
    torch.manual_seed(seed)
    model = Qwen2_5_VLForConditionalGeneration(config).eval()
    # As a fine-tune does: grow the embedding and lm_head for the 43 new tokens (random new rows).
    rows = config.text_config.vocab_size + len(DEFAULT_VOCABULARY)
    model.resize_token_embeddings(rows, mean_resizing=False)
    model.generation_config.do_sample = False
    model.save_pretrained(out)
    tokenizer.save_pretrained(out)
    preprocessor = {
        "image_processor_type": "Qwen2VLImageProcessor", "do_resize": True, "do_rescale": True,
        "rescale_factor": 1 / 255, "do_normalize": True, "do_convert_rgb": True,
        "image_mean": list(QWEN_IMAGE_MEAN), "image_std": list(QWEN_IMAGE_STD),
        "min_pixels": QWEN_MIN_PIXELS, "max_pixels": QWEN_MAX_PIXELS,
        "patch_size": 14, "merge_size": 2, "temporal_patch_size": 2,
    }
    (out / "preprocessor_config.json").write_text(json.dumps(preprocessor, indent=2) + "\n", encoding="utf-8")
    return out
