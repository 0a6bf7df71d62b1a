"""Masked tile convolution (and transposed convolution) of an increment, driven by its tile mask.

Two kernels, or one (the NumPy specification is `masked_conv` / `masked_conv_transpose` in
runtime/executors/numpy_incremental.py):
- `_conv_mask_kernel`, a block of output tiles per program, reads only the input mask: a pixel may be
  non-zero where its row and column bits are set; an output pixel is reached when its receptive field meets
  such a pixel (pixel-precise halo). It writes the output mask (edge bits of the reached pixels, the same for
  every output channel block), per (input channel block, output tile) whether the block reaches the tile,
  and a device-side list of the units the conv must visit: strips of STRIP output tiles, or output pixels.
- `_masked_conv_kernel`, an implicit GEMM (`tl.dot`) per strip (or block of listed pixels) x output-channel
  block, on a fixed grid of a few programs per SM that walk that list (so the grid fits a CUDA graph, and its
  idle cost follows the activity, not the image size): a reached unit loops over the input channel blocks
  that reach it and, for each kernel position, loads only the marked pixels (conditioned fetch); a unit
  listed only because the previous call wrote it stores zeros. Pixel lists compute only the pixels a halo
  reaches: a 3x3 conv of one active 4x4 tile reaches 36 pixels, in 9 tiles (144 pixels) or 3 strips of 4.
- `_reach_conv_kernel`, both in one launch (pixel lists, group 1; `masked_conv(one_kernel=True)`): a program
  computes its block's reach, lists the block's pixels in its own part of the work list, and after a
  barrier convolves them, so no second launch, no shared count and no idle pass of a persistent grid.
The transposed convolution gathers: output o takes input i = (o + pad - k * dilation) / stride where that
divides. A grouped (or depthwise) conv gives each output channel block the mask of the input blocks of its
groups (`fed_by`), and its conv program, one output block, sums each output's group channels without
`tl.dot` (`grouped_product`: a depthwise output has one input channel).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import torch
import triton
import triton.language as tl

from ._common import (COLUMN_SHIFT, KernelInputError, check_tensors, check_tile, launch_options, tile_bits,
                      wait_for_previous)

STORAGE = (torch.float32, torch.float16)  # bf16: Triton's interpreter mis-reads it, so CI could not check it
TAIL_SCALE = tl.constexpr(2048.0)  # _split_dot's: 2^11, fp16's mantissa
STRIP = 4  # output tiles per conv program, along a tile row: measured in tools/bench_gpu.py (a)
TILES_PER_MASK_PROGRAM = 64  # the conv-mask kernel's block of output tiles
PIXEL_LIST_BITS = 32  # a pixel list keeps each tile's pixels as the bits of an int32
PROGRAMS_PER_SM = 4
REGISTERS_PER_SM = 65536  # an SM's register file, 32-bit registers (sm_70 to sm_90)
POSITION_LOOPS = ("loop", "unrolled", "flat")  # block_product's POSITIONS
FETCHES = ("marked", "window")  # block_product's FETCH


def check_product(where: str, positions: str, fetch: str, stages: int) -> None:
    """block_product's form: its positions' loop, its fetch and its loop's pipeline stages."""
    if positions not in POSITION_LOOPS:
        raise KernelInputError(f"{where}: positions '{positions}'; the loops: {', '.join(POSITION_LOOPS)}")
    if fetch not in FETCHES:
        raise KernelInputError(f"{where}: fetch '{fetch}'; the fetches: {', '.join(FETCHES)}")
    if not isinstance(stages, int) or stages < 1:
        raise KernelInputError(f"{where}: stages {stages!r}; a pipeline takes 1 or more")


@triton.jit
def _source(oy, ox, ky, kx, H, W, SH, SW, PT, PL, DH, DW, TRANSPOSED: tl.constexpr):
    """Input pixel (iy, ix) that kernel position (ky, kx) of output pixel (oy, ox) reads, and whether it exists
    (where it does not, (iy, ix) may lie outside the image: loads mask it). Not clamped in a convolution, so
    that the compiler sees a strip row's pixels contiguous and loads x along them: clamped, a warp's lanes
    read 32 channels of one pixel, 32 cache lines a load (the sm_90 TTGIR shows the layout)."""
    if TRANSPOSED:
        ny = oy + PT - ky * DH
        nx = ox + PL - kx * DW
        ny_c = tl.maximum(ny, 0)
        nx_c = tl.maximum(nx, 0)
        iy = ny_c // SH
        ix = nx_c // SW
        valid = (ny >= 0) & (nx >= 0) & (ny_c % SH == 0) & (nx_c % SW == 0) & (iy < H) & (ix < W)
    else:
        iy = oy * SH - PT + ky * DH
        ix = ox * SW - PL + kx * DW
        valid = (iy >= 0) & (iy < H) & (ix >= 0) & (ix < W)
    return iy, ix, valid


@triton.jit
def _marked(mask_ptr, n, cb, CB, ITH, ITW, iy, ix, valid, TILE_H: tl.constexpr, TILE_W: tl.constexpr):
    """1 where the input mask of block cb marks pixel (iy, ix): its row bit and its column bit are set."""
    iy = tl.maximum(iy, 0)  # (an invalid pixel's bits are 0; its shifts must still be in range)
    ix = tl.maximum(ix, 0)
    bits = tl.load(mask_ptr + ((n * CB + cb) * ITH + iy // TILE_H) * ITW + ix // TILE_W, mask=valid, other=0)
    return (bits >> (iy % TILE_H)) & (bits >> (COLUMN_SHIFT + ix % TILE_W)) & 1


@triton.jit
def _x_at(n, c, iy, ix, C, H, W, NHWC: tl.constexpr):
    """The offsets of x's elements (n, c, iy, ix), pixels (iy, ix) of images n (one, or one a pixel) along the
    first axis and channels c along the second, in NCHW storage or, NHWC, channels last (a pixel's channels
    one contiguous run)."""
    if NHWC:
        return ((n * H + iy) * W + ix)[:, None] * C + c[None, :]
    return (n * C * H * W + iy * W + ix)[:, None] + c[None, :] * (H * W)  # (n: one, or one a pixel)


@triton.jit
def tiles_near(mask_ptr, n, cb, CB, ITH, ITW, oy0, ox0, H, W, SH, SW, PT, PL, DH, DW, KH: tl.constexpr,
               KW: tl.constexpr, TILE_H: tl.constexpr, TILE_W: tl.constexpr, ROWS: tl.constexpr,
               COLUMNS: tl.constexpr, NEAR_H: tl.constexpr, NEAR_W: tl.constexpr):
    """1 if input block cb's mask marks anything in the tiles under the receptive fields of output rows
    oy0..oy0 + ROWS - 1 and columns ox0..ox0 + COLUMNS - 1 of a (not transposed) conv, else 0: a cheap
    superset of block_reach, whose pixel-precise test then runs only near marked tiles. NEAR_H x NEAR_W
    words at most (near_tiles)."""
    top = tl.maximum(oy0 * SH - PT, 0) // TILE_H
    left = tl.maximum(ox0 * SW - PL, 0) // TILE_W
    bottom = tl.minimum((oy0 + ROWS - 1) * SH - PT + (KH - 1) * DH, H - 1) // TILE_H
    right = tl.minimum((ox0 + COLUMNS - 1) * SW - PL + (KW - 1) * DW, W - 1) // TILE_W
    r = top + tl.arange(0, NEAR_H)[:, None]
    c = left + tl.arange(0, NEAR_W)[None, :]
    words = tl.load(mask_ptr + ((n * CB + cb) * ITH + r) * ITW + c, mask=(r <= bottom) & (c <= right), other=0)
    return tl.max(tl.max((words != 0).to(tl.int32), axis=1), axis=0)


def near_tiles(tile, strip: int, kernel: tuple[int, int], strides, dilations, transposed: bool) -> tuple[int, int]:
    """tiles_near's block of input tile words (powers of two covering the tiles that a strip's receptive
    fields can span), or (0, 0): no coarse test (a transposed conv, or a block over 64 words)."""
    rows = ((tile.height - 1) * strides[0] + (kernel[0] - 1) * dilations[0] + tile.height - 1) // tile.height + 1
    cols = ((strip * tile.width - 1) * strides[1] + (kernel[1] - 1) * dilations[1] + tile.width - 1) // tile.width + 1
    near = triton.next_power_of_2(rows), triton.next_power_of_2(cols)
    return (0, 0) if transposed or near[0] * near[1] > 64 else near


@triton.jit
def block_reach(in_mask_ptr, n, cb, oy, ox, inside, H, W, CB, ITH, ITW, SH, SW, PT, PL, DH, DW, KH: tl.constexpr,
                KW: tl.constexpr, TILE_H: tl.constexpr, TILE_W: tl.constexpr, TRANSPOSED: tl.constexpr):
    """1 at each output pixel (oy, ox) whose receptive field meets a pixel that input block cb's mask marks.
    Up to 3x3, every position's mask load in flight at once; a larger kernel loops over its rows of
    positions (ptxas, sm_90, a 32 -> 32 layer kernel at strips of one tile: all 25 or 49 at once held
    241-255 registers a thread and a 7x7 spilled 232-260 bytes; a row at a time 96-120, no spill)."""
    reached = tl.zeros_like(oy + ox)  # (the pixels' shape: a loop keeps a carried value's)
    if KH * KW <= 9:
        for ky in tl.static_range(KH):
            for kx in tl.static_range(KW):
                iy, ix, valid = _source(oy, ox, ky, kx, H, W, SH, SW, PT, PL, DH, DW, TRANSPOSED)
                reached = reached | _marked(in_mask_ptr, n, cb, CB, ITH, ITW, iy, ix, valid & inside, TILE_H, TILE_W)
    else:
        for ky in range(KH):
            for kx in tl.static_range(KW):
                iy, ix, valid = _source(oy, ox, ky, kx, H, W, SH, SW, PT, PL, DH, DW, TRANSPOSED)
                reached = reached | _marked(in_mask_ptr, n, cb, CB, ITH, ITW, iy, ix, valid & inside, TILE_H, TILE_W)
    return reached


@triton.jit
def block_product(acc, x_ptr, w_ptr, in_mask_ptr, n, cb, oy, ox, inside, m, m_ok, C, H, W, M, CB, ITH, ITW,
                  SH, SW, PT, PL, DH, DW, WS_C, WS_M, WS_KH, WS_KW, KH: tl.constexpr, KW: tl.constexpr,
                  TILE_H: tl.constexpr, TILE_W: tl.constexpr, CHANNELS: tl.constexpr, BLOCK_K: tl.constexpr,
                  K_STEP: tl.constexpr, TRANSPOSED: tl.constexpr, PRECISION: tl.constexpr,
                  POSITIONS: tl.constexpr, FETCH: tl.constexpr, STAGES: tl.constexpr, NHWC: tl.constexpr):
    """acc (pixels, output channels m) plus the conv of input channel block cb's marked pixels (x↑ is zero
    elsewhere, or FETCH "marked" loads only those: conditioned fetch); the weights' element (c, m, ky, kx) at c * WS_C + m * WS_M + ky * WS_KH +
    kx * WS_KW (weight_strides). POSITIONS, the kernel positions' loop: "loop", "unrolled" or "flat" (one
    loop with the channel steps, which Triton's pipeliner may prefetch across positions). ptxas, sm_90, a
    32 -> 32 3x3 layer: unrolled, the masked conv holds 190-255 registers a thread; looped, 90-140; flat,
    100-120. FETCH "marked" loads the pixels block cb's mask marks (each position's mask bits first, a
    load the pixels' load waits for); "window" every in-image pixel of the receptive fields, which equals it
    where x↑ is zero outside its mask (the masks' contract: every kernel's output keeps it). STAGES: the
    software pipeline's depth (loads of the next STAGES - 1 steps in flight during a step's product). NHWC:
    x is stored channels last (_x_at)."""
    for position in tl.range(KH * KW, loop_unroll_factor=KH * KW if POSITIONS == "unrolled" else 1,
                             flatten=POSITIONS == "flat", num_stages=STAGES):
        ky = position // KW
        kx = position % KW
        iy, ix, valid = _source(oy, ox, ky, kx, H, W, SH, SW, PT, PL, DH, DW, TRANSPOSED)
        if FETCH == "marked":
            fetched = _marked(in_mask_ptr, n, cb, CB, ITH, ITW, iy, ix, valid & inside, TILE_H, TILE_W) != 0
        else:
            fetched = valid & inside
        for k0 in range(0, BLOCK_K, K_STEP):  # a loop Triton pipelines (unrolled, every step stayed live)
            k = k0 + tl.arange(0, K_STEP)
            c = cb * CHANNELS + k
            c_ok = (k < CHANNELS) & (c < C)
            xv = tl.load(x_ptr + _x_at(n, c, iy, ix, C, H, W, NHWC), mask=fetched[:, None] & c_ok[None, :], other=0.0)
            w_off = c[:, None] * WS_C + m[None, :] * WS_M + ky * WS_KH + kx * WS_KW
            wv = tl.load(w_ptr + w_off, mask=c_ok[:, None] & m_ok[None, :], other=0.0)
            if xv.dtype != tl.float32 and wv.dtype == tl.float32:
                acc += _split_dot(xv, wv)
            elif PRECISION == "tf32x3":
                acc = _three_pass_dot(xv, wv, acc)
            else:
                acc += tl.dot(xv, wv, input_precision=PRECISION)  # fp16 storage: fp32 sums
    return acc


@triton.jit
def _tf32_head(v):
    """v rounded to TF32 (to nearest, its top 10 mantissa bits; the tail v - head is exact in float32)."""
    return ((v.to(tl.uint32, bitcast=True) + 0x1000) & 0xFFFFE000).to(tl.float32, bitcast=True)


@triton.jit
def _three_pass_dot(xv, wv, acc):
    """acc + xv @ wv (float32) in three TF32 products of heads and tails (the tails' product dropped: about
    float32's accuracy): the small ones first, the heads' onto them, then one float32 add to acc (chained
    into acc, the tensor cores' truncating sums dropped the small products' low bits against the running
    sum: 3.7e-5 off in a 40-channel 3x3 conv on an H100, against 1e-5). Triton's tf32x3 does the same but guards
    infinities (an infinite operand's tail is NaN here; the session refuses non-finite inputs), which took
    ~60 of the product step's 177 instructions on sm_90 (Triton 3.6, a 32 -> 32 layer kernel)."""
    xh, wh = _tf32_head(xv), _tf32_head(wv)
    small = tl.dot(xv - xh, wh, input_precision="tf32")
    small = tl.dot(xh, wv - wh, small, input_precision="tf32")
    return acc + tl.dot(xh, wh, small, input_precision="tf32")


@triton.jit
def _split_dot(xv, wv):
    """xv (half precision) @ wv (float32) to about float32's accuracy on half-precision tensor cores: wv as a
    head in xv's dtype and its tail, scaled by 2^11 into the head's range (unscaled, a 0.01 weight's tail is an
    fp16 subnormal), each product exact in the float32 sums. Rounding the weights to fp16 instead left 2.5e-3
    relative L2 in event_flow FireNet's flow over 100 steps (the increments carry it:
    results/precision_event_flow_firenet_stripes)."""
    head = wv.to(xv.dtype)
    tail = ((wv - head.to(tl.float32)) * TAIL_SCALE).to(xv.dtype)
    return tl.dot(xv, head) + tl.dot(xv, tail) * (1.0 / TAIL_SCALE)


@triton.jit
def grouped_product(acc, x_ptr, w_ptr, in_mask_ptr, n, oy, ox, inside, m, m_ok, C, H, W, CB, ITH, ITW, CG, MG,
                    SH, SW, PT, PL, DH, DW, WS_C, WS_G, WS_M, WS_KH, WS_KW, KH: tl.constexpr, KW: tl.constexpr,
                    TILE_H: tl.constexpr, TILE_W: tl.constexpr, CHANNELS: tl.constexpr, TRANSPOSED: tl.constexpr,
                    NHWC: tl.constexpr):
    """acc (pixels, output channels m) plus a grouped conv's sums: output m takes the CG input channels of its
    group (grp = m // MG), loading only their marked pixels; one product a kernel position and channel of the
    group (no tl.dot: a depthwise conv has one input channel an output). The weights' element (input channel
    ci of the group, output m) at ci * WS_C + grp * WS_G + (m - grp * MG) * WS_M + ky * WS_KH + kx * WS_KW;
    NHWC as block_product's."""
    grp = m // MG
    w_base = grp * WS_G + (m - grp * MG) * WS_M
    for ci in range(CG):
        c = grp * CG + ci
        for ky in tl.static_range(KH):
            for kx in tl.static_range(KW):
                iy, ix, valid = _source(oy, ox, ky, kx, H, W, SH, SW, PT, PL, DH, DW, TRANSPOSED)
                load_ok = (valid & inside)[:, None] & m_ok[None, :]
                marked = _marked(in_mask_ptr, (n + tl.zeros_like(iy))[:, None], (c // CHANNELS)[None, :], CB, ITH,
                                 ITW, iy[:, None], ix[:, None], load_ok, TILE_H, TILE_W)
                xv = tl.load(x_ptr + _x_at(n, c, iy, ix, C, H, W, NHWC), mask=marked != 0, other=0.0)
                wv = tl.load(w_ptr + w_base + ci * WS_C + ky * WS_KH + kx * WS_KW, mask=m_ok, other=0.0)
                acc += xv.to(tl.float32) * wv.to(tl.float32)[None, :]
    return acc


@triton.jit
def fed_by(ocb, M, CG, MG, CHANNELS: tl.constexpr):
    """The input channel blocks lo..hi that feed output channel block ocb: those of its groups' channels."""
    lo = (ocb * CHANNELS // MG) * CG // CHANNELS
    hi = ((tl.minimum((ocb + 1) * CHANNELS, M) - 1) // MG * CG + CG - 1) // CHANNELS
    return lo, hi


@triton.jit
def _blocks_reach(in_mask_ptr, reach_ptr, lo, hi, n, th, tw, tile_ok, oy, ox, inside, H, W, CB, ITH, ITW, OTH, OTW,
                  SH, SW, PT, PL, DH, DW, KH: tl.constexpr, KW: tl.constexpr, TILE_H: tl.constexpr,
                  TILE_W: tl.constexpr, TRANSPOSED: tl.constexpr):
    """The output pixels that input blocks lo..hi reach; stores each block's reach of each tile."""
    reached = tl.zeros(inside.shape, tl.int32)
    for cb in range(lo, hi + 1):
        block = block_reach(in_mask_ptr, n[:, None, None], cb, oy, ox, inside, H, W, CB, ITH, ITW, SH, SW, PT, PL,
                            DH, DW, KH, KW, TILE_H, TILE_W, TRANSPOSED)
        tl.store(reach_ptr + ((n * CB + cb) * OTH + th) * OTW + tw, tl.max(tl.max(block, axis=2), axis=1),
                 mask=tile_ok)
        reached = reached | block
    return reached


@triton.jit
def _block_tiles(HO, WO, OTH, OTW, STRIPS, TILE_H: tl.constexpr, TILE_W: tl.constexpr, STRIP: tl.constexpr,
                 BLOCK_S: tl.constexpr):
    """A mask program's BLOCK_S strips of STRIP output tiles (batch, tile row, strip of tile columns): each
    tile's n, th, tw and whether it exists, and its pixels (tiles x TILE_H x TILE_W) and whether they do."""
    t = tl.arange(0, BLOCK_S * STRIP)
    strip = tl.program_id(0) * BLOCK_S + t // STRIP
    OTS = tl.cdiv(OTW, STRIP)
    tw = (strip % OTS) * STRIP + t % STRIP
    th = (strip // OTS) % OTH
    n = strip // (OTS * OTH)
    tile_ok = (strip < STRIPS) & (tw < OTW)
    oy = (th * TILE_H)[:, None, None] + tl.arange(0, TILE_H)[None, :, None]
    ox = (tw * TILE_W)[:, None, None] + tl.arange(0, TILE_W)[None, None, :]
    return n, th, tw, tile_ok, oy, ox, tile_ok[:, None, None] & (oy < HO) & (ox < WO)


@triton.jit
def _conv_mask_kernel(
    # pointers
    in_mask_ptr, out_mask_ptr, reach_ptr, written_ptr, count_ptr, work_ptr,
    # sizes
    C, H, W, M, HO, WO, CB, ITH, ITW, OCB, OTH, OTW, STRIPS, CG, MG,
    # geometry
    SH, SW, PT, PL, DH, DW,
    # meta
    KH: tl.constexpr, KW: tl.constexpr, TILE_H: tl.constexpr, TILE_W: tl.constexpr, CHANNELS: tl.constexpr,
    TRANSPOSED: tl.constexpr, GROUPED: tl.constexpr, STRIP: tl.constexpr, BLOCK_S: tl.constexpr, LIST: tl.constexpr,
    PIXELS: tl.constexpr,
    PDL: tl.constexpr,
):
    wait_for_previous(PDL)
    n, th, tw, tile_ok, oy, ox, inside = _block_tiles(HO, WO, OTH, OTW, STRIPS, TILE_H, TILE_W, STRIP, BLOCK_S)
    if GROUPED:  # each output block the pixels its own input blocks reach
        any_reached = tl.zeros(inside.shape, tl.int32)
        for ocb in range(OCB):
            lo, hi = fed_by(ocb, M, CG, MG, CHANNELS)
            reached = _blocks_reach(in_mask_ptr, reach_ptr, lo, hi, n, th, tw, tile_ok, oy, ox, inside, H, W, CB, ITH,
                                    ITW, OTH, OTW, SH, SW, PT, PL, DH, DW, KH, KW, TILE_H, TILE_W, TRANSPOSED)
            tl.store(out_mask_ptr + ((n * OCB + ocb) * OTH + th) * OTW + tw, tile_bits(reached, TILE_H, TILE_W),
                     mask=tile_ok)
            any_reached = any_reached | reached
        any_bits = tile_bits(any_reached, TILE_H, TILE_W)
    else:
        any_reached, any_bits = _reach_of_all(in_mask_ptr, out_mask_ptr, reach_ptr, n, th, tw, tile_ok, oy, ox, inside,
                                              H, W, CB, ITH, ITW, OCB, OTH, OTW, SH, SW, PT, PL, DH, DW, KH, KW, TILE_H,
                                              TILE_W, TRANSPOSED)
    # the conv's work list: the units (strips, or pixels) reached now (compute) or written last call (store zeros)
    if LIST and PIXELS:
        _list_pixels(written_ptr, count_ptr, work_ptr, any_reached, tile_ok, TILE_H, TILE_W, BLOCK_S * STRIP, False,
                     True)
    elif LIST:
        s = tl.program_id(0) * BLOCK_S + tl.arange(0, BLOCK_S)
        strip_reached = tl.max(tl.reshape((any_bits != 0).to(tl.int32), (BLOCK_S, STRIP)), axis=1)
        _list_units(written_ptr, count_ptr, work_ptr, s, s < STRIPS, strip_reached)


@triton.jit
def _reach_of_all(in_mask_ptr, out_mask_ptr, reach_ptr, n, th, tw, tile_ok, oy, ox, inside, H, W, CB, ITH, ITW, OCB,
                  OTH, OTW, SH, SW, PT, PL, DH, DW, KH: tl.constexpr, KW: tl.constexpr, TILE_H: tl.constexpr,
                  TILE_W: tl.constexpr, TRANSPOSED: tl.constexpr):
    """A group-1 conv's reached pixels and their edge bits: every input block feeds every output block, so one
    output mask for all (stored for each), and each input block's reach of each tile."""
    reached = _blocks_reach(in_mask_ptr, reach_ptr, 0, CB - 1, n, th, tw, tile_ok, oy, ox, inside, H, W, CB, ITH, ITW,
                            OTH, OTW, SH, SW, PT, PL, DH, DW, KH, KW, TILE_H, TILE_W, TRANSPOSED)
    bits = tile_bits(reached, TILE_H, TILE_W)
    for ocb in range(OCB):
        tl.store(out_mask_ptr + ((n * OCB + ocb) * OTH + th) * OTW + tw, bits, mask=tile_ok)
    return reached, bits


@triton.jit
def _bit_count(bits):
    """The set bits of each 32-bit value (SWAR: the counts of pairs, nibbles, bytes, then the bytes summed by
    shifts; no multiply, whose signed overflow the compiler may take as impossible)."""
    bits = bits - ((bits >> 1) & 0x55555555)
    bits = (bits & 0x33333333) + ((bits >> 2) & 0x33333333)
    bits = (bits + (bits >> 4)) & 0x0F0F0F0F
    bits = bits + (bits >> 8)
    return (bits + (bits >> 16)) & 0x3F


@triton.jit
def _list_pixels(written_ptr, count_ptr, work_ptr, reached, tile_ok, TILE_H: tl.constexpr, TILE_W: tl.constexpr,
                 TILES: tl.constexpr, OWN: tl.constexpr, CLEAR: tl.constexpr):
    """The pixel form of _list_units for a program's TILES tiles (reached: tiles x pixels, 0 outside the
    output, as block_reach leaves it): a pixel's unit is
    its tile's place in the strips' order then its place in the tile (bit py * TILE_W + px); `written` keeps
    each tile's stored pixels as one bitmap, the list's room is a scan over tiles of their pixels' counts,
    and a pixel's entry goes at its tile's room plus the listed pixels before it in the tile (on an H100 a
    scan over a program's 1024 pixels was most of an idle 720x1280 conv). OWN: the program's list is its own,
    from the slot of its first pixel (no count); CLEAR: the pixels written last call are listed too (to be
    cleared; else `written` is only this call's reach); returns the pixels it listed."""
    bit = tl.arange(0, TILE_H)[None, :, None] * TILE_W + tl.arange(0, TILE_W)[None, None, :]
    now = tl.sum(tl.sum(tl.where(reached != 0, 1 << bit, 0), axis=2), axis=1)
    tile = tl.program_id(0) * TILES + tl.arange(0, TILES)
    listed = now | tl.load(written_ptr + tile, mask=tile_ok & CLEAR, other=0)
    tl.store(written_ptr + tile, now, mask=tile_ok)
    counts = _bit_count(listed)
    total = tl.sum(counts, axis=0)
    if total != 0:
        if OWN:
            room = tl.program_id(0) * TILES * TILE_H * TILE_W + tl.cumsum(counts, axis=0) - counts
        else:
            room = tl.atomic_add(count_ptr, total) + tl.cumsum(counts, axis=0) - counts
        b = tl.arange(0, TILE_H * TILE_W)[None, :]
        before = _bit_count(listed[:, None] & ((1 << b) - 1))
        unit = tile[:, None] * (TILE_H * TILE_W) + b
        tl.store(work_ptr + room[:, None] + before, unit * 2 + ((now[:, None] >> b) & 1),
                 mask=((listed[:, None] >> b) & 1) != 0)
    return total


@triton.jit
def _list_units(written_ptr, count_ptr, work_ptr, unit, unit_ok, unit_reached):
    """Appends 2 x unit + (1 if reached) to the work list for each unit reached now or written last call, and
    marks the reached ones written."""
    listed = ((unit_reached | tl.load(written_ptr + unit, mask=unit_ok, other=0)) != 0) & unit_ok
    tl.store(written_ptr + unit, unit_reached.to(tl.int8), mask=unit_ok)
    position = tl.atomic_add(count_ptr, tl.sum(listed.to(tl.int32), axis=0)) + tl.cumsum(listed.to(tl.int32), axis=0)
    tl.store(work_ptr + position - 1, unit * 2 + unit_reached, mask=listed)


@triton.jit
def _listed_pixels(work_ptr, e, listed, OTH, OTS, TILE_H: tl.constexpr, TILE_W: tl.constexpr, STRIP: tl.constexpr):
    """A pixel list's entries e (those before `listed` exist): each one's entry, image and output pixel (the
    conv mask kernel's order: strips of tiles, a tile's pixels row by row), and whether it exists."""
    entry = tl.load(work_ptr + e, mask=e < listed, other=0)
    unit = entry // 2
    tile = unit // (TILE_H * TILE_W)
    strip = tile // STRIP
    oy = (strip // OTS) % OTH * TILE_H + unit // TILE_W % TILE_H
    ox = (strip % OTS * STRIP + tile % STRIP) * TILE_W + unit % TILE_W
    return entry, strip // (OTS * OTH), oy, ox, e < listed


@triton.jit
def _conv_unit(x_ptr, w_ptr, y_ptr, in_mask_ptr, out_mask_ptr, reach_ptr, entry, n, oy, ox, inside, ocb, m, m_ok,
               C, H, W, M, CB, ITH, ITW, OCB, OTH, OTW, CG, MG, SH, SW, PT, PL, DH, DW, WS_C, WS_G, WS_M, WS_KH, WS_KW,
               YS_N, YS_C, YS_H, YS_W, KH: tl.constexpr, KW: tl.constexpr, TILE_H: tl.constexpr,
               TILE_W: tl.constexpr, CHANNELS: tl.constexpr, BLOCK_K: tl.constexpr, K_STEP: tl.constexpr,
               BLOCK_M: tl.constexpr, TRANSPOSED: tl.constexpr, PRECISION: tl.constexpr, UNIT: tl.constexpr,
               GROUPED: tl.constexpr, POSITIONS: tl.constexpr, FETCH: tl.constexpr, STAGES: tl.constexpr,
               NHWC: tl.constexpr):
    """y↑ of one unit of work of UNIT pixels (a strip's, or listed pixels (n, oy, ox) where `inside`), output
    channels m (grouped: output channel block ocb's): the conv where its entry says reached, else zeros (a unit
    listed only because the previous call wrote it)."""
    live = inside & ((entry + tl.zeros_like(oy)) % 2 != 0)
    tiles = (oy // TILE_H) * OTW + ox // TILE_W  # each pixel's output tile in its image
    acc = tl.zeros((UNIT, BLOCK_M), tl.float32)
    if GROUPED:  # this block's pixels that its own input blocks reach
        block_tiles = tl.load(out_mask_ptr + (n * OCB + ocb) * OTH * OTW + tiles, mask=live, other=0)
        if tl.max(block_tiles, axis=0) != 0:
            acc = grouped_product(acc, x_ptr, w_ptr, in_mask_ptr, n, oy, ox, live, m, m_ok, C, H, W, CB, ITH, ITW, CG,
                                  MG, SH, SW, PT, PL, DH, DW, WS_C, WS_G, WS_M, WS_KH, WS_KW, KH, KW, TILE_H, TILE_W,
                                  CHANNELS, TRANSPOSED, NHWC)
    else:
        for cb in range(CB):  # an unreached pixel loads nothing: exact zeros
            tiles_reached = tl.load(reach_ptr + (n * CB + cb) * OTH * OTW + tiles, mask=live, other=0)
            if tl.max(tiles_reached, axis=0) != 0:
                acc = block_product(acc, x_ptr, w_ptr, in_mask_ptr, n, cb, oy, ox, live, m, m_ok, C, H, W, M, CB, ITH,
                                    ITW, SH, SW, PT, PL, DH, DW, WS_C, WS_M, WS_KH, WS_KW, KH, KW, TILE_H, TILE_W,
                                    CHANNELS, BLOCK_K, K_STEP, TRANSPOSED, PRECISION, POSITIONS, FETCH, STAGES, NHWC)
    tl.store(y_ptr + (n * YS_N + oy * YS_H + ox * YS_W)[:, None] + m[None, :] * YS_C, acc.to(y_ptr.dtype.element_ty),
             mask=inside[:, None] & m_ok[None, :])


@triton.jit
def _masked_conv_kernel(
    # pointers
    x_ptr, w_ptr, y_ptr, in_mask_ptr, out_mask_ptr, reach_ptr, count_ptr, work_ptr,
    # sizes
    C, H, W, M, HO, WO, CB, ITH, ITW, OCB, OTH, OTW, CG, MG, M_STEP,
    # geometry, weight strides, y's strides
    SH, SW, PT, PL, DH, DW, WS_C, WS_G, WS_M, WS_KH, WS_KW, YS_N, YS_C, YS_H, YS_W,
    # meta
    KH: tl.constexpr, KW: tl.constexpr, TILE_H: tl.constexpr, TILE_W: tl.constexpr, CHANNELS: tl.constexpr,
    BLOCK_K: tl.constexpr, K_STEP: tl.constexpr, BLOCK_M: tl.constexpr, TRANSPOSED: tl.constexpr,
    PRECISION: tl.constexpr, STRIP: tl.constexpr, GROUPED: tl.constexpr, POSITIONS: tl.constexpr,
    FETCH: tl.constexpr, STAGES: tl.constexpr, NHWC: tl.constexpr, PIXELS: tl.constexpr,
    PDL: tl.constexpr,
):
    wait_for_previous(PDL)
    # persistent: a fixed grid (capturable in a CUDA graph) walks the work list the mask kernel wrote, a strip
    # of STRIP output tiles an item or, PIXELS, as many listed pixels (any tiles', any images')
    OTS = tl.cdiv(OTW, STRIP)
    p = tl.arange(0, TILE_H * TILE_W * STRIP)
    m = tl.program_id(1) * M_STEP + tl.arange(0, BLOCK_M)  # grouped: output channel block program_id(1)
    m_ok = (tl.arange(0, BLOCK_M) < M_STEP) & (m < M)
    listed = tl.load(count_ptr)
    for i in range(tl.program_id(0), tl.cdiv(listed, TILE_H * TILE_W * STRIP) if PIXELS else listed,
                   tl.num_programs(0)):
        if PIXELS:
            entry, n, oy, ox, inside = _listed_pixels(work_ptr, i * TILE_H * TILE_W * STRIP + p, listed, OTH, OTS,
                                                      TILE_H, TILE_W, STRIP)
        else:
            entry = tl.load(work_ptr + i)
            strip = entry // 2
            n = strip // (OTS * OTH)
            oy = (strip // OTS) % OTH * TILE_H + p // (TILE_W * STRIP)
            ox = strip % OTS * TILE_W * STRIP + p % (TILE_W * STRIP)
            inside = (oy < HO) & (ox < WO)
        _conv_unit(x_ptr, w_ptr, y_ptr, in_mask_ptr, out_mask_ptr, reach_ptr, entry, n, oy, ox, inside,
                   tl.program_id(1), m, m_ok, C, H, W, M, CB, ITH, ITW, OCB, OTH, OTW, CG, MG, SH, SW, PT, PL, DH, DW,
                   WS_C, WS_G, WS_M, WS_KH, WS_KW, YS_N, YS_C, YS_H, YS_W, KH, KW, TILE_H, TILE_W, CHANNELS, BLOCK_K,
                   K_STEP, BLOCK_M, TRANSPOSED, PRECISION, TILE_H * TILE_W * STRIP, GROUPED, POSITIONS, FETCH, STAGES,
                   NHWC)
    # every program read the count before it counts itself done, so the last one may reset the list
    if tl.atomic_add(count_ptr + 1, 1) == tl.num_programs(0) * tl.num_programs(1) - 1:  # count[1]: done
        tl.store(count_ptr, 0)
        tl.store(count_ptr + 1, 0)


@triton.jit
def _reach_conv_kernel(
    # pointers
    x_ptr, w_ptr, y_ptr, in_mask_ptr, out_mask_ptr, reach_ptr, written_ptr, work_ptr,
    # sizes
    C, H, W, M, HO, WO, CB, ITH, ITW, OCB, OTH, OTW, STRIPS,
    # geometry, weight strides, y's strides
    SH, SW, PT, PL, DH, DW, WS_C, WS_G, WS_M, WS_KH, WS_KW, YS_N, YS_C, YS_H, YS_W,
    # meta
    KH: tl.constexpr, KW: tl.constexpr, TILE_H: tl.constexpr, TILE_W: tl.constexpr, CHANNELS: tl.constexpr,
    BLOCK_K: tl.constexpr, K_STEP: tl.constexpr, BLOCK_M: tl.constexpr, TRANSPOSED: tl.constexpr,
    PRECISION: tl.constexpr, STRIP: tl.constexpr, BLOCK_S: tl.constexpr, POSITIONS: tl.constexpr,
    FETCH: tl.constexpr, STAGES: tl.constexpr, NHWC: tl.constexpr,
    PDL: tl.constexpr,
):
    wait_for_previous(PDL)
    # the mask kernel's block of BLOCK_S strips, then the conv of the pixels it lists, by this program: its
    # list is its own (the work slots of its pixels), read back after a barrier; no second launch, no count
    n, th, tw, tile_ok, oy, ox, inside = _block_tiles(HO, WO, OTH, OTW, STRIPS, TILE_H, TILE_W, STRIP, BLOCK_S)
    reached, _ = _reach_of_all(in_mask_ptr, out_mask_ptr, reach_ptr, n, th, tw, tile_ok, oy, ox, inside, H, W, CB,
                               ITH, ITW, OCB, OTH, OTW, SH, SW, PT, PL, DH, DW, KH, KW, TILE_H, TILE_W, TRANSPOSED)
    listed = _list_pixels(written_ptr, work_ptr, work_ptr, reached, tile_ok, TILE_H, TILE_W, BLOCK_S * STRIP, True,
                          True)
    tl.debug_barrier()  # (the list's stores seen by every thread of the program)
    first = tl.program_id(0) * BLOCK_S * STRIP * TILE_H * TILE_W
    p = tl.arange(0, TILE_H * TILE_W * STRIP)
    for i in range(0, tl.cdiv(listed, TILE_H * TILE_W * STRIP)):
        entry, image, py, px, exists = _listed_pixels(work_ptr + first, i * TILE_H * TILE_W * STRIP + p, listed, OTH,
                                                      tl.cdiv(OTW, STRIP), TILE_H, TILE_W, STRIP)
        for m0 in range(0, M, BLOCK_M):
            m = m0 + tl.arange(0, BLOCK_M)
            _conv_unit(x_ptr, w_ptr, y_ptr, in_mask_ptr, out_mask_ptr, reach_ptr, entry, image, py, px, exists, 0, m,
                       m < M, C, H, W, M, CB, ITH, ITW, OCB, OTH, OTW, C, M, SH, SW, PT, PL, DH, DW, WS_C, WS_G, WS_M,
                       WS_KH, WS_KW, YS_N, YS_C, YS_H, YS_W, KH, KW, TILE_H, TILE_W, CHANNELS, BLOCK_K, K_STEP,
                       BLOCK_M, TRANSPOSED, PRECISION, TILE_H * TILE_W * STRIP, False, POSITIONS, FETCH, STAGES, NHWC)


# The K of each tl.dot over a float32 channel block in these precisions: a whole 32-channel block spilled
# registers on sm_90 (ptxas, a 32 -> 32 layer: exact FMAs 616 bytes a thread in the fused layer kernel; tf32x3
# 108 in the masked conv kernel under its cap, and the one-kernel form took 231 registers, none spilled in
# the layer kernel: conv_gate's LAYER_K_STEPS); 16 is the least K that Triton 3.6 (the lent GPUs') takes.
# TF32 takes its whole block: in steps it spilled 150-600 bytes.
FP32_K_STEPS = {"ieee": 16, "tf32x3": 16}


def dot_widths(channels: int, c: int, dtype: torch.dtype, precision: str, steps: dict = FP32_K_STEPS) -> dict:
    """BLOCK_K, a channel block's width in the product (padded to a power of two; tensor cores take K >= 16),
    and K_STEP, the K of each tl.dot over it: the whole block, or steps' in float32."""
    width = max(16, triton.next_power_of_2(min(channels, c)))
    step = steps.get(precision, width) if dtype == torch.float32 else width
    return dict(BLOCK_K=width, K_STEP=min(width, step))


def weight_strides(w: torch.Tensor, transposed: bool, cg: int, mg: int) -> tuple[int, ...]:
    """The strides of w along (input channel of a group, group, output channel of a group, ky, kx), for
    groups of cg input and mg output channels (group 1: cg = C, mg = M, the group's stride unused): w is
    (M, cg, KH, KW), or (C, mg, KH, KW) when transposed, in any memory layout (gemm_weights gives the fast
    one)."""
    sc, sm = (w.stride(0), w.stride(1)) if transposed else (w.stride(1), w.stride(0))
    return sc, cg * sc if transposed else mg * sm, sm, w.stride(2), w.stride(3)


def gemm_weights(w: torch.Tensor, transposed: bool = False) -> torch.Tensor:
    """w with its shape kept and its memory laid out (KH, KW, C, M): the (input block, output block) slice a
    kernel position loads is then contiguous along the output channels, one coalesced load instead of a
    gather at a stride of C x KH x KW elements."""
    order = (2, 3, 0, 1) if transposed else (2, 3, 1, 0)
    laid = w.permute(*order).contiguous()
    return laid.permute(2, 3, 0, 1) if transposed else laid.permute(3, 2, 0, 1)


def check_weights(kernel: str, w: torch.Tensor, x: torch.Tensor) -> None:
    """w of x's dtype, or float32 (half-precision x: the product splits w into a head and a tail)."""
    if w.dtype not in (x.dtype, torch.float32) or w.device != x.device or w.dim() != 4:
        raise KernelInputError(f"{kernel}: 'w' is a {w.dim()}-D {w.dtype} tensor on {w.device}; expected 4-D "
                               f"{x.dtype} or torch.float32 on {x.device} (x's)")


def _geometry(attrs, kernel="masked_conv"):
    strides, pads, dilations = attrs["strides"], attrs["pads"], attrs["dilations"]
    if len(strides) != 2:
        raise KernelInputError(f"{kernel}: 2-D convolutions only (got {len(strides)}-D)")
    return strides[0], strides[1], pads[0], pads[1], dilations[0], dilations[1]


def _groups(attrs, in_channels: int, out_channels: int, kernel: str) -> tuple[int, int, int]:
    """(group, input channels per group, outputs per group)."""
    g = attrs.get("group", 1)
    if g < 1 or in_channels % g or out_channels % g:
        raise KernelInputError(f"{kernel}: group {g} does not divide {in_channels} input and {out_channels} "
                               "output channels")
    return g, in_channels // g, out_channels // g


@dataclass
class ConvBuffers:
    """What one masked conv writes, allocated once. `out` is persistent: a unit of work (a strip of tiles, or
    with `pixels` an output pixel) that is not reached is not stored at all (it keeps its zeros), only the
    units `written` by the previous call are cleared; the mask kernel lists the units to visit (reached now or
    written before: `count`, `work`)."""
    out: torch.Tensor  # NCHW or, allocated channels_last, NHWC storage
    out_mask: torch.Tensor  # int32 (N, OCB, OTH, OTW), the same for every output channel block
    reach: torch.Tensor  # int32 (N, CB, OTH, OTW): 1 where input channel block cb reaches the output tile
    written: torch.Tensor  # int8 (strips,), or with pixels int32 (tiles,): each tile's stored pixels as bits
    count: torch.Tensor  # int32 (2,): listed units, conv programs done (zeros between calls)
    work: torch.Tensor  # int32 (units,): 2 x unit + (1 if reached)
    strip: int  # output tiles a conv program computes: a strip of a tile row, or as many tiles' worth of pixels
    pixels: bool  # units are output pixels (any tiles'), not strips

    @classmethod
    def allocate(cls, in_shape, out_shape, tile, strip: int = STRIP, dtype=torch.float32, device="cpu",
                 pixels: bool = False, channels_last: bool = False):
        if strip < 1 or strip & (strip - 1):
            raise KernelInputError(f"masked_conv: strip {strip} is not a power of two")
        if pixels and tile.height * tile.width > PIXEL_LIST_BITS:
            raise KernelInputError(f"masked_conv: pixel lists keep a tile's pixels in {PIXEL_LIST_BITS} bits; a "
                                   f"{tile.height}x{tile.width} tile has {tile.height * tile.width}")
        n, ocb, oth, otw = tile.grid(out_shape)
        strips = n * oth * -(-otw // strip)
        grid = dict(dtype=torch.int32, device=device)
        out = torch.zeros(out_shape, dtype=dtype, device=device)
        if pixels:  # (the tiles of whole strips; a pixel's unit: tile x its pixels + its place in the tile)
            written = torch.zeros(strips * strip, **grid)
            work = torch.zeros(strips * strip * tile.height * tile.width, **grid)
        else:
            written, work = torch.zeros(strips, dtype=torch.int8, device=device), torch.zeros(strips, **grid)
        return cls(out.contiguous(memory_format=torch.channels_last) if channels_last else out,
                   torch.zeros((n, ocb, oth, otw), **grid), torch.zeros((n, tile.grid(in_shape)[1], oth, otw), **grid),
                   written, torch.zeros(2, **grid), work, strip, pixels)

    def zero_(self) -> None:
        self.out.zero_()
        self.written.zero_()


def _check_masks(kernel: str, b: ConvBuffers, in_mask, out_shape, tile) -> None:
    if tuple(b.out_mask.shape) != tile.grid(out_shape) or b.reach.shape[1] != in_mask.shape[1]:
        raise KernelInputError(f"{kernel}: buffers for output mask {tuple(b.out_mask.shape)} and reach "
                               f"{tuple(b.reach.shape)}, the conv needs {tile.grid(out_shape)} and "
                               f"{in_mask.shape[1]} input blocks")


def conv_mask(in_mask: torch.Tensor, in_shape, out_shape, kernel, attrs, tile, transposed=False,
              buffers: ConvBuffers | None = None, listing: bool = False):
    """The output mask (N, OCB, OTH, OTW) and the reach (N, CB, OTH, OTW) of a conv whose input has mask
    `in_mask` (N, CB, ITH, ITW); `listing` (masked_conv's call, which consumes it) also writes the list of
    units (strips or pixels: the buffers') the conv visits and updates `written`."""
    check_tile("conv_mask", tile)
    check_tensors("conv_mask", dtype=torch.int32, in_mask=in_mask, shape=tile.grid(in_shape))
    b = ConvBuffers.allocate(in_shape, out_shape, tile, device=in_mask.device) if buffers is None else buffers
    _check_masks("conv_mask", b, in_mask, out_shape, tile)
    n, cb, ith, itw = in_mask.shape
    _, ocb, oth, otw = b.out_mask.shape
    g, cg, mg = _groups(attrs, in_shape[1], out_shape[1], "conv_mask")
    block_s = max(1, TILES_PER_MASK_PROGRAM // b.strip)
    strips = n * oth * triton.cdiv(otw, b.strip)
    _conv_mask_kernel[(triton.cdiv(strips, block_s),)](
        in_mask, b.out_mask, b.reach, b.written, b.count, b.work,
        in_shape[1], in_shape[2], in_shape[3], out_shape[1], out_shape[2], out_shape[3], cb, ith, itw, ocb, oth, otw,
        strips, cg, mg,
        *_geometry(attrs, "conv_mask"),
        KH=kernel[0], KW=kernel[1], TILE_H=tile.height, TILE_W=tile.width, CHANNELS=tile.channels,
        TRANSPOSED=transposed, GROUPED=g > 1, STRIP=b.strip, BLOCK_S=block_s, LIST=listing, PIXELS=b.pixels,
        **launch_options(in_mask.device),
    )
    return b.out_mask, b.reach


def masked_conv(x: torch.Tensor, w: torch.Tensor, in_mask: torch.Tensor, out_shape, attrs, tile, transposed=False,
                precision: str = "ieee", buffers: ConvBuffers | None = None, positions: str = "flat",
                fetch: str = "marked", stages: int = 3, warps: int = 4, one_kernel: bool = False,
                block_tiles: int = TILES_PER_MASK_PROGRAM):
    """y↑ = conv(x↑, w) (no bias) on the tiles the mask reaches, zeros elsewhere; returns (y↑, out mask, reach).
    x (N, C, H, W) float32 or float16 (the storage: y↑ takes it, the sums are fp32), contiguous in NCHW or
    channels-last storage (the masks are NCHW either way); w (M, C, KH, KW), or (C, M, KH, KW) when
    transposed, of x's dtype or float32 (with a float16 x each product splits it: _split_dot), in any memory
    layout (gemm_weights' is the fast one); y↑ in x's dtype or float32, NCHW or channels last (the buffers'
    `out`); precision "ieee" (exact fp32), "tf32x3" (fp32's accuracy on tensor cores) or "tf32" (fp32
    storage only). The same `buffers` every call (ConvBuffers.allocate) keep the output persistent, so an
    unreached unit costs no memory traffic; a fresh set each call when None. One program computes a strip of
    `buffers.strip` output tiles of a tile row or, with `buffers.pixels`, as many tiles' worth of listed
    pixels (only the pixels a halo reaches, not their tiles' others), and a fixed grid of programs walks the
    list with `warps` warps a program; `positions`, `fetch` and `stages` as block_product's POSITIONS, FETCH
    and STAGES (on an H100 the flat loop was the fastest fp32 form; with strips the window fetch was as
    fast in fp32 and up to 1.7x slower in fp16 at 1280x720 and 5-20% active, where it loads the unmarked
    pixels of reached strips: results/bench_gpu/h100_0c4a067; with pixel lists it was the faster fetch in
    fp16: h100_e9bc150). `one_kernel` (pixel lists, group 1): each program computes the reach of a block of
    output tiles, lists its pixels in its own part of the list and convolves them, one launch where the
    mask kernel and the conv take two (the conv's grid then follows the image's size, not the SMs'): a
    block of `block_tiles` output tiles a program (whole strips), fewer where the grid would have less than
    a few programs an SM; smaller blocks spread uneven activity over more programs (on an H200 at 5-20%
    active the 64-tile blocks left the work unbalanced: results/bench_gpu/h200_036631d)."""
    if x.dtype not in STORAGE:
        raise KernelInputError(f"masked_conv: 'x' is {x.dtype}; storage dtypes: {', '.join(map(str, STORAGE))}")
    check_product("masked_conv", positions, fetch, stages)
    if warps not in (1, 2, 4, 8, 16):
        raise KernelInputError(f"masked_conv: {warps!r} warps; a program takes 1, 2, 4, 8 or 16")
    nhwc = _channels_last("x", x)
    check_weights("masked_conv", w, x)
    n, c, h, wd = x.shape
    m = out_shape[1]
    g, cg, mg = _groups(attrs, c, m, "masked_conv")
    if tuple(w.shape[:2]) != ((c, mg) if transposed else (m, cg)):
        raise KernelInputError(f"masked_conv: weights {tuple(w.shape)} do not take {c} input channels to {m} "
                               f"outputs in {g} group{'s' if g > 1 else ''}")
    if buffers is None:
        buffers = ConvBuffers.allocate(x.shape, out_shape, tile, dtype=x.dtype, device=x.device, pixels=one_kernel)
    b = buffers
    if one_kernel and (not b.pixels or g > 1):
        raise KernelInputError(f"masked_conv: one kernel takes pixel-list buffers and a conv of group 1 (got "
                               f"{'pixel' if b.pixels else 'strip'} buffers, group {g})")
    if not isinstance(block_tiles, int) or block_tiles < 1 or block_tiles & (block_tiles - 1):
        raise KernelInputError(f"masked_conv: block_tiles {block_tiles!r} is not a power of two")
    if b.out.dtype not in (x.dtype, torch.float32):
        raise KernelInputError(f"masked_conv: 'out' is {b.out.dtype}; it takes x's dtype ({x.dtype}) or float32")
    if tuple(b.out.shape) != tuple(out_shape):
        raise KernelInputError(f"masked_conv: 'out' has shape {tuple(b.out.shape)}, expected {tuple(out_shape)}")
    _channels_last("out", b.out)
    if one_kernel:
        _reach_conv(x, w, in_mask, out_shape, attrs, tile, transposed, precision, b, positions, fetch, stages, warps,
                    nhwc, block_tiles)
        return b.out, b.out_mask, b.reach
    conv_mask(in_mask, x.shape, out_shape, w.shape[2:], attrs, tile, transposed, b, listing=True)
    _, cb, ith, itw = in_mask.shape
    _, ocb, oth, otw = b.out_mask.shape
    # group 1: blocks of 16-64 outputs, tl.dot; grouped: one output channel block a program, its mask's
    if g > 1:
        block_m, m_step, blocks = triton.next_power_of_2(tile.channels), tile.channels, ocb
    else:
        block_m = m_step = max(16, min(64, triton.next_power_of_2(m)))
        blocks = triton.cdiv(m, block_m)
    items = triton.cdiv(b.work.numel(), b.strip * tile.height * tile.width) if b.pixels else b.work.numel()
    _masked_conv_kernel[(min(items, _programs(x.device)), blocks)](
        x, w, b.out, in_mask, b.out_mask, b.reach, b.count, b.work,
        c, h, wd, m, out_shape[2], out_shape[3], cb, ith, itw, ocb, oth, otw, cg, mg, m_step,
        *_geometry(attrs), *weight_strides(w, transposed, cg, mg), *b.out.stride(),
        KH=w.shape[2], KW=w.shape[3], TILE_H=tile.height, TILE_W=tile.width, CHANNELS=tile.channels,
        **dot_widths(tile.channels, c, x.dtype, precision), BLOCK_M=block_m, TRANSPOSED=transposed,
        PRECISION=precision, STRIP=b.strip, GROUPED=g > 1, POSITIONS=positions, FETCH=fetch,
        STAGES=stages, NHWC=nhwc, PIXELS=b.pixels, num_warps=warps,
        maxnreg=persistent_registers(PROGRAMS_PER_SM, warps), **launch_options(x.device),
    )
    return b.out, b.out_mask, b.reach


def _reach_conv(x, w, in_mask, out_shape, attrs, tile, transposed, precision, b, positions, fetch, stages, warps, nhwc,
                block_tiles):
    """masked_conv's one-kernel form (checked there): a program a block of strips, as many as leave a grid of
    at least _programs() programs (up to `block_tiles` tiles' worth)."""
    check_tile("masked_conv", tile)
    check_tensors("masked_conv", dtype=torch.int32, in_mask=in_mask, shape=tile.grid(x.shape))
    _check_masks("masked_conv", b, in_mask, out_shape, tile)
    n, c, h, wd = x.shape
    m = out_shape[1]
    _, cb, ith, itw = in_mask.shape
    _, ocb, oth, otw = b.out_mask.shape
    strips = n * oth * triton.cdiv(otw, b.strip)
    block_s = max(1, block_tiles // b.strip)
    while block_s > 1 and triton.cdiv(strips, block_s) < _programs(x.device):
        block_s //= 2
    _reach_conv_kernel[(triton.cdiv(strips, block_s),)](
        x, w, b.out, in_mask, b.out_mask, b.reach, b.written, b.work,
        c, h, wd, m, out_shape[2], out_shape[3], cb, ith, itw, ocb, oth, otw, strips,
        *_geometry(attrs), *weight_strides(w, transposed, c, m), *b.out.stride(),
        KH=w.shape[2], KW=w.shape[3], TILE_H=tile.height, TILE_W=tile.width, CHANNELS=tile.channels,
        **dot_widths(tile.channels, c, x.dtype, precision), BLOCK_M=max(16, min(64, triton.next_power_of_2(m))),
        TRANSPOSED=transposed, PRECISION=precision, STRIP=b.strip, BLOCK_S=block_s, POSITIONS=positions,
        FETCH=fetch, STAGES=stages, NHWC=nhwc, num_warps=warps,
        **launch_options(x.device),
    )


def _channels_last(name: str, t: torch.Tensor) -> bool:
    """Whether t is stored channels last (else NCHW); refuses any other storage by name."""
    if t.is_contiguous():
        return False
    if not t.is_contiguous(memory_format=torch.channels_last):
        raise KernelInputError(f"masked_conv: '{name}' must be contiguous, in NCHW or channels-last storage")
    return True


def persistent_registers(per_sm: int, num_warps: int) -> int:
    """A persistent grid's cap on a thread's registers (the launch's maxnreg): all `per_sm` programs of an SM
    must fit in its register file at once, else the grid runs in two waves (Triton 3.6 built the fp32 layer
    kernel with 142 registers, 3 of its 4 programs an SM: idle, it took 6.3 us on an H200, where the forms
    that fit took 4.3-4.7, bench (h)). ptxas gives a thread registers in steps of 8."""
    return min(255, REGISTERS_PER_SM // (per_sm * num_warps * 32) // 8 * 8)


@functools.lru_cache
def _programs(device: torch.device, per_sm: int = PROGRAMS_PER_SM) -> int:
    """The persistent conv's grid: `per_sm` programs per SM on a GPU; in the interpreter a few, so that tests
    see programs that visit several strips."""
    if device.type != "cuda":
        return 3
    return per_sm * torch.cuda.get_device_properties(device).multi_processor_count
