"""Fixtures shared by the training tests: the tiny tokenizer's sample encoder and the default curriculum."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="module")
def encoder():
    """Samples at the reference model's 224x168 input, with the tiny checkpoint's tokenizer."""
    pytest.importorskip("torch")
    from export.tiny import build_tokenizer
    from export.train.data import SampleEncoder

    return SampleEncoder(build_tokenizer(), (224, 168))


@pytest.fixture(scope="module")
def curriculum():
    from export.train.data import Curriculum, default_settings

    return Curriculum(default_settings())
