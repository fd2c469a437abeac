"""Execution providers: the `--providers` syntax, the bundle target check, and no silent CPU fallback.

Syntax (one place: `parse_providers`): a comma-separated list, most preferred first; each entry is a
name with optional `:key=value;key=value` options, passed to onnxruntime as that provider's options:

    cpu
    cuda:device_id=0,cpu
    tensorrt:trt_engine_cache_path=/var/lib/eyevla/trt;fp16=1,cuda,cpu
    openvino:device_type=CPU;precision=ACCURACY,cpu

Names: `cpu`, `cuda`, `tensorrt` (`trt`), `openvino` (`ov`), `dml`, `coreml`, or onnxruntime's own
(`CUDAExecutionProvider`). TensorRT's short keys `fp16`, `int8` and `cache` mean `trt_fp16_enable`,
`trt_int8_enable` and `trt_engine_cache_path` (a cache path also turns `trt_engine_cache_enable` on).
In edge.toml the same text goes in a list, one entry per provider: `providers = ["cuda:device_id=0"]`.
OpenVINO's CPU device takes `precision` FP32 or ACCURACY only (BF16 is refused, and onnxruntime then
runs the graph on its CPU EP: the placement check catches that); bf16 needs its `load_config` JSON.

Fallback: without `cpu` in the list, a node no listed provider can run is not quietly given to the
CPU. A graph whose heavy nodes (matrix products, convolutions, attention) would land on the CPU is an
error naming them; light ones (ORT keeps shape arithmetic on the CPU on purpose) are logged with their
count. With `cpu` listed the fallback is accepted, and still logged with the node count per provider.

Targets (manifest "target", `eyevla-export build --target`; docs/bundle.md, Targets): `check_target`
refuses a bundle whose target does not list the first provider, and a non-cpu bundle with no providers
given; an explicit `cpu` first runs any bundle, with a warning. `TARGET_OPS` keeps, per target, the op
types its provider has kernels for (CUDA_OPS, OPENVINO_OPS, TENSORRT_OPS): the export checks every
graph it writes against them, and CI checks the bundles (`unsupported_ops(onnx_op_types(path), t)`).
A `tensorrt` bundle's manifest holds its shape profiles (`tensorrt_profiles`); with TensorRT first,
each graph's session gets them and fp16 as TensorRT options (`with_tensorrt_options`; the user's win).
"""

from __future__ import annotations

import logging
import os
import re
import tempfile
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

CPU = "CPUExecutionProvider"
ALIASES = {
    "cpu": CPU, "cuda": "CUDAExecutionProvider", "tensorrt": "TensorrtExecutionProvider",
    "trt": "TensorrtExecutionProvider", "openvino": "OpenVINOExecutionProvider",
    "ov": "OpenVINOExecutionProvider", "dml": "DmlExecutionProvider", "coreml": "CoreMLExecutionProvider",
}
# The pip package that brings each provider (all of them install the `onnxruntime` module).
WHEELS = {
    "CUDAExecutionProvider": "onnxruntime-gpu (on a Jetson: NVIDIA's Jetson wheel)",
    "TensorrtExecutionProvider": "onnxruntime-gpu with the TensorRT libraries",
    "OpenVINOExecutionProvider": "onnxruntime-openvino",
    "DmlExecutionProvider": "onnxruntime-directml",
    "CoreMLExecutionProvider": "onnxruntime (macOS build)",
}
OPTION_ALIASES = {
    "TensorrtExecutionProvider": {"fp16": "trt_fp16_enable", "int8": "trt_int8_enable",
                                  "cache": "trt_engine_cache_path"},
}
# Bundle target (manifest "target", EXPORT7B's build --target) -> the providers that run it natively.
TARGETS = {
    "cpu": (CPU, "OpenVINOExecutionProvider"),
    "openvino": ("OpenVINOExecutionProvider", CPU),
    "cuda": ("CUDAExecutionProvider", "TensorrtExecutionProvider"),
    "tensorrt": ("TensorrtExecutionProvider",),
}
# Op types whose placement on the CPU, under an accelerator, costs most of the time.
HEAVY_OPS = frozenset({
    "MatMul", "Gemm", "Conv", "MatMulInteger", "DynamicQuantizeMatMul", "MatMulIntegerToFloat",
    "MatMulNBits", "FusedMatMul", "QGemm", "QLinearMatMul", "Attention", "MultiHeadAttention",
    "GroupQueryAttention", "ConvInteger", "Einsum",
})
SYNTAX = "NAME[:KEY=VALUE;KEY=VALUE][,NAME...], e.g. 'cuda:device_id=0,cpu'"
_log = logging.getLogger("eyevla.inference")


def log_fields(level: int, event: str, **fields: Any) -> None:
    """Log one event of this layer with its fields kept apart (`extra`), so the daemon's log handler
    writes it in its one key=value format (`edge.daemon.logs`, which this layer may not import); the
    record's own message reads `event=NAME key=value ...` for anyone else."""
    text = " ".join([f"event={event}", *(f"{k}={v}" for k, v in fields.items() if v is not None)])
    _log.log(level, text, extra={"event": event, "fields": fields})


class ProviderError(ValueError):
    """A provider list that cannot be used as asked (bad syntax, not installed, wrong bundle, fallback)."""


@dataclass(frozen=True)
class ProviderSpec:
    """One execution provider: onnxruntime's name and its options (strings, as ORT takes them)."""

    name: str
    options: Mapping[str, str] = field(default_factory=dict)

    def entry(self) -> str | tuple[str, dict[str, str]]:
        """What `onnxruntime.InferenceSession(providers=[...])` takes."""
        return (self.name, dict(self.options)) if self.options else self.name

    def text(self) -> str:
        """This entry in the `--providers` syntax."""
        short = next((k for k, v in ALIASES.items() if v == self.name), self.name)
        opts = ";".join(f"{k}={v}" for k, v in self.options.items())
        return f"{short}:{opts}" if opts else short


def _provider_name(raw: str, where: str) -> str:
    name = raw.strip()
    if not name:
        raise ProviderError(f"{where}: an empty provider name; expected {SYNTAX}")
    if name.lower() in ALIASES:
        return ALIASES[name.lower()]
    if not name.endswith("ExecutionProvider"):
        raise ProviderError(f"{where}: unknown provider {name!r}; use one of {', '.join(ALIASES)} or "
                            f"onnxruntime's full name (e.g. CUDAExecutionProvider)")
    return name


def _options(name: str, raw: str, where: str) -> dict[str, str]:
    out: dict[str, str] = {}
    aliases = OPTION_ALIASES.get(name, {})
    for item in filter(None, (p.strip() for p in raw.split(";"))):
        key, eq, value = item.partition("=")
        key, value = key.strip(), value.strip()
        if not eq or not key or not value:
            raise ProviderError(f"{where}: option {item!r} of {name} is not KEY=VALUE; expected {SYNTAX}")
        key = aliases.get(key, key)
        if key in out:
            raise ProviderError(f"{where}: option {key!r} of {name} is given twice")
        out[key] = value
    if name == "TensorrtExecutionProvider" and "trt_engine_cache_path" in out:
        out.setdefault("trt_engine_cache_enable", "1")
    return out


def parse_providers(spec: str | Sequence[Any] | None, where: str = "--providers",
                    ) -> tuple[ProviderSpec, ...]:
    """The provider list from its text (`SYNTAX`), a list of such texts, ProviderSpecs or onnxruntime's
    (name, options) pairs; () for None or empty (= the CPU).

    ProviderError (a ValueError) names `where`, the entry at fault and the fix.
    """
    if spec is None:
        return ()
    items: list[Any] = [spec] if isinstance(spec, str) else list(spec)
    out: list[ProviderSpec] = []
    for item in items:
        if isinstance(item, ProviderSpec):
            out.append(item)
            continue
        if isinstance(item, tuple) and len(item) == 2 and isinstance(item[1], Mapping):
            name = _provider_name(str(item[0]), where)  # onnxruntime's own (name, options) form
            out.append(ProviderSpec(name, {str(k): str(v) for k, v in item[1].items()}))
            continue
        if not isinstance(item, str):
            raise ProviderError(f"{where}: {item!r} is not provider text; expected {SYNTAX}")
        for part in filter(None, (p.strip() for p in item.split(","))):
            raw_name, _, raw_opts = part.partition(":")
            name = _provider_name(raw_name, where)
            out.append(ProviderSpec(name, _options(name, raw_opts, where)))
    names = [p.name for p in out]
    dup = next((n for n in names if names.count(n) > 1), None)
    if dup:
        raise ProviderError(f"{where}: {dup} is listed twice; list each provider once")
    return tuple(out)


def check_available(specs: Sequence[ProviderSpec], available: Sequence[str]) -> None:
    """ProviderError, one line, for a provider this onnxruntime build lacks: the installed ones and
    the package to install."""
    for p in specs:
        if p.name not in available:
            wheel = WHEELS.get(p.name, "the onnxruntime build that has it")
            raise ProviderError(f"execution provider {p.name} is not in this onnxruntime (installed: "
                                f"{', '.join(available)}); install {wheel} in place of onnxruntime "
                                f"(pip uninstall onnxruntime && pip install ...), or drop it from the list")


def check_target(manifest: Mapping[str, Any], specs: Sequence[ProviderSpec]) -> str:
    """The bundle's target (manifest "target", default "cpu"), checked against the first provider
    (when it is one a target names; for any other, `open_session`'s placement check decides).

    ProviderError when the bundle was built for another kind of device than the one asked for, and
    for a non-cpu bundle loaded with no providers given (the implicit CPU default). An explicit
    `cpu` first is the documented escape (parity checks, a GPU-less bench): the CPU EP has a kernel
    for every op the writers emit for any target (MatMulNBits included), so it runs, slower than a
    `cpu` bundle would; it is logged as a warning, never silent.
    """
    target = str(manifest.get("target", "cpu"))
    if target not in TARGETS:
        raise ProviderError(f"the bundle's manifest names target {target!r}, which this runtime does not "
                            f"know (known: {', '.join(TARGETS)}); update eyevla-edge or rebuild the bundle")
    primary = specs[0].name if specs else CPU
    wanted = ALIASES_BY_NAME.get(TARGETS[target][0], TARGETS[target][0])
    if not specs and CPU not in TARGETS[target]:
        raise ProviderError(f"the bundle is built for target {target!r} but no providers were given (= the "
                            f"CPU); pass --providers {wanted} (providers = [\"{wanted}\"] in edge.toml), or "
                            f"--providers cpu to run it on the CPU on purpose")
    if primary == CPU and CPU not in TARGETS[target]:
        log_fields(logging.WARNING, "target_mismatch", target=target, provider="cpu",
                   note=f"a {target} bundle on the CPU on request (correct, slower than a cpu bundle)")
        return target
    judged = {n for names in TARGETS.values() for n in names}  # others (DML, CoreML): placement decides
    if primary in judged and primary not in TARGETS[target]:
        fits = [t for t, names in TARGETS.items() if primary in names]
        fix = f"rebuild it with eyevla-export build --target {fits[0]}"
        raise ProviderError(f"the bundle is built for target {target!r} (providers: "
                            f"{', '.join(TARGETS[target])}) but {primary} was asked for; {fix}, or pass "
                            f"--providers {wanted}")
    return target


ALIASES_BY_NAME = {v: k for k, v in reversed(list(ALIASES.items()))}


# ---------------------------------------------------------------------- node placement
_PLACED = re.compile(r"placed on \[(\w+)\]\. Number of nodes: (\d+)")
_NODE = re.compile(r"VerifyEachNodeIsAssignedToAnEp\]\s{2,}(\w+) \(")


@dataclass(frozen=True)
class Placement:
    """Which provider runs how many nodes of one graph (after ORT's fusions), and the CPU's op types."""

    nodes: Mapping[str, int]
    cpu_ops: Mapping[str, int]

    @property
    def cpu_heavy(self) -> dict[str, int]:
        """The heavy op types (HEAVY_OPS) on the CPU, with their counts."""
        return {op: n for op, n in self.cpu_ops.items() if op in HEAVY_OPS}

    def text(self) -> str:
        return ", ".join(f"{ALIASES_BY_NAME.get(k, k)}={v}" for k, v in self.nodes.items())


def parse_placement(log_text: str, graph_ops: Iterable[tuple[str, str]] = ()) -> Placement:
    """The node placement from onnxruntime's verbose session log (VerifyEachNodeIsAssignedToAnEp).

    ORT lists the nodes of each provider, except when one provider has them all ("All nodes placed
    on [X]"): then, for the CPU, the op types are those of `graph_ops` (the file's nodes, pre-fusion).
    """
    nodes: dict[str, int] = {}
    cpu_ops: Counter[str] = Counter()
    current = None
    for line in log_text.splitlines():
        m = _PLACED.search(line)
        if m:
            current = m.group(1)
            nodes[current] = int(m.group(2))
            if "All nodes placed on" in line and current == CPU:
                cpu_ops.update(t for _, t in graph_ops)
            continue
        n = _NODE.search(line)
        if n and current == CPU:
            cpu_ops[n.group(1)] += 1
        elif "VerifyEachNodeIsAssignedToAnEp" not in line:
            current = None
    return Placement(nodes, dict(cpu_ops))


def _capture_stderr(make):
    """Run `make()` with file descriptor 2 sent to a temp file (ORT logs there from C++): (result, text)."""
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        saved = os.dup(2)
        os.dup2(tmp.fileno(), 2)
        try:
            result = make()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        tmp.seek(0)
        return result, tmp.read().decode("utf-8", "replace")


def _session(ort, path: Path, opts, entries: list, strict: bool):
    if strict:
        opts.add_session_config_entry("session.disable_cpu_ep_fallback", "1")
    # enable_fallback=0: never let the Python wrapper rebuild a failed session on the CPU behind our back
    sess = ort.InferenceSession(str(path), sess_options=opts, providers=entries, enable_fallback=0)
    sess.disable_fallback()
    return sess


def open_session(path: str | Path, specs: Sequence[ProviderSpec], make_options, graph: str,
                 ) -> tuple[Any, Placement]:
    """One graph's onnxruntime session on `specs` (() = CPU) with no silent CPU fallback.

    `make_options()` returns fresh SessionOptions. Returns (session, placement). ProviderError when a
    heavy node would fall back to the CPU without `cpu` in the list; its message names the counts.
    """
    import onnxruntime as ort

    path = Path(path)
    names = [p.name for p in specs]
    if not specs or names == [CPU]:
        sess = _session(ort, path, make_options(), [p.entry() for p in specs] or [CPU], strict=False)
        return sess, Placement({CPU: -1}, {})  # all on the CPU; not counted (no verbose load)
    if CPU not in names:
        quiet = make_options()
        quiet.log_severity_level = 3  # ORT would print the refusal handled below as an ERROR line
        try:
            sess = _session(ort, path, quiet, [p.entry() for p in specs], strict=True)
            return sess, Placement({names[0]: -1}, {})  # every node on the accelerator(s)
        except Exception as exc:  # ORT's own exception types
            if "fallback to CPU EP has been explicitly disabled" not in str(exc):
                raise
    # Some nodes go to the CPU: a throw-away load with ORT's verbose log says how many and which (the
    # log level stays with a session, and a verbose one logs every allocation of every run).
    opts = make_options()
    opts.log_severity_level = 0
    entries = [p.entry() for p in specs] + ([] if CPU in names else [CPU])
    probe, text = _capture_stderr(lambda: _session(ort, path, opts, entries, strict=False))
    del probe
    all_cpu = f"All nodes placed on [{CPU}]" in text
    placement = parse_placement(text, onnx_op_types(path) if all_cpu else ())
    heavy = placement.cpu_heavy
    if CPU not in names and heavy:
        ops = ", ".join(f"{n} {op}" for op, n in sorted(heavy.items()))
        raise ProviderError(f"{path.name}: {sum(heavy.values())} heavy nodes ({ops}) would run on the CPU "
                            f"under {', '.join(names)} (placement: {placement.text()}); use a bundle built "
                            f"for this provider, or add ',cpu' to the providers to accept the fallback")
    level = logging.WARNING if heavy else logging.INFO
    log_fields(level, "cpu_fallback", graph=graph, placement=placement.text(),
               cpu_heavy_nodes=sum(heavy.values()))
    return _session(ort, path, make_options(), entries, strict=False), placement


# ---------------------------------------------------------------------- TensorRT shape profiles
TRT = "TensorrtExecutionProvider"
# TensorRT builds one engine per graph for the shapes between its profile's min and max, tuned for
# opt. The range is the runtime's: its KV arena holds n_image_tokens + KV_MARGIN positions
# (runtime.py, Runtime.__init__) and a decision writes at most MAX_NEW_TOKENS (runtime.py). Opt is a
# decode step (most decoder calls) after a prompt of the image and OPT_TEXT_TOKENS of text.
KV_MARGIN, MAX_NEW_TOKENS, OPT_TEXT_TOKENS = 512, 128, 64
PROFILE_KINDS = ("min", "opt", "max")


def tensorrt_profiles(graphs: Mapping[str, Any], n_image_tokens: int) -> dict[str, dict[str, Any]]:
    """TensorRT's min/opt/max shapes for every dynamic input (named dims in the manifest's `graphs`
    record) of each graph: {file: {input: {"min": [...], "opt": [...], "max": [...]}}}.

    batch 1; seq 1 .. capacity - MAX_NEW_TOKENS (the longest prompt + forced run the arena takes);
    past 0 .. capacity - 1; past_plus_seq 1 .. capacity. Graphs with static inputs (vision) have none.
    """
    capacity = n_image_tokens + KV_MARGIN
    opt_past = n_image_tokens + OPT_TEXT_TOKENS
    dims = {"batch": (1, 1, 1), "seq": (1, 1, capacity - MAX_NEW_TOKENS),
            "past": (0, opt_past, capacity - 1), "past_plus_seq": (1, opt_past + 1, capacity)}
    out: dict[str, dict[str, Any]] = {}
    for graph, record in graphs.items():
        inputs = {}
        for name, (_dtype, shape) in record.get("inputs", {}).items():
            named = [d for d in shape if not isinstance(d, int)]
            if not named:
                continue
            unknown = sorted(set(named) - set(dims))
            if unknown:
                raise ValueError(f"{graph}: input {name} has dims {unknown} with no TensorRT range (known: "
                                 f"{', '.join(dims)}); the writer and tensorrt_profiles disagree")
            inputs[name] = {kind: [d if isinstance(d, int) else dims[d][i] for d in shape]
                            for i, kind in enumerate(PROFILE_KINDS)}
        if inputs:
            out[graph] = inputs
    return out


def tensorrt_options(manifest: Mapping[str, Any], graph: str) -> dict[str, str]:
    """The TensorRT EP options of a tensorrt bundle's `graph` (file name), from its manifest record:
    `trt_fp16_enable` (on unless the record says fp16 false) and, for a graph with dynamic inputs, the
    profiles as `trt_profile_{min,opt,max}_shapes` ("name:1x2x3,name2:..."); {} without a record."""
    record = manifest.get("tensorrt")
    if not isinstance(record, Mapping):
        return {}
    opts = {"trt_fp16_enable": "1" if record.get("fp16", True) else "0"}
    profile = record.get("profiles", {}).get(graph, {})
    for kind in PROFILE_KINDS if profile else ():
        opts[f"trt_profile_{kind}_shapes"] = ",".join(f"{name}:{'x'.join(str(d) for d in shapes[kind])}"
                                                      for name, shapes in profile.items())
    return opts


def with_tensorrt_options(specs: Sequence[ProviderSpec], manifest: Mapping[str, Any], graph: str,
                          ) -> tuple[ProviderSpec, ...]:
    """`specs` with `tensorrt_options(manifest, graph)` added to the first provider's options when it
    is TensorRT (options the user gave win; a cache path turns the engine cache on)."""
    built = tensorrt_options(manifest, graph) if specs and specs[0].name == TRT else {}
    if not built:
        return tuple(specs)
    merged = {**built, **specs[0].options}
    if "trt_engine_cache_path" in merged:
        merged.setdefault("trt_engine_cache_enable", "1")
    return (ProviderSpec(TRT, merged), *specs[1:])


# ---------------------------------------------------------------------- the CI check: op types
# CUDA EP kernels (onnxruntime docs/OperatorKernels.md, CUDAExecutionProvider), kept by op type;
# MatMulInteger is there for int8 x int8 only (DynamicQuantizeLinear, which feeds it uint8, is not).
CUDA_OPS = frozenset("""
Abs Add And ArgMax ArgMin AveragePool BatchNormalization Cast Ceil Clip Compress Concat ConcatFromSequence
ConstantOfShape Conv ConvTranspose Cos Crop CumSum DepthToSpace DequantizeLinear Div Dropout DynamicSlice
Einsum Elu Equal Erf Exp Expand EyeLike Flatten Floor GRU Gather GatherElements GatherND Gelu Gemm
GlobalAveragePool GlobalMaxPool Greater GreaterOrEqual GridSample HardSigmoid Identity If ImageScaler
InstanceNormalization IsInf IsNaN LRN LSTM LayerNormalization LeakyRelu Less LessOrEqual Log LogSoftmax
Loop MatMul MatMulInteger Max MaxPool MemcpyFromHost MemcpyToHost Min Mod Mul Neg NonZero Not OneHot Or
PRelu Pad ParametricSoftplus Pow QuantizeLinear RNN RandomNormal RandomNormalLike RandomUniform
RandomUniformLike Range Reciprocal ReduceL1 ReduceL2 ReduceLogSum ReduceLogSumExp ReduceMax ReduceMean
ReduceMin ReduceProd ReduceSum ReduceSumSquare Relu Reshape Resize ReverseSequence RoiAlign Round
ScaledTanh Scatter ScatterElements ScatterND Selu SequenceAt SequenceConstruct SequenceEmpty
SequenceErase SequenceInsert SequenceLength Shape Shrink Sigmoid Sign SimplifiedLayerNormalization Sin
Size Slice Softmax Softplus Softsign SpaceToDepth Split Sqrt Squeeze Sub Sum Tanh ThresholdedRelu Tile
TopK Transpose Trilu Unsqueeze Upsample Where Xor
com.microsoft:Attention com.microsoft:BiasAdd com.microsoft:BiasGelu com.microsoft:FastGelu
com.microsoft:FusedMatMul com.microsoft:GatherBlockQuantized com.microsoft:Gelu
com.microsoft:GroupQueryAttention com.microsoft:MatMulNBits com.microsoft:MultiHeadAttention
com.microsoft:QuickGelu com.microsoft:RotaryEmbedding com.microsoft:SkipLayerNormalization
com.microsoft:SkipSimplifiedLayerNormalization
""".split())  # noqa: SIM905 (a table, kept readable)
# TensorRT's ONNX parser (onnx-tensorrt docs/operators.md, the "Y" rows; LayerNormalization from 8.6).
# Not there: DynamicQuantizeLinear, MatMulInteger, QLinearMatMul/Conv and every com.microsoft op
# (MatMulNBits included), so the tensorrt target's weights are fp32 (TensorRT builds fp16 engines).
TENSORRT_OPS = frozenset("""
Abs Acos Acosh Add And ArgMax ArgMin Asin Asinh Atan Atanh AveragePool BatchNormalization Cast Ceil Celu
Clip Concat Constant ConstantOfShape Conv ConvTranspose Cos Cosh CumSum DepthToSpace DequantizeLinear Div
Dropout Einsum Elu Equal Erf Exp Expand EyeLike Flatten Floor GRU Gather GatherElements GatherND Gemm
GlobalAveragePool GlobalLpPool GlobalMaxPool Greater GreaterOrEqual GridSample HardSigmoid HardSwish
Identity If ImageScaler InstanceNormalization IsNaN LRN LSTM LayerNormalization LeakyRelu Less LessOrEqual
Log LogSoftmax Loop LpNormalization LpPool MatMul Max MaxPool Mean MeanVarianceNormalization Min Mod Mul
Neg NonMaxSuppression NonZero Not OneHot Or PRelu Pad ParametricSoftplus Pow QuantizeLinear RNN
RandomNormal RandomNormalLike RandomUniform RandomUniformLike Range Reciprocal ReduceL1 ReduceL2
ReduceLogSum ReduceLogSumExp ReduceMax ReduceMean ReduceMin ReduceProd ReduceSum ReduceSumSquare Relu
Reshape Resize ReverseSequence RoiAlign Round ScaledTanh Scan Scatter ScatterElements ScatterND Selu Shape
Shrink Sigmoid Sign Sin Sinh Size Slice Softmax Softplus Softsign SpaceToDepth Split Sqrt Squeeze Sub Sum
Tan Tanh ThresholdedRelu Tile TopK Transpose Trilu Unsqueeze Upsample Where Xor
""".split())  # noqa: SIM905
# OpenVINO EP (onnxruntime providers/openvino/ov_versions/data_ops.cc, supported_op_mode, 2024.4+).
# It has DynamicQuantizeLinear, MatMulInteger and MatMulNBits (every --weights), QLinearConv and
# QLinearMatMul, but not com.microsoft QGemm (the static int8 vision graph's linear layers).
OPENVINO_OPS = frozenset("""
Abs Acos Acosh Add And ArgMax ArgMin Asin Asinh Atan Atanh AveragePool BatchNormalization BitShift
BitwiseAnd BitwiseNot BitwiseOr BitwiseXor BlackmanWindow Cast CastLike Ceil Celu Clip Compress Concat
Constant ConstantOfShape Conv ConvInteger ConvTranspose Cos Cosh CumSum DFT DepthToSpace DequantizeLinear
Div Dropout DynamicQuantizeLinear Einsum Elu Equal Erf Exp Expand EyeLike Flatten Floor GRU Gather
GatherElements GatherND Gelu Gemm GlobalAveragePool GlobalLpPool GlobalMaxPool Greater GreaterOrEqual
GridSample GroupNormalization HammingWindow HardSigmoid HardSwish Hardmax Identity If ImageScaler
InstanceNormalization IsFinite IsInf IsNaN LRN LSTM LayerNormalization LeakyRelu Less LessOrEqual Log
LogSoftmax Loop LpNormalization MatMul MatMulInteger Max MaxPool MaxRoiPool Mean MeanVarianceNormalization
Min Mish Mod Mul Multinomial Neg NonMaxSuppression NonZero Not OneHot Or PRelu Pad Pow QLinearConv
QLinearMatMul QuantizeLinear RNN RandomNormal RandomNormalLike RandomUniform RandomUniformLike Range
Reciprocal ReduceL1 ReduceL2 ReduceLogSum ReduceLogSumExp ReduceMax ReduceMean ReduceMin ReduceProd
ReduceSum ReduceSumSquare Relu Reshape Resize ReverseSequence RoiAlign Round STFT Scan Scatter
ScatterElements ScatterND Selu Shape Shrink Sigmoid Sign SimplifiedLayerNormalization Sin Sinh Size Slice
Softmax Softplus Softsign SpaceToDepth Split Sqrt Squeeze Sub Sum Tan Tanh ThresholdedRelu Tile TopK
Transpose Trilu Unique Unsqueeze Upsample Where Xor
com.microsoft:Attention com.microsoft:BiasGelu com.microsoft:EmbedLayerNormalization com.microsoft:FusedGemm
com.microsoft:FusedMatMul com.microsoft:MatMulIntegerToFloat com.microsoft:MatMulNBits
com.microsoft:QLinearAdd com.microsoft:QLinearMul com.microsoft:QuickGelu
com.microsoft:SkipLayerNormalization com.microsoft:SkipSimplifiedLayerNormalization
""".split())  # noqa: SIM905
TARGET_OPS = {"cuda": CUDA_OPS, "tensorrt": TENSORRT_OPS, "openvino": OPENVINO_OPS}
# onnxruntime turns Constant nodes into initializers when it loads a graph: no provider runs them.
LOAD_TIME_OPS = frozenset({"Constant"})


def op_key(domain: str, op_type: str) -> str:
    """`op_type` for the default ONNX domain, `domain:op_type` otherwise (the keys of CUDA_OPS)."""
    return op_type if domain in ("", "ai.onnx") else f"{domain}:{op_type}"


def unsupported_ops(ops: Iterable[tuple[str, str]], target: str) -> dict[str, int]:
    """The (domain, op_type) pairs of a graph that `target`'s provider has no kernel for, counted
    (Constant nodes excepted: onnxruntime folds them into initializers at load)."""
    if target not in TARGET_OPS:
        raise ProviderError(f"no kernel list is kept for target {target!r} (kept: {', '.join(TARGET_OPS)})")
    kept = TARGET_OPS[target] | LOAD_TIME_OPS
    return dict(Counter(k for k in (op_key(d, t) for d, t in ops) if k not in kept))


def onnx_op_types(path: str | Path) -> list[tuple[str, str]]:
    """(domain, op_type) of every node of an ONNX file's main graph, read from the protobuf without
    the onnx package (the device side has none); subgraphs of If/Loop are not visited."""
    data = memoryview(Path(path).read_bytes())
    try:
        graph = next((v for f, v in _fields(data) if f == 7), None)  # ModelProto.graph
        out = []
        for f, node in _fields(graph if graph is not None else memoryview(b"")):
            if f == 1:  # GraphProto.node
                values = {k: bytes(v).decode() for k, v in _fields(node) if k in (4, 7)}
                out.append((values.get(7, ""), values.get(4, "")))  # NodeProto.domain, op_type
    except (ValueError, IndexError, UnicodeDecodeError):
        graph = None
    if graph is None:
        raise ValueError(f"{path}: not an ONNX model (no readable graph); rebuild or re-copy it")
    return out


def _varint(buf: memoryview, i: int) -> tuple[int, int]:
    shift = value = 0
    while True:
        b = buf[i]
        value |= (b & 0x7F) << shift
        i += 1
        if b < 0x80:
            return value, i
        shift += 7


def _fields(buf: memoryview):
    """(field number, bytes) of each length-delimited field of one protobuf message; others skipped."""
    i = 0
    while i < len(buf):
        key, i = _varint(buf, i)
        wire = key & 7
        if wire == 0:
            _, i = _varint(buf, i)
        elif wire == 1:
            i += 8
        elif wire == 5:
            i += 4
        elif wire == 2:
            n, i = _varint(buf, i)
            yield key >> 3, buf[i:i + n]
            i += n
        else:
            raise ValueError(f"protobuf wire type {wire} at byte {i}: not an ONNX file")
