"""Allocate, once, every buffer the incremental executor keeps between steps.

Per-value accumulators (x_acc) for every variable input of a nonlinear node,
the previous output of each dense-fallback node, the residual, rolling input
average and scale of each sparsifier, the running sum of each graph output and the previous value
of each graph input. Step temporaries (each value's increment and tile mask)
live from their producer to their last use; `Temporaries` packs them into
slots that values with disjoint lifetimes share, allocated once too.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .ir import Graph
from .rules import Kind, rule_for
from .tiles import TileSpec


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


@dataclass
class Temporaries:
    """A step's increments and masks, (kind, value) -> a view into a slot that disjoint lifetimes share."""
    slot_bytes: list[int]
    slot_of: dict[tuple[str, str], int]
    layout: dict[tuple[str, str], tuple[tuple, np.dtype]]  # shape, dtype

    @property
    def total_bytes(self) -> int:
        return sum(self.slot_bytes)

    def allocate(self) -> dict[tuple[str, str], np.ndarray]:
        slots = [np.empty(n, np.uint8) for n in self.slot_bytes]
        return {key: slots[i][:_nbytes(*self.layout[key])].view(self.layout[key][1]).reshape(self.layout[key][0])
                for key, i in self.slot_of.items()}


def _nbytes(shape, dtype) -> int:
    return int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize


def plan_temporaries(graph: Graph, spec: TileSpec) -> Temporaries:
    """Lifetimes from the node order: a graph input's increment from the step's start, a node output's from
    its node to its last reader (output sums and accumulators take an increment as it is produced and at
    its last reader, so nothing needs to outlive its readers). Greedy by start: a value takes the smallest
    free slot that fits, else grows the largest free one, else opens a slot. A node's outputs never share
    a slot with its inputs (a node reads its inputs while writing its outputs)."""
    last = graph.last_use()
    defined = [(-1, name) for name in graph.inputs] + [(i, o) for i, n in enumerate(graph.nodes) for o in n.outputs]
    layout, slot_of, slot_bytes, free, live = {}, {}, [], [], []
    for start, name in defined:
        stop = last.get(name, start)
        value = graph.values[name]
        for slot, until in [item for item in live if item[1] < start]:
            live.remove((slot, until))
            free.append(slot)
        for kind, shape, dtype in (("increment", value.shape, value.dtype),
                                   ("mask", spec.grid(value.shape), np.dtype(np.int32))):
            need = _nbytes(shape, dtype)
            fitting = [s for s in free if slot_bytes[s] >= need]
            if fitting:
                slot = min(fitting, key=lambda s: slot_bytes[s])
            elif free:
                slot = max(free, key=lambda s: slot_bytes[s])
                slot_bytes[slot] = need
            else:
                slot_bytes.append(need)
                slot = len(slot_bytes) - 1
            if slot in free:
                free.remove(slot)
            live.append((slot, stop))
            layout[(kind, name)] = (tuple(shape), np.dtype(dtype))
            slot_of[(kind, name)] = slot
    return Temporaries(slot_bytes, slot_of, layout)


@dataclass
class Plan:
    buffers: list[Buffer]
    temporaries: Temporaries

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


def plan(graph: Graph, spec: TileSpec = TileSpec()) -> Plan:
    buffers, accumulated = [], set()
    for node in graph.nodes:
        value, rule = graph.values[node.outputs[0]], rule_for(graph, node)
        if rule.accumulates:
            for name in graph.variable_inputs(node):
                if name not in accumulated:
                    accumulated.add(name)
                    v = graph.values[name]
                    buffers.append(Buffer("accumulator", name, node.name, v.shape, v.dtype))
        if rule.dense_fallback:
            for name in node.outputs:
                v = graph.values[name]
                buffers.append(Buffer("dense_output", name, node.name, v.shape, v.dtype))
        if rule.kind is Kind.SPARSIFY:
            buffers.append(Buffer("residual", node.outputs[0], node.name, value.shape, np.dtype(np.float32)))
            buffers.append(Buffer("rolling_input", node.outputs[0], node.name, value.shape, np.dtype(np.float32)))
            rows = value.shape[node.attrs.get("batch_axis", 0)] if value.shape else 1  # a scale per batch row
            buffers.append(Buffer("scale", node.outputs[0], node.name, (rows,), np.dtype(np.float32)))
    for name in graph.outputs:
        v = graph.values[name]
        buffers.append(Buffer("output_sum", name, "", v.shape, v.dtype))
    for name in graph.inputs:
        v = graph.values[name]
        buffers.append(Buffer("previous_input", name, "", v.shape, v.dtype))
    return Plan(buffers, plan_temporaries(graph, spec))
