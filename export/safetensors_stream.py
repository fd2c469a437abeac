"""Read a Hugging Face checkpoint's safetensors one tensor (or a few rows) at a time, as float32.

`Checkpoint tensors` are located through `model.safetensors.index.json` (sharded) or the single
`model.safetensors`; each file's JSON header gives dtype, shape and byte offsets. A read copies just
that tensor's bytes with one positioned read (bf16 stays bf16 until then) and widens it to float32,
so memory holds one tensor at a time, whatever the checkpoint's size. Positioned reads rather than
a memory map: the mapped pages of every tensor touched would count in the process's RSS.
"""

from __future__ import annotations

import json
import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

_DTYPES = {"BF16": (np.uint16, 2), "F16": (np.float16, 2), "F32": (np.float32, 4)}


class CheckpointFormatError(ValueError):
    """A safetensors file or index that cannot be read: the message names the file and the fix."""


@dataclass(frozen=True)
class TensorInfo:
    """Where one tensor lies: file, dtype, shape, absolute byte offset and length."""

    file: Path
    dtype: str
    shape: tuple[int, ...]
    offset: int
    nbytes: int


def _read_header(path: Path) -> dict[str, TensorInfo]:
    try:
        with open(path, "rb") as fh:
            (size,) = struct.unpack("<Q", fh.read(8))
            header = json.loads(fh.read(size))
    except (OSError, struct.error, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointFormatError(f"{path}: not a readable safetensors file ({exc}); download it again"
                                    ) from exc
    out = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        if info["dtype"] not in _DTYPES:
            raise CheckpointFormatError(f"{path}: tensor {name} is {info['dtype']}; the streaming exporter "
                                        f"reads {sorted(_DTYPES)} only")
        begin, end = info["data_offsets"]
        out[name] = TensorInfo(path, info["dtype"], tuple(info["shape"]), 8 + size + begin, end - begin)
    return out


class SafetensorsReader:
    """All tensors of a checkpoint directory by name; `read(name)` returns float32 numpy."""

    def __init__(self, model_dir: str | Path):
        root = Path(model_dir)
        index = root / "model.safetensors.index.json"
        if index.is_file():
            try:
                files = sorted(set(json.loads(index.read_text(encoding="utf-8"))["weight_map"].values()))
            except (json.JSONDecodeError, KeyError, AttributeError) as exc:
                raise CheckpointFormatError(f"{index}: no readable weight_map ({exc})") from exc
        elif (root / "model.safetensors").is_file():
            files = ["model.safetensors"]
        else:
            raise CheckpointFormatError(f"{root}: no model.safetensors(.index.json); the streaming exporter "
                                        f"reads safetensors checkpoints (save with safe_serialization=True)")
        self.tensors: dict[str, TensorInfo] = {}
        for name in files:
            if not (root / name).is_file():
                raise CheckpointFormatError(f"{root / name}: listed in the index but missing; download the "
                                            f"checkpoint again")
            self.tensors.update(_read_header(root / name))
        self.bytes_read = 0  # as stored (bf16: 2 a weight), for the progress lines
        self.tensors_read = 0  # whole-tensor reads

    def total_bytes(self, names) -> int:
        """Stored bytes of the tensors `names` (what reading them all adds to `bytes_read`)."""
        return sum(self.info(n).nbytes for n in names)

    def __contains__(self, name: str) -> bool:
        return name in self.tensors

    def info(self, name: str) -> TensorInfo:
        try:
            return self.tensors[name]
        except KeyError:
            raise CheckpointFormatError(f"the checkpoint has no tensor {name}; is it a Qwen2.5-VL "
                                        f"checkpoint?") from None

    def read(self, name: str, rows: slice | None = None) -> np.ndarray:
        """Tensor `name` (or rows `rows` of its first axis) as a new float32 array."""
        info = self.info(name)
        np_dtype, width = _DTYPES[info.dtype]
        shape = list(info.shape)
        offset, count = info.offset, int(np.prod(shape))
        if rows is not None:
            start, stop, _ = rows.indices(shape[0])
            row = count // max(shape[0], 1)
            offset += start * row * width
            count = (stop - start) * row
            shape[0] = stop - start
        raw = np.empty(count, dtype=np_dtype)
        with open(info.file, "rb") as fh:
            got = os.preadv(fh.fileno(), [memoryview(raw).cast("B")], offset) if count else 0
        if got != count * width:
            raise CheckpointFormatError(f"{info.file}: ends inside tensor {name}; download it again")
        self.bytes_read += got
        self.tensors_read += rows is None
        if info.dtype == "BF16":  # bf16 is the top half of a float32
            return (raw.astype(np.uint32) << 16).view(np.float32).reshape(shape)
        return raw.astype(np.float32, copy=False).reshape(shape)
