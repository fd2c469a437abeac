"""edge.inference.bundle: the bundle format, its verified loader, lm_head access and the settings records."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from edge.inference import bundle as fmt


def _copy(src, tmp_path):
    dst = tmp_path / "bundle"
    shutil.copytree(src, dst)
    return dst


def test_fixture_bundles_load_with_typed_settings(tiny_bundle_fp32, tiny_bundle_int8):
    b32, b8 = fmt.Bundle.load(tiny_bundle_fp32), fmt.Bundle.load(tiny_bundle_int8)
    assert (b32.quantization, b8.quantization) == ("fp32", "int8")
    assert (b32.preprocess.width, b32.preprocess.height) == (224, 168)
    assert b32.preprocess.grid_thw == (1, 12, 16)
    assert b32.preprocess.n_image_tokens == 48
    assert b32.text.num_layers == 2 and b32.text.vocab_size == b32.lm_head().vocab_size
    assert b32.prompt.token_ids["image_pad"] != b32.prompt.token_ids["box_start"]
    assert len(b32.vocabulary()) == 43
    assert set(b32.manifest["files"]) >= {"vision.onnx", "embed.onnx", "decoder.onnx", "lm_head.npy",
                                           "tokenizer.json", "actions.json", "preprocess.json", "prompt.json"}
    assert {"lm_head.int8.npy", "lm_head.scale.npy"} <= set(b8.manifest["files"])
    assert "lm_head.npy" not in b8.manifest["files"]


def test_every_file_is_hashed(tiny_bundle_int8):
    manifest = json.loads((tiny_bundle_int8 / "manifest.json").read_text())
    on_disk = {p.name for p in tiny_bundle_int8.iterdir()} - {"manifest.json"}
    assert set(manifest["files"]) == on_disk
    for name, digest in manifest["files"].items():
        assert fmt.sha256_file(tiny_bundle_int8 / name) == digest


@pytest.mark.parametrize("name", ["decoder.onnx", "lm_head.int8.npy", "actions.json"])
def test_corrupted_file_is_refused_naming_it(tiny_bundle_int8, tmp_path, name):
    path = _copy(tiny_bundle_int8, tmp_path)
    data = bytearray((path / name).read_bytes())
    data[len(data) // 2] ^= 0xFF
    (path / name).write_bytes(bytes(data))
    with pytest.raises(fmt.BundleError, match=rf"{name}: sha256 does not match"):
        fmt.Bundle.load(path)
    fmt.Bundle.load(path, verify_hashes=False)  # the escape hatch still opens it


def test_unlisted_external_weights_are_refused(tiny_bundle_fp32, tmp_path):
    path = _copy(tiny_bundle_fp32, tmp_path)
    (path / "decoder.onnx.data").write_bytes(b"\0" * 16)  # onnxruntime would read it, unhashed
    with pytest.raises(fmt.BundleError, match=r"decoder.onnx.data: not listed in manifest.json"):
        fmt.Bundle.load(path)
    (path / "decoder.onnx.data").unlink()
    (path / "notes.txt").write_text("a file no graph reads is left alone")
    fmt.Bundle.load(path)


def test_unreadable_file_is_refused_naming_it(tiny_bundle_fp32, monkeypatch):
    real = fmt.sha256_file

    def sha(path, *args):
        if str(path).endswith("decoder.onnx"):  # (chmod 000 does not stop root, who runs CI here)
            raise PermissionError(13, "Permission denied", str(path))
        return real(path, *args)

    monkeypatch.setattr(fmt, "sha256_file", sha)
    with pytest.raises(fmt.BundleError, match=r"decoder.onnx: cannot be read \(Permission denied\)"):
        fmt.Bundle.load(tiny_bundle_fp32)


def test_missing_file_is_refused_naming_it(tiny_bundle_fp32, tmp_path):
    path = _copy(tiny_bundle_fp32, tmp_path)
    (path / "embed.onnx").unlink()
    with pytest.raises(fmt.BundleError, match=r"embed.onnx: missing from the bundle"):
        fmt.Bundle.load(path)


def test_wrong_format_version_is_refused(tiny_bundle_fp32, tmp_path):
    path = _copy(tiny_bundle_fp32, tmp_path)
    manifest = json.loads((path / "manifest.json").read_text())
    manifest["format"] = 2
    (path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(fmt.BundleError, match=r"format 2 is not supported.*reads format 1"):
        fmt.Bundle.load(path)


def test_manifest_without_a_required_file_or_with_a_path_is_refused(tiny_bundle_fp32, tmp_path):
    path = _copy(tiny_bundle_fp32, tmp_path)
    manifest = json.loads((path / "manifest.json").read_text())
    del manifest["files"]["lm_head.npy"]
    (path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(fmt.BundleError, match=r"lists no lm_head.npy"):
        fmt.Bundle.load(path)
    manifest["files"]["lm_head.npy"] = "0" * 64
    manifest["files"]["../escape.txt"] = "0" * 64
    (path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(fmt.BundleError, match=r"not a plain file name"):
        fmt.Bundle.load(path)


def test_not_a_bundle(tmp_path):
    with pytest.raises(fmt.BundleError, match=r"not a bundle directory"):
        fmt.Bundle.load(tmp_path / "nope")
    (tmp_path / "half").mkdir()
    (tmp_path / "half" / "decoder.onnx").write_bytes(b"x")
    with pytest.raises(fmt.BundleError, match=r"manifest.json: missing.*interrupted"):
        fmt.Bundle.load(tmp_path / "half")
    (tmp_path / "half" / "manifest.json").write_text("{not json")
    with pytest.raises(fmt.BundleError, match=r"not valid JSON"):
        fmt.Bundle.load(tmp_path / "half")


def test_lm_head_rows_match_the_full_product():
    rng = np.random.default_rng(0)
    w = rng.normal(size=(50, 8)).astype(np.float32)
    h = rng.normal(size=8).astype(np.float32)
    head = fmt.LmHead(w)
    ids = [3, 7, 49]
    np.testing.assert_allclose(head.logits(h, ids), (w @ h)[ids], rtol=1e-6)
    np.testing.assert_allclose(head.logits(h), w @ h, rtol=1e-6)
    batch = rng.normal(size=(2, 8)).astype(np.float32)
    assert head.logits(batch, ids).shape == (2, 3)
    np.testing.assert_allclose(head.logits(batch, ids), batch @ w[ids].T, rtol=1e-5)


def test_int8_rows_are_symmetric_per_row_and_close():
    rng = np.random.default_rng(1)
    w = rng.normal(size=(40, 16)).astype(np.float32)
    w[5] = 0.0  # an all-zero row must not divide by zero
    q, scale = fmt.quantize_rows_int8(w)
    assert q.dtype == np.int8 and scale.shape == (40,)
    assert np.abs(q).max() <= 127 and np.all(np.abs(q).max(axis=1)[np.arange(40) != 5] == 127)
    assert np.all(np.abs(q * scale[:, None] - w) <= scale[:, None] / 2 + 1e-7)
    q7, scale7 = fmt.quantize_rows_int8(w, chunk_rows=7)  # chunks (one short) give the same rows
    assert np.array_equal(q7, q) and np.array_equal(scale7, scale)
    h = rng.normal(size=16).astype(np.float32)
    exact = w @ h
    approx = fmt.LmHead(q, scale).logits(h, np.arange(40))
    assert np.abs(approx - exact).max() < 0.05 * np.abs(exact).max()
    with pytest.raises(ValueError, match="scale shape"):
        fmt.LmHead(q, scale[:-1])


def test_preprocess_settings_check_the_grid():
    s = fmt.PreprocessSettings(width=448, height=336, image_mean=(0.5,) * 3, image_std=(0.25,) * 3)
    assert s.grid_thw == (1, 24, 32) and s.n_patches == 768 and s.patch_dim == 1176
    assert s.n_image_tokens == 192
    assert fmt.PreprocessSettings.from_dict(json.loads(json.dumps(s.to_dict()))) == s
    with pytest.raises(ValueError, match=r"450x336 must be positive multiples of 28"):
        fmt.PreprocessSettings(width=450, height=336, image_mean=(0.5,) * 3, image_std=(0.25,) * 3)
    with pytest.raises(ValueError, match="std > 0"):
        fmt.PreprocessSettings(width=448, height=336, image_mean=(0.5,) * 3, image_std=(0.0,) * 3)


def test_prompt_settings_render_and_refuse_missing_tokens():
    ids = {name: i for i, name in enumerate(fmt.SPECIAL_TOKEN_NAMES)}
    p = fmt.PromptSettings(tokens=dict(fmt.SPECIAL_TOKEN_NAMES), token_ids=ids)
    text = p.render("Look at the pen.", 3)
    assert text.count("<|image_pad|>") == 3
    assert text.endswith("<|vision_end|>Look at the pen.<|im_end|>\n<|im_start|>assistant\n")
    assert fmt.PromptSettings.from_dict(p.to_dict()) == p
    assert p.to_dict()["im_start"] == "<|im_start|>"  # flat role names for simple readers
    tokens = dict(fmt.SPECIAL_TOKEN_NAMES)
    del tokens["box_end"]
    with pytest.raises(ValueError, match="box_end"):
        fmt.PromptSettings(tokens=tokens, token_ids=ids)


def test_edge_bundle_stays_off_torch():
    code = ("import sys, edge.inference.bundle; "
            "sys.exit('torch' in sys.modules or 'transformers' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
