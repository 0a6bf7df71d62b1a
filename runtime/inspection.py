"""What `evconv inspect` reports of a model: inputs, outputs, per-node op, group, shapes, params, FLOPs,
and the unsupported ops (the JSON contract of `inspect --json`)."""
from __future__ import annotations

import numpy as np
import onnx

from .cost import node_flops, node_params
from .errors import SymbolicDimsError


def _value_json(graph, name):
    value = graph.values[name]
    return dict(name=name, shape=list(value.shape), dtype=str(value.dtype))


def inspect_report(model, shapes=None) -> dict:
    report = dict(model=model.source, opset=model.opset, unsupported=model.unsupported())
    report["inputs"] = [dict(name=s.name, shape=list(s.shape), dtype=str(s.dtype)) for s in model.inputs]
    if report["unsupported"]:
        return report
    try:
        graph = model.bind(model.input_shapes(shapes))
    except SymbolicDimsError as exc:
        return {**report, **_symbolic_report(model), "symbolic": exc.name}
    report["outputs"] = [_value_json(graph, n) for n in graph.outputs]
    report["nodes"] = [dict(name=n.name, op=n.op, group=n.group.value, inputs=n.inputs, outputs=n.outputs,
                            output_shapes=[list(graph.values[o].shape) for o in n.outputs],
                            params=node_params(graph, n), flops=node_flops(graph, n),
                            **({"fused": [sub.op for sub in n.attrs["nodes"]]} if n.op == "Elementwise" else {}))
                       for n in graph.nodes]
    report["totals"] = dict(nodes=len(graph.nodes), params=sum(n["params"] for n in report["nodes"]),
                            flops=sum(n["flops"] for n in report["nodes"]))
    return report


def _symbolic_report(model) -> dict:
    """Without concrete shapes: the ONNX nodes with their symbolic output shapes (onnx's shape inference)
    and parameters; no FLOPs, no groups (they need the bound graph)."""
    inferred = onnx.shape_inference.infer_shapes(model.proto)
    shapes = {vi.name: [d.dim_value if d.HasField("dim_value") else (d.dim_param or "?")
                        for d in vi.type.tensor_type.shape.dim]
              for vi in list(inferred.graph.value_info) + list(inferred.graph.output)
              if vi.type.HasField("tensor_type") and vi.type.tensor_type.HasField("shape")}
    sizes = {init.name: int(np.prod(init.dims)) for init in model.proto.graph.initializer}
    nodes = [dict(name=n.name or f"{n.op_type}_{i}", op=n.op_type, group=None, inputs=list(n.input),
                  outputs=list(n.output), output_shapes=[shapes.get(o) for o in n.output],
                  params=sum(sizes.get(name, 0) for name in n.input), flops=None)
             for i, n in enumerate(model.proto.graph.node)]
    return dict(outputs=[dict(name=o, shape=shapes.get(o)) for o in model.outputs], nodes=nodes,
                totals=dict(nodes=len(nodes), params=sum(n["params"] for n in nodes), flops=None))
