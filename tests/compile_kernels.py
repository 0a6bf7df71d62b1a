"""Compile every Triton kernel, in every variant the launchers use, for a Hopper GPU (sm_90) on a machine
without one: the interpreter that runs the kernel tests accepts code the compiler refuses (globals that are
not constexpr, integer ops it cannot lower), so CI compiles them too. Run without TRITON_INTERPRET:

    python tests/compile_kernels.py      # prints one line per failing variant; exit 1 if any failed
    python tests/compile_kernels.py --loops   # the conv kernels' product loops in SASS, nothing checked

A stand-in driver reports an sm_90 target and every launch is a warm-up (compiled, not run), so the
launchers' own checks and argument binding run unchanged on CPU tensors, launched as on a Hopper card
(programmatic dependent launch, the kernels' gdc wait). It also reads the compiled
layout of the conv kernels' operand loads: a warp must read x along the pixels and w along the output
channels (the other way, each lane reads its own cache line: several times slower, and no test sees it);
and ptxas's report of those kernels: a 32-channel layer must not spill hundreds of bytes of registers to
local memory a thread (as a K = 32 exact fp32 product did).
"""
from __future__ import annotations

import itertools
import os
import re
import subprocess
import sys
import tempfile

import torch
import triton
from triton.backends.compiler import GPUTarget
from triton.backends.nvidia.compiler import get_ptxas
from triton.runtime.jit import JITFunction

from evconv import tiles
from evconv.triton_kernels import _common
from evconv.triton_kernels.conv_gate import (GPU_STRIP, LaunchShape, LayerLists, conv_gate, conv_unary, launched_as,
                                             paired_weights)
from evconv.triton_kernels.elementwise import (BINARY_CODES, UNARY_CODES, Factor, Resized, binary_increment, concat,
                                              input_increment, product_sum_increment, tile_mask, unary_increment)
from evconv.triton_kernels.masked_conv import (PROGRAMS_PER_SM, STRIP, ConvBuffers, gemm_weights, masked_conv,
                                               persistent_registers)
from evconv.triton_kernels.sparsify import GATES, SkipState, finish_scales, sparsify

TARGET = GPUTarget("cuda", 90, 32)
GPU_LAUNCH = LaunchShape(strip=GPU_STRIP)  # (the tensors here are CPU tensors: launched as on a GPU)


class _CompileOnlyDriver:
    def get_current_device(self):
        return 0

    def get_current_stream(self, device=None):
        return 0

    def get_current_target(self):
        return TARGET


def _compile_only():
    triton.runtime.driver.set_active(_CompileOnlyDriver())
    _common._has_dependent_launch = lambda device: True
    run = JITFunction.run
    JITFunction.run = lambda self, *args, grid, warmup, **kw: run(self, *args, grid=grid, warmup=True, **kw)


CONVS = {  # the shapes of tests/test_kernels.py: (C, M, kernel, strides, pads, dilations, transposed, group)
    "3x3": (5, 7, (3, 3), (1, 1), (1, 1, 1, 1), (1, 1), False, 1),
    "1x1_wide": (40, 96, (1, 1), (1, 1), (0, 0, 0, 0), (1, 1), False, 1),
    "5x5_stride2": (3, 4, (5, 5), (2, 2), (2, 2, 2, 2), (1, 1), False, 1),
    "transposed_stride2": (5, 4, (3, 3), (2, 2), (1, 1, 1, 1), (1, 1), True, 1),
    "3x3_depthwise": (6, 6, (3, 3), (1, 1), (1, 1, 1, 1), (1, 1), False, 6),
    "transposed_groups2": (4, 6, (3, 3), (2, 2), (1, 1, 1, 1), (1, 1), True, 2),
}


def variants(shape=(1, 6, 9, 11), tile_specs=(tiles.TileSpec(), tiles.TileSpec(4, 4, 4), tiles.TileSpec(16, 8, 8)),
             convs: bool = True):
    """(name, thunk) for every kernel variant (the elementwise kernels on an input of `shape` in each of
    `tile_specs`, then the convs')."""
    x = torch.randn(shape)
    for tile in tile_specs:
        grid = tile.grid(x.shape)
        if tile == tiles.TileSpec(4, 4, 4):  # (the tile bits of a small channel block)
            yield f"tile_mask {tile}", lambda: tile_mask(x, tile)
            continue
        for gate, lazy in itertools.product(GATES, (False, True)):
            skip = SkipState.zeros(grid, "cpu") if lazy else None
            yield f"sparsify {gate} lazy={lazy} {tile}", lambda: sparsify(
                x, torch.zeros_like(x), torch.zeros_like(x), torch.ones(1), 0.1, 0.02, tile, gate=gate, skip=skip,
                finish=False)
            yield f"sparsify {gate} lazy={lazy} after Relu {tile}", lambda: sparsify(
                x, torch.zeros_like(x), torch.zeros_like(x), torch.ones(1), 0.1, 0.02, tile, gate=gate,
                before=("Relu", x.clone(), 0.0, True), in_mask=torch.ones(grid, dtype=torch.int32), skip=skip,
                finish=False)
        yield f"sparsify element lazy=True rounded to TF32 {tile}", lambda: sparsify(
            x, torch.zeros_like(x), torch.zeros_like(x), torch.ones(1), 0.1, 0.02, tile,
            skip=SkipState.zeros(grid, "cpu"), finish=False, tf32=True)
        b, both = x[:, :5].clone(), torch.zeros(shape[0], shape[1] + 5, *shape[2:])
        for gate in GATES:  # (the executor's fused Concat: lazy)
            yield f"sparsify {gate} lazy=True after Concat {tile}", lambda: sparsify(
                x, both.clone(), both.clone(), torch.ones(1), 0.1, 0.02, tile, gate=gate, skip=SkipState.zeros(
                    tile.grid(both.shape), "cpu"), in_mask=torch.ones(grid, dtype=torch.int32),
                concat=(b, torch.ones(tile.grid(b.shape), dtype=torch.int32)), finish=False)
        factors = [Factor(b, b.clone(), torch.ones(tile.grid(b.shape), dtype=torch.int32), 1.0, update)
                   for update in (True, False)]
        yield f"sparsify element lazy=True advancing an input {tile}", lambda: sparsify(
            x, torch.zeros_like(x), torch.zeros_like(x), torch.ones(1), 0.1, 0.02, tile,
            skip=SkipState.zeros(grid, "cpu"), advance=x.clone(), finish=False)
        yield f"sparsify element lazy=True after Concat of a product {tile}", lambda: sparsify(
            x, both.clone(), both.clone(), torch.ones(1), 0.1, 0.02, tile, skip=SkipState.zeros(
                tile.grid(both.shape), "cpu"), in_mask=torch.ones(grid, dtype=torch.int32), concat_product=factors,
            finish=False)
        yield f"tile_mask {tile}", lambda: tile_mask(x, tile)
        yield f"finish_scales {tile}", lambda: finish_scales(torch.zeros(3, 2, dtype=torch.float64), torch.ones(3, 2),
                                                             torch.zeros(3, dtype=torch.int32), 0.5, 0.02)
        for op, update in itertools.product(sorted(BINARY_CODES), (False, True)):
            yield (f"binary {op} update={update} {tile}",
                   lambda: binary_increment(op, x, x.clone(), torch.ones(grid, dtype=torch.int32),
                                            torch.zeros(grid, dtype=torch.int32), tile, x.clone(), x.clone(), update))
        yield f"concat {tile}", lambda: concat([x, x[:, :5].clone()], tile)
        yield f"concat with a unary op {tile}", lambda: concat([x, x[:, :5].clone()], tile,
                                                               ops=[("Relu", x.clone(), 0.0, True), None])
        yield f"concat of a product {tile}", lambda: concat([x], tile, product=factors)
        yield f"concat of a product with a unary op {tile}", lambda: concat(
            [x], tile, product=(factors[0], factors[1]._replace(unary=("Sigmoid", factors[1].acc.clone(), 0.0, True))))
        rows, cols = (torch.arange(n, dtype=torch.int32) // 2 for n in x.shape[2:])
        small = Resized(x[:, :, ::2, ::2].contiguous(), rows, cols)
        yield f"concat of five, three resized {tile}", lambda: concat([small, x, small, x[:, :1].clone(), small], tile)
        for difference in (False, True):
            yield f"input_increment difference={difference} {tile}", lambda: input_increment(x, x.clone(), tile, difference)
        for update in (False, True):
            factors = [Factor(x, x.clone(), torch.ones(grid, dtype=torch.int32), sign, update) for sign in (1, -1, 1, 1)]
            yield f"product_sum update={update} total={update} {tile}", lambda: product_sum_increment(
                factors, tile, total=x.clone() if update else None)
            # a ConvGRU's z = Sigmoid(u) in 1 - z and z, n = Tanh(v): the unary ops in the kernel
            z, n = ("Sigmoid", x.clone(), 0.0, update), ("Tanh", x.clone(), 0.0, update)
            gru = [factors[0]._replace(unary=z), factors[1], factors[2]._replace(unary=z), factors[3]._replace(inc=x.clone(), unary=n)]
            yield f"product_sum unary ops update={update} {tile}", lambda: product_sum_increment(gru, tile)
        for op, update in itertools.product(sorted(UNARY_CODES), (False, True)):
            yield (f"unary {op} update={update} {tile}",
                   lambda: unary_increment(op, x, x.clone(), torch.ones(grid, dtype=torch.int32), tile, 0.1, update))
    if not convs:
        return
    tile = tiles.TileSpec()
    fp32 = [(("ieee", torch.float32), strip) for strip in (1, 4, 8)] + [
        ((precision, torch.float32), STRIP) for precision in ("tf32x3", "tf32")]
    half = [(("ieee", torch.float16), STRIP)]
    for (name, (c, m, k, s, p, d, transposed, g)), ((precision, dtype), strip) in itertools.product(
            CONVS.items(), fp32 + half):
        if name != "3x3" and (strip != STRIP or precision.startswith("tf32")) or name == "3x3" and strip == 1:
            continue  # strips and TF32 on one conv: the shapes' own code paths are in the exact fp32 and fp16 ones
        xc = torch.randn(2, c, 11, 13).to(dtype)
        w = torch.randn(*((c, m // g) if transposed else (m, c // g)), *k)  # (float32 whatever x's dtype)
        w = gemm_weights(w, transposed) if g == 1 else w  # the executor's layouts
        attrs = dict(strides=s, pads=p, dilations=d, group=g, output_padding=(1, 1))
        out_shape = (2, m, 22, 26) if transposed else (2, m, (11 + 2 * p[0] - k[0]) // s[0] + 1,
                                                       (13 + 2 * p[1] - k[1]) // s[1] + 1)
        buffers = ConvBuffers.allocate(xc.shape, out_shape, tile, strip, dtype)
        yield (f"masked_conv {name} {precision} {dtype} strip={strip}",
               lambda: masked_conv(xc, w, tiles_mask(xc, tile), out_shape, attrs, tile, transposed,
                                   precision=precision, buffers=buffers))
        if strip != STRIP or transposed and g > 1:
            continue  # (the grouped layer's own code path is the depthwise one's)
        state = [torch.zeros(out_shape) for _ in range(3)] + [torch.ones(2)]
        keep = (torch.zeros(out_shape), torch.zeros(tile.grid(out_shape), dtype=torch.int32))
        add = (torch.zeros(out_shape), torch.zeros(tile.grid(out_shape), dtype=torch.int32))
        # every fusion on one conv in exact fp32; elsewhere the executor's usual one (the product's variants
        # are masked_conv's): a cold compile of every variant took 11.7 min on a CI-like CPU
        every = name == "3x3" and precision == "ieee" and dtype == torch.float32
        if not every and (name == "1x1_wide" or dtype == torch.float16 and name != "3x3"):
            continue  # (the 1x1's and fp16's own code paths are masked_conv's)
        fusions = [(("Relu", "element", None, None), False)] * every + [(fusion, True) for fusion in [
            ("Relu", "element", None, None)] + ([
            ("Sigmoid", "tile", None, None), (None, "element", None, None), ("Relu", "element", keep, None),
            ("Relu", "element", None, add), ("Relu", "element", keep, add)] if every else [])]
        for (op, gate, kept, added), lazy in fusions:
            unary = (op, state[0], 0.0, True) if op else None
            skip = SkipState.zeros(tile.grid(out_shape), "cpu") if lazy else None
            yield (f"conv_gate {name} {precision} {dtype} {op} {gate} keep={kept is not None} add={added is not None} "
                   f"lazy={lazy}",
                   lambda: conv_gate(xc, w, tiles_mask(xc, tile), out_shape, attrs, tile, *state[1:], 0.1, 0.02,
                                     unary, transposed, precision, gate, out=torch.zeros(out_shape, dtype=dtype),
                                     keep=kept, skip=skip, add=added, finish=False, tf32=precision == "tf32"))
        tails = ((False, None, "Tanh"), (True, None, "Tanh"), (True, add, "Tanh"), (True, None, None)) if every else (
            (True, None, "Tanh"),)
        for summed, added, op in tails if precision != "tf32" else ():
            yield (f"conv_unary {name} {precision} {dtype} {op} total={summed} add={added is not None}",
                   lambda: conv_unary(xc, w, tiles_mask(xc, tile), out_shape, attrs, tile,
                                      op and (op, state[0], 0.0, True), transposed, precision,
                                      total=torch.zeros(out_shape) if summed else None, add=added))
        if every:  # (a ConvGRU's two gates in one launch)
            yield (f"conv_unary {name} {precision} {dtype} Sigmoid paired",
                   lambda: conv_unary(xc, paired_weights(w, w, tile), tiles_mask(xc, tile), out_shape, attrs, tile,
                                      ("Sigmoid", state[0], 0.0, True), precision=precision,
                                      paired=(torch.zeros(out_shape), torch.zeros(tile.grid(out_shape),
                                                                              dtype=torch.int32), state[1])))
            factor = Factor(state[1], state[2], torch.zeros(tile.grid(out_shape), dtype=torch.int32))
            yield (f"conv_unary {name} {precision} {dtype} Tanh product",  # (a ConvGRU's new state)
                   lambda: conv_unary(xc, w, tiles_mask(xc, tile), out_shape, attrs, tile, ("Tanh", state[0], 0.0, True),
                                      precision=precision, total=torch.zeros(out_shape),
                                      product=[factor._replace(sign=-1.0, update=True), factor, factor, factor]))
    yield from launch_variants(tile)


def launch_variants(tile):
    """The layer kernels in the strip a GPU launches them in (CPU tensors take the interpreter's), and the
    conv kernels' other product forms (the defaults: flat and window in the layer kernels, flat and marked
    in the masked conv, 3 stages; tools/bench_gpu.py times them against each other) and the masked conv of
    a channels-last x."""
    x, w = torch.randn(1, 32, 11, 13), gemm_weights(torch.randn(32, 32, 3, 3))
    shape, attrs = x.shape, dict(strides=(1, 1), pads=(1, 1, 1, 1), dilations=(1, 1), group=1)
    for (precision, dtype), (positions, fetch) in itertools.product(
            (("tf32x3", torch.float32), ("ieee", torch.float16)), (("loop", "marked"), ("unrolled", "marked"),
                                                                  ("flat", "window"))):
        yield (f"masked_conv 3x3 {precision} {dtype} positions {positions} fetch {fetch}",
               lambda: masked_conv(x.to(dtype), w.to(dtype), tiles_mask(x, tile), shape, attrs, tile,
                                   precision=precision, positions=positions, fetch=fetch))
    for precision, dtype in (("tf32x3", torch.float32), ("ieee", torch.float16)):
        yield (f"masked_conv 3x3 {precision} {dtype} channels-last x",
               lambda: masked_conv(x.to(dtype).contiguous(memory_format=torch.channels_last), w.to(dtype),
                                   tiles_mask(x, tile), shape, attrs, tile, precision=precision))
        for strip, groups, warps in ((4, 1, 4), (16, 1, 8), (4, 32, 4)):  # pixel lists, x and y↑ channels last
            pixels = ConvBuffers.allocate(shape, shape, tile, strip, dtype, pixels=True, channels_last=True)
            weights = w.to(dtype) if groups == 1 else torch.randn(32, 1, 3, 3).to(dtype)
            yield (f"masked_conv 3x3 {precision} {dtype} pixels strip={strip} group={groups} warps={warps}",
                   lambda: masked_conv(x.to(dtype).contiguous(memory_format=torch.channels_last), weights,
                                       tiles_mask(x, tile), shape, attrs | dict(group=groups), tile,
                                       precision=precision, buffers=pixels, fetch="window", warps=warps))
        yield (f"masked_conv 3x3 {precision} {dtype} one kernel",  # (its pixels' buffers: the last loop's)
               lambda: masked_conv(x.to(dtype).contiguous(memory_format=torch.channels_last), w.to(dtype),
                                   tiles_mask(x, tile), shape, attrs, tile, precision=precision, buffers=pixels,
                                   fetch="window", one_kernel=True))

    def layer(launch, precision, lists=None):
        with launched_as(launch):
            conv_gate(x, w, tiles_mask(x, tile), shape, attrs, tile, torch.zeros(shape), torch.zeros(shape),
                      torch.ones(1), 0.1, 0.02, ("Relu", torch.zeros(shape), 0.0, True), precision=precision,
                      skip=SkipState.zeros(tile.grid(shape), "cpu"), lists=lists, finish=False)
            conv_unary(x, w, tiles_mask(x, tile), shape, attrs, tile, ("Tanh", torch.zeros(shape), 0.0, True),
                       precision=precision, total=torch.zeros(shape), lists=lists)
    for precision in ("ieee", "tf32x3"):
        yield f"conv_gate, conv_unary 3x3 {precision} strip={GPU_STRIP}", lambda: layer(GPU_LAUNCH, precision)
        yield f"conv_gate, conv_unary 3x3 {precision} strip={GPU_STRIP} pixel lists", lambda: layer(
            GPU_LAUNCH, precision, LayerLists.allocate(shape, shape, tile))
        yield f"conv_gate, conv_unary 3x3 {precision} strip={GPU_STRIP} prefetch", lambda: layer(
            LaunchShape(strip=GPU_STRIP, prefetch=True), precision)
        yield f"conv_gate, conv_unary 3x3 {precision} strip={GPU_STRIP} 8 programs an SM, 4 at once", lambda: layer(
            LaunchShape(strip=GPU_STRIP, programs_per_sm=8, at_once=4), precision)
    for positions, fetch, stages in (("loop", "marked", 3), ("unrolled", "marked", 3), ("flat", "marked", 3),
                                     ("flat", "window", 6)):
        yield f"conv_gate, conv_unary 3x3 tf32x3 positions {positions} fetch {fetch} stages {stages}", lambda: layer(
            LaunchShape(strip=GPU_STRIP, positions=positions, fetch=fetch, stages=stages), "tf32x3")


def tiles_mask(x, tile):
    return torch.as_tensor(tiles.tile_mask(x.float().numpy(), tile))


def compiled_layer_kernels(precision: str, dtype: torch.dtype = torch.float32) -> dict:
    """The conv kernels of a 32 -> 32 channel 3x3 layer with tl.dot's `precision`, x↑ in `dtype` (float16: the
    product splits the float32 weights), compiled for sm_90 (the layer kernel as the executor launches a conv
    -> ReLU -> sparsifier layer): {kernel name: CompiledKernel}."""
    compiled = {}
    run = JITFunction.run

    def keep(self, *args, grid, warmup, **kw):
        compiled[self.fn.__name__] = run(self, *args, grid=grid, warmup=warmup, **kw)
        return compiled[self.fn.__name__]
    tile, out_shape = tiles.TileSpec(), (1, 32, 16, 40)
    x, w = torch.randn(1, 32, 16, 40).to(dtype), gemm_weights(torch.randn(32, 32, 3, 3))
    attrs = dict(strides=(1, 1), pads=(1, 1, 1, 1), dilations=(1, 1), group=1)
    JITFunction.run = keep
    try:
        masked_conv(x, w, tiles_mask(x, tile), out_shape, attrs, tile, precision=precision)
        masked_conv(x, w, tiles_mask(x, tile), out_shape, attrs, tile, precision=precision, one_kernel=True)
        with launched_as(GPU_LAUNCH):
            for lists in (LayerLists.allocate(x.shape, out_shape, tile), None):  # (the layer kernel's last: strips)
                conv_gate(x, w, tiles_mask(x, tile), out_shape, attrs, tile, torch.zeros(out_shape),
                          torch.zeros(out_shape), torch.ones(1), 0.1, 0.02, ("Relu", torch.zeros(out_shape), 0.0, True),
                          precision=precision, lists=lists, finish=False,
                          skip=SkipState.zeros(tile.grid(out_shape), "cpu"))
                compiled.setdefault("_conv_gate_kernel on pixel lists", compiled["_conv_gate_kernel"])
    finally:
        JITFunction.run = run
    return compiled


# the kernels whose loads are checked (a listed pixel's neighbour may be any pixel's: only strips' loads can be
# read as contiguous), and those whose spills are
STRIP_KERNELS = ("_masked_conv_kernel", "_conv_gate_kernel")
CONV_KERNELS = STRIP_KERNELS + ("_reach_conv_kernel", "_conv_gate_kernel on pixel lists")


def coalescing_problems(compiled: dict) -> list[str]:
    """The conv kernels' `tl.dot` operand loads (or the asynchronous copies a pipelined loop makes of them)
    that do not run along x's pixels (the layout's fastest axis, order[0], is 0) or w's output channels
    (order[0] is 1 and a thread holds several of them: the compiler found them contiguous), in the TTGIR."""
    problems = []
    for kernel in STRIP_KERNELS:
        ir = compiled[kernel].asm["ttgir"]
        layouts = dict(re.findall(r"^(#blocked\d*) = #ttg.blocked<\{(.*?)\}>", ir, re.M))
        for operand, axis in (("xv", 0), ("wv", 1)):
            found = re.findall(rf"%{operand}[_0-9]* = (?:tt.load|ttg.async_copy_global_to_local) .*?: "
                               rf"tensor<[0-9x]+!tt.ptr<f\d+>, (#blocked\d*)>", ir)
            for layout in {layouts[name] for name in found}:
                per_thread = [int(n) for n in re.search(r"sizePerThread = \[(\d+), (\d+)", layout).groups()]
                if int(re.search(r"order = \[(\d+)", layout).group(1)) != axis or axis == 1 and per_thread[1] == 1:
                    problems.append(f"{kernel}: a {operand} load does not run along axis {axis}: {layout}")
            if not found:
                problems.append(f"{kernel}: no {operand} load found in the TTGIR (renamed?)")
    return problems


SPILL_BYTES = 128  # a thread's: a few registers' spill moves with the compiler's version; a product too wide
                  # for the registers spilled 250-350 bytes


def elementwise_vector_problems() -> list[str]:
    """The elementwise kernels (a row a multiple of 16 floats wide, 4 x 4 tiles of 32 channels) must read and
    write their values as 16-byte vectors along a strip's rows: a mask Triton cannot see constant over a
    tile's 4 columns (a per-tile value broadcast by a reshape) made a kernel's every access 4 bytes, and a
    4-D block gave a warp's lanes 32 channels each. Checked in the PTX: more vector accesses than 4-byte
    ones (mask words, scalars) and, in the TTGIR, the 3-D blocks' loads ordered along the row first."""
    compiled, run = [], JITFunction.run

    def keep(self, *args, grid, warmup, **kw):
        compiled.append(run(self, *args, grid=grid, warmup=warmup, **kw))
        return compiled[-1]
    JITFunction.run = keep
    problems = []
    try:
        for name, thunk in variants((1, 32, 8, 128), (tiles.TileSpec(),), convs=False):
            if "resized" in name or "advancing" in name or "finish_scales" in name:
                continue  # (a resized part is read through its row and column indices, a gather; an input's
                #            previous value is read and written where the input moved, a mask per value; the
                #            scales' finish reads a few scalars)
            compiled.clear()
            thunk()
            for kernel in compiled:
                problems += _vector_problems(name, kernel.asm["ptx"], kernel.asm["ttgir"])
    finally:
        JITFunction.run = run
    return problems


def _vector_problems(name: str, ptx: str, ir: str) -> list[str]:
    vectors = len(re.findall(r"(?:ld|st)\.global(?:\.\w+)*\.v[24]\.b32", ptx))
    words = len(re.findall(r"(?:ld|st)\.global(?:\.\w+)*\.b32 ", ptx)) - vectors
    layouts = dict(re.findall(r"^(#blocked\d*) = #ttg.blocked<\{(.*?)\}>", ir, re.M))
    orders = {re.search(r"order = \[(\d+)", layouts[used]).group(1)
              for used in re.findall(r"tt.load .*?: tensor<\d+x\d+x\d+x!tt.ptr<f32>, (#blocked\d*)>", ir)}
    if vectors > words and orders == {"2"}:
        return []
    return [f"{name}: {vectors} vector and {words} 4-byte accesses, its 3-D loads' first axes {sorted(orders)} "
            "(2: along the row)"]


def spill_problems(compiled: dict) -> list[str]:
    """The conv kernels that ptxas (Triton's own, as it assembles them) reports spilling more than SPILL_BYTES,
    and the persistent ones (strips) that take more registers than let PROGRAMS_PER_SM of them share an SM
    (the launch's maxnreg must reach ptxas: else the grid runs in two waves)."""
    problems = []
    for kernel in CONV_KERNELS:
        with tempfile.NamedTemporaryFile("w", suffix=".ptx") as ptx:
            ptx.write(compiled[kernel].asm["ptx"])
            ptx.flush()
            report = subprocess.run([get_ptxas(TARGET.arch).path, "-v", "--regAllocOptLevel=2",
                                     f"--gpu-name=sm_{TARGET.arch}a", ptx.name, "-o", os.devnull],
                                    capture_output=True, text=True, check=True).stderr
        spilled = re.search(r"(\d+) bytes spill stores", report)
        if spilled is None or int(spilled.group(1)) > SPILL_BYTES:
            problems.append(f"{kernel}: ptxas reports {spilled.group(0) if spilled else report[-300:]}")
        registers, cap = int(re.search(r"Used (\d+) registers", report).group(1)), persistent_registers(
            PROGRAMS_PER_SM, compiled[kernel].metadata.num_warps)
        if kernel in STRIP_KERNELS and registers > cap:
            problems.append(f"{kernel}: {registers} registers a thread, where {PROGRAMS_PER_SM} programs an SM "
                            f"fit in {cap}")
    return problems


def main(workers: int = 2) -> int:
    """Each of `workers` forked processes compiles every workers-th variant (a compile takes one core)."""
    _compile_only()
    children = []
    for worker in range(workers - 1):
        pid = os.fork()
        if pid == 0:
            os._exit(_compile_share(worker, workers))
        children.append(pid)
    failed = _compile_share(workers - 1, workers)
    failed += sum(os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1]) for pid in children)
    print(f"{failed} variant(s) failed to compile for {TARGET} with Triton {triton.__version__}")
    problems = []
    for precision in ("ieee", "tf32x3"):  # exact FMAs, and the executor's fp32
        compiled = compiled_layer_kernels(precision)
        problems += [f"{precision}: {problem}" for problem in coalescing_problems(compiled) + spill_problems(compiled)
                     + (loop_problems(compiled) if precision == "tf32x3" else [])]
    problems += elementwise_vector_problems()
    print("\n".join(problems) or "the conv kernels load x along the pixels and w along the output channels, "
          f"and spill at most {SPILL_BYTES} bytes a thread (the persistent ones in "
          f"{PROGRAMS_PER_SM} programs an SM), the layer kernel's tf32x3 product loop at most {LOOP_INSTRUCTIONS} "
          "instructions a tensor-core one; the elementwise kernels move 16-byte vectors along rows")
    return 1 if failed or problems else 0


TENSOR_CORE = re.compile(r"\bHG?MMA\b")


def product_loops(kernel) -> list[tuple[int, int]]:
    """(SASS instructions, tensor-core instructions) of each loop of a compiled kernel that holds tensor-core
    instructions and no such loop inside it (the products' loops: a busy strip runs their instructions in
    turn, so their count bounds its time as much as its loads' latency: 177 a step of a 32 -> 32 layer with
    Triton's tf32x3, results/bench_gpu/h100_a3f8f5c)."""
    with tempfile.NamedTemporaryFile(suffix=".cubin") as cubin:
        cubin.write(kernel.asm["cubin"])
        cubin.flush()
        sass = subprocess.run([os.path.join(os.path.dirname(get_ptxas(TARGET.arch).path), "nvdisasm"), "-c",
                               cubin.name], capture_output=True, text=True, check=True).stdout
    code, labels = [], {}
    for line in sass.splitlines():  # a label names the instruction after it
        label = re.match(r"\s*\.(L_x_\d+):", line)
        if label:
            labels[label.group(1)] = len(code)
        elif re.search(r"/\*[0-9a-f]{4,}\*/\s+[^;]*;", line):
            code.append(line)
    loops = []
    for end, line in enumerate(code):
        target = re.search(r"BRA[^`]*`\(\.(L_x_\d+)\)", line)
        start = labels.get(target.group(1), end + 1) if target else end + 1
        if start <= end and any(TENSOR_CORE.search(op) for op in code[start:end + 1]):
            loops.append((start, end))
    innermost = [(a, b) for a, b in loops if not any(a <= c and d <= b and (c, d) != (a, b) for c, d in loops)]
    return [(b - a + 1, sum(bool(TENSOR_CORE.search(op)) for op in code[a:b + 1])) for a, b in innermost]


LOOP_INSTRUCTIONS = 20  # a tensor-core instruction's share of the layer kernel's tf32x3 product loop: Triton's
                        # tf32x3 in steps of K 16 took 177 for 6 (Triton 3.6), the three-pass dot over K 32 207 for 12


def loop_problems(compiled: dict) -> list[str]:
    """The fused layer kernel's tf32x3 product loop must spend at most LOOP_INSTRUCTIONS SASS instructions a
    tensor-core one (a busy strip's time is mostly those instructions in turn)."""
    loops = product_loops(compiled["_conv_gate_kernel"])
    if len(loops) != 1 or loops[0][0] > LOOP_INSTRUCTIONS * loops[0][1]:
        return [f"_conv_gate_kernel: product loops (SASS instructions, tensor-core ones) {loops}, where one loop of "
                f"at most {LOOP_INSTRUCTIONS} instructions a tensor-core one is wanted"]
    return []


def dependent_launch_problem(name: str, kernel) -> str | None:
    """A kernel launched dependent (launch_pdl) may start while the one before it runs: its PTX must wait
    (griddepcontrol.wait) before its first access to global memory."""
    ptx = kernel.asm["ptx"]
    first_access = re.search(r"\b(?:ld|st|atom|red)\.global", ptx)
    wait = ptx.find("griddepcontrol.wait")
    if not kernel.metadata.launch_pdl:
        return f"{name}: launched without programmatic dependent launch"
    if wait < 0 or (first_access is not None and first_access.start() < wait):
        return f"{name}: its first global access comes before griddepcontrol.wait"
    return None


def _compile_share(worker: int, workers: int) -> int:
    """Compiles this worker's share of the variants; the count that failed (each reported)."""
    failed, compiled, run = 0, [], JITFunction.run

    def keep(self, *args, grid, warmup, **kw):
        compiled.append(run(self, *args, grid=grid, warmup=warmup, **kw))
        return compiled[-1]
    JITFunction.run = keep
    for i, (name, thunk) in enumerate(variants()):
        if i % workers != worker:
            continue
        compiled.clear()
        try:
            thunk()
            problem = next(filter(None, (dependent_launch_problem(name, kernel) for kernel in compiled)), None)
            if problem is not None:
                raise AssertionError(problem)
        except Exception as error:  # report every variant, not just the first
            failed += 1
            print(f"FAILED {name}: {type(error).__name__}: {error}".splitlines()[0][:300], flush=True)
            cause = error.__cause__ or error.__context__
            if cause is not None:
                print(f"    caused by {type(cause).__name__}: {str(cause)[:600]}", flush=True)
    JITFunction.run = run
    return min(failed, 255)


def print_product_loops() -> None:
    _compile_only()
    # (the exact "ieee" products of float32 are FMAs, no tensor cores; float16 x↑'s split product is "ieee")
    for label, precision, dtype in [("tf32x3", "tf32x3", torch.float32), ("tf32", "tf32", torch.float32),
                                    ("fp16", "ieee", torch.float16)]:
        for name, kernel in compiled_layer_kernels(precision, dtype).items():
            if name in CONV_KERNELS:
                print(f"{label:7s} {name:34s} product loops (SASS instructions, tensor-core ones): "
                      f"{product_loops(kernel)}")


if __name__ == "__main__":
    sys.exit(print_product_loops() if sys.argv[1:] == ["--loops"] else main())
