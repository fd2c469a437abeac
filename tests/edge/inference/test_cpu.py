"""The CPU's ISA as onnxruntime's kernels see it, and what it means for a bundle's int8 weights."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
from onnx import numpy_helper

from edge.inference import cpu

AVX2_ONLY = "processor\t: 0\nmodel name\t: AMD EPYC 7B12\nflags\t\t: fpu sse avx2 fma bmi2\n\n"
XEON = ("model name\t: Intel(R) Xeon(R) Platinum 8488C\n"
        "flags\t\t: avx2 avx512f avx512_vnni amx_int8 amx_tile\n")


@pytest.fixture
def isa(tmp_path):
    def make(text: str) -> cpu.CpuIsa:
        path = tmp_path / "cpuinfo"
        path.write_text(text)
        return cpu.detect(path)
    return make


def test_detect_reads_model_and_flags(isa):
    amd, xeon = isa(AVX2_ONLY), isa(XEON)
    assert amd.model == "AMD EPYC 7B12" and "avx2" in amd.flags
    if amd.is_x86:  # on an Arm machine every CPU counts as saturation-free
        assert not amd.int8_dot
    assert xeon.int8_dot and "avx512_vnni" in xeon.summary()
    assert cpu.detect("/nonexistent").flags == frozenset()


def test_detect_takes_the_first_cpus_flags_and_arms_features(isa):
    """Training's `--precision auto` decides bf16 on these flags (export.train.precision)."""
    two = isa("processor\t: 0\nflags\t\t: fpu avx2 avx512_bf16\n\nprocessor\t: 1\nflags : other\n")
    assert two.flags == {"fpu", "avx2", "avx512_bf16"} and two.bf16
    arm = isa("processor : 0\nFeatures : fp asimd bf16\n")
    assert arm.flags == {"fp", "asimd", "bf16"} and not arm.bf16  # Arm's bf16 is not autocast's fast path
    assert not isa(AVX2_ONLY).bf16 and not isa("nothing here").flags


def _manifest(decoder) -> dict:
    return {"quantization": {"mode": "int8", "weight_format": "int8", "decoder": decoder}}


def test_full_range_int8_weights_warn_only_where_they_saturate(isa):
    old = _manifest({"method": "onnxruntime.quantization.quantize_dynamic", "weight_type": "QInt8"})
    new = _manifest({"method": "DynamicQuantizeLinear + MatMulInteger (written directly)", "weight_bits": 7})
    nbits = {"quantization": {"mode": "int8", "weight_format": "nbits8",
                              "decoder": {"method": "com.microsoft MatMulNBits (written directly)"}}}
    amd, xeon = isa(AVX2_ONLY), isa(XEON)
    assert cpu.int8_weight_bits(old) == 8 and cpu.int8_weight_bits(new) == 7
    assert cpu.int8_weight_bits(nbits) is None
    if amd.is_x86:
        level, line = cpu.weight_format_advice(old, amd)
        assert level == "warn" and "saturates" in line and "rebuild" in line
    assert cpu.weight_format_advice(old, xeon)[0] == "ok"
    assert cpu.weight_format_advice(new, amd)[0] == "ok" and cpu.weight_format_advice(nbits, amd)[0] == "ok"


def test_formats_slower_than_int8_on_x86_are_named(isa):
    amd, xeon = isa(AVX2_ONLY), isa(XEON)
    nbits4 = {"quantization": {"weight_format": "nbits4"}}
    int8 = {"quantization": {"weight_format": "int8"}}
    if amd.is_x86:
        level, line = cpu.weight_format_speed(nbits4, amd)
        assert level == "warn" and "nbits4" in line and "--target cpu" in line
        assert cpu.weight_format_speed({"quantization": {"weight_format": "nbits8"}}, xeon)[0] == "warn"
        small = {"quantization": {"weight_format": "nbits8"}, "text": {"hidden_size": 192}}
        assert cpu.weight_format_speed(small, amd) is None  # the reference model's: measured when shipped
        large = {"quantization": {"weight_format": "nbits8"}, "text": {"hidden_size": 3584}}
        assert cpu.weight_format_speed(large, amd)[0] == "warn"
    assert cpu.weight_format_speed(int8, amd) is None and cpu.weight_format_speed({}, xeon) is None
    arm = cpu.CpuIsa(model="Cortex-A78AE", machine="aarch64", flags=frozenset())
    assert cpu.weight_format_speed(nbits4, arm) is None  # not measured there: nothing claimed


def test_int8_bundles_carry_7_bit_weights_from_both_writers(tiny_bundle_int8, tiny_checkpoint, tmp_path):
    from export.stream_export import build_bundle_streamed

    streamed = build_bundle_streamed(tiny_checkpoint, tmp_path / "s", weights="int8", image_size=(224, 168))
    for bundle in (tiny_bundle_int8, streamed):
        manifest = json.loads((bundle / "manifest.json").read_text())
        assert cpu.int8_weight_bits(manifest) == 7
        model = onnx.load(str(bundle / "decoder.onnx"))
        int8 = [numpy_helper.to_array(t) for t in model.graph.initializer
                if t.data_type == onnx.TensorProto.INT8]
        weights = [w for w in int8 if w.ndim == 2]
        assert weights, "no int8 weight matrices found"
        peak = max(int(np.abs(w.astype(np.int32)).max()) for w in weights)
        assert 32 <= peak <= 64, peak  # 7-bit: 255 * 64 * 2 fits an int16 lane, no saturation
