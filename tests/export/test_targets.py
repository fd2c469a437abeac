"""`eyevla-export build --target` (issue 16): each target's bundle holds only ops its provider runs
(the kept kernel lists of edge.inference.providers), a format the target cannot run is refused in one
line, the manifest names the target, the runtime refuses a cuda bundle on the implicit CPU default but
runs it on an explicit `--providers cpu`, where its tokens agree with the CPU bundles'."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from edge.inference import bundle as fmt
from edge.inference.providers import ProviderError, onnx_op_types, unsupported_ops
from edge.inference.runtime import Runtime
from export.checks import ExportError
from export.cli import main as export_cli

GRAPHS = (fmt.VISION, fmt.EMBED, fmt.DECODER)
REFERENCE_CHECKPOINT = Path(__file__).resolve().parents[2] / "export" / "reference_checkpoint"


def _build(model, out, *extra):
    return CliRunner().invoke(export_cli, ["build", "--model", str(model), "--out", str(out),
                                           "--image-size", "112x112", *extra])


@pytest.fixture(scope="module")
def bundles(tiny_checkpoint, tmp_path_factory):
    """The tiny checkpoint as built by the CLI per target (and cpu int8/fp32 for contrast)."""
    root = tmp_path_factory.mktemp("targets")
    out = {}
    builds = {"cuda": ["--target", "cuda"], "cuda-nbits4": ["--target", "cuda", "--weights", "nbits4"],
              "openvino": ["--target", "openvino"], "cpu-int8": [], "cpu-fp32": ["--weights", "fp32"]}
    for name, extra in builds.items():
        res = _build(tiny_checkpoint, root / name, *extra)
        assert res.exit_code == 0, res.output
        out[name] = root / name
    return out


def test_a_cuda_bundle_holds_only_ops_the_cuda_ep_has_kernels_for(bundles):
    for name in ("cuda", "cuda-nbits4"):
        manifest = fmt.Bundle.load(bundles[name]).manifest
        assert manifest["target"] == "cuda"
        for graph in GRAPHS:
            assert unsupported_ops(onnx_op_types(bundles[name] / graph), "cuda") == {}, (name, graph)
    quant = fmt.Bundle.load(bundles["cuda"]).manifest["quantization"]
    assert (quant["weight_format"], quant["embed_format"]) == ("nbits8", "int8")  # the cuda default
    # today's cpu bundle is not a CUDA graph: its activations are quantised to uint8 on the fly
    bad = unsupported_ops(onnx_op_types(bundles["cpu-int8"] / fmt.DECODER), "cuda")
    assert bad == {"DynamicQuantizeLinear": 2 * 7}  # 7 linear layers a layer, 2 layers
    assert fmt.Bundle.load(bundles["cpu-int8"]).manifest["target"] == "cpu"


def test_an_openvino_bundle_holds_only_openvino_ops_and_loads_on_the_cpu_quietly(bundles, caplog):
    assert fmt.Bundle.load(bundles["openvino"]).manifest["target"] == "openvino"
    assert fmt.Bundle.load(bundles["openvino"]).weight_format == "int8"
    for graph in GRAPHS:
        assert unsupported_ops(onnx_op_types(bundles["openvino"] / graph), "openvino") == {}, graph
    with caplog.at_level(logging.WARNING, logger="eyevla.inference"):
        Runtime.load(bundles["openvino"], threads=1)  # the CPU is one of the openvino target's providers
    assert not [r for r in caplog.records if "target_mismatch" in r.getMessage()]


def test_tensorrt_could_parse_only_the_fp32_graphs(bundles):
    """Why --target tensorrt is refused: every quantized decoder holds ops TensorRT's parser lacks."""
    for graph in GRAPHS:
        assert unsupported_ops(onnx_op_types(bundles["cpu-fp32"] / graph), "tensorrt") == {}, graph
    assert set(unsupported_ops(onnx_op_types(bundles["cpu-int8"] / fmt.DECODER), "tensorrt")) == {
        "DynamicQuantizeLinear", "MatMulInteger"}
    assert set(unsupported_ops(onnx_op_types(bundles["cuda"] / fmt.DECODER), "tensorrt")) == {
        "com.microsoft:MatMulNBits"}


@pytest.mark.parametrize(("extra", "message"), [
    (["--target", "cuda", "--weights", "int8"], "--target cuda does not take --weights int8: the CUDA EP has "
                                                "no DynamicQuantizeLinear kernel"),
    (["--target", "cuda", "--quantize", "int8"], "--target cuda does not take --weights int8"),
    (["--target", "cuda", "--vision", "int8"], "--target cuda does not take --vision int8: the static int8 "
                                               "vision graph's linear layers are com.microsoft QGemm"),
    (["--target", "openvino", "--vision", "int8"], "QGemm (not in the OpenVINO EP's op list)"),
    (["--target", "tensorrt"], "--target tensorrt is not built yet: TensorRT's ONNX parser has no "
                               "MatMulNBits"),
    (["--target", "cuda", "--exporter", "torchscript", "--weights", "fp32"],
     "--target cuda needs the streamed exporter"),
])
def test_a_format_the_target_cannot_run_is_refused_in_one_line(tiny_checkpoint, tmp_path, extra, message):
    res = _build(tiny_checkpoint, tmp_path / "b", *extra)
    assert res.exit_code == 2 and message in " ".join(res.output.split()), res.output
    assert "Traceback" not in res.output and not (tmp_path / "b").exists()


def test_the_static_int8_vision_graph_is_neither_a_cuda_nor_an_openvino_graph(tiny_checkpoint, tmp_path):
    """Why --vision int8 is refused for cuda and openvino (built for cpu, where it is the fast option)."""
    from export.stream_export import build_bundle_streamed

    out = build_bundle_streamed(tiny_checkpoint, tmp_path / "b", weights="int8", vision="int8",
                                image_size=(112, 112))
    ops = onnx_op_types(out / fmt.VISION)
    assert "com.microsoft:QGemm" in unsupported_ops(ops, "cuda")
    assert set(unsupported_ops(ops, "openvino")) == {"com.microsoft:QGemm"}


def test_a_graph_with_an_op_the_target_lacks_stops_the_build(bundles, tmp_path):
    """The build's own guard (a writer bug would otherwise ship a cuda bundle that falls back)."""
    from export.stream_export import check_target_ops

    mixed = tmp_path / "mixed"
    shutil.copytree(bundles["cuda"], mixed)
    for name in (fmt.DECODER, fmt.DECODER + ".data"):
        shutil.copyfile(bundles["cpu-int8"] / name, mixed / name)
    check_target_ops(bundles["cuda"], "cuda")
    with pytest.raises(ExportError, match=r"decoder\.onnx of the cuda bundle has ops its provider cannot run "
                                          r"\(14 DynamicQuantizeLinear\)"):
        check_target_ops(mixed, "cuda")


def test_the_runtime_refuses_the_cuda_bundle_by_default_and_runs_it_on_an_explicit_cpu(bundles, caplog):
    with pytest.raises(ProviderError, match="built for target 'cuda' but no providers were given"):
        Runtime.load(bundles["cuda"], threads=1)
    with caplog.at_level(logging.WARNING, logger="eyevla.inference"):
        runtime = Runtime.load(bundles["cuda"], threads=1, providers="cpu")
    assert any("event=target_mismatch target=cuda provider=cpu" in r.getMessage() for r in caplog.records)
    assert runtime.decide(np.zeros((112, 112, 3), np.uint8), "Look at the red cup.").tokens


# On the trained reference model, 40 eval episodes in its camera (docs/bundle.md, Targets), equal token
# sequences against the fp32 bundle: int8 37/40, cuda nbits8 37/40, cuda nbits4 21/40. The floors sit
# under those (12 frames), so noise never trips them and a broken packing (about 0) always does.
FLOORS = {"int8": 9, "nbits8": 9}


@pytest.mark.skipif(not (REFERENCE_CHECKPOINT / "model.safetensors").is_file(),
                    reason="no reference checkpoint in this tree")
def test_the_cuda_bundle_decides_as_the_cpu_bundles_do_on_the_cpu_ep(tmp_path):
    from edge.inference.reference import REFERENCE_CAMERA_SPEC
    from edge.sim.episodes import EpisodeSettings, make_episodes
    from export.stream_export import build_bundle_streamed

    size = (224, 168)
    built = {"fp32": dict(weights="fp32"), "int8": dict(weights="int8"),
             "nbits8": dict(weights=None, target="cuda")}
    runtimes = {k: Runtime.load(build_bundle_streamed(REFERENCE_CHECKPOINT, tmp_path / k, image_size=size,
                                                      **kw), threads=1, providers="cpu")
                for k, kw in built.items()}
    settings = EpisodeSettings.from_spec(f"{REFERENCE_CAMERA_SPEC}&w=640&h=480&hfov=58", split="eval")
    tokens: dict[str, list] = {k: [] for k in runtimes}
    for episode in make_episodes(seed=0, count=12, settings=settings):
        frame = episode.start_frame()
        for k, rt in runtimes.items():
            tokens[k].append(rt.decide(frame, episode.instruction).tokens)
    equal = {k: sum(a == b for a, b in zip(tokens[k], tokens["fp32"], strict=True)) for k in FLOORS}
    assert all(equal[k] >= floor for k, floor in FLOORS.items()), equal


def test_verify_checks_a_cuda_bundle_on_the_cpu(_tiny_loaded, bundles):
    from export.verify import verify_bundle

    report = verify_bundle(_tiny_loaded.path, bundles["cuda"], n_prompts=2, steps=4, min_agreement=0.0,
                           checkpoint=_tiny_loaded)
    assert report.passed, report.format()
