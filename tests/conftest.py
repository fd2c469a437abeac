"""Session fixtures shared by the whole suite: one tiny checkpoint and its two bundles, built once.

- `tiny_checkpoint`: a checkpoint directory as `eyevla-export tiny` writes it (seed 0).
- `tiny_bundle_fp32`, `tiny_bundle_int8`: bundle directories exported from it for a 224x168 model
  input (grid 1x12x16, 48 image tokens). Treat all three as read-only: copy them before you corrupt
  or edit anything.

torch and transformers are imported only when one of these fixtures is first used, so tests that do
not need them do not pay for them. Building all three takes a few seconds.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import settings

# Under CI the property tests draw the same examples every run, so a green main stays green; locally
# they keep exploring (and store what they find in .hypothesis/).
settings.register_profile("ci", derandomize=True, print_blob=True)
settings.load_profile("ci" if os.environ.get("CI") else "default")

TINY_IMAGE_SIZE = (224, 168)  # width, height in pixels of the fixture bundles' model input


@pytest.fixture(autouse=True)
def _state_directory(tmp_path_factory, monkeypatch):
    """The GRBL bridge's homing record and motion journal (and anything else kept in $STATE_DIRECTORY)
    go to a directory of each test's own, never to the user's ~/.local/share; subprocesses inherit it.
    (Ptys are reused between tests: a shared record could speak for another test's board.)"""
    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path_factory.mktemp("state")))


@pytest.fixture(scope="session")
def _tiny_loaded(tmp_path_factory):
    import torch

    from export.onnx_export import load_checkpoint
    from export.tiny import make_checkpoint

    torch.set_num_threads(1)
    path = make_checkpoint(tmp_path_factory.mktemp("tiny") / "checkpoint", size="tiny", seed=0)
    return load_checkpoint(path)


@pytest.fixture(scope="session")
def tiny_checkpoint(_tiny_loaded) -> Path:
    """A tiny random EyeVLA-shaped Qwen2.5-VL checkpoint directory (read-only)."""
    return _tiny_loaded.path


def _bundle(factory, loaded, quantize: str) -> Path:
    from export.onnx_export import build_bundle

    out = factory.mktemp(f"bundle-{quantize}") / "bundle"
    return build_bundle(loaded.path, out, quantize=quantize, image_size=TINY_IMAGE_SIZE, checkpoint=loaded)


@pytest.fixture(scope="session")
def tiny_bundle_fp32(tmp_path_factory, _tiny_loaded) -> Path:
    """The tiny checkpoint exported as an fp32 bundle (read-only)."""
    return _bundle(tmp_path_factory, _tiny_loaded, "fp32")


@pytest.fixture(scope="session")
def tiny_bundle_int8(tmp_path_factory, _tiny_loaded) -> Path:
    """The tiny checkpoint exported as an int8 bundle (read-only)."""
    return _bundle(tmp_path_factory, _tiny_loaded, "int8")
