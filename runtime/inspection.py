"""What `evconv inspect` reports of a model: inputs, outputs, per-node op, group, shapes, params, FLOPs,
and the unsupported ops (the JSON contract of `inspect --json`)."""
from __future__ import annotations

from .cost import node_flops, node_params


def _value_json(graph, name):
    value = graph.values[name]
    return dict(name=name, shape=list(value.shape), dtype=str(value.dtype))


def inspect_report(model, shapes=None) -> dict:
    report = dict(model=model.source, opset=model.opset, unsupported=model.unsupported())
    report["inputs"] = [dict(name=s.name, shape=list(s.shape), dtype=str(s.dtype)) for s in model.inputs]
    if report["unsupported"]:
        return report
    graph = model.bind(model.input_shapes(shapes))
    report["outputs"] = [_value_json(graph, n) for n in graph.outputs]
    report["nodes"] = [dict(name=n.name, op=n.op, group=n.group.value, inputs=n.inputs, outputs=n.outputs,
                            output_shapes=[list(graph.values[o].shape) for o in n.outputs],
                            params=node_params(graph, n), flops=node_flops(graph, n)) for n in graph.nodes]
    report["totals"] = dict(nodes=len(graph.nodes), params=sum(n["params"] for n in report["nodes"]),
                            flops=sum(n["flops"] for n in report["nodes"]))
    return report


