"""A layer in one kernel: masked conv -> nonlinearity increment -> the next sparsifier and its mask, the
fusion of conv epilogue, increment and sparsifier (issue [GPU executor]); `conv_unary`, the same kernel for a
layer with no sparsifier after it (the unary's increment is the result). Per output strip:

    u↑ = conv(x↑, w) at the output pixels x↑'s mask reaches        (masked_conv.py's product, pixel-precise halo;
                                                                    grouped: each output block from its groups')
       [+ a↑ on the tiles a↑'s mask marks                           (a residual Add between conv and unary)]
    v↑ = f(acc + u↑) - f(acc), acc += u↑ if asked                   (when a unary op sits between; else v↑ = u↑)
    y↑, residual, rolling, scale, mask: the sparsifier's rule on v↑ (sparsify.py)
    v↑ and its mask (the reached tiles) stored too, if other nodes read v↑
    [or, with no sparsifier, y↑ = the increment of a·b + c·v by the product rule on the tiles any factor's
     mask marks: a ConvGRU's new state (1 - z)·h + z·n after its candidate layer, v↑ never stored]

A fixed grid of a few programs per SM (capturable in a CUDA graph) walks every strip of output tiles
(LaunchShape: the strip's tiles, warps, programs per SM) and computes which pixels x↑'s mask reaches;
the conv's product, the increment and the rule run on the strips it reaches or a product's factors mark
(with `skip`, the rolling averages of the others decay lazily, sparsify.py; without, on every strip), the
others only clear what the last call left set. No
conv-mask kernel, no work list, u↑ never stored: one launch where the unfused layer takes three or four
(conv mask, conv, [unary,] sparsify), and no full-tensor pass. With pixel lists (`lists=`, LayerLists) a
program takes a block of strips instead: it lists the block's reached pixels, convolves them a chunk at a
time (the tensor cores' rows filled with reached pixels of any of the block's tiles, not a strip's 16
whether reached or not) into u↑, and after a barrier runs each strip's epilogue on u↑ read back.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass

import torch
import triton
import triton.language as tl

from ._common import (KernelInputError, by_column, check_storage, check_tensors, check_tile, edge_bits, launch_options,
                      set_within, tile_offsets, wait_for_previous)
from .elementwise import UNARY_CODES, Factor, product_sum_of, unary_increment_of, unary_increment_with, update_flags
from .masked_conv import (FP32_K_STEPS, PIXEL_LIST_BITS, PROGRAMS_PER_SM, STORAGE, STRIP, _block_tiles,
                          _blocks_reach, _conv_unit, _geometry, _groups, _list_pixels, _listed_pixels, _programs,
                          block_product, block_reach, check_product, check_weights, dot_widths, fed_by, gemm_weights,
                          grouped_product, near_tiles, persistent_registers, tiles_near, weight_strides)
from .sparsify import (GATES, SkipState, clear_strip, finish_scales, gate_and_store, gate_state, gate_with, held_passes,
                       sparsify_scratch)


# The layer kernels' strip on a GPU: bench_gpu (f) on an H100 (the zoo FireFlowNet's step on DVS128 flip,
# 94% of its conv FLOPs skipped) took 0.155 ms at 1, 0.194 at 2, 0.225 at 4, 0.279 at 8 (results/bench_gpu/)
GPU_STRIP = 1


@dataclass(frozen=True)
class LaunchShape:
    """How the layer kernels launch: output tiles a program takes at a time (a strip along a tile row; None:
    GPU_STRIP on a GPU, STRIP in Triton's interpreter, the same results in a quarter of a CPU's time: the
    kernel tests take strips 1, 2 and 4), warps a program, programs per SM of the persistent grid, and the
    conv product's form: its positions' loop, fetch and pipeline stages (flat, window, 3: the fastest on
    an H100 at a 32-channel layer of 128 x 128, results/bench_gpu/h100_10bdcc8, h100_0c4a067; the masked
    conv fetches the marked pixels). `prefetch`: a busy strip reads its accumulator and gate state (residual,
    rolling, stamps) before its product rather than after, so their latency hides under the product's (with
    the 4-warp register cap Triton 3.6's ptxas spills 112-200 bytes a thread so, and on an H100 one busy
    tile took 14.0 us against 12.4 without: results/bench_gpu/h100_a3f8f5c/h_19c5957). `k_step`: the K of
    each float32 tl.dot (LAYER_K_STEPS'). `at_once` below programs_per_sm: a grid larger than the SMs
    hold, run in waves (a busy strip waits for idle programs to end, not for its program's other busy
    strip). `near_from`: the strips a program walks from which each first tests the input tiles under its
    receptive fields (tiles_near; 0: always): on an H200 the test took one busy tile at 260x346 (11 strips a
    program) 25.1 -> 18.5 us and cost 1-2% with many busy, and at 128x128 (2 a program) it cost 2-4% and
    the zoo FireFlowNet's step 0.111 -> 0.115 ms (results/bench_gpu/h200_6d7d934). tools/bench_gpu.py (f)
    and (h) time others."""
    strip: int | None = None
    num_warps: int = 4
    programs_per_sm: int = PROGRAMS_PER_SM
    at_once: int | None = None  # programs an SM the register cap lets run at once (None: programs_per_sm)
    positions: str = "flat"  # the kernel positions' loop (block_product's POSITIONS)
    fetch: str = "window"  # which input pixels the product loads (block_product's FETCH)
    stages: int = 3  # the product loop's pipeline depth (block_product's STAGES)
    block_tiles: int = 8  # with pixel lists (LayerLists): output tiles a program's block (at least a strip)
    chunk: int = 128  # with pixel lists: listed pixels a product takes
    prefetch: bool = False  # a busy strip reads the epilogue's accumulator and gate state before its product
    k_step: int | None = None  # the K of each float32 tl.dot (None: LAYER_K_STEPS')
    near_from: int = 4  # strips a program from which a strip tests tiles_near before its pixel-precise reach

    def __post_init__(self):
        check_product("LaunchShape", self.positions, self.fetch, self.stages)
        if self.at_once is not None and not 1 <= self.at_once <= self.programs_per_sm:
            raise KernelInputError(f"LaunchShape: at_once {self.at_once} (1 to programs_per_sm "
                                   f"{self.programs_per_sm}, or None)")
        if self.k_step is not None and (self.k_step < 16 or self.k_step & (self.k_step - 1)):
            raise KernelInputError(f"LaunchShape: k_step {self.k_step} (a power of two, 16 or more, or None)")
        if self.near_from < 0:
            raise KernelInputError(f"LaunchShape: near_from {self.near_from} (0 or more)")
        if self.chunk < 16 or self.chunk & (self.chunk - 1) or self.block_tiles < 1:
            raise KernelInputError(f"LaunchShape: chunk {self.chunk} (a power of two, 16 or more) and block_tiles "
                                   f"{self.block_tiles} (1 or more)")

    def strip_on(self, device: torch.device) -> int:
        return self.strip or (GPU_STRIP if device.type == "cuda" else STRIP)


LAUNCH = LaunchShape()
# The layer kernels' K steps in float32: a tf32x3 product over a whole 32-channel block (9 steps a 3x3 conv,
# not 18) holds 123 registers, no spill (ptxas, sm_90, Triton 3.6), and took bench (h)'s one busy tile 11.7 ->
# 10.8 us at 128x128 on an H100 (results/bench_gpu/h100_a3f8f5c/ab_33cebce); the masked conv kernels spill
# at 32.
LAYER_K_STEPS = FP32_K_STEPS | {"tf32x3": 32}


def launched_as(shape: LaunchShape):
    """The layer kernels launched in `shape` inside the block (a benchmark's sweep), the default after it."""
    return set_within(sys.modules[__name__], "LAUNCH", shape)


@triton.jit
def _conv_gate_kernel(
    # pointers
    x_ptr, w_ptr, in_mask_ptr, acc_ptr, residual_ptr, rolling_ptr, stamp_ptr, step_ptr, held_ptr, out_ptr, mask_ptr,
    sumsq_ptr, scale_ptr, v_ptr, v_mask_ptr, add_ptr, add_mask_ptr, total_ptr, out2_ptr, mask2_ptr, acc2_ptr,
    # PRODUCT: a·b + c·v↑'s layer (factors' increments, accumulators, masks; v's accumulator), out_ptr its y↑
    pa_ptr, pa_acc_ptr, pa_mask_ptr, pb_ptr, pb_acc_ptr, pb_mask_ptr, pc_ptr, pc_acc_ptr, pc_mask_ptr, pd_acc_ptr,
    pa_sign, pb_sign, pc_sign,
    # LISTED: the block's pixel list, each tile's reached pixels (bits), each input block's reach, u↑ (float32)
    work_ptr, bits_ptr, reach_ptr, u_ptr,
    # sizes (PAIRED: w's first SPLIT channel blocks make out_ptr's FIRST channels, the rest out2_ptr's)
    N, C, H, W, M, HO, WO, CB, ITH, ITW, OCB, OTH, OTW, OTS, SPLIT, FIRST, CG, MG,
    # geometry, weight strides
    SH, SW, PT, PL, DH, DW, WS_C, WS_G, WS_M, WS_KH, WS_KW,
    # rule
    threshold, rolling_weight, alpha,
    # meta
    KH: tl.constexpr, KW: tl.constexpr, TILE_H: tl.constexpr, TILE_W: tl.constexpr, CHANNELS: tl.constexpr,
    BLOCK_K: tl.constexpr, K_STEP: tl.constexpr, BLOCK_C: tl.constexpr, TRANSPOSED: tl.constexpr,
    PRECISION: tl.constexpr, STRIP: tl.constexpr, TILE_GATE: tl.constexpr, TF32: tl.constexpr, UNARY: tl.constexpr,
    UPDATE_ACC: tl.constexpr, STORE_V: tl.constexpr, EVERY_STRIP: tl.constexpr, ADD: tl.constexpr, GATE: tl.constexpr, TOTAL: tl.constexpr,
    PAIRED: tl.constexpr, PRODUCT: tl.constexpr, UPDATE_PA: tl.constexpr, UPDATE_PB: tl.constexpr,
    UPDATE_PC: tl.constexpr, UPDATE_PD: tl.constexpr, GROUPED: tl.constexpr, POSITIONS: tl.constexpr,
    FETCH: tl.constexpr, STAGES: tl.constexpr, LISTED: tl.constexpr, BLOCK_S: tl.constexpr, CHUNK: tl.constexpr,
    PREFETCH: tl.constexpr, NEAR_H: tl.constexpr, NEAR_W: tl.constexpr, PDL: tl.constexpr,
):
    wait_for_previous(PDL)
    # program (i, output channel block): strips i, i + programs, ... of (batch, tile row, STRIP tile columns);
    # LISTED: strips i * BLOCK_S.. (a block), whose reached pixels it lists and convolves CHUNK at a time
    # first, into u↑, then reads back (after a barrier: u↑ never leaves the L2) for each strip's epilogue
    ocb = tl.program_id(1)
    p = tl.arange(0, TILE_H * STRIP * TILE_W)  # a strip's pixels, row-major
    j = tl.arange(0, BLOCK_C)
    m = ocb * CHANNELS + j
    m_ok = (j < CHANNELS) & (m < M)
    out_block, out_channels, out_blocks = ocb, M, OCB  # of the output this program writes
    if PAIRED:  # two layers of one input in one launch
        if ocb >= SPLIT:
            out_ptr, mask_ptr, acc_ptr = out2_ptr, mask2_ptr, acc2_ptr
            out_block, out_channels, out_blocks = ocb - SPLIT, M - SPLIT * CHANNELS, OCB - SPLIT
        else:
            out_channels, out_blocks = FIRST, SPLIT
    if LISTED:
        first = tl.program_id(0) * BLOCK_S
        last, stride = tl.minimum(first + BLOCK_S, N * OTH * OTS), 1
        _conv_listed(x_ptr, w_ptr, in_mask_ptr, work_ptr, bits_ptr, reach_ptr, u_ptr, ocb, m, m_ok, C, H, W, M, HO,
                     WO, CB, ITH, ITW, OCB, OTH, OTW, OTS, N * OTH * OTS, SH, SW, PT, PL, DH, DW, WS_C, WS_M, WS_KH,
                     WS_KW, KH, KW, TILE_H, TILE_W, CHANNELS, BLOCK_K, K_STEP, BLOCK_C, TRANSPOSED, PRECISION, STRIP,
                     BLOCK_S, CHUNK, POSITIONS, FETCH, STAGES)
    else:
        first, last, stride = tl.program_id(0), N * OTH * OTS, tl.num_programs(0)
    # a program's strips come in batch-row order: one atomic per row it visits for the row's sum of squares
    row = first // (OTH * OTS)
    row_sum = 0.0
    step = tl.load(step_ptr)
    for s in range(first, last, stride):
        ts = s % OTS
        th = (s // OTS) % OTH
        n = s // (OTS * OTH)
        oy = th * TILE_H + p // (TILE_W * STRIP)
        ox = ts * TILE_W * STRIP + p % (TILE_W * STRIP)
        pixel_inside = (oy < HO) & (ox < WO)
        offsets, inside, tw = tile_offsets(n, out_block, th, ts, out_channels, HO, WO, TILE_H, TILE_W, BLOCK_C,
                                           CHANNELS, STRIP)
        units = ((n * out_blocks + out_block) * OTH + th) * OTW + tw
        # the strip's mask words first, beside the reach: an idle strip's loads in one round trip, not in turn
        last_mask = tl.load(mask_ptr + units, mask=tw < OTW, other=0)
        if STORE_V:
            last_v_mask = tl.load(v_mask_ptr + units, mask=tw < OTW, other=0)
        if ADD:
            added = tl.load(add_mask_ptr + units, mask=tw < OTW, other=0)
        if GATE and TILE_GATE:
            held = held_passes(held_ptr, units, tw < OTW, threshold * tl.load(scale_ptr + n))
        if PRODUCT:  # y↑ is also non-zero where another factor moves
            moved = (tl.load(pa_mask_ptr + units, mask=tw < OTW, other=0) | tl.load(pb_mask_ptr + units, mask=tw < OTW, other=0)
                     | tl.load(pc_mask_ptr + units, mask=tw < OTW, other=0))
        if LISTED:  # the strip's reached pixels (their tiles' bits) and their u↑
            bits = tl.load(bits_ptr + s * STRIP + p % (TILE_W * STRIP) // TILE_W, mask=pixel_inside, other=0)
            reached = (bits >> ((oy % TILE_H) * TILE_W + ox % TILE_W)) & 1
            product = tl.load(u_ptr + ((n * M + m[None, :]) * HO + oy[:, None]) * WO + ox[:, None],
                              mask=(reached != 0)[:, None] & m_ok[None, :], other=0.0)
        else:  # (PREFETCH: the reach alone here, the product once the epilogue's reads are on their way)
            reached, product = _strip_conv(x_ptr, w_ptr, in_mask_ptr, n, oy, ox, th * TILE_H, ts * TILE_W * STRIP,
                                           pixel_inside, m, m_ok, ocb, C, H, W, M, CB, ITH, ITW, CG, MG, SH, SW, PT,
                                           PL, DH, DW, WS_C, WS_G, WS_M, WS_KH, WS_KW, KH, KW, TILE_H, TILE_W,
                                           CHANNELS, BLOCK_K, K_STEP, BLOCK_C, STRIP, TRANSPOSED, PRECISION, GROUPED,
                                           POSITIONS, FETCH, STAGES, not PREFETCH, NEAR_H, NEAR_W)
        if GATE and n != row:
            if row_sum != 0.0:  # (an idle program adds nothing: no same-address atomic)
                tl.atomic_add(sumsq_ptr + row, row_sum)
            row = n
            row_sum = 0.0
        busy = tl.max(reached, axis=0) + EVERY_STRIP
        if ADD:
            busy += tl.max((added != 0).to(tl.int32), axis=0)
        if GATE and TILE_GATE:
            busy += held
        if PRODUCT:
            busy += tl.max((moved != 0).to(tl.int32), axis=0)
        if busy > 0:
            if PREFETCH:  # the epilogue's reads first, their latency under the product's (strips only)
                if UNARY >= 0:
                    acc = tl.load(acc_ptr + offsets, mask=inside, other=0.0)
                if GATE:
                    residual, rolling, stamps, k = gate_state(n, offsets, inside, units, tw < OTW, residual_ptr,
                                                              rolling_ptr, stamp_ptr, scale_ptr, threshold)
                reached, product = _strip_conv(x_ptr, w_ptr, in_mask_ptr, n, oy, ox, th * TILE_H,
                                               ts * TILE_W * STRIP, pixel_inside, m, m_ok, ocb, C, H, W, M, CB, ITH,
                                               ITW, CG, MG, SH, SW, PT, PL, DH, DW, WS_C, WS_G, WS_M, WS_KH, WS_KW, KH,
                                               KW, TILE_H, TILE_W, CHANNELS, BLOCK_K, K_STEP, BLOCK_C, STRIP,
                                               TRANSPOSED, PRECISION, GROUPED, POSITIONS, FETCH, STAGES, True, NEAR_H,
                                               NEAR_W)
            # to the sparsifier's layout: (channels, tile row pixel, column of the strip)
            u = tl.permute(tl.reshape(product, (TILE_H, STRIP * TILE_W, BLOCK_C)), (2, 0, 1))
            on = tl.reshape(reached, (TILE_H, STRIP * TILE_W))[None, :, :] != 0
            v_mask = edge_bits(inside & on, TILE_H, TILE_W)
            if ADD:  # the Add's increment and mask (the OR), as the binary kernel would give them
                marked = by_column(added != 0, TILE_W)
                u += tl.load(add_ptr + offsets, mask=inside & marked, other=0.0)
                on = on | marked
                v_mask = v_mask | added
            if UNARY >= 0 and PREFETCH:
                v = unary_increment_with(u, acc, acc_ptr, offsets, inside & on, alpha, UNARY, UPDATE_ACC)
            elif UNARY >= 0:
                v = unary_increment_of(u, acc_ptr, offsets, inside & on, alpha, UNARY, UPDATE_ACC)
            else:
                v = tl.where(inside, u, 0.0)
            if STORE_V:  # the unary's increment and mask, as its own kernel would give them to its other readers
                tl.store(v_ptr + offsets, v, mask=inside)
                tl.store(v_mask_ptr + units, v_mask, mask=tw < OTW)
            if GATE and PREFETCH:
                row_sum += gate_with(v, residual, rolling, stamps, k, offsets, inside, units, tw < OTW, residual_ptr,
                                     rolling_ptr, stamp_ptr, step, held_ptr, out_ptr, mask_ptr, rolling_weight, TILE_H,
                                     TILE_W, TILE_GATE, TF32)
            elif GATE:
                row_sum += gate_and_store(v, n, offsets, inside, units, tw < OTW, residual_ptr, rolling_ptr,
                                          stamp_ptr, step, held_ptr, out_ptr, mask_ptr, scale_ptr, threshold,
                                          rolling_weight, TILE_H, TILE_W, TILE_GATE, TF32)
            elif PRODUCT:  # v↑ is the factor d of y = a·b + c·d (product_sum_increment's rule), y↑ what it gives
                v_mask = v_mask | moved
                on = inside & by_column(v_mask != 0, TILE_W)
                v = product_sum_of(pa_ptr, pa_acc_ptr, pa_sign, pb_ptr, pb_acc_ptr, pb_sign, pc_ptr, pc_acc_ptr, pc_sign,
                                   v, pd_acc_ptr, offsets, on, UPDATE_PA, UPDATE_PB, UPDATE_PC, UPDATE_PD)
                tl.store(out_ptr + offsets, v, mask=inside)
                tl.store(mask_ptr + units, v_mask, mask=tw < OTW)
            else:  # no sparsifier after the layer: v↑ and its mask are what it gives
                tl.store(out_ptr + offsets, v, mask=inside)
                tl.store(mask_ptr + units, v_mask, mask=tw < OTW)
            if TOTAL:  # a graph output's sum of its increments
                total = tl.load(total_ptr + offsets, mask=inside, other=0.0)
                tl.store(total_ptr + offsets, total + v, mask=inside)
        else:  # reached nowhere (and nothing held to emit): v↑ = 0, and the rule leaves all but y↑ as it is
            clear_strip(out_ptr, offsets, inside, mask_ptr, units, tw < OTW, last_mask)
            if STORE_V:
                clear_strip(v_ptr, offsets, inside, v_mask_ptr, units, tw < OTW, last_v_mask)
    if GATE and row_sum != 0.0:
        tl.atomic_add(sumsq_ptr + row, row_sum)


@triton.jit
def _strip_conv(x_ptr, w_ptr, in_mask_ptr, n, oy, ox, oy0, ox0, pixel_inside, m, m_ok, ocb, C, H, W, M, CB, ITH, ITW,
                CG, MG, SH, SW, PT, PL, DH, DW, WS_C, WS_G, WS_M, WS_KH, WS_KW, KH: tl.constexpr, KW: tl.constexpr,
                TILE_H: tl.constexpr, TILE_W: tl.constexpr, CHANNELS: tl.constexpr, BLOCK_K: tl.constexpr,
                K_STEP: tl.constexpr, BLOCK_C: tl.constexpr, STRIP: tl.constexpr, TRANSPOSED: tl.constexpr,
                PRECISION: tl.constexpr, GROUPED: tl.constexpr, POSITIONS: tl.constexpr, FETCH: tl.constexpr,
                STAGES: tl.constexpr, COMPUTE: tl.constexpr, NEAR_H: tl.constexpr, NEAR_W: tl.constexpr):
    """A strip's reached pixels (which of them x↑'s mask reaches) and, if COMPUTE, the conv's product there
    (pixels, output channels); else zeros. (oy0, ox0): the strip's first output pixel; NEAR_H > 0: each
    input block's pixel-precise reach only where tiles_near finds a marked tile."""
    product = tl.zeros((TILE_H * STRIP * TILE_W, BLOCK_C), tl.float32)
    reached = tl.zeros((TILE_H * STRIP * TILE_W,), tl.int32)
    if GROUPED:  # the input blocks that feed this output block
        lo, hi = fed_by(ocb, M, CG, MG, CHANNELS)
    else:
        lo, hi = 0, CB - 1
    for cb in range(lo, hi + 1):  # a block that reaches no pixel of the strip loads nothing
        near = 1
        if NEAR_H > 0:
            near = tiles_near(in_mask_ptr, n, cb, CB, ITH, ITW, oy0, ox0, H, W, SH, SW, PT, PL, DH, DW, KH, KW, TILE_H,
                              TILE_W, TILE_H, STRIP * TILE_W, NEAR_H, NEAR_W)
        block = tl.zeros_like(reached)
        if near != 0:
            block = block_reach(in_mask_ptr, n, cb, oy, ox, pixel_inside, H, W, CB, ITH, ITW, SH, SW, PT, PL, DH, DW,
                                KH, KW, TILE_H, TILE_W, TRANSPOSED)
        if tl.max(block, axis=0) != 0:
            reached = reached | block
            if COMPUTE and not GROUPED:
                product = block_product(product, x_ptr, w_ptr, in_mask_ptr, n, cb, oy, ox, pixel_inside, m, m_ok, C, H,
                                        W, M, CB, ITH, ITW, SH, SW, PT, PL, DH, DW, WS_C, WS_M, WS_KH, WS_KW, KH, KW,
                                        TILE_H, TILE_W, CHANNELS, BLOCK_K, K_STEP, TRANSPOSED, PRECISION, POSITIONS,
                                        FETCH, STAGES, False)
    if COMPUTE and GROUPED and tl.max(reached, axis=0) != 0:  # each output's group channels (no tl.dot)
        product = grouped_product(product, x_ptr, w_ptr, in_mask_ptr, n, oy, ox, pixel_inside, m, m_ok, C, H, W, CB,
                                  ITH, ITW, CG, MG, SH, SW, PT, PL, DH, DW, WS_C, WS_G, WS_M, WS_KH, WS_KW, KH, KW,
                                  TILE_H, TILE_W, CHANNELS, TRANSPOSED, False)
    return reached, product


@triton.jit
def _conv_listed(x_ptr, w_ptr, in_mask_ptr, work_ptr, bits_ptr, reach_ptr, u_ptr, ocb, m, m_ok, C, H, W, M, HO, WO,
                 CB, ITH, ITW, OCB, OTH, OTW, OTS, STRIPS, SH, SW, PT, PL, DH, DW, WS_C, WS_M, WS_KH, WS_KW,
                 KH: tl.constexpr, KW: tl.constexpr, TILE_H: tl.constexpr, TILE_W: tl.constexpr, CHANNELS: tl.constexpr,
                 BLOCK_K: tl.constexpr, K_STEP: tl.constexpr, BLOCK_C: tl.constexpr, TRANSPOSED: tl.constexpr,
                 PRECISION: tl.constexpr, STRIP: tl.constexpr, BLOCK_S: tl.constexpr, CHUNK: tl.constexpr,
                 POSITIONS: tl.constexpr, FETCH: tl.constexpr, STAGES: tl.constexpr):
    """A LISTED layer program's block: the pixels x↑'s mask reaches (each tile's as bits, `bits`), listed in
    the program's own slots of `work` and convolved CHUNK at a time into u↑ (float32 (N, M, HO, WO)), with a
    barrier after the list and after u↑ (every output block's program of a block writes the same list)."""
    n, th, tw, tile_ok, oy, ox, inside = _block_tiles(HO, WO, OTH, OTW, STRIPS, TILE_H, TILE_W, STRIP, BLOCK_S)
    reached = _blocks_reach(in_mask_ptr, reach_ptr, 0, CB - 1, n, th, tw, tile_ok, oy, ox, inside, H, W, CB, ITH, ITW,
                            OTH, OTW, SH, SW, PT, PL, DH, DW, KH, KW, TILE_H, TILE_W, TRANSPOSED)
    listed = _list_pixels(bits_ptr, work_ptr, work_ptr, reached, tile_ok, TILE_H, TILE_W, BLOCK_S * STRIP, True, False)
    tl.debug_barrier()  # (the list's stores seen by every thread of the program)
    slots = work_ptr + tl.program_id(0) * BLOCK_S * STRIP * TILE_H * TILE_W
    c = tl.arange(0, CHUNK)
    for i in range(0, tl.cdiv(listed, CHUNK)):
        entry, image, py, px, exists = _listed_pixels(slots, i * CHUNK + c, listed, OTH, OTS, TILE_H, TILE_W, STRIP)
        _conv_unit(x_ptr, w_ptr, u_ptr, in_mask_ptr, in_mask_ptr, reach_ptr, entry, image, py, px, exists, ocb, m,
                   m_ok, C, H, W, M, CB, ITH, ITW, OCB, OTH, OTW, C, M, SH, SW, PT, PL, DH, DW, WS_C, 0, WS_M, WS_KH,
                   WS_KW, M * HO * WO, HO * WO, WO, 1, KH, KW, TILE_H, TILE_W, CHANNELS, BLOCK_K, K_STEP, BLOCK_C,
                   TRANSPOSED, PRECISION, CHUNK, False, POSITIONS, FETCH, STAGES, False)
    tl.debug_barrier()  # (u↑ seen by every thread)


def conv_gate(x: torch.Tensor, w: torch.Tensor, in_mask: torch.Tensor, out_shape, attrs, tile,
              residual: torch.Tensor, rolling: torch.Tensor, scale: torch.Tensor, threshold: float, rolling_weight: float,
              unary=None, transposed: bool = False, precision: str = "ieee", gate: str = "element",
              out: torch.Tensor | None = None, mask: torch.Tensor | None = None, scratch=None, keep=None,
              skip=None, add=None, lists: LayerLists | None = None, finish: bool = True, tf32: bool = False):
    """The sparsifier's (y↑, mask) of f's increment of conv(x↑, w) (no bias), in one pass; residual, rolling
    and scale (the sparsifier's, of `out_shape`) change in place as sparsify's do. x↑ and w as masked_conv
    takes them (x's storage dtype, w (M, C, KH, KW) or (C, M, KH, KW) transposed, `in_mask` x↑'s tile mask);
    `unary` = (op, acc, alpha, update): f and the conv output's accumulator (float32, updated in place if
    `update`), or None for y↑ = the sparsified conv increment; `gate`, `out`, `mask`, `scratch` as sparsify's;
    `keep` = (v↑ float32 of `out_shape`, its mask int32): buffers that also receive the unary's increment
    and mask (the reached tiles, as unary_increment's) for other readers of v↑. `skip` as sparsify's: a
    strip the conv reaches nowhere is then skipped (`out`, `mask` and `keep` the previous call's). `add` =
    (a↑ float32 of `out_shape`, its mask): a residual Add's other increment, added to the conv's before f.
    x↑ is zero where `in_mask` leaves a pixel unmarked (every kernel's output is): the layer kernels' default
    fetch loads the whole receptive field of a reached strip (`LaunchShape(fetch="marked")` loads only the
    marked pixels, for a mask that marks less than x↑ holds). `lists` (LayerLists.allocate, group 1): the
    conv on pixel lists, a block of LaunchShape.block_tiles tiles a program. `finish` and `tf32` as sparsify's."""
    if gate not in GATES:
        raise KernelInputError(f"conv_gate: gate '{gate}'; the kernel's gates: {', '.join(GATES)}")
    n = x.shape[0]
    check_tensors("conv_gate", residual=residual, rolling=rolling, shape=out_shape)
    check_tensors("conv_gate", scale=scale, shape=(n,))
    out = torch.zeros(out_shape, device=x.device) if out is None else out
    check_storage("conv_gate", out, tf32)
    sumsq = sparsify_scratch(x.device, n) if scratch is None else scratch
    check_tensors("conv_gate", dtype=torch.float64, sumsq=sumsq, shape=(n,))
    lazy = SkipState.checked("conv_gate", skip, tile.grid(out_shape), x.device)
    result = _launch("conv_gate", x, w, in_mask, out_shape, attrs, tile, unary, transposed, precision, out, mask,
                     rule=(residual, rolling, scale, float(threshold), float(rolling_weight), gate, sumsq, lazy, tf32),
                     keep=keep, every_strip=skip is None, add=add, lists=lists)
    if finish:
        finish_scales(sumsq[None], scale[None], lazy.step, out[0].numel(), rolling_weight)
    return result


def conv_unary(x: torch.Tensor, w: torch.Tensor, in_mask: torch.Tensor, out_shape, attrs, tile, unary,
               transposed: bool = False, precision: str = "ieee", out: torch.Tensor | None = None,
               mask: torch.Tensor | None = None, total: torch.Tensor | None = None, add=None, paired=None,
               product: tuple[Factor, Factor, Factor, Factor] | None = None, lists: LayerLists | None = None):
    """A layer with no sparsifier after it (a graph output's: conv -> Tanh -> flow): (v↑, its mask), f's
    increment of conv(x↑, w) on the tiles the conv reaches, as masked_conv then unary_increment give them, in
    one pass; x↑, w, in_mask, `unary` as conv_gate's (None: v↑ is the conv's increment). The strips the conv
    reaches nowhere are skipped (`out` and `mask` are then the previous call's, cleared where that mask was
    set). `total` (float32 of `out_shape`): the output's sum of its increments, v↑ added in the same pass;
    `add` as conv_gate's. `paired` = (out2, mask2, acc2): a second layer on the same x↑ in the same launch
    (a ConvGRU's update and reset gates): w (not transposed) is `paired_weights` of both layers' (the first
    out_shape[1] output channels for `out`, the rest for out2, float32 (N, M2, HO, WO)), through the same
    unary op (acc2 the second's accumulator, updated if the first's is); no total nor add. `product` = four
    Factors a, b, c, d: the layer's v↑ is d's increment (d.inc and d.mask are not read), and the result is
    y↑ = the increment of a·b + c·d and its mask (the OR of the factors'), as product_sum_increment gives it
    after this layer's kernel (`total` then y's sum); v↑ is not stored. `lists` as conv_gate's (paired: u↑
    of both layers' outputs, w's)."""
    if unary is None and total is None and add is None:
        raise KernelInputError("conv_unary: no unary op, output sum nor Add given (a conv alone is masked_conv)")
    out = torch.zeros(out_shape, device=x.device) if out is None else out
    check_tensors("conv_unary", out=out, total=total, shape=out_shape)
    if product is not None:
        if unary is None or add is not None or paired is not None:
            raise KernelInputError("conv_unary: a product needs a unary op, and no Add nor paired layer")
        if any(f.unary is not None for f in product):
            raise KernelInputError("conv_unary: a product's factors take no unary op here (product_sum_increment's do)")
        for i, f in enumerate(product):
            check_tensors("conv_unary", **{f"factor {i} acc": f.acc}, **({f"factor {i} inc": f.inc} if i < 3 else {}),
                          shape=out_shape)
            if i < 3:
                check_tensors("conv_unary", dtype=torch.int32, **{f"factor {i} mask": f.mask}, shape=tile.grid(out_shape))
    if paired is not None:
        out2, mask2, acc2 = paired
        second = (out_shape[0], w.shape[0] - _padded(out_shape[1], tile), *out_shape[2:])
        if unary is None or total is not None or add is not None or transposed:
            raise KernelInputError("conv_unary: a paired layer needs a unary op, no total nor Add, and a conv that is "
                                   "not transposed")
        check_tensors("conv_unary", out2=out2, acc2=acc2, shape=second)
        check_tensors("conv_unary", dtype=torch.int32, mask2=mask2, shape=tile.grid(second))
    return _launch("conv_unary", x, w, in_mask, out_shape, attrs, tile, unary, transposed, precision, out, mask,
                   add=add, total=total, paired=paired, product=product, lists=lists)


def _launch(kernel, x, w, in_mask, out_shape, attrs, tile, unary, transposed, precision, out, mask, rule=None,
            keep=None, every_strip=False, add=None, total=None, paired=None, product=None, lists=None):
    """Checks what both launchers take and runs the kernel: with the sparsifier's `rule` = (residual,
    rolling, scale, threshold, rolling weight, gate, sum-of-squares scratch, SkipState), or
    none (out, mask are v↑'s); `paired` (checked by conv_unary): the second layer's (out2, mask2, acc2),
    w's output channels after out_shape[1]."""
    if x.dtype not in STORAGE:
        raise KernelInputError(f"{kernel}: 'x' is {x.dtype}; storage dtypes: {', '.join(map(str, STORAGE))}")
    check_tile(kernel, tile)
    check_tensors(kernel, dtype=x.dtype, x=x)
    check_weights(kernel, w, x)
    n, c, h, wd = x.shape
    group = attrs.get("group", 1)
    if paired and group != 1:
        raise KernelInputError(f"{kernel}: a paired layer takes convs of group 1 (got group {group})")
    m = w.shape[1] * group if transposed else w.shape[0]
    first = m - paired[0].shape[1] if paired else m  # the output channels of `out` (paired: and its padding)
    if (w.shape[0] if transposed else w.shape[1] * group) != c or \
            (n, first) != (out_shape[0], _padded(out_shape[1], tile) if paired else out_shape[1]):
        raise KernelInputError(f"{kernel}: weights {tuple(w.shape)} do not take {c} input channels to output "
                               f"{tuple(out_shape)} in {group} group{'s' if group > 1 else ''}")
    group, cg, mg = _groups(attrs, c, m, kernel)
    check_tensors(kernel, dtype=torch.int32, in_mask=in_mask, shape=tile.grid(x.shape))
    op, acc, alpha, update = unary or ("", out, 0.0, False)
    if unary is not None:
        if op not in UNARY_CODES:
            raise KernelInputError(f"{kernel}: a fused {op} has no kernel; kernels: {sorted(UNARY_CODES)}")
        check_tensors(kernel, acc=acc, shape=out_shape)
    check_tensors(kernel, dtype=out.dtype, out=out, shape=out_shape)
    grid_shape = tile.grid(out_shape)
    mask = torch.zeros(grid_shape, dtype=torch.int32, device=x.device) if mask is None else mask
    check_tensors(kernel, dtype=torch.int32, mask=mask, shape=grid_shape)
    gated = rule is not None
    if not gated:  # stand-ins the kernel does not read (none allocated: a captured step would launch a fill)
        rule = (out, out, out, 0.0, 0.0, "element", out, SkipState(mask, mask, out), False)
    residual, rolling, scale, threshold, rolling_weight, gate, sumsq, lazy, tf32 = rule
    addend, add_mask = add or (out, mask)
    if add is not None:
        check_tensors(kernel, addend=addend, shape=out_shape)
        check_tensors(kernel, dtype=torch.int32, add_mask=add_mask, shape=grid_shape)
    v, v_mask = keep or (out, mask)
    if keep is not None:
        check_tensors(kernel, v=v, shape=out_shape)
        check_tensors(kernel, dtype=torch.int32, v_mask=v_mask, shape=grid_shape)
    _, cb, ith, itw = in_mask.shape
    out2, mask2, acc2 = paired or (out, mask, out)  # (stand-ins the kernel does not read)
    fa, fb, fc, fd = product or [Factor(out, out, mask)] * 4  # (stand-ins too)
    flags = update_flags(product) if product else [False] * 4
    _, ocb, oth, otw = grid_shape
    split, ocb = ocb, ocb + (mask2.shape[1] if paired else 0)
    strip = LAUNCH.strip_on(x.device)
    ots = triton.cdiv(otw, strip)
    block_s, listed, strips = max(1, LAUNCH.block_tiles // strip), lists is not None, n * oth * ots
    if listed:
        if group > 1:
            raise KernelInputError(f"{kernel}: pixel lists take a conv of group 1 (got group {group})")
        lists.check(kernel, x.shape, (n, m, *out_shape[2:]), tile, strip)
        programs, registers = triton.cdiv(strips, block_s), None
    else:
        programs = min(strips, _programs(x.device, LAUNCH.programs_per_sm))
        registers = persistent_registers(LAUNCH.at_once or LAUNCH.programs_per_sm, LAUNCH.num_warps)
        lists = LayerLists(mask, mask, mask, out)  # (stand-ins the kernel does not read)
    k_steps = {precision: LAUNCH.k_step} if LAUNCH.k_step else LAYER_K_STEPS
    near = (0, 0)  # (no coarse test: each program walks few strips)
    if strips >= LAUNCH.near_from * programs:
        near = near_tiles(tile, strip, w.shape[2:], attrs["strides"], attrs["dilations"], transposed)
    _conv_gate_kernel[(programs, ocb)](
        x, w, in_mask, acc, residual, rolling, lazy.stamps, lazy.step, lazy.held, out, mask, sumsq, scale, v,
        v_mask, addend, add_mask, out if total is None else total, out2, mask2, acc2,
        *(t for f in (fa, fb, fc) for t in (f.inc, f.acc, f.mask)), fd.acc, *(float(f.sign) for f in (fa, fb, fc)),
        lists.work, lists.bits, lists.reach, lists.u,
        n, c, h, wd, m, out_shape[2], out_shape[3], cb, ith, itw, ocb, oth, otw, ots, split,
        out_shape[1], cg, mg,
        *_geometry(attrs, kernel), *weight_strides(w, transposed, cg, mg), threshold, rolling_weight,
        float(alpha),
        KH=w.shape[2], KW=w.shape[3], TILE_H=tile.height, TILE_W=tile.width, CHANNELS=tile.channels,
        **dot_widths(tile.channels, c, x.dtype, precision, k_steps),
        BLOCK_C=max(16, triton.next_power_of_2(tile.channels)), TRANSPOSED=transposed, PRECISION=precision,
        STRIP=strip, TILE_GATE=gate == "tile", TF32=bool(tf32), UNARY=UNARY_CODES.get(op, -1), UPDATE_ACC=bool(update),
        STORE_V=keep is not None, EVERY_STRIP=int(every_strip), ADD=add is not None, GATE=gated,
        TOTAL=total is not None, PAIRED=paired is not None, PRODUCT=product is not None, UPDATE_PA=flags[0],
        UPDATE_PB=flags[1], UPDATE_PC=flags[2], UPDATE_PD=flags[3], GROUPED=group > 1,
        POSITIONS=LAUNCH.positions, FETCH=LAUNCH.fetch, STAGES=LAUNCH.stages, LISTED=listed,
        BLOCK_S=block_s, CHUNK=LAUNCH.chunk, PREFETCH=LAUNCH.prefetch and not listed,
        NEAR_H=near[0], NEAR_W=near[1], num_warps=LAUNCH.num_warps,
        maxnreg=registers,
        **launch_options(x.device),
    )
    return out, mask


@dataclass
class LayerLists:
    """What a layer kernel on pixel lists keeps, allocated once (`lists=` of conv_gate and conv_unary): each
    program's block of output tiles lists the pixels x↑'s mask reaches, convolves them a chunk at a time
    into `u` and runs the epilogue on its strips from there (the strips' loop computes no product, and a
    block's reached pixels fill the tensor cores' rows whatever tiles they lie in)."""
    work: torch.Tensor  # int32 (slots,): the listed pixels, a program's from the slot of its block's first pixel
    bits: torch.Tensor  # int32 (tiles,): each output tile's reached pixels as bits (PIXEL_LIST_BITS)
    reach: torch.Tensor  # int32 (N, CB, OTH, OTW): 1 where input channel block cb reaches the output tile
    u: torch.Tensor  # float32 (N, M, HO, WO), M the conv's outputs (a paired layer's both): the conv's u↑

    @classmethod
    def allocate(cls, in_shape, conv_shape, tile, device="cpu"):
        """For a conv from `in_shape` to `conv_shape` (N, all its outputs, HO, WO), in strips up to 16 tiles."""
        if tile.height * tile.width > PIXEL_LIST_BITS:
            raise KernelInputError(f"LayerLists: pixel lists keep a tile's pixels in {PIXEL_LIST_BITS} bits; a "
                                   f"{tile.height}x{tile.width} tile has {tile.height * tile.width}")
        n, _, oth, otw = tile.grid(conv_shape)
        tiles = n * oth * triton.cdiv(otw, LIST_STRIPS) * LIST_STRIPS
        grid = dict(dtype=torch.int32, device=device)
        return cls(torch.zeros(tiles * tile.height * tile.width, **grid), torch.zeros(tiles, **grid),
                   torch.zeros((n, tile.grid(in_shape)[1], oth, otw), **grid),
                   torch.zeros(conv_shape, dtype=torch.float32, device=device))

    def check(self, kernel, in_shape, conv_shape, tile, strip):
        n, _, oth, otw = tile.grid(conv_shape)
        if (strip > LIST_STRIPS or tuple(self.u.shape) != tuple(conv_shape) or self.u.dtype != torch.float32
                or tuple(self.reach.shape) != (n, tile.grid(in_shape)[1], oth, otw)):
            raise KernelInputError(f"{kernel}: pixel lists for u {tuple(self.u.shape)} and reach "
                                   f"{tuple(self.reach.shape)}; the conv needs float32 {tuple(conv_shape)} and "
                                   f"{tile.grid(in_shape)[1]} input blocks, in strips up to {LIST_STRIPS} tiles "
                                   f"(got {strip})")


LIST_STRIPS = 16  # the longest strip LayerLists take


def paired_weights(w: torch.Tensor, w2: torch.Tensor, tile) -> torch.Tensor:
    """Two layers' conv weights (M, C, KH, KW) and (M2, C, KH, KW) as conv_unary's `paired` takes them: w's
    output channels padded with zeros to a multiple of the tile's channel block (so that no block straddles
    both layers), then w2's; in gemm_weights' layout."""
    padding = w.new_zeros((_padded(w.shape[0], tile) - w.shape[0], *w.shape[1:]))
    return gemm_weights(torch.cat([w, padding, w2]))


def _padded(channels: int, tile) -> int:
    return triton.cdiv(channels, tile.channels) * tile.channels
