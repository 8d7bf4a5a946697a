"""A small ONNX graph builder: one method per node, constants de-duplicated.

Values are referred to by name (``str``). Batch tensors carry the batch
size ``N`` as their first axis; every constant is float64 unless it is a
shape or an index (int64).
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

__all__ = ["GraphBuilder", "OPSET", "IR_VERSION"]

#: The pinned operator set (ONNX 1.12+, onnxruntime 1.13+).
OPSET = 17
#: IR version of that opset (readable by every onnxruntime that runs opset 17).
IR_VERSION = 8


class GraphBuilder:
    """Collects nodes and initialisers; :meth:`model` makes the ``ModelProto``."""

    def __init__(self, name: str):
        self.name = name
        self.nodes: list = []
        self._inits: list = []
        self._const_names: dict = {}
        self._n = 0

    # -- values -----------------------------------------------------------------
    def _fresh(self, stem: str) -> str:
        self._n += 1
        return f"{stem}_{self._n}"

    def const(self, value, *, dtype=np.float64) -> str:
        """A constant tensor (initialiser); equal constants share one initialiser."""
        a = np.ascontiguousarray(np.asarray(value, dtype=dtype))
        key = (a.dtype.str, a.shape, a.tobytes())
        name = self._const_names.get(key)
        if name is None:
            name = f"const_{len(self._inits)}"
            self._inits.append(numpy_helper.from_array(a, name))
            self._const_names[key] = name
        return name

    def ints(self, values) -> str:
        """An int64 constant (shapes, axes, indices)."""
        return self.const(values, dtype=np.int64)

    def op(self, op_type: str, *inputs: str, n_out: int = 1, name: str | None = None, **attrs):
        """Append a node; returns its output name (or a tuple of ``n_out`` names)."""
        stem = name or op_type.lower()
        outs = [self._fresh(stem) for _ in range(n_out)]
        self.nodes.append(helper.make_node(op_type, list(inputs), outs, name=f"{outs[0]}_node", **attrs))
        return outs[0] if n_out == 1 else tuple(outs)

    # -- common shapes of nodes ---------------------------------------------------------
    def reshape(self, x: str, shape) -> str:
        """``Reshape`` to ``shape`` (``0`` copies the input's dimension, e.g. the batch)."""
        return self.op("Reshape", x, self.ints(shape))

    def slice(self, x: str, axes, starts, ends) -> str:
        return self.op("Slice", x, self.ints(starts), self.ints(ends), self.ints(axes))

    def matmul(self, a: str, b: str) -> str:
        return self.op("MatMul", a, b)

    def rename(self, x: str, name: str) -> str:
        """An ``Identity`` node giving ``x`` the graph-output name ``name``."""
        self.nodes.append(helper.make_node("Identity", [x], [name], name=f"{name}_node"))
        return name

    # -- the model ----------------------------------------------------------------
    def op_counts(self) -> Counter:
        return Counter(n.op_type for n in self.nodes)

    def model(self, *, inputs, outputs, metadata: dict, doc: str = "") -> onnx.ModelProto:
        """The model; ``inputs`` / ``outputs`` are ``(name, shape)`` pairs of float64 tensors."""
        graph = helper.make_graph(
            self.nodes,
            self.name,
            [helper.make_tensor_value_info(n, TensorProto.DOUBLE, s) for n, s in inputs],
            [helper.make_tensor_value_info(n, TensorProto.DOUBLE, s) for n, s in outputs],
            initializer=self._inits,
        )
        model = helper.make_model(
            graph,
            opset_imports=[helper.make_opsetid("", OPSET)],
            producer_name="edgecomp",
            doc_string=doc,
        )
        model.ir_version = IR_VERSION
        helper.set_model_props(model, {k: str(v) for k, v in metadata.items()})
        return model
