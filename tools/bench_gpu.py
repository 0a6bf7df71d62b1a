"""GPU benchmarks of the Triton executor against cuDNN, in one run on one card (issue [GPU executor] item 5).

    python -m evconv.tools.bench_gpu [--quick] [--out DIR] [--fixtures DIR]

(a) masked conv (conv mask + masked conv kernels, or the one-kernel form, one CUDA graph) vs the best cuDNN
    run (fp32, TF32, fp16 channels-last; cudnn.benchmark) at active-tile fractions 0-100% of random tiles, on
    the issue's shapes, and at 260x346 and 720x1280 on the changed pixels of a real 1 ms count increment
    about 5% of whose tiles are active (EVENT_SHAPES: events cluster and rarely fill a tile, so the
    pixel-precise halo reaches fewer tiles);
(b) eight 32-channel 3x3 layers on real 1 ms count increments (unfused: sparsify + masked conv each; fused:
    each conv with the next sparsifier in one conv_gate kernel, fp32 and fp16 storage) vs the same eight
    cuDNN convs (the best of fp32, TF32, fp16 channels-last), each side one CUDA graph;
(c) both FireNet fixtures end to end on a real stream: the incremental step (captured CUDA graph; median
    and p99 over a stream with a refresh every 100 steps) vs dense torch eager and CUDA graph (fp32, fp16;
    with --compile also torch.compile),
    with the error against onnxruntime and against the NumPy executor, and the skipped fraction; at t_p 0
    also with every conv masked, with cuDNN's deterministic algorithms (where the error comes from) and
    with the capture's choice as before the one-kernel conv and the pixel-list layers (measured_two_forms);
(d) the same for a batch of 8 streams (offsets of the recording) in one step vs the dense batch of 8;
(e) the layer fusion (a conv, its nonlinearity and the next sparsifier, if any, as one conv_gate kernel,
    where the capture measures it faster): each network's captured step with it and without it, vs the best dense
    run: the bundled feed-forward model on its synthetic scene, the zoo's FireFlowNet on DVS128 flip
    (--weights DIR: distilled weights), both FireNet fixtures on stripes;
(f) the layer kernels' launch shape (LaunchShape: tiles a program's strip, warps, programs per SM): the zoo
    FireFlowNet's captured step on DVS128 flip in each shape and precision of LAUNCH_SHAPES (some on pixel
    lists; the second row with the capture choosing among every form);
(g) a depthwise 3x3 masked conv (the grouped branch: no tl.dot, ONNX's weight layout) as (a), vs the best
    cuDNN depthwise conv;
(h) one fused layer kernel's anatomy at 128 x 128 and 346 x 260: its time with no input tile active, one, 6%
    and all, in each launch variant, with and without its sparsifier, beside the masked conv alone and cuDNN;
(i) the elementwise kernels (a unary increment, the sparsifier, a ConvGRU's product sum, a Concat) on 32
    channels at 128 x 128 and 260 x 346, all tiles active and none, in each launch shape (tiles a strip,
    warps), as GB/s of the tensors they read and write, beside torch's add of two tensors; and a launch's
    floor: a Triton kernel of as many programs storing one int each, against torch's zero_ of one element;
(j) the sparsifier (every tile active) against probes of its memory traffic in its launch: flat or tiled
    offsets, its mask word read first, its atomic a program (the row's sum); and that traffic in other block shapes.
Each part's kernels launch with programmatic dependent launch on a Hopper card unless --dependent-launch
off (both: each part twice, its rows marked). Every time is the median of CUDA-graph replays timed by CUDA
events (triton.testing.do_bench_cudagraph; the incremental FireNet step, itself a graph replay, by
triton.testing.do_bench)
unless it says otherwise. Writes bench_gpu.md and bench_gpu.json into --out; prints the tables.
"""
from __future__ import annotations

import argparse
import contextlib
import datetime
import json
import os
import subprocess
import tempfile
import time
from dataclasses import dataclass
from itertools import islice
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
import triton
import triton.language as tl
from triton.testing import do_bench_cudagraph

from .. import tiles
from ..executors.numpy_incremental import NumpyIncrementalExecutor
from ..executors.torch_ref import TorchDenseExecutor, cudnn_flags, to_device
from ..executors.triton_incremental import PRECISIONS, layer_pixel_lists
from ..importers import load_model
from ..incremental import IncrementalSession
from ..session import error_stats, onnxruntime_session
from ..triton_kernels.conv_gate import LaunchShape, LayerLists, conv_gate, conv_unary, launched_as
from ..triton_kernels import _common
from ..triton_kernels.elementwise import Factor, concat, product_sum_increment, tile_mask, unary_increment
from ..triton_kernels.masked_conv import (STRIP, TILES_PER_MASK_PROGRAM, ConvBuffers, conv_mask, gemm_weights,
                                          masked_conv)
from ..triton_kernels.reference import conv_mask as torch_conv_mask, reached_pixels, tile_mask as torch_tile_mask
from ..triton_kernels.sparsify import ScalePack, SkipState, sparsify, sparsify_scratch
from . import run_tool
from .streams import EventStream, centred
from .tables import markdown_table

TILE = tiles.TileSpec()
BATCH = 8  # streams of (d)
FRACTIONS = (0.0, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0)
FP32_DOT = PRECISIONS["fp32"][1]  # the executor's fp32 product, in (b)


@dataclass(frozen=True)
class ConvLayout:
    """How a variant of (a) runs the masked conv: the weights in the executor's layout (gemm_weights) or
    ONNX's, masked_conv's positions, fetch and warps, x↑ (and y↑) stored channels last, a pixel work list,
    the mask kernel and the conv as one kernel."""
    suffix: str  # of the variant's columns
    gemm: bool = True
    positions: str = "loop"
    fetch: str = "marked"
    x_last: bool = False
    y_last: bool = False
    pixels: bool = False
    warps: int = 4
    stages: int = 3
    one_kernel: bool = False
    block_tiles: int = TILES_PER_MASK_PROGRAM  # (one kernel: the output tiles a program takes)


NHWC_PIXELS = dict(positions="flat", x_last=True, y_last=True, pixels=True)
LAYOUTS = {
    "gemm": ConvLayout(""), "gemm-u": ConvLayout("_unrolled", positions="unrolled"),
    "gemm-f": ConvLayout("_flat", positions="flat"), "gemm-fw": ConvLayout("_flat_window", positions="flat",
                                                                           fetch="window"),
    "gemm-cl": ConvLayout("_flat_nhwc", positions="flat", x_last=True),  # (as cuDNN's fastest reads x)
    "gemm-clo": ConvLayout("_flat_nhwc_out", positions="flat", x_last=True, y_last=True),
    "gemm-fp": ConvLayout("_flat_pixels", positions="flat", pixels=True),  # (only the pixels the halo reaches)
    "gemm-clp": ConvLayout("_flat_nhwc_pixels", **NHWC_PIXELS),
    "gemm-clpw": ConvLayout("_flat_nhwc_pixels_window", fetch="window", **NHWC_PIXELS),
    "gemm-clp8": ConvLayout("_flat_nhwc_pixels_8warps", warps=8, **NHWC_PIXELS),
    "gemm-clpw8": ConvLayout("_flat_nhwc_pixels_window_8warps", fetch="window", warps=8, **NHWC_PIXELS),
    "gemm-clpw2": ConvLayout("_flat_nhwc_pixels_window_2stages", fetch="window", stages=2, **NHWC_PIXELS),
    "gemm-clpw4": ConvLayout("_flat_nhwc_pixels_window_4stages", fetch="window", stages=4, **NHWC_PIXELS),
    "gemm-clpw1": ConvLayout("_flat_nhwc_pixels_window_1kernel", fetch="window", one_kernel=True, **NHWC_PIXELS),
    "gemm-clpw1b16": ConvLayout("_flat_nhwc_pixels_window_1kernel_b16", fetch="window", one_kernel=True,
                                block_tiles=16, **NHWC_PIXELS),
    "gemm-clpw1b8": ConvLayout("_flat_nhwc_pixels_window_1kernel_b8", fetch="window", one_kernel=True, block_tiles=8,
                               **NHWC_PIXELS),
    "gemm-fp1": ConvLayout("_flat_pixels_1kernel", positions="flat", pixels=True, one_kernel=True),
    "onnx": ConvLayout("_onnx", gemm=False),
}
# (precision or fp16 storage, tiles per program (or their pixels' worth), layout). On an H100, 2026-12-22:
# TF32 at strips of 2 was 1.4-2.1x faster than at 4; the flat loop the fastest fp32 form at every point;
# "gemm-fw", the masked conv's default, against the forms before it. fp16w32: fp16 x↑ and float32 weights,
# each product two fp16 ones, the weights' head and tail, as the executor's fp16 runs them since the 26th
# session; fp16: the weights rounded to fp16 as before
CONV_VARIANTS = [("tf32x3", STRIP, "gemm"), ("tf32x3", STRIP, "gemm-f"), ("tf32x3", STRIP, "gemm-fw"),
                 ("tf32x3", 2, "gemm-fw"), ("ieee", STRIP, "gemm-fw"), ("tf32", 2, "gemm-fw"), ("tf32", STRIP, "gemm-fw"),
                 ("fp16", STRIP, "gemm"), ("fp16", STRIP, "gemm-fw"), ("fp16", 2, "gemm-fw"), ("fp16", STRIP, "gemm-u"),
                 ("fp16", STRIP, "onnx"), ("tf32x3", STRIP, "gemm-cl"), ("fp16", STRIP, "gemm-cl"),
                 ("fp16", STRIP, "gemm-f"), ("fp16w32", STRIP, "gemm-f"), ("fp16", STRIP, "gemm-clo"),
                 ("fp16", 2, "gemm-clp"), ("fp16", STRIP, "gemm-clp"), ("fp16", 8, "gemm-clp"), ("fp16", 16, "gemm-clp"),
                 ("fp16", 8, "gemm-clpw"), ("fp16", 16, "gemm-clpw"), ("fp16", 8, "gemm-clp8"), ("fp16", 16, "gemm-clp8"),
                 ("fp16", 16, "gemm-clpw8"), ("tf32x3", STRIP, "gemm-clp"), ("tf32", 8, "gemm-clpw"),
                 ("fp16", 8, "gemm-fp"), ("tf32x3", STRIP, "gemm-fp"), ("fp16", 8, "gemm-clpw2"),
                 ("fp16", 8, "gemm-clpw4"), ("fp16", 8, "gemm-clpw1"), ("fp16", 16, "gemm-clpw1"),
                 ("fp16", 4, "gemm-clpw1"), ("fp16", 8, "gemm-clpw1b16"), ("fp16", 8, "gemm-clpw1b8"),
                 ("fp16", 4, "gemm-clpw1b8"),
                 ("tf32x3", STRIP, "gemm-fp1"), ("tf32x3", 8, "gemm-fp1")]
SHAPES = [(2, 32, 260, 346), (32, 32, 260, 346), (64, 128, 130, 173), (256, 256, 33, 44), (32, 32, 720, 1280)]
QUICK_SHAPES, QUICK_FRACTIONS = [SHAPES[1], SHAPES[4]], (0.0, 0.05, 0.2, 1.0)  # the target points
# (a)'s rows of real activity: the changed pixels of the 1 ms count increment of a fixture recording nearest
# EVENT_FRACTION of its tiles active, centred on the shape: {(height, width): (recording, window ms, steps
# searched)} (a 320x240 sensor on 346x260; the Gen4 sample spans 54 ms, hence its shorter window)
EVENT_FRACTION = 0.05
EVENT_SHAPES = {(260, 346): ("dvxplorer_aedat4/sample_aedat4_events.npz", 50.0, 300),
                (720, 1280): ("prophesee_gen4_evt3/evt3_sample.npy", 10.0, 40)}  # (.raw needs expelliarmus)
DEPTHWISE_SHAPES = [(32, 32, 260, 346), (128, 128, 130, 173)]
DEPTHWISE_VARIANTS = [("ieee", STRIP, "onnx"), ("ieee", 1, "onnx"), ("ieee", 8, "onnx"), ("fp16", STRIP, "onnx")]



def _variant(precision: str, strip: int, layout: str) -> str:
    """A conv variant's column prefix in (a)."""
    return f"{precision}_s{strip}{LAYOUTS[layout].suffix}"


def _ms(fn, rep=200) -> float:
    return float(do_bench_cudagraph(fn, rep=rep, return_mode="median"))


def _sparse_increment(c, h, w, fraction, rng, area: torch.Tensor | None = None) -> torch.Tensor:
    """Random values at the pixels `area` marks ((1, 1, h, w); default a random `fraction` of the 4x4 tiles,
    whole), every channel, zero elsewhere."""
    if area is None:
        on = torch.from_numpy(rng.random((1, 1, -(-h // 4), -(-w // 4))) < fraction)
        area = on.repeat_interleave(4, 2).repeat_interleave(4, 3)[..., :h, :w]
    return (torch.randn(1, c, h, w) * area).float().cuda().contiguous()


def event_pixels(path: Path, window_ms: float, steps: int, h: int, w: int, fraction: float) -> tuple[torch.Tensor, int]:
    """(the changed pixels (1, 1, h, w), the step) of the recording's 1 ms count increment (windows of
    `window_ms`) whose 4x4 tiles, the frame centred on an h x w canvas, come nearest `fraction` active among
    its first `steps`."""
    stream, best, nearest = EventStream(str(path), "count", window_ms, 1.0, steps + 1), None, None
    for step, (_, increment) in islice(enumerate(stream.windows()), 1, None):
        source, destination = centred(increment.shape[2:], (h, w))
        changed = torch.zeros(1, 1, h, w, dtype=torch.bool)
        changed[(0, 0) + destination] = torch.from_numpy((increment != 0).any(1)[(0,) + source])
        off = abs(_tiles_active(changed) - fraction)
        if best is None or off < nearest:
            best, nearest = (changed, step), off
    return best


def _tiles_active(pixels: torch.Tensor) -> float:
    """The fraction of 4x4 tiles holding a marked pixel of `pixels` (N, 1, H, W)."""
    return float(F.max_pool2d(pixels.float(), (TILE.height, TILE.width), ceil_mode=True).mean())


def _activity(h: int, w: int, fractions, rng, fixtures: Path | None):
    """(a)'s rows' input activity: (pattern, active tile fraction, the pixels or None for random tiles) for
    each fraction, then, for a shape of EVENT_SHAPES with fixtures, a real increment's near EVENT_FRACTION."""
    for fraction in fractions:
        yield "random", fraction, None
    if fixtures is not None and (h, w) in EVENT_SHAPES:
        recording, window_ms, steps = EVENT_SHAPES[h, w]
        pixels, step = event_pixels(fixtures / "events" / recording, window_ms, steps, h, w, EVENT_FRACTION)
        yield f"{Path(recording).stem} step {step}", _tiles_active(pixels), pixels


def best_cudnn(x: torch.Tensor, w: torch.Tensor, padding=1, groups=1) -> tuple[float, str]:
    """The fastest of cuDNN fp32, TF32 and fp16, NCHW and channels last ("-cl"), on this conv."""
    torch.backends.cudnn.benchmark = True
    results = {}
    for name in ("fp32", "tf32", "fp32-cl", "tf32-cl", "fp16-cl"):
        torch.backends.cudnn.allow_tf32 = name.startswith("tf32")
        xx, ww = (x.half(), w.half()) if name.startswith("fp16") else (x, w)
        if name.endswith("-cl"):
            xx, ww = xx.to(memory_format=torch.channels_last), ww.to(memory_format=torch.channels_last)
        results[name] = _ms(lambda: F.conv2d(xx, ww, padding=padding, groups=groups))
    torch.backends.cudnn.allow_tf32 = False
    name = min(results, key=results.get)
    return results[name], name


def bench_masked_conv(quick: bool, depthwise: bool = False, only: str | None = None,
                      fixtures: Path | None = None) -> list[dict]:
    """(a), or (g) with `depthwise`; `only`: the variants whose names hold one of its comma-separated parts;
    with `fixtures`, (a) adds a row of real activity on the shapes of EVENT_SHAPES."""
    rng = np.random.default_rng(0)
    rows = []
    shapes = (DEPTHWISE_SHAPES[:1] if quick else DEPTHWISE_SHAPES) if depthwise else QUICK_SHAPES if quick else SHAPES
    for c, m, h, wd in shapes:
        group = c if depthwise else 1
        attrs = dict(strides=(1, 1), pads=(1, 1, 1, 1), dilations=(1, 1), group=group)
        w = (torch.randn(m, c // group, 3, 3, device="cuda") * 0.1).contiguous()
        dense_ms, dense_kind = best_cudnn(torch.randn(1, c, h, wd, device="cuda"), w, groups=group)
        for pattern, fraction, pixels in _activity(h, wd, QUICK_FRACTIONS if quick else FRACTIONS, rng, fixtures):
            x = _sparse_increment(c, h, wd, fraction, rng, pixels)
            mask = torch_tile_mask(x, TILE)
            out_shape = (1, m, h, wd)
            row = dict(shape=f"{c}->{m} {h}x{wd}", pattern=pattern, active_fraction=fraction, cudnn_ms=dense_ms,
                       cudnn=dense_kind)
            ref = F.conv2d(x, w, padding=1, groups=group)
            for precision, strip, layout in DEPTHWISE_VARIANTS if depthwise else CONV_VARIANTS:
                if only and not any(part in _variant(precision, strip, layout) for part in only.split(",")):
                    continue
                storage = torch.float16 if precision.startswith("fp16") else torch.float32
                xs, ws, how = x.to(storage), w if precision == "fp16w32" else w.to(storage), LAYOUTS[layout]
                if how.x_last:
                    xs = xs.contiguous(memory_format=torch.channels_last)
                ws = gemm_weights(ws) if how.gemm else ws
                buffers = ConvBuffers.allocate(x.shape, out_shape, TILE, strip, storage, "cuda",  # persistent
                                               pixels=how.pixels, channels_last=how.y_last)
                run = lambda: masked_conv(xs, ws, mask, out_shape, attrs, TILE,  # noqa: E731
                                          precision="ieee" if storage == torch.float16 else precision, buffers=buffers,
                                          positions=how.positions, fetch=how.fetch, stages=how.stages,
                                          warps=how.warps, one_kernel=how.one_kernel, block_tiles=how.block_tiles)
                run()
                name = _variant(precision, strip, layout)
                row[f"{name}_rel_err"] = float((buffers.out.float() - ref).norm() / ref.norm().clamp_min(1e-30))
                row[f"{name}_ms"] = _ms(run, rep=50)
                row[f"{name}_speedup"] = dense_ms / row[f"{name}_ms"]
            if not depthwise:  # the mask kernel alone: its reach and output mask, at 0% with its listing too
                lists = ConvBuffers.allocate(x.shape, out_shape, TILE, 8, device="cuda", pixels=True)
                row["mask_kernel_ms"] = _ms(lambda: conv_mask(mask, x.shape, out_shape, (3, 3), attrs, TILE,
                                                              buffers=lists), rep=50)
                if fraction == 0:  # (safe to repeat: nothing reached, nothing written, nothing listed)
                    row["mask_kernel_listing_ms"] = _ms(lambda: conv_mask(mask, x.shape, out_shape, (3, 3), attrs,
                                                                          TILE, buffers=lists, listing=True), rep=50)
            # (from the reference: with --only a row may time no variant)
            row["computed_tiles"] = float((torch_conv_mask(mask, x.shape, out_shape, (3, 3), attrs, TILE)[0] != 0)
                                          .float().mean())
            row["computed_pixels"] = float(reached_pixels(mask, x.shape, out_shape, (3, 3), attrs, TILE).float().mean())
            rows.append(row)
    return rows


def _count_increments(path: Path, steps: int) -> list[torch.Tensor]:
    stream = EventStream(str(path), "count", 50.0, 1.0, steps + 1)
    # each copied as it comes: the stream's increment is one buffer, overwritten every step
    return [torch.from_numpy(inc.copy()).cuda() for _, inc in islice(stream.windows(), 1, None)]


def stack_runs(x: torch.Tensor, weights: list[torch.Tensor]) -> dict:
    """{way: a callable returning the stack's output increment} of the eight-conv stack (no nonlinearity) on
    the increment buffer x, t_p 0: "unfused" (a sparsify kernel, then a masked conv's two kernels, each layer
    after the first; the masked convs on pixel lists, as the executor's; "unfused_one_kernel": each masked
    conv as one kernel), "fused" (each conv with the next layer's sparsifier as one conv_gate kernel, as the
    executor's fast step runs a layer; the last conv masked alone), "fused_fp16" (the same with y↑ after
    the first layer stored as float16) and "fused_lists", "fused_lists_fp16" (those with the layer kernels on
    pixel lists, LayerLists, and the last conv as one kernel); the kernels' weights float32 in the executor's layout
    (gemm_weights); the gates' scales packed and finished once a step (ScalePack), as the executor's. Every
    buffer is allocated here, once."""
    attrs = dict(strides=(1, 1), pads=(1, 1, 1, 1), dilations=(1, 1), group=1)
    n, c, h, wd = x.shape
    shape, device = (n, weights[0].shape[0], h, wd), x.device
    grid = TILE.grid(shape)
    in_mask = torch.zeros(TILE.grid(x.shape), dtype=torch.int32, device=device)  # x's, made by the kernel

    def gates(count):  # each gate's (residual, rolling, scale) and skip state; their scales packed, as the executor's
        residual_rolling = [[torch.zeros(shape, device=device) for _ in range(2)] for _ in range(count)]
        skip = [SkipState.zeros(grid, device) for _ in range(count)]
        pack = ScalePack.of([torch.zeros(n, device=device) for _ in range(count)], [shape[1] * h * wd] * count)
        return ([(*rr, pack.scales[g]) for g, rr in enumerate(residual_rolling)],
                [SkipState(s.stamps, pack.steps[g:g + 1], s.held) for g, s in enumerate(skip)], pack)

    def unfused(one_kernel):
        ws = [gemm_weights(w) for w in weights]
        state, skip, pack = gates(len(weights) - 1)
        bufs = [ConvBuffers.allocate((n, c if i == 0 else shape[1], h, wd), shape, TILE, device=device, pixels=True)
                for i in range(len(weights))]

        def run():
            y, mask = x, tile_mask(x, TILE, out=in_mask)
            for i, w in enumerate(ws):
                if i:
                    y, mask = sparsify(y, *state[i - 1], 0.0, 0.02, TILE, scratch=pack.sums[i - 1], finish=False)
                y, mask, _ = masked_conv(y, w, mask, shape, attrs, TILE, precision=FP32_DOT, buffers=bufs[i],
                                         one_kernel=one_kernel)
            pack.finish(0.02)
            return y
        return run

    def fused(storage, listed=False):
        ws = [gemm_weights(w) for w in weights]
        dot = FP32_DOT if storage == torch.float32 else "ieee"  # (the first layer's input stays fp32: x)
        state, skip, pack = gates(len(weights) - 1)
        outs = [torch.zeros(shape, dtype=storage, device=device) for _ in weights[1:]]
        masks = [torch.zeros(grid, dtype=torch.int32, device=device) for _ in weights[1:]]
        lists = [LayerLists.allocate((n, c if i == 0 else shape[1], h, wd), shape, TILE, device) if listed else None
                 for i in range(len(weights) - 1)]
        last = ConvBuffers.allocate(shape, shape, TILE, device=device, pixels=True)

        def run():
            y, mask = x, tile_mask(x, TILE, out=in_mask)
            for i, w in enumerate(ws[:-1]):
                y, mask = conv_gate(y, w, mask, shape, attrs, TILE, *state[i], 0.0, 0.02,
                                    precision=dot if i else FP32_DOT, out=outs[i], mask=masks[i], scratch=pack.sums[i],
                                    skip=skip[i], lists=lists[i], finish=False)
            pack.finish(0.02)
            return masked_conv(y, ws[-1], mask, shape, attrs, TILE, precision=dot, buffers=last,
                               one_kernel=listed)[0]
        return run

    return {"unfused": unfused(False), "unfused_one_kernel": unfused(True), "fused": fused(torch.float32),
            "fused_fp16": fused(torch.float16), "fused_lists": fused(torch.float32, True),
            "fused_lists_fp16": fused(torch.float16, True)}


def dense_stack_runs(x: torch.Tensor, weights: list[torch.Tensor]) -> dict:
    """{precision: a callable} of the same eight convs by cuDNN: fp32, TF32 (NCHW and channels last) and fp16
    channels last."""
    def run(cast, tf32):
        ws = [cast(w) for w in weights]

        def dense():
            torch.backends.cudnn.allow_tf32 = tf32
            y = cast(x)
            for w in ws:
                y = F.conv2d(y, w, padding=1)
            return y
        return dense
    laid = lambda t: t.to(memory_format=torch.channels_last)  # noqa: E731
    half = lambda t: t.half().to(memory_format=torch.channels_last)  # noqa: E731
    return {"fp32": run(lambda t: t, False), "tf32": run(lambda t: t, True), "fp32_cl": run(laid, False),
            "tf32_cl": run(laid, True), "fp16": run(half, False)}


STACK_STREAMS = ("dvs128_lifetime/stripes.npz", "dvs128_lifetime/flip.npz", "dvs128_lifetime/building.npz",
                 "ecd_slider_depth/events_chunk.npz", "dvxplorer_aedat4/sample_aedat4_events.npz",
                 "prophesee_gen4_evt3/evt3_sample.npy")  # (its .raw needs expelliarmus)


def reached_tile_fractions(x: torch.Tensor, layers: int) -> list[float]:
    """The fraction of 4x4 tiles each layer of a stack of `layers` 3x3 convs reads, from x's nonzero pixels:
    a layer's input reaches one pixel further each way than the layer before's (at t_p 0 nothing is rounded
    away, so this is the work a skipping kernel cannot avoid)."""
    reached = (x != 0).any(1, keepdim=True).float()
    fractions = []
    for _ in range(layers):
        fractions.append(_tiles_active(reached))
        reached = F.max_pool2d(reached, 3, 1, 1)
    return fractions


def bench_stack(fixtures: Path, quick: bool) -> list[dict]:
    """Eight 32-channel 3x3 convs: 2->32, then 7 x 32->32, on real count increments (the busiest DVS128 stream
    and a quiet one; without --quick every fixture recording); each way one CUDA graph against the best of the
    dense stack's precisions."""
    rows = []
    torch.backends.cudnn.benchmark = True
    for name in STACK_STREAMS[: 2 if quick else None]:
        # (a recording's last windows may hold no new event: those are not increments to time)
        increments = [inc for inc in _count_increments(fixtures / "events" / name, 20) if inc.any()]
        _, c, h, wd = increments[0].shape
        weights = [(torch.randn(32, c if i == 0 else 32, 3, 3, device="cuda") * 0.2).contiguous() for i in range(8)]
        x_static = increments[-1].clone()
        ways, dense = stack_runs(x_static, weights), dense_stack_runs(x_static, weights)
        row = dict(stream=name, shape=f"{c}x{h}x{wd}")
        for precision, run in dense.items():
            row[f"cudnn_{precision}_ms"] = _ms(run)
        torch.backends.cudnn.allow_tf32 = False
        best = min(row[f"cudnn_{p}_ms"] for p in dense)
        times, fractions = {way: [] for way in ways}, []
        for inc in increments[-5:]:
            x_static.copy_(inc)
            fractions.append(float((torch_tile_mask(x_static, TILE) != 0).float().mean()))
            for way, run in ways.items():
                times[way].append(_ms(run))
        row["input_active_tiles"] = float(np.mean(fractions))
        row["layer_reached_tiles"] = float(np.mean([np.mean(reached_tile_fractions(inc, len(weights)))
                                                    for inc in increments[-5:]]))
        want = dense["fp32"]()
        for way, run in ways.items():
            row[f"{way}_ms"] = float(np.median(times[way]))
            row[f"{way}_speedup"] = best / row[f"{way}_ms"]
            row[f"{way}_rel_err"] = float((run().float() - want).norm() / want.norm().clamp_min(1e-30))
        # (the earlier runs' columns: the unfused stack against cuDNN fp32)
        row.update(incremental_ms=row["unfused_ms"], speedup=row["cudnn_fp32_ms"] / row["unfused_ms"],
                   rel_err=row["unfused_rel_err"])
        rows.append(row)
    return rows


def _dense_graph(executor, graph, feeds):
    static = {k: v.clone() for k, v in feeds.items()}
    for _ in range(2):
        executor.run_tensors(graph, static)
    g = torch.cuda.CUDAGraph()
    with torch.cuda.graph(g):
        out = executor.run_tensors(graph, static)
    return g, out


def _measure(session: IncrementalSession, frames: list[np.ndarray], spec: list[dict] | None = None) -> dict:
    """Error against onnxruntime (and, given `spec`, the NumPy executor's outputs of the same frames: every
    output, states too) and skipped work over the frames; then the same frames timed through the session
    (refreshes included) and the captured step replayed on the last increments."""
    reference = onnxruntime_session(session.model)
    state = {s: np.zeros(session.graph.values[s].shape, np.float32) for s in session.state_map}
    errors, skipped, from_spec = [], [], []
    primary = [o for o in session.graph.outputs if o not in session.state_map.values()]
    name = session.inputs[0]
    for i, x in enumerate(frames):
        ours = session.step({name: x})
        theirs = dict(zip(session.graph.outputs, reference.run(session.graph.outputs, {name: x, **state})))
        state = {s_in: theirs[s_out] for s_in, s_out in session.state_map.items()}
        errors.append(max(error_stats(ours[o], theirs[o])["rel_l2"] for o in primary))
        if spec is not None:
            from_spec.append(max(error_stats(ours[o], spec[i][o])["rel_l2"] for o in spec[i]))
        if not session.history[-1].refreshed:
            skipped.append(session.history[-1].skipped_fraction)
    session.executor.collect_stats = False
    step_ms = _session_step_ms(session, frames)
    # a refresh every 10 steps, overlapped (the GPU session's default) and in turn: the p99 is a refresh's
    kept = session.refresh_every, session.overlap_refresh
    session.refresh_every, refreshing = 10, {}
    for overlap in (True, False):
        session.overlap_refresh = overlap
        ms = _session_step_ms(session, frames)[2:]
        refreshing["overlapped" if overlap else "in_turn"] = (np.median(ms), np.percentile(ms, 99))
    session.refresh_every, session.overlap_refresh = kept
    increments = [torch.from_numpy(b - a).cuda() for a, b in zip(frames[-6:], frames[-5:])]
    captured_ms = captured_step_ms(session, increments)
    kernel_ms = sum(session.executor.layer_device_ms({name: increments[-1]}).values())
    return dict(steps=len(frames), kernels_per_step=_kernels(lambda: NumpyIncrementalExecutor.step(
                    session.executor, {name: increments[-1]})), kernel_ms_per_step=kernel_ms,
                worst_rel_l2=float(max(errors)), mean_rel_l2=float(np.mean(errors)),
                **({"worst_rel_l2_vs_numpy": float(max(from_spec))} if from_spec else {}),
                skipped_fraction=float(np.mean(skipped)), captured_step_ms=captured_ms,
                dense_convs=len(session.executor.dense_convs),
                fused_layers=len(session.executor.fused_layers),
                one_kernel_convs=len(session.executor.one_kernel_convs),
                listed_layers=len(session.executor.listed_layers),
                **{f"choice_step_{way}_ms": ms for way, ms in session.executor.choice_step_ms.items()},
                cudnn_benchmarked=session.executor.cudnn_benchmarked,
                session_step_median_ms=float(np.median(step_ms[2:])),  # step 1 captures the graph
                session_step_p99_ms=float(np.percentile(step_ms[2:], 99)),
                **{f"refresh10_{way}_{what}_ms": float(v) for way, pair in refreshing.items()
                   for what, v in zip(("median", "p99"), pair)})


def _session_step_ms(session: IncrementalSession, frames: list[np.ndarray]) -> list[float]:
    """Each frame's session.step from a reset, from an idle device (as between the steps of a 1 ms stream)
    until its outputs are ready, in ms: refreshes and host work included, not an overlapped refresh's dense
    pass on its own stream."""
    session.reset()
    name, step_ms = session.inputs[0], []
    for x in frames:
        torch.cuda.synchronize()
        start = time.perf_counter()
        session.step({name: x})
        torch.cuda.current_stream().synchronize()
        step_ms.append(1e3 * (time.perf_counter() - start))
    return step_ms


def captured_step_ms(session: IncrementalSession, increments: list[torch.Tensor]) -> float:
    """The session's captured step (no per-layer stats) replayed on each of `increments` (device tensors of
    its first input), the median over them; the state advances with each replay. The step replays its own
    graph, which cannot be captured into another: timed by CUDA events (do_bench)."""
    session.executor.collect_stats = False
    name = session.inputs[0]
    return float(np.median([triton.testing.do_bench(lambda: session.executor.step({name: inc}), rep=100,
                                                    return_mode="median") for inc in increments]))


def dense_baselines(session: IncrementalSession, frame: np.ndarray, compiled: bool = False) -> dict:
    """Dense torch runs of the session's graph on one frame: eager fp32, CUDA graph fp32, fp16 and both channels
    last (cuDNN's NHWC convs: NCHW half convs transpose their tensors around NHWC kernels; fp32 with TF32 off,
    as the refresh runs), and with `compiled` torch.compile fp16 channels last (inductor's fusions, in a CUDA
    graph); a run that cannot be captured is None."""
    graph = session.graph
    feeds = {session.inputs[0]: to_device(frame, "cuda")}
    feeds.update({s: torch.zeros(graph.values[s].shape, device="cuda") for s in session.state_map})
    dense = TorchDenseExecutor("cuda")  # (its convs benchmark cuDNN's algorithms: cudnn_flags)
    result = dict(dense_kernels=_kernels(lambda: dense.run_tensors(graph, feeds)),
                  dense_eager_fp32_ms=_ms(lambda: dense.run_tensors(graph, feeds)))
    laid = lambda v: _channels_last(v.half())  # noqa: E731
    for name, executor, cast in [
            ("fp32", dense, lambda v: v), ("fp16", TorchDenseExecutor("cuda", half=True), lambda v: v.half()),
            ("fp16_channels_last", TorchDenseExecutor("cuda", half=True, channels_last=True), laid),
            ("fp32_channels_last", TorchDenseExecutor("cuda", channels_last=True), _channels_last)]:
        result[f"dense_graph_{name}_ms"] = _graph_ms(executor, graph, {k: cast(v) for k, v in feeds.items()})
    if compiled:
        result["dense_compiled_fp16_ms"] = _compiled_ms(TorchDenseExecutor("cuda", half=True, channels_last=True),
                                                        graph, {k: laid(v) for k, v in feeds.items()})
    return result


def best_dense(dense: dict) -> tuple[str, float]:
    """The fastest of dense_baselines' runs: (its key, its ms)."""
    runs = {k: v for k, v in dense.items() if k.endswith("_ms") and v is not None}
    best = min(runs, key=runs.get)
    return best, runs[best]


def _graph_ms(executor: TorchDenseExecutor, graph, feeds) -> float | None:
    """The dense graph captured as one CUDA graph and replayed; None, with the reason printed, where torch cannot
    capture it (an op that waits for the host)."""
    try:
        return _replay_ms(_dense_graph(executor, graph, feeds)[0])
    except RuntimeError as exc:  # torch's CUDA errors derive from it
        print(f"dense CUDA graph capture failed: {str(exc)[:200]}", flush=True)
        return None


def _channels_last(t: torch.Tensor) -> torch.Tensor:
    return t.contiguous(memory_format=torch.channels_last) if t.dim() == 4 else t


def traced_dense(executor: TorchDenseExecutor, graph, feeds: dict[str, torch.Tensor]) -> torch.fx.GraphModule:
    """The dense graph's ops as one torch.fx graph of aten ops (make_fx: the executor's Python walk over the
    IR traced once), taking and returning flat lists in the order of `feeds` and graph.outputs. Compiled
    straight from run_tensors, dynamo traced that walk itself and the first card run took 1.7-4.1 ms a call,
    slower than eager (h100_9340938)."""
    from torch.fx.experimental.proxy_tensor import make_fx

    names = list(feeds)
    executor.constants(graph)  # (on the device and laid out before the trace: else every call converts them)
    with torch.no_grad():
        return make_fx(lambda *values: [executor.run_tensors(graph, dict(zip(names, values)))[o]
                                        for o in graph.outputs])(*feeds.values())


def _compiled_ms(executor: TorchDenseExecutor, graph, feeds) -> float | None:
    """torch.compile of the traced dense graph (inductor's fused kernels), captured in one CUDA graph and
    replayed as the other dense runs are, its outputs checked against the executor's; None, with the reason
    printed, where inductor or the capture fails on it. (With "reduce-overhead", inductor's own CUDA graphs,
    a trace that still converted its constants each call took 1.22 ms where the fp16 channels-last graph
    took 0.255: results/bench_gpu/h200_dc0825f.)"""
    try:
        run = torch.compile(traced_dense(executor, graph, feeds), dynamic=False)
        values = [v.clone() for v in feeds.values()]
        captured = torch.cuda.CUDAGraph()
        with cudnn_flags(False):  # (inductor calls cuDNN outside the executor: benchmarked as the executor's)
            for _ in range(3):
                run(*values)
            with torch.cuda.graph(captured):
                got = run(*values)
        captured.replay()
        want = executor.run_tensors(graph, feeds)
        for name, value in zip(graph.outputs, got):
            torch.testing.assert_close(value.float(), want[name].float(), rtol=2e-2, atol=2e-2)
        return _replay_ms(captured)
    except Exception as exc:  # inductor raises its own types
        print(f"torch.compile failed: {type(exc).__name__}: {str(exc)[:200]}", flush=True)
        return None


def _replay_ms(graph: torch.cuda.CUDAGraph) -> float:
    """A captured graph's replay, timed by CUDA events (a replay cannot be captured into another graph)."""
    return float(triton.testing.do_bench(graph.replay, rep=200, return_mode="median"))


# (c), (d): (conv precision, t_p): exact, the default t_p, TF32 (what cuDNN's fp32 baseline uses), fp16
RUNS = [("fp32", 0.0, "measured"), ("fp32", 0.1, "measured"), ("tf32", 0.0, "measured"), ("fp16", 0.0, "measured")]
# (batch 1 only) where the error against the NumPy executor comes from: every conv masked (no cuDNN), or the
# dense convs by cuDNN's deterministic algorithms (cudnn.benchmark picks the fastest, Winograd or FFT among them),
# in fp32 and TF32
DRIFT_RUNS = [("fp32", 0.0, "masked"), ("fp32", 0.0, "deterministic"), ("fp32", 0.0, "measured_two_forms"),
              ("tf32", 0.0, "deterministic")]
# ("measured_two_forms": the measured choice without the one-kernel masked conv and the pixel-list layers, as
# before the 30th session: what they change)


@contextlib.contextmanager
def _convs_as(session: IncrementalSession, convs: str):
    """The session's dense-conv choice as `convs` names it inside the block (see RUNS)."""
    kept = torch.backends.cudnn.benchmark, torch.backends.cudnn.deterministic
    if convs == "masked":
        session.executor.dense_from = None
    elif convs == "measured_two_forms":
        session.executor.measure_forms = False
    elif convs == "deterministic":
        torch.backends.cudnn.benchmark, torch.backends.cudnn.deterministic = False, True
    try:
        yield
    finally:
        torch.backends.cudnn.benchmark, torch.backends.cudnn.deterministic = kept
FIRENETS = [("firenet/firenet_1000_dynamicHW.onnx", "voxel:5"), ("event_flow_firenet/firenet_flow_cnt2_128x128.onnx", "count")]


def bench_firenet(fixtures: Path, quick: bool, steps: int = 300, batch: int = 1, compiled: bool = False,
                  only: str | None = None) -> list[dict]:
    """(c) with batch 1; (d) with a batch of `batch` offsets (one window apart) of the stream; `compiled`
    adds torch.compile to the dense baselines; `only` (e.g. "event_flow/fp32/0/measured"): the models and
    runs whose names contain its parts."""
    rows = []
    steps = 60 if quick else steps
    # the incremental step's dense convs choose their cuDNN algorithms as the dense baselines do (these set
    # it too, after the first model's sessions had captured their steps with cuDNN's heuristics, until 3141670)
    torch.backends.cudnn.benchmark = True
    model_part, *run_parts = (only or "").split("/")
    for model_name, encoding in [m for m in FIRENETS if model_part in m[0]]:
        stream = EventStream(str(fixtures / "events/dvs128_lifetime/stripes.npz"), encoding, 50.0, 1.0, steps, batch)
        model = stream.model_for(load_model(fixtures / "models" / model_name))
        frames = [x.copy() for x in stream.frames()]
        specs = {}  # the NumPy executor's outputs at each threshold (batch 1: the "equals" check)
        runs = [r for r in (RUNS + DRIFT_RUNS if batch == 1 else RUNS)
                if all(not part or (part in (str(v), f"{v:g}") if isinstance(v, float) else part in v)
                       for part, v in zip(run_parts, r))]
        if not runs:
            continue
        for precision, threshold, convs in runs:
            if batch == 1 and threshold not in specs:
                spec = IncrementalSession(model, stream.shapes_for(model), threshold=threshold, refresh_every=100)
                specs[threshold] = [{k: np.array(v) for k, v in spec.step({spec.inputs[0]: x}).items()}
                                    for x in frames]
            session = IncrementalSession(model, stream.shapes_for(model), threshold=threshold, refresh_every=100,
                                         device="cuda", refresh_with="torch", precision=precision)
            with _convs_as(session, convs):
                rows.append(dict(model=model_name, encoding=encoding, batch=batch, precision=precision,
                                 threshold=threshold, convs=convs, **_measure(session, frames, specs.get(threshold))))
        dense = dense_baselines(session, frames[-1], compiled)
        for row in rows[-len(runs):]:
            row.update(dense)
            best = best_dense(dense)[1]
            row["speedup_vs_best_dense"] = best / row["captured_step_ms"]
            row["captured_ms_per_stream"] = row["captured_step_ms"] / batch
    return rows


def _fusion_networks(fixtures: Path, steps: int, weights: str | None):
    """(label, model, stream) of (e)."""
    from .default_model import build_feedforward_model
    from .zoo import export, weights_in

    synthetic = EventStream("synthetic", "voxel_aligned:5", 50.0, 1.0, steps)
    yield "bundled feed-forward", synthetic.model_for(load_model(build_feedforward_model(), name="ff")), synthetic
    flip = EventStream(str(fixtures / "events/dvs128_lifetime/flip.npz"), "count", 50.0, 1.0, steps)
    path = export("fireflownet", Path(tempfile.mkdtemp()) / "fireflownet.onnx", flip.height, flip.width,
                  weights=weights_in(weights, "fireflownet"))
    label = "zoo FireFlowNet" + (" (distilled)" if weights_in(weights, "fireflownet") else " (random)")
    yield label, flip.model_for(load_model(path)), flip
    for model_name, encoding in FIRENETS:
        stripes = EventStream(str(fixtures / "events/dvs128_lifetime/stripes.npz"), encoding, 50.0, 1.0, steps)
        yield model_name.split("/")[0], stripes.model_for(load_model(fixtures / "models" / model_name)), stripes


def bench_fusion(fixtures: Path, quick: bool, weights: str | None = None) -> list[dict]:
    """(e): per network and t_p (quick: 0.1 only), the captured step with the layers fused that the capture
    measured faster, and with none fused (fuse_layers off; the nonlinearity-in-sparsifier fusion stays), vs
    the best dense."""
    rows = []
    torch.backends.cudnn.benchmark = True
    for label, model, stream in _fusion_networks(fixtures, 40 if quick else 120, weights):
        frames = [x.copy() for x in stream.frames()]
        for threshold in (0.1,) if quick else (0.0, 0.1):
            row = dict(network=label, threshold=threshold)
            for way in ("fused", "unfused"):
                session = IncrementalSession(model, stream.shapes_for(model), threshold=threshold, refresh_every=100,
                                             device="cuda", refresh_with="torch")
                session.executor.fuse_layers = way == "fused"
                measured = _measure(session, frames)
                row.update({f"{way}_{k}": measured[k] for k in ("captured_step_ms", "kernels_per_step", "worst_rel_l2")})
                row.update(skipped_fraction=measured["skipped_fraction"], layers=len(session.executor.layers),
                           **({"fused_layers": measured["fused_layers"]} if way == "fused" else {}))
            dense = dense_baselines(session, frames[-1])
            row["best_dense_ms"] = best_dense(dense)[1]
            row["fusion_speedup"] = row["unfused_captured_step_ms"] / row["fused_captured_step_ms"]
            row["speedup_vs_best_dense"] = row["best_dense_ms"] / row["fused_captured_step_ms"]
            rows.append(row)
            print(row, flush=True)
    return rows


BEFORE = LaunchShape(positions="loop", fetch="marked")  # (the layer kernels' form until 2026-12-22)
# (f): the layer kernels timed, the first as the default before the 30th session, the second as now
# (launch shape, precision, the layer kernels on pixel lists: LAYER_PIXEL_LISTS; None: the measured choice
# times each layer on strips and lists, each masked conv in two kernels and one, and keeps the fastest;
# otherwise it times the masked convs in two kernels only)
LAUNCH_SHAPES = [(LaunchShape(), "fp32", False), (LaunchShape(), "fp32", None)] + [
    (shape, precision, False) for shape, precision in [
    (LaunchShape(prefetch=True), "fp32"), (LaunchShape(prefetch=True), "fp16"), (LaunchShape(strip=2), "fp32"),
    (LaunchShape(num_warps=2), "fp32"), (LaunchShape(num_warps=8), "fp32"),
    (LaunchShape(programs_per_sm=8), "fp32"), (LaunchShape(num_warps=2, programs_per_sm=6), "fp32"),
    (LaunchShape(num_warps=2, programs_per_sm=8), "fp32"), (LaunchShape(programs_per_sm=8, at_once=4), "fp32"),
    (LaunchShape(near_from=0), "fp32"),
    (LaunchShape(stages=2), "fp32"),
    (LaunchShape(stages=4), "fp32"),
    (LaunchShape(stages=6), "fp32"), (LaunchShape(positions="unrolled"), "fp32"),
    (LaunchShape(fetch="marked"), "fp32"), (BEFORE, "fp32"), (LaunchShape(), "tf32"), (LaunchShape(), "fp16"),
    (LaunchShape(stages=4), "fp16")]] + [
    (LaunchShape(), "fp32", True), (LaunchShape(strip=4), "fp32", True), (LaunchShape(block_tiles=16), "fp32", True),
    (LaunchShape(block_tiles=4, chunk=64), "fp32", True), (LaunchShape(), "fp16", True)]


def bench_launch_shapes(fixtures: Path, quick: bool, weights: str | None = None) -> list[dict]:
    """(f): the zoo FireFlowNet's captured step on DVS128 flip (t_p 0.1, layers fused) with its layer kernels
    launched in each shape and precision of LAUNCH_SHAPES, vs the best dense; one that fails to compile or
    run is a row with its error."""
    torch.backends.cudnn.benchmark = True
    label, model, stream = next(islice(_fusion_networks(fixtures, 20 if quick else 60, weights), 1, 2))
    frames = [x.copy() for x in stream.frames()]
    rows = []
    for shape, precision, lists in LAUNCH_SHAPES:
        row = dict(network=label, strip=shape.strip_on(torch.device("cuda")), num_warps=shape.num_warps,
                   programs_per_sm=shape.programs_per_sm, at_once=shape.at_once, positions=shape.positions,
                   fetch=shape.fetch, stages=shape.stages, prefetch=shape.prefetch, precision=precision,
                   pixel_lists="chosen" if lists is None else lists,
                   block_tiles=shape.block_tiles,
                   chunk=shape.chunk, near_from=shape.near_from)
        try:
            with launched_as(shape), layer_pixel_lists(lists):
                session = IncrementalSession(model, stream.shapes_for(model), threshold=0.1, refresh_every=100,
                                             device="cuda", refresh_with="torch", precision=precision)
                session.executor.measure_forms = lists is None
                measured = _measure(session, frames)
            row.update({k: measured[k] for k in ("captured_step_ms", "kernel_ms_per_step", "kernels_per_step",
                                                 "fused_layers", "listed_layers", "one_kernel_convs", "dense_convs",
                                                 "skipped_fraction", "worst_rel_l2")})
        except Exception as exc:  # Triton's compile errors and CUDA's have their own types
            row["error"] = f"{type(exc).__name__}: {str(exc)[:160]}"
        rows.append(row)
        print(row, flush=True)
    timed = [row for row in rows if "captured_step_ms" in row]
    if timed:
        best = best_dense(dense_baselines(session, frames[-1]))[1]
        for row in timed:
            row.update(best_dense_ms=best, speedup_vs_best_dense=best / row["captured_step_ms"])
    return rows


# (h): (label, launch shape, precision, with the sparsifier) of one 32 -> 32 3x3 layer kernel
# (label, launch shape, precision, with the sparsifier, on pixel lists)
ANATOMY_VARIANTS = [("default", LaunchShape(), "fp32", True, False), ("before", BEFORE, "fp32", True, False),
                    ("marked", LaunchShape(fetch="marked"), "fp32", True, False),
                    ("2 stages", LaunchShape(stages=2), "fp32", True, False),
                    ("4 stages", LaunchShape(stages=4), "fp32", True, False),
                    ("2 warps", LaunchShape(num_warps=2), "fp32", True, False),
                    ("prefetch", LaunchShape(prefetch=True), "fp32", True, False),
                    ("prefetch, 2 warps", LaunchShape(prefetch=True, num_warps=2), "fp32", True, False),
                    # (more programs than strips: a program meets two busy strips in turn less often)
                    ("2 warps, 6 programs an SM", LaunchShape(num_warps=2, programs_per_sm=6), "fp32", True, False),
                    ("2 warps, 8 programs an SM", LaunchShape(num_warps=2, programs_per_sm=8), "fp32", True, False),
                    ("8 programs an SM, 4 at once", LaunchShape(programs_per_sm=8, at_once=4), "fp32", True, False),
                    ("1 stage", LaunchShape(stages=1), "fp32", True, False),
                    ("unrolled", LaunchShape(positions="unrolled"), "fp32", True, False),
                    ("K steps of 16", LaunchShape(k_step=16), "fp32", True, False),
                    # (the coarse reach: by default from 4 strips a program, so on a 132-SM card at 260x346, not
                    # at 128x128)
                    ("coarse reach always", LaunchShape(near_from=0), "fp32", True, False),
                    ("no coarse reach", LaunchShape(near_from=1 << 30), "fp32", True, False),
                    ("tf32 (one pass)", LaunchShape(), "tf32", True, False),
                    ("fp16", LaunchShape(), "fp16", True, False),
                    ("fp16 marked", LaunchShape(fetch="marked"), "fp16", True, False),
                    ("fp16, fp16 weights", LaunchShape(), "fp16", True, False),
                    ("no sparsifier", LaunchShape(), "fp32", False, False),
                    ("pixel lists", LaunchShape(), "fp32", True, True),
                    ("pixel lists, strips of 4", LaunchShape(strip=4), "fp32", True, True),
                    ("pixel lists, blocks of 16", LaunchShape(block_tiles=16), "fp32", True, True),
                    ("pixel lists, blocks of 4, chunks of 64", LaunchShape(block_tiles=4, chunk=64), "fp32", True,
                     True),
                    ("pixel lists, 8 warps", LaunchShape(num_warps=8), "fp32", True, True),
                    ("pixel lists fp16", LaunchShape(), "fp16", True, True),
                    ("pixel lists, no sparsifier", LaunchShape(), "fp32", False, True)]
ANATOMY_ACTIVITY = {"none": 0.0, "one tile": None, "6%": 0.06, "all": 1.0}  # (None: the middle tile)
ANATOMY_SIZES = [(128, 128), (260, 346)]  # DVS128's and DAVIS346's


def bench_layer_anatomy() -> list[dict]:
    """(h): what one fused layer kernel costs (a 32 -> 32 3x3 conv, its ReLU increment and the next element
    sparsifier, skipping idle strips, as the executor's fast step launches it; the zoo FireFlowNet's layer)
    at each of ANATOMY_SIZES with no input tile active, one, 6% (the zoo's on flip) and
    all, in each variant of ANATOMY_VARIANTS (rel_diff: its first call's y↑ against the first variant's, the
    worst activity); the masked conv alone (its two kernels) and cuDNN's conv beside them."""
    return [row for h, wd in ANATOMY_SIZES for row in _layer_anatomy(h, wd)]


def _layer_anatomy(h: int, wd: int) -> list[dict]:
    rng = np.random.default_rng(0)
    shape, attrs = (1, 32, h, wd), dict(strides=(1, 1), pads=(1, 1, 1, 1), dilations=(1, 1), group=1)
    w = torch.randn(32, 32, 3, 3, device="cuda") * 0.1
    inputs = {}
    for label, fraction in ANATOMY_ACTIVITY.items():
        x = _sparse_increment(32, h, wd, fraction or 0.0, rng)
        if fraction is None:
            x[..., h // 8 * 4:h // 8 * 4 + 4, wd // 8 * 4:wd // 8 * 4 + 4] = torch.randn(32, 4, 4, device="cuda")
        inputs[label] = x
    rows, firsts, size = [], {}, f"{h}x{wd}"
    for label, launch, precision, gated, listed in ANATOMY_VARIANTS:
        diffs = []
        storage, dot = PRECISIONS[precision]
        row = dict(size=size, variant=label, precision=precision, fetch=launch.fetch, positions=launch.positions,
                   stages=launch.stages, num_warps=launch.num_warps, programs_per_sm=launch.programs_per_sm,
                   at_once=launch.at_once, prefetch=launch.prefetch, k_step=launch.k_step,
                   near_from=launch.near_from, sparsifier=gated,
                   pixel_lists=listed)
        for activity, x in inputs.items():
            # the weights float32 as the executor keeps them, or rounded to fp16 (before the 26th session)
            ws = gemm_weights(w.half() if label.endswith("fp16 weights") else w)
            xs, mask = x.to(storage), torch_tile_mask(x, TILE)
            acc, residual, rolling = (torch.zeros(shape, device="cuda") for _ in range(3))
            out, out_mask = torch.zeros(shape, dtype=storage, device="cuda"), torch.zeros_like(mask)
            scale, scratch = torch.ones(1, device="cuda"), sparsify_scratch("cuda", 1)
            skip = SkipState.zeros(TILE.grid(shape), "cuda")
            lists = LayerLists.allocate(shape, shape, TILE, "cuda") if listed else None
            with launched_as(launch):
                if gated:
                    run = lambda: conv_gate(xs, ws, mask, shape, attrs, TILE, residual, rolling, scale, 0.1,  # noqa: E731
                                            0.02, ("Relu", acc, 0.0, True), precision=dot, out=out, mask=out_mask,
                                            scratch=scratch, skip=skip, lists=lists, finish=False)
                else:
                    run = lambda: conv_unary(xs, ws, mask, shape, attrs, TILE, ("Relu", acc, 0.0, True),  # noqa: E731
                                             precision=dot, out=out, mask=out_mask, lists=lists)
                run()
                if gated:  # y↑ of the first call, against the first variant's
                    first = firsts.setdefault(activity, out.float().clone())
                    diffs.append(float((out.float() - first).norm() / first.norm().clamp_min(1e-30)))
                row[f"{activity}_ms"] = _ms(run, rep=50)
        if diffs:
            row["rel_diff"] = max(diffs)
        rows.append(row)
        print(row, flush=True)
    for one_kernel in (False, True):
        row = dict(size=size, variant=f"masked conv ({'1 kernel' if one_kernel else '2 kernels'}, pixel lists)",
                   precision="fp32", fetch="marked", positions="flat", stages=3)
        for activity, x in inputs.items():
            buffers = ConvBuffers.allocate(shape, shape, TILE, device="cuda", pixels=True)
            mask, ws = torch_tile_mask(x, TILE), gemm_weights(w)
            row[f"{activity}_ms"] = _ms(lambda: masked_conv(x, ws, mask, shape, attrs, TILE, precision=FP32_DOT,
                                                            buffers=buffers, one_kernel=one_kernel), rep=50)
        rows.append(row)
    dense_ms, dense_kind = best_cudnn(inputs["all"], w)
    rows.append(dict(size=size, variant=f"cuDNN conv ({dense_kind})",
                     **{f"{a}_ms": dense_ms for a in ANATOMY_ACTIVITY}))
    return rows


# (tiles a strip, warps) of the elementwise kernels; None: elementwise_launch's choice
ELEMENTWISE_LAUNCHES = [None, (1, 4), (2, 4), (4, 2), (4, 4), (8, 4), (8, 8), (16, 8)]


def bench_elementwise() -> list[dict]:
    """(i): each elementwise kernel as the executor launches it, fp32, with every tile active and none, in each
    launch shape of ELEMENTWISE_LAUNCHES; gbps: the bytes of the tensors it reads and writes whole (masks
    aside) by the all-active time; torch's add (three tensors) beside them as what this card's elementwise
    kernels reach at the size."""
    rows = []
    for h, wd in ANATOMY_SIZES:
        shape = (1, 32, h, wd)
        nbytes = 4 * 32 * h * wd
        for activity in ("all", "none"):
            kernels = _elementwise_kernels(shape, activity == "all")
            for name, (run, tensors) in kernels.items():
                for launch in ELEMENTWISE_LAUNCHES:
                    with _elementwise_launched_as(launch):
                        ms = _ms(run, rep=50)
                    strip, warps = launch or _common.elementwise_launch(TILE)
                    rows.append(dict(size=f"{h}x{wd}", kernel=name, activity=activity, strip=strip, num_warps=warps,
                                     default=launch is None, ms=ms, gbps=tensors * nbytes / ms / 1e6))
                    print(rows[-1], flush=True)
        a, b, c = (torch.randn(shape, device="cuda") for _ in range(3))
        ms = _ms(lambda: torch.add(a, b, out=c), rep=50)
        rows.append(dict(size=f"{h}x{wd}", kernel="torch add", activity="all", ms=ms, gbps=3 * nbytes / ms / 1e6))
    # a launch's floor in a graph: a Triton kernel whose programs store one int each (as many as the elementwise
    # kernels' at 128 x 128), against one torch kernel that does as little
    _, cb, th, tw = TILE.grid((1, 32, 128, 128))
    programs = cb * th * triton.cdiv(tw, _common.ELEMENTWISE_STRIP)
    ids = torch.zeros(programs, dtype=torch.int32, device="cuda")
    rows.append(dict(size=f"{programs} programs", kernel="Triton floor", activity="none",
                     ms=_ms(lambda: _program_ids[(programs,)](ids), rep=50)))
    rows.append(dict(size="1 element", kernel="torch floor (zero_)", activity="none", ms=_ms(lambda: ids[:1].zero_(), rep=50)))
    return rows


SPARSIFY_PROBES = ("flat", "tiles", "tiles+mask", "tiles+sum", "tiles+mask+sum")
ANATOMY_SHAPES = [(1, 32, 128, 128), (1, 64, 128, 128), (1, 32, 260, 352), (1, 32, 260, 346)]


def bench_sparsify_anatomy() -> list[dict]:
    """(j): where the sparsifier's time goes, every tile active: probes that move the sparsifier's six tensor
    passes (x↑, residual and rolling read; y↑, residual, rolling written) in its launch (one program per
    strip of tiles), the offsets flat or in tiles (tile_offsets' blocks), with its mask word read first (the
    data loads wait on it) and its atomic a program (the row's sum of squares), against the sparsifier itself
    (its kernel, as the executor launches it: the scales finished once a step for all gates) and torch's add;
    and the six passes alone in the blocks of PROBE_BLOCKS ("32x4x16/4": the 4-D tile blocks the kernels had
    until the 35th session); gbps: the six passes' bytes by the time."""
    rows = []
    for shape in ANATOMY_SHAPES:
        x, residual, rolling = (torch.randn(shape, device="cuda") for _ in range(3))
        out, mask = torch.zeros(shape, device="cuda"), torch.ones(TILE.grid(shape), dtype=torch.int32, device="cuda")
        nbytes, scratch = 6 * 4 * x.numel(), sparsify_scratch("cuda")
        size = "x".join(map(str, shape[1:]))
        for probe in SPARSIFY_PROBES:
            ms = _ms(lambda: sparsify_probe(probe, x, residual, rolling, out, mask, scratch), rep=50)
            rows.append(dict(size=size, kernel=f"probe {probe}", ms=ms, gbps=nbytes / ms / 1e6))
        scale, y_mask, skip = torch.ones(1, device="cuda"), torch.zeros_like(mask), SkipState.zeros(mask.shape, "cuda")
        for name, y, skipping in (("sparsify", out, None), ("sparsify, fp16 y", out.half(), None),
                                  ("sparsify, skip state", out, skip)):
            ms = _ms(lambda: sparsify(x, residual, rolling, scale, 0.1, 0.02, TILE, out=y, mask=y_mask,
                                      scratch=scratch, in_mask=mask, skip=skipping, finish=False), rep=50)
            rows.append(dict(size=size, kernel=name, ms=ms, gbps=nbytes / ms / 1e6))
        for block in PROBE_BLOCKS:
            ms = _ms(lambda: block_probe(block, x, residual, rolling, out), rep=50)
            rows.append(dict(size=size, kernel=f"probe block {block}", ms=ms, gbps=nbytes / ms / 1e6))
        ms = _ms(lambda: torch.add(x, residual, out=out), rep=50)
        rows.append(dict(size=size, kernel="torch add (3 passes)", ms=ms, gbps=3 * 4 * x.numel() / ms / 1e6))
        for row in rows[-len(SPARSIFY_PROBES) - len(PROBE_BLOCKS) - 4:]:
            print(row, flush=True)
    return rows


def sparsify_probe(probe: str, x, residual, rolling, out, mask, scratch=None):
    """One of SPARSIFY_PROBES on float32 (N, C, H, W) tensors: out = x + residual, residual = x - residual,
    rolling += 0.02 (x - rolling); `mask` (int32, the tile grid): a strip runs where its words are non-zero
    (with "mask" in the probe's name); `scratch`: sparsify_scratch's, which the atomics add to."""
    grid, sizes, meta = _common.grid_args(x, TILE)
    sumsq = sparsify_scratch(x.device, x.shape[0]) if scratch is None else scratch
    _sparsify_probe[grid](x, residual, rolling, out, mask, sumsq, x.numel(), *sizes, **meta, FLAT=probe == "flat",
                          MASKED="mask" in probe, SUM="sum" in probe)


# (channels, rows, columns) a program, its columns as one run or as runs of a tile's 4 (the tiles' 4-D blocks)
PROBE_BLOCKS = ("32x4x16/4", "32x4x16", "16x4x32", "8x4x64", "4x4x128", "8x4x64/4")


def block_probe(block: str, x, residual, rolling, out):
    """The probe's traffic (no mask, no atomics) in blocks of PROBE_BLOCKS over float32 (N, C, H, W)."""
    (ch, rows, cols), split = map(int, block.split("/")[0].split("x")), "/" in block
    n, c, h, w = x.shape
    grid = (n * triton.cdiv(c, ch) * triton.cdiv(h, rows) * triton.cdiv(w, cols),)
    _block_probe[grid](x, residual, rolling, out, c, h, w, CH=ch, ROWS=rows, COLS=cols, SPLIT=split, num_warps=8)


@triton.jit
def _block_probe(x_ptr, residual_ptr, rolling_ptr, out_ptr, C, H, W, CH: tl.constexpr, ROWS: tl.constexpr,
                 COLS: tl.constexpr, SPLIT: tl.constexpr):
    # (bench (j)'s probe of the block shape: program -> (batch, channel block, row block, column block))
    pid = tl.program_id(0)
    cols_n, rows_n, ch_n = tl.cdiv(W, COLS), tl.cdiv(H, ROWS), tl.cdiv(C, CH)
    cw, rh = pid % cols_n, (pid // cols_n) % rows_n
    cc, n = (pid // (cols_n * rows_n)) % ch_n, pid // (cols_n * rows_n * ch_n)
    if SPLIT:
        c = cc * CH + tl.arange(0, CH)[:, None, None, None]
        h = rh * ROWS + tl.arange(0, ROWS)[None, :, None, None]
        w = cw * COLS + (tl.arange(0, COLS // 4) * 4)[None, None, :, None] + tl.arange(0, 4)[None, None, None, :]
    else:
        c = cc * CH + tl.arange(0, CH)[:, None, None]
        h = rh * ROWS + tl.arange(0, ROWS)[None, :, None]
        w = cw * COLS + tl.arange(0, COLS)[None, None, :]
    offsets, inside = ((n * C + c) * H + h) * W + w, (c < C) & (h < H) & (w < W)
    _probe_traffic(x_ptr, residual_ptr, rolling_ptr, out_ptr, offsets, inside)


@triton.jit
def _probe_traffic(x_ptr, residual_ptr, rolling_ptr, out_ptr, offsets, inside):
    """The probes' six passes at `offsets`: out = x + residual, residual = x - residual, rolling moved; x."""
    x = tl.load(x_ptr + offsets, mask=inside, other=0.0)
    residual = tl.load(residual_ptr + offsets, mask=inside, other=0.0)
    rolling = tl.load(rolling_ptr + offsets, mask=inside, other=0.0)
    tl.store(out_ptr + offsets, x + residual, mask=inside)
    tl.store(residual_ptr + offsets, x - residual, mask=inside)
    tl.store(rolling_ptr + offsets, rolling + 0.02 * (x - rolling), mask=inside)
    return x


@triton.jit
def _sparsify_probe(x_ptr, residual_ptr, rolling_ptr, out_ptr, mask_ptr, sumsq_ptr, NUMEL, C, H, W, CB, TH, TW, TS,
                    TILE_H: tl.constexpr, TILE_W: tl.constexpr, BLOCK_C: tl.constexpr, CHANNELS: tl.constexpr,
                    STRIP: tl.constexpr, FLAT: tl.constexpr, MASKED: tl.constexpr, SUM: tl.constexpr,
                    PDL: tl.constexpr):
    # (bench (j)'s probe: the sparsifier's memory traffic without its rule, launched as the sparsifier is)
    _common.wait_for_previous(PDL)
    pid = tl.program_id(0)
    n, cb, th, ts = _common.tile_index(pid, CB, TH, TS)
    offsets, inside, tw = _common.tile_offsets(n, cb, th, ts, C, H, W, TILE_H, TILE_W, BLOCK_C, CHANNELS, STRIP)
    if FLAT:  # as many values a program, contiguous
        offsets = pid * (BLOCK_C * TILE_H * STRIP * TILE_W) + tl.arange(0, BLOCK_C * TILE_H * STRIP * TILE_W)
        inside = offsets < NUMEL
    busy = 1
    if MASKED:
        units = ((n * CB + cb) * TH + th) * TW + tw
        busy = tl.max((tl.load(mask_ptr + units, mask=tw < TW, other=0) != 0).to(tl.int32), axis=0)
    if busy > 0:
        x = _probe_traffic(x_ptr, residual_ptr, rolling_ptr, out_ptr, offsets, inside)
        if SUM:
            tl.atomic_add(sumsq_ptr + n, tl.sum(x * x).to(tl.float64))


@triton.jit
def _program_ids(ids_ptr):  # (bench (i)'s probe of a launch's fixed cost: no runtime kernel)
    tl.store(ids_ptr + tl.program_id(0), tl.program_id(0))


@contextlib.contextmanager
def _elementwise_launched_as(launch):
    kept = _common.elementwise_launch
    if launch is not None:
        _common.elementwise_launch = lambda tile: launch
    try:
        yield
    finally:
        _common.elementwise_launch = kept


def _elementwise_kernels(shape, active: bool, device: str = "cuda") -> dict:
    """{name: (a call launching the kernel on planned buffers, tensors it reads and writes whole)}."""
    def inc():
        return torch.randn(shape, device=device) if active else torch.zeros(shape, device=device)

    grid = TILE.grid(shape)
    x, acc, out = inc(), torch.randn(shape, device=device), torch.zeros(shape, device=device)
    mask = torch_tile_mask(x, TILE)
    residual, rolling, scale = torch.zeros(shape, device=device), torch.zeros(shape, device=device), torch.ones(1, device=device)
    y, y_mask, scratch = torch.zeros(shape, device=device), torch.zeros(grid, dtype=torch.int32, device=device), sparsify_scratch(device)
    skip = SkipState.zeros(grid, device)
    z, h, n = (Factor(inc(), torch.rand(shape, device=device), mask) for _ in range(3))
    factors = [Factor(z.inc, z.acc, z.mask, -1.0, True), Factor(h.inc, h.acc, h.mask, 1.0, True), z,
               Factor(n.inc, n.acc, n.mask, 1.0, True)]  # (1 - z)·h + z·n, each accumulator updated
    joined = torch.zeros((shape[0], 2 * shape[1], *shape[2:]), device=device)
    joined_mask = torch.zeros(TILE.grid(joined.shape), dtype=torch.int32, device=device)
    b = inc()
    return {
        "unary (Sigmoid)": (lambda: unary_increment("Sigmoid", x, acc, mask, TILE, update=True, out=out), 4),
        "sparsify (element, t_p 0.1)": (lambda: sparsify(x, residual, rolling, scale, 0.1, 0.02, TILE, out=y, mask=y_mask,
                                                         scratch=scratch, in_mask=mask, skip=skip, finish=False), 5),
        "product sum (ConvGRU)": (lambda: product_sum_increment(factors, TILE, out=out, out_mask=y_mask), 10),
        "concat (32 + 32)": (lambda: concat([x, b], TILE, out=joined, mask=joined_mask), 4),
    }


def _kernels(fn) -> int:
    """GPU kernels (and memsets, copies) fn launches, counted by the torch profiler: what a graph of it replays."""
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CUDA]) as prof:
        fn()
        torch.cuda.synchronize()
    return sum(1 for e in prof.events() if e.device_type == torch.autograd.DeviceType.CUDA)


def _table(rows: list[dict], columns: list[str]) -> str:
    def fmt(v):
        if isinstance(v, float):
            return f"{v:.4g}" if abs(v) < 1000 else f"{v:.0f}"
        return str(v)

    return "\n".join(markdown_table(columns, [[fmt(r.get(c, "")) for c in columns] for r in rows]))


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m evconv.tools.bench_gpu", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the target points only (32->32 at 260x346 and "
                        "720x1280; 0, 5, 20, 100%% active), one stream in (b), 60 steps in (c)")
    parser.add_argument("--out", default="bench-gpu", help="folder for bench_gpu.md and bench_gpu.json")
    parser.add_argument("--fixtures", default=str(Path(__file__).resolve().parents[2] / "shared" / "fixtures"))
    parser.add_argument("--parts", default="abcdefghij", help="which benchmarks: a-j (default all)")
    parser.add_argument("--weights", help="(e), (f): a folder of distilled zoo weights (tools/distill.py --out)")
    parser.add_argument("--firenet-steps", type=int, default=300, help="stream steps of (c) (default 300)")
    parser.add_argument("--only", help="(c), (d): MODEL[/PRECISION[/THRESHOLD[/CONVS]]], the FireNets and runs whose "
                        "names hold these parts (e.g. event_flow/fp32/0/measured); (a): the conv variants whose "
                        "names hold one of its comma-separated parts (e.g. nhwc,1kernel)")
    parser.add_argument("--dependent-launch", choices=("on", "off", "both"), help="launch the kernels with "
                        "programmatic dependent launch (on), without (off) or each part both ways, its rows "
                        "marked (default: as EVCONV_DEPENDENT_LAUNCH, on)")
    parser.add_argument("--compile", action="store_true", help="add torch.compile (fp16) to the dense baselines of "
                        "(c) and (d) (compiling takes minutes)")
    args = parser.parse_args(argv)
    fixtures = Path(args.fixtures)
    launch_settings = {"on": [True], "off": [False], "both": [False, True], None: [_common.DEPENDENT_LAUNCH]}[
        args.dependent_launch]
    header = dict(card=torch.cuda.get_device_name(), torch=torch.__version__, triton=triton.__version__,
                  date=datetime.date.today().isoformat(), commit=_commit(), dependent_launch=args.dependent_launch
                  or ("on" if _common.DEPENDENT_LAUNCH else "off"))
    results = dict(header=header)
    text = [f"# GPU benchmark: {header['card']}, torch {header['torch']}, triton {header['triton']}, "
            f"commit {header['commit']}, {header['date']}"]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for part, key, run, title, columns in PARTS:
        if part not in args.parts:
            continue
        results[key] = []
        for on in launch_settings:
            with _common.dependent_launches(on):
                results[key] += [dict(row, dependent_launch=on) for row in run(fixtures, args)]
        text += ["", title, "", _table(results[key], ["dependent_launch"] * (len(launch_settings) > 1) + columns)]
        print("\n".join(text[-4:]), flush=True)  # each table as soon as it is measured
        (out / "bench_gpu.json").write_text(json.dumps(results, indent=1))
        (out / "bench_gpu.md").write_text("\n".join(text) + "\n")


PARTS = [
    ("a", "masked_conv", lambda fixtures, args: bench_masked_conv(args.quick, only=args.only, fixtures=fixtures),
     "## (a) masked 3x3 conv vs the best cuDNN",
     ["shape", "pattern", "active_fraction", "computed_tiles", "computed_pixels", "cudnn", "cudnn_ms", "mask_kernel_ms",
      "mask_kernel_listing_ms"]
     + [f"{_variant(*v)}_{what}" for v in CONV_VARIANTS for what in ("ms", "speedup")]
     + [f"{p}_s{STRIP}_flat_window_rel_err" for p in ("ieee", "tf32x3", "tf32", "fp16")]
     + [f"{p}_s{STRIP}_flat_nhwc_pixels_rel_err" for p in ("tf32x3", "fp16")]),
    ("b", "stack", lambda fixtures, args: bench_stack(fixtures, args.quick),
     "## (b) eight 32-channel 3x3 layers on real 1 ms increments",
     ["stream", "shape", "input_active_tiles", "layer_reached_tiles", "cudnn_fp32_ms", "cudnn_tf32_ms",
      "cudnn_fp32_cl_ms", "cudnn_tf32_cl_ms", "cudnn_fp16_ms"]
     + [f"{way}_{what}" for way in ("unfused", "unfused_one_kernel", "fused", "fused_fp16", "fused_lists",
                                    "fused_lists_fp16")
        for what in ("ms", "speedup", "rel_err")]),
    ("c", "firenet", lambda fixtures, args: bench_firenet(fixtures, args.quick, args.firenet_steps, 1, args.compile,
                                                          args.only),
     "## (c) FireNet fixtures end to end (DVS128 stripes, 50 ms window, 1 ms step, "
     "refresh 100)", ["model", "encoding", "precision", "threshold", "convs", "kernels_per_step", "dense_kernels", "skipped_fraction", "worst_rel_l2", "worst_rel_l2_vs_numpy", "captured_step_ms", "kernel_ms_per_step", "dense_convs", "fused_layers",
                      "listed_layers", "one_kernel_convs", "session_step_median_ms", "session_step_p99_ms",
                      "refresh10_overlapped_median_ms",
                      "refresh10_overlapped_p99_ms", "refresh10_in_turn_median_ms", "refresh10_in_turn_p99_ms",
                      "dense_eager_fp32_ms", "dense_graph_fp32_ms",
                      "dense_graph_fp16_ms", "dense_graph_fp16_channels_last_ms", "dense_graph_fp32_channels_last_ms",
                      "dense_compiled_fp16_ms",
                      "speedup_vs_best_dense"]),
    ("d", "batch", lambda fixtures, args: bench_firenet(fixtures, args.quick, args.firenet_steps, BATCH, args.compile,
                                                        args.only),
     f"## (d) a batch of {BATCH} streams (offsets 50 ms apart of DVS128 stripes) in one step vs the dense batch",
     ["model", "encoding", "batch", "precision", "threshold", "skipped_fraction", "worst_rel_l2", "captured_step_ms",
      "captured_ms_per_stream", "dense_graph_fp32_ms", "dense_graph_fp16_ms", "dense_graph_fp16_channels_last_ms",
      "dense_graph_fp32_channels_last_ms",
      "dense_compiled_fp16_ms", "speedup_vs_best_dense"]),
    ("e", "fusion", lambda fixtures, args: bench_fusion(fixtures, args.quick, args.weights),
     "## (e) layers fused (conv + nonlinearity [+ next sparsifier] in one kernel) vs unfused vs dense (fp32)",
     ["network", "threshold", "skipped_fraction", "layers", "fused_layers", "fused_kernels_per_step",
      "unfused_kernels_per_step", "fused_captured_step_ms", "unfused_captured_step_ms", "best_dense_ms",
      "fusion_speedup", "speedup_vs_best_dense", "fused_worst_rel_l2", "unfused_worst_rel_l2"]),
    ("f", "launch_shapes", lambda fixtures, args: bench_launch_shapes(fixtures, args.quick, args.weights),
     "## (f) the layer kernels' launch shape and precision (zoo FireFlowNet, DVS128 flip, t_p 0.1)",
     ["network", "strip", "num_warps", "programs_per_sm", "at_once", "positions", "fetch", "stages", "prefetch",
      "precision", "pixel_lists", "block_tiles", "chunk", "near_from", "captured_step_ms",
      "kernel_ms_per_step", "kernels_per_step", "fused_layers", "listed_layers", "one_kernel_convs", "dense_convs",
      "skipped_fraction", "worst_rel_l2", "best_dense_ms", "speedup_vs_best_dense", "error"]),
    ("h", "layer_anatomy", lambda fixtures, args: bench_layer_anatomy(),
     "## (h) one fused layer kernel (32 -> 32 3x3, ReLU, the next sparsifier) by input activity",
     ["size", "variant", "precision", "fetch", "positions", "stages", "num_warps", "prefetch", "sparsifier",
      "pixel_lists"]
     + [f"{a}_ms" for a in ANATOMY_ACTIVITY] + ["rel_diff"]),
    ("i", "elementwise", lambda fixtures, args: bench_elementwise(),
     "## (i) the elementwise kernels (32 channels, fp32) by launch shape, all tiles active and none",
     ["size", "kernel", "activity", "strip", "num_warps", "default", "ms", "gbps"]),
    ("j", "sparsify_anatomy", lambda fixtures, args: bench_sparsify_anatomy(),
     "## (j) the sparsifier's time against probes of its memory traffic (fp32, every tile active)",
     ["size", "kernel", "ms", "gbps"]),
    ("g", "depthwise", lambda fixtures, args: bench_masked_conv(args.quick, depthwise=True),
     "## (g) masked depthwise 3x3 conv vs the best cuDNN depthwise conv",
     ["shape", "active_fraction", "computed_tiles", "cudnn", "cudnn_ms"]
     + [f"{_variant(*v)}_{what}" for v in DEPTHWISE_VARIANTS for what in ("ms", "speedup")]
     + [f"{p}_s{STRIP}_onnx_rel_err" for p in ("ieee", "fp16")]),
]


def _commit() -> str:
    if os.environ.get("EVCONV_COMMIT"):
        return os.environ["EVCONV_COMMIT"]
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).parent).stdout.strip() or "unknown"
    except OSError:
        return "unknown"


if __name__ == "__main__":
    raise SystemExit(run_tool(main))
