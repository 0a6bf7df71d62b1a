"""IncrementalSession: a model run step by step on increments, refreshed densely every N steps."""
from __future__ import annotations

import warnings
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import onnx

from .importers import OnnxModel, load_model

from .errors import FeedNameError, FeedShapeError, GraphError
from .ir import named_state_pairs
from .executors import dense_executor, incremental_executor_class
from .executors.base import IncrementalExecutor, LayerStats
from .passes import insert_sparsifiers, insert_state_sparsifiers
from .planner import plan
from .session import InferenceSession, check_finite, onnxruntime_session
from .tiles import TileSpec

def stream_input(inputs: list[str], outputs: list[str]) -> str:
    """The input an event stream feeds: the first whose name stem no output repeats (find_state_pairs' rule
    on names alone, before any shape is bound: prev_state_1, h0 are states wherever the graph lists them)."""
    named = named_state_pairs(inputs, outputs)
    return next((name for name in inputs if not named[name]), inputs[0])


def find_state_pairs(graph) -> dict[str, str]:
    """Recurrent state: graph input -> graph output with the same shape and the same name stem
    (prev_state_1 -> new_state_1, h0 -> h0_out)."""
    pairs = {}
    for inp, named in named_state_pairs(graph.inputs, graph.outputs).items():
        matches = [o for o in named if graph.values[o].shape == graph.values[inp].shape]
        if len(matches) == 1:
            pairs[inp] = matches[0]
    return pairs


@dataclass
class StepStats:
    step: int
    refreshed: bool
    layers: list[LayerStats] = field(default_factory=list)
    inputs: dict[str, float] = field(default_factory=dict)  # active tile fraction of each input increment
    reset_non_finite: list[str] = field(default_factory=list)  # sparsifiers whose statistics a refresh zeroed
    refresh_started: bool = False  # an overlapped refresh of this step's inputs ran beside it (loaded next step)

    @property
    def dense_flops(self) -> int:
        return sum(l.dense_flops for l in self.layers)

    @property
    def executed_flops(self) -> int:
        return sum(l.executed_flops for l in self.layers)

    @property
    def skipped_fraction(self) -> float:
        return 1.0 - self.executed_flops / self.dense_flops if self.dense_flops else 0.0


class IncrementalSession:
    """Runs a model on increments (DESIGN.md sections 2-5).

    threshold: t_p of every sparsifier (k = t_p x RMS of the rolling average of its input increments);
    thresholds: per-layer overrides {layer name: t_p}; sparsify: "default" (before every Conv,
    ConvTranspose, Gemm), "none" or a list of layer names; refresh_every: dense refresh period;
    tile: TileSpec; state_map: {state input: state output}, found by name and shape when omitted;
    refresh_with: "onnxruntime" (intermediates exposed as extra outputs) or a dense executor's name
    ("numpy"; "torch", on the incremental executor's device); None: torch on a GPU executor, else onnxruntime,
    or NumPy's where a value the refresh needs exists only in evconv's IR (a lowered op's, QLinearConv's);
    executor: an incremental executor's name (runtime.executors), else the default on `device`;
    device: "cpu" or "cuda"; None: the named executor's own choice (Triton: the GPU when there is one),
    else "cpu";
    gate: "element" (round each value), "tile" (emit whole tiles whose carried RMS passes k) or "budget"
    (the same, at most a `budget` fraction of the tiles per step); history: how many steps' StepStats
    `history` keeps (the newest; None: all), so a live stream's memory stays bounded; state_threshold:
    t_p of a sparsifier on each recurrent state input (None: the fed-back state is not gated); layer_stats:
    False keeps no per-layer stats (history's steps have no layers, so no skipped work either), and on a GPU
    each step then replays one captured CUDA graph with nothing read back: the fast path; precision: of the
    convolutions: "fp32" (the default: exact), or on the Triton executor "tf32" (as torch lets cuDNN
    convolutions run by default; increments and weights rounded to the nearest TF32 value, the increments'
    rounding carried in the sparsifiers' residuals) or "fp16" (half-precision increments, fp32 weights and
    sums);
    overlap_refresh: a due refresh (after the first step) runs its dense pass beside an incremental step of
    the same inputs, and the dense values are loaded before the next step's increment (on a GPU the dense
    graph replays on a second CUDA stream: a refresh step costs about an incremental one, not a dense pass
    more); that step's output is then the incremental one, the next step's is as after a refresh. None: on
    where the refresh runs on a CUDA device.
    """

    def __init__(self, model, input_shapes=None, threshold=0.1, refresh_every=100, tile=TileSpec(),
                 sparsify="default", thresholds=None, state_map=None, refresh_with: str | None = None,
                 executor: str | None = None, device: str | None = None, gate: str = "element", budget: float = 1.0,
                 history: int | None = 1000, state_threshold: float | None = None, layer_stats: bool = True,
                 precision: str | None = None, overlap_refresh: bool | None = None):
        self.model: OnnxModel = model if isinstance(model, OnnxModel) else load_model(model)
        input_shapes = self.model.input_shapes(input_shapes, state_map)
        self.graph = self.model.bind(input_shapes)
        self.sparsifiers = insert_sparsifiers(self.graph, sparsify, threshold, thresholds, gate, budget)
        self.state_map = dict(find_state_pairs(self.graph) if state_map is None else state_map)
        for s_in, s_out in self.state_map.items():
            if s_in not in self.graph.inputs or s_out not in self.graph.outputs:
                raise GraphError(f"state map {s_in} -> {s_out}: needs a graph input (one of {self.graph.inputs}) and a "
                                 f"graph output (one of {self.graph.outputs})")
            shapes = [list(self.graph.values[name].shape) for name in (s_in, s_out)]
            if shapes[0] != shapes[1]:
                raise GraphError(f"state map {s_in} -> {s_out}: the output fed back must have the input's shape "
                                 f"{shapes[0]}, not {shapes[1]}")
        if state_threshold is not None:
            self.sparsifiers += insert_state_sparsifiers(self.graph, self.state_map, state_threshold, gate, budget)
        self.inputs = [n for n in self.graph.inputs if n not in self.state_map]
        # the outputs that matter to the user: not recurrent states (all outputs if every one is a state)
        self.primary_outputs = [o for o in self.graph.outputs if o not in self.state_map.values()] or list(self.graph.outputs)
        if refresh_every < 0:
            raise GraphError(f"refresh_every {refresh_every}: a number of steps, >= 0 (0: never refresh)")
        self.refresh_every, self.tile, self.history_limit = refresh_every, tile, history
        self.plan = plan(self.graph, tile)
        self.executor: IncrementalExecutor = incremental_executor_class(executor, device or "cpu")(
            self.graph, self.plan, tile, self.state_map, device=device, precision=precision)
        self.executor.collect_stats = layer_stats
        where = str(getattr(self.executor, "device", "cpu"))
        ir_only = self._ir_only(self._onnx_names(self.executor.needed_dense_values()).values())
        self.refresh_with = refresh_with = refresh_with or ("torch" if where.startswith("cuda") else
                                                            "numpy" if ir_only else "onnxruntime")
        # a dense executor other than NumPy's refreshes on the incremental executor's device
        self._dense_executor = None if refresh_with == "onnxruntime" else dense_executor(
            refresh_with, "cpu" if refresh_with == "numpy" else where)
        # and there nothing crosses to the host
        self._refresh_on_device = hasattr(self._dense_executor, "run_tensors") and \
            self._dense_executor.device == getattr(self.executor, "device", None)
        self.overlap_refresh = (self._refresh_on_device and self._dense_executor.device.type == "cuda"
                                if overlap_refresh is None else overlap_refresh)
        self._dense_session = None
        self._checker = InferenceSession(self.model, input_shapes)
        self.reset()

    def reset(self) -> None:
        self.executor.reset()
        self._started_refresh = None  # (dense values, feeds) of an overlapped refresh, loaded at the next step
        self.steps = 0
        self.history: deque[StepStats] = deque(maxlen=self.history_limit)

    def warm_up(self) -> None:
        """Compile the executor's kernels now (the Triton executor's take seconds on first use) and build the
        refresh's dense path (onnxruntime with the intermediates exposed, or the dense graph captured on the
        GPU) by one dense pass on zero inputs, leaving the state as it was: so that no timed step includes
        compiling or building (a first refresh costs many later ones)."""
        self.executor.warm_up()
        zeros = {name: np.zeros(self.graph.values[name].shape, self.graph.values[name].dtype) for name in self.inputs}
        self.dense_values(self.executor.dense_feeds(zeros, on_device=self._refresh_on_device))

    # ---------------------------------------------------------------- stepping
    def step(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Next input values (not the state inputs) -> full outputs (running sums)."""
        feeds = self.checked(feeds)
        return self._next(lambda: feeds, lambda: self.executor.increments_from(feeds))  # differences of checked feeds

    def step_increment(self, increments: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Like step, given the input increments x(n) - x(n-1) directly (as built from events)."""
        return self._next(lambda: self.executor.inputs_after(increments), lambda: self._checked_increments(increments))

    def run_events(self, windows):
        """Feed (x(n), x↑(n)) pairs, as sliding_windows / StreamWindows yield them, to the model's one
        non-state input; yield the outputs of each step. The increments are used as they are (for
        counts, built from the events that entered and left the window); refreshes take x(n)."""
        if len(self.inputs) != 1:
            raise FeedNameError(f"run_events feeds one input; the model has {self.inputs} besides its state "
                                f"{sorted(self.state_map)}: use step() with every input")
        (name,) = self.inputs
        expected = self.graph.values[name].shape
        for x, increment in windows:
            if increment.shape != expected:
                raise FeedShapeError(f"input '{name}' expects {expected}; the event windows give {increment.shape}")
            yield self._next(lambda: {name: x}, lambda: self._checked_increments({name: increment}))

    def _next(self, inputs, increments) -> dict[str, np.ndarray]:
        """The next step from its inputs x(n) or its increments (each made when wanted, after an overlapped
        refresh is loaded): a refresh when one is due (overlapped: its dense pass started, then an
        incremental step), else an incremental step."""
        reset = self._load_started_refresh()
        if not self._refresh_due():
            return self._advance(increments(), reset)
        if not (self.overlap_refresh and self.steps):
            return self.refresh(inputs())
        # copies of the feeds, which a stream may overwrite (dense_feeds copies the state inputs as they are now)
        full = self.executor.dense_feeds({k: np.array(v) for k, v in inputs().items()},
                                         on_device=self._refresh_on_device)
        self._started_refresh = self.dense_values(full, background=True), full
        return self._advance(increments(), reset, refresh_started=True)

    def _load_started_refresh(self) -> list[str]:
        """An overlapped refresh's dense values loaded (waiting for them on the GPU); the sparsifiers whose
        non-finite statistics it zeroed."""
        if self._started_refresh is None:
            return []
        (values, full), self._started_refresh = self._started_refresh, None
        if self._refresh_on_device:
            self._dense_executor.join()
        return self._load(values, full)

    def _refresh_due(self) -> bool:
        return not self.steps or bool(self.refresh_every) and self.steps % self.refresh_every == 0

    @staticmethod
    def _checked_increments(increments):
        for name, value in increments.items():
            check_finite(name, np.asarray(value), "the increment of input")
        return increments

    def _advance(self, increments, reset=(), refresh_started=False):
        layers = self.executor.step(increments)
        self.history.append(StepStats(self.steps, False, layers, dict(self.executor.input_activity), list(reset),
                                      refresh_started))
        self.steps += 1
        return self.executor.outputs()

    def refresh(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """A dense pass on the true inputs re-initialises every accumulator, output sum, residual and scale."""
        self._started_refresh = None  # (an overlapped one of an earlier step: superseded)
        full = self.executor.dense_feeds(feeds, on_device=self._refresh_on_device)
        reset = self._load(self.dense_values(full), full)
        self.history.append(StepStats(self.steps, True, self.executor.refresh_stats(), reset_non_finite=reset))
        self.steps += 1
        return self.executor.outputs()

    def _load(self, values, full) -> list[str]:
        reset = self.executor.load_dense(values, full)
        if reset:
            warnings.warn(f"step {self.steps}: non-finite values had got into the rolling statistics of "
                          f"{', '.join(reset)} (an overflow inside the model); this refresh zeroed them",
                          RuntimeWarning, stacklevel=3)
        return reset

    # ---------------------------------------------------------------- dense values
    def dense_values(self, feeds: dict[str, np.ndarray], background: bool = False) -> dict[str, np.ndarray]:
        """Every value a refresh needs, from one dense run (`background`: on a GPU, beside the work queued
        next; the dense executor's join() waits for it)."""
        needed = self.executor.needed_dense_values()
        if self._refresh_on_device:  # (on CUDA one captured graph; load_dense copies out of it at once)
            return self._dense_executor.run_captured(self.graph, feeds, keep=needed, background=background)
        if self._dense_executor is not None:
            return self._dense_executor.run(self.graph, feeds, keep=needed)
        names = self._onnx_names(needed)
        wanted = sorted(set(names.values()))
        values = dict(zip(wanted, self._onnxruntime_with(wanted).run(wanted, feeds)))
        return {name: values[names[name]] for name in needed}

    def _onnx_names(self, needed) -> dict[str, str]:
        """{IR value: the value onnxruntime computes for it}: a sparsifier's output is its input when dense."""
        source = {n.outputs[0]: n.inputs[0] for n in self.graph.nodes if n.op == "Sparsify"}
        return {name: source.get(name, name) for name in needed}

    def _ir_only(self, names) -> list[str]:
        """Of the values onnxruntime would be asked for, those the ONNX model lacks (a lowered op's)."""
        graph = self.model.proto.graph
        known = {v for n in graph.node for v in n.output} | {i.name for i in graph.input}
        return sorted(set(names) - known)

    def _onnxruntime_with(self, wanted):
        """onnxruntime with the wanted intermediates exposed as extra graph outputs (built once)."""
        if self._dense_session is None:
            proto = onnx.ModelProto()
            proto.CopyFrom(self.model.proto)
            present = {o.name for o in proto.graph.output}
            missing = self._ir_only(wanted)
            if missing:
                raise GraphError(f"values {missing[:5]} exist only in evconv's IR; use refresh_with='numpy'")
            for name in sorted(set(wanted) - present):
                value = self.graph.values[name]
                elem = onnx.helper.np_dtype_to_tensor_dtype(value.dtype)
                proto.graph.output.append(onnx.helper.make_tensor_value_info(name, elem, list(value.shape)))
            self._dense_session = onnxruntime_session(load_model(proto, strict=False, name=self.model.source))
        return self._dense_session

    def checked(self, feeds: dict) -> dict:
        """The step's feeds checked against the inputs (a float16 model's float16 feeds widened to float32)."""
        unknown, missing = set(feeds) - set(self.inputs), set(self.inputs) - set(feeds)
        if unknown or missing:
            raise FeedNameError(f"step() takes the inputs {self.inputs} (state inputs {sorted(self.state_map)} come "
                                f"from the session); got {sorted(feeds)}")
        return self._checker.check_feeds(feeds, self.inputs)

    # ---------------------------------------------------------------- reports
    def memory_report(self) -> dict:
        return dict(total_bytes=self.plan.total_bytes, temporary_bytes=self.plan.temporaries.total_bytes,
                    executor_bytes=self.executor.own_bytes(), by_node=self.plan.bytes_by_node(),
                    buffers=[dict(kind=b.kind, value=b.value, node=b.node, bytes=b.nbytes) for b in self.plan.buffers])
