"""`eyevla-export build` is the streamed export (issue 13): option mapping, the traced path kept behind
--exporter, progress lines with totals and ETA, and the vision data consolidated without a second copy."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from edge.inference import bundle as fmt
from export.cli import main as export_cli


def _build(model, out, *extra):
    return CliRunner().invoke(export_cli, ["build", "--model", str(model), "--out", str(out),
                                           "--image-size", "112x112", *extra])


def test_build_defaults_to_the_streamed_export_with_int8_weights(tiny_checkpoint, tmp_path):
    res = _build(tiny_checkpoint, tmp_path / "b")
    assert res.exit_code == 0, res.output
    bundle = fmt.Bundle.load(tmp_path / "b")
    assert bundle.manifest["exporter"]["tool"].startswith("eyevla-export build (streamed")
    assert (bundle.weight_format, bundle.manifest["quantization"]["embed_format"]) == ("int8", "int8")
    # every long stage reports tensors and bytes of a known total, elapsed time and an ETA
    decoder = [ln for ln in res.output.splitlines() if ln.startswith("  decoder: ")]
    assert len(decoder) == 2  # one line per layer (tiny: 2)
    total = 2 * 12 + 1  # 12 tensors a layer + the final norm
    assert f"/{total} tensors" in decoder[0] and "ETA " in decoder[0] and "(layer 1/2" in decoder[0]
    assert decoder[-1].startswith(f"  decoder: {total}/{total} tensors") and " done (layer 2/2" in decoder[-1]
    assert any(ln.startswith("  embed: 1/1 tensors") for ln in res.output.splitlines())
    assert any(ln.startswith("  lm_head: 1/1 tensors") for ln in res.output.splitlines())


@pytest.mark.parametrize(("extra", "weights", "embed"), [
    (["--quantize", "fp32"], "fp32", "fp32"),
    (["--quantize", "int8", "--int8-method", "nbits8"], "nbits8", "int8"),
    (["--weights", "nbits4", "--block-size", "16"], "nbits4", "int4"),
    (["--quantize", "int8", "--weights", "nbits4", "--embed", "int8"], "nbits4", "int8"),
])
def test_old_and_new_options_map_onto_the_weight_formats(tiny_checkpoint, tmp_path, extra, weights, embed):
    res = _build(tiny_checkpoint, tmp_path / "b", *extra)
    assert res.exit_code == 0, res.output
    quant = fmt.Bundle.load(tmp_path / "b").manifest["quantization"]
    assert (quant["weight_format"], quant["embed_format"]) == (weights, embed)
    if "--block-size" in extra:
        assert quant["decoder"]["block_size"] == 16


def test_the_traced_exporter_stays_reachable(tiny_checkpoint, tmp_path):
    res = _build(tiny_checkpoint, tmp_path / "b", "--exporter", "torchscript", "--weights", "fp32")
    assert res.exit_code == 0, res.output
    assert "[3/4] exported decoder.onnx" in res.output
    manifest = fmt.Bundle.load(tmp_path / "b").manifest
    assert manifest["exporter"]["tool"] == "torch.onnx.export (torchscript)"


@pytest.mark.parametrize(("extra", "message"), [
    (["--exporter", "torchscript", "--weights", "nbits4"], "use --exporter streamed (the default) for nbits"),
    (["--exporter", "dynamo", "--block-size", "64"], "--block-size and --vision int8 need the str"),
    (["--weights", "fp32", "--quantize", "int8"], "--weights fp32 contradicts --quantize int8"),
    (["--quantize", "fp32", "--int8-method", "nbits8"], "--int8-method nbits8 means nothing with --quantize"),
    (["--weights", "nbits4", "--int8-method", "dynamic"], "nbits4 contradicts --int8-method dynamic"),
])
def test_contradicting_options_are_refused_naming_them(tiny_checkpoint, tmp_path, extra, message):
    res = _build(tiny_checkpoint, tmp_path / "b", *extra)
    assert res.exit_code == 2 and message in res.output and "Traceback" not in res.output
    assert not (tmp_path / "b").exists()


def test_meter_eta_is_the_rest_at_the_average_rate_and_lines_are_throttled():
    from export.progress import Meter

    now = [0.0]
    lines: list[str] = []
    meter = Meter("decoder", 10, 4_000_000_000, lines.append, every=5.0, clock=lambda: now[0])
    now[0] = 60.0
    meter.update(3, 1_000_000_000, "layer 1/4")
    assert lines == ["  decoder: 3/10 tensors, 1.00/4.00 GB, 1m00s elapsed, ETA 3m00s (layer 1/4)"]
    now[0] = 62.0
    meter.update(4, 1_500_000_000)  # 2 s after the last line: skipped
    now[0] = 80.0
    meter.update(10, 4_000_000_000)  # the last line always comes
    assert len(lines) == 2 and lines[1] == "  decoder: 10/10 tensors, 4.00/4.00 GB, 1m20s elapsed, done"


def test_consolidation_deletes_each_per_tensor_file_once_copied(tmp_path):
    """torchscript writes one file per tensor above 2 GiB; merging them must not hold the weights twice."""
    import onnx
    from onnx import helper, numpy_helper

    from export.onnx_export import consolidate_external_data

    rng = np.random.default_rng(0)
    weights = [rng.standard_normal((64, 64)).astype(np.float32) for _ in range(3)]
    inits = [numpy_helper.from_array(w, f"w{i}") for i, w in enumerate(weights)]
    nodes = [helper.make_node("MatMul", [f"y{i - 1}" if i else "x", f"w{i}"], [f"y{i}"]) for i in range(3)]
    io = [helper.make_tensor_value_info(n, onnx.TensorProto.FLOAT, [1, 64]) for n in ("x", "y2")]
    graph = helper.make_graph(nodes, "g", io[:1], io[1:], inits)
    src_dir, dst_dir = tmp_path / "src", tmp_path / "dst"
    src_dir.mkdir()
    dst_dir.mkdir()
    onnx.save_model(helper.make_model(graph), str(src_dir / "m.onnx"), save_as_external_data=True,
                    all_tensors_to_one_file=False, size_threshold=0)
    assert len(list(src_dir.iterdir())) == 4  # the graph + one file per tensor
    lines: list[str] = []
    consolidate_external_data(src_dir / "m.onnx", dst_dir / "m.onnx", delete_sources=True,
                              progress=lines.append)
    assert [p.name for p in src_dir.iterdir()] == ["m.onnx"]  # every tensor file gone
    assert sorted(p.name for p in dst_dir.iterdir()) == ["m.onnx", "m.onnx.data"]
    loaded = onnx.load(str(dst_dir / "m.onnx"))
    for i, w in enumerate(weights):
        np.testing.assert_array_equal(numpy_helper.to_array(loaded.graph.initializer[i]), w)
    assert lines[-1].startswith("  m.onnx: 3/3 tensors") and lines[-1].endswith("done")
    proto = onnx.load(str(dst_dir / "m.onnx"), load_external_data=False)
    locations = {e.value for t in proto.graph.initializer for e in t.external_data if e.key == "location"}
    assert locations == {"m.onnx.data"}


def test_verify_report_names_the_weight_format():
    from export.verify import VerifyReport

    assert VerifyReport("int8", 5, 16, weight_format="nbits4").format().startswith(
        "bundle: int8 (weights nbits4), 5 prompts")
    assert VerifyReport("fp32", 5, 16, weight_format="fp32").format().startswith("bundle: fp32, 5 prompts")
