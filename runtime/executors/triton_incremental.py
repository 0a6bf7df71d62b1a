"""The incremental executor on a GPU: torch tensors, Triton kernels for the sparsifiers and convolutions.

It runs the NumPy executor's step (numpy_incremental: the specification) with device hooks: every state
buffer of the plan lives on the device, allocated once; increments go through the torch op table
(torch_ref) with the same rules; sparsifiers are the fused sparsify-plus-mask kernel, 2-D convolutions
and transposed convolutions (grouped and depthwise ones too) the masked tile kernels. Nothing in a step
waits for the host, so on CUDA the steady-state step is captured once as a CUDA graph and replayed;
per-layer stats (`collect_stats`, what the profiler shows) need the host and run the same step eagerly.
On a CPU it runs under Triton's interpreter (TRITON_INTERPRET=1), which is how CI tests it.
"""
from __future__ import annotations

import bisect
import contextlib
import dataclasses
import os
import warnings
from collections.abc import Mapping
from typing import NamedTuple

import numpy as np
import torch

from .. import tiles
from ..errors import EvconvError
from ..ir import Graph, Node
from . import numpy_ref, torch_ref
from ..rules import MaskRule
from ..triton_kernels._common import to_tf32
from ..triton_kernels.conv_gate import LayerLists, conv_gate, conv_unary, paired_weights
from ..triton_kernels.elementwise import (BINARY_CODES, UNARY_CODES, Factor, Resized, binary_increment, concat,
                                          input_increment, product_sum_increment, tile_mask, unary_increment)
from ..triton_kernels.masked_conv import PIXEL_LIST_BITS, ConvBuffers, gemm_weights, masked_conv
from ..triton_kernels.sparsify import GATES as SPARSIFY_KERNEL_GATES, ScalePack, SkipState, sparsify
from .base import DenseExecutor, IncrementalExecutor, LayerStats
from .numpy_incremental import (ROLLING_WEIGHT, STREAM_STATISTICS, NumpyIncrementalExecutor, _conv_work, offset_sign,
                                row_scale, rows_first)
from .torch_ref import to_device, torch_dtype


def _as_tensor(value) -> torch.Tensor:
    """A tensor as it is, a NumPy array as a tensor on its memory (copy_ then moves it in one transfer; a 0-d
    array stays 0-d, which ascontiguousarray would make 1-d)."""
    return value if isinstance(value, torch.Tensor) else torch.from_numpy(np.require(value, requirements="C"))


class DeviceOutputs(Mapping):
    """Output tensors read as NumPy arrays, each copied from the device when first read."""

    def __init__(self, tensors: dict[str, torch.Tensor]):
        self._tensors, self._arrays = tensors, {}

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in self._arrays:
            self._arrays[name] = self._tensors[name].cpu().numpy()
        return self._arrays[name]

    def __iter__(self):
        return iter(self._tensors)

    def __len__(self) -> int:
        return len(self._tensors)


# Which convs run dense (cuDNN on the whole increment): "measured" times each conv both ways when the step is
# captured, each as a replayed CUDA graph on the warm-up's increment, and keeps the faster. A fixed fraction
# of computed output tiles (0.5 until measured otherwise) made the step slower where more was skipped: on an
# H100 the masked kernel lost to cuDNN at every density of event_flow FireNet's 128x128 layers (0.73 ms a
# step on DVS128 building, 18% skipped, against 0.48 ms on stripes, 6%; results/bench_gpu/NOTES.md).
DENSE_FROM = "measured"
DENSE_FRACTION = 0.5  # the rule where the timing cannot run
# precision of the masked convolutions: (storage of the conv input y↑, tl.dot's input precision). Weights
# and sums are fp32 in every case (with fp16 storage each product is two fp16 ones, the weights' head and
# tail: masked_conv._split_dot); fp16's rounding of y↑ stays in the sparsifier's residual. fp32 (the
# default) keeps fp32's accuracy on tensor cores: three TF32 products a dot (tf32x3: each operand split
# into a TF32 head and tail, head·head + head·tail + tail·head): on an H100 1.4-1.5e-7 relative to a float64
# conv, where fp32 FMAs ("ieee") give 3.3-4.0e-7 at the same speed (results/bench_gpu/h100_d9c8ec6).
# tf32 is what torch lets cuDNN convolutions use by default; its sparsifiers round y↑ to the nearest TF32 value
# and keep the rounding in their residuals (as fp16 storage does), and its weights are rounded so once, so the
# products round nothing more: with x↑ and the weights rounded by the convs, event_flow FireNet's flow on stripes
# was 9.8e-3 from the NumPy executor's after 60 steps at t_p 0 (H200, results/bench_gpu/h200_f8b7089/c), with
# y↑ rounded 6.3e-3 (h200_6424e8b/c); rounding both to nearest emulated on the NumPy executor, 2.6e-3
# (results/precision_event_flow_firenet_stripes).
PRECISIONS = {"fp32": (torch.float32, "tf32x3"), "tf32": (torch.float32, "tf32"), "fp16": (torch.float16, "ieee")}
# With fp16 storage a dense conv's x↑ is exact in TF32 (the same 10-bit mantissa, a wider exponent), so cuDNN
# at TF32 computes it exactly from weights split into a TF32 head and tail (tf32_halves): each group's input
# channels twice (twice_per_group, which also makes the float32 copy cuDNN needs), the head on the first, the
# tail on the second, summed in cuDNN's accumulators: one conv (a conv of twice the outputs, then their sum,
# was a third kernel), where IEEE fp32 convs took 165 us for a 512-channel layer at 8x8 on an H200
# (results/bench_gpu/h200_bcf853a/profile.txt). The head alone (plain TF32) left 1.1e-3 / 2.5e-3 of error in
# event_flow FireNet's flow over 100 steps on flip / stripes (CPU emulation, results/bench_gpu/NOTES.md).
def tf32_halves(w: torch.Tensor) -> torch.Tensor:
    """A conv's float32 weights (M, C/g, ...) as TF32 heads then tails along the input channels ((M, 2C/g,
    ...): a conv of twice_per_group's input with them is the conv with w); the tail w - head rounded to TF32
    again, so head + tail is w to 2^-22 of it and TF32 rounds neither."""
    head = to_tf32(w)
    return torch.cat([head, to_tf32(w - head)], dim=1)


def twice_per_group(x: torch.Tensor, group: int) -> torch.Tensor:
    """(N, C, ...) -> float32 (N, 2C, ...): each group's C/g channels, then the same again (one copy)."""
    n, c, *spatial = x.shape
    per_group = x.reshape(n, group, 1, c // group, *spatial)
    out = torch.empty((n, group, 2, c // group, *spatial), dtype=torch.float32, device=x.device)
    return out.copy_(per_group.expand(out.shape)).reshape(n, 2 * c, *spatial)


SKIP_KINDS = ("rolling_stamp", "rolling_step", "residual_rms")  # state kinds of a kernel sparsifier's SkipState


# the ways the measured choice times a conv: cuDNN, the masked conv in two kernels or one, the layer kernel on
# strips or pixel lists; OLD_WAYS, those before the 30th session (the ways measure_forms False times)
WAYS = ("dense", "masked", "one_kernel", "fused", "fused_lists")
OLD_WAYS = ("dense", "masked", "fused")


def _on_pixel_lists(graph, conv) -> bool:
    """Whether a conv's kernels can take pixel lists: 2-D, group 1 (and a tile's pixels in the lists' bits)."""
    return len(graph.values[conv.outputs[0]].shape) == 4 and conv.attrs.get("group", 1) == 1


def _gate_view(shape, batch_axis: int = 0) -> tuple[int, ...] | None:
    """The 4-D shape the sparsify kernel gates a value of `shape` as: its own, or a Gemm input's (N, F) as
    (N, F, 1, 1) (one scale per row, as the rule keeps; its tiles one pixel of a channel block); None where
    the torch rule runs (a transposed Gemm's A, whose rows are its columns)."""
    if len(shape) == 4:
        return tuple(shape)
    return (*shape, 1, 1) if len(shape) == 2 and batch_axis == 0 else None


# The layer kernels on pixel lists (LayerLists): None, the measured choice times each layer kernel both ways
# (strips, lists) and keeps the faster (the fraction rule takes strips); True or False forces them. On an
# H200 (bench (h), results/bench_gpu/h200_036631d) lists won with every tile active at 260x346 (0.155 ms
# against 0.200) and lost at 128x128 with few (one tile 0.028 against 0.015): it depends on the layer.
LAYER_PIXEL_LISTS: bool | None = None


@contextlib.contextmanager
def layer_pixel_lists(on: bool | None):
    """LAYER_PIXEL_LISTS as `on` for the executors made inside the block (a benchmark's sweep)."""
    global LAYER_PIXEL_LISTS
    before, LAYER_PIXEL_LISTS = LAYER_PIXEL_LISTS, on
    try:
        yield
    finally:
        LAYER_PIXEL_LISTS = before


class TritonIncrementalExecutor(NumpyIncrementalExecutor):
    name = "triton"
    ops = torch_ref

    def __init__(self, graph: Graph, plan, spec: tiles.TileSpec, state_map: dict[str, str], device: str | None = None,
                 precision: str | None = None):
        IncrementalExecutor.__init__(self, graph, plan, spec, state_map)
        kernels_read = graph.inputs + [v for n in graph.nodes if n.op in ("Conv", "ConvTranspose") for v in n.inputs[:2]]
        other = [graph.values[v] for v in kernels_read if graph.values[v].dtype in (np.float16, np.float64)]
        if other:  # (the input increments and the convs run in kernels; other ops' values may be any type)
            raise EvconvError(f"the Triton executor runs float32 inputs and convs (its kernels' precision option sets "
                              f"what they compute in); '{other[0].name}' is {other[0].dtype}: run this model on the "
                              f"NumPy executor (executor='numpy', at {other[0].dtype}'s precision), or convert it to "
                              "float32")
        if (precision or "fp32") not in PRECISIONS:
            raise EvconvError(f"precision '{precision}': the Triton executor's are {', '.join(PRECISIONS)}")
        self.precision = precision or "fp32"
        storage, self._dot_precision = PRECISIONS[self.precision]
        self._tf32_inputs = self.precision == "tf32"  # (the sparsifiers round y↑ to TF32)
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        if self.device.type == "cpu" and os.environ.get("TRITON_INTERPRET") != "1":
            raise EvconvError("the Triton executor needs a CUDA GPU; on a CPU it runs only under Triton's "
                              "interpreter (TRITON_INTERPRET=1 before triton is imported)")
        self._constants = {k: to_device(v, self.device) for k, v in graph.constants.items()}
        self.state = {(b.kind, b.value): torch.zeros(b.shape, dtype=torch_dtype(b.dtype), device=self.device)
                      for b in plan.buffers}
        # the kernels' sparsifiers skip idle strips: rolling averages kept lazily (a step stamp per tile, a step
        # count) and, for the tile gate, the RMS of each tile's held residual
        gated = [n for n in graph.nodes if n.op == "Sparsify" and self._kernel_gate(n) is not None]
        for n in gated:
            skip = SkipState.zeros(spec.grid(self._gate_view(n)), self.device)
            for kind, buffer in zip(SKIP_KINDS, (skip.stamps, skip.step, skip.held)):
                self.state[(kind, n.outputs[0])] = buffer
        self._scratch, self._finishing = self._packed_scales([n.outputs[0] for n in gated])
        self._tile_counts = {  # in-bounds elements per (channel block, tile): the tile gates' RMS divisor
            n.name: to_device(np.einsum("b,ij->bij", tiles.block_channels(spec, shape[1]),
                                        tiles.tile_pixels(spec, *shape[2:])).astype(np.float64), self.device)
            for n in graph.nodes if n.op == "Sparsify" for shape in [graph.values[n.outputs[0]].shape] if len(shape) == 4}
        self.accumulated = {k[1] for k in self.state if k[0] == "accumulator"}
        self.output_names = set(graph.outputs)
        self.last_use = graph.last_use()
        self.collect_stats = True  # False: no per-layer stats, and on CUDA each step replays one captured graph
        # unary nonlinearities with a kernel: increment and accumulator update in one pass when the node is
        # its input's last reader
        self._unary_kernel = {n.name for n in graph.nodes if n.op in UNARY_CODES and self.rules[n.name].mask is MaskRule.OR
                              and len(graph.values[n.inputs[0]].shape) == 4 and (n.op != "Clip" or n.attrs["min"] == 0)}
        # Add, Sub, Mul of two variables of one shape: increment and mask (and Mul's updates) in one pass
        self._binary_kernel = {n.name for n in graph.nodes if n.op in BINARY_CODES and self.rules[n.name].mask is MaskRule.OR
                               and len(n.inputs) == 2 and len(graph.variable_inputs(n)) == 2}
        # a channel Concat of variables: the copy and its tile mask in one pass
        self._concat_kernel = {n.name for n in graph.nodes if n.op == "Concat" and n.attrs["axis"] in (1, -3)
                               and len(graph.values[n.outputs[0]].shape) == 4
                               and np.dtype(graph.values[n.outputs[0]].dtype) == np.float32
                               and len(graph.variable_inputs(n)) == len(n.inputs) >= 2}
        # values whose mask is their exact tile mask (edge bits of what the concat or input_increment kernel wrote)
        self._exact_masks = {n.outputs[0] for n in graph.nodes if n.name in self._concat_kernel}
        # the accumulators each such node updates in its pass: those of the inputs it is the last reader of
        self._updates = {n.name: {v for v in n.inputs if self.last_use[v] == i} for i, n in enumerate(graph.nodes)
                         if n.name in self._unary_kernel or (n.name in self._binary_kernel and n.op == "Mul")}
        self._fused_updates = set().union(*self._updates.values())
        # each conv writes its increment into its own buffer, where pixels it did not reach stay zero; it
        # computes a list of the pixels its halo reaches where a tile's pixels fit the list's bitmaps (on an
        # H100, bench (a) at 5-20% active: 1.7-2.5x faster than strips of tiles in tf32x3, 1.3-1.6x slower at
        # 100%, where the measured choice runs cuDNN)
        pixels = spec.height * spec.width <= PIXEL_LIST_BITS
        self._conv_buffers = {n.name: ConvBuffers.allocate(graph.values[n.inputs[0]].shape,
                                                           graph.values[n.outputs[0]].shape, spec, device=self.device,
                                                           pixels=pixels)
                              for n in graph.nodes if self.rules[n.name].mask is MaskRule.CONV}
        # the sparsifiers read only by masked conv kernels store y↑ in the conv storage (the weights stay float32)
        convs = [n for n in graph.nodes if n.op in ("Conv", "ConvTranspose") and n.inputs[1] in graph.constants]
        kernel_convs = {n.name for n in convs}
        if self._tf32_inputs:  # the weights rounded to the nearest TF32 value once, as y↑ is: a tensor core's
            # own conversion may truncate (Triton's tl.dot "tf32" does), a rounding biased the same way each step
            self._constants.update({n.inputs[1]: to_tf32(self._constants[n.inputs[1]]) for n in convs})
        readers = graph.consumers()
        sparsified = [n.outputs[0] for n in graph.nodes if n.op == "Sparsify" and self._gate_view(n) is not None]
        self._sparse_readers = {v: {r.name for r in readers[v]} for v in sparsified if v in readers}
        stored = {v for v, names in self._sparse_readers.items() if names <= kernel_convs and v not in self.output_names}
        # y↑ and its mask, kept from step to step: a kernel skips the strips its input leaves idle, and
        # clears only what it had set there
        self._sparse_out = {v: torch.zeros(graph.values[v].shape, dtype=storage if v in stored else torch.float32,
                                           device=self.device) for v in sparsified}
        self._sparse_mask = {n.outputs[0]: torch.zeros(spec.grid(self._gate_view(n)), dtype=torch.int32, device=self.device)
                             for n in graph.nodes if n.outputs[0] in self._sparse_out}
        # a Gemm input's sparsifier reads every unit (the mask of a value that is not 4-D is one flag); in a step
        # without layer stats nothing reads that flag, and it stays set (no kernel computes it)
        self._every_unit = {name: torch.ones_like(mask) for name, mask in self._sparse_mask.items()
                            if len(graph.values[name].shape) == 2}
        self._flag_set = torch.full((1,), int(tiles.DENSE_ACTIVE), dtype=torch.int32, device=self.device)
        # the conv kernels' copy of the weights, laid out for their tl.dot loads (cuDNN keeps the ONNX layout,
        # and so do the grouped kernels, which load one weight an output)
        self._kernel_weights = {n.name: gemm_weights(w, n.op == "ConvTranspose") if n.attrs["group"] == 1 else w
                                for n in convs for w in [self._constants[n.inputs[1]]] if w.ndim == 4}
        # a nearest Resize of rows and columns that only a Concat kernel reads is read through by that kernel
        # in the fast step (a UNet decoder's upsampled inputs): {its output: (node, source rows, source cols)}
        self._resized = {value: (node, *(to_device(i, self.device) for i in indices)) for value, (node, *indices)
                         in _read_through_resizes(graph, readers, self._concat_kernel,
                                                  self.output_names | self.accumulated).items()}
        self._resize_nodes = {name for name, _, _ in self._resized.values()}
        # a unary kernel's increment, or a two-input Concat kernel's, that only a sparsifier reads is computed
        # inside that sparsifier's kernel when it runs (the fast step): one launch, one write and one read fewer
        producers = graph.producers()
        fusable = [(n, producers[n.inputs[0]]) for n in graph.nodes if n.op == "Sparsify"
                   and n.inputs[0] in producers and producers[n.inputs[0]].name in self._unary_kernel | self._concat_kernel
                   and (producers[n.inputs[0]].op != "Concat" or len(producers[n.inputs[0]].inputs) == 2
                        and not set(producers[n.inputs[0]].inputs) & set(self._resized))
                   and len(readers[n.inputs[0]]) == 1 and n.inputs[0] not in self.output_names
                   and n.inputs[0] not in self.accumulated]
        self._before = {sparsifier.name: node for sparsifier, node in fusable}
        self._sparsifier_after = {node.name: sparsifier for sparsifier, node in fusable}
        self._parts: dict[str, tuple] = {}  # each fused Concat's inputs' (increment, mask), kept for its sparsifier
        # and a Mul kernel's increment that only such a Concat reads, as its second input (a ConvGRU's reset
        # h·r), inside that kernel too (or inside the concat kernel, where the sparsifier is the identity) in
        # the fast step: its factors' increments kept from the Mul's turn (in self._factors)
        self._concat_products = _concat_products(graph, self._before, self._binary_kernel, self.accumulated)
        self._concat_muls = {mul.name for mul in self._concat_products.values()}
        # and where a factor of such a Mul is a unary op's output that only the Mul reads (a ConvGRU's reset gate
        # r after its conv runs dense), the concat kernel applies the op too ({(Mul, factor): unary})
        self._mul_unaries = _mul_unaries(graph, self._concat_products.values(), self._unary_kernel)
        self._unary_concat = {unary.name: concat for concat, mul in self._concat_products.items()
                              for (m, _), unary in self._mul_unaries.items() if m == mul.name}
        # a unary op whose output only Concat kernels read, the first one plainly (event_flow FireNet's ReLUs
        # before its ConvGRUs): that first Concat applies it, and the later ones read the channels it wrote
        self._part_unaries = _part_unaries(graph, self._concat_kernel, self._concat_products, self._unary_kernel,
                                           self._resized)
        self._unary_concat |= {unary.name: concat for (concat, _), unary in self._part_unaries.items()}
        # a conv whose increment only a unary kernel reads (or only a residual Add that only the unary reads),
        # that unary and a sparsifier of its increment (if any) make a layer one conv_gate kernel can run
        # (where the capture measures it faster; on a CPU, always); it stores the unary's increment too where
        # anything else needs it (always, without a sparsifier: it is the layer's result)
        self._layers = {layer.conv.name: layer for layer in _layers(graph, kernel_convs, self._unary_kernel,
                                                                     self._binary_kernel, self.accumulated)}
        self._layer_at = {node.name: layer for layer in self._layers.values() for node in layer.nodes + layer.gate}
        self._kept = {layer.conv.name: (torch.zeros(shape, device=self.device),
                                        torch.zeros(spec.grid(shape), dtype=torch.int32, device=self.device))
                      for layer in self._layers.values() for v in layer.result.outputs
                      for shape in [graph.values[v].shape]
                      if len(readers.get(v, ())) > 1 or v in self.output_names or v in self.accumulated
                      or layer.sparsifier is None}
        # two layers with no sparsifier after them on one input, with one unary op (a ConvGRU's update and reset
        # gates): one conv_unary launch at the first's turn, where both run fused ({first conv: second layer})
        self._pairs = _paired_layers(graph, self._layers.values(), self._updates)
        self._second_of = {second.conv.name: first for first, second in self._pairs.items()}
        self._pair_weights = {first: paired_weights(self._conv_weight(self._layers[first].conv),
                                                    self._conv_weight(second.conv), spec)
                              for first, second in self._pairs.items()}
        # on pixel lists (LAYER_PIXEL_LISTS, or as the measured choice finds faster) a layer kernel convolves only
        # the pixels x↑'s mask reaches, a block's at a time, where its tile's pixels fit the lists' bitmaps
        # (2-D, group 1); a pair's kernel its own lists (both layers' u↑)
        self._listable = {name for name, layer in self._layers.items()
                          if LAYER_PIXEL_LISTS is not False and pixels and _on_pixel_lists(graph, layer.conv)}
        self._layer_lists: dict[str, LayerLists] = {}
        self._pair_lists: dict[str, LayerLists] = {}
        self._list_layers(self._listable if LAYER_PIXEL_LISTS else ())
        # a masked conv of group 1 on pixel lists may run as one kernel (its reach, then its conv): the measured
        # choice times it (on an H200 it won idle and at 100% active, lost at 5-20% at 260x346 and 720x1280:
        # bench (a), results/bench_gpu/h200_036631d); the fraction rule runs two
        self._one_kernel_able = {n.name for n in convs if n.name in self._conv_buffers
                                 and self._conv_buffers[n.name].pixels and _on_pixel_lists(graph, n)}
        self.one_kernel_convs: set[str] = set()
        self.measure_forms = True  # False: the measured choice times masked convs in two kernels, layers on strips
        # what the measured choice timed: {conv: {way: ms}} (a layer's masked and dense ways with its rest), and
        # the whole step's ms with each different candidate ({"newer_forms", "older_ways", "all_dense",
        # "all_dense_heuristic"})
        self.way_ms: dict[str, dict[str, float]] = {}
        self.choice_step_ms: dict[str, float] = {}
        # convs on one input with one geometry (a ConvGRU's update and reset gates), when all run dense: one cuDNN
        # conv of their weights stacked at the first's turn ({first: all of them}; its y↑ split by channels)
        self._siblings = _dense_siblings(graph, convs)
        self._stacked_weights = {first: torch.cat([self._constants[n.inputs[1]] for n in group])
                                 for first, group in self._siblings.items()}
        # with fp16 storage, each dense Conv's weights (its own, and its siblings' stacked) as TF32 halves
        self._tf32_weights = {} if storage != torch.float16 else {
            **{(n.name, False): tf32_halves(self._constants[n.inputs[1]]) for n in convs if n.op == "Conv"},
            **{(first, True): tf32_halves(w) for first, w in self._stacked_weights.items()}}
        self._sibling_out: dict[str, torch.Tensor] = {}  # the others' y↑, from the first's turn to theirs
        # an Add of two products that only it reads (a ConvGRU's or ConvLSTM's new state), with the offsets of a
        # variable (1 - z) only a product reads: one product_sum kernel, at the Add, in a step with no layer stats
        self._product_sums = {g.add.name: g for g in _product_sums(graph, self._binary_kernel)}
        self._product_at = {node.name: g for g in self._product_sums.values() for node in g.nodes}
        # and where a factor is a layer's result that only its product reads (a ConvGRU's candidate n), that
        # layer's kernel computes the sum at the Add's turn ({Add: layer}; y↑ in planned buffers)
        paired = set(self._pairs) | set(self._second_of)
        self._product_layers = {add: layer for add, group in self._product_sums.items()
                                for layer in [_factor_layer(graph, group, self._layers.values())]
                                if layer is not None and layer.conv.name not in paired}
        self._product_convs = {layer.conv.name for layer in self._product_layers.values()}
        # a unary op whose output only a product sum's nodes read and whose input only it reads (a ConvGRU's
        # gate z and candidate n after convs run dense): the sum's kernel applies it ({(Add, factor): unary})
        self._factor_unaries = _product_unaries(graph, self._product_sums.values(), self._unary_kernel, self.last_use,
                                                self.accumulated)
        self._unary_product = {unary.name: add for (add, _), unary in self._factor_unaries.items()}
        self._deferred_inputs: dict[str, tuple] = {}  # each such layer's conv input (x↑, mask), kept from its turn
        self._factors: dict[str, list] = {}  # each product's factors' (increment, mask), kept from its turn to the Add's
        self._layer_out: dict[str, tuple] = {}  # each fused layer's (y↑, mask), from its kernel's node to its sparsifier's
        self._totalled: set[str] = set()  # graph outputs whose sums a fused layer's kernel updated in this step
        self._addends: dict[str, tuple] = {}  # each residual layer's other increment and mask, kept by a timed warm-up
        self.fused_convs: set[str] = set(self._layers)
        self.fuse_layers = True  # False: no layer nor sum of products runs as one kernel (the unfused step)
        # convs run densely by cuDNN on the increment (an all-active output mask), chosen when the step is
        # captured: "measured" (the faster way on the warm-up's increment), a fraction of computed output
        # tiles, or None (never; tests set dense_convs)
        self.dense_from: float | str | None = DENSE_FROM
        self._conv_inputs: dict | None = None  # (node, args, input mask) of each conv, kept by a timed warm-up
        self.dense_convs: set[str] = set()
        # False: the dense convs take the deterministic algorithms cuDNN's heuristics pick, not the benchmarked
        # fastest (the measured choice times both with every conv dense: on an H200 event_flow FireNet's tf32
        # step at 100% active took 0.244 ms so against 0.271-0.274 benchmarked, its fp32 step 0.457 against
        # 0.332: results/bench_gpu/h200_6424e8b, h200_7d85291)
        self.cudnn_benchmarked = True
        self._all_active = {n.name: to_device(tiles.tile_mask(np.ones(graph.values[n.outputs[0]].shape, np.float32), spec),
                                              self.device) for n in graph.nodes if self.rules[n.name].mask is MaskRule.CONV}
        self._increments = {name: torch.empty(graph.values[name].shape, dtype=torch_dtype(graph.values[name].dtype),
                                              device=self.device) for name in graph.inputs}
        # the tile mask of each 4-D float32 input's increment (input_increment's, planned once)
        self._input_masks = {name: torch.zeros(spec.grid(buffer.shape), dtype=torch.int32, device=self.device)
                             for name, buffer in self._increments.items()
                             if buffer.ndim == 4 and buffer.dtype == torch.float32}
        # a recurrent state whose new value a product sum's Add makes (a ConvGRU's h) after the last read of the
        # state input's increment: the Add's kernel (product_sum, or binary unfused) writes the next step's
        # state increment and mask over the state input's, so no kernel takes the sum's difference with the
        # previous value
        self._carried = _carried_states(graph, self.state_map, self._input_masks, self._product_sums)
        for s_in in self._carried.values():  # (in self.state: a warm-up or a capture restores them)
            self.state[("carried_increment", s_in)] = torch.zeros_like(self._increments[s_in])
            self.state[("carried_mask", s_in)] = torch.zeros_like(self._input_masks[s_in])
        # (a carried mask is its product's: the OR of the factors' masks)
        self._exact_masks |= set(self._input_masks) - set(self._carried.values())
        # y↑ and its mask of each product a layer's kernel computes (a carried state's: the state input's)
        self._product_out = {add: self._carried_out(name) or dict(out=torch.zeros(shape, device=self.device),
                                                                  out_mask=torch.zeros(spec.grid(shape), dtype=torch.int32,
                                                                                       device=self.device))
                             for add in self._product_layers for name in [self._product_sums[add].add.outputs[0]]
                             for shape in [graph.values[name].shape]}
        # a graph input (not a state) that only a sparsifier reads: in the fast step that sparsifier's kernel
        # finds where the increment moved and advances the previous input itself (no input_increment launch)
        self._advanced_by = {name: readers[name][0] for name in self._input_masks
                             if name not in self.state_map and name not in self.output_names
                             and len(readers.get(name, ())) == 1 and readers[name][0].op == "Sparsify"}
        # a DATA-rule node's output whose mask nothing reads in a step without layer stats (a Resize that a
        # torch Concat reads) takes a planned all-active mask there: no tile-mask kernel
        self._unread_masks = {v: to_device(tiles.tile_mask(np.ones(graph.values[v].shape, np.float32), spec), self.device)
                              for v in self._masks_unread() if len(graph.values[v].shape) == 4}
        self._graph: torch.cuda.CUDAGraph | None = None
        self._static: dict[str, torch.Tensor] = {}

    # ---------------------------------------------------------------- the interface
    def reset(self) -> None:
        for buffer in list(self.state.values()) + list(self._conv_buffers.values()) + [p.sums for p in self._finishing]:
            buffer.zero_()

    def load_dense(self, dense: dict, feeds: dict) -> list[str]:
        """From NumPy arrays or device tensors (a dense pass on the device: nothing crosses to the host). The
        copies, zeroings and checks are multi-tensor ops, a few launches each: a refresh's host time is not
        one launch per buffer."""
        targets, sources, residuals, statistics = [], [], [], []
        for (kind, name), buf in self.state.items():
            if kind in ("accumulator", "dense_output", "output_sum", "previous_input"):
                targets.append(buf)
                sources.append(self._tensor(feeds[name] if kind == "previous_input" else dense[name]))
            elif kind in ("residual", "residual_rms"):
                residuals.append(buf)
            elif kind in STREAM_STATISTICS:
                statistics.append((name, buf))
        if targets:
            torch._foreach_copy_(targets, sources)
        for s_out, s_in in self._carried.items():  # the next step's state increment: the refreshed state less the fed
            carried = torch.sub(self.state[("output_sum", s_out)], self.state[("previous_input", s_in)],
                                out=self.state[("carried_increment", s_in)])
            tile_mask(carried, self.spec, out=self.state[("carried_mask", s_in)])
        if residuals:
            torch._foreach_zero_(residuals)
        if not statistics:
            return []
        # the largest magnitude of each: NaN or inf where a non-finite value got in; one sync a refresh
        finite = torch.isfinite(torch.stack(torch._foreach_norm([buf for _, buf in statistics], float("inf")))).cpu()
        poisoned = sorted({name for (name, _), ok in zip(statistics, finite) if not ok})
        for name, buf in statistics:  # all of a sparsifier's: its scale follows its rolling average's change
            if name in poisoned:
                buf.zero_()
        return poisoned

    def dense_feeds(self, feeds, on_device: bool = False) -> dict:
        if not on_device:
            return super().dense_feeds(feeds)
        # copies: the refresh overwrites the output sums before it stores these as the previous inputs
        return {**{name: self._tensor(v) for name, v in feeds.items()},
                **{s_in: self.state[("output_sum", s_out)].clone() for s_in, s_out in self.state_map.items()}}

    def outputs(self) -> Mapping[str, np.ndarray]:
        """A snapshot on the device, copied to the host output by output when read: a recurrent model's
        states (megabytes, each step) cross only if asked for."""
        return DeviceOutputs({name: self.state[("output_sum", name)].clone() for name in self.graph.outputs})

    def previous_inputs(self, names=None) -> dict[str, np.ndarray]:
        return {name: self._previous_input(name).to("cpu", copy=True).numpy()
                for name in (self.graph.inputs if names is None else names)}

    def _previous_input(self, name: str) -> torch.Tensor:
        """A carried state's previous value is its sum less the last step's increment (its previous-input
        buffer is the refresh's feed, which no step advances)."""
        if name in self.state_map and self.state_map[name] in self._carried:
            return self.state[("output_sum", self.state_map[name])] - self.state[("carried_increment", name)]
        return self.state[("previous_input", name)]

    def increments_from(self, feeds) -> dict[str, torch.Tensor]:
        """On the device, into buffers planned once (overwritten by the next step's): only the new inputs cross."""
        return {name: self._increments[name].copy_(_as_tensor(value)).sub_(self.state[("previous_input", name)])
                for name, value in feeds.items()}

    def step(self, increments) -> list[LayerStats]:
        """Increments as NumPy arrays or device tensors."""
        if self.collect_stats or self.device.type != "cuda":
            return super().step({name: self._tensor(v) for name, v in increments.items()})
        if self._graph is None:
            self._capture(increments)
        for name, value in increments.items():
            if value is not self._static[name]:  # (increments_from wrote it there already)
                self._static[name].copy_(_as_tensor(value), non_blocking=True)
        self._graph.replay()
        return []

    def layer_device_ms(self, increments, repeats: int = 3) -> dict[str, float]:
        """Per node, the time its kernels take on the device in a step, by the torch profiler (on a CPU,
        under the interpreter: its CPU time): what the captured graph replays, without the gaps between
        launches. A mean over `repeats` eager steps on `increments`; the state is restored afterwards."""
        from torch.profiler import ProfilerActivity, profile

        increments = {name: self._tensor(v) for name, v in increments.items()}
        collect, self.collect_stats = self.collect_stats, False
        on_device = self.device.type == "cuda"
        self._node_scope = lambda node: _synchronized_range(f"evconv::{node.name}", self.device if on_device else None)
        try:
            with self._state_kept():
                NumpyIncrementalExecutor.step(self, increments)  # compiles what a first step compiles
                with profile(activities=[ProfilerActivity.CPU] + [ProfilerActivity.CUDA] * on_device) as prof:
                    for _ in range(repeats):
                        NumpyIncrementalExecutor.step(self, increments)
        finally:
            del self._node_scope
            self.collect_stats = collect
        events = prof.events()
        ranges = [(e.name, e.time_range.start, e.time_range.end, e.cpu_time_total) for e in events
                  if e.name.startswith("evconv::") and e.device_type == torch.autograd.DeviceType.CPU]
        kernels = [(e.time_range.start, e.time_range.end) for e in events  # (not a range's device-side copy)
                   if e.device_type == torch.autograd.DeviceType.CUDA and not e.name.startswith("evconv::")]
        if on_device:
            times = device_time_by_range(ranges, kernels)
        else:
            times = {}
            for name, _, _, cpu_us in ranges:
                times[name] = times.get(name, 0.0) + cpu_us
        return {n.name: times.get(f"evconv::{n.name}", 0.0) / repeats / 1e3 for n in self.graph.nodes}

    def warm_up(self) -> None:
        """One eager step on zero input increments with the state kept: every kernel the step launches
        compiles now (seconds on a first run), not in the stream's first timed step. (The persistent conv
        outputs need no restoring: each call clears what the last one wrote.)"""
        with self._state_kept():
            NumpyIncrementalExecutor.step(self, {name: torch.zeros_like(buffer) for name, buffer in self._increments.items()
                                                 if name not in self.state_map})

    @contextlib.contextmanager
    def _state_kept(self):
        """The state buffers as they were before the block, whatever it stepped."""
        saved = {key: buf.clone() for key, buf in self.state.items()}
        try:
            yield
        finally:
            for key, buf in self.state.items():
                buf.copy_(saved[key])
            for pack in self._finishing:  # (a gate timed alone leaves its sums to a finish that never came)
                pack.sums.zero_()

    def _capture(self, increments) -> None:
        """Warm up (compiles the kernels), choose each conv's way from the warm-up's activity, and capture
        one step; the state is restored, so capturing advances nothing."""
        # the graph reads the increments from increments_from's buffers
        self._static = {name: self._increments[name] if v is self._increments[name] else
                        self._increments[name].copy_(self._tensor(v)) for name, v in increments.items()}
        if self.dense_from is not None:  # every conv masked and unfused in the warm-up: each measures its tiles
            self.dense_convs, self.fused_convs, self.one_kernel_convs = set(), set(), set()
            self._conv_inputs = {} if self.dense_from == "measured" else None
        with self._state_kept():  # (its copies are queued before the side stream waits for them)
            side = torch.cuda.Stream()
            side.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(side):
                NumpyIncrementalExecutor.step(self, self._static)
                if self.dense_from is not None:
                    self.dense_convs, self.fused_convs, self.one_kernel_convs, listed = self._chosen_ways(
                        _graph_ms, lambda: NumpyIncrementalExecutor.step(self, self._static))
                    self._list_layers(listed)
                NumpyIncrementalExecutor.step(self, self._static)
            torch.cuda.current_stream().wait_stream(side)
            self._graph = torch.cuda.CUDAGraph()
            with torch.cuda.graph(self._graph):
                NumpyIncrementalExecutor.step(self, self._static)

    def _chosen_ways(self, time, step=None) -> tuple[set[str], set[str], set[str], set[str]]:
        """After a warm-up step: (the convs to run dense, the convs to run fused with their layer, the masked
        convs to run as one kernel, the fused layers to run on pixel lists).
        "measured": each conv on the warm-up's input, timed by `time` (a callable's ms) dense, masked and,
        where it can, masked in one kernel; a conv heading a layer also as the layer's one conv_gate kernel
        (on strips, and on pixel lists where it can and LAYER_PIXEL_LISTS leaves the choice), against its
        faster way plus the unary and sparsifier after it as the unfused step runs them; the fastest kept.
        With `step` (the whole step, a callable), that choice, the fastest of OLD_WAYS where it differs and
        every conv dense (with cuDNN's benchmarked algorithms, and with its heuristics': cudnn_benchmarked,
        which this sets) are each timed as the whole step and the fastest kept: timed alone, a dense conv is
        charged nodes the step folds into other kernels (its nonlinearities into their readers', a
        ConvGRU's two gates into one cuDNN conv; on an H200 FireNet's capture swapped 10 cuDNN convs for
        one-kernel masked ones, 29 launches and 0.2495 ms a step where the 28th session's H100 had 23 and
        0.224: results/bench_gpu/NOTES.md). Where timing fails (a card that refuses a capture), the fraction
        rule at DENSE_FRACTION, with a warning. A fraction: dense the convs whose computed output tiles in
        the warm-up reach it, fused the layers of the others, in two kernels and on the lists
        LAYER_PIXEL_LISTS forces."""
        fraction = self.dense_from
        self.cudnn_benchmarked = True
        forced_lists = set(self._listable) if LAYER_PIXEL_LISTS else set()
        self._list_layers(forced_lists)  # (a capture before may have chosen others)
        if fraction == "measured":
            inputs, self._conv_inputs = self._conv_inputs, None
            ways = {}
            try:
                for name, (node, args, in_mask) in inputs.items():
                    ways[name] = {"dense": time(lambda: self._dense_conv(node, args)),
                                  "masked": time(lambda: self._masked_conv(node, args, in_mask))}
                    if self.measure_forms and name in self._one_kernel_able:
                        ways[name]["one_kernel"] = time(lambda: self._masked_conv(node, args, in_mask, one_kernel=True))
                    if name in self.layers and self.fuse_layers:
                        layer = self._layers[name]
                        y, y_mask = (r[0] for r in self._masked_conv(node, args, in_mask)[:2])
                        # (nothing after the conv, as FireNet's image: no rest to time; a capture of nothing
                        # is an empty CUDA graph, which torch warns of)
                        after = layer.nodes[1:] + layer.gate
                        rest = time(lambda: self._layer_rest(layer, y, y_mask)) if after else 0.0
                        ways[name] = {way: ms + rest for way, ms in ways[name].items()}
                        ways[name]["fused"] = time(lambda: self._fused_layer(layer, args[0], in_mask))
                        if self.measure_forms and LAYER_PIXEL_LISTS is None and name in self._listable:
                            self._list_layers({name})
                            ways[name]["fused_lists"] = time(lambda: self._fused_layer(layer, args[0], in_mask))
                            self._list_layers(forced_lists)
                candidates = {"newer_forms": {name: min(times, key=times.get) for name, times in ways.items()},
                              "older_ways": {name: min((way for way in OLD_WAYS if way in times), key=times.get)
                                             for name, times in ways.items()},
                              "all_dense": dict.fromkeys(ways, "dense")}
                distinct = {}  # (the first label of each different choice)
                for label, choice in candidates.items():
                    if choice not in distinct.values():
                        distinct[label] = choice
                self.way_ms, self.choice_step_ms, best = ways, {}, candidates["newer_forms"]
                if step is not None and ways:
                    distinct["all_dense_heuristic"] = candidates["all_dense"]  # (with heuristics' algorithms)
                    self.choice_step_ms = {label: self._step_ms(choice, forced_lists, step, time,
                                                                benchmarked=label != "all_dense_heuristic")
                                           for label, choice in distinct.items()}
                    label = min(self.choice_step_ms, key=self.choice_step_ms.get)  # (a tie: the first)
                    best, self.cudnn_benchmarked = distinct[label], label != "all_dense_heuristic"
                return self._ways_sets(best, forced_lists)
            except RuntimeError as exc:
                warnings.warn(f"timing each conv both ways failed ({exc}); convs run dense from {DENSE_FRACTION:.0%} "
                              "of their output tiles computed")
                fraction = DENSE_FRACTION
                self._list_layers(forced_lists)  # (a failure may leave a layer's own)
        dense = {name for name, b in self._conv_buffers.items() if self._fraction(b.out_mask) >= fraction}
        return dense, set(self._layers) - dense if self.fuse_layers else set(), set(), forced_lists

    @staticmethod
    def _ways_sets(best: dict[str, str], forced_lists: set[str]) -> tuple[set[str], set[str], set[str], set[str]]:
        """{conv: its way} as _chosen_ways returns it: (dense, fused, one kernel, on pixel lists)."""
        chosen = {way: {name for name, w in best.items() if w == way} for way in WAYS}
        return (chosen["dense"], chosen["fused"] | chosen["fused_lists"], chosen["one_kernel"],
                chosen["fused_lists"] | forced_lists)

    def _step_ms(self, best: dict[str, str], forced_lists: set[str], step, time, benchmarked: bool = True) -> float:
        """The whole step timed by `time` with each conv run as `best` says (cuDNN's algorithms `benchmarked`
        or its heuristics'), from the state as it is (kept); the ways before restored."""
        kept = self.dense_convs, self.fused_convs, self.one_kernel_convs
        self.dense_convs, self.fused_convs, self.one_kernel_convs, listed = self._ways_sets(best, forced_lists)
        self._list_layers(listed)
        self.cudnn_benchmarked = benchmarked
        try:
            with self._state_kept():
                return time(step)
        finally:
            self.dense_convs, self.fused_convs, self.one_kernel_convs = kept
            self._list_layers(forced_lists)
            self.cudnn_benchmarked = True

    def _list_layers(self, names) -> None:
        """The layers whose kernels run on pixel lists: these (of _listable), their lists kept or allocated,
        the others' freed; a pair of layers' kernel on its own lists where its first layer's are."""
        spec, values = self.spec, self.graph.values
        lists, pairs = self._layer_lists, self._pair_lists
        self._layer_lists, self._pair_lists = {}, {}
        for name in names:
            conv = self._layers[name].conv
            in_shape, shape = values[conv.inputs[0]].shape, values[conv.outputs[0]].shape
            self._layer_lists[name] = lists.get(name) or LayerLists.allocate(in_shape, shape, spec, self.device)
            if name in self._pair_weights:
                paired = (shape[0], self._pair_weights[name].shape[0], *shape[2:])
                self._pair_lists[name] = pairs.get(name) or LayerLists.allocate(in_shape, paired, spec, self.device)

    def _layer_inputs(self, layer, x, in_mask):
        """The increments and masks a layer's nodes read, with x↑ its conv's output (or input: the kernel's)."""
        incs = {layer.conv.outputs[0]: x, layer.carrier: x}  # (the kernel reads the carrier, the rest the conv's)
        masks = {layer.conv.outputs[0]: in_mask, layer.carrier: in_mask}
        if layer.add is not None:
            incs[layer.addend], masks[layer.addend] = self._addends[layer.conv.name]
        return incs, masks

    def _fused_layer(self, layer, x, in_mask):
        """The layer's one kernel on its conv's input; its result (its sparsifier's y↑, or the unary's v↑)."""
        v = self._conv_gate(layer, *self._layer_inputs(layer, x, in_mask), self._summed(layer))[0][0]
        return v if layer.sparsifier is None else self._layer_out.pop(layer.sparsifier.name)[0]

    def _layer_rest(self, layer, y, y_mask):
        """The nodes after a layer's conv as the unfused step runs them, on its y↑ (its unary op in a kernel of
        its own, not in a product sum's: the layer's result is what is timed and compared)."""
        incs, masks = self._layer_inputs(layer, y, y_mask)
        kept = self._unary_product, self._unary_concat
        self._unary_product, self._unary_concat = {}, {}
        try:
            for node in layer.nodes[1:] + layer.gate:
                outs, out_masks, _ = self._node_increment(node, incs, masks)
                incs[node.outputs[0]], masks[node.outputs[0]] = outs[0], out_masks[0]
        finally:
            self._unary_product, self._unary_concat = kept
        return incs[layer.last.outputs[0]]

    # ---------------------------------------------------------------- device hooks of the step
    @property
    def constants(self):
        return self._constants

    def _tensor(self, value) -> torch.Tensor:
        return value.to(self.device) if isinstance(value, torch.Tensor) else to_device(value, self.device)

    def _input_increments(self, increments, states) -> dict:
        """A 4-D float32 input's in one pass (its mask, the previous input advanced, and a state input's
        increment, into planned buffers); any other input's as the specification computes it."""
        done = {name: input_increment(x.contiguous(), self.state[("previous_input", name)], self.spec,
                                      mask=self._input_masks[name]) if not self._advanced(name) else (x, None)
                for name, x in increments.items() if name in self._input_masks}
        for s_in in (s for s in states if s in self._input_masks):
            if self.state_map[s_in] in self._carried:  # written by the kernel of the last step's state Add
                done[s_in] = self.state[("carried_increment", s_in)], self.state[("carried_mask", s_in)]
                continue
            done[s_in] = input_increment(self.state[("output_sum", self.state_map[s_in])],
                                         self.state[("previous_input", s_in)], self.spec, difference=True,
                                         out=self._increments[s_in], mask=self._input_masks[s_in])
        rest = super()._input_increments({n: x for n, x in increments.items() if n not in done},
                                         [s for s in states if s not in done])
        return {**done, **rest}

    def _tile_mask(self, x):
        if x.ndim != 4:
            return (x != 0).any().reshape(1).to(torch.int32) if self.collect_stats else self._flag_set
        if not x.is_floating_point():  # (an index's increment, ArgMax's: the kernel reads floats)
            x = (x != 0).to(torch.float32)
        return tile_mask(x.contiguous(), self.spec)

    def _data_mask(self, name: str, x):
        return self._tile_mask(x) if self.collect_stats or name not in self._unread_masks else self._unread_masks[name]

    def _torch_path(self, node) -> bool:
        """Whether the node's increment runs through the torch op table (the specification's generic step)."""
        return (node.op != "Sparsify" and self.rules[node.name].mask is not MaskRule.CONV
                and not any(node.name in kind for kind in (self._layer_at, self._product_at, self._sparsifier_after,
                                                           self._binary_kernel, self._concat_kernel, self._unary_kernel,
                                                           self._resize_nodes)))

    def _masks_unread(self) -> set[str]:
        """The DATA-rule outputs whose masks no reader takes without layer stats: every reader runs through
        torch and makes its own output's mask from its data, or ORs the input masks into a mask none reads."""
        read: set[str] = set()  # (a graph output's mask is read by nothing)
        for node in reversed(self.graph.nodes):
            if node.name in self._concat_kernel and node.name not in self._sparsifier_after:
                continue  # (its kernel makes its mask from its data)
            if not self._torch_path(node) or (self.rules[node.name].mask is MaskRule.OR and read & set(node.outputs)):
                read |= set(self.graph.variable_inputs(node))
        return {v for node in self.graph.nodes if self._torch_path(node) and self.rules[node.name].mask is MaskRule.DATA
                for v in node.outputs if v not in read}

    def _node_increment(self, node, incs, masks):
        layer = self._layer_at.get(node.name)
        if layer is not None and self._layer_fused(layer):
            if node is layer.sparsifier:
                y, mask = self._layer_out.pop(node.name)
                return [y], [mask], lambda: 0
            if node.name == layer.kernel_node.name and self._in_product(layer):
                self._deferred_inputs[layer.conv.name] = (incs[layer.carrier], masks[layer.carrier])
                x = layer.carrier  # a stand-in: the product's Add runs the layer's kernel
                return [incs[x]], [masks[x]], lambda: 0
            if node.name == layer.kernel_node.name:
                summed = self._summed(layer)
                if summed:
                    self._totalled.add(node.outputs[0])
                return self._conv_gate(layer, incs, masks, summed)
            x = self.graph.variable_inputs(node)[0]  # a stand-in: the conv's is its input (as is the bias's then),
            return [incs[x]], [masks[x]], lambda: 0   # the unary's after an Add the kernel's v↑
        if (node.name in self._unary_product and self._unary_in_product(node)
                or node.name in self._unary_concat and self._unary_in_concat(node)):
            x = node.inputs[0]  # a stand-in: its product sum's (or Concat's) kernel applies the op to x↑
            return [incs[x]], [masks[x]], lambda: 0
        group = self._product_at.get(node.name)
        if group is not None and self.fuse_layers and not self.collect_stats:
            if node is group.add:
                return self._product_sum(group)
            if node.op == "Mul":  # its factors, kept for the kernel (they may die before the Add)
                self._factors[node.name] = [(incs[v], masks[v]) for v in node.inputs]
            x = self.graph.variable_inputs(node)[0]  # a stand-in (an offset's: its variable's increment, unsigned)
            return [incs[x]], [masks[x]], lambda: 0
        if node.name in self._resize_nodes and not self.collect_stats:
            x = node.inputs[0]  # a stand-in: the Concat's kernel reads x through the Resize
            return [incs[x]], [masks[x]], lambda: 0
        if node.name in self._concat_muls and not self.collect_stats:
            self._factors[node.name] = [(incs[v], masks[v]) for v in node.inputs]
            x = node.inputs[0]  # a stand-in: its Concat's kernel, or the sparsifier's after it, computes the product
            return [incs[x]], [masks[x]], lambda: 0
        if node.name in self._sparsifier_after and self._fusion(self._sparsifier_after[node.name]) is not None:
            if node.op == "Concat":  # (its inputs may die before the sparsifier's turn)
                self._parts[node.outputs[0]] = [(incs[v], masks[v]) for v in node.inputs]
            x = node.inputs[0]  # a stand-in: the sparsifier after it reads this input and applies the op
            return [incs[x]], [masks[x]], lambda: 0
        if node.op == "Sparsify" and self._fusion(node) == "concat":
            (a, a_mask), (b, b_mask) = self._parts.pop(node.inputs[0])
            mul = self._concat_products.get(self._before[node.name].name)
            if mul is None:
                return self._sparsify(node, a.contiguous(), a_mask, concat=(b.contiguous(), b_mask))
            return self._sparsify(node, a.contiguous(), a_mask, concat_product=self._product_factors(mul))
        if node.op == "Sparsify" and self._fusion(node) == "input":
            x = node.inputs[0]
            return self._sparsify(node, incs[x].contiguous(), advance=self.state[("previous_input", x)])
        if node.op == "Sparsify" and self._fusion(node) == "unary":
            x = node.inputs[0]
            return self._sparsify(node, incs[x], masks[x], self._unary_args(self._before[node.name]))
        if node.op == "Sparsify" and self._passes_through(node):
            x, name = node.inputs[0], node.outputs[0]
            # a masked conv wants the exact mask (x's own may mark tiles of zeros); a dense one none
            exact = not self._sparse_readers.get(name, {None}) <= self.dense_convs and x not in self._exact_masks
            return [incs[x]], [self._tile_mask(incs[x]) if exact else masks[x]], lambda: 0
        if node.op == "Sparsify":
            return self._sparsify(node, incs[node.inputs[0]], masks[node.inputs[0]])
        if node.name in self._binary_kernel:
            if self._conv_inputs is not None and layer is not None:  # a timed warm-up: the layer's other input
                self._addends[layer.conv.name] = (incs[layer.addend].clone(), masks[layer.addend].clone())
            return self._binary_increment(node, incs, masks)
        if node.name in self._concat_kernel:
            mul = self._concat_products.get(node.name)
            if mul is not None and not self.collect_stats:  # (the Mul's increment is a stand-in)
                y, mask = concat([incs[node.inputs[0]].contiguous()], self.spec, product=self._product_factors(mul))
            else:
                ops = [self._op_of(self._part_unaries.get((node.name, v)), self._unary_in_concat) for v in node.inputs]
                y, mask = concat([Resized(incs[v].contiguous(), *self._resized[v][1:]) if v in self._resized
                                  and not self.collect_stats else incs[v].contiguous() for v in node.inputs], self.spec,
                                 ops=ops)
                at = 0
                for v, op in zip(node.inputs, ops):  # later readers of an op's output read it here
                    width = self.graph.values[v].shape[1]
                    if op is not None:
                        incs[v] = y[:, at:at + width]
                    at += width
            return [y], [mask], lambda: self._executed_flops(node, mask)
        if node.name not in self._unary_kernel:
            return super()._node_increment(node, incs, masks)
        x = node.inputs[0]
        mask = masks[x]
        y = unary_increment(node.op, incs[x], self.state[("accumulator", x)], mask, self.spec,
                            kernel_alpha(node), update=x in self._updates[node.name])
        return [y], [mask], lambda: self._executed_flops(node, mask)

    def _product_factors(self, mul) -> list[Factor]:
        """The Factors of a Mul fused into its Concat's kernel, from the increments kept at its turn."""
        return [Factor(inc.contiguous(), self.state[("accumulator", v)], mask, 1.0, v in self._updates[mul.name],
                       self._op_of(self._mul_unaries.get((mul.name, v)), self._unary_in_concat))
                for (inc, mask), v in zip(self._factors.pop(mul.name), mul.inputs)]

    def _binary_increment(self, node, incs, masks):
        a, b = node.inputs
        product = node.op == "Mul"
        accumulators = dict(a_acc=self.state[("accumulator", a)], b_acc=self.state[("accumulator", b)]) if product else {}
        y, mask = binary_increment(node.op, incs[a], incs[b], masks[a], masks[b], self.spec, **accumulators,
                                   update_a=a in self._updates.get(node.name, ()),
                                   update_b=b != a and b in self._updates.get(node.name, ()),
                                   **self._carried_out(node.outputs[0]))
        return [y], [mask], lambda: self._executed_flops(node, mask)

    def _product_sum(self, group):
        kept = [factor for product in group.products for factor in self._factors.pop(product.name)]
        factors = [Factor(inc.contiguous(), self.state[("accumulator", v)], mask, sign, v in self._updates[product.name],
                          self._factor_unary(group, v)) for (inc, mask), (product, v, sign) in zip(kept, group.factors)]
        name = group.add.outputs[0]
        total = self.state[("output_sum", name)] if name in self.output_names else None
        if total is not None:  # (a recurrent state: the kernel adds the step's increment to its sum)
            self._totalled.add(name)
        layer = self._product_layers.get(group.add.name)
        if layer is None or not self._in_product(layer):
            y, mask = product_sum_increment(factors, self.spec, total=total, **self._carried_out(name))
            return [y], [mask], lambda: 0
        # the layer's result as the last factor (a·b + c·d = c·d + a·b, c·d = d·c)
        at = [v for _, v, _ in group.factors].index(layer.result.outputs[0])
        factors = factors[2:] + factors[:2] if at < 2 else factors
        factors = factors[:2] + factors[2:][::-1] if at % 2 == 0 else factors
        x, in_mask = self._deferred_inputs.pop(layer.conv.name)
        out = self._product_out[group.add.name]
        y, mask = conv_unary(x.contiguous(), self._conv_weight(layer.conv), in_mask, self.graph.values[name].shape,
                             layer.conv.attrs, self.spec, self._unary_args(layer.unary), layer.conv.op == "ConvTranspose",
                             self._dot_precision, out["out"], out["out_mask"], total=total, product=factors,
                             lists=self._layer_lists.get(layer.conv.name))
        return [y], [mask], lambda: 0

    def _unary_in_product(self, unary) -> bool:
        """Whether the product sum that reads unary node `unary`'s output applies the op now (it runs as its
        own kernel, not a layer's, and the unary is not inside a fused layer)."""
        if self.collect_stats or not self.fuse_layers:
            return False
        layer, product_layer = self._layer_at.get(unary.name), self._product_layers.get(self._unary_product[unary.name])
        return ((layer is None or not self._layer_fused(layer))
                and (product_layer is None or not self._in_product(product_layer)))

    def _unary_in_concat(self, unary) -> bool:
        """Whether the concat kernel applies unary node `unary` now, in the product it computes or the part it
        reads (the Concat's sparsifier is the identity, or reads it unfused), the unary not in a fused layer."""
        if self.collect_stats or not self.fuse_layers:
            return False
        layer, sparsifier = self._layer_at.get(unary.name), self._sparsifier_after.get(self._unary_concat[unary.name])
        return (layer is None or not self._layer_fused(layer)) and (sparsifier is None or self._fusion(sparsifier) is None)

    def _factor_unary(self, group, v) -> tuple | None:
        """A product sum's factor v's Factor.unary: the op its kernel applies, if it does now."""
        return self._op_of(self._factor_unaries.get((group.add.name, v)), self._unary_in_product)

    def _op_of(self, unary, applied) -> tuple | None:
        """Factor.unary (or a Concat part's op) of unary node `unary` where `applied(unary)` says a reader's
        kernel applies it now."""
        if unary is None or not applied(unary):
            return None
        u = unary.inputs[0]
        return unary.op, self.state[("accumulator", u)], kernel_alpha(unary), u in self._updates[unary.name]

    def _carried_out(self, name: str) -> dict:
        """Where a kernel writes value `name`'s increment and mask: a carried state's over its state input's."""
        s_in = self._carried.get(name)
        return {} if s_in is None else dict(out=self.state[("carried_increment", s_in)],
                                            out_mask=self.state[("carried_mask", s_in)])

    def _produced(self, name, value, mask, incs, masks):
        if name not in self._totalled:
            return super()._produced(name, value, mask, incs, masks)
        self._totalled.remove(name)  # its layer's kernel added it to the output's sum
        incs[name], masks[name] = value, mask

    def _accumulate(self, name: str, increment) -> None:
        if name not in self._fused_updates:  # else a fused kernel (unary, Mul) has added it
            super()._accumulate(name, increment)

    def _fraction(self, mask) -> float:
        return float((mask != 0).float().mean()) if mask.numel() else 0.0

    def _count(self, mask) -> int:
        return int(torch.count_nonzero(mask))

    def _active(self, mask) -> np.ndarray:
        return (mask != 0).cpu().numpy()

    def _stopwatch(self):
        """On CUDA, events around the node's kernels: its time on the GPU's timeline, read after the step."""
        if self.device.type != "cuda":
            return super()._stopwatch()
        start = torch.cuda.Event(enable_timing=True)
        start.record()

        def stop():
            end = torch.cuda.Event(enable_timing=True)
            end.record()
            return lambda: start.elapsed_time(end) / 1e3
        return stop

    def _deferred(self, read):
        return read  # after the step: every mask and count is its node's own buffer, so nothing waits per node

    def _resolved(self, stats: list) -> list[LayerStats]:
        if stats and self.device.type == "cuda":  # (none while a CUDA graph captures the step)
            torch.cuda.synchronize(self.device)
        return [read() for read in stats]

    def _unchanged(self, variables, masks) -> bool:
        return False  # deciding would wait for the device: the kernels skip inactive tiles themselves

    def _place(self, kind: str, name: str, value):
        return value

    def _conv(self, node, args, in_mask):
        if self._conv_inputs is not None:  # a warm-up that times each conv both ways afterwards
            self._conv_inputs[node.name] = (node, [args[0].clone(), *args[1:]], in_mask.clone())
        if node.name in self._sibling_out:
            return [self._sibling_out.pop(node.name)], [self._all_active[node.name]], lambda: self.dense_flops[node.name]
        if node.name not in self.dense_convs:
            return self._masked_conv(node, args, in_mask)
        group = self._siblings.get(node.name, ())
        if not group or group[1].name not in self.dense_together:
            return self._dense_conv(node, args)
        (y,), mask, _ = self._dense_conv(node, [args[0], self._stacked_weights[node.name]], stacked=True)
        y, *parts = torch.split(y, [self.graph.values[n.outputs[0]].shape[1] for n in group], dim=1)
        self._sibling_out.update((n.name, part) for n, part in zip(group[1:], parts))
        return [y], mask, lambda: self.dense_flops[node.name]

    def _dense_conv(self, node, args, stacked: bool = False):
        """cuDNN on the whole increment (`stacked`: the siblings' stacked weights), in float32 whatever the
        storage: a half-precision conv's y↑ and weights are rounded where no residual carries it (2.1e-3 and
        2.5e-3 in event_flow FireNet's flow over 100 steps: results/precision_*); an fp16 x↑ at TF32 with the
        weights' TF32 halves (exact), a float32 one in IEEE fp32 (exact) or, for the tf32 precision, TF32."""
        x, w = args[0], args[1]
        halves = self._tf32_weights.get((node.name, stacked)) if x.dtype == torch.float16 else None
        if halves is not None:
            with torch_ref.cudnn_flags(True, self.cudnn_benchmarked):
                y = torch_ref.run_node(node, [twice_per_group(x, 1 if stacked else node.attrs["group"]), halves])[0]
        else:
            with torch_ref.cudnn_flags(self.precision == "tf32", self.cudnn_benchmarked):  # fp32 stays exact
                y = torch_ref.run_node(node, [x.float(), w])[0]
        return [y], [self._all_active[node.name]], lambda: self.dense_flops[node.name]

    def _masked_conv(self, node, args, in_mask, one_kernel: bool | None = None):
        """`one_kernel`: as the measured choice made it (one_kernel_convs) when None."""
        x, w = args[0], args[1]
        out_shape = self.graph.values[node.outputs[0]].shape
        transposed = node.op == "ConvTranspose"
        buffers = self._conv_buffers[node.name]
        w = self._kernel_weights.get(node.name, w)
        one_kernel = node.name in self.one_kernel_convs if one_kernel is None else one_kernel
        y, out_mask, reach = masked_conv(x, w, in_mask, out_shape, node.attrs, self.spec, transposed,
                                         self._dot_precision, buffers, one_kernel=one_kernel)
        return [y], [out_mask], lambda: self._conv_flops(node, x.shape, w.shape, in_mask, reach, out_shape)

    def _conv_flops(self, node, x_shape, w_shape, in_mask, reach, out_shape) -> int:
        """Counted as the NumPy specification counts them."""
        if node.op == "ConvTranspose":
            return _conv_work(in_mask.cpu().numpy() != 0, self.spec, x_shape[2:], x_shape[1], int(np.prod(w_shape[1:])))
        per_pixel = (w_shape[0] // node.attrs["group"]) * w_shape[2] * w_shape[3]
        return _conv_work(reach.cpu().numpy() != 0, self.spec, out_shape[2:], x_shape[1], per_pixel)

    def _passes_through(self, node) -> bool:
        """At t_p = 0 the element and tile gates emit every change (the residual stays zero): a sparsifier is
        the identity, and the fast step computes only the tile mask, if a masked conv reads it. Not so with
        fp16 storage, whose rounding the residual carries, nor for a budget, which may hold changes."""
        name = node.outputs[0]
        return (not self.collect_stats and node.attrs["threshold"] == 0 and name in self._sparse_out
                and self._sparse_out[name].dtype == torch.float32 and name not in self.output_names
                and not (node.attrs.get("gate") == "budget" and node.attrs.get("budget", 1.0) < 1.0))

    def _kernel_gate(self, node) -> str | None:
        """The sparsify kernel's gate for this sparsifier, or None where the torch rule runs instead."""
        if self._gate_view(node) is None:
            return None
        gate = node.attrs.get("gate", "element")
        if len(self.graph.values[node.outputs[0]].shape) != 4:
            return "element"  # the rule rounds the elements of a value that is not 4-D, whatever its gate
        if gate == "budget" and node.attrs.get("budget", 1.0) >= 1.0:
            gate = "tile"  # a budget of every unit is the tile gate
        return gate if gate in SPARSIFY_KERNEL_GATES else None

    def _gate_view(self, node) -> tuple[int, ...] | None:
        return _gate_view(self.graph.values[node.outputs[0]].shape, node.attrs.get("batch_axis", 0))

    @property
    def layers(self) -> dict[str, str]:
        """The layers one conv_gate kernel can run: {conv: the node the layer ends in (its sparsifier, or its
        unary where no sparsifier follows)}."""
        return {conv: layer.last.name for conv, layer in self._layers.items()
                if layer.sparsifier is None or self._kernel_gate(layer.sparsifier) is not None}

    @property
    def dense_together(self) -> dict[str, str]:
        """{conv: the conv at whose turn one cuDNN conv computes both} for dense convs on one input (its time is
        the first's)."""
        return {n.name: first for first, group in self._siblings.items()
                if all(m.name in self.dense_convs for m in group) for n in group[1:]}

    @property
    def fused_layers(self) -> set[str]:
        """The convs whose layers a step without layer stats runs as one conv_gate kernel."""
        return set(self.layers) & (self.fused_convs - self.dense_convs) if self.fuse_layers else set()

    def own_bytes(self) -> int:
        """The device tensors its attributes hold (weights, kernel buffers: its step's increments live in
        these, not in the plan's temporaries), each storage once, less the plan's state. Not the captured
        step's own pool (what its dense convs allocate inside the graph: torch.cuda.memory_allocated has it)."""
        planned = {t.untyped_storage().data_ptr() for t in self.state.values()}
        storages, seen = {}, set()

        def walk(value):
            if id(value) in seen:
                return
            seen.add(id(value))
            if isinstance(value, torch.Tensor):
                storage = value.untyped_storage()
                if storage.data_ptr() not in planned:
                    storages[storage.data_ptr()] = storage.nbytes()
            elif isinstance(value, Mapping):
                for item in value.values():
                    walk(item)
            elif isinstance(value, (list, tuple, set, frozenset)):
                for item in value:
                    walk(item)
            elif dataclasses.is_dataclass(value) and not isinstance(value, type):
                for field in dataclasses.fields(value):
                    walk(getattr(value, field.name))
            elif isinstance(value, IncrementalExecutor | DenseExecutor):  # (the torch executor of refreshes)
                walk(vars(value))

        seen.add(id(self))
        walk(vars(self))
        return sum(storages.values())

    @property
    def listed_layers(self) -> set[str]:
        """The fused layers whose kernels run on pixel lists (LayerLists)."""
        return self.fused_layers & set(self._layer_lists)

    @property
    def fused_nodes(self) -> set[str]:
        """The nodes a step without layer stats runs inside conv_gate kernels: each fused layer's conv, bias,
        Add, unary and sparsifier (the kernel's time is the layer's last node's)."""
        return {node.name for conv in self.fused_layers for layer in [self._layers[conv]]
                for node in layer.nodes + layer.gate}

    def _layer_fused(self, layer) -> bool:
        """Whether the layer runs as one kernel now: only without layer stats, which time and count every
        node on its own."""
        return not self.collect_stats and layer.conv.name in self.fused_layers

    def _fusion(self, node) -> str | None:
        """How sparsifier `node` runs now: "layer" (the conv, Add and unary before it, and itself, in one
        conv_gate kernel), "unary" or "concat" (the node before it inside its kernel), "input" (it advances
        the graph input it reads) or None (alone)."""
        if self.collect_stats or self._kernel_gate(node) is None:
            return None
        layer = self._layer_at.get(node.name)
        if layer is not None and self._layer_fused(layer):
            return "layer"
        before = self._before.get(node.name)
        if self._passes_through(node):
            return None
        if before is None:
            return "input" if self._advanced_by.get(node.inputs[0]) is node else None
        return "concat" if before.op == "Concat" else "unary"

    def _advanced(self, name: str) -> bool:
        """Whether graph input `name`'s sparsifier advances it this step (its increment kernel does not run)."""
        sparsifier = self._advanced_by.get(name)
        return sparsifier is not None and self._fusion(sparsifier) == "input"

    def _summed(self, layer) -> bool:
        """Whether the layer's kernel adds its increment to a graph output's sum (no sparsifier after it)."""
        return layer.sparsifier is None and layer.kernel_node.outputs[0] in self.output_names

    def _conv_gate(self, layer, incs, masks, summed: bool = False):
        """The layer in one kernel, at its kernel node (every input computed by then): x↑ and its mask are the
        conv's input's (the conv's stand-in). Keeps the sparsifier's (y↑, mask) for its node; returns the
        unary's increment (a stand-in where only the sparsifier reads it). `summed`: the kernel adds the
        unary's increment to its output's sum (a layer without a sparsifier, ending in a graph output)."""
        conv, unary, node = layer.conv, layer.unary, layer.sparsifier
        x, in_mask = incs[layer.carrier], masks[layer.carrier]
        fused = None if unary is None else self._unary_args(unary)
        kept = self._kept.get(conv.name)
        add = (incs[layer.addend].contiguous(), masks[layer.addend]) if layer.add is not None else None
        x, w = x.contiguous(), self._conv_weight(conv)
        transposed = conv.op == "ConvTranspose"
        if node is None:
            if self._pair_fused(self._second_of.get(conv.name)):  # its kernel ran at the first layer's turn
                return [kept[0]], [kept[1]], lambda: 0
            paired, lists = None, self._layer_lists.get(conv.name)
            if self._pair_fused(conv.name):
                second = self._pairs[conv.name]
                w, lists = self._pair_weights[conv.name], self._pair_lists.get(conv.name)
                paired = (*self._kept[second.conv.name], self.state[("accumulator", second.unary.inputs[0])])
            result = layer.result.outputs[0]
            total = self.state[("output_sum", result)] if summed else None
            v, v_mask = conv_unary(x, w, in_mask, self.graph.values[result].shape, conv.attrs, self.spec,
                                   fused, transposed, self._dot_precision, *kept, total=total, add=add, paired=paired,
                                   lists=lists)
            return [v], [v_mask], lambda: 0
        name = node.outputs[0]
        residual, rolling, scale = (self.state[(kind, name)] for kind in ("residual", "rolling_input", "scale"))
        self._layer_out[name] = conv_gate(
            x, w, in_mask, self.graph.values[name].shape, conv.attrs, self.spec, residual, rolling, scale,
            node.attrs["threshold"], ROLLING_WEIGHT, fused, transposed, self._dot_precision, self._kernel_gate(node),
            out=self._sparse_out[name], mask=self._sparse_mask[name], scratch=self._scratch[name], keep=kept,
            skip=self._skip(name), add=add, lists=self._layer_lists.get(conv.name), finish=False,
            tf32=self._tf32_inputs)
        v, v_mask = kept or (x, in_mask)
        return [v], [v_mask], lambda: 0

    def _unary_args(self, unary) -> tuple:
        """A fused unary op as the kernels take it: (op, its input's accumulator, alpha, whether to update it)."""
        u = unary.inputs[0]
        return unary.op, self.state[("accumulator", u)], kernel_alpha(unary), u in self._updates[unary.name]

    def _conv_weight(self, conv):
        return self._kernel_weights[conv.name]

    def _in_product(self, layer) -> bool:
        """Whether a product sum's Add runs this layer's kernel now (the layer fused, and so the sum)."""
        return layer.conv.name in self._product_convs and self._layer_fused(layer)

    def _pair_fused(self, first: str | None) -> bool:
        """Whether the pair of layers that conv `first` heads runs as one kernel now (both layers fused)."""
        return (first in self._pairs and not self.collect_stats
                and {first, self._pairs[first].conv.name} <= self.fused_layers)

    def _sparsify(self, node, x, in_mask=None, before=None, concat=None, concat_product=None, advance=None):
        """`in_mask`: x's tile mask; `before`: the fused unary's (op, accumulator, alpha, update), x and in_mask
        are then its input's; `concat`: the fused Concat's second input (increment, mask), or `concat_product`:
        the two Factors of the Mul that makes it, x and in_mask are then its first's; `advance`: x is a graph
        input's increment (no mask), this its previous value to advance."""
        name = node.outputs[0]
        residual, rolling, scale = (self.state[(kind, name)] for kind in ("residual", "rolling_input", "scale"))
        gate = self._kernel_gate(node)
        if gate is not None and name in self._every_unit:  # a Gemm's (N, F) input, gated as (N, F, 1, 1)
            view = self._gate_view(node)
            sparsify(x.contiguous().view(view), residual.view(view), rolling.view(view), scale, node.attrs["threshold"],
                     ROLLING_WEIGHT, self.spec, out=self._sparse_out[name].view(view), mask=self._sparse_mask[name],
                     scratch=self._scratch[name], gate=gate, in_mask=self._every_unit[name], skip=self._skip(name),
                     finish=False, tf32=self._tf32_inputs)
            return [self._sparse_out[name]], [self._tile_mask(self._sparse_out[name])], lambda: x.numel()
        if gate is not None:
            y, mask = sparsify(x.contiguous(), residual, rolling, scale, node.attrs["threshold"], ROLLING_WEIGHT,
                               self.spec, out=self._sparse_out[name], mask=self._sparse_mask[name],
                               scratch=self._scratch[name], gate=gate, before=before, in_mask=in_mask,
                               skip=self._skip(name), concat=concat, concat_product=concat_product, advance=advance,
                               finish=False, tf32=self._tf32_inputs)
            return [y], [mask], lambda: x.numel()
        return self._sparsify_torch(node, x, residual, rolling, scale)

    def _packed_scales(self, gated: list[str]) -> tuple[dict[str, torch.Tensor], list[ScalePack]]:
        """The kernel gates' scales, step counts and sums of squares as rows of ScalePacks (one a row count),
        so that one finish_scales launch a step ends them all: ({gate: its sums}, the packs). The state's
        scale and rolling_step buffers become views of the packs' rows."""
        by_rows: dict[int, list[str]] = {}
        for name in gated:
            by_rows.setdefault(self.state[("scale", name)].numel(), []).append(name)
        scratch, packs = {}, []
        for names in by_rows.values():
            pack = ScalePack.of([self.state[("scale", name)] for name in names],
                                [self.state[("residual", name)][0].numel() for name in names])
            for g, name in enumerate(names):
                self.state[("scale", name)], self.state[("rolling_step", name)] = pack.scales[g], pack.steps[g:g + 1]
                scratch[name] = pack.sums[g]
            packs.append(pack)
        return scratch, packs

    def _step_end(self) -> None:
        for pack in self._finishing:  # (the gates ran with finish=False)
            pack.finish(ROLLING_WEIGHT)

    def _skip(self, name: str) -> SkipState:
        return SkipState(*(self.state[(kind, name)] for kind in SKIP_KINDS))

    def _sparsify_torch(self, node, x, residual, rolling, scale):
        """The same rule in torch: element rounding of a Gemm's 2-D input, and the budget gate (the NumPy
        executor's `_gate_tiles`: it ranks every unit of the tensor)."""
        axis = node.attrs.get("batch_axis", 0)
        k = node.attrs["threshold"] * row_scale(scale, x, axis)
        carried = residual + x
        if x.ndim == 4 and node.attrs.get("gate", "element") != "element":
            emitted = torch.where(self._gate_area(node, carried, k), carried, 0.0)
        else:
            rounded = torch.where(k > 0, k * torch.floor(0.5 + carried / torch.where(k > 0, k, 1.0)), carried)
            emitted = torch.where(x != 0, rounded, 0.0)
        if self._tf32_inputs:
            emitted = to_tf32(emitted)
        residual.copy_(carried - emitted)
        rolling.add_(ROLLING_WEIGHT * (x - rolling))
        scale.copy_(torch.sqrt(torch.mean(rows_first(rolling, axis).double() ** 2, dim=1)).float())
        return [emitted], [self._tile_mask(emitted)], lambda: x.numel()

    def _gate_area(self, node, carried, k):
        """The elements of the (channel block, tile) units the gate emits."""
        spec, (n, c, h, w) = self.spec, carried.shape
        _, cb, th, tw = spec.grid(carried.shape)
        squares = torch.nn.functional.pad(carried.double() ** 2, (0, tw * spec.width - w, 0, th * spec.height - h,
                                                                  0, cb * spec.channels - c))
        sums = squares.reshape(n, cb, spec.channels, th, spec.height, tw, spec.width).sum(dim=(2, 4, 6))
        norms = torch.sqrt(sums / self._tile_counts[node.name])
        selected = norms > k
        budget = node.attrs.get("budget", 1.0)
        if node.attrs["gate"] == "budget" and budget < 1.0:  # each batch row's own budget
            per_row = norms.reshape(n, -1)
            top = torch.zeros(per_row.shape, dtype=torch.bool, device=self.device)
            top.scatter_(1, torch.topk(per_row, int(np.ceil(budget * per_row.shape[1])), dim=1).indices, True)
            selected &= top.reshape(norms.shape)
        area = selected.repeat_interleave(spec.channels, 1).repeat_interleave(spec.height, 2).repeat_interleave(spec.width, 3)
        return area[:, :c, :h, :w]


class Layer(NamedTuple):
    """conv -> [bias] -> [Add of another increment] -> unary [-> sparsifier], or conv -> [bias] as a graph
    output: what one conv_gate (or, without a sparsifier, conv_unary) kernel runs."""
    sparsifier: Node | None  # None: the unary's increment (or the conv's) is the layer's result (conv_unary)
    conv: Node
    unary: Node | None  # None: a graph output's conv, its sum of increments updated in the kernel
    add: Node | None = None
    addend: str | None = None  # the Add's other input
    bias: Node | None = None  # an Add or Sub of a constant after the conv (its increment passes as it is)

    @property
    def nodes(self) -> tuple[Node, ...]:
        """Before the sparsifier, in graph order."""
        return (self.conv,) + tuple(n for n in (self.bias, self.add, self.unary) if n is not None)

    @property
    def gate(self) -> tuple[Node, ...]:
        """The sparsifier, if there is one."""
        return (self.sparsifier,) if self.sparsifier is not None else ()

    @property
    def result(self) -> Node:
        """The node whose increment the kernel gives before any sparsifier."""
        return self.nodes[-1]

    @property
    def last(self) -> Node:
        return self.sparsifier if self.sparsifier is not None else self.result

    @property
    def kernel_node(self) -> Node:
        """Where the kernel runs: the Add if there is one (its turn comes after every input's), else the last
        node before the sparsifier."""
        return self.add if self.add is not None else self.result

    @property
    def carrier(self) -> str:
        """The value the kernel node reads of the conv's chain: at the kernel's turn, its stand-in carries the
        conv's input increment."""
        if self.add is not None:
            return next(v for v in self.add.inputs if v != self.addend)
        return self.kernel_node.inputs[0] if self.kernel_node is not self.bias else self.conv.outputs[0]


def _layers(graph: Graph, kernel_convs, unary_kernels, binary_kernels, accumulated) -> list[Layer]:
    """Each unary kernel whose input only that unary reads, produced by a kernel conv (perhaps through a bias:
    an Add or Sub of a constant the increment passes as it is) or by an Add (of two variables) of such a
    conv's increment that only the Add reads and another increment; with the sparsifier of its increment if
    there is one. And each graph output that only its sum reads, a kernel conv's increment (perhaps through
    a bias)."""
    producers, readers = graph.producers(), graph.consumers()

    def read_once(value):  # by one node, and not a graph output
        return len(readers.get(value, ())) == 1 and value not in graph.outputs

    def conv_of(value):  # (the kernel conv whose increment `value` is, the bias between or None), or None
        node = producers.get(value)
        bias = node if node is not None and offset_sign(graph, node) == 1 else None
        if bias is not None:
            value = graph.variable_inputs(bias)[0]
            if not read_once(value) or value in accumulated:
                return None
        conv = producers.get(value)
        return (conv, bias) if conv is not None and conv.name in kernel_convs else None

    layers, convs = [], set()
    for unary in graph.nodes:
        if unary.name not in unary_kernels or not read_once(unary.inputs[0]):
            continue  # (the unary's input accumulates: the kernel updates it)
        node = next((r for r in readers.get(unary.outputs[0], ()) if r.op == "Sparsify"), None)
        source, add, addend = producers.get(unary.inputs[0]), None, None
        chain = conv_of(unary.inputs[0])
        if source is not None and source.op == "Add" and source.name in binary_kernels:
            convs_in = [v for v in source.inputs if conv_of(v) is not None and read_once(v) and v not in accumulated]
            if not convs_in or source.inputs[0] == source.inputs[1]:
                continue
            add, addend = source, next(v for v in source.inputs if v != convs_in[0])
            chain = conv_of(convs_in[0])
        if chain is not None and chain[0].name not in convs:
            convs.add(chain[0].name)
            layers.append(Layer(node, chain[0], unary, add, addend, chain[1]))
    for output in graph.outputs:  # a conv (perhaps through a bias) whose increment only the output's sum takes
        chain = conv_of(output) if not readers.get(output) and output not in accumulated else None
        if chain is not None and chain[0].name not in convs:
            convs.add(chain[0].name)
            layers.append(Layer(None, chain[0], None, bias=chain[1]))
    return layers


def _dense_siblings(graph: Graph, convs) -> dict[str, list[Node]]:
    """{first conv: all in graph order} of 2-D convs (group 1) that read one value of batch 1 (their outputs'
    channel slices stay contiguous) with the same attributes and weight shapes but for their output channels."""
    groups: dict[tuple, list[Node]] = {}
    for conv in convs:
        x = conv.inputs[0]
        if conv.op == "Conv" and conv.attrs["group"] == 1 and graph.values[x].shape[0] == 1:
            key = (x, repr(sorted(conv.attrs.items())), graph.constants[conv.inputs[1]].shape[1:])
            groups.setdefault(key, []).append(conv)
    return {group[0].name: group for group in groups.values() if len(group) > 1}


def kernel_alpha(unary) -> float:
    """A unary node's one parameter as the kernels take it: Clip's max (their Clip is from 0), else its alpha."""
    return unary.attrs["max"] if unary.op == "Clip" else unary.attrs.get("alpha", 0.0)


def _paired_layers(graph: Graph, layers, updates) -> dict[str, Layer]:
    """{first conv: second layer} for pairs of layers with no sparsifier, Add nor graph output, whose convs
    (not transposed, group 1) read one value with the same attributes and weight shapes but for their output
    channels, each to the same unary op updating its accumulator alike: in graph order, each layer in one
    pair at most."""
    index = {node.name: i for i, node in enumerate(graph.nodes)}

    def key(layer):
        conv, unary = layer.conv, layer.unary
        return (conv.inputs[0], repr(sorted(conv.attrs.items())), graph.constants[conv.inputs[1]].shape[1:],
                unary.op, kernel_alpha(unary), unary.inputs[0] in updates[unary.name])

    candidates = sorted((layer for layer in layers if layer.sparsifier is None and layer.unary is not None
                         and layer.add is None and layer.conv.op == "Conv" and layer.conv.attrs["group"] == 1
                         and layer.result.outputs[0] not in graph.outputs), key=lambda l: index[l.kernel_node.name])
    pairs, taken = {}, set()
    for i, first in enumerate(candidates):
        if first.conv.name in taken:
            continue
        second = next((l for l in candidates[i + 1:] if l.conv.name not in taken and key(l) == key(first)), None)
        if second is not None:
            pairs[first.conv.name] = second
            taken |= {first.conv.name, second.conv.name}
    return pairs


class ProductSum(NamedTuple):
    """Add(Mul(a, b), Mul(c, d)), a factor perhaps an offset of a variable (1 - z): one product_sum kernel."""
    add: Node
    products: tuple[Node, Node]
    offsets: tuple[Node, ...]  # the factors that are an Add or Sub of a constant, read by their product alone
    factors: tuple[tuple[Node, str, float], ...]  # (product, factor, its increment's sign: the offset's variable's)

    @property
    def nodes(self) -> tuple[Node, ...]:
        return self.offsets + self.products + (self.add,)


def _product_sums(graph: Graph, binary_kernels) -> list[ProductSum]:
    """Each Add kernel of two Mul kernels' increments that only the Add reads, unless a factor's accumulator
    would be updated between its product and the Add (by a last reader there)."""
    producers, readers, last_use = graph.producers(), graph.consumers(), graph.last_use()
    index = {node.name: i for i, node in enumerate(graph.nodes)}

    def read_once(value):  # by one node, and not a graph output
        return len(readers.get(value, ())) == 1 and value not in graph.outputs

    def offset(value):  # the Add or Sub of a constant (1 - z) that makes the value, read by its product alone
        node = producers.get(value)
        return node if node is not None and offset_sign(graph, node) is not None and read_once(value) else None

    groups = []
    for add in graph.nodes:
        if add.op != "Add" or add.name not in binary_kernels or add.inputs[0] == add.inputs[1]:
            continue
        products = tuple(producers.get(v) for v in add.inputs)
        if not all(p is not None and p.op == "Mul" and p.name in binary_kernels and read_once(v)
                   for p, v in zip(products, add.inputs)):
            continue
        inside = {index[p.name] for p in products}  # (a last reader that is the other product: the kernel's)
        if any(index[p.name] < last_use[v] < index[add.name] and last_use[v] not in inside
               for p in products for v in p.inputs):
            continue
        offsets, factors = [], []
        for product in products:
            for v in product.inputs:
                node = offset(v)
                if node is not None and all(node is not known for known in offsets):
                    offsets.append(node)
                factors.append((product, v, float(offset_sign(graph, node)) if node is not None else 1.0))
        groups.append(ProductSum(add, products, tuple(offsets), tuple(factors)))
    return groups


def _product_unaries(graph: Graph, groups, unary_kernels, last_use, accumulated) -> dict[tuple[str, str], Node]:
    """{(a product sum's Add, factor): the unary kernel node whose output the factor is, or whose output the
    factor's offset (1 - z) reads} where only the group's nodes read that output, a product of the group
    updates its accumulator (if it has one), and only the unary reads its input: at most two a group."""
    producers, readers = graph.producers(), graph.consumers()
    found = {}
    for group in groups:
        inside, products = {n.name for n in group.nodes}, {p.name for p in group.products}
        offsets = {o.outputs[0]: graph.variable_inputs(o)[0] for o in group.offsets}
        unaries = {}
        for _, v, _ in group.factors:
            z = offsets.get(v, v)
            unary = producers.get(z)
            if (unary is None or unary.name not in unary_kernels or z in graph.outputs
                    or any(r.name not in inside for r in readers[z])
                    or z in accumulated and graph.nodes[last_use[z]].name not in products
                    or [r.name for r in readers[unary.inputs[0]]] != [unary.name]):
                continue
            if len(unaries) < 2 or unary.name in unaries:
                unaries[unary.name] = unary
                found[(group.add.name, v)] = unary
    return found


def _mul_unaries(graph: Graph, muls, unary_kernels) -> dict[tuple[str, str], Node]:
    """{(Mul, factor): the unary kernel node whose output the factor is} where only the Mul reads that output
    and only the unary reads its input: one factor a Mul at most."""
    producers, readers = graph.producers(), graph.consumers()
    found = {}
    for mul in muls:
        for v in mul.inputs:
            unary = producers.get(v)
            if (unary is not None and unary.name in unary_kernels and v not in graph.outputs
                    and [r.name for r in readers[v]] == [mul.name] and mul.inputs[0] != mul.inputs[1]
                    and [r.name for r in readers[unary.inputs[0]]] == [unary.name]):
                found[(mul.name, v)] = unary
                break
    return found


def _part_unaries(graph: Graph, concat_kernels, concat_products, unary_kernels, resized) -> dict[tuple[str, str], Node]:
    """{(Concat, part): the unary kernel node whose output the part is} where only Concat kernels read that
    output (batch 1: their channel slices stay contiguous), this one first, not through a Resize and with no
    product of its own, and only the unary reads its input."""
    producers, readers, index = graph.producers(), graph.consumers(), {n.name: i for i, n in enumerate(graph.nodes)}
    found = {}
    for name in concat_kernels:
        concat = next(n for n in graph.nodes if n.name == name)
        for v in concat.inputs:
            unary, after = producers.get(v), readers.get(v, [])
            if (unary is not None and unary.name in unary_kernels and v not in graph.outputs and v not in resized
                    and graph.values[v].shape[0] == 1 and concat.inputs.count(v) == 1
                    and all(r.name in concat_kernels for r in after)
                    and min(after, key=lambda r: index[r.name]) is concat
                    and name not in concat_products
                    and [r.name for r in readers[unary.inputs[0]]] == [unary.name]):
                found[(name, v)] = unary
    return found


def _factor_layer(graph: Graph, group: ProductSum, layers) -> Layer | None:
    """The layer (of a group-1 conv) with a unary op and no sparsifier, Add nor graph output whose result is a
    factor of the product sum that only its product reads, if any."""
    readers = graph.consumers()
    factors = {v for product, v, _ in group.factors
               if v not in graph.outputs and [r.name for r in readers.get(v, ())] == [product.name]}
    return next((layer for layer in layers if layer.sparsifier is None and layer.unary is not None and layer.add is None
                 and layer.conv.attrs["group"] == 1 and layer.result.outputs[0] in factors), None)


def _carried_states(graph: Graph, state_map, input_masks, product_sums) -> dict[str, str]:
    """{state output: state input} of each state pair with a tile mask whose output a product sum's Add
    makes after the last read of the state input's increment (that Add's kernel may overwrite it)."""
    index = {node.name: i for i, node in enumerate(graph.nodes)}
    last_use = graph.last_use()
    made_by = {group.add.outputs[0]: group.add for group in product_sums.values()}
    return {s_out: s_in for s_in, s_out in state_map.items()
            if s_in in input_masks and s_out in made_by and graph.values[s_out].shape == graph.values[s_in].shape
            and last_use.get(s_in, -1) <= index[made_by[s_out].name]}


def _read_through_resizes(graph: Graph, readers, concat_kernels, kept) -> dict[str, tuple[str, np.ndarray, np.ndarray]]:
    """{output: (node, source rows, source cols as int32)} of each nearest Resize of a 4-D tensor's rows and
    columns whose output only one of these Concat kernels reads, none of `kept` (graph outputs, accumulated)."""
    found = {}
    for node in graph.nodes:
        shape, out = graph.values[node.inputs[0]].shape, node.outputs[0]
        taking = readers.get(out, ())
        if (node.op != "Resize" or node.attrs["mode"] != "nearest" or len(shape) != 4 or out in kept
                or len(taking) != 1 or taking[0].name not in concat_kernels):
            continue
        sources = numpy_ref.nearest_sources(node.attrs, shape)
        if sources.keys() <= {2, 3}:
            found[out] = (node.name, *(sources.get(axis, np.arange(shape[axis])).astype(np.int32) for axis in (2, 3)))
    return found


def _concat_products(graph: Graph, before: dict, binary_kernels, accumulated) -> dict[str, Node]:
    """{Concat: Mul} for each Concat a sparsifier's kernel reads (`before`: {sparsifier: the node it fuses})
    whose second input is a Mul kernel's increment that only the Concat reads, unless a factor's accumulator
    would be updated between the Mul and the sparsifier (by a last reader there)."""
    producers, readers, last_use = graph.producers(), graph.consumers(), graph.last_use()
    index = {node.name: i for i, node in enumerate(graph.nodes)}
    found = {}
    for sparsifier, concat in before.items():
        mul = producers.get(concat.inputs[-1]) if concat.op == "Concat" else None
        if (mul is None or mul.op != "Mul" or mul.name not in binary_kernels or len(readers[mul.outputs[0]]) != 1
                or mul.outputs[0] in graph.outputs or mul.outputs[0] in accumulated):
            continue
        if not any(index[mul.name] < last_use[v] < index[sparsifier] for v in mul.inputs):
            found[concat.name] = mul
    return found


def _graph_ms(run, repeats: int = 20) -> float:
    """A step's part timed as the captured step runs it: captured alone into a CUDA graph (no host launch
    costs), replayed `repeats` times between CUDA events; ms a replay."""
    run()  # compiles, and makes what the capture must not allocate for the first time
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        run()
    graph.replay()
    start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
    start.record()
    for _ in range(repeats):
        graph.replay()
    end.record()
    end.synchronize()
    return start.elapsed_time(end) / repeats


@contextlib.contextmanager
def _synchronized_range(name: str, device):
    """A profiler range that ends after the device has run what it launched (`device` None: on the host)."""
    from torch.profiler import record_function

    with record_function(name):
        yield
        if device is not None:
            torch.cuda.synchronize(device)


def device_time_by_range(ranges, kernels) -> dict[str, float]:
    """The device time (us) of the kernels (start, end) whose middle falls in each host range (name, start,
    end, ...), ranges that end after the device has finished their work. By time, not by the profiler's
    launch correlation, which misses Triton's launches (driver calls): on an H100 the Triton nodes read 0 by it
    (results/bench_gpu/h100_6f5815d/profile.txt)."""
    ranges = sorted(ranges, key=lambda r: r[1])
    starts = [r[1] for r in ranges]
    times: dict[str, float] = {}
    for start, end in kernels:
        i = bisect.bisect_right(starts, (start + end) / 2) - 1
        if i >= 0 and (start + end) / 2 <= ranges[i][2]:
            times[ranges[i][0]] = times.get(ranges[i][0], 0.0) + end - start
    return times

