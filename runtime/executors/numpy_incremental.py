"""The incremental executor on NumPy: the reference for the GPU executor.

Each step maps the increments of the graph inputs to the increments of every
value, node by node, with the rule of the node's op group (DESIGN.md section 2):

- LINEAR, LAYOUT, PRODUCT with one variable: y↑ = L(x↑), constant offsets
  (biases, added constants, pad values, BatchNorm shifts) left out;
- UNARY, POOLING: y↑ = f(x_acc + x↑) - f(x_acc);
- PRODUCT of two variables (bilinear f): y↑ = f(a_acc + a↑, b↑) + f(a↑, b_acc);
- DENSE (and division by a variable): y = f(accumulated inputs), y↑ = y - y_prev;
- SPARSIFY: rounding to multiples of k with the residual carried forward.

Every increment carries a tile mask (runtime.tiles). Convolutions compute only
the output tiles whose receptive field holds a non-zero input pixel, from the
im2col rows of those pixels only, and count the work per (output tile, input
channel block) the way the Triton kernel executes it.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .. import tiles
from ..cost import node_flops
from ..ir import Graph, Node, OpGroup
from ..planner import Plan, is_dense_fallback
from . import numpy_ref
from .numpy_ref import _pad_spatial, _windows


@dataclass
class LayerStats:
    node: str
    op: str
    active_tiles: int
    total_tiles: int
    dense_flops: int
    executed_flops: int
    dense_fallback: bool
    seconds: float = 0.0  # wall time of the node's increment this step


# The sparsifier scale is the paper's "norm of the rolling average of the input to the sparsification
# layer", made size independent: the RMS of an exponential moving average of the layer's input
# increments over about 50 steps (one 50 ms window at 1 ms steps: the mean change per step over the
# window). A 10-step average kept more of the noise in the scale: 1.8% worst error on FireNet over
# 1000 steps at t_p = 0.1, against 0.46-0.57% (README). It is read before the step's update, so the first
# step after reset() rounds nothing, and a GPU kernel can update it in the same pass as the rounding.
ROLLING_WEIGHT = 0.02

MASK_OR_OPS = ("Add", "Sub", "Sum", "Neg")  # an output tile is active where any input tile is
TILE_LOCAL_OPS = MASK_OR_OPS + ("Mul", "BatchNormalization")  # elementwise: work only on active tiles

# inputs that only add a constant offset: left out of increments (they enter at dense steps)
OFFSET_INPUTS = {"Conv": (2,), "ConvTranspose": (2,), "Gemm": (2,), "BatchNormalization": (2,)}


def linear_increment(graph: Graph, node: Node, args: list) -> tuple:
    """L(x↑): the op with its constant offsets removed."""
    args = list(args)
    for i in OFFSET_INPUTS.get(node.op, ()):
        if i < len(args) and args[i] is not None:
            args[i] = None if node.op != "BatchNormalization" else np.zeros_like(args[i])
    if node.op in ("Add", "Sub", "Sum"):
        args = [np.zeros_like(a) if name in graph.constants else a for name, a in zip(node.inputs, args)]
    if node.op == "Pad" and node.attrs["mode"] == "constant":
        node = Node(node.op, node.name, node.inputs, node.outputs, {**node.attrs, "value": 0.0})
    return numpy_ref.run_node(node, args)


def masked_conv(node: Node, x: np.ndarray, w: np.ndarray, out_shape, spec: tiles.TileSpec, in_mask: np.ndarray):
    """Conv of an increment (no bias), computing only output tiles that can be non-zero.

    Returns (y↑, output mask, executed FLOPs). The input mask gives the
    (channel block, tile) pairs the kernel loads; the work counted is, per
    active output tile, its pixels x the channels of every input block with an
    active tile in the tile's receptive field x (outputs per group) x kernel size.
    """
    a = node.attrs
    n, c, h, wd = x.shape
    m, cg, kh, kw = w.shape
    g, ho, wo = a["group"], out_shape[2], out_shape[3]
    geometry = ((kh, kw), a["strides"], a["pads"], a["dilations"], (ho, wo))
    out_tiles = tiles.spatial_tiles(tiles.reach(tiles.pixel_activity(x), *geometry), spec)
    n_i, h_i, w_i = np.nonzero(tiles.tiles_to_pixels(out_tiles, spec, ho, wo))
    y = np.zeros(out_shape, np.float32)
    if out_tiles.all():  # every tile computes: the dense im2col is the same work, without the gather
        y = numpy_ref.conv(node, x, w)
    elif len(n_i):
        win = _windows(_pad_spatial(x, a["pads"]), (kh, kw), a["strides"], a["dilations"])
        cols = win[n_i, :, h_i, w_i].reshape(len(n_i), g, cg * kh * kw).transpose(1, 0, 2)
        wmat = w.reshape(g, m // g, cg * kh * kw).transpose(0, 2, 1)
        y[n_i, :, h_i, w_i] = np.matmul(cols, wmat).transpose(1, 0, 2).reshape(len(n_i), m)
    rf = tiles.reach(tiles.tiles_to_pixels(in_mask, spec, h, wd), *geometry)  # (N, CB, Ho, Wo): block has an active pixel in the window
    rf_tiles = tiles.spatial_tiles(rf.reshape((-1,) + rf.shape[2:]), spec).reshape(rf.shape[:2] + out_tiles.shape[1:])
    pairs = out_tiles[:, None] & rf_tiles
    macs = np.einsum("nbij,ij,b->", pairs.astype(np.int64), tiles.tile_pixels(spec, ho, wo),
                     tiles.block_channels(spec, c)) * (m // g) * kh * kw
    out_mask = np.broadcast_to(out_tiles[:, None], (n, spec.grid(out_shape)[1]) + out_tiles.shape[1:]).copy()
    return y, out_mask, int(2 * macs)


class IncrementalExecutor:
    """Runs steps of increments through a graph with planned state."""

    def __init__(self, graph: Graph, plan: Plan, spec: tiles.TileSpec):
        self.graph, self.plan, self.spec = graph, plan, spec
        self.state = plan.allocate()
        self.temporaries = plan.temporaries.allocate()  # each step's increments and masks live here
        self.dense_flops = {n.name: node_flops(graph, n) for n in graph.nodes}
        self.accumulated = {k[1] for k in self.state if k[0] == "accumulator"}
        self.output_names = set(graph.outputs)
        self.last_use = graph.last_use()
        self.probes: set[str] = set()  # nodes whose output tile mask each step keeps in `probed` (profiler heatmaps)
        self.probed: dict[str, np.ndarray] = {}
        self.input_activity: dict[str, float] = {}  # active tile fraction of each graph input's increment, last step

    # ---------------------------------------------------------------- dense (re)initialisation
    def needed_dense_values(self) -> set[str]:
        """Values a refresh must supply: accumulators, dense-fallback outputs, sparsifier inputs, outputs."""
        names = set(self.accumulated) | set(self.graph.outputs)
        names |= {k[1] for k in self.state if k[0] == "dense_output"}
        names |= {n.inputs[0] for n in self.graph.nodes if n.op == "Sparsify"}
        return names

    def load_dense(self, dense: dict[str, np.ndarray], feeds: dict[str, np.ndarray]) -> None:
        for (kind, name), buf in self.state.items():
            if kind in ("accumulator", "dense_output", "output_sum"):
                buf[...] = dense[name]
            elif kind == "previous_input":
                buf[...] = feeds[name]
            elif kind == "residual":
                buf[...] = 0.0
        # the rolling input average and the scale describe the stream, not the state: a refresh keeps them

    # ---------------------------------------------------------------- one incremental step
    def step(self, increments: dict[str, np.ndarray]) -> list[LayerStats]:
        """Input increments -> every value's increment, node by node; output sums and accumulators updated
        in place (an accumulator once the value's last reader has run); per-layer stats."""
        graph, spec = self.graph, self.spec
        incs, masks = {}, {}
        for name, x in increments.items():
            self._produced(name, x, tiles.tile_mask(x, spec), incs, masks)
        self.input_activity = {name: tiles.active_fraction(masks[name]) for name in increments}
        stats = []
        self.probed = {}
        for index, node in enumerate(graph.nodes):
            start = time.perf_counter()
            outs, out_masks, executed = self._node_increment(node, incs, masks)
            seconds = time.perf_counter() - start
            for name, value, mask in zip(node.outputs, outs, out_masks):
                self._produced(name, value, mask, incs, masks)
            first = masks[node.outputs[0]]
            stats.append(LayerStats(node.name, node.op, tiles.count(first), first.size, self.dense_flops[node.name],
                                    executed, is_dense_fallback(graph, node), seconds))
            if node.name in self.probes:
                self.probed[node.name] = first.copy()
            for name in set(node.inputs):  # temporaries die at their last use: their slots serve later values
                if name and self.last_use.get(name) == index:
                    if name in self.accumulated:
                        self.state[("accumulator", name)] += incs[name]
                    incs.pop(name, None)
                    masks.pop(name, None)
        return stats

    def _produced(self, name, value, mask, incs, masks):
        incs[name], masks[name] = self._place("increment", name, value), self._place("mask", name, mask)
        if name in self.output_names:
            self.state[("output_sum", name)] += incs[name]

    def _place(self, kind: str, name: str, value: np.ndarray) -> np.ndarray:
        """Move a step temporary into its planned slot (NumPy ops allocate their results; the plan bounds
        what a step keeps, and is the allocation plan of a GPU executor)."""
        slot = self.temporaries[(kind, name)]
        np.copyto(slot, value)
        return slot

    def outputs(self) -> dict[str, np.ndarray]:
        return {name: self.state[("output_sum", name)].copy() for name in self.graph.outputs}

    def _zero(self, node):
        shapes = [self.graph.values[o].shape for o in node.outputs]
        return ([np.zeros(s, self.graph.values[o].dtype) for s, o in zip(shapes, node.outputs)],
                [np.zeros(self.spec.grid(s), bool) for s in shapes], 0)

    def _node_increment(self, node: Node, incs, masks):
        graph = self.graph
        variables = graph.variable_inputs(node)
        if all(not masks[v].any() for v in variables):
            return self._zero(node)  # nothing changed upstream: skip the node entirely
        if node.op == "Sparsify":
            return self._sparsify(node, incs[node.inputs[0]])
        args = [graph.constants.get(name, incs.get(name)) if name else None for name in node.inputs]
        if node.op == "Conv" and args[0].ndim == 4:
            y, mask, executed = masked_conv(node, args[0], args[1], graph.values[node.outputs[0]].shape, self.spec,
                                            masks[node.inputs[0]])
            return [y], [mask], executed
        if is_dense_fallback(graph, node) or node.group in (OpGroup.UNARY, OpGroup.POOLING) or \
                (node.group is OpGroup.PRODUCT and len(variables) > 1):
            outs = self._accumulator_rule(node, incs, variables)
        else:
            outs = linear_increment(graph, node, args)
        out_masks = [self._propagated_mask(node, out, masks, variables) for out in outs]
        return list(outs), out_masks, self._executed_flops(node, out_masks[0])

    def _executed_flops(self, node: Node, mask: np.ndarray) -> int:
        """Elementwise ops work on active output tiles only; dense fallbacks and the rest do all their work."""
        dense = self.dense_flops[node.name]
        tile_local = node.group in (OpGroup.UNARY, OpGroup.POOLING) or node.op in TILE_LOCAL_OPS
        if tile_local and not is_dense_fallback(self.graph, node):
            return int(round(dense * tiles.active_fraction(mask)))
        return dense

    def _propagated_mask(self, node, out, masks, variables):
        """Unary and product ops keep the (ORed) mask of same-shaped inputs, as Add/Sub/Sum/Neg do; anything
        else takes it from the data."""
        same_shape = out.ndim == 4 and all(self.graph.values[v].shape == out.shape for v in variables)
        if same_shape and (node.group in (OpGroup.UNARY, OpGroup.PRODUCT) or node.op in MASK_OR_OPS):
            return np.logical_or.reduce([masks[v] for v in variables])
        return tiles.tile_mask(out, self.spec)

    def _accumulator_rule(self, node, incs, variables):
        graph, state = self.graph, self.state
        acc = {v: state[("accumulator", v)] for v in variables}
        if is_dense_fallback(graph, node):
            full = [graph.constants.get(n, acc[n] + incs[n] if n in acc else None) if n else None for n in node.inputs]
            new = numpy_ref.run_node(node, full)
            outs = []
            for name, value in zip(node.outputs, new):
                previous = state[("dense_output", name)]
                outs.append(value - previous)
                previous[...] = value
            return outs
        if len(variables) > 1:  # a product of two variables (bilinear): f(a + a↑, b↑) + f(a↑, b)
            a, b = variables[:2]
            first = [acc[a] + incs[a] if n == a else incs[b] if n == b else graph.constants.get(n) if n else None
                     for n in node.inputs]
            second = [incs[a] if n == a else acc[b] if n == b else graph.constants.get(n) if n else None
                      for n in node.inputs]
            for i in OFFSET_INPUTS.get(node.op, ()):
                if i < len(first):
                    first[i] = second[i] = None
            return [f + s for f, s in zip(numpy_ref.run_node(node, first), numpy_ref.run_node(node, second))]
        (x,) = variables
        new = [graph.constants.get(n, acc[x] + incs[x] if n == x else None) if n else None for n in node.inputs]
        old = [graph.constants.get(n, acc[x] if n == x else None) if n else None for n in node.inputs]
        return [y1 - y0 for y1, y0 in zip(numpy_ref.run_node(node, new), numpy_ref.run_node(node, old))]

    def _sparsify(self, node, x):
        """Round to multiples of k = t_p x scale, carrying the residual; then update the scale for the next step."""
        name = node.outputs[0]
        residual, rolling, scale = (self.state[(kind, name)] for kind in ("residual", "rolling_input", "scale"))
        k = np.float32(node.attrs["threshold"] * float(scale))
        carried = residual + x
        emitted = k * np.floor(np.float32(0.5) + carried / k) if k > 0 else carried.copy()
        np.subtract(carried, emitted, out=residual)
        rolling += np.float32(ROLLING_WEIGHT) * (x - rolling)
        scale[...] = np.sqrt(np.mean(np.square(rolling, dtype=np.float64)))
        return [emitted], [tiles.tile_mask(emitted, self.spec)], x.size  # fused: the mask is written in the same pass
