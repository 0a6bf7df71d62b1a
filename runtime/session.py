"""The public API: load a model, run it densely, compare with onnxruntime."""
from __future__ import annotations

import numpy as np
import onnx

from .importers import OnnxModel, load_model
from .importers.onnx_model import check_memory

from .errors import FeedDtypeError, FeedNameError, FeedShapeError, FeedValueError, ModelLoadError
from .executors import dense_executor
from .ir import Graph


def _as_model(model) -> OnnxModel:
    return model if isinstance(model, OnnxModel) else load_model(model)


class InferenceSession:
    """Modelled on onnxruntime.InferenceSession.

    input_shapes fixes symbolic dims up front; otherwise each run binds the
    shapes of its feeds (bound graphs are cached per shape). executor: a dense
    executor's name (runtime.executors), else the default on `device` (the
    NumPy interpreter on the CPU).
    """

    def __init__(self, model, input_shapes: dict | None = None, executor: str | None = None, device: str = "cpu"):
        self.model = _as_model(model)
        self.executor = dense_executor(executor, device)
        self._graphs: dict[tuple, Graph] = {}
        if input_shapes is not None or not any(spec.symbolic for spec in self.model.inputs):
            self.graph_for(self.model.input_shapes(input_shapes))

    def get_inputs(self):
        return self.model.inputs

    def get_outputs(self) -> list[str]:
        return list(self.model.outputs)

    def graph_for(self, shapes: dict) -> Graph:
        key = tuple(sorted((k, tuple(v)) for k, v in shapes.items()))
        if key not in self._graphs:
            self._graphs[key] = self.model.bind(shapes)
        return self._graphs[key]

    def check_feeds(self, feeds: dict, names: list[str] | None = None) -> dict[str, np.ndarray]:
        """Names, dtypes and shapes of the feeds against the model's inputs (`names`: only those)."""
        expected = {spec.name: spec for spec in self.model.inputs if names is None or spec.name in names}
        unknown, missing = set(feeds) - set(expected), set(expected) - set(feeds)
        if unknown or missing:
            raise FeedNameError(f"feeds {sorted(feeds)} do not match the model's inputs {sorted(expected)}"
                                + (f"; unknown: {sorted(unknown)}" if unknown else "")
                                + (f"; missing: {sorted(missing)}" if missing else ""))
        checked = {}
        for name, value in feeds.items():
            value, spec = np.asarray(value), expected[name]
            if value.dtype == np.float16 and name in self.model.float16_inputs:
                value = value.astype(np.float32)  # (the model was float16: evconv runs it widened)
            if value.dtype != spec.dtype:
                raise FeedDtypeError(f"input '{name}' expects dtype {spec.dtype}, got {value.dtype}")
            if value.ndim != len(spec.shape) or any(isinstance(d, int) and d != s for d, s in zip(spec.shape, value.shape)):
                raise FeedShapeError(f"input '{name}' expects shape [{', '.join(str(d) for d in spec.shape)}], "
                                     f"got {list(value.shape)}")
            check_finite(name, value)
            checked[name] = value
        return checked

    def run(self, output_names: list[str] | None, feeds: dict) -> list[np.ndarray]:
        feeds = self.check_feeds(feeds)
        graph = self.graph_for({k: v.shape for k, v in feeds.items()})
        names = output_names or graph.outputs
        bad = [n for n in names if n not in graph.outputs]
        if bad:
            raise FeedNameError(f"unknown output(s) {bad}; the model's outputs: {graph.outputs}")
        result = self.executor.run(graph, feeds)
        return [result[n] for n in names]


def check_finite(name: str, value: np.ndarray, what: str = "input") -> None:
    """Raise FeedValueError naming how many NaN and Inf values `value` holds and where the first is."""
    if not np.issubdtype(value.dtype, np.floating):
        return
    bad = ~np.isfinite(value)
    if bad.any():
        nan, inf = int(np.isnan(value).sum()), int(np.isinf(value).sum())
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        raise FeedValueError(f"{what} '{name}' holds {nan} NaN and {inf} Inf values (the first at {first}); "
                             "evconv needs finite values")


def onnxruntime_session(model):
    import onnxruntime as ort

    model = _as_model(model)
    options = ort.SessionOptions()
    options.log_severity_level = 3
    # a QDQ model as its spec computes it: with its fusions on, onnxruntime's int8 kernels compute in integers
    # (a test conv with full-range int8 weights came out 20% apart), which no float executor follows
    options.add_session_config_entry("session.disable_quant_qdq", "1")
    # evconv holds several sessions (the dense reference, the refresh check) and runs NumPy between their
    # calls: their pools' threads spinning after each run took the cores from both (evconv profile on 2 cores:
    # the NumPy step 86-93 -> 56-60 ms, onnxruntime's own dense run 13.5-14.4 -> 7.2-7.3; alone 5.2 -> 5.5)
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    try:
        return ort.InferenceSession(model.proto.SerializeToString(), options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types
        raise ModelLoadError(f"{model.source}: onnxruntime cannot load the model: {exc}") from None


def error_stats(actual: np.ndarray, reference: np.ndarray) -> dict:
    actual, reference = np.asarray(actual, np.float64), np.asarray(reference, np.float64)
    diff = np.where(np.isnan(actual) & np.isnan(reference), 0.0, actual - reference)  # NaN where both are NaN agrees
    reference = np.nan_to_num(reference)
    norm = np.linalg.norm(reference)
    return dict(max_abs=float(np.max(np.abs(diff))) if diff.size else 0.0,
                rel_l2=float(np.linalg.norm(diff) / norm) if norm > 0 else float(np.linalg.norm(diff)))


def compare_with_onnxruntime(model, feeds: dict, session: InferenceSession | None = None) -> dict:
    """Run both and report {outputs: {name: {max_abs, rel_l2}}, worst_rel_l2}. A model ending in Softmax
    also gets `logits` (its input, compared the same way, and counted in worst_rel_l2): saturated
    probabilities can agree exactly while the logits differ."""
    session = session or InferenceSession(model)
    feeds = session.check_feeds(feeds)  # (a float16 model's float16 feeds, widened as evconv runs it)
    ours = dict(zip(session.get_outputs(), session.run(None, feeds)))
    theirs = dict(zip(session.get_outputs(), onnxruntime_session(session.model).run(None, feeds)))
    report = dict(outputs={name: error_stats(ours[name], theirs[name]) for name in ours})
    proto = session.model.proto
    if proto.graph.node and proto.graph.node[-1].op_type == "Softmax":
        logits = load_model(logits_model(proto), strict=False, name=session.model.source)
        report["logits"] = compare_with_onnxruntime(logits, feeds)["outputs"]
    compared = list(report["outputs"].values()) + list(report.get("logits", {}).values())
    return dict(report, worst_rel_l2=max((o["rel_l2"] for o in compared), default=0.0))


def logits_model(proto: onnx.ModelProto) -> onnx.ModelProto:
    """The model with its final Softmax's input (the logits) as its output; others as they are.

    Softmax hides errors: with random weights ResNet-50's and ShuffleNet's probabilities saturate to one-hot
    (any small error gives exactly the same output), and with the shipped 0.02 weights SqueezeNet's logits
    are all ~6.8e9, equal up to rounding, so its softmax turns ulp-level differences into O(1) ones."""
    if proto.graph.node[-1].op_type != "Softmax":
        return proto
    model = onnx.ModelProto()
    model.CopyFrom(proto)
    last = model.graph.node[-1]
    model.graph.node.pop()
    del model.graph.output[:]
    shape = [d.dim_value for d in proto.graph.output[0].type.tensor_type.shape.dim]  # softmax keeps the shape
    model.graph.output.append(onnx.helper.make_tensor_value_info(last.input[0], onnx.TensorProto.FLOAT, shape))
    return model


def random_feeds(model, shapes: dict | None = None, seed: int = 0) -> dict[str, np.ndarray]:
    """Seeded random inputs: normal floats, small non-negative integers."""
    model = _as_model(model)
    rng = np.random.default_rng(seed)
    feeds, shapes = {}, model.input_shapes(shapes)
    check_memory([(shape, np.float64) for shape in shapes.values()], shapes, "random inputs (drawn in float64)")
    for name, shape in shapes.items():
        dtype = next(s.dtype for s in model.inputs if s.name == name)
        if np.issubdtype(dtype, np.floating):
            feeds[name] = rng.standard_normal(shape).astype(dtype)
        elif dtype == np.bool_:
            feeds[name] = rng.random(shape) < 0.5
        else:
            feeds[name] = rng.integers(0, 4, shape).astype(dtype)
    return feeds
