"""Allocate, once, every buffer the incremental executor keeps between steps.

Per-value accumulators (x_acc) for every variable input of a nonlinear node,
the previous output of each dense-fallback node, the residual, rolling input
average and scale of each sparsifier, the running sum of each graph output and the previous value
of each graph input. Step temporaries (the increments) live from their
producer to their last use, as in the dense interpreter.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .ir import Graph, Node, OpGroup


@dataclass
class Buffer:
    kind: str  # accumulator, dense_output, residual, rolling_input, scale, output_sum, previous_input
    value: str  # the value it belongs to
    node: str  # the node that owns it ("" for graph inputs and outputs)
    shape: tuple
    dtype: np.dtype

    @property
    def nbytes(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64)) * np.dtype(self.dtype).itemsize


def needs_accumulators(graph: Graph, node: Node) -> bool:
    """Nodes whose increment needs the accumulated value of their variable inputs."""
    variables = graph.variable_inputs(node)
    if node.group in (OpGroup.UNARY, OpGroup.POOLING, OpGroup.DENSE):
        return True
    if node.group is OpGroup.PRODUCT:
        return len(variables) > 1 or (node.op == "Div" and node.inputs[1] not in graph.constants)
    if node.op == "Gather":
        return node.inputs[0] in graph.constants  # variable indices into constant data
    return False


def is_dense_fallback(graph: Graph, node: Node) -> bool:
    """Recomputed densely from accumulated inputs: no cheap increment."""
    if node.group is OpGroup.DENSE:
        return True
    if node.op == "Div" and node.inputs[1] not in graph.constants:
        return True
    if node.op == "Pow" and node.inputs[1] not in graph.constants:
        return True
    return node.op == "Gather" and node.inputs[0] in graph.constants


@dataclass
class Plan:
    buffers: list[Buffer]

    def bytes_by_node(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for b in self.buffers:
            out[b.node] = out.get(b.node, 0) + b.nbytes
        return out

    @property
    def total_bytes(self) -> int:
        return sum(b.nbytes for b in self.buffers)

    def allocate(self) -> dict[tuple[str, str], np.ndarray]:
        return {(b.kind, b.value): np.zeros(b.shape, b.dtype) for b in self.buffers}


def plan(graph: Graph) -> Plan:
    buffers, accumulated = [], set()
    for node in graph.nodes:
        value = graph.values[node.outputs[0]]
        if needs_accumulators(graph, node):
            for name in graph.variable_inputs(node):
                if name not in accumulated:
                    accumulated.add(name)
                    v = graph.values[name]
                    buffers.append(Buffer("accumulator", name, node.name, v.shape, v.dtype))
        if is_dense_fallback(graph, node):
            for name in node.outputs:
                v = graph.values[name]
                buffers.append(Buffer("dense_output", name, node.name, v.shape, v.dtype))
        if node.op == "Sparsify":
            buffers.append(Buffer("residual", node.outputs[0], node.name, value.shape, np.dtype(np.float32)))
            buffers.append(Buffer("rolling_input", node.outputs[0], node.name, value.shape, np.dtype(np.float32)))
            buffers.append(Buffer("scale", node.outputs[0], node.name, (), np.dtype(np.float32)))
    for name in graph.outputs:
        v = graph.values[name]
        buffers.append(Buffer("output_sum", name, "", v.shape, v.dtype))
    for name in graph.inputs:
        v = graph.values[name]
        buffers.append(Buffer("previous_input", name, "", v.shape, v.dtype))
    return Plan(buffers)
