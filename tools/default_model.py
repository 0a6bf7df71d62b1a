"""The bundled models the project builds itself (seeded He-scaled random weights, no third-party ones).

- `build_default_model` ("default"): a small FireNet-like recurrent CNN. conv(5->16) + ReLU, a ConvGRU(16)
  whose state is a graph input/output pair, a residual conv block, and a 1-channel head: it exercises every
  increment rule the real FireNet does (Conv, ReLU, Sigmoid, Tanh, a product of two variables, 1 - z,
  Concat, recurrent state).
- `build_feedforward_model` ("default-feedforward"): a FireFlowNet-like feed-forward stack (32-channel 3x3
  convs with two residual blocks, a 2-channel flow head): no state, so its increments stay as sparse as
  the input's; the demo's second row shows what evconv skips on such a network.
"""
from __future__ import annotations

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

HEIGHT, WIDTH, BINS, HIDDEN = 96, 128, 5, 16
FEEDFORWARD_CHANNELS = 32


class _Graph:
    """Nodes and seeded weights of a small conv graph, in the order they are added."""

    def __init__(self, seed: int):
        self.rng, self.inits, self.nodes = np.random.default_rng(seed), [], []

    def conv(self, name, x, cin, cout, k=3):
        w = (self.rng.standard_normal((cout, cin, k, k)) * np.sqrt(2.0 / (cin * k * k))).astype(np.float32)
        b = (self.rng.standard_normal(cout) * 0.05).astype(np.float32)
        self.inits.extend([numpy_helper.from_array(w, f"{name}.weight"), numpy_helper.from_array(b, f"{name}.bias")])
        self.nodes.append(helper.make_node("Conv", [x, f"{name}.weight", f"{name}.bias"], [name], name=name,
                                           pads=[k // 2] * 4, kernel_shape=[k, k]))
        return name

    def op(self, kind, inputs, name, **attrs):
        self.nodes.append(helper.make_node(kind, inputs, [name], name=name, **attrs))
        return name

    def model(self, name, height, width, inputs, outputs) -> onnx.ModelProto:
        """inputs, outputs: (name, channels) of 1 x channels x height x width tensors."""
        def tensors(specs):
            return [helper.make_tensor_value_info(n, TensorProto.FLOAT, [1, c, height, width]) for n, c in specs]

        graph = helper.make_graph(self.nodes, name, tensors(inputs), tensors(outputs), self.inits)
        model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)], ir_version=8,
                                  producer_name="evconv")
        onnx.checker.check_model(model)
        return model


def build_default_model(height: int = HEIGHT, width: int = WIDTH, seed: int = 0) -> onnx.ModelProto:
    g = _Graph(seed)
    g.inits.append(numpy_helper.from_array(np.ones(1, np.float32), "one"))
    x = g.op("Relu", [g.conv("head", "voxel", BINS, HIDDEN)], "head_relu")
    xh = g.op("Concat", [x, "state"], "gru_xh", axis=1)
    z = g.op("Sigmoid", [g.conv("gru_update", xh, 2 * HIDDEN, HIDDEN)], "gru_z")
    r = g.op("Sigmoid", [g.conv("gru_reset", xh, 2 * HIDDEN, HIDDEN)], "gru_r")
    x_rh = g.op("Concat", [x, g.op("Mul", [r, "state"], "gru_rh")], "gru_xrh", axis=1)
    n = g.op("Tanh", [g.conv("gru_candidate", x_rh, 2 * HIDDEN, HIDDEN)], "gru_n")
    keep = g.op("Mul", [g.op("Sub", ["one", z], "gru_1mz"), "state"], "gru_keep")
    h = g.op("Add", [keep, g.op("Mul", [z, n], "gru_zn")], "state_out")
    y = g.op("Relu", [g.conv("res1", h, HIDDEN, HIDDEN)], "res1_relu")
    y = g.op("Relu", [g.op("Add", [g.conv("res2", y, HIDDEN, HIDDEN), h], "res_add")], "res_relu")
    g.op("Sigmoid", [g.conv("pred", y, HIDDEN, 1, k=1)], "image")
    return g.model("evconv_default_firenet", height, width, [("voxel", BINS), ("state", HIDDEN)],
                   [("image", 1), ("state_out", HIDDEN)])


def build_feedforward_model(height: int = HEIGHT, width: int = WIDTH, seed: int = 0) -> onnx.ModelProto:
    g, c = _Graph(seed), FEEDFORWARD_CHANNELS

    def residual(name, x):
        y = g.op("Relu", [g.conv(f"{name}a", x, c, c)], f"{name}a_relu")
        return g.op("Relu", [g.op("Add", [g.conv(f"{name}b", y, c, c), x], f"{name}_add")], f"{name}_relu")

    x = g.op("Relu", [g.conv("conv1", "voxel", BINS, c)], "conv1_relu")
    x = residual("res1", g.op("Relu", [g.conv("conv2", x, c, c)], "conv2_relu"))
    x = residual("res2", g.op("Relu", [g.conv("conv3", x, c, c)], "conv3_relu"))
    g.op("Tanh", [g.conv("pred", x, c, 2, k=1)], "flow")
    return g.model("evconv_default_fireflownet", height, width, [("voxel", BINS)], [("flow", 2)])
