"""Graph passes over the IR: constant folding (the importer folds as it converts, since later handlers
read the folded values), BatchNorm folding, SiLU fusion, boolean regions as one elementwise node,
sparsifier insertion."""
from __future__ import annotations

import numpy as np

from .errors import GraphCycleError, GraphError
from .executors.numpy_ref import run_node
from .ir import OP_GROUPS, Graph, Node, OpGroup, Value, toposort
from .rules import rule_for


def fold_constant(node: Node, constants: dict[str, np.ndarray]) -> bool:
    """Evaluate a node whose inputs are all constant with the interpreter; its outputs join `constants`."""
    if not all(not name or name in constants for name in node.inputs):
        return False
    constants.update(zip(node.outputs, run_node(node, [constants.get(name) for name in node.inputs])))
    return True


def probe_shapes(node: Node, args: list) -> list[tuple]:
    """Output shapes and dtypes of a node, from one run of the interpreter on the given (e.g. zero) inputs:
    for outputs onnx's shape inference leaves unknown."""
    return [(value.shape, value.dtype) for value in run_node(node, args)]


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


def fuse_swish(graph: Graph) -> None:
    """x * Sigmoid(x) (torch's SiLU export before opset 24) as one Swish: one unary increment where the
    product rule needs both factors' accumulators, and one op the GPU layer kernels fuse after a conv."""
    producers, consumers = graph.producers(), graph.consumers()
    removed = set()
    for node in graph.nodes:
        if node.op != "Mul":
            continue
        for gate, x in (node.inputs, node.inputs[::-1]):
            sigmoid = producers.get(gate)
            if (sigmoid is not None and sigmoid.op == "Sigmoid" and sigmoid.inputs[0] == x and gate != x
                    and len(consumers[gate]) == 1 and gate not in graph.outputs):
                node.op, node.inputs, node.attrs = "Swish", [x], dict(alpha=1.0)
                removed.add(sigmoid.name)
                del graph.values[gate]
                break
    graph.nodes = [n for n in graph.nodes if n.name not in removed]


# ops computed element by element (with broadcasting): a region of them is one elementwise function
ELEMENTWISE = {op for op, group in OP_GROUPS.items() if group is OpGroup.UNARY} | {
    "Add", "Sub", "Mul", "Div", "Neg", "Sum", "Max", "Min", "Mod", "Where", "Equal", "Less", "Greater", "LessOrEqual",
    "GreaterOrEqual", "Not", "And", "Or", "Xor", "IsNaN", "IsInf"}


def fuse_boolean_regions(graph: Graph) -> None:
    """Each region of elementwise ops joined by booleans computed from the stream (torch.where, the torch
    exporter's Softplus `Where(x > 20, x, Softplus(x))`) as one Elementwise node whose booleans stay inside:
    increments are numbers, so a boolean cannot be one, but the region's function of its numeric inputs can
    (a unary increment where it reads one variable). An elementwise producer read only by the region joins
    it where that leaves the region fewer variable inputs. A region whose boolean leaves it, or whose
    fusion would make a cycle, is left as it is (the incremental session refuses it, naming the node)."""
    producers, consumers = graph.producers(), graph.consumers()
    boolean = {v for v, value in graph.values.items() if value.dtype == np.bool_ and v not in graph.constants}
    taken, fused = set(), []
    for seed in graph.nodes:
        if seed.name in taken or seed.op not in ELEMENTWISE or not boolean & set(seed.outputs):
            continue
        region, frontier = {seed.name: seed}, [seed]
        while frontier:  # along the boolean edges, both ways
            node = frontier.pop()
            for v in boolean & set(node.inputs + node.outputs):
                for other in [producers.get(v)] + consumers.get(v, []):
                    if other is not None and other.name not in region and other.op in ELEMENTWISE:
                        region[other.name] = other
                        frontier.append(other)
        for producer in _absorbed(graph, region, producers, consumers):
            region[producer.name] = producer
        inputs, outputs = _region_edges(graph, region, consumers)
        if boolean & set(outputs):
            continue
        order = [n for n in graph.nodes if n.name in region]
        fused.append((region, Node("Elementwise", order[-1].name, inputs, outputs, dict(nodes=tuple(order)))))
        taken |= set(region)
    for region, node in fused:
        kept = [n for n in graph.nodes if n.name not in region] + [node]
        try:
            ordered = toposort(kept, set(graph.inputs) | set(graph.constants))
        except GraphCycleError:
            continue
        internal = {v for n in region.values() for v in n.outputs} - set(node.outputs)
        graph.nodes = ordered
        for v in internal:
            graph.values.pop(v, None)


def fuse_quantize_pairs(graph: Graph) -> None:
    """Each QuantizeLinear -> DequantizeLinear pair on the stream (a QDQ model's every activation) whose
    integers only the DequantizeLinear reads, as one Elementwise node: one unary increment and one
    accumulator (of the float input) where the pair kept two, the integer one among them."""
    producers, consumers = graph.producers(), graph.consumers()
    fused = {}
    for node in graph.nodes:
        quantize = producers.get(node.inputs[0]) if node.op == "DequantizeLinear" else None
        if (quantize is None or quantize.op != "QuantizeLinear" or len(consumers[quantize.outputs[0]]) != 1
                or quantize.outputs[0] in graph.outputs):
            continue
        inputs = list(dict.fromkeys(quantize.inputs + [v for v in node.inputs[1:] if v]))
        fused[node.name] = Node("Elementwise", node.name, inputs, list(node.outputs), dict(nodes=(quantize, node)))
        fused[quantize.name] = None
        del graph.values[quantize.outputs[0]]
    graph.nodes = [fused.get(n.name, n) for n in graph.nodes if fused.get(n.name, n) is not None]


def _region_edges(graph: Graph, region: dict, consumers) -> tuple[list[str], list[str]]:
    """(inputs from outside, in order of first use; outputs read outside or graph outputs) of a region."""
    made = {v for n in region.values() for v in n.outputs}
    inputs = list(dict.fromkeys(v for n in graph.nodes if n.name in region for v in n.inputs if v and v not in made))
    outputs = [v for n in graph.nodes if n.name in region for v in n.outputs
               if v in graph.outputs or any(c.name not in region for c in consumers.get(v, []))]
    return inputs, outputs


def _absorbed(graph: Graph, region: dict, producers, consumers) -> list[Node]:
    """Elementwise producers of the region's inputs, read only by it, that leave it fewer variable inputs."""
    region, joined = dict(region), []

    def variables(nodes):
        return {v for v in _region_edges(graph, nodes, consumers)[0] if v not in graph.constants}

    changed = True
    while changed:
        changed = False
        for v in sorted(variables(region)):
            p = producers.get(v)
            if (p is None or p.op not in ELEMENTWISE or len(p.outputs) != 1 or v in graph.outputs
                    or any(c.name not in region for c in consumers[v])):
                continue
            if len(variables({**region, p.name: p})) < len(variables(region)):
                region[p.name] = p
                joined.append(p)
                changed = True
    return joined


def insert_sparsifiers(graph: Graph, policy="default", threshold: float = 0.1, overrides: dict | None = None,
                       gate: str = "element", budget: float = 1.0) -> list[str]:
    """Put a Sparsify node before the activation input of chosen layers; return their names.

    policy: "default" (every op the rules mark sparsified: Conv, ConvTranspose, Gemm), "none", or a list of
    node names.
    overrides: {layer name: threshold} for per-layer t_p. gate, budget: how each decides what to emit
    (executors/numpy_incremental.py: SPARSIFY_GATES). Layers reading one value with one threshold share
    one sparsifier, named after the first.
    """
    negative = {name: t for name, t in {"": threshold, **(overrides or {})}.items() if t < 0}
    if negative:
        raise GraphError(f"sparsifier thresholds must be >= 0 (t_p = 0 is exact): got {negative}")
    if gate not in ("element", "tile", "budget"):
        raise GraphError(f"sparsifier gate '{gate}': gates are element, tile and budget")
    if not 0.0 < budget <= 1.0:
        raise GraphError(f"sparsifier budget {budget}: a fraction of the tiles, in (0, 1]")
    overrides = overrides or {}
    if policy == "none":
        chosen = set()
    elif policy == "default":
        chosen = {n.name for n in graph.nodes if rule_for(graph, n).sparsified}
    else:
        chosen = set(policy)
        unknown = chosen - {n.name for n in graph.nodes}
        if unknown:
            raise GraphError(f"sparsifier policy names unknown node(s) {sorted(unknown)}")
    unknown = set(overrides) - {n.name for n in graph.nodes}
    if unknown:
        raise GraphError(f"threshold overrides name unknown node(s) {sorted(unknown)}")
    nodes, inserted, shared = [], [], {}
    for node in graph.nodes:
        source = node.inputs[0] if node.inputs else ""
        if node.name in chosen and source and source not in graph.constants:
            attrs = dict(threshold=overrides.get(node.name, threshold), gate=gate, budget=budget,
                         batch_axis=1 if node.op == "Gemm" and node.attrs.get("transA", 0) else 0)
            # layers that read one value with one threshold share its sparsifier: the same input and the
            # same rule give the same y↑ (a ConvGRU's gates read one concatenation)
            key = (source, attrs["threshold"], attrs["batch_axis"])
            if key not in shared:
                shared[key] = name = f"{node.name}__sparsify"
                nodes.append(Node("Sparsify", name, [source], [name], attrs))
                graph.values[name] = Value(name, graph.values[source].shape, graph.values[source].dtype)
                inserted.append(name)
            node.inputs = [shared[key]] + node.inputs[1:]
        nodes.append(node)
    graph.nodes = nodes
    return inserted


def insert_state_sparsifiers(graph: Graph, state_inputs, threshold: float, gate: str = "element",
                             budget: float = 1.0) -> list[str]:
    """Put a Sparsify node on each recurrent state input, read by all its readers; return their names.

    The fed-back state increment is then gated like any activation: what it holds stays in its residual and
    is fed later, so the network sees the state to within the gate's k. Whether that pays depends on how
    quiet the state is (on event_flow FireNet it does not: results/state_gate_event_flow_firenet)."""
    if threshold < 0:
        raise GraphError(f"state sparsifier threshold must be >= 0 (t_p = 0 is exact): got {threshold}")
    inserted = []
    for state in state_inputs:
        name = f"{state}__sparsify"
        for node in graph.nodes:
            node.inputs = [name if i == state else i for i in node.inputs]
        graph.nodes.insert(0, Node("Sparsify", name, [state], [name], dict(threshold=threshold, gate=gate,
                                                                                budget=budget)))
        graph.values[name] = Value(name, graph.values[state].shape, graph.values[state].dtype)
        inserted.append(name)
    return inserted
