"""Shared test helpers: model builders, the reference comparison, fixture paths."""
from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import helper, numpy_helper

import runtime as ev
from runtime.events import Events

ONNX_DATA = Path(onnx.__file__).parent / "backend" / "test" / "data"
FIXTURES = Path(__file__).resolve().parents[2] / "shared" / "fixtures"


def need_fixtures():
    if not FIXTURES.is_dir():
        pytest.skip(f"fixtures not found at {FIXTURES}")


def one_node_model(op, inputs, attrs=None, opset=13, n_outputs=1, seed=0, domain=""):
    """A model of one node. `inputs`: a shape tuple (a graph input), an ndarray (an initializer), or None (omitted)."""
    rng = np.random.default_rng(seed)
    names, graph_inputs, inits = [], [], []
    for i, spec in enumerate(inputs):
        if spec is None:
            names.append("")
            continue
        name = f"in{i}"
        names.append(name)
        if isinstance(spec, np.ndarray):
            inits.append(numpy_helper.from_array(spec, name))
        else:
            graph_inputs.append(helper.make_tensor_value_info(name, onnx.TensorProto.FLOAT, list(spec)))
    outs = [f"out{i}" for i in range(n_outputs)]
    node = helper.make_node(op, names, outs, name=f"the_{op.lower()}", domain=domain, **(attrs or {}))
    graph = helper.make_graph([node], "one", graph_inputs,
                              [helper.make_tensor_value_info(o, onnx.TensorProto.FLOAT, None) for o in outs], inits)
    return with_output_shapes(helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)], ir_version=8))


def with_output_shapes(model):
    """onnx's checker wants every graph output typed with a shape: take them from shape inference."""
    return onnx.shape_inference.infer_shapes(model)


def assert_matches_ort(model, feeds=None, tol=1e-4, shapes=None):
    loaded = ev.load_model(model)
    feeds = ev.random_feeds(loaded, shapes) if feeds is None else feeds
    report = ev.compare_with_onnxruntime(loaded, feeds)
    assert report["worst_rel_l2"] <= tol, report
    return report


def randomize_constant_of_shape_weights(proto: onnx.ModelProto, seed=0) -> onnx.ModelProto:
    """Replace the light models' ConstantOfShape(0.02) weights by seeded random ones of the same shapes.

    Weights into Conv/Gemm get He scaling so activations stay finite; BatchNorm
    scales and variances lie in [0.5, 1.5]; every other vector in [-0.1, 0.1].
    """
    model = copy.deepcopy(proto)
    rng = np.random.default_rng(seed)
    inits = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
    uses = {}
    for node in model.graph.node:
        for index, name in enumerate(node.input):
            uses.setdefault(name, []).append((node, index))
    for node in model.graph.node:
        if node.op_type != "ConstantOfShape" or node.input[0] not in inits:
            continue
        shape = tuple(int(d) for d in inits[node.input[0]])
        users = uses.get(node.output[0], [])
        if any(u.op_type in ("Conv", "Gemm") and i == 1 for u, i in users):
            gemm = next((u for u, i in users if u.op_type == "Gemm"), None)
            trans_b = gemm is not None and any(a.name == "transB" and a.i for a in gemm.attribute)
            fan_in = int(np.prod(shape[1:])) if gemm is None or trans_b else shape[0]
            value = rng.standard_normal(shape) * np.sqrt(2.0 / fan_in)
        elif any(u.op_type == "BatchNormalization" and i in (1, 4) for u, i in users):
            value = rng.uniform(0.5, 1.5, shape)
        else:
            value = rng.uniform(-0.1, 0.1, shape)
        tensor = numpy_helper.from_array(value.astype(np.float32))
        node.op_type = "Constant"
        del node.input[:]
        del node.attribute[:]
        node.attribute.append(helper.make_attribute("value", tensor))
    return model


def load_events(relative: str) -> Events:
    z = np.load(FIXTURES / "events" / relative)
    width = int(z["width"]) if "width" in z.files else int(z["x"].max()) + 1
    height = int(z["height"]) if "height" in z.files else int(z["y"].max()) + 1
    return Events(z["t"].astype(np.int64), z["x"], z["y"], z["p"], width, height)
