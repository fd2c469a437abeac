"""Issue 12 §5's polish: the overlay (legend, visible boxes, the geometry's view), `look` in check mode,
the demo's drawn frames, one threads rule, one help style, `mock --bridge modbus`, the CLI mock's
backlash seen by a virtual camera in another process."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from contextlib import contextmanager
from types import SimpleNamespace

import click
import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from edge.actions import Action
from edge.cli.main import main
from edge.geometry import CameraModel
from edge.inference import overlay
from firmware_bridge import open_mount


def _decision(source="model", geometry=None, bbox=(100.0, 80.0, 180.0, 150.0)):
    return SimpleNamespace(bbox=bbox, action=Action(pan_deg=-3.0, zoom_units=60.0), action_source=source,
                           geometry_action=geometry)


def _has(img, bgr, tol=0):
    return np.all(np.abs(img.astype(int) - bgr) <= tol, axis=-1)


# ---------------------------------------------------------------------------------------------- overlay
@pytest.mark.parametrize("size", [(224, 168), (448, 336), (640, 480)])
def test_the_box_is_never_a_1px_line_and_keeps_its_colour(size):
    w, h = size
    frame = np.full((h, w, 3), 128, np.uint8)
    x1, y1, x2, y2 = (round(v * w / 448) for v in (100, 80, 180, 150))
    img = overlay.draw_decision(frame, _decision(bbox=(x1, y1, x2, y2)))
    column = _has(img[:, (x1 + x2) // 2], overlay.BOX_BGR)  # down through the top and bottom edges
    top = column[y1 - 4:y1 + 5]
    assert top.sum() >= 2, top  # at least 2 px of the box's own colour, not an anti-aliased blend
    assert column[y2 - 4:y2 + 5].sum() >= 2


def test_a_legend_names_each_colour_drawn():
    frame = np.full((336, 448, 3), 128, np.uint8)
    img = overlay.draw_decision(frame, _decision(), truth=(300, 200, 340, 240))
    corner = img[-120:, :200]  # the legend sits in the bottom-left corner: one swatch a colour drawn
    for colour in (overlay.BOX_BGR, overlay.VIEW_BGR, overlay.TRUTH_BGR):
        assert _has(corner, colour).sum() >= 25, colour
    assert not _has(corner, overlay.GEOMETRY_BGR).any()  # model mode: no geometry view, no entry


def test_check_mode_draws_the_geometrys_view_too():
    frame = np.full((336, 448, 3), 128, np.uint8)
    cam = CameraModel(width_px=448, height_px=336)
    geometry = Action(pan_deg=8.0, tilt_deg=-4.0, zoom_units=60.0)
    img = overlay.draw_decision(frame, _decision("check", geometry), cam)
    view = overlay.post_action_view(cam, geometry)
    x, y = np.round((view[1] + view[2]) / 2).astype(int)  # its right edge is drawn in its colour
    assert _has(img[y - 2:y + 3, x - 2:x + 3], overlay.GEOMETRY_BGR).any()
    assert _has(img[-120:, :240], overlay.GEOMETRY_BGR).sum() >= 25  # and named in the legend
    model_only = overlay.draw_decision(frame, _decision("model", geometry), cam)
    assert not _has(model_only, overlay.GEOMETRY_BGR).any()


# ------------------------------------------------------------------------------------- look, check mode
def test_look_in_check_mode_prints_the_geometry_action_and_the_disagreement():
    from edge.cli.run import describe_look

    def act(p, t, z):
        return {"pan_deg": p, "tilt_deg": t, "zoom_units": z}

    got = {"decision": {"bbox": [1, 2, 30, 40], "action": act(1, 2, 30), "action_source": "check",
                        "model_action": act(1, 2, 30), "geometry_action": act(-4, 2, 10),
                        "action_delta": act(5, 0, 20), "disagreement": ["pan"]},
           "executed": False, "final_pose": act(0, 0, 0), "timings_ms": {"total": 12.0}}
    lines = describe_look(got).splitlines()
    assert "geometry pan -4.0°  tilt +2.0°  zoom +10 units" in lines
    assert any(line.startswith("delta") and "+5.0°" in line and "DISAGREE on pan" in line for line in lines)
    got["decision"]["action_source"] = "model"
    assert "geometry" not in describe_look(got)


# ---------------------------------------------------------------------------------------- CLI consistency
def _commands():
    for name, command in main.commands.items():
        if name in ("calibrate", "eval"):  # CALIB's and EVAL's modules, checked by their owners
            continue
        yield name, command


def test_every_option_has_help_and_defaults_are_shown_in_clicks_style():
    for name, command in _commands():
        for param in command.params:
            if not isinstance(param, click.Option) or param.name == "help":
                continue
            where = f"{name} {param.opts[0]}"
            text = (param.help or "").strip()
            assert text and not text.startswith("["), f"{where} has no help"
            for note in text.split("[")[1:]:
                assert note.startswith("default: "), f"{where}: '[{note}' is not click's [default: X]"
            unset = param.default is None or type(param.default).__name__ == "Sentinel"  # click >= 8.2
            literal = not unset and not param.is_flag and not callable(param.default)
            if literal and not param.multiple:
                assert param.show_default, f"{where} has default {param.default!r}: show_default=True"


def test_run_and_infer_take_the_same_threads_default():
    from edge.daemon.config import EdgeConfig

    infer_threads = next(p for p in main.commands["infer"].params if p.name == "threads")
    assert infer_threads.default == EdgeConfig().threads == 0  # auto (edge.inference.threads)
    run_threads = next(p for p in main.commands["run"].params if p.name == "threads")
    assert infer_threads.help in run_threads.help  # one rule, one reason


# ------------------------------------------------------------------------------------------------ mock
@contextmanager
def _mock(*args: str):
    proc = subprocess.Popen([sys.executable, "-m", "edge.cli", "mock", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        port = proc.stdout.readline().strip()
        assert port, proc.stderr.read()
        yield port
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_mock_serves_the_simulated_modbus_drives_and_prints_their_port():
    with _mock("--bridge", "modbus") as port, open_mount(port, bridge="modbus") as mount:
        assert port.startswith("/dev/pts/")
        assert "Modbus RTU" in mount.status().firmware
    with _mock("--bridge", "modbus", "--transport", "tcp") as url, open_mount(url, bridge="modbus") as mount:
        assert url.startswith("tcp://127.0.0.1:")
        assert "Modbus" in mount.status().firmware
    result = CliRunner().invoke(main, ["mock", "--bridge", "modbus", "--backlash", "0.5"])
    assert result.exit_code == 2 and "--backlash only apply to the Grbl mock" in result.output


def _pose_from(path, want_pan, timeout_s=5.0):
    """The pose file's pan once the publisher has caught up with a finished move."""
    end = time.monotonic() + timeout_s
    while True:
        pan = json.loads(path.read_text())["pan_deg"]
        if abs(pan - want_pan) <= 1.0 or time.monotonic() > end:
            return pan
        time.sleep(0.02)


def test_the_cli_mock_publishes_the_backlash_to_a_virtual_camera_in_another_process(tmp_path):
    from edge.camera.open import open_camera

    pose_file = tmp_path / "pose.json"
    with _mock("--fast", "--backlash", "0.5", "--pose-file", str(pose_file)) as port, \
            open_mount(port, status_timeout_s=0.05) as mount:
        mount.home(timeout=10)
        camera = open_camera(f"sim:generate?seed=1&w=224&h=168&pose_file={pose_file}",
                             pose_source=lambda: mount.position().as_tuple())  # overridden by the file
        seen = []
        for approach in (-10.0, 30.0):  # the same target, once from each side
            mount.move_to(pan=approach, timeout=10)
            mount.move_to(pan=10.0, timeout=10)
            time.sleep(0.15)  # a few publishing periods: the file then holds the settled pose
            seen.append((_pose_from(pose_file, 10.0), camera.current_pose()[0]))
        assert mount.position().pan_deg == pytest.approx(10.0)  # the firmware believes 10 both times
    (from_below, cam_below), (from_above, cam_above) = seen
    assert from_above - from_below == pytest.approx(0.5, abs=1e-6)  # the optics lag by the backlash
    assert (cam_below, cam_above) == (from_below, from_above)  # and the camera renders the optics


def test_the_pose_file_names_the_fix_when_it_is_missing(tmp_path):
    from edge.camera.open import open_camera
    from edge.frames import CameraError

    camera = open_camera(f"sim:generate?w=224&h=168&pose_file={tmp_path / 'none.json'}")
    with pytest.raises(CameraError, match="mock --pose-file"):
        camera.read()


# ------------------------------------------------------------------------------------------------ demo
@pytest.mark.slow
def test_the_demo_draws_each_look_on_its_saved_frames(tmp_path, tiny_bundle_int8):
    out = tmp_path / "frames"
    result = CliRunner().invoke(main, ["demo", "--bundle", str(tiny_bundle_int8), "-n", "3", "--out",
                                       str(out), "--action-source", "check"])
    assert result.exit_code == 0, result.output
    assert result.output.count("\n  geometry ") == 3 and result.output.count("\n  delta ") == 3
    befores = [(out / f"look{i}-before.jpg").read_bytes() for i in (1, 2, 3)]
    assert len(set(befores)) == 3  # each look's instruction and target drawn: no two alike
    for i in (1, 2, 3):
        before = cv2.imread(str(out / f"look{i}-before.jpg"))
        # the legend sits in a corner free of boxes (or a strip below): each colour drawn and keyed
        for colour in (overlay.BOX_BGR, overlay.VIEW_BGR, overlay.GEOMETRY_BGR, overlay.TRUTH_BGR):
            assert _has(before, colour, tol=40).sum() >= 20, (i, colour)  # JPEG: near the colour
        after = cv2.imread(str(out / f"look{i}-after.jpg"))
        assert _has(after, overlay.TRUTH_BGR, tol=40).sum() >= 20
        assert _has(before[:12, :120], (0, 0, 0), tol=30).sum() > 200  # the caption band at the top


# ------------------------------------------------------------------------------------------- packaging
def test_the_wheel_builds_without_setuptools_warnings(tmp_path):
    """What the project's metadata causes at install (issue 12: "license as a TOML table is deprecated",
    "Package 'firmware_bridge.profiles' is absent"): the wheel built by setuptools itself, on a copy
    (build/ stays out of the tree), prints no warning and holds every subpackage and the profiles."""
    import shutil
    import zipfile
    from pathlib import Path

    root = Path(__file__).resolve().parents[3]
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(root / name, src / name)
    for name in ("edge", "export", "firmware_bridge"):
        shutil.copytree(root / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}  # its own warning
    done = subprocess.run([sys.executable, "-W", "always", "-c",
                           "from setuptools import build_meta as b; print(b.build_wheel('dist'))"],
                          cwd=src, capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 0, done.stderr
    output = done.stdout + done.stderr
    assert "warning" not in output.lower(), [line for line in output.splitlines() if "arning" in line]
    names = set(zipfile.ZipFile(src / "dist" / done.stdout.strip().splitlines()[-1]).namelist())
    assert {"firmware_bridge/profiles/leadshine_pr.json", "firmware_bridge/grbl/session.py",
            "edge/cli/main.py", "edge/inference/overlay.py"} <= names
