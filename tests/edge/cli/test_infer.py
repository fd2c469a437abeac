"""`eyevla-edge infer` and the overlay: output, JSON, drawing, and one clear line for every bad input."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from edge.actions import Action
from edge.cli.main import main
from edge.geometry import CameraModel
from edge.inference.overlay import post_action_view

INSTRUCTION = "What is the brand of the pen?"


@pytest.fixture(scope="module")
def image_file(tmp_path_factory):
    rng = np.random.default_rng(5)
    path = tmp_path_factory.mktemp("img") / "frame.png"
    cv2.imwrite(str(path), rng.integers(0, 256, (168, 224, 3), dtype=np.uint8))
    return path


def _infer(*args: str):
    return CliRunner().invoke(main, ["infer", *args])


def _one_clear_line(result, *needles: str) -> None:
    assert result.exit_code != 0
    assert "Traceback" not in result.output
    error = [line for line in result.output.splitlines() if line.startswith("Error:")]
    assert len(error) == 1, result.output
    for needle in needles:
        assert needle in error[0], error[0]


def test_infer_prints_bbox_action_and_timings(tiny_bundle_fp32, image_file):
    result = _infer("--bundle", str(tiny_bundle_fp32), "--image", str(image_file), "--instruction",
                    INSTRUCTION, "--threads", "1")
    assert result.exit_code == 0, result.output
    for label in ("bbox", "action", "decoder", "time", "output"):
        assert any(line.startswith(label) for line in result.output.splitlines()), label
    assert "resized" not in result.output  # the image already has the bundle's size


def test_infer_json_and_overlay(tiny_bundle_fp32, image_file, tmp_path):
    out = tmp_path / "overlay.png"
    result = _infer("--bundle", str(tiny_bundle_fp32), "--image", str(image_file), "--instruction",
                    INSTRUCTION, "--threads", "1", "--json", "--overlay", str(out),
                    "--zoom-range", "0:0")
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert set(data["timings"]) == {"preprocess_ms", "vision_ms", "prefill_ms", "decode_ms", "total_ms"}
    assert data["action"]["zoom_units"] == 0.0  # the live limit held
    assert len(data["bbox"]) == 4 and data["decoder_calls"] <= data["sampled_tokens"] + 1
    drawn = cv2.imread(str(out))
    original = cv2.imread(str(image_file))
    assert drawn.shape == original.shape
    assert np.count_nonzero(np.any(drawn != original, axis=2)) > 100  # box, view and caption drawn


def test_infer_says_when_it_resizes(tiny_bundle_fp32, tmp_path):
    path = tmp_path / "square.png"
    cv2.imwrite(str(path), np.full((300, 300, 3), 128, np.uint8))
    result = _infer("--bundle", str(tiny_bundle_fp32), "--image", str(path), "--instruction", INSTRUCTION,
                    "--threads", "1", "--json")
    assert result.exit_code == 0, result.output
    assert "300x300" in result.stderr and "224x168" in result.stderr and "aspect ratio" in result.stderr
    data = json.loads(result.stdout)
    assert data["frame_size"] == [300, 300] and data["resized"] is True


def test_bad_images(tiny_bundle_fp32, tmp_path):
    base = ["--bundle", str(tiny_bundle_fp32), "--instruction", INSTRUCTION]
    _one_clear_line(_infer(*base, "--image", str(tmp_path / "missing.png")), "missing.png", "does not exist")
    empty = tmp_path / "empty.png"
    empty.write_bytes(b"")
    _one_clear_line(_infer(*base, "--image", str(empty)), "empty.png", "empty")
    text = tmp_path / "notes.png"
    text.write_text("not an image")
    _one_clear_line(_infer(*base, "--image", str(text)), "notes.png", "cannot be decoded")


@pytest.mark.parametrize(("instruction", "needle"), [("   ", "empty"), ("x" * 1001, "limit is 1000")])
def test_bad_instructions(tiny_bundle_fp32, image_file, instruction, needle):
    _one_clear_line(_infer("--bundle", str(tiny_bundle_fp32), "--image", str(image_file), "--instruction",
                           instruction, "--threads", "1"), needle)


def test_bad_bundles_and_options(tiny_bundle_fp32, image_file, tmp_path):
    copy = tmp_path / "bundle"
    shutil.copytree(tiny_bundle_fp32, copy)
    (copy / "tokenizer.json").write_text("{}")
    base = ["--image", str(image_file), "--instruction", INSTRUCTION]
    _one_clear_line(_infer("--bundle", str(copy), *base), "tokenizer.json", "sha256")
    _one_clear_line(_infer("--bundle", str(tmp_path / "none"), *base), "not a bundle")
    _one_clear_line(_infer("--bundle", str(tiny_bundle_fp32), *base, "--action-source", "geometry"),
                    "--calibration")
    _one_clear_line(_infer("--bundle", str(tiny_bundle_fp32), *base, "--provider", "BogusExecutionProvider"),
                    "BogusExecutionProvider")
    _one_clear_line(_infer("--bundle", str(tiny_bundle_fp32), *base, "--pan-range", "5"), "LO:HI")
    _one_clear_line(_infer("--bundle", str(tiny_bundle_fp32), *base, "--zoom-range", "-9:-1"), "zoom")
    _one_clear_line(_infer("--bundle", str(tiny_bundle_fp32), *base, "--overlay", str(tmp_path / "o.txt")),
                    "o.txt", "cannot write .txt")


# ---------------------------------------------------------------------------------------------- overlay
def test_post_action_view_geometry():
    cam = CameraModel(hfov_deg=60.0, width_px=640, height_px=480)
    still = post_action_view(cam, Action())
    np.testing.assert_allclose(still, [[0, 0], [640, 0], [640, 480], [0, 480]], atol=1e-6)
    right = post_action_view(cam, Action(pan_deg=10.0))
    assert np.all(right[:, 0] > still[:, 0])  # panning right looks at what is right of the centre now
    up = post_action_view(cam, Action(tilt_deg=5.0))
    assert np.all(up[:, 1] < still[:, 1])  # tilting up looks at what is higher in this frame (v down)
    zoom = post_action_view(cam, Action(zoom_units=90.0))  # 2x by the default curve
    np.testing.assert_allclose(zoom, [[160, 120], [480, 120], [480, 360], [160, 360]], atol=1e-6)
    assert post_action_view(cam, Action(pan_deg=29.9), pose=(0, 0, 0)) is not None
    assert post_action_view(cam, Action(pan_deg=150.0)) is None  # the new view faces away


def test_infer_check_mode_with_a_calibration_file(tiny_bundle_fp32, image_file, tmp_path):
    from edge.calibration.file import Calibration, save_calibration
    from firmware_bridge import SoftLimits

    camera = CameraModel(hfov_deg=58.0, width_px=224, height_px=168)
    path = save_calibration(Calibration("unit-1", camera.to_dict(), SoftLimits().to_dict()),
                            tmp_path / "calibration.json")
    result = _infer("--bundle", str(tiny_bundle_fp32), "--image", str(image_file), "--instruction",
                    INSTRUCTION, "--threads", "1", "--json", "--action-source", "check",
                    "--calibration", str(path), "--tolerance", "0,0,0")
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["action"] == data["model_action"] and data["geometry_action"] is not None
    delta = {k: data["model_action"][k] - data["geometry_action"][k] for k in data["action_delta"]}
    assert delta == pytest.approx(data["action_delta"])
    assert set(data["disagreement"]) == {k.split("_")[0] for k, v in delta.items() if abs(v) > 1e-9}
    text = _infer("--bundle", str(tiny_bundle_fp32), "--image", str(image_file), "--instruction",
                  INSTRUCTION, "--threads", "1", "--action-source", "check", "--calibration", str(path))
    assert text.exit_code == 0 and "geometry" in text.output and "delta" in text.output
