"""The grammar over real tokenizers: a byte-level BPE vocabulary like Qwen's (single digits, merged
punctuation tokens that must never be used), and wrapped as a transformers logits processor driving
`generate()` of a tiny random model."""

from __future__ import annotations

import re

import numpy as np
import pytest

from edge.actions import DEFAULT_VOCABULARY, decode
from edge.inference.grammar import ActionLimits, OutputGrammar, corner_separator_tokens

QWEN_SPECIALS = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|object_ref_start|>", "<|object_ref_end|>",
                 "<|box_start|>", "<|box_end|>", "<|quad_start|>", "<|quad_end|>", "<|vision_start|>",
                 "<|vision_end|>", "<|vision_pad|>", "<|image_pad|>", "<|video_pad|>"]
OUTPUT_RE = re.compile(r"<\|box_start\|>\((\d+),(\d+)\),\((\d+),(\d+)\)<\|box_end\|>"
                       r"(<\|act_start\|>.*<\|act_end\|>)<\|im_end\|>")


@pytest.fixture(scope="module")
def tokenizer():
    """Byte-level BPE with Qwen's single-digit split, trained on box-like text so that it learns
    multi-character punctuation merges such as '),(' (which the grammar must avoid)."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Digits(individual_digits=True),
        pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=True),
    ])
    tok.decoder = decoders.ByteLevel()
    corpus = [f"The cup is at ({i},{2 * i}),({3 * i},{i + 7}) and the pen (left), (right)."
              for i in range(300)]
    trainer = trainers.BpeTrainer(vocab_size=400, show_progress=False, special_tokens=QWEN_SPECIALS,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    tok.train_from_iterator(corpus, trainer=trainer)
    tok.add_special_tokens(DEFAULT_VOCABULARY.all_tokens)
    return tok


def test_grammar_over_a_byte_level_bpe_vocabulary(tokenizer):
    vocab = tokenizer.get_vocab()
    merged = [t for t in vocab if len(t) > 1 and set(t) <= set("(),0123456789")]
    assert merged, "the corpus should have taught the BPE some multi-character punctuation tokens"
    g = OutputGrammar(vocab, DEFAULT_VOCABULARY, 640, 480)
    single = {vocab[t] for t in ["(", ",", ")", *"0123456789"]}
    specials = {vocab[t] for t in ["<|box_start|>", "<|box_end|>", "<|im_end|>",
                                   *DEFAULT_VOCABULARY.all_tokens]}
    assert set(g.all_ids.tolist()) == single | specials
    rng = np.random.default_rng(0)
    for _ in range(300):
        state, ids = g.initial_state(), []
        while not g.is_done(state):
            allowed = g.allowed_ids(state)
            tid = int(allowed[rng.integers(len(allowed))])
            ids.append(tid)
            state = g.advance(state, tid)
        text = tokenizer.decode(ids, skip_special_tokens=False)
        m = OUTPUT_RE.fullmatch(text)
        assert m, text
        parsed = g.parse(ids)
        assert parsed.bbox == tuple(int(m.group(k)) for k in range(1, 5))
        assert "".join(parsed.action_tokens) == m.group(5)
        assert decode(list(parsed.action_tokens)) == parsed.action


def test_outputs_use_the_tokenizers_own_corner_separator(tokenizer):
    """Qwen-like BPE writes "),(" as ONE token: that is what a fine-tuned model emits, so the grammar
    must offer it (and only it); every output then re-encodes to exactly the ids written."""
    vocab = tokenizer.get_vocab()
    separator = corner_separator_tokens(lambda text: tokenizer.encode(text, add_special_tokens=False).tokens)
    assert separator == ("),(",)
    g = OutputGrammar(vocab, DEFAULT_VOCABULARY, 640, 480, corner_separator=separator)
    assert vocab["),("] in g.all_ids
    rng = np.random.default_rng(1)
    for _ in range(300):
        state, ids = g.initial_state(), []
        while not g.is_done(state):
            allowed = g.allowed_ids(state)
            ids.append(int(allowed[rng.integers(len(allowed))]))
            state = g.advance(state, ids[-1])
        text = tokenizer.decode(ids, skip_special_tokens=False)
        assert OUTPUT_RE.fullmatch(text), text
        assert tokenizer.encode(text, add_special_tokens=False).ids == ids, text
        assert g.parse(ids).bbox == tuple(int(v) for v in OUTPUT_RE.fullmatch(text).groups()[:4])
    default = OutputGrammar(vocab, DEFAULT_VOCABULARY, 640, 480)  # one token a character: not canonical
    assert vocab["),("] not in default.all_ids


def test_logits_processor_drives_transformers_generate(tokenizer):
    torch = pytest.importorskip("torch")
    transformers = pytest.importorskip("transformers")
    torch.set_num_threads(1)
    torch.manual_seed(0)
    vocab = tokenizer.get_vocab()
    vocab_size = tokenizer.get_vocab_size()
    config = transformers.Qwen2Config(vocab_size=vocab_size, hidden_size=32, intermediate_size=64,
                                      num_hidden_layers=1, num_attention_heads=2, num_key_value_heads=1,
                                      max_position_embeddings=256, eos_token_id=vocab["<|im_end|>"],
                                      pad_token_id=vocab["<|endoftext|>"])
    model = transformers.Qwen2ForCausalLM(config).eval()
    limits = ActionLimits(pan=(-5, 5), tilt=(0.5, 3), zoom=(0, 120))
    g = OutputGrammar(vocab, DEFAULT_VOCABULARY, 224, 168, limits=limits)

    class GrammarLogitsProcessor(transformers.LogitsProcessor):
        def __init__(self, prompt_len: int):
            self.prompt_len = prompt_len
            self.fn = g.logits_mask_fn(vocab_size)

        def __call__(self, input_ids, scores):
            allowed = torch.from_numpy(self.fn(input_ids[0, self.prompt_len:].tolist()))
            return scores.masked_fill(~allowed, -float("inf"))

    prompt = torch.tensor([tokenizer.encode("<|im_start|>user\nWhere is the cup?<|im_end|>").ids])
    for seed, sample in ((0, False), (1, True), (2, True)):
        torch.manual_seed(seed)
        out = model.generate(prompt, attention_mask=torch.ones_like(prompt), max_new_tokens=80,
                             do_sample=sample, top_k=0, temperature=1.0,
                             logits_processor=[GrammarLogitsProcessor(prompt.shape[1])])
        new = out[0, prompt.shape[1]:].tolist()
        assert new[-1] == vocab["<|im_end|>"]  # stopped at the end of turn, well before the cap
        parsed = g.parse(new)
        assert limits.contains(parsed.action) and parsed.action.tilt_deg >= 0.5
        assert OUTPUT_RE.fullmatch(tokenizer.decode(new, skip_special_tokens=False))
