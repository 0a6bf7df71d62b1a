"""What a handler sees while importing: attributes, constants, bound shapes."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import onnx
import onnx.numpy_helper
from onnx.reference import ReferenceEvaluator

from ..errors import ShapeError, UnsupportedOpError
from ..ir import Node

from .registry import supported_ops


@dataclass
class Alias:
    """The node's output is its input (Identity, inference-time Dropout)."""

    source: str


class ImportContext:
    def __init__(self, opset: int, types: dict, constants: dict[str, np.ndarray]):
        self.opset = opset
        self.types = types  # value name -> (shape tuple, numpy dtype) from onnx shape inference
        self.constants = constants
        self.node: onnx.NodeProto | None = None  # the node being converted

    # -- reading the node
    def attrs(self, node: onnx.NodeProto) -> dict:
        out = {}
        for attr in node.attribute:
            value = onnx.helper.get_attribute_value(attr)
            if isinstance(value, bytes):
                value = value.decode()
            elif isinstance(value, list) and value and isinstance(value[0], bytes):
                value = [v.decode() for v in value]
            out[attr.name] = value
        return out

    def const(self, name: str) -> np.ndarray | None:
        return self.constants.get(name) if name else None

    def need_const(self, node, index: int, what: str) -> np.ndarray:
        name = node.input[index] if index < len(node.input) else ""
        value = self.const(name)
        if value is None:
            self.fail(node, f"input {index} ('{name}', {what}) must be a constant (an initializer or folded)")
        return value

    def optional_const(self, node, index: int, what: str) -> np.ndarray | None:
        if index >= len(node.input) or not node.input[index]:
            return None
        return self.need_const(node, index, what)

    def shape(self, name: str) -> tuple[int, ...]:
        if name in self.constants:
            return self.constants[name].shape
        if not self._known(name) and self.node is not None and name in self.node.output:
            self._run_node_on_zeros()
        shape = self.types.get(name, (None, None))[0]
        if not self._known(name):
            raise ShapeError(f"shape of '{name}' is unknown after binding the inputs (onnx shape inference gave {shape})")
        return shape

    def _known(self, name: str) -> bool:
        shape = self.types.get(name, (None, None))[0]
        return shape is not None and all(isinstance(d, int) for d in shape)

    def _run_node_on_zeros(self) -> None:
        """Output shapes of the node being converted that onnx's inference left unknown (sizes computed
        from shapes it did not propagate, e.g. torch.chunk's Shape -> Gather -> Div -> Slice): the node run
        once by onnx's reference evaluator on zeros of its input shapes."""
        node = self.node
        variables = [n for n in node.input if n and n not in self.constants]
        if not all(self._known(n) for n in variables):
            return
        feeds = {n: np.zeros(self.shape(n), self.dtype(n)) for n in variables}
        graph = onnx.helper.make_graph(
            [node], "probe", [onnx.helper.make_tensor_value_info(n, onnx.helper.np_dtype_to_tensor_dtype(v.dtype), v.shape)
                              for n, v in feeds.items()],
            [onnx.helper.make_empty_tensor_value_info(n) for n in node.output if n],
            [onnx.numpy_helper.from_array(self.constants[n], n) for n in dict.fromkeys(node.input) if n in self.constants])
        model = onnx.helper.make_model(graph, opset_imports=[onnx.helper.make_opsetid("", self.opset)])
        results = ReferenceEvaluator(model).run(None, feeds)
        self.types.update({n: (r.shape, r.dtype) for n, r in zip([o for o in node.output if o], results)})

    def dtype(self, name: str) -> np.dtype:
        if name in self.constants:
            return self.constants[name].dtype
        return self.types.get(name, (None, np.dtype(np.float32)))[1]

    def fail(self, node, detail: str):
        raise UnsupportedOpError(node.name, node.op_type, node.domain, self.opset, supported_ops(), detail)

    # -- building IR
    def ir(self, node, op: str, inputs=None, attrs=None, outputs=None) -> Node:
        ins = list(node.input if inputs is None else inputs)
        while ins and not ins[-1]:
            ins.pop()
        return Node(op, node.name, ins, list(node.output if outputs is None else outputs), dict(attrs or {}))
