"""Bundle file modes: every file 0644 in a 0755 directory, and Bundle.load refusing what the service
user could not read (issue 13: onnx writes external data 0600)."""

from __future__ import annotations

import os
import shutil
import stat

import pytest

from edge.inference import bundle as fmt


def _mode(path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_built_bundle_is_0644_files_in_a_0755_directory(tiny_bundle_int8):
    assert _mode(tiny_bundle_int8) == 0o755
    for path in tiny_bundle_int8.iterdir():
        assert _mode(path) == 0o644, path.name


def test_write_manifest_fixes_a_0600_data_file_and_a_0700_directory(tmp_path):
    root = tmp_path / "b"
    root.mkdir(mode=0o700)
    os.chmod(root, 0o700)
    data = root / "decoder.onnx.data"
    data.write_bytes(b"\0" * 8)
    os.chmod(data, 0o600)  # as onnx's external-data save leaves it
    fmt.write_manifest(root, {"quantization": {"mode": "fp32"}})
    assert _mode(root) == 0o755
    assert _mode(data) == 0o644 and _mode(root / fmt.MANIFEST) == 0o644


@pytest.mark.parametrize("name", ["decoder.onnx", "manifest.json"])
def test_load_refuses_a_file_others_cannot_read_naming_it_and_the_fix(tiny_bundle_fp32, tmp_path, name):
    path = tmp_path / "bundle"
    shutil.copytree(tiny_bundle_fp32, path)
    fmt.Bundle.load(path)
    os.chmod(path / name, 0o600)
    with pytest.raises(fmt.BundleError, match=rf"{name}: mode 0600 keeps other users .* chmod -R a\+rX"):
        fmt.Bundle.load(path, verify_hashes=False)
    os.chmod(path / name, 0o644)
    fmt.Bundle.load(path)


def test_load_refuses_a_directory_others_cannot_enter(tiny_bundle_fp32, tmp_path):
    path = tmp_path / "bundle"
    shutil.copytree(tiny_bundle_fp32, path)
    os.chmod(path, 0o700)
    with pytest.raises(fmt.BundleError, match=r"directory mode 0700 keeps other users .* chmod -R a\+rX"):
        fmt.Bundle.load(path)
