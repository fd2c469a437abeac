"""The bundle's tokenizer through edge.inference.tokenizer (this venv's tokenizers; the device-install
test runs the same calls on the newest tokenizers the range allows, 1.x)."""

from __future__ import annotations

import pytest

from edge.inference.reference import reference_bundle_dir
from edge.inference.tokenizer import BundleTokenizer


def test_encode_decode_and_vocabulary_agree():
    tok = BundleTokenizer.from_file(reference_bundle_dir() / "tokenizer.json")
    vocab = tok.vocabulary()
    text = "<|box_start|>(12,34),(56,78)<|box_end|>"
    ids = tok.ids(text)
    assert ids[0] == vocab["<|box_start|>"] and ids[-1] == vocab["<|box_end|>"]
    assert [vocab[t] for t in tok.tokens(text)] == ids
    assert tok.decode(ids) == text
    assert "<|box_start|>" in tok.special_tokens() and "1" not in tok.special_tokens()
    assert tok.generation in (0, 1)


def test_a_corrupt_tokenizer_file_is_a_clear_error(tmp_path):
    bad = tmp_path / "tokenizer.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="tokenizer file cannot be read"):
        BundleTokenizer.from_file(bad)
