"""The bundled default model: a small FireNet-like recurrent CNN the project builds itself.

conv(5->16) + ReLU, a ConvGRU(16) whose state is a graph input/output pair,
a residual conv block, and a 1-channel head. Weights are seeded He-scaled
random values: the model exercises every increment rule the real FireNet
does (Conv, ReLU, Sigmoid, Tanh, a product of two variables, 1 - z, Concat,
recurrent state) without shipping third-party weights.
"""
from __future__ import annotations

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

HEIGHT, WIDTH, BINS, HIDDEN = 96, 128, 5, 16


def build_default_model(height: int = HEIGHT, width: int = WIDTH, seed: int = 0) -> onnx.ModelProto:
    rng = np.random.default_rng(seed)
    inits, nodes = [], []

    def conv(name, x, cin, cout, k=3):
        w = (rng.standard_normal((cout, cin, k, k)) * np.sqrt(2.0 / (cin * k * k))).astype(np.float32)
        b = (rng.standard_normal(cout) * 0.05).astype(np.float32)
        inits.extend([numpy_helper.from_array(w, f"{name}.weight"), numpy_helper.from_array(b, f"{name}.bias")])
        nodes.append(helper.make_node("Conv", [x, f"{name}.weight", f"{name}.bias"], [name], name=name,
                                      pads=[k // 2] * 4, kernel_shape=[k, k]))
        return name

    def op(kind, inputs, name, **attrs):
        nodes.append(helper.make_node(kind, inputs, [name], name=name, **attrs))
        return name

    inits.append(numpy_helper.from_array(np.ones(1, np.float32), "one"))
    x = op("Relu", [conv("head", "voxel", BINS, HIDDEN)], "head_relu")
    xh = op("Concat", [x, "state"], "gru_xh", axis=1)
    z = op("Sigmoid", [conv("gru_update", xh, 2 * HIDDEN, HIDDEN)], "gru_z")
    r = op("Sigmoid", [conv("gru_reset", xh, 2 * HIDDEN, HIDDEN)], "gru_r")
    x_rh = op("Concat", [x, op("Mul", [r, "state"], "gru_rh")], "gru_xrh", axis=1)
    n = op("Tanh", [conv("gru_candidate", x_rh, 2 * HIDDEN, HIDDEN)], "gru_n")
    keep = op("Mul", [op("Sub", ["one", z], "gru_1mz"), "state"], "gru_keep")
    h = op("Add", [keep, op("Mul", [z, n], "gru_zn")], "state_out")
    y = op("Relu", [conv("res1", h, HIDDEN, HIDDEN)], "res1_relu")
    y = op("Relu", [op("Add", [conv("res2", y, HIDDEN, HIDDEN), h], "res_add")], "res_relu")
    op("Sigmoid", [conv("pred", y, HIDDEN, 1, k=1)], "image")

    def tensor(name, channels):
        return helper.make_tensor_value_info(name, TensorProto.FLOAT, [1, channels, height, width])

    graph = helper.make_graph(nodes, "evconv_default_firenet", [tensor("voxel", BINS), tensor("state", HIDDEN)],
                              [tensor("image", 1), tensor("state_out", HIDDEN)], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)], ir_version=8,
                              producer_name="evconv")
    onnx.checker.check_model(model)
    return model
