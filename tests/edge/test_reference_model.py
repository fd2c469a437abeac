"""The shipped reference model (edge.inference.reference): its bundle checks its hashes, a changed byte is
refused, a quick eval in its camera stays above a floor well under the model card's figures, and its
checkpoint rebuilds into a bundle that agrees with transformers."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner

from edge.cli.main import main
from edge.eval.run import EvalOptions, Rig
from edge.eval.score import summarise
from edge.inference.bundle import Bundle, BundleError
from edge.inference.reference import REFERENCE_CAMERA_SPEC, reference_bundle_dir, resolve_bundle
from edge.inference.runtime import Runtime

ROOT = Path(__file__).resolve().parents[2]
CHECKPOINT = ROOT / "export" / "reference_checkpoint"
# On these 20 episodes (deterministic for a given bundle; looks start wide, zoom 0) the shipped bundle
# (run Y's last step, nbits8, on an AMD EPYC with AVX-512 VNNI) measured IoU > 0.5 on 90%, mean IoU
# 0.721, tilt MAE 0.24° and CR@1 95%; with up to 3 looks CR@3 100%; docs/reference-model.md has the
# 200-episode table (86.5%, 1.04°, CR@1 85.5%, CR@3 94.0%). The bundle before (W, int8) measured
# 90% / 0.712 / 0.27° / 90% / 100% here, and an early checkpoint that did not ground yet (run D,
# step ~900) 0% IoU > 0.5 with mean IoU 0.015 on the first 10. The bounds sit two episodes under today's
# (another CPU's kernels may sum in another order and move a near-tie), mean IoU 0.65 (10% under), tilt
# 1.3° (one far miss moves it by ~1°).
FLOOR_IOU_HIT = 0.80
FLOOR_IOU_MEAN = 0.65
FLOOR_CR_FIRST = 0.85
FLOOR_CR_RELOOK = 0.90
CEILING_TILT_MAE = 1.3


def test_reference_resolves_to_the_packaged_bundle_and_its_hashes_check():
    path = Path(resolve_bundle("reference"))
    assert path == reference_bundle_dir() and resolve_bundle(None) == str(path)
    bundle = Bundle.load(path)  # every file's sha256 against the manifest
    manifest = json.loads((path / "manifest.json").read_text())
    assert manifest["model_id"] == "reference_checkpoint"
    assert bundle.path == path
    assert resolve_bundle("/some/dir") == "/some/dir"


def test_a_changed_byte_in_the_shipped_bundle_is_refused(tmp_path):
    copy = tmp_path / "bundle"
    shutil.copytree(reference_bundle_dir(), copy)
    data = bytearray((copy / "vision.onnx").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (copy / "vision.onnx").write_bytes(bytes(data))
    with pytest.raises(BundleError, match="sha256"):
        Bundle.load(copy)


def test_a_quick_eval_of_the_reference_model_stays_above_the_floor():
    runtime = Runtime.load(resolve_bundle("reference"), threads=1, spin=False)
    with Rig(runtime, EvalOptions(episodes=20, seed=0, camera_spec=REFERENCE_CAMERA_SPEC)) as rig:
        summary = summarise(rig.run())
    assert summary["parse_rate"] == 1.0
    assert summary["iou_hit"] >= FLOOR_IOU_HIT, summary
    assert summary["iou_mean"] >= FLOOR_IOU_MEAN, summary
    assert summary["mae"]["tilt"] <= CEILING_TILT_MAE, summary
    assert summary["cr_first"] >= FLOOR_CR_FIRST, summary


def test_looking_again_completes_more_looks_than_one_look():
    runtime = Runtime.load(resolve_bundle("reference"), threads=1, spin=False)
    options = EvalOptions(episodes=20, seed=0, camera_spec=REFERENCE_CAMERA_SPEC, max_looks=3)
    with Rig(runtime, options) as rig:
        summary = summarise(rig.run())
    # A second look starts zoomed in; the model's own box there stops the sequence once it is met.
    assert summary["cr"] >= FLOOR_CR_RELOOK and summary["cr"] > summary["cr_first"], summary
    assert summary["looks_mean"] < 3.0, summary


def test_eval_defaults_to_the_reference_model_and_its_camera():
    got = CliRunner().invoke(main, ["eval", "--episodes", "2", "--json"])
    assert got.exit_code == 0, got.output
    report = json.loads(got.output[got.output.index("{"):])
    assert report["options"]["bundle"] == str(reference_bundle_dir())
    assert report["options"]["camera"] == REFERENCE_CAMERA_SPEC


@pytest.mark.slow
def test_the_checkpoint_rebuilds_into_the_shipped_weights_and_exports_exactly(tmp_path):
    pytest.importorskip("torch")
    from export.onnx_export import parse_image_size
    from export.stream_export import build_bundle_streamed
    from export.verify import verify_bundle

    manifest = json.loads((reference_bundle_dir() / "manifest.json").read_text())
    size = parse_image_size(f"{manifest['image']['width']}x{manifest['image']['height']}")
    out = tmp_path / "rebuilt"
    # in the format the shipping rule picked (scripts/ship-reference-model, export/format_choice.py)
    vision = "fp32" if manifest["quantization"]["vision"] == "fp32" else "int8"
    build_bundle_streamed(CHECKPOINT, out, weights=manifest["quantization"]["weight_format"], vision=vision,
                          image_size=size)
    shipped = manifest["files"]
    rebuilt = json.loads((out / "manifest.json").read_text())["files"]
    weights = [n for n in shipped if n.endswith((".onnx.data", ".npy")) and n != "vision.onnx.data"]
    assert "decoder.onnx.data" in weights and "embed.onnx.data" in weights
    for name in (*weights, "tokenizer.json"):
        assert shipped[name] == rebuilt.get(name), name  # the shipped weights are this checkpoint's
    # The export path is exact in fp32 (int8's agreement with transformers is the model card's table).
    exact = tmp_path / "fp32"
    build_bundle_streamed(CHECKPOINT, exact, weights="fp32", image_size=size)
    report = verify_bundle(CHECKPOINT, exact, n_prompts=8, steps=24)
    assert report.passed, report.format()
