"""`eyevla-edge doctor`: a healthy install reads ok, and each broken part fails with its fix."""

from __future__ import annotations

import importlib.metadata
import json
import os
import shutil
import stat

import pytest
from click.testing import CliRunner

from edge.cli import doctor_checks as checks
from edge.cli.main import main


def _doctor(*args: str):
    return CliRunner().invoke(main, ["doctor", *args])


def _by_name(output: str) -> dict[str, dict]:
    return {c["name"]: c for c in json.loads(output)["checks"]}


def test_a_healthy_install_passes(tmp_path):
    config = tmp_path / "edge.toml"
    config.write_text('port = "sim://?fast=1"\ncamera = "sim:generate?seed=1"\nbundle = "reference"\n')
    done = _doctor("--config", str(config), "--json")
    assert done.exit_code == 0, done.output
    found = _by_name(done.output)
    for name in ("python", "numpy", "onnxruntime", "tokenizers", "providers", "cpu", "config", "bundle",
                 "camera", "port"):
        assert found[name]["level"] != "fail", found[name]
    assert found["bundle"]["level"] == "ok" and "every sha256 matches" in found["bundle"]["detail"]
    assert "640x480" in found["camera"]["detail"] and "onnxruntime" in found["providers"]["detail"]
    text = _doctor("--config", str(config))
    assert text.exit_code == 0 and text.output.strip().splitlines()[-1].endswith("warnings"), text.output


def test_a_broken_bundle_fails_and_names_the_file(tiny_bundle_int8, tmp_path):
    broken = tmp_path / "bundle"
    shutil.copytree(tiny_bundle_int8, broken)
    data = bytearray((broken / "decoder.onnx").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (broken / "decoder.onnx").write_bytes(data)
    done = _doctor("--bundle", str(broken), "--port", "sim://", "--camera", "sim:generate?seed=1")
    assert done.exit_code == 1
    assert "fail  bundle" in done.output and "decoder.onnx" in done.output and "fix:" in done.output
    # --quick (ExecStartPre) hashes nothing, the daemon does: a flipped byte passes, a missing file not
    assert _doctor("--bundle", str(broken), "--quick").exit_code == 0
    (broken / "embed.onnx").unlink()
    missing = _doctor("--bundle", str(broken), "--quick")
    assert missing.exit_code == 1 and "embed.onnx" in missing.output


def test_a_port_the_user_may_not_open_fails_with_the_group_to_join(tmp_path):
    node = tmp_path / "ttyUSB9"
    node.write_bytes(b"")
    os.chmod(node, stat.S_IRUSR | stat.S_IWUSR | stat.S_IRGRP | stat.S_IWGRP)  # 0660, like a tty node
    st = os.stat(node)
    assert not checks.may_open(st, uid=st.st_uid + 12345, gids={st.st_gid + 12345})
    assert checks.may_open(st, uid=st.st_uid + 12345, gids={st.st_gid})  # in the node's group
    assert checks.may_open(st, uid=0, gids=set())
    nobody = "nobody"
    try:
        checks.user_ids(nobody)
    except KeyError:
        pytest.skip("this machine has no user 'nobody'")
    done = _doctor("--port", str(node), "--user", nobody, "--bundle", "reference", "--camera",
                   "sim:generate?seed=1")
    assert done.exit_code == 1, done.output
    line = next(x for x in done.output.splitlines() if x.startswith("fail  port"))
    assert "user nobody may not open it" in line and "usermod -aG" in done.output
    os.chmod(node, stat.S_IRUSR | stat.S_IWUSR)  # 0600: no group would help, a udev rule would
    done = _doctor("--port", str(node), "--user", nobody, "--json")
    port = _by_name(done.output)["port"]
    assert port["level"] == "fail" and "its group may not either" in port["detail"], port
    assert "udev" in port["fix"] and "usermod" not in port["fix"]
    absent = _doctor("--port", str(tmp_path / "ttyUSB8"), "--json")
    assert _by_name(absent.output)["port"]["level"] == "fail" and absent.exit_code == 1


def test_a_bad_config_and_an_unopenable_camera_fail(tmp_path):
    config = tmp_path / "edge.toml"
    config.write_text('bundel = "x"\n')
    done = _doctor("--config", str(config), "--quick", "--json")
    assert done.exit_code == 1 and "unknown key 'bundel'" in _by_name(done.output)["config"]["detail"]
    camera = _doctor("--camera", str(tmp_path / "nothing.png"), "--port", "sim://", "--json")
    assert camera.exit_code == 1 and _by_name(camera.output)["camera"]["level"] == "fail"


def test_versions_are_judged_against_the_lock_and_the_ranges(tmp_path):
    lock = tmp_path / "device.txt"
    lock.write_text("numpy==0.0.1 ; python_full_version >= '3.10'\n"
                    "click==1.0 ; python_full_version < '3.10'\n")
    found = {c.name: c for c in checks.check_dependencies(lock)}
    assert found["numpy"].level == "warn" and "the tested lock has 0.0.1" in found["numpy"].detail
    assert found["click"].level == "ok"  # its pin is for another Python
    assert checks._in_range("1.0.0", ">=0.15,<2") and not checks._in_range("2.0.0", ">=0.15,<2")
    assert checks.read_lock(lock) == {"numpy": "0.0.1"}


def test_a_vendor_build_in_place_of_the_stock_wheel_is_not_a_failure(monkeypatch):
    """A Jetson swaps onnxruntime for NVIDIA's onnxruntime-gpu wheel and may use the system OpenCV:
    the unit's ExecStartPre runs these checks, so either being called "not installed" stops the service."""
    real = importlib.metadata.version
    vendor = {"onnxruntime-gpu": "1.19.0"}

    def version(dist):
        if dist in vendor:
            return vendor[dist]
        if dist.startswith(("onnxruntime", "opencv")):
            raise importlib.metadata.PackageNotFoundError(dist)
        return real(dist)

    monkeypatch.setattr(importlib.metadata, "version", version)
    found = {c.name: c for c in checks.check_dependencies(None)}
    assert found["onnxruntime"].level == "ok", found["onnxruntime"]
    assert "as onnxruntime-gpu" in found["onnxruntime"].detail
    assert found["opencv-python-headless"].level == "ok"  # cv2 imports: the system package
    assert "cv2 (system package)" in found["opencv-python-headless"].detail
    vendor["onnxruntime-gpu"] = "1.2.0"  # below the tested range: said, but the service still starts
    found = {c.name: c for c in checks.check_dependencies(None)}
    assert found["onnxruntime"].level == "warn" and "outside the tested range" in found["onnxruntime"].detail
    del vendor["onnxruntime-gpu"]
    found = {c.name: c for c in checks.check_dependencies(None)}
    assert found["onnxruntime"].level == "fail" and found["onnxruntime"].detail == "not installed"


def test_a_config_that_does_not_parse_leaves_its_bundle_camera_and_port_unchecked(tmp_path):
    config = tmp_path / "edge.toml"
    config.write_text('bundle = "/srv/mine"\nport = [\n')  # not TOML
    done = _doctor("--config", str(config), "--json")
    found = _by_name(done.output)
    assert done.exit_code == 1 and found["config"]["level"] == "fail"
    for what, option in (("bundle", "--bundle"), ("camera", "--camera"), ("port", "--port")):
        assert found[what]["level"] == "warn", found[what]  # not the shipped bundle's verdict
        assert f"{config} did not parse" in found[what]["detail"] and option in found[what]["fix"]
    named = _by_name(_doctor("--config", str(config), "--bundle", "reference", "--quick", "--json").output)
    assert named["bundle"]["level"] == "ok"  # what the command line names is still checked


def test_the_mock_serving_its_own_pty_is_not_a_program_to_close(tmp_path):
    import subprocess
    import sys
    import time

    link = tmp_path / "ttyMOCK"
    mock = subprocess.Popen([sys.executable, "-m", "edge.cli", "mock", "--link", str(link), "--fast"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 30
        while not link.exists():
            assert mock.poll() is None and time.monotonic() < deadline, mock.stdout.read()
            time.sleep(0.05)
        port = _by_name(_doctor("--port", str(link), "--camera", "sim:generate?seed=1", "--json").output)
    finally:
        mock.terminate()
        mock.wait(timeout=30)
    assert port["port"]["level"] == "ok", port["port"]
    assert "mock firmware's pty" in port["port"]["detail"] and "close" not in port["port"].get("fix", "")
