"""What a handler sees while importing: attributes, constants, bound shapes."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import onnx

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
        shape = self.types.get(name, (None, None))[0]
        if shape is None or not all(isinstance(d, int) for d in shape):
            raise ShapeError(f"shape of '{name}' is unknown after binding the inputs (onnx shape inference gave {shape})")
        return shape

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
