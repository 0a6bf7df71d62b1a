"""Fuzzed graphs: random small CNNs built from the supported ops (conv geometries, activations, pools,
concat/split, residual adds, products, resize), exported with onnx.helper and checked dense against
onnxruntime and incremental at t_p = 0 against dense over random-walk steps. hypothesis shrinks a failure
to a minimal layer list; keep such cases as @example regressions."""
from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from onnx import TensorProto, helper, numpy_helper

import evconv as ev
from evconv.validation import random_walk, validate

LAYERS = ["conv", "depthwise", "act", "pool", "add", "mul", "concat", "split", "resize"]
ACTIVATIONS = ["Relu", "LeakyRelu", "Sigmoid", "Tanh"]


class _Builder:
    """Layers applied to the newest value; values keep their (C, H, W) so joins find a partner."""

    def __init__(self, channels, height, width, rng):
        self.nodes, self.inits, self.rng, self.names = [], [], rng, 0
        self.values = [("x", (channels, height, width))]

    def _name(self, stem):
        self.names += 1
        return f"{stem}{self.names}"

    def _weight(self, shape):
        name = self._name("w")
        self.inits.append(numpy_helper.from_array(self.rng.standard_normal(shape).astype(np.float32) * 0.5, name))
        return name

    def _emit(self, op, inputs, shape, **attrs):
        out = self._name(op.lower())
        self.nodes.append(helper.make_node(op, inputs, [out], name=out, **attrs))
        self.values.append((out, shape))
        return out

    def apply(self, layer, choice):
        name, (c, h, w) = self.values[-1]
        same = [v for v, s in self.values[:-1] if s == (c, h, w)] or [name]  # else with itself: x + x, x * x
        same_hw = [(v, s) for v, s in self.values[:-1] if s[1:] == (h, w)]
        if layer == "conv":
            k, stride, dilation, m = [(1, 1, 1, 3), (3, 1, 1, 4), (3, 2, 1, 5), (5, 1, 1, 3), (3, 1, 2, 4)][choice % 5]
            pad = dilation * (k - 1) // 2
            ho, wo = ((d + 2 * pad - dilation * (k - 1) - 1) // stride + 1 for d in (h, w))
            if min(ho, wo) < 1:
                return
            self._emit("Conv", [name, self._weight((m, c, k, k)), self._weight((m,))], (m, ho, wo),
                       kernel_shape=[k, k], strides=[stride, stride], dilations=[dilation, dilation], pads=[pad] * 4)
        elif layer == "depthwise":
            self._emit("Conv", [name, self._weight((c, 1, 3, 3))], (c, h, w), kernel_shape=[3, 3], pads=[1] * 4, group=c)
        elif layer == "act":
            op = ACTIVATIONS[choice % len(ACTIVATIONS)]
            self._emit(op, [name], (c, h, w), **({"alpha": 0.1} if op == "LeakyRelu" else {}))
        elif layer == "pool" and min(h, w) >= 2:
            op = ("MaxPool", "AveragePool")[choice % 2]
            self._emit(op, [name], (c, h // 2, w // 2), kernel_shape=[2, 2], strides=[2, 2])
        elif layer in ("add", "mul"):
            self._emit(layer.capitalize(), [name, same[choice % len(same)]], (c, h, w))
        elif layer == "concat" and same_hw:
            other, (oc, _, _) = same_hw[choice % len(same_hw)]
            self._emit("Concat", [name, other], (c + oc, h, w), axis=1)
        elif layer == "split" and c >= 2:
            first, second = self._name("split_a"), self._name("split_b")
            split = self._name("sizes")
            self.inits.append(numpy_helper.from_array(np.array([c // 2, c - c // 2], np.int64), split))
            self.nodes.append(helper.make_node("Split", [name, split], [first, second], name=first, axis=1))
            self._emit("Concat", [second, first], (c, h, w), axis=1)  # halves swapped back together
        elif layer == "resize" and max(h, w) <= 8:
            scales = self._name("scales")
            self.inits.append(numpy_helper.from_array(np.array([1, 1, 2, 2], np.float32), scales))
            self._emit("Resize", [name, "", scales], (c, 2 * h, 2 * w), mode=("nearest", "linear")[choice % 2])

    def model(self):
        (c, h, w), out = self.values[0][1], self.values[-1]
        graph = helper.make_graph(self.nodes, "fuzz", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, c, h, w])],
                                  [helper.make_tensor_value_info(out[0], TensorProto.FLOAT, [1, *out[1]])], self.inits)
        return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])


def build(channels, height, width, layers, seed=0):
    builder = _Builder(channels, height, width, np.random.default_rng(seed))
    for layer, choice in layers:
        builder.apply(layer, choice)
    if len(builder.nodes) == 0:
        builder.apply("act", 0)
    return builder.model()


graphs = st.tuples(st.integers(2, 6), st.integers(5, 12), st.integers(5, 12),
                   st.lists(st.tuples(st.sampled_from(LAYERS), st.integers(0, 9)), min_size=1, max_size=7))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(graphs)
@example((3, 7, 9, [("conv", 2), ("act", 0), ("conv", 1), ("add", 0), ("pool", 1), ("mul", 0)]))
@example((3, 7, 9, [("mul", 0)]))  # found: x * x took (x + x↑)^2 + x↑^2 as its increment (the product rule by name)
@example((4, 8, 8, [("split", 0), ("depthwise", 0), ("concat", 0), ("resize", 1), ("conv", 4)]))
def test_random_graph_dense_and_incremental_match(spec):
    channels, height, width, layers = spec
    model = ev.load_model(build(channels, height, width, layers))
    feeds = ev.random_feeds(model)
    assert ev.compare_with_onnxruntime(model, feeds)["worst_rel_l2"] <= 1e-4
    session = ev.IncrementalSession(model, threshold=0.0, refresh_every=1000)
    rows = validate(session, random_walk({"x": feeds["x"].shape}, 4, density=0.1, seed=1))
    assert max(r["rel_l2"] for r in rows) <= 1e-4, [r["rel_l2"] for r in rows]
