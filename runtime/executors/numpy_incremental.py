"""The incremental executor on NumPy: the specification of every other incremental executor.

Each step maps the increments of the graph inputs to the increments of every
value, node by node, with the node's rule (runtime.rules, DESIGN.md section 2):

- LINEAR: y↑ = L(x↑), constant offsets (biases, added constants, pad values,
  BatchNorm shifts) left out;
- ACCUMULATOR (unary, pooling): y↑ = f(x_acc + x↑) - f(x_acc);
- PRODUCT of two variables (bilinear f): y↑ = f(a_acc + a↑, b↑) + f(a↑, b_acc);
- DENSE: y = f(accumulated inputs), y↑ = y - y_prev;
- SPARSIFY: rounding to multiples of k with the residual carried forward.

Every increment carries a tile mask (runtime.tiles). Convolutions decide from
the input mask alone which output tiles can change (the pixel-precise halo of
its row and column bits), compute only those, from the im2col rows of their
pixels, and count the work per (output tile, input channel block) the way
the Triton kernel executes it.
"""
from __future__ import annotations

import contextlib
import functools
import time

import numpy as np

from .. import tiles
from ..errors import EvconvError
from ..ir import Graph, Node
from ..planner import Plan
from ..rules import Kind, MaskRule
from . import numpy_ref
from .base import IncrementalExecutor, LayerStats

STREAM_STATISTICS = ("rolling_input", "scale")  # what a refresh keeps: they describe the stream, not a step

# The sparsifier scale is the paper's "norm of the rolling average of the input to the sparsification
# layer", made size independent: the RMS of an exponential moving average of the layer's input
# increments over about 50 steps (one 50 ms window at 1 ms steps: the mean change per step over the
# window). A 10-step average kept more of the noise in the scale: 1.8% worst error on FireNet over
# 1000 steps at t_p = 0.1, against 0.46-0.57% (README). It is read before the step's update, so the first
# step after reset() rounds nothing, and a GPU kernel can update it in the same pass as the rounding.
ROLLING_WEIGHT = 0.02
# How a sparsifier decides what to emit (emitted + residual == carried exactly in every case):
# "element" rounds each changed value (x↑ != 0) with its carried residual to a multiple of k, and an unchanged
# one holds its residual (else a residual left under k/2 is emitted once k shrinks, in tiles that t_p = 0
# leaves empty: event_flow FireNet skipped 12.3% at t_p = 0.1 against 17.7% at 0; now 17.7%); "tile" emits
# a whole (channel block, tile) unit, the skip unit of the kernels, when the RMS of its carried residual
# passes k, else holds it; "budget" does the same for at most a `budget` fraction of the units per step, the
# largest first. t_p = 0 is exact for all three (with budget 1).
SPARSIFY_GATES = ("element", "tile", "budget")
CHUNK = 1 << 16  # values of an elementwise rule's slice: its few arrays' slices (256 KiB each) stay in the cache
# Each batch row (the sparsifier's `batch_axis`, 0 but for a Gemm's transposed A) has its own scale and budget:
# streams batched together are rounded as each would be alone.


def row_scale(scale, x, axis: int):
    """The sparsifier's per-row scale shaped to broadcast against its input x along the batch axis."""
    return scale.reshape([-1 if i == axis else 1 for i in range(x.ndim)])


def rows_first(x, axis: int):
    """x as (rows, the rest of a row's values), the batch axis first."""
    return x.swapaxes(0, axis).reshape(x.shape[axis], -1)


def offset_sign(graph: Graph, node: Node) -> int | None:
    """For an Add, Sub or Sum of one variable and constants, of the variable's shape: the sign its increment
    passes with (-1: a constant minus the variable); None for any other node."""
    variables = [i for i, name in enumerate(node.inputs) if name not in graph.constants]
    if node.op not in ("Add", "Sub", "Sum") or len(variables) != 1:
        return None
    if tuple(graph.values[node.inputs[variables[0]]].shape) != tuple(graph.values[node.outputs[0]].shape):
        return None
    return -1 if node.op == "Sub" and variables[0] == 1 else 1


def linear_increment(graph: Graph, node: Node, args: list, offsets: tuple[int, ...], ops=numpy_ref) -> tuple:
    """L(x↑): the op with its constant offsets removed (`ops`: the op table of the array backend)."""
    args = list(args)
    for i in offsets:
        if i < len(args) and args[i] is not None:
            args[i] = None if node.op != "BatchNormalization" else ops.zeros_like(args[i])
    if node.op in ("Add", "Sub", "Sum"):
        sign = offset_sign(graph, node)
        if sign is not None:  # a bias or an offset: the increment passes as it is (no kernel)
            x = next(a for name, a in zip(node.inputs, args) if name not in graph.constants)
            return (x if sign > 0 else ops.negative(x),)
        args = [ops.zeros_like(a) if name in graph.constants else a for name, a in zip(node.inputs, args)]
    if node.op == "Pad" and node.attrs["mode"] == "constant":
        node = Node(node.op, node.name, node.inputs, node.outputs, {**node.attrs, "value": 0.0})
    return ops.run_node(node, args)


def accumulator_increment(graph: Graph, node: Node, rule, incs: dict, constants: dict, state: dict, ops=numpy_ref):
    """The rules that read accumulated inputs (`state[("accumulator", v)]`, the value before this step):
    DENSE recomputes and differences against its previous output; PRODUCT is bilinear; the rest
    (unary, pooling) take f(x_acc + x↑) - f(x_acc)."""
    variables = graph.variable_inputs(node)
    acc = {v: state[("accumulator", v)] for v in variables}
    if rule.kind is Kind.DENSE:
        full = [constants.get(n, acc[n] + incs[n] if n in acc else None) if n else None for n in node.inputs]
        outs = []
        for name, value in zip(node.outputs, ops.run_node(node, full)):
            previous = state[("dense_output", name)]
            outs.append(value - previous)
            previous[...] = value
        return outs
    if rule.kind is Kind.PRODUCT:  # bilinear: f(a + a↑, b↑) + f(a↑, b), by position (a may be b: x * x)
        ia, ib = [i for i, n in enumerate(node.inputs) if n and n not in constants][:2]
        a, b = node.inputs[ia], node.inputs[ib]
        first = [constants.get(n) if n else None for n in node.inputs]
        second = list(first)
        first[ia], first[ib] = acc[a] + incs[a], incs[b]
        second[ia], second[ib] = incs[a], acc[b]
        for i in rule.offsets:
            if i < len(first):
                first[i] = second[i] = None
        return [f + s for f, s in zip(ops.run_node(node, first), ops.run_node(node, second))]
    (x,) = variables
    if ops is numpy_ref and node.op in numpy_ref.UNARY and node.op != "Cast" and acc[x].ndim:
        y = np.empty_like(acc[x])  # elementwise, in slices that stay in the cache (as the sparsifier's rule)
        for _, (before, inc, out) in _row_chunks(0, acc[x], incs[x], y):
            out[...] = ops.run_node(node, [before + inc])[0] - ops.run_node(node, [before])[0]
        return [y]
    new = [constants.get(n, acc[x] + incs[x] if n == x else None) if n else None for n in node.inputs]
    old = [constants.get(n, acc[x] if n == x else None) if n else None for n in node.inputs]
    return [y1 - y0 for y1, y0 in zip(ops.run_node(node, new), ops.run_node(node, old))]


def _row_chunks(axis: int, *arrays):
    """(batch row, views of these same-shape arrays) in slices of about CHUNK values of one row, so that the
    rule's passes over a slice run in the cache (a whole 32 x 128 x 128 tensor a pass streamed from memory:
    a sparsifier call took 7.0-7.9 ms where these slices take 2.0-2.2, this 2-core CPU, cold caches)."""
    rows = [np.moveaxis(a, axis, 0) for a in arrays]
    rows = [r[:, None] if r.ndim == 1 else r for r in rows]  # (a value a row)
    per_index = int(np.prod(rows[0].shape[2:], dtype=np.int64))
    step = max(1, CHUNK // per_index)
    for row in range(rows[0].shape[0]):
        for i in range(0, rows[0].shape[1], step):
            yield row, tuple(r[row, i:i + step] for r in rows)


def _round_changed(x, carried, k, out) -> None:
    """The element gate: out = each changed value's carried residual rounded to a multiple of k (the carried
    value itself where k is 0), 0 where x↑ is 0 (that value holds its residual)."""
    if k > 0:
        np.divide(carried, k, out=out)
        out += np.float32(0.5)
        np.floor(out, out=out)
        out *= k
    else:
        out[...] = carried
    np.copyto(out, np.float32(0), where=x == 0)


def _tile_area(active: np.ndarray, spec: tiles.TileSpec, height: int, width: int) -> np.ndarray:
    """(..., TH, TW) bool tiles -> (..., H, W) bool: every pixel of the active tiles."""
    return np.repeat(np.repeat(active, spec.height, axis=-2), spec.width, axis=-1)[..., :height, :width]


def _tile_columns(x: np.ndarray, marked: np.ndarray, kernel, attrs, spec: tiles.TileSpec, at,
                  groups: int) -> np.ndarray:
    """The im2col rows of every pixel of the output tiles at (batch, tile row, tile column) indices `at`:
    (tiles x tile pixels row-major, groups, kernel positions x the group's channels), of x where `marked`
    ((N, CB, H, W), each channel block's marked pixels) marks it, else 0 (padding too). Each tile's input
    patch is gathered whole, channels last, and each kernel position's pixels copied out as runs of channels
    (from a padded, masked copy of x: 0.7 ms for 84 tiles of 32 channels with the product, against 1.8 with
    the patches channels first). Straight from x, with no such copies of the whole tensor (~1.6 ms a call at
    32 x 128 x 128), FireFlowNet's step on flip took 55-64 -> 25-45 ms in `evconv run`."""
    (sh, sw), (dh, dw) = attrs["strides"], attrs["dilations"]
    patch = ((spec.height - 1) * sh + dh * (kernel[0] - 1) + 1, (spec.width - 1) * sw + dw * (kernel[1] - 1) + 1)
    (top, left, _, _), (h, w) = attrs["pads"], x.shape[2:]
    rows = at[1][:, None] * (spec.height * sh) - top + np.arange(patch[0])  # (tiles, patch rows) in x, may lie outside
    cols = at[2][:, None] * (spec.width * sw) - left + np.arange(patch[1])
    image, r, c = at[0][:, None, None], np.clip(rows, 0, h - 1)[:, :, None], np.clip(cols, 0, w - 1)[:, None, :]
    last = x[image, :, r, c]  # (tiles, patch rows, patch columns, channels)
    in_x = ((rows >= 0) & (rows < h))[:, :, None] & ((cols >= 0) & (cols < w))[:, None, :]
    kept = marked[image, :, r, c] & in_x[..., None]
    last *= np.repeat(kept, spec.channels, axis=-1)[..., :x.shape[1]]  # (padding and unmarked pixels: 0)
    positions = np.stack([last[:, ky * dh:ky * dh + (spec.height - 1) * sh + 1:sh, kx * dw:kx * dw + (spec.width - 1) * sw + 1:sw]
                          for ky in range(kernel[0]) for kx in range(kernel[1])], axis=3)
    rows = positions.reshape(len(at[0]) * spec.height * spec.width, kernel[0] * kernel[1], groups, -1)
    return rows.transpose(0, 2, 1, 3).reshape(len(rows), groups, -1)


def _marked_only(x: np.ndarray, marked: np.ndarray, spec: tiles.TileSpec) -> np.ndarray:
    """x where its channel block's mask marks the pixel, else 0: a kernel loads nothing else."""
    return np.where(marked[:, np.arange(x.shape[1]) // spec.channels], x, np.float32(0))  # each channel's block


def _conv_work(pairs: np.ndarray, spec, out_hw, in_channels: int, per_pixel: int) -> int:
    """FLOPs of the (output tile, input channel block) pairs computed: pixels x block channels x MACs each."""
    macs = np.einsum("nbij,ij,b->", pairs.astype(np.int64), tiles.tile_pixels(spec, *out_hw),
                     tiles.block_channels(spec, in_channels))
    return int(2 * macs * per_pixel)


def _conv_output_mask(reached: np.ndarray, spec, out_shape, group: int, in_channels: int) -> np.ndarray:
    """(N, CB, HO, WO) bool, the output pixels each input block reaches -> the output mask: each output block
    the reached pixels of the input blocks that feed it (in group 1 all of them: the same for every block)."""
    feeds = tiles.feeding_blocks(in_channels, out_shape[1], group, spec).astype(np.float32)
    pixels = np.moveaxis(np.tensordot(reached.astype(np.float32), feeds, axes=([1], [0])), -1, 1) > 0
    return tiles.pixels_mask(pixels.reshape((-1,) + pixels.shape[2:]), spec).reshape(spec.grid(out_shape))


def masked_conv(node: Node, x: np.ndarray, w: np.ndarray, out_shape, spec: tiles.TileSpec, in_mask: np.ndarray):
    """Conv of an increment (no bias), computing only the output tiles the input mask can reach.

    Returns (y↑, output mask, executed FLOPs). An output tile is computed when
    its receptive field meets a pixel the input mask marks (row and column bit
    set) in some channel block; each output channel block's mask keeps the
    pixels that the blocks feeding it reach (all blocks in group 1; in a
    depthwise conv, its own block). The work counted is, per computed output tile,
    its pixels x the channels of every input block with a marked pixel in the
    tile's receptive field x (outputs per group) x kernel size.
    """
    a = node.attrs
    n, c, h, wd = x.shape
    m, cg, kh, kw = w.shape
    g, ho, wo = a["group"], out_shape[2], out_shape[3]
    marked = tiles.mask_pixels(in_mask, spec, h, wd)
    rf = tiles.reach(marked, (kh, kw), a["strides"], a["pads"], a["dilations"],
                     (ho, wo))  # (N, CB, Ho, Wo): the block has a marked pixel in the window
    out_mask = _conv_output_mask(rf, spec, out_shape, g, c)
    out_tiles = np.any(out_mask != 0, axis=1)
    if out_tiles.mean() >= 0.3:  # the dense conv, faster here than the gather: an unreached window sums to 0
        y = numpy_ref.conv(node, _marked_only(x, marked, spec), w)
    else:
        at, (_, th, tw) = np.nonzero(out_tiles), out_tiles.shape
        y = np.zeros((n, m, th * spec.height, tw * spec.width), np.float32)
        if len(at[0]):
            cols = _tile_columns(x, marked, (kh, kw), a, spec, at, g)
            wmat = w.reshape(g, m // g, cg, kh * kw).transpose(0, 3, 2, 1).reshape(g, kh * kw * cg, m // g)
            products = np.matmul(cols.transpose(1, 0, 2), wmat).transpose(1, 0, 2).reshape(-1, spec.height, spec.width, m)
            y.reshape(n, m, th, spec.height, tw, spec.width)[at[0], :, at[1], :, at[2], :] = products.transpose(0, 3, 1, 2)
        if y.shape[2:] != (ho, wo):
            y = np.ascontiguousarray(y[:, :, :ho, :wo])
    rf_tiles = tiles.pixels_mask(rf.reshape((-1, ho, wo)), spec).reshape(rf.shape[:2] + out_tiles.shape[1:]) != 0
    flops = _conv_work(out_tiles[:, None] & rf_tiles, spec, (ho, wo), c, (m // g) * kh * kw)
    return y, out_mask, flops


def masked_conv_transpose(node: Node, x: np.ndarray, w: np.ndarray, out_shape, spec: tiles.TileSpec,
                          in_mask: np.ndarray):
    """ConvTranspose of an increment (no bias), input-stationary: each marked input (channel block, tile)
    scatters into the output pixels its kernel positions reach, and only those tiles are active (in the
    output blocks it feeds).
    Returns (y↑, output mask, executed FLOPs: marked input tiles' pixels x block channels x outputs per
    group x kernel size)."""
    a = node.attrs
    n, c, h, wd = x.shape
    ho, wo = out_shape[2:]
    marked = tiles.mask_pixels(in_mask, spec, h, wd)
    kernel = w.shape[2:]
    reached = tiles.transposed_reach(marked, kernel, a["strides"], a["pads"], a["dilations"], (ho, wo))
    out_mask = _conv_output_mask(reached, spec, out_shape, a["group"], c)
    area = _tile_area(np.any(out_mask != 0, axis=1), spec, ho, wo)
    y = numpy_ref.conv_transpose(node, _marked_only(x, marked, spec), w) * area[:, None]
    flops = _conv_work(in_mask != 0, spec, (h, wd), c, int(np.prod(w.shape[1:])))
    return y.astype(np.float32, copy=False), out_mask, flops


class NumpyIncrementalExecutor(IncrementalExecutor):
    """Runs steps of increments through a graph with planned state, on NumPy."""

    name = "numpy"

    def __init__(self, graph: Graph, plan: Plan, spec: tiles.TileSpec, state_map: dict[str, str],
                 device: str | None = None, precision: str | None = None):
        if device not in (None, "cpu"):
            raise EvconvError(f"the NumPy executor runs on the CPU, not on '{device}'")
        if precision not in (None, "fp32"):
            raise EvconvError(f"precision '{precision}': the NumPy executor computes in fp32 (tf32 and fp16 are "
                              "the Triton executor's)")
        super().__init__(graph, plan, spec, state_map)
        self.precision = "fp32"
        self.state = plan.allocate()
        self.temporaries = plan.temporaries.allocate()  # each step's increments and masks live here
        self.accumulated = {k[1] for k in self.state if k[0] == "accumulator"}
        self.output_names = set(graph.outputs)
        self.last_use = graph.last_use()

    def reset(self) -> None:
        for buffer in self.state.values():
            buffer[...] = 0

    def load_dense(self, dense: dict[str, np.ndarray], feeds: dict[str, np.ndarray]) -> list[str]:
        reset = []
        for (kind, name), buf in self.state.items():
            if kind in ("accumulator", "dense_output", "output_sum"):
                buf[...] = dense[name]
            elif kind == "previous_input":
                buf[...] = feeds[name]
            elif kind == "residual":
                buf[...] = 0.0
            elif kind in STREAM_STATISTICS and not np.isfinite(buf).all():
                buf[...] = 0.0
                reset.append(name)
        return sorted(set(reset))

    def outputs(self) -> dict[str, np.ndarray]:
        return {name: self.state[("output_sum", name)].copy() for name in self.graph.outputs}

    def previous_inputs(self, names=None) -> dict[str, np.ndarray]:
        return {name: self.state[("previous_input", name)].copy() for name in (self.graph.inputs if names is None else names)}

    # ---------------------------------------------------------------- one incremental step
    def step(self, increments: dict[str, np.ndarray]) -> list[LayerStats]:
        """Input increments -> every value's increment, node by node; output sums and accumulators updated
        in place (an accumulator once the value's last reader has run); per-layer stats."""
        incs, masks = {}, {}
        inputs = self._input_increments(increments, list(self.state_map))
        for name, (x, mask) in inputs.items():
            self._produced(name, x, mask, incs, masks)
        self.input_activity = {name: self._fraction(masks[name]) for name in inputs} if self.collect_stats else {}
        stats = []
        self.probed = {}
        for index, node in enumerate(self.graph.nodes):
            with self._node_scope(node):
                stats += self._advance_node(index, node, incs, masks)
        self._step_end()
        return self._resolved(stats)

    def _input_increments(self, increments, states) -> dict:
        """{input: (increment, tile mask)} of the given graph inputs and of the state inputs `states` (each
        takes its state output's sum: its increment is that less its previous value); every previous input
        advanced by its increment."""
        increments = dict(increments)
        for s_in in states:
            increments[s_in] = self.state[("output_sum", self.state_map[s_in])] - self.state[("previous_input", s_in)]
        for name, inc in increments.items():
            self.state[("previous_input", name)] += inc
        return {name: (x, self._tile_mask(x)) for name, x in increments.items()}

    def _advance_node(self, index: int, node: Node, incs, masks) -> list:
        """The node's increments; its LayerStats (or, on a device, what reads them after the step)."""
        stop = self._stopwatch() if self.collect_stats else None  # (no timing events in a CUDA graph capture)
        outs, out_masks, executed = self._node_increment(node, incs, masks)
        for name, value, mask in zip(node.outputs, outs, out_masks):
            self._produced(name, value, mask, incs, masks)
        first = masks[node.outputs[0]]
        stats = []
        if self.collect_stats:
            seconds = stop()
            stats.append(self._deferred(lambda: LayerStats(
                node.name, node.op, self._count(first), first.numel() if hasattr(first, "numel") else first.size,
                self.dense_flops[node.name], executed(), self.rules[node.name].dense_fallback, seconds())))
        if node.name in self.probes:
            self.probed[node.name] = self._active(first)
        for name in set(node.inputs):  # temporaries die at their last use: their slots serve later values
            if name and self.last_use.get(name) == index:
                if name in self.accumulated:
                    self._accumulate(name, incs[name])
                incs.pop(name, None)
                masks.pop(name, None)
        return stats

    def _produced(self, name, value, mask, incs, masks):
        incs[name], masks[name] = self._place("increment", name, value), self._place("mask", name, mask)
        if name in self.output_names:
            self.state[("output_sum", name)] += incs[name]

    def _node_increment(self, node: Node, incs, masks):
        """(output increments, output masks, executed FLOPs as a function: a GPU reads them back only when asked)."""
        graph, rule = self.graph, self.rules[node.name]
        variables = graph.variable_inputs(node)
        if self._unchanged(variables, masks):
            return self._zero(node)  # nothing changed upstream: skip the node entirely
        if rule.kind is Kind.SPARSIFY:
            return self._sparsify(node, incs[node.inputs[0]])
        args = [self.constants.get(name, incs.get(name)) if name else None for name in node.inputs]
        if rule.mask is MaskRule.CONV:
            return self._conv(node, args, masks[node.inputs[0]])
        if rule.kind is Kind.LINEAR:
            outs = linear_increment(graph, node, args, rule.offsets, self.ops)
        else:
            outs = accumulator_increment(graph, node, rule, incs, self.constants, self.state, self.ops)
        if rule.mask is MaskRule.OR:
            out_masks = [functools.reduce(self.ops.bitwise_or, [masks[v] for v in variables])] * len(outs)
        else:
            out_masks = [self._data_mask(name, out) for name, out in zip(node.outputs, outs)]
        return list(outs), out_masks, lambda: self._executed_flops(node, out_masks[0])

    def _executed_flops(self, node: Node, mask) -> int:
        """Elementwise ops work on active output tiles only; dense fallbacks and the rest do all their work."""
        dense = self.dense_flops[node.name]
        return int(round(dense * self._fraction(mask))) if self.rules[node.name].tile_local else dense

    # ---------------------------------------------------------------- what a device changes
    ops = numpy_ref  # the op table increments run through
    collect_stats = True

    @property
    def constants(self):
        return self.graph.constants

    def _tile_mask(self, x):
        return tiles.tile_mask(x, self.spec)

    def _data_mask(self, name: str, x):
        """The mask of value `name` (a DATA-rule node's output) from its increment x."""
        return self._tile_mask(x)

    def _fraction(self, mask) -> float:
        return tiles.active_fraction(mask)

    def _count(self, mask) -> int:
        return tiles.count(mask)

    def _active(self, mask) -> np.ndarray:
        return tiles.active(mask)

    def _stopwatch(self):
        """Started now; calling it stops it and gives what reads the seconds."""
        start = time.perf_counter()

        def stop():
            seconds = time.perf_counter() - start
            return lambda: seconds
        return stop

    def _deferred(self, read):
        return read()  # at once: a later value of the step may take this one's slot

    def _resolved(self, stats: list) -> list[LayerStats]:
        return stats

    def _step_end(self) -> None:
        """What a device executor completes once a step, after every node (nothing here: each rule is whole)."""

    def _node_scope(self, node: Node):
        """Around each node's work in a step (a device executor's profiler names it there)."""
        return contextlib.nullcontext()

    def _accumulate(self, name: str, increment) -> None:
        self.state[("accumulator", name)] += increment

    def _unchanged(self, variables, masks) -> bool:
        return all(not masks[v].any() for v in variables)

    def _place(self, kind: str, name: str, value: np.ndarray) -> np.ndarray:
        """Move a step temporary into its planned slot (NumPy ops allocate their results; the plan bounds
        what a step keeps, and is the allocation plan of a GPU executor)."""
        slot = self.temporaries[(kind, name)]
        np.copyto(slot, value)
        return slot

    def _zero(self, node):
        shapes = [self.graph.values[o].shape for o in node.outputs]
        return ([np.zeros(s, self.graph.values[o].dtype) for s, o in zip(shapes, node.outputs)],
                [np.zeros(self.spec.grid(s), np.int32) for s in shapes], lambda: 0)

    def _conv(self, node, args, in_mask):
        conv = masked_conv if node.op == "Conv" else masked_conv_transpose
        y, mask, executed = conv(node, args[0], args[1], self.graph.values[node.outputs[0]].shape, self.spec, in_mask)
        return [y], [mask], lambda: executed

    def _sparsify(self, node, x):
        """The node's gate on k = t_p x scale with the residual carried forward; then the scale is updated for
        the next step (SPARSIFY_GATES)."""
        name = node.outputs[0]
        residual, rolling, scale = (self.state[(kind, name)] for kind in ("residual", "rolling_input", "scale"))
        axis = node.attrs.get("batch_axis", 0)
        k = np.float32(node.attrs["threshold"]) * scale  # one a batch row
        gate = node.attrs.get("gate", "element")
        by_element = gate == "element" or x.ndim != 4
        emitted, squares = np.empty_like(residual), np.zeros(len(scale))
        for row, (xs, carried, rolled, out) in _row_chunks(axis, x, residual, rolling, emitted):
            carried += xs  # the residual becomes the carried value, and then what is held of it
            if by_element:
                _round_changed(xs, carried, k[row], out)
                carried -= out
            rolled += np.float32(ROLLING_WEIGHT) * (xs - rolled)
            squares[row] += np.sum(np.square(rolled, dtype=np.float64))
        if not by_element:
            units = self._gate_tiles(residual, row_scale(k, x, axis), gate, node.attrs.get("budget", 1.0))
            emitted = np.where(tiles.expand(units, self.spec, x.shape), residual, np.float32(0))
            residual -= emitted
        scale[...] = np.sqrt(squares / (rolling.size // len(scale)))
        # fused: the mask is written in the same pass
        return [emitted], [tiles.tile_mask(emitted, self.spec)], lambda: x.size

    def _gate_tiles(self, carried: np.ndarray, k: np.ndarray, gate: str, budget: float) -> np.ndarray:
        """Which (channel block, tile) units emit their whole carried residual: "tile", those whose RMS passes
        their row's k; "budget", of those, the largest ones up to a `budget` fraction of each row's units."""
        norms = tiles.tile_rms(carried, self.spec)
        selected = norms > k
        if gate == "budget" and budget < 1.0:
            per_row = norms.reshape(len(norms), -1)
            order = np.argsort(-per_row, axis=1, kind="stable")[:, :int(np.ceil(budget * per_row.shape[1]))]
            top = np.zeros(per_row.shape, bool)
            np.put_along_axis(top, order, True, axis=1)
            selected &= top.reshape(norms.shape)
        return selected
