"""`eyevla-export build --target` (issue 16): each target's bundle holds only ops its provider runs
(the kept kernel lists of edge.inference.providers), a format the target cannot run is refused in one
line, the manifest names the target (a tensorrt one also its shape profiles, which the runtime passes
to TensorRT), the runtime refuses a cuda bundle on the implicit CPU default but runs it on an
explicit `--providers cpu`, where its tokens agree with the CPU bundles'."""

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
              "openvino": ["--target", "openvino"], "tensorrt": ["--target", "tensorrt"], "cpu-int8": [],
              "cpu-fp32": ["--weights", "fp32"]}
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


def test_tensorrt_parses_only_the_fp32_graphs(bundles):
    """Why the tensorrt target is fp32: every quantized decoder holds ops TensorRT's parser lacks."""
    for graph in GRAPHS:
        assert unsupported_ops(onnx_op_types(bundles["cpu-fp32"] / graph), "tensorrt") == {}, graph
    assert set(unsupported_ops(onnx_op_types(bundles["cpu-int8"] / fmt.DECODER), "tensorrt")) == {
        "DynamicQuantizeLinear", "MatMulInteger"}
    assert set(unsupported_ops(onnx_op_types(bundles["cuda"] / fmt.DECODER), "tensorrt")) == {
        "com.microsoft:MatMulNBits"}


# The tiny bundle (112x112): 16 image tokens, so the runtime's KV arena is 16 + 512 = 528 positions;
# a prefill takes up to 528 - 128 (the longest output) = 400; opt is a decode step after 16 + 64.
KV = "past_key_values.{}.{}:1x2x{}x16"  # 2 kv heads, head_dim 16
PASTS = [(i, kv) for i in range(2) for kv in ("key", "value")]
TINY_TRT_OPTIONS = {
    fmt.VISION: {"trt_fp16_enable": "1"},  # a static shape: no profile
    fmt.EMBED: {"trt_fp16_enable": "1", "trt_profile_min_shapes": "input_ids:1x1",
                "trt_profile_opt_shapes": "input_ids:1x1", "trt_profile_max_shapes": "input_ids:1x400"},
    fmt.DECODER: {"trt_fp16_enable": "1", **{
        f"trt_profile_{kind}_shapes": ",".join([f"inputs_embeds:1x{seq}x64", f"attention_mask:1x{total}",
                                                f"position_ids:3x1x{seq}",
                                                *(KV.format(i, kv, past) for i, kv in PASTS)])
        for kind, seq, past, total in (("min", 1, 0, 1), ("opt", 1, 80, 81), ("max", 400, 527, 528))}},
}


def test_a_tensorrt_bundle_is_fp32_tensorrt_ops_with_the_profiles_of_the_runtime(bundles):
    from edge.inference.providers import tensorrt_options

    path = bundles["tensorrt"]
    bundle = fmt.Bundle.load(path)
    manifest = bundle.manifest
    assert manifest["target"] == "tensorrt" and manifest["tensorrt"]["fp16"] is True
    quant = manifest["quantization"]
    assert (quant["weight_format"], quant["embed_format"], quant["vision"]) == ("fp32", "fp32", "fp32")
    for graph in GRAPHS:
        assert unsupported_ops(onnx_op_types(path / graph), "tensorrt") == {}, graph
        assert tensorrt_options(manifest, graph) == TINY_TRT_OPTIONS[graph], graph
    # ORT's TensorRT EP wants a profile for every dynamic input, and only those: read them from the files
    import onnxruntime as ort

    for graph in GRAPHS:
        inputs = ort.InferenceSession(str(path / graph), providers=["CPUExecutionProvider"]).get_inputs()
        dynamic = {i.name for i in inputs if not all(isinstance(d, int) for d in i.shape)}
        assert set(manifest["tensorrt"]["profiles"].get(graph, {})) == dynamic, graph
    # the profile's range is the runtime's KV arena (Runtime.__init__'s capacity), on the CPU on request
    from edge.inference import providers
    from edge.inference import runtime as rt_module

    assert providers.MAX_NEW_TOKENS == rt_module.MAX_NEW_TOKENS
    runtime = Runtime.load(path, threads=1, providers="cpu")
    assert runtime._decoder.capacity == manifest["tensorrt"]["kv_capacity"] == 528
    assert runtime.decide(np.zeros((112, 112, 3), np.uint8), "Look at the red cup.").tokens


def test_the_runtime_gives_each_graph_its_tensorrt_options_under_the_users(bundles, monkeypatch):
    """Runtime.load with TensorRT first: each graph's session is asked for with its profiles and fp16
    (this CPU wheel has no TensorRT EP: the sessions are opened on the CPU, the asked specs recorded)."""
    from edge.inference import runtime as rt_module

    asked = {}
    real_open = rt_module.open_session

    def recording_open(path, specs, make_options, graph):
        asked[Path(path).name] = [(s.name, dict(s.options)) for s in specs]
        return real_open(path, (), make_options, graph)

    monkeypatch.setattr(rt_module, "check_available", lambda specs, available: None)
    monkeypatch.setattr(rt_module, "open_session", recording_open)
    Runtime.load(bundles["tensorrt"], threads=1, providers="tensorrt:fp16=0;cache=/tmp/trt,cuda")
    for graph in GRAPHS:
        (trt, options), cuda = asked[graph]
        assert trt == "TensorrtExecutionProvider" and cuda == ("CUDAExecutionProvider", {})
        assert options == {**TINY_TRT_OPTIONS[graph], "trt_fp16_enable": "0",  # the user's fp16=0 wins
                           "trt_engine_cache_path": "/tmp/trt", "trt_engine_cache_enable": "1"}, graph
    asked.clear()
    Runtime.load(bundles["cuda"], threads=1, providers="tensorrt,cuda")  # no profiles in a cuda bundle
    assert all(a[0] == ("TensorrtExecutionProvider", {}) for a in asked.values()), asked


@pytest.mark.parametrize(("extra", "message"), [
    (["--target", "cuda", "--weights", "int8"], "--target cuda does not take --weights int8: the CUDA EP has "
                                                "no DynamicQuantizeLinear kernel"),
    (["--target", "cuda", "--quantize", "int8"], "--target cuda does not take --weights int8"),
    (["--target", "cuda", "--vision", "int8"], "--target cuda does not take --vision int8: the static int8 "
                                               "vision graph's linear layers are com.microsoft QGemm"),
    (["--target", "openvino", "--vision", "int8"], "QGemm (not in the OpenVINO EP's op list)"),
    (["--target", "tensorrt", "--weights", "nbits4"], "--target tensorrt does not take --weights nbits4: "
                                                      "TensorRT's ONNX parser has no MatMulNBits"),
    (["--target", "tensorrt", "--quantize", "int8"], "--target tensorrt does not take --weights int8"),
    (["--target", "tensorrt", "--embed", "int8"], "--target tensorrt does not take --embed int8"),
    (["--target", "tensorrt", "--vision", "int8"], "--target tensorrt does not take --vision int8"),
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


# On the shipped reference model (docs/reference-model.md), equal token sequences against the fp32
# bundle: int8 33.5% of 200 eval episodes (its outputs sit near decision boundaries); on these 12
# (deterministic for a given checkpoint and CPU) int8 4 and nbits8 5 on an AVX-512 EPYC. The floors
# sit under those, with room for another ISA's rounding; a broken packing (no equal answer) trips them.
FLOORS = {"int8": 1, "nbits8": 3}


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

    report = verify_bundle(_tiny_loaded.path, bundles["cuda"], n_prompts=2, steps=4, checkpoint=_tiny_loaded)
    assert report.passed, report.format()
