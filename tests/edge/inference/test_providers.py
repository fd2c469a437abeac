"""edge.inference.providers: the provider syntax, missing providers, the bundle target check, no silent
CPU fallback (with a real provider that is installed but runs nothing: AzureExecutionProvider), node
placement from ORT's log, and the CI op-type check on hand-made graphs and the tiny bundles."""

from __future__ import annotations

import json
import logging
import shutil

import numpy as np
import onnxruntime as ort
import pytest

from edge.inference.providers import (
    CPU,
    ProviderError,
    ProviderSpec,
    check_available,
    check_target,
    onnx_op_types,
    parse_placement,
    parse_providers,
    unsupported_ops,
)
from edge.inference.runtime import Runtime

AZURE = "AzureExecutionProvider"  # in the CPU wheel; claims no ordinary node


def test_the_syntax_names_options_and_aliases():
    got = parse_providers("cuda:device_id=0,tensorrt:cache=/var/lib/eyevla/trt;fp16=1,cpu")
    assert [p.name for p in got] == ["CUDAExecutionProvider", "TensorrtExecutionProvider", CPU]
    assert got[0].options == {"device_id": "0"}
    assert got[1].options == {"trt_engine_cache_path": "/var/lib/eyevla/trt", "trt_fp16_enable": "1",
                              "trt_engine_cache_enable": "1"}
    assert got[0].entry() == ("CUDAExecutionProvider", {"device_id": "0"}) and got[2].entry() == CPU
    # the TOML form (one entry per item), ORT's own names and (name, options) pairs mean the same
    assert parse_providers(["cuda:device_id=0", "CPUExecutionProvider"]) == (got[0], got[2])
    assert parse_providers([("CUDAExecutionProvider", {"device_id": 0})]) == (got[0],)
    assert parse_providers(None) == () and parse_providers("") == ()
    assert parse_providers(got[1].text())[0] == got[1]  # text() round-trips


@pytest.mark.parametrize("spec, words", [
    ("gpu", ["unknown provider 'gpu'", "cuda"]),
    ("cuda:device_id", ["device_id", "KEY=VALUE"]),
    ("cuda:device_id=0;device_id=1", ["device_id", "twice"]),
    ("cpu,CPUExecutionProvider", ["CPUExecutionProvider is listed twice"]),
    ("openvino:=CPU", ["KEY=VALUE"]),
])
def test_bad_provider_text_is_one_clear_line(spec, words):
    with pytest.raises(ProviderError) as err:
        parse_providers(spec, where="edge.toml")
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith("edge.toml:")
    for w in words:
        assert w in msg


def test_a_provider_this_onnxruntime_lacks_names_the_installed_ones_and_the_wheel(tiny_bundle_int8):
    installed = ort.get_available_providers()
    assert "CUDAExecutionProvider" not in installed  # the CPU wheel of this venv
    with pytest.raises(ProviderError) as err:
        Runtime.load(tiny_bundle_int8, threads=1, providers="cuda:device_id=0")
    msg = str(err.value)
    assert "\n" not in msg and "CUDAExecutionProvider" in msg and "onnxruntime-gpu" in msg
    assert all(name in msg for name in installed)
    with pytest.raises(ProviderError, match="onnxruntime-openvino"):
        check_available(parse_providers("openvino"), [CPU])


def test_heavy_nodes_falling_back_to_the_cpu_is_an_error(tiny_bundle_int8):
    # Azure is installed but runs none of these nodes: without `cpu` listed, that is refused
    with pytest.raises(ProviderError) as err:
        Runtime.load(tiny_bundle_int8, threads=1, providers=AZURE)
    msg = str(err.value)
    assert msg.startswith("vision.onnx:") and "heavy nodes" in msg and "MatMul" in msg
    assert "(placement: cpu=" in msg and "',cpu'" in msg


def test_an_accepted_fallback_is_logged_with_its_node_count(tiny_bundle_int8, caplog):
    with caplog.at_level(logging.INFO, logger="eyevla.inference"):
        rt = Runtime.load(tiny_bundle_int8, threads=1, providers=[AZURE, "cpu"])
    used = rt.providers_in_use
    assert set(used) == {"vision", "embed", "decoder"}
    assert used["decoder"]["providers"] == [AZURE, CPU]
    n_cpu = used["decoder"]["nodes"][CPU]
    assert n_cpu > 10  # counted from ORT's own placement, after its fusions
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any("graph=decoder" in m and f"cpu={n_cpu}" in m and "cpu_heavy_nodes=" in m for m in warnings)
    assert any(m.startswith("event=providers") for m in caplog.messages)


def test_the_cpu_default_reports_its_providers(tiny_bundle_fp32):
    rt = Runtime.load(tiny_bundle_fp32, threads=1)
    assert {k: v["providers"] for k, v in rt.providers_in_use.items()} == {
        "vision": [CPU], "embed": [CPU], "decoder": [CPU]}


def test_placement_is_read_from_the_verbose_log():
    log = "\n".join([
        "2026 [V:onnxruntime:, session_state.cc:1307 VerifyEachNodeIsAssignedToAnEp] Node placements",
        "2026 [V:onnxruntime:, session_state.cc:1313 VerifyEachNodeIsAssignedToAnEp]  Node(s) placed on "
        "[OpenVINOExecutionProvider]. Number of nodes: 1",
        "2026 [V:onnxruntime:, session_state.cc:1315 VerifyEachNodeIsAssignedToAnEp]   "
        "OpenVINO-EP-subgraph_1 (x)",
        "2026 [V:onnxruntime:, session_state.cc:1313 VerifyEachNodeIsAssignedToAnEp]  Node(s) placed on "
        "[CPUExecutionProvider]. Number of nodes: 3",
        "2026 [V:onnxruntime:, session_state.cc:1315 VerifyEachNodeIsAssignedToAnEp]   MatMul (mm1)",
        "2026 [V:onnxruntime:, session_state.cc:1315 VerifyEachNodeIsAssignedToAnEp]   Inverse (inv)",
        "2026 [V:onnxruntime:, session_state.cc:1315 VerifyEachNodeIsAssignedToAnEp]   MatMul (mm2)",
        "2026 [V:onnxruntime:, session_state.cc:175 CreateGraphInfo] SaveMLValueNameIndexMapping",
        "2026 [V:onnxruntime:, other.cc:1 Foo]   Gemm (not a placement line)",
    ])
    p = parse_placement(log)
    assert p.nodes == {"OpenVINOExecutionProvider": 1, CPU: 3}
    assert p.cpu_ops == {"MatMul": 2, "Inverse": 1} and p.cpu_heavy == {"MatMul": 2}
    # one provider with every node: ORT lists none, so the file's op types stand in
    whole = parse_placement("x VerifyEachNodeIsAssignedToAnEp]  All nodes placed on [CPUExecutionProvider]. "
                            "Number of nodes: 2", [("", "Conv"), ("", "Relu")])
    assert whole.nodes == {CPU: 2} and whole.cpu_heavy == {"Conv": 1}


@pytest.mark.parametrize("target, providers, ok", [
    (None, "cpu", True), (None, "openvino,cpu", True), ("cpu", "", True), ("cuda", "cuda", True),
    ("cuda", "tensorrt,cuda", True), ("openvino", "openvino,cpu", True), ("openvino", "", True),
    (None, "cuda,cpu", False), ("tensorrt", "cuda", False), ("cpu", "tensorrt", False),
    ("cuda", "openvino", False), (None, "AzureExecutionProvider", True),  # no target names Azure
    ("cuda", "", False), ("tensorrt", "", False),  # no providers given: the CPU by default, refused
    ("cuda", "cpu", True), ("tensorrt", "cpu,cuda", True),  # the CPU asked for: the documented escape
])
def test_the_bundle_target_must_match_the_first_provider(target, providers, ok, caplog):
    manifest = {} if target is None else {"target": target}
    specs = parse_providers(providers)
    with caplog.at_level(logging.WARNING, logger="eyevla.inference"):
        if ok:
            assert check_target(manifest, specs) == (target or "cpu")
        else:
            with pytest.raises(ProviderError, match=r"built for target .*(--target|--providers)"):
                check_target(manifest, specs)
    escaped = [r.getMessage() for r in caplog.records if "event=target_mismatch" in r.getMessage()]
    assert bool(escaped) == (ok and target in ("cuda", "tensorrt") and specs[0].name == CPU)
    with pytest.raises(ProviderError, match=r"'npu'.*known: cpu"):
        check_target({"target": "npu"}, [ProviderSpec(CPU)])


def test_the_runtime_refuses_a_cuda_bundle_by_default_and_runs_it_on_the_cpu_on_request(
        tiny_bundle_fp32, tmp_path):
    copy = shutil.copytree(tiny_bundle_fp32, tmp_path / "bundle")
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["target"] = "cuda"
    (copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ProviderError, match=r"built for target 'cuda' but no providers were given.*"
                                            r"--providers cuda.*--providers cpu"):
        Runtime.load(copy, threads=1)
    runtime = Runtime.load(copy, threads=1, providers="cpu")
    assert runtime.providers_in_use["decoder"]["providers"] == [CPU]


def _graph(path, nodes):
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper

    g = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [2, 4])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)])
    model = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17),
                                                helper.make_opsetid("com.microsoft", 1)])
    onnx.save(model, path)
    return path


def test_the_cuda_op_check_on_a_hand_made_graph(tmp_path):
    from onnx import helper

    nodes = [helper.make_node("DynamicQuantizeLinear", ["x"], ["q", "s", "z"]),
             helper.make_node("MatMulInteger", ["q", "w", "z"], ["i"]),
             helper.make_node("MatMulNBits", ["x", "b", "sc"], ["n"], domain="com.microsoft", K=4, N=4,
                              bits=4, block_size=16),
             helper.make_node("DynamicQuantizeMatMul", ["x", "w", "sc"], ["d"], domain="com.microsoft"),
             helper.make_node("Add", ["n", "d"], ["y"])]
    path = _graph(tmp_path / "g.onnx", nodes)
    ops = onnx_op_types(path)
    assert ops == [("", "DynamicQuantizeLinear"), ("", "MatMulInteger"), ("com.microsoft", "MatMulNBits"),
                   ("com.microsoft", "DynamicQuantizeMatMul"), ("", "Add")]
    assert unsupported_ops(ops, "cuda") == {"DynamicQuantizeLinear": 1,
                                            "com.microsoft:DynamicQuantizeMatMul": 1}
    with pytest.raises(ProviderError, match="no kernel list is kept for target 'npu'"):
        unsupported_ops(ops, "npu")


def test_the_op_reader_matches_onnx_on_the_tiny_bundles(tiny_bundle_int8, tiny_bundle_fp32):
    onnx = pytest.importorskip("onnx")
    for bundle in (tiny_bundle_int8, tiny_bundle_fp32):
        for name in ("vision.onnx", "embed.onnx", "decoder.onnx"):
            model = onnx.load(bundle / name, load_external_data=False)
            assert onnx_op_types(bundle / name) == [(n.domain, n.op_type) for n in model.graph.node]
    # today's int8 decoder is not a CUDA graph (issue 16): its activations are quantised to uint8 on the fly
    bad = unsupported_ops(onnx_op_types(tiny_bundle_int8 / "decoder.onnx"), "cuda")
    assert bad.get("DynamicQuantizeLinear", 0) > 0


def test_not_an_onnx_file_is_named(tmp_path):
    path = tmp_path / "x.onnx"
    path.write_bytes(np.arange(7, dtype=np.uint8).tobytes())
    with pytest.raises(ValueError, match=r"x\.onnx: not an ONNX model"):
        onnx_op_types(path)


def test_edge_toml_takes_the_same_syntax(tmp_path):
    from edge.daemon.config import ConfigError, read_config_file

    good = tmp_path / "good.toml"
    good.write_text('providers = ["tensorrt:cache=/var/lib/eyevla/trt;fp16=1", "cuda:device_id=0", "cpu"]\n')
    assert read_config_file(good)["providers"] == ("tensorrt:cache=/var/lib/eyevla/trt;fp16=1",
                                                    "cuda:device_id=0", "cpu")
    bad = tmp_path / "bad.toml"
    bad.write_text('providers = ["cuda:device_id"]\n')
    with pytest.raises(ConfigError, match=r"bad\.toml: providers: option 'device_id' of CUDA"):
        read_config_file(bad)


def test_the_tensorrt_and_openvino_lists_and_constants():
    ops = [("", "Constant"), ("", "DynamicQuantizeLinear"), ("", "MatMulInteger"),
           ("com.microsoft", "MatMulNBits"), ("com.microsoft", "QGemm"), ("", "MatMul")]
    # Constant nodes become initializers when onnxruntime loads a graph: no provider is asked to run them
    assert unsupported_ops(ops, "tensorrt") == {"DynamicQuantizeLinear": 1, "MatMulInteger": 1,
                                                "com.microsoft:MatMulNBits": 1, "com.microsoft:QGemm": 1}
    assert unsupported_ops(ops, "openvino") == {"com.microsoft:QGemm": 1}
    assert unsupported_ops(ops, "cuda") == {"DynamicQuantizeLinear": 1, "com.microsoft:QGemm": 1}


def test_tensorrt_profiles_and_options_from_a_hand_made_graph_record():
    from edge.inference.providers import tensorrt_options, tensorrt_profiles, with_tensorrt_options

    graphs = {"vision.onnx": {"inputs": {"pixel_values": ["float32", [64, 1176]]}},
              "decoder.onnx": {"inputs": {"attention_mask": ["int64", ["batch", "past_plus_seq"]],
                                          "past_key_values.0.key": ["float32", ["batch", 4, "past", 8]]}}}
    profiles = tensorrt_profiles(graphs, n_image_tokens=100)  # arena 612; opt: a step after 164
    assert profiles == {"decoder.onnx": {
        "attention_mask": {"min": [1, 1], "opt": [1, 165], "max": [1, 612]},
        "past_key_values.0.key": {"min": [1, 4, 0, 8], "opt": [1, 4, 164, 8], "max": [1, 4, 611, 8]}}}
    manifest = {"target": "tensorrt", "tensorrt": {"fp16": True, "profiles": profiles}}
    assert tensorrt_options(manifest, "decoder.onnx") == {
        "trt_fp16_enable": "1",
        "trt_profile_min_shapes": "attention_mask:1x1,past_key_values.0.key:1x4x0x8",
        "trt_profile_opt_shapes": "attention_mask:1x165,past_key_values.0.key:1x4x164x8",
        "trt_profile_max_shapes": "attention_mask:1x612,past_key_values.0.key:1x4x611x8"}
    assert tensorrt_options(manifest, "vision.onnx") == {"trt_fp16_enable": "1"}
    assert tensorrt_options({"target": "cuda"}, "decoder.onnx") == {}
    # onnxruntime's own (name, options) form: the user's options win, a cache path enables the cache
    specs = parse_providers([("TensorrtExecutionProvider", {"trt_profile_max_shapes": "mine",
                                                            "trt_engine_cache_path": "/c"}), "cuda"])
    got = with_tensorrt_options(specs, manifest, "decoder.onnx")
    assert got[0].options["trt_profile_max_shapes"] == "mine"
    assert got[0].options["trt_engine_cache_enable"] == "1"
    assert got[0].options["trt_profile_min_shapes"] == "attention_mask:1x1,past_key_values.0.key:1x4x0x8"
    assert got[1:] == specs[1:]
    cuda_first = parse_providers("cuda,tensorrt")  # TensorRT not first: nothing added
    assert with_tensorrt_options(cuda_first, manifest, "decoder.onnx") == cuda_first
    with pytest.raises(ValueError, match=r"decoder\.onnx: input x has dims \['window'\] with no TensorRT"):
        tensorrt_profiles({"decoder.onnx": {"inputs": {"x": ["float32", ["batch", "window"]]}}}, 16)
