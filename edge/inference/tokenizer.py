"""The bundle's `tokenizer.json`, read with the `tokenizers` library of either API generation.

tokenizers 0.x: `Tokenizer` itself encodes (`encode(...).tokens/.ids`, `get_vocab`, `decode`,
`get_added_tokens_decoder`). tokenizers 1.x split it: `Tokenizer` is an editable description and
`Tokenizer.compile()` returns a `CompiledTokenizer` that encodes; its `Encoding` has `ids` but no
`tokens` (`decode_tokens(ids)` gives the strings) and its added tokens are the `added_tokens` property.
`BundleTokenizer` is the one surface the runtime uses, so the rest of `edge` never sees the difference.
Both generations are tested (tests/edge/inference/test_tokenizer.py, tests/test_device_install.py).
"""

from __future__ import annotations

from pathlib import Path


class BundleTokenizer:
    """Encode and decode the way the runtime needs, over tokenizers 0.x or 1.x.

    Built with `BundleTokenizer.from_file(path)`; ValueError with the path for a file the library
    cannot read (a corrupt bundle)."""

    def __init__(self, backend, generation: int):
        self._backend = backend
        self.generation = generation  # 0 or 1: the tokenizers API in use

    @classmethod
    def from_file(cls, path: str | Path) -> BundleTokenizer:
        from tokenizers import Tokenizer

        try:
            loaded = Tokenizer.from_file(str(path))
        except Exception as exc:  # the library raises its own exception types for a bad JSON
            raise ValueError(f"{path}: the tokenizer file cannot be read ({exc}); "
                             f"rebuild the bundle") from exc
        if hasattr(loaded, "compile"):  # tokenizers >= 1.0
            return cls(loaded.compile(), 1)
        return cls(loaded, 0)

    def vocabulary(self) -> dict[str, int]:
        """Token string -> id, added (special) tokens included."""
        return dict(self._backend.get_vocab(with_added_tokens=True))

    def special_tokens(self) -> list[str]:
        """The added tokens marked special, sorted."""
        added = (self._backend.added_tokens if self.generation >= 1
                 else self._backend.get_added_tokens_decoder())
        return sorted({t.content for t in added.values() if t.special})

    def ids(self, text: str) -> list[int]:
        """Token ids of `text`: special-token strings become their ids; nothing is added around it."""
        return list(self._backend.encode(text, add_special_tokens=False).ids)

    def tokens(self, text: str) -> list[str]:
        """The token strings of `text` (as the vocabulary spells them, e.g. 'Ġ(' for byte-level BPE)."""
        encoding = self._backend.encode(text, add_special_tokens=False)
        if self.generation >= 1:
            return list(self._backend.decode_tokens(encoding.ids))
        return list(encoding.tokens)

    def decode(self, ids: list[int]) -> str:
        """The text of `ids`, special tokens kept."""
        return self._backend.decode(list(ids), skip_special_tokens=False)
