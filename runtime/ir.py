"""A small static-graph IR: values, nodes, constants, op groups.

Node inputs name values; a value is a graph input, a constant or the output
of exactly one node. Shape-like operands of ONNX ops (Reshape's shape, Slice's
starts, Resize's sizes...) are folded into attributes by the importer, so node
inputs are only tensors that flow (activations) or weights (constants).
"""
from __future__ import annotations

import enum
import re
from dataclasses import dataclass, field

import numpy as np

from .errors import GraphCycleError, GraphError, ShapeError, UndefinedValueError


class OpGroup(enum.Enum):
    """What the increment rules key on (DESIGN.md section 2)."""

    LINEAR = "linear"  # y = L(x) + constant: increments go through L, constants only at dense steps
    LAYOUT = "layout"  # data movement only: a linear map that copies values
    UNARY = "unary"  # elementwise nonlinear f(x): needs x_acc
    # Mul, Gemm, MatMul (bilinear) and Div: linear when the other operand is constant, else
    # the product rule with two accumulators (a variable divisor: dense)
    PRODUCT = "product"
    POOLING = "pooling"  # max over windows: needs x_acc
    DENSE = "dense"  # no cheap increment: recomputed densely from accumulated inputs
    SPARSIFY = "sparsify"  # rounds increments to multiples of k, carrying the residual (identity when dense)


OP_GROUPS: dict[str, OpGroup] = {}
for _group, _ops in {
    OpGroup.LINEAR: "Conv ConvTranspose Add Sub Sum Neg AveragePool GlobalAveragePool "
    "Resize GridSample Pad BatchNormalization ReduceSum ReduceMean CumSum",
    # Flatten, Squeeze and Unsqueeze import as Reshape
    OpGroup.LAYOUT: "Identity Reshape Transpose Concat Split Slice Expand Tile Gather GatherElements GatherND ScatterND "
    "ScatterElements DepthToSpace SpaceToDepth Trilu MaxUnpool",
    OpGroup.UNARY: "Relu LeakyRelu PRelu Sigmoid Tanh Clip Elu Selu HardSigmoid HardSwish Softplus "
    "Softsign Exp Abs Sqrt Pow Cast Erf Gelu Mish Log Reciprocal Floor Ceil Round Sign Sin Cos Celu ThresholdedRelu "
    "Tan Asin Acos Atan Sinh Cosh Asinh Acosh Atanh Shrink Swish QuantizeLinear DequantizeLinear Elementwise",
    OpGroup.PRODUCT: "Mul Div Gemm MatMul Einsum",
    OpGroup.POOLING: "MaxPool GlobalMaxPool",
    OpGroup.DENSE: "Softmax LogSoftmax LRN InstanceNormalization LayerNormalization GroupNormalization RMSNormalization Max Min "
    "ReduceMax ReduceMin ReduceProd ReduceL1 ReduceL2 ReduceSumSquare ReduceLogSum ReduceLogSumExp "
    "Equal Less Greater LessOrEqual GreaterOrEqual Not And Or Xor Where Range ArgMax ArgMin TopK Hardmax IsNaN IsInf Mod "
    "LpNormalization MeanVarianceNormalization RNN GRU LSTM DeformConv Attention",
    OpGroup.SPARSIFY: "Sparsify",
}.items():
    for _op in _ops.split():
        OP_GROUPS[_op] = _group


@dataclass
class Value:
    name: str
    shape: tuple[int, ...] | None
    dtype: np.dtype


@dataclass
class Node:
    op: str
    name: str
    inputs: list[str]  # "" marks an omitted optional input
    outputs: list[str]
    attrs: dict = field(default_factory=dict)

    @property
    def group(self) -> OpGroup:
        return OP_GROUPS[self.op]


@dataclass
class Graph:
    nodes: list[Node]
    values: dict[str, Value]
    constants: dict[str, np.ndarray]
    inputs: list[str]
    outputs: list[str]
    opset: int
    name: str = "graph"

    def producers(self) -> dict[str, Node]:
        return {out: node for node in self.nodes for out in node.outputs}

    def consumers(self) -> dict[str, list[Node]]:
        users: dict[str, list[Node]] = {}
        for node in self.nodes:
            for name in node.inputs:
                if name:
                    users.setdefault(name, []).append(node)
        return users

    def is_constant(self, name: str) -> bool:
        return name in self.constants

    def variable_inputs(self, node: Node) -> list[str]:
        return [name for name in node.inputs if name and name not in self.constants]

    def last_use(self) -> dict[str, int]:
        """Index of the last node reading each value: temporaries die there."""
        last = {}
        for i, node in enumerate(self.nodes):
            for name in node.inputs:
                if name:
                    last[name] = i
        return last

    def toposort(self) -> None:
        self.nodes = toposort(self.nodes, set(self.inputs) | set(self.constants))

    def verify(self) -> None:
        """Each value defined once, every read defined before, shapes known."""
        defined = set(self.inputs) | set(self.constants)
        for node in self.nodes:
            for name in node.inputs:
                if name and name not in defined:
                    raise UndefinedValueError(
                        f"node '{node.name}' ({node.op}) reads '{name}', which is not defined before it"
                    )
            for name in node.outputs:
                if name in defined:
                    raise GraphError(f"value '{name}' is defined twice (again by node '{node.name}')")
                defined.add(name)
        for name in self.outputs:
            if name not in defined:
                raise UndefinedValueError(f"graph output '{name}' is not produced by any node")
        for name in defined:
            value = self.values.get(name)
            if value is None or value.shape is None or not all(isinstance(d, int) for d in value.shape):
                raise ShapeError(f"value '{name}' has no concrete shape after binding")


def toposort(nodes: list[Node], available: set[str]) -> list[Node]:
    """Order nodes so each runs after what it reads; name the nodes of a cycle."""
    ready = set(available)
    produced = {out for n in nodes for out in n.outputs}
    pending, ordered = list(nodes), []
    while pending:
        rest = []
        for node in pending:
            needs = [i for i in node.inputs if i and i in produced]
            if all(i in ready for i in needs):
                ordered.append(node)
                ready.update(node.outputs)
            else:
                rest.append(node)
        if len(rest) == len(pending):
            names = ", ".join(f"'{n.name}'" for n in rest[:6])
            raise GraphCycleError(f"the graph has a cycle through nodes {names}")
        pending = rest
    return ordered


_STATE_WORDS = {"prev", "previous", "new", "next", "in", "out", "input", "output", "old"}


def name_stem(name: str) -> str:
    """A value's name without the words a recurrent state's input and output differ by (prev_state_1 and
    new_state_1: state_1)."""
    return "_".join(t for t in re.split(r"[_\W]+", name.lower()) if t and t not in _STATE_WORDS)


def named_state_pairs(inputs: list[str], outputs: list[str]) -> dict[str, list[str]]:
    """Each input -> the outputs whose name stem is its own: the recurrent states the names alone show."""
    return {name: [o for o in outputs if name_stem(name) and name_stem(o) == name_stem(name)] for name in inputs}
