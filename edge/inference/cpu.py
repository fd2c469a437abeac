"""What this CPU's instruction set means for a bundle's weight format, detected at run time.

onnxruntime's CPU kernels (MLAS) pick their code by ISA when they run, so the same bundle computes
differently on different CPUs. The case that matters here: int8 MatMulInteger (uint8 activations x
int8 weights) on x86 without VNNI sums pairs of products in saturating 16-bit lanes (AVX2
`vpmaddubsw`), so full-range 8-bit weights lose accuracy there, and only there. Bundles built since
7-bit weights became the default (manifest `quantization.decoder.weight_bits: 7`) are exact on every
CPU; `weight_format_advice` says so, or warns, for a given bundle on this CPU.

Speed differs by format too, and the CPU EP's int8 MatMulInteger is the fastest whole decision on
every x86 CPU measured (`bench/bench_7b.py`, 7B stand-in, 2 threads): `weight_format_speed` warns when a
bundle in another format decides on an x86 CPU.
"""

from __future__ import annotations

import platform
from dataclasses import dataclass
from pathlib import Path
from typing import Any

# /proc/cpuinfo flag -> what it gives onnxruntime's kernels
INT8_DOT_FLAGS = ("avx512_vnni", "avx_vnni", "amx_int8")
# ... and which give native bf16 arithmetic (training's autocast, export.train.precision)
BF16_FLAGS = ("avx512_bf16", "amx_bf16")


@dataclass(frozen=True)
class CpuIsa:
    """The CPU model and the ISA extensions that change which kernels onnxruntime runs."""

    model: str
    machine: str  # platform.machine(): x86_64, aarch64, ...
    flags: frozenset[str]

    @property
    def is_x86(self) -> bool:
        return self.machine in ("x86_64", "AMD64", "i686", "i386")

    @property
    def int8_dot(self) -> bool:
        """Whether int8 dot products accumulate without 16-bit saturation (VNNI/AMX on x86; Arm's
        kernels widen before adding, so they never saturate)."""
        return not self.is_x86 or any(f in self.flags for f in INT8_DOT_FLAGS)

    @property
    def bf16(self) -> bool:
        return any(f in self.flags for f in BF16_FLAGS)

    def summary(self) -> str:
        """One line: model, machine and the flags that matter, e.g. 'AMD EPYC (x86_64): avx2 fma'."""
        shown = [f for f in ("avx2", "fma", "avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_tile",
                             "amx_int8", "amx_bf16", "asimddp", "sve") if f in self.flags]
        return f"{self.model} ({self.machine}): {' '.join(shown) or 'no extensions of note'}"


def detect(cpuinfo: str | Path = "/proc/cpuinfo") -> CpuIsa:
    """This machine's CpuIsa, from /proc/cpuinfo (x86 'flags', Arm 'Features'); no flags elsewhere."""
    model, flags = platform.processor() or "unknown CPU", set()
    try:
        text = Path(cpuinfo).read_text(encoding="utf-8", errors="replace")
    except OSError:
        text = ""
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip().lower()
        if key in ("model name", "hardware", "cpu model") and value.strip():
            model = value.strip()
        elif key in ("flags", "features") and not flags:
            flags = set(value.split())
    return CpuIsa(model=model, machine=platform.machine(), flags=frozenset(flags))


def int8_weight_bits(manifest: dict[str, Any]) -> int | None:
    """The bits of an int8 bundle's MatMulInteger weights (7 or 8), None for other formats."""
    quant = manifest.get("quantization", {})
    decoder = quant.get("decoder")
    fmt = quant.get("weight_format") or ("int8" if quant.get("mode") == "int8" else "fp32")
    if fmt != "int8" or not isinstance(decoder, dict) or "MatMulNBits" in str(decoder.get("method", "")):
        return None
    if "weight_bits" in decoder:
        return int(decoder["weight_bits"])
    return 7 if decoder.get("reduce_range") else 8  # bundles from before the record: full range


def weight_format_advice(manifest: dict[str, Any], isa: CpuIsa) -> tuple[str, str]:
    """("ok" | "warn", one line) on how accurate this bundle's decoder weights are on `isa`."""
    bits = int8_weight_bits(manifest)
    if bits is None:
        fmt = manifest.get("quantization", {}).get("weight_format", "fp32")
        return "ok", f"weights {fmt}: no CPU-dependent saturation (accurate on every CPU)"
    if bits <= 7:
        return "ok", "weights int8 (7-bit): exact integer sums on every CPU"
    if isa.int8_dot:
        return "ok", "weights int8 (8-bit): exact on this CPU (VNNI/AMX), but not on AVX2-only CPUs"
    return "warn", ("weights int8 (8-bit, full range) on a CPU without VNNI: onnxruntime's AVX2 kernel "
                    "saturates and decisions get less accurate; rebuild the bundle with this version's "
                    "`eyevla-export build` (7-bit int8 weights) or use --weights nbits8")


# Below this decoder width (the reference model: 192) the format's speed is measured per bundle
# instead (scripts/ship-reference-model picks the reference bundle's by its decision time).
LARGE_HIDDEN = 1024
# 7B stand-in decision time at 2 threads relative to the int8 bundle's, measured side by side
# (bench/bench_7b.py): on an AVX2-only EPYC (Zen 2) and an AVX-512 VNNI EPYC (Zen 4).
SLOWER_THAN_INT8 = {"nbits4": "1.05x on an AVX2 EPYC, 1.66x on an AVX-512 VNNI EPYC",
                    "nbits8": "1.94x on an AVX2 EPYC"}


def weight_format_speed(manifest: dict[str, Any], isa: CpuIsa) -> tuple[str, str] | None:
    """("warn", one line) when this bundle's decoder format decides slower than int8 would on this
    CPU's onnxruntime CPU kernels (x86, measured); None when there is nothing to say."""
    fmt = manifest.get("quantization", {}).get("weight_format")
    if fmt not in SLOWER_THAN_INT8 or not isa.is_x86:
        return None
    if int(manifest.get("text", {}).get("hidden_size", LARGE_HIDDEN)) < LARGE_HIDDEN:
        return None  # measured at 7B; a small decoder's matmuls are a small share of its decision
    return "warn", (f"weights {fmt} on an x86 CPU: onnxruntime's MatMulNBits prefill is slower than int8's "
                    f"MatMulInteger here (a 7B decision takes {SLOWER_THAN_INT8[fmt]} the int8 bundle's "
                    f"time); for the CPU, build with --target cpu (int8, 7-bit weights)")
