"""How many onnxruntime intra-op threads a bundle gets when nobody says (`threads = 0`, "auto").

Measured: on small models extra threads mostly wait on each other (the reference model and the tiny
test bundles decide fastest on 1 thread of a 2-core host), while a 7B decoder's GEMMs scale (the
7B-shaped stand-in: 57.6 s a decision on 1 thread, 32.7 s on 2, an AVX2 EPYC). So: one thread for a
decoder under `LARGE_DECODER_BYTES` of weights, every physical core this process may run on above it.
`--threads N` (or `threads = N` in edge.toml) overrides.
"""

from __future__ import annotations

import os
from pathlib import Path

AUTO = 0
LARGE_DECODER_BYTES = 256 << 20  # a 0.5B int8 decoder is ~360 MB, the reference model's 6 MB


def physical_cores(cpuinfo: str | Path = "/proc/cpuinfo") -> int:
    """Physical cores this process may use: its CPU affinity, counted once per (package, core) pair
    when /proc/cpuinfo says which logical CPUs are SMT siblings."""
    try:
        allowed = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        allowed = list(range(os.cpu_count() or 1))
    cores: dict[int, tuple[str, str]] = {}
    try:
        blocks = Path(cpuinfo).read_text(encoding="utf-8", errors="replace").split("\n\n")
    except OSError:
        blocks = []
    for block in blocks:
        pairs = (line.partition(":") for line in block.splitlines())
        fields = {k.strip(): v.strip() for k, _, v in pairs}
        if "processor" in fields and "core id" in fields:
            cores[int(fields["processor"])] = (fields.get("physical id", "0"), fields["core id"])
    if not cores:
        return max(1, len(allowed))
    return max(1, len({cores.get(cpu, ("?", str(cpu))) for cpu in allowed}))


def decoder_weight_bytes(bundle_dir: str | Path) -> int:
    """Bytes of the decoder graph and its external data."""
    root = Path(bundle_dir)
    return sum(p.stat().st_size for p in (root / "decoder.onnx", root / "decoder.onnx.data") if p.is_file())


def auto_threads(bundle_dir: str | Path) -> tuple[int, str]:
    """(threads, why) for a bundle when `threads` is AUTO."""
    size = decoder_weight_bytes(bundle_dir)
    if size < LARGE_DECODER_BYTES:
        return 1, f"auto: decoder {size / 2**20:.0f} MiB < {LARGE_DECODER_BYTES >> 20} MiB: 1 thread"
    cores = physical_cores()
    return cores, f"auto: decoder {size / 2**30:.1f} GiB, {cores} physical cores"
