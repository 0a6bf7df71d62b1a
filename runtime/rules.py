"""The increment rules, in one table (DESIGN.md section 2): what every executor, the planner, the cost
model and the profiler read to know how a node's increment is made.

`rule_for(graph, node)` answers, for one node of a bound graph:
- kind: LINEAR (y↑ = L(x↑)), ACCUMULATOR (y↑ = f(x_acc + x↑) - f(x_acc)), PRODUCT (bilinear in two
  variables), DENSE (recomputed from accumulated inputs: correct, not fast), SPARSIFY;
- offsets: the inputs that only add a constant (biases, BatchNorm shifts): left out of increments;
- mask: how the output tile mask follows from the inputs' (OR of same-shaped inputs, the conv reach of
  the input's active pixels, or taken from the output data);
- tile_local: elementwise work, done on active output tiles only;
- sparsified: the default policy puts a sparsifier before its activation input.
The kind depends on which inputs are constant: Mul by a constant is linear, Mul of two variables a
product, Div by a variable, Pow with a variable exponent, Gather of variable indices, GridSample on a
variable grid, MaxUnpool of variable indices, MaxPool with its Indices, a scatter that multiplies or compares,
Einsum of three variables and a fused boolean region of several variables dense.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from .errors import IncrementalOpError
from .ir import Graph, Node, OpGroup


class Kind(enum.Enum):
    LINEAR = "linear"
    ACCUMULATOR = "accumulator"
    PRODUCT = "product"
    DENSE = "dense"
    SPARSIFY = "sparsify"


class MaskRule(enum.Enum):
    OR = "or"  # an output tile is active where any same-shaped input tile is
    CONV = "conv"  # the input's active pixels through the kernel's reach (pixel-precise halo)
    DATA = "data"  # from the output increment itself


@dataclass(frozen=True)
class Rule:
    kind: Kind
    mask: MaskRule
    offsets: tuple[int, ...] = ()
    tile_local: bool = False
    sparsified: bool = False

    @property
    def accumulates(self) -> bool:
        """Needs the accumulated value of its variable inputs."""
        return self.kind in (Kind.ACCUMULATOR, Kind.PRODUCT, Kind.DENSE)

    @property
    def dense_fallback(self) -> bool:
        return self.kind is Kind.DENSE


GROUP_KINDS = {OpGroup.LINEAR: Kind.LINEAR, OpGroup.LAYOUT: Kind.LINEAR, OpGroup.UNARY: Kind.ACCUMULATOR,
               OpGroup.POOLING: Kind.ACCUMULATOR, OpGroup.PRODUCT: Kind.LINEAR, OpGroup.DENSE: Kind.DENSE,
               OpGroup.SPARSIFY: Kind.SPARSIFY}
OFFSET_INPUTS = {"Conv": (2,), "ConvTranspose": (2,), "Gemm": (2,), "BatchNormalization": (2,)}
CONV_OPS = ("Conv", "ConvTranspose")
OR_OPS = ("Add", "Sub", "Sum", "Neg")  # linear ops whose output tile is active where any input's is
ELEMENTWISE_PRODUCTS = ("Mul", "Div")  # (MatMul's output row reads its input's whole row: a mask from the data)
TILE_LOCAL_OPS = OR_OPS + ("Mul", "BatchNormalization")  # linear and elementwise
SPARSIFIED_OPS = ("Conv", "ConvTranspose", "Gemm")


def _kind(graph: Graph, node: Node) -> Kind:
    constant = graph.constants.__contains__
    if node.op == "Div" and not constant(node.inputs[1]):
        return Kind.DENSE
    if node.op == "Pow" and not constant(node.inputs[1]):
        return Kind.DENSE
    if node.op in ("Gather", "GatherElements", "GatherND", "ScatterND", "ScatterElements", "GridSample", "MaxUnpool") and not \
            constant(node.inputs[1]):
        return Kind.DENSE  # indices (or a grid) from the data: which elements move changes with it
    if node.op == "MaxPool" and len(node.outputs) == 2:
        return Kind.DENSE  # (its Indices: where each maximum is, from the data)
    if node.attrs.get("reduction") in ("mul", "max", "min"):
        return Kind.DENSE  # a scatter whose updates multiply or compare
    if node.op == "Einsum" and len(graph.variable_inputs(node)) > 2:
        return Kind.DENSE  # (the product rule is bilinear)
    if node.op == "Elementwise" and len(set(graph.variable_inputs(node))) > 1:
        return Kind.DENSE  # (a fused boolean region of several variables)
    if node.group is OpGroup.PRODUCT and len(graph.variable_inputs(node)) > 1:
        return Kind.PRODUCT
    return GROUP_KINDS[node.group]


def rule_for(graph: Graph, node: Node) -> Rule:
    for name in node.outputs:
        if graph.values[name].dtype == np.bool_:
            raise IncrementalOpError(f"node '{node.name}' ({node.op}) computes the boolean '{name}' from the stream: "
                                     "increments are numbers, so only the dense executors run it")
    kind = _kind(graph, node)
    four_d = len(graph.values[node.outputs[0]].shape) == 4
    same_shape = four_d and all(graph.values[v].shape == graph.values[node.outputs[0]].shape
                                for v in graph.variable_inputs(node))
    if node.op in CONV_OPS and four_d:
        mask = MaskRule.CONV
    elif same_shape and (node.op in OR_OPS + ELEMENTWISE_PRODUCTS or node.group is OpGroup.UNARY):
        mask = MaskRule.OR
    else:
        mask = MaskRule.DATA
    tile_local = kind is not Kind.DENSE and (kind is Kind.ACCUMULATOR or node.op in TILE_LOCAL_OPS)
    return Rule(kind, mask, OFFSET_INPUTS.get(node.op, ()), tile_local, node.op in SPARSIFIED_OPS)


def rules(graph: Graph) -> dict[str, Rule]:
    return {node.name: rule_for(graph, node) for node in graph.nodes}
