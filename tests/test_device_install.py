"""The device install as the README writes it: a fresh venv, `pip install <repo>` (no torch), one
decision with `eyevla-edge infer`; `eyevla-export` there says in one line what is missing; then the
README's swap of onnxruntime for a provider wheel (onnxruntime-openvino) and the decision again.

Every test runs on two installs: `lock` (`pip install -c constraints/device.txt`, what we promise) and
`newest` (plain `pip install`, the newest versions pyproject's ranges allow: what a user without the
lock gets). A failure names the versions of that install's runtime dependencies.

Slow (a real pip install from PyPI, about a minute each with a warm pip cache); CI runs it.
"""

from __future__ import annotations

import json
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]


def _run(args: list[str], cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(args, cwd=cwd, capture_output=True, text=True, timeout=timeout)


RUNTIME = ("numpy", "onnxruntime", "opencv-python-headless", "tokenizers", "pyserial", "pymodbus", "click")


def installed(venv: Path) -> str:
    """'name==version' of the runtime dependencies in `venv`, for failure messages."""
    code = ("import importlib.metadata as m\n"
            f"for n in {RUNTIME!r}:\n"
            "    try: print(f'{n}=={m.version(n)}', end=' ')\n"
            "    except m.PackageNotFoundError: print(f'{n} missing', end=' ')\n")
    return _run([str(venv / "bin" / "python"), "-c", code], cwd=venv).stdout.strip()


def _infer(venv: Path, bundle: Path, image: Path, *extra: str) -> dict:
    done = _run([str(venv / "bin" / "eyevla-edge"), "infer", "--bundle", str(bundle), "--image", str(image),
                 "--instruction", "find the cup", "--json", *extra], cwd=image.parent)
    assert done.returncode == 0, f"[{installed(venv)}]\n{done.stdout}{done.stderr}"
    return json.loads(done.stdout)


@pytest.fixture(scope="module", params=["lock", "newest"])
def device_venv(request, tmp_path_factory) -> Path:
    """A venv with `pip install <a copy of the repo>` (the copy keeps build/ out of the working tree),
    with the lock (constraints/device.txt) or without it (the newest versions the ranges allow)."""
    work = tmp_path_factory.mktemp(f"device-{request.param}")
    src = work / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".venv", ".git", "build", "*.egg-info", "tests",
                                                              "__pycache__", "bench", "eyevla-demo"))
    venv = work / "venv"
    assert _run([sys.executable, "-m", "venv", str(venv)], cwd=work).returncode == 0
    pip = [str(venv / "bin" / "python"), "-m", "pip", "install", "-q", "--disable-pip-version-check"]
    lock = ["-c", str(src / "constraints" / "device.txt")] if request.param == "lock" else []
    done = _run([*pip, *lock, str(src)], cwd=work, timeout=500)
    assert done.returncode == 0, done.stdout + done.stderr
    return venv


@pytest.fixture(scope="module")
def image(tmp_path_factory) -> Path:
    import cv2

    path = tmp_path_factory.mktemp("img") / "frame.png"
    rng = np.random.default_rng(0)
    cv2.imwrite(str(path), rng.integers(0, 255, (168, 224, 3), dtype=np.uint8))
    return path


def test_the_device_install_has_no_torch_and_decides(device_venv, tiny_bundle_int8, image):
    py = str(device_venv / "bin" / "python")
    probe = _run([py, "-c", "import importlib.util as u; print([m for m in ('torch', 'transformers', 'onnx') "
                            "if u.find_spec(m)])"], cwd=image.parent)
    assert probe.stdout.strip() == "[]", probe.stdout + probe.stderr
    got = _infer(device_venv, tiny_bundle_int8, image)
    assert len(got["bbox"]) == 4 and set(got["action"]) == {"pan_deg", "tilt_deg", "zoom_units"}
    # the build side on a device install: one line naming what is missing and how to get it, exit 2
    done = _run([str(device_venv / "bin" / "eyevla-export"), "tiny", "--out", str(image.parent / "ck")],
                cwd=image.parent)
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and "torch" in done.stderr
    assert "pip install 'eyevla-edge[export]'" in done.stderr


def test_the_device_install_runs_the_shipped_reference_model(device_venv, image, tmp_path):
    """The reference bundle is package data: `infer` and `demo` run on it with no --bundle."""
    got = _infer(device_venv, Path("reference"), image)
    assert len(got["bbox"]) == 4 and set(got["action"]) == {"pan_deg", "tilt_deg", "zoom_units"}
    done = _run([str(device_venv / "bin" / "eyevla-edge"), "demo", "-n", "1", "--out", str(tmp_path / "d")],
                cwd=tmp_path)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "reference EyeVLA" in done.stdout and (tmp_path / "d" / "look1-before.jpg").is_file()


def test_the_device_install_evaluates_runs_the_daemon_and_passes_doctor(device_venv, tmp_path):
    exe = str(device_venv / "bin" / "eyevla-edge")
    ev = _run([exe, "eval", "--episodes", "2", "--json"], cwd=tmp_path)
    assert ev.returncode == 0 and "Traceback" not in ev.stderr, f"[{installed(device_venv)}]\n{ev.stderr}"
    assert json.loads(ev.stdout)["options"]["episodes"] == 2
    lock = ROOT / "constraints" / "device.txt"
    doc = _run([exe, "doctor", "--port", "sim://?fast=1", "--camera", "sim:generate?seed=1", "--lock",
                str(lock)], cwd=tmp_path)
    assert doc.returncode == 0, f"[{installed(device_venv)}]\n{doc.stdout}{doc.stderr}"
    assert "fail " not in doc.stdout and "ok    tokenizers" in doc.stdout and "ok    bundle:" in doc.stdout
    # the daemon on the mock mount and the virtual camera: ready, one look through the API, SIGTERM
    log = tmp_path / "daemon.log"
    with open(log, "w") as err:
        proc = subprocess.Popen([exe, "run", "--port", "sim://?fast=1", "--camera", "sim:generate?seed=1",
                                 "--bundle", "reference", "--listen", "127.0.0.1:0"],
                                cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=err)
        try:
            address = None
            for _ in range(1200):
                found = re.search(r"event=ready .*listen=(\S+)", log.read_text())
                if found or proc.poll() is not None:
                    address = found and found.group(1).strip("'\"")
                    break
                time.sleep(0.1)
            assert address, f"[{installed(device_venv)}]\n{log.read_text()}"
            look = _run([exe, "look", "Find the clock.", "--api", address, "--json"], cwd=tmp_path)
            assert look.returncode == 0, look.stdout + look.stderr
            assert len(json.loads(look.stdout)["decision"]["bbox"]) == 4
        finally:
            proc.send_signal(signal.SIGTERM)
            code = proc.wait(60)
    assert code == 0 and "Traceback" not in log.read_text(), log.read_text()


@pytest.mark.parametrize("device_venv", ["lock"], indirect=True)  # it changes the venv: one install
def test_the_readme_swap_to_onnxruntime_openvino(device_venv, tiny_bundle_int8, image):
    py = str(device_venv / "bin" / "python")
    before = _infer(device_venv, tiny_bundle_int8, image)
    # the README's steps: the provider wheel replaces the CPU one (both install the `onnxruntime` package)
    for step in (["uninstall", "-y", "onnxruntime"], ["install", "-q", "onnxruntime-openvino"]):
        done = _run([py, "-m", "pip", *step, "--disable-pip-version-check"], cwd=image.parent, timeout=500)
        assert done.returncode == 0, done.stdout + done.stderr
    providers = _run([py, "-c", "import onnxruntime as o; print(','.join(o.get_available_providers()))"],
                     cwd=image.parent)
    assert providers.returncode == 0, providers.stderr
    assert "OpenVINOExecutionProvider" in providers.stdout and "CPUExecutionProvider" in providers.stdout
    after = _infer(device_venv, tiny_bundle_int8, image, "--provider", "CPUExecutionProvider")
    assert after["bbox"] == before["bbox"] and after["action"] == before["action"]  # same CPU kernels
    # OpenVINO's own EP on this CPU (the NUC's case): it must decide; equal answers are not promised
    ov = _infer(device_venv, tiny_bundle_int8, image, "--provider", "OpenVINOExecutionProvider",
                "--provider", "CPUExecutionProvider")
    assert len(ov["bbox"]) == 4 and set(ov["action"]) == {"pan_deg", "tilt_deg", "zoom_units"}
