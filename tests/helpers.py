"""Shared test helpers: model builders, the reference comparison, fixture paths."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import helper, numpy_helper

import evconv as ev
from evconv.events import Events

ONNX_DATA = Path(onnx.__file__).parent / "backend" / "test" / "data"
FIXTURES = Path(os.environ.get("EVCONV_FIXTURES", Path(__file__).resolve().parents[2] / "shared" / "fixtures"))


def cuda_available() -> bool:
    try:
        import torch
    except ImportError:
        return False
    return torch.cuda.is_available()


def triton_available() -> bool:
    try:
        import triton  # noqa: F401
    except ImportError:
        return False
    return True


# every incremental executor runs the semantics tests (tests/conftest.py)
INCREMENTAL_EXECUTORS = ["numpy"] + (["triton"] if triton_available() else [])


def interpreted(executor: str) -> bool:
    """Triton kernels in the interpreter (no GPU): slow, so such cases run fewer and smaller steps."""
    return executor == "triton" and not cuda_available()


def need_fixtures():
    if not FIXTURES.is_dir():
        pytest.skip(f"fixtures not found at {FIXTURES}")


def one_node_model(op, inputs, attrs=None, opset=13, n_outputs=1, domain="", output_type=onnx.TensorProto.FLOAT):
    """A model of one node. `inputs`: a shape tuple (a graph input), an ndarray (an initializer), or None (omitted)."""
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
                              [helper.make_tensor_value_info(o, output_type, None) for o in outs], inits)
    return with_output_shapes(helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)], ir_version=8))


def with_output_shapes(model):
    """onnx's checker wants every graph output typed with a shape: take them from shape inference."""
    return onnx.shape_inference.infer_shapes(model)


def skip_unless_onnxruntime_loads(proto: onnx.ModelProto) -> None:
    """Skip a case the installed onnxruntime cannot load (an opset or an attribute newer than it: a GPU
    machine's older onnxruntime), naming its version: there is no reference to compare with there."""
    import onnxruntime

    try:
        onnxruntime.InferenceSession(proto.SerializeToString(), providers=["CPUExecutionProvider"])
    except Exception as exc:  # (onnxruntime raises its own types)
        pytest.skip(f"onnxruntime {onnxruntime.__version__} cannot load the case: {str(exc).splitlines()[0][:200]}")


def assert_matches_ort(model, feeds=None, tol=1e-4, shapes=None):
    loaded = ev.load_model(model)
    skip_unless_onnxruntime_loads(loaded.proto)
    feeds = ev.random_feeds(loaded, shapes) if feeds is None else feeds
    report = ev.compare_with_onnxruntime(loaded, feeds)
    assert report["worst_rel_l2"] <= tol, report
    return report


def load_events(relative: str) -> Events:
    z = np.load(FIXTURES / "events" / relative)
    width = int(z["width"]) if "width" in z.files else int(z["x"].max()) + 1
    height = int(z["height"]) if "height" in z.files else int(z["y"].max()) + 1
    return Events(z["t"].astype(np.int64), z["x"], z["y"], z["p"], width, height)
