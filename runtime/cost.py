"""Dense cost of each node: FLOPs (a multiply-add counts 2) and parameter count."""
from __future__ import annotations

import math

from .ir import Graph, Node, OpGroup


def node_flops(graph: Graph, node: Node) -> int:
    shape = lambda name: graph.values[name].shape  # noqa: E731
    out = math.prod(shape(node.outputs[0]))
    if node.op == "Conv":
        w = shape(node.inputs[1])
        return 2 * out * math.prod(w[1:])
    if node.op == "ConvTranspose":
        w = shape(node.inputs[1])
        return 2 * math.prod(shape(node.inputs[0])) * math.prod(w[1:])
    if node.op in ("Gemm", "MatMul"):
        a = shape(node.inputs[0])
        k = a[0] if node.op == "Gemm" and node.attrs["transA"] else a[-1]
        return 2 * out * k
    if node.op in ("MaxPool", "AveragePool"):
        return out * math.prod(node.attrs["kernel_shape"])
    if node.op in ("GlobalAveragePool", "GlobalMaxPool", "ReduceSum", "ReduceMean", "Softmax", "LogSoftmax",
                   "InstanceNormalization", "LRN"):
        return math.prod(shape(node.inputs[0])) * (node.attrs.get("size", 1) if node.op == "LRN" else 1)
    if node.group is OpGroup.LAYOUT or node.op == "Sparsify":
        return 0
    return out  # elementwise: one op per output element


def node_params(graph: Graph, node: Node) -> int:
    return sum(graph.constants[name].size for name in node.inputs if name in graph.constants)
