"""Graph passes over the IR."""
from __future__ import annotations

import numpy as np

from .ir import Graph, Value


def fold_batchnorm(graph: Graph) -> None:
    """Fold an affine BatchNormalization into the Conv before it, when the Conv feeds only it."""
    producers, consumers = graph.producers(), graph.consumers()
    kept = []
    for node in graph.nodes:
        conv = producers.get(node.inputs[0]) if node.op == "BatchNormalization" else None
        if (conv is None or conv.op != "Conv" or len(consumers.get(conv.outputs[0], [])) != 1
                or conv.outputs[0] in graph.outputs or conv.inputs[1] not in graph.constants):
            kept.append(node)
            continue
        scale, shift = graph.constants[node.inputs[1]], graph.constants[node.inputs[2]]
        weight = graph.constants[conv.inputs[1]]
        bias = graph.constants[conv.inputs[2]] if len(conv.inputs) > 2 and conv.inputs[2] else np.zeros(len(scale), np.float32)
        wname, bname = f"{conv.name}__w_bn", f"{conv.name}__b_bn"
        graph.constants[wname] = (weight * scale.reshape((-1,) + (1,) * (weight.ndim - 1))).astype(np.float32)
        graph.constants[bname] = (bias * scale + shift).astype(np.float32)
        for name in (wname, bname):
            graph.values[name] = Value(name, graph.constants[name].shape, np.dtype(np.float32))
        del graph.values[conv.outputs[0]]
        conv.inputs = [conv.inputs[0], wname, bname]
        conv.outputs = list(node.outputs)
    graph.nodes = kept
    used = {n for node in graph.nodes for n in node.inputs} | set(graph.outputs)
    for name in [k for k in graph.constants if k not in used]:
        del graph.constants[name]
        graph.values.pop(name, None)
