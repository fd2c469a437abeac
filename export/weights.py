"""Weight formats of the streamed export: how each linear layer and the embedding table are stored.

Decoder linear layers (`W [N, K]` as Hugging Face stores them, `y = x @ W.T + b`), chosen at build time
and recorded in the manifest's `quantization.weight_format`:
- `fp32`: MatMul with `W.T`.
- `int8`: the default int8 of the traced export, written directly: int8 per output channel, activations
  quantized per tensor at run time (DynamicQuantizeLinear + MatMulInteger), as
  `onnxruntime.quantization.quantize_dynamic(per_channel=True, reduce_range=True)` emits it: the weights
  use 7 bits (-63..63, INT8_WEIGHT_BITS), so the result is the same on every CPU (see below).
- `nbits8` / `nbits4`: weight-only com.microsoft MatMulNBits, symmetric, one fp32 scale per `block_size`
  weights along K (zero point implied: 2^(bits-1)); accuracy_level 4 (int8 compute per block).
Embedding table (`E [V, H]`): `fp32`; `int8` per row (int8 rows + one scale a row); `int4` per block of
`block_size` along H (two values a byte, low nibble first). Both are a Gather of the quantized rows and
their scales, dequantized after the lookup, with standard ONNX ops only.

Every quantizer works on a few thousand rows at a time, so its temporaries stay small.
"""

from __future__ import annotations

import numpy as np

from edge.inference.bundle import quantize_rows_int8
from export.onnx_writer import GraphWriter

LINEAR_FORMATS = ("fp32", "int8", "nbits8", "nbits4")
EMBED_FORMATS = ("fp32", "int8", "int4")
DEFAULT_BLOCK = 32
# MatMulInteger multiplies uint8 activations by int8 weights. On x86 CPUs without VNNI (AVX2 only: many
# NUC-class and AMD parts) onnxruntime's MLAS kernel sums pairs of products in saturating 16-bit lanes
# (vpmaddubsw): 255 * 127 * 2 overflows int16, so full-range weights lose accuracy on those CPUs only.
# With 7-bit weights a pair is at most 255 * 63 * 2 = 32130 < 32767: exact on AVX2, VNNI and AMX alike.
# Measured on an AVX2-only AMD EPYC (bench/bench_int8_formats.py): as fast as 8-bit weights, the
# saturation error gone; weight rounding error doubles, which the activations' per-tensor quantization
# dwarfs.
INT8_WEIGHT_BITS = 7
ROWS = 2048  # rows quantized per step


def check_block_size(block_size: int) -> None:
    """MatMulNBits wants a power of two from 16 up."""
    if block_size < 16 or block_size & (block_size - 1):
        raise ValueError(f"block size {block_size} must be a power of two >= 16 (e.g. 32, 64, 128)")


# ---------------------------------------------------------------------------- quantizers (numpy)
def quantize_per_channel_int8(w: np.ndarray, bits: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """W [N, K] -> (q int8 [N, K], scale float32 [N]), symmetric: W ~ q * scale[:, None] (the same
    per-row rule as the bundle's lm_head, `ROWS` rows at a time; `bits` 7 or 8)."""
    return quantize_rows_int8(w, chunk_rows=ROWS, bits=bits)


def quantize_blocks(w: np.ndarray, bits: int, block_size: int) -> tuple[np.ndarray, np.ndarray]:
    """W [N, K] -> (unsigned codes uint8 [N, n_blocks, block_size], scale float32 [N, n_blocks]).

    Symmetric per block of `block_size` along K (K zero-padded to whole blocks):
    W ~ (code - 2^(bits-1)) * scale."""
    n, k = w.shape
    n_blocks = -(-k // block_size)
    top = (1 << (bits - 1)) - 1  # 7 or 127: symmetric range, the code 0 stays unused
    codes = np.empty((n, n_blocks, block_size), dtype=np.uint8)
    scale = np.empty((n, n_blocks), dtype=np.float32)
    for s in range(0, n, ROWS):
        rows = w[s:s + ROWS]
        if k % block_size:
            rows = np.pad(rows, ((0, 0), (0, n_blocks * block_size - k)))
        blocks = rows.reshape(rows.shape[0], n_blocks, block_size)
        peak = np.abs(blocks).max(axis=2)
        sc = np.where(peak > 0, peak / top, 1.0).astype(np.float32)
        q = np.clip(np.rint(blocks / sc[:, :, None]), -top, top) + (1 << (bits - 1))
        codes[s:s + ROWS] = q.astype(np.uint8)
        scale[s:s + ROWS] = sc
    return codes, scale


def pack_nibbles(codes: np.ndarray) -> np.ndarray:
    """uint8 4-bit codes [..., 2m] -> bytes [..., m]: element 2i in the low nibble, 2i+1 in the high."""
    return (codes[..., 0::2] | (codes[..., 1::2] << 4)).astype(np.uint8)


def dequantize_blocks(codes: np.ndarray, scale: np.ndarray, bits: int, k: int) -> np.ndarray:
    """The float32 W [N, K] that `quantize_blocks` codes stand for (tests and error figures)."""
    w = (codes.astype(np.float32) - (1 << (bits - 1))) * scale[:, :, None]
    return w.reshape(w.shape[0], -1)[:, :k]


# ---------------------------------------------------------------------------- graph emitters
def emit_linear(g: GraphWriter, x: str, w: np.ndarray, bias: np.ndarray | None, name: str, fmt: str,
                block_size: int = DEFAULT_BLOCK, accuracy_level: int = 4) -> str:
    """Nodes computing `x @ w.T (+ bias)` with `w` stored in `fmt`; returns the output name.

    accuracy_level (MatMulNBits): 4 quantizes the activations to int8 per block (fast); 0 computes
    in fp32 (exact against the dequantized weights: the tests check the packing with it)."""
    n, k = w.shape
    if fmt == "fp32":
        y = g.op("MatMul", [x, g.weight(f"{name}.weight", np.ascontiguousarray(w.T))])
    elif fmt == "int8":
        q, scale = quantize_per_channel_int8(w, bits=INT8_WEIGHT_BITS)
        wq = g.weight(f"{name}.weight_quantized", np.ascontiguousarray(q.T))
        wzp = g.weight(f"{name}.weight_zero_point", np.zeros(n, dtype=np.int8))
        ws = g.weight(f"{name}.weight_scale", scale)
        xq, xs, xzp = g.op("DynamicQuantizeLinear", [x], outputs=3)
        acc = g.op("MatMulInteger", [xq, wq, xzp, wzp])
        y = g.op("Mul", [g.op("Cast", [acc], to=1), g.op("Mul", [xs, ws])])
    elif fmt in ("nbits8", "nbits4"):
        bits = 8 if fmt == "nbits8" else 4
        codes, scale = quantize_blocks(w, bits, block_size)
        packed = pack_nibbles(codes) if bits == 4 else codes
        wb = g.weight(f"{name}.weight_Q{bits}", packed)
        ws = g.weight(f"{name}.weight_scales", scale.reshape(-1))
        y = g.op("MatMulNBits", [x, wb, ws], domain="com.microsoft", K=k, N=n, bits=bits,
                 block_size=block_size, accuracy_level=accuracy_level)
    else:
        raise ValueError(f"weight format {fmt!r} is not one of {LINEAR_FORMATS}")
    if bias is not None:
        y = g.op("Add", [y, g.weight(f"{name}.bias", bias.astype(np.float32))])
    return y


def emit_embedding(g: GraphWriter, ids: str, table_rows, n_rows: int, hidden: int, fmt: str,
                   block_size: int = DEFAULT_BLOCK) -> str:
    """Nodes looking `ids` up in the table [n_rows, hidden]; returns the float32 embeddings' name.

    `table_rows(rows: slice)` returns float32 rows of the table, so a multi-GB table is quantized
    and written in pieces (written as one initializer: the pieces go to the data file back to back)."""
    if fmt == "fp32":
        return g.op("Gather", [_chunked_weight(g, "embed_tokens.weight", table_rows, n_rows,
                                               lambda r: r), ids], axis=0)
    if fmt == "int8":
        scales: list[np.ndarray] = []

        def q8(rows):
            q, s = quantize_per_channel_int8(rows)
            scales.append(s)
            return q
        table = _chunked_weight(g, "embed_tokens.weight_int8", table_rows, n_rows, q8)
        scale = g.weight("embed_tokens.row_scale", np.concatenate(scales)[:, None])
        rows = g.op("Cast", [g.op("Gather", [table, ids], axis=0)], to=1)
        return g.op("Mul", [rows, g.op("Gather", [scale, ids], axis=0)])
    if fmt == "int4":
        check_block_size(block_size)
        if hidden % block_size:
            raise ValueError(f"int4 embedding: hidden size {hidden} is not a multiple of block {block_size}")
        scales = []

        def q4(rows):
            codes, s = quantize_blocks(rows, 4, block_size)
            scales.append(s)
            return pack_nibbles(codes.reshape(rows.shape[0], hidden))
        table = _chunked_weight(g, "embed_tokens.weight_int4", table_rows, n_rows, q4)
        scale = g.weight("embed_tokens.block_scale", np.concatenate(scales))
        packed = g.op("Cast", [g.op("Gather", [table, ids], axis=0)], to=6)  # uint8 -> int32
        high = g.op("Div", [packed, g.const(16, np.int32)])
        low = g.op("Sub", [packed, g.op("Mul", [high, g.const(16, np.int32)])])
        pairs = g.op("Concat", [g.op("Unsqueeze", [low, g.const([-1])]),
                                g.op("Unsqueeze", [high, g.const([-1])])], axis=-1)
        codes = g.op("Sub", [g.op("Cast", [pairs], to=1), g.const(8.0, np.float32)])
        blocks = g.op("Reshape", [codes, g.const([0, 0, hidden // block_size, block_size])])
        scaled = g.op("Mul", [blocks, g.op("Unsqueeze", [g.op("Gather", [scale, ids], axis=0),
                                                         g.const([-1])])])
        return g.op("Reshape", [scaled, g.const([0, 0, hidden])])
    raise ValueError(f"embedding format {fmt!r} is not one of {EMBED_FORMATS}")


def _chunked_weight(g: GraphWriter, name: str, table_rows, n_rows: int, convert) -> str:
    """One initializer written piece by piece: `convert(table_rows(slice))` for ROWS-row slices."""
    first = np.ascontiguousarray(convert(table_rows(slice(0, min(ROWS, n_rows)))))
    g.weight(name, first)  # the initializer starts, aligned, with the first piece
    tensor = g.initializers[-1]
    total = first.nbytes
    for s in range(ROWS, n_rows, ROWS):
        piece = np.ascontiguousarray(convert(table_rows(slice(s, min(s + ROWS, n_rows)))))
        g.append_bytes(piece)  # right behind the previous piece: one contiguous tensor
        total += piece.nbytes
    del tensor.dims[:]
    tensor.dims.extend([n_rows, *first.shape[1:]])
    for entry in tensor.external_data:
        if entry.key == "length":
            entry.value = str(total)
    return name
