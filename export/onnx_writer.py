"""An ONNX graph written node by node, its weights streamed to one external data file as they come.

`GraphWriter(path)` opens `path.name + ".data"`; `weight(name, array)` appends the array's bytes there
at once (64-byte aligned) and keeps only a TensorProto that points at them, so a graph of any size is
built holding one weight at a time. `op(...)` adds a node and returns its output name(s);
`finish(inputs, outputs)` writes the graph's protobuf (a few MB even for a 7B decoder).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

ALIGN = 64  # byte alignment of each weight in the data file (onnxruntime memory-maps it)


class GraphWriter:
    """Build one ONNX graph; see the module doc. Use as a context manager or call `finish`/`close`."""

    def __init__(self, path: Path, opset: int = 17):
        self.path = Path(path)
        self.data_name = self.path.name + ".data"
        self.opset = opset
        self._fh = open(self.path.parent / self.data_name, "wb")  # noqa: SIM115 - closed by finish/close
        self.nodes: list = []
        self.initializers: list = []
        self.bytes_written = 0
        self.tensors_written = 0
        self._names: dict[str, int] = {}
        self._consts: dict[tuple, str] = {}
        self.uses_ms_domain = False

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()

    def __enter__(self) -> GraphWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def fresh(self, hint: str) -> str:
        """A new unique value name starting with `hint`."""
        n = self._names.get(hint, 0)
        self._names[hint] = n + 1
        return hint if n == 0 else f"{hint}_{n}"

    def weight(self, name: str, array: np.ndarray) -> str:
        """Append `array` to the data file now; the graph gets an initializer `name` pointing at it."""
        from onnx import TensorProto, helper

        arr = np.ascontiguousarray(array)
        pad = -self._fh.tell() % ALIGN
        if pad:
            self._fh.write(b"\0" * pad)
        offset = self._fh.tell()
        self._fh.write(memoryview(arr).cast("B") if arr.size else b"")
        tensor = TensorProto(name=name, data_type=helper.np_dtype_to_tensor_dtype(arr.dtype),
                             dims=list(arr.shape), data_location=TensorProto.EXTERNAL)
        refs = (("location", self.data_name), ("offset", str(offset)), ("length", str(arr.nbytes)))
        for key, value in refs:
            entry = tensor.external_data.add()
            entry.key, entry.value = key, value
        self.initializers.append(tensor)
        self.bytes_written += arr.nbytes
        self.tensors_written += 1
        return name

    def append_bytes(self, array: np.ndarray) -> None:
        """Continue the last weight with more rows (see export/weights.py's chunked tables)."""
        arr = np.ascontiguousarray(array)
        self._fh.write(memoryview(arr).cast("B"))
        self.bytes_written += arr.nbytes

    def const(self, value, dtype=np.int64) -> str:
        """A small constant (shape vector, scalar) inside the protobuf; equal constants are shared."""
        from onnx import numpy_helper

        arr = np.asarray(value, dtype=dtype)
        key = (arr.dtype.str, arr.shape, arr.tobytes())
        if key not in self._consts:
            name = self.fresh("const")
            self.initializers.append(numpy_helper.from_array(arr, name))
            self._consts[key] = name
        return self._consts[key]

    def op(self, op_type: str, inputs: list[str], outputs: int | list[str] = 1, domain: str = "",
           **attrs) -> str | list[str]:
        """Add a node; returns its output name (or the list, for several outputs)."""
        from onnx import helper

        if isinstance(outputs, list):
            names = outputs
        else:
            names = [self.fresh(op_type.lower()) for _ in range(outputs)]
        self.nodes.append(helper.make_node(op_type, inputs, names, name=self.fresh(f"n_{op_type}"),
                                           domain=domain or None, **attrs))
        self.uses_ms_domain |= domain == "com.microsoft"
        return names[0] if len(names) == 1 else names

    def finish(self, inputs: list, outputs: list, graph_name: str) -> None:
        """Write the protobuf next to the data file (inputs/outputs: onnx ValueInfoProtos)."""
        import onnx
        from onnx import helper

        self.close()
        graph = helper.make_graph(self.nodes, graph_name, inputs, outputs, initializer=self.initializers)
        opsets = [helper.make_opsetid("", self.opset)]
        if self.uses_ms_domain:
            opsets.append(helper.make_opsetid("com.microsoft", 1))
        model = helper.make_model(graph, opset_imports=opsets, producer_name="eyevla-export (streamed)")
        model.ir_version = 8
        with open(self.path, "wb") as fh:
            fh.write(model.SerializeToString())
        onnx.checker.check_model(str(self.path))  # by path: the checker does not load the weights


def value_info(name: str, dtype, shape: list) -> object:
    """An ONNX graph input/output declaration (shape entries: int or a symbolic name)."""
    from onnx import helper

    return helper.make_tensor_value_info(name, helper.np_dtype_to_tensor_dtype(np.dtype(dtype)), shape)
