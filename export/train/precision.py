"""The training arithmetic: bf16 autocast where the CPU computes bf16 natively, fp32 elsewhere.

`--precision auto` (the default) reads the CPU's flags at run time, never assumes them: `avx512_bf16` (AMD
Zen 4 and later, Intel Cooper Lake and later) or `amx_bf16` (Intel Sapphire Rapids and later) give bf16
autocast, anything else fp32 (an AVX2-only CPU emulates bf16 and would be slower than fp32). Under bf16
the matrix products of the forward pass run in bf16 while the weights, the optimizer's moments, the
gradients' accumulation and every loss stay fp32 (torch's CPU autocast lists); the held-out eval decodes
in fp32, as the exported model does. Measured on a 2-core AMD EPYC (avx512_bf16, no AMX), batch 16, one
thread: see `bench/bench_train.py`.
"""

from __future__ import annotations

import contextlib

from edge.inference.cpu import BF16_FLAGS, detect

PRECISIONS = ("auto", "fp32", "bf16")


def resolve_precision(requested: str, device: str, flags: set[str] | None = None) -> tuple[str, str]:
    """(the precision to train in, why): `auto` picks bf16 where the device computes it natively."""
    if requested not in PRECISIONS:
        raise ValueError(f"--precision {requested!r} is unknown; use one of {PRECISIONS}")
    if device.startswith("cuda"):
        if requested != "auto":
            return requested, "as asked"
        import torch

        native = torch.cuda.is_bf16_supported()
        return ("bf16", "the GPU computes bf16") if native else ("fp32", "the GPU has no bf16")
    flags = detect().flags if flags is None else flags
    native = [f for f in BF16_FLAGS if f in flags]
    if requested == "auto":
        if native:
            return "bf16", f"the CPU has {'/'.join(native)}"
        return "fp32", "the CPU has neither avx512_bf16 nor amx_bf16"
    if requested == "bf16" and not native:
        return "bf16", "as asked, though the CPU has neither avx512_bf16 nor amx_bf16 (emulated: slow)"
    return requested, "as asked"


def autocast(precision: str, device: str):
    """The context the forward pass and the losses run in: bf16 autocast, or nothing for fp32."""
    if precision != "bf16":
        return contextlib.nullcontext()
    import torch

    return torch.autocast("cuda" if device.startswith("cuda") else "cpu", dtype=torch.bfloat16)


def cpu_name(cpuinfo: str = "/proc/cpuinfo") -> str:
    """The CPU's model and which of AVX2 / AVX-512 / VNNI / bf16 it has, as a sitting's log records it."""
    isa = detect(cpuinfo)
    extras = [f for f in ("avx2", "avx512f", "avx512_vnni", "avx512_bf16", "amx_bf16") if f in isa.flags]
    return f"{isa.model} ({', '.join(extras) or 'no AVX2'})"
