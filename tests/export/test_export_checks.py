"""What export checks before any slow work: the output (--force replaces only a bundle, writable),
the checkpoint (local, full, with weights and its tokens), the build-side install, verify's progress."""

from __future__ import annotations

import json
import shutil

import pytest
from click.testing import CliRunner

from edge.inference import bundle as fmt

pytest.importorskip("torch")

from export import cli as export_cli_module
from export import onnx_export
from export.checks import ExportError, bundle_problem, check_output, read_checkpoint_config
from export.cli import main as export_cli


def _build(model, out, *extra):
    return CliRunner().invoke(export_cli, ["build", "--model", str(model), "--out", str(out), "--quantize",
                                           "fp32", "--image-size", "112x112", *extra])


def test_force_refuses_a_directory_that_is_not_a_bundle(tiny_checkpoint, tmp_path):
    out = tmp_path / "d"
    out.mkdir()
    (out / "important.txt").write_text("keep me")
    res = _build(tiny_checkpoint, out, "--force")
    assert res.exit_code == 1 and "Traceback" not in res.output
    assert str(out) in res.output and "only a bundle directory" in res.output
    assert "no manifest.json" in res.output
    assert (out / "important.txt").read_text() == "keep me"


def test_force_refuses_a_bundle_with_a_file_of_the_users_inside(tiny_bundle_fp32, tmp_path):
    out = tmp_path / "b"
    shutil.copytree(tiny_bundle_fp32, out)
    assert bundle_problem(out) is None
    (out / "notes.txt").write_text("mine")
    with pytest.raises(ExportError, match=r"does not list, e.g. 'notes.txt'.*choose another --out"):
        check_output(out, force=True)
    (out / "notes.txt").unlink()
    (out / fmt.MANIFEST).write_text(json.dumps({"hello": 1}))
    with pytest.raises(ExportError, match="not a bundle manifest"):
        check_output(out, force=True)
    plain = tmp_path / "file"
    plain.write_text("x")
    with pytest.raises(ExportError, match="not a directory"):
        check_output(plain, force=True)


def test_force_replaces_a_real_bundle(tiny_checkpoint, tmp_path):
    out = tmp_path / "b"
    assert _build(tiny_checkpoint, out).exit_code == 0
    res = _build(tiny_checkpoint, out, "--force")
    assert res.exit_code == 0, res.output
    fmt.Bundle.load(out)


@pytest.fixture
def no_load(monkeypatch):
    """Loading the weights fails the test: every check here must come before it."""
    def boom(*_a, **_k):
        raise AssertionError("loaded the checkpoint before the cheap checks")
    monkeypatch.setattr(onnx_export, "load_checkpoint", boom)


def test_a_hub_id_says_to_download_a_local_directory(no_load, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    res = _build("Qwen/Qwen2.5-VL-3B-Instruct", tmp_path / "b")
    assert res.exit_code == 1 and "must be a local directory" in res.output
    assert "huggingface-cli download Qwen/Qwen2.5-VL-3B-Instruct --local-dir" in res.output


def test_an_adapter_directory_says_to_merge_it(no_load, tmp_path):
    (tmp_path / "adapter_config.json").write_text(json.dumps({"base_model_name_or_path": "Qwen/x"}))
    (tmp_path / "adapter_model.safetensors").write_bytes(b"")
    with pytest.raises(ExportError, match=r"LoRA/PEFT adapter.*merge_and_unload"):
        read_checkpoint_config(tmp_path)


def test_a_config_without_weights_is_one_clean_line(no_load, tiny_checkpoint, tmp_path):
    ck = tmp_path / "ck"
    shutil.copytree(tiny_checkpoint, ck)
    (ck / "model.safetensors").unlink()
    res = _build(ck, tmp_path / "b")
    assert res.exit_code == 1 and "no weights" in res.output and "Traceback" not in res.output
    assert len(res.output.strip().splitlines()) == 1


def test_tokens_and_output_are_checked_before_the_weights_load(no_load, tiny_checkpoint, tmp_path):
    ck = tmp_path / "ck"
    shutil.copytree(tiny_checkpoint, ck)
    tok = json.loads((ck / "tokenizer.json").read_text())
    tok["added_tokens"] = [t for t in tok["added_tokens"] if not t["content"].startswith("<|pan")]
    tok["model"]["vocab"] = {k: v for k, v in tok["model"]["vocab"].items() if not k.startswith("<|pan")}
    (ck / "tokenizer.json").write_text(json.dumps(tok))
    res = _build(ck, tmp_path / "b")
    assert res.exit_code == 1 and "action tokens" in res.output and "--actions" in res.output
    (ck / "tokenizer.json").unlink()
    res = _build(ck, tmp_path / "b")
    assert res.exit_code == 1 and "no tokenizer.json" in res.output
    res = _build(tiny_checkpoint, "/proc/b")
    assert res.exit_code == 1 and "cannot create the bundle under /proc" in res.output
    assert "choose another --out" in res.output


def test_without_the_export_extra_one_line_and_exit_2(monkeypatch, tmp_path):
    monkeypatch.setattr(export_cli_module, "BUILD_SIDE", ("torch_is_not_installed_here",))
    for args in (["tiny", "--out", str(tmp_path / "t")],
                 ["build", "--model", str(tmp_path), "--out", str(tmp_path / "b")],
                 ["verify", "--model", str(tmp_path), "--bundle", str(tmp_path)]):
        res = CliRunner().invoke(export_cli, args)
        assert res.exit_code == 2, res.output
        assert "Traceback" not in res.output and len(res.output.strip().splitlines()) == 1
        assert "torch_is_not_installed_here" in res.output
        assert "pip install 'eyevla-edge[export]'" in res.output
        assert "torch==2.13.0" in res.output
    assert not (tmp_path / "t").exists()


def test_verify_shows_progress_per_prompt_and_explains_a_failure(tiny_checkpoint, tiny_bundle_int8):
    res = CliRunner().invoke(export_cli, ["verify", "--model", str(tiny_checkpoint), "--bundle",
                                          str(tiny_bundle_int8), "-n", "2", "--steps", "4",
                                          "--min-clear-agreement", "1.01"])  # a bound no bundle meets
    assert res.exit_code == 1
    assert "[1/2] " in res.output and "[2/2] " in res.output and "bbox + action" in res.output
    assert "FAIL: clear-margin top-1 agreement 100.0% < 101%" in res.output
    assert "what it means: fidelity" in res.output and "--weights nbits8" in res.output
