"""What a session needs of an executor: the interface every executor implements.

A dense executor runs a bound graph on full tensors. An incremental executor
keeps the planned state of one stream on its device and advances it by the
increments of the graph inputs; arrays cross the interface as NumPy, what an
executor keeps inside is its own (NumPy arrays, torch tensors on a GPU). The
NumPy executors are the specification the others are tested against.
"""
from __future__ import annotations

import abc
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .. import tiles
from ..cost import node_flops
from ..ir import Graph
from ..rules import Kind, rule_for

if TYPE_CHECKING:
    from ..planner import Plan


class DenseExecutor(abc.ABC):
    name: str

    @abc.abstractmethod
    def run(self, graph: Graph, feeds: dict[str, np.ndarray], keep=frozenset()) -> dict[str, np.ndarray]:
        """The graph outputs plus the values named in `keep`."""


@dataclass(frozen=True)
class LayerStats:
    node: str
    op: str
    active_tiles: int
    total_tiles: int
    dense_flops: int
    executed_flops: int
    dense_fallback: bool
    seconds: float = 0.0  # wall time of the node's increment this step


class IncrementalExecutor(abc.ABC):
    """One stream's incremental state on a device.

    state_map: {state input: state output} of a recurrent model; each step the
    state input's increment is the last state output minus the state it was fed.
    probes: nodes whose output tile mask each step keeps in `probed` (the
    profiler's heatmaps); input_activity: the active tile fraction of each graph
    input's increment in the last step.
    """

    name: str

    def __init__(self, graph: Graph, plan: Plan, spec: tiles.TileSpec, state_map: dict[str, str]):
        self.graph, self.plan, self.spec, self.state_map = graph, plan, spec, dict(state_map)
        self.rules = {node.name: rule_for(graph, node) for node in graph.nodes}
        self.dense_flops = {node.name: node_flops(graph, node) for node in graph.nodes}
        self._refresh_stats: list[LayerStats] | None = None
        self.probes: set[str] = set()
        self.probed: dict[str, np.ndarray] = {}
        self.input_activity: dict[str, float] = {}

    def own_bytes(self) -> int:
        """Memory the executor holds besides the plan's state and step temporaries (the Triton executor's
        weights and kernel buffers: masks, work lists, persistent outputs); 0 where it holds none."""
        return 0

    # ---------------------------------------------------------------- what each executor implements
    @abc.abstractmethod
    def reset(self) -> None:
        """Every state buffer to zero."""

    @abc.abstractmethod
    def load_dense(self, dense: dict[str, np.ndarray], feeds: dict[str, np.ndarray]) -> list[str]:
        """Re-initialise from a dense pass: accumulators, dense-fallback outputs and output sums from
        `dense` (the values `needed_dense_values` names), previous inputs from `feeds`, residuals to 0.
        The sparsifiers' rolling averages and scales describe the stream and are kept, unless a non-finite
        value got into them (an overflow inside): those are zeroed, and their values returned."""

    @abc.abstractmethod
    def step(self, increments: dict[str, np.ndarray]) -> list[LayerStats]:
        """Advance by the increments of the non-state inputs (the state feeds back inside); per-layer stats."""

    @abc.abstractmethod
    def outputs(self) -> Mapping[str, np.ndarray]:
        """The running output sums, as NumPy copies (a device executor copies each when it is first read)."""

    @abc.abstractmethod
    def previous_inputs(self, names=None) -> dict[str, np.ndarray]:
        """x(n-1) of the graph inputs `names` (None: all, the state inputs included), as NumPy copies."""

    # ---------------------------------------------------------------- shared: what follows from the rules
    def needed_dense_values(self) -> set[str]:
        """Values a refresh must supply: accumulated inputs, dense-fallback outputs, sparsifier inputs, outputs."""
        names = set(self.graph.outputs)
        for node in self.graph.nodes:
            rule = self.rules[node.name]
            if rule.accumulates:
                names.update(self.graph.variable_inputs(node))
            if rule.dense_fallback:
                names.update(node.outputs)
            if rule.kind is Kind.SPARSIFY:
                names.add(node.inputs[0])
        return names

    def warm_up(self) -> None:
        """Compile what a first step would (an executor whose kernels compile on first use), leaving the
        state as it was: so that no timed step includes compiling. Nothing to do here."""

    def increments_from(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """x(n) - x(n-1) of the given (non-state) inputs."""
        previous = self.previous_inputs(feeds)
        return {name: value - previous[name] for name, value in feeds.items()}

    def inputs_after(self, increments: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """x(n-1) + x↑(n) of the given (non-state) inputs."""
        previous = self.previous_inputs(increments)
        return {name: previous[name] + inc for name, inc in increments.items()}

    def dense_feeds(self, feeds: dict[str, np.ndarray], on_device: bool = False) -> dict[str, np.ndarray]:
        """The non-state feeds plus each state input's current value (its state output's running sum);
        on_device: as the executor's own tensors, for a dense executor on its device."""
        outputs = self.outputs()
        return {**feeds, **{s_in: outputs[s_out] for s_in, s_out in self.state_map.items()}}

    def refresh_stats(self) -> list[LayerStats]:
        """A refresh computes every tile of every layer (the same every time: built once)."""
        if self._refresh_stats is None:
            self._refresh_stats = []
            for node in self.graph.nodes:
                total = int(np.prod(self.spec.grid(self.graph.values[node.outputs[0]].shape)))
                flops = self.dense_flops[node.name]
                self._refresh_stats.append(LayerStats(node.name, node.op, total, total, flops, flops, True))
        return list(self._refresh_stats)
