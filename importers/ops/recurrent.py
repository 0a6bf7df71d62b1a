"""RNN, GRU and LSTM: the recurrent ops over a sequence axis (a recurrent head's; the state a stream
carries from step to step is the graph's initial_h and Y_h, as for any recurrent model). They run densely,
recomputed from their accumulated inputs."""
from __future__ import annotations

import numpy as np

from ..registry import handler

DEFAULT_ACTIVATIONS = {"RNN": ["Tanh"], "GRU": ["Sigmoid", "Tanh"], "LSTM": ["Sigmoid", "Tanh", "Tanh"]}
ACTIVATIONS = ("Sigmoid", "Tanh", "Relu")
OUTPUTS = {"RNN": ("Y", "Y_h"), "GRU": ("Y", "Y_h"), "LSTM": ("Y", "Y_h", "Y_c")}


@handler("RNN", "GRU", "LSTM", since=7)
def recurrent(node, ctx):
    a = ctx.attrs(node)
    direction = a.get("direction", "forward")
    dirs = 2 if direction == "bidirectional" else 1
    activations = a.get("activations", DEFAULT_ACTIVATIONS[node.op_type] * dirs)
    unknown = sorted(set(activations) - set(ACTIVATIONS))
    if unknown or "activation_alpha" in a or "activation_beta" in a:
        ctx.fail(node, f"activations {unknown or activations} with their alpha and beta; supported: "
                       f"{', '.join(ACTIVATIONS)}")
    if len(activations) != len(DEFAULT_ACTIVATIONS[node.op_type]) * dirs:
        ctx.fail(node, f"{len(activations)} activations; expected {len(DEFAULT_ACTIVATIONS[node.op_type]) * dirs}, "
                       f"{len(DEFAULT_ACTIVATIONS[node.op_type])} a direction")
    if a.get("layout", 0):
        ctx.fail(node, "layout 1 (batch first): onnxruntime, the reference, has no kernel for it; supported: 0")
    lens = ctx.optional_const(node, 4, "sequence_lens")
    seq = ctx.shape(node.input[0])[0]
    if lens is not None and np.any(lens != seq):
        ctx.fail(node, f"sequence_lens {lens.tolist()}; supported: every sequence its full length {seq}")
    inputs = list(node.input)
    if len(inputs) > 4:
        inputs[4] = ""  # (full lengths: the same as none)
    outputs = [name or f"{node.name}__{label}" for name, label in
               zip(list(node.output) + [""] * 3, OUTPUTS[node.op_type])]
    attrs = dict(direction=direction, activations=tuple(activations), clip=a.get("clip", 0.0),
                 linear_before_reset=a.get("linear_before_reset", 0), input_forget=a.get("input_forget", 0))
    return ctx.ir(node, node.op_type, inputs, attrs, outputs)
