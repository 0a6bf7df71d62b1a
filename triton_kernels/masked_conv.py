"""Masked tile convolution (and transposed convolution) of an increment, driven by its tile mask.

Two kernels, both over output tiles (the NumPy specification is `masked_conv` / `masked_conv_transpose` in
runtime/executors/numpy_incremental.py):
- `_conv_mask_kernel` reads only the input mask: a pixel may be non-zero where its row and column bits
  are set; an output pixel is reached when its receptive field meets such a pixel (pixel-precise halo). It
  writes the output mask (edge bits of the reached pixels, the same for every output channel block) and,
  per (input channel block, output tile), whether the block reaches the tile: the work the conv does.
- `_masked_conv_kernel`, an implicit GEMM (`tl.dot`) per strip of STRIP output tiles x output-channel
  block: an unreached strip stores zeros and computes nothing; a reached one loops over the input channel
  blocks that reach it, and for each kernel position loads only the marked pixels (conditioned fetch).
The transposed convolution gathers: output o takes input i = (o + pad - k * dilation) / stride where that
divides. Groups > 1 are not handled here (the executor convolves those densely).
"""
from __future__ import annotations

import torch
import triton
import triton.language as tl

from ._common import COLUMN_SHIFT, KernelInputError, check_tensors, check_tile, pixel_bits

STORAGE = (torch.float32, torch.float16)  # bf16: Triton's interpreter mis-reads it, so CI could not check it
STRIP = 4  # output tiles per conv program, along a tile row: measured in tools/bench_gpu.py (a)


@triton.jit
def _source(oy, ox, ky: tl.constexpr, kx: tl.constexpr, H, W, SH, SW, PT, PL, DH, DW, TRANSPOSED: tl.constexpr):
    """Input pixel (iy, ix) that kernel position (ky, kx) of output pixel (oy, ox) reads, and whether it exists."""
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
        iy = tl.maximum(iy, 0)
        ix = tl.maximum(ix, 0)
    return iy, ix, valid


@triton.jit
def _marked(mask_ptr, n, cb, CB, ITH, ITW, iy, ix, valid, TILE_H: tl.constexpr, TILE_W: tl.constexpr):
    """1 where the input mask of block cb marks pixel (iy, ix): its row bit and its column bit are set."""
    bits = tl.load(mask_ptr + ((n * CB + cb) * ITH + iy // TILE_H) * ITW + ix // TILE_W, mask=valid, other=0)
    return (bits >> (iy % TILE_H)) & (bits >> (COLUMN_SHIFT + ix % TILE_W)) & 1


@triton.jit
def _conv_mask_kernel(
    # pointers
    in_mask_ptr, out_mask_ptr, reach_ptr,
    # sizes
    H, W, HO, WO, CB, ITH, ITW, OCB, OTH, OTW,
    # geometry
    SH, SW, PT, PL, DH, DW,
    # meta
    KH: tl.constexpr, KW: tl.constexpr, TILE_H: tl.constexpr, TILE_W: tl.constexpr, TRANSPOSED: tl.constexpr,
):
    pid = tl.program_id(0)  # one program per (batch, output tile row, output tile column)
    tw = pid % OTW
    th = (pid // OTW) % OTH
    n = pid // (OTW * OTH)
    oy = th * TILE_H + tl.arange(0, TILE_H)[:, None]
    ox = tw * TILE_W + tl.arange(0, TILE_W)[None, :]
    inside = (oy < HO) & (ox < WO)
    reached = tl.zeros((TILE_H, TILE_W), tl.int32)
    for cb in range(CB):
        block = tl.zeros((TILE_H, TILE_W), tl.int32)
        for ky in tl.static_range(KH):
            for kx in tl.static_range(KW):
                iy, ix, valid = _source(oy, ox, ky, kx, H, W, SH, SW, PT, PL, DH, DW, TRANSPOSED)
                block = block | _marked(in_mask_ptr, n, cb, CB, ITH, ITW, iy, ix, valid & inside, TILE_H, TILE_W)
        tl.store(reach_ptr + ((n * CB + cb) * OTH + th) * OTW + tw, tl.max(tl.max(block, axis=1), axis=0))
        reached = reached | block
    bits = pixel_bits(reached, TILE_H, TILE_W)
    for ocb in range(OCB):
        tl.store(out_mask_ptr + ((n * OCB + ocb) * OTH + th) * OTW + tw, bits)


@triton.jit
def _masked_conv_kernel(
    # pointers
    x_ptr, w_ptr, y_ptr, in_mask_ptr, out_mask_ptr, reach_ptr, written_ptr,
    # sizes
    C, H, W, M, HO, WO, CB, ITH, ITW, OCB, OTH, OTW,
    # geometry
    SH, SW, PT, PL, DH, DW,
    # meta
    KH: tl.constexpr, KW: tl.constexpr, TILE_H: tl.constexpr, TILE_W: tl.constexpr, CHANNELS: tl.constexpr,
    BLOCK_K: tl.constexpr, BLOCK_M: tl.constexpr, TRANSPOSED: tl.constexpr, PRECISION: tl.constexpr,
    PERSISTENT: tl.constexpr, STRIP: tl.constexpr,
):
    pid = tl.program_id(0)  # a strip of STRIP output tiles along a tile row (wider dots, longer rows of loads)
    OTS = tl.cdiv(OTW, STRIP)
    ts = pid % OTS
    th = (pid // OTS) % OTH
    n = pid // (OTS * OTH)
    p = tl.arange(0, TILE_H * TILE_W * STRIP)
    oy = th * TILE_H + p // (TILE_W * STRIP)
    ox = ts * TILE_W * STRIP + p % (TILE_W * STRIP)
    tw = ox // TILE_W  # each pixel's output tile column
    m = tl.program_id(1) * BLOCK_M + tl.arange(0, BLOCK_M)
    k = tl.arange(0, BLOCK_K)
    inside = (oy < HO) & (ox < WO)
    acc = tl.zeros((TILE_H * TILE_W * STRIP, BLOCK_M), tl.float32)
    tile_inside = tw < OTW
    reached = tl.max(tl.load(out_mask_ptr + ((n * OCB) * OTH + th) * OTW + tw, mask=tile_inside, other=0), axis=0) != 0
    store = True
    if PERSISTENT:  # y keeps zeros where nothing was written: clear only the strips written last step
        written = written_ptr + pid * tl.num_programs(1) + tl.program_id(1)
        store = reached | (tl.load(written) != 0)
        tl.store(written, reached.to(tl.int8))
    if reached:  # an unreached tile of a reached strip loads nothing, so it computes exact zeros
        for cb in range(CB):
            block_reach = tl.load(reach_ptr + ((n * CB + cb) * OTH + th) * OTW + tw, mask=tile_inside, other=0)
            if tl.max(block_reach, axis=0) != 0:
                c = cb * CHANNELS + k
                c_ok = (k < CHANNELS) & (c < C)
                for ky in tl.static_range(KH):
                    for kx in tl.static_range(KW):
                        iy, ix, valid = _source(oy, ox, ky, kx, H, W, SH, SW, PT, PL, DH, DW, TRANSPOSED)
                        marked = _marked(in_mask_ptr, n, cb, CB, ITH, ITW, iy, ix, valid & inside, TILE_H, TILE_W)
                        xv = tl.load(x_ptr + ((n * C + c[None, :]) * H + iy[:, None]) * W + ix[:, None],
                                     mask=(marked[:, None] != 0) & c_ok[None, :], other=0.0)
                        if TRANSPOSED:  # weights (C, M, KH, KW)
                            w_off = ((c[:, None] * M + m[None, :]) * KH + ky) * KW + kx
                        else:  # weights (M, C, KH, KW)
                            w_off = ((m[None, :] * C + c[:, None]) * KH + ky) * KW + kx
                        wv = tl.load(w_ptr + w_off, mask=c_ok[:, None] & (m[None, :] < M), other=0.0)
                        acc += tl.dot(xv, wv, input_precision=PRECISION)  # fp16 storage: fp32 sums
    if store:
        tl.store(y_ptr + ((n * M + m[None, :]) * HO + oy[:, None]) * WO + ox[:, None], acc.to(y_ptr.dtype.element_ty),
                 mask=inside[:, None] & (m[None, :] < M))


def _geometry(attrs):
    strides, pads, dilations = attrs["strides"], attrs["pads"], attrs["dilations"]
    if len(strides) != 2 or attrs.get("group", 1) != 1:
        raise KernelInputError(f"masked_conv: 2-D convolutions with group 1 only (got {len(strides)}-D, "
                               f"group {attrs.get('group', 1)})")
    return strides[0], strides[1], pads[0], pads[1], dilations[0], dilations[1]


def conv_mask(in_mask: torch.Tensor, in_shape, out_shape, kernel, attrs, tile, transposed=False,
              out_mask: torch.Tensor | None = None, reach: torch.Tensor | None = None):
    """The output mask (N, OCB, OTH, OTW) and the reach (N, CB, OTH, OTW: 1 where input channel block
    reaches the output tile) of a conv whose input has mask `in_mask` (N, CB, ITH, ITW)."""
    check_tile("conv_mask", tile)
    check_tensors("conv_mask", dtype=torch.int32, in_mask=in_mask, shape=tile.grid(in_shape))
    n, cb, ith, itw = in_mask.shape
    _, ocb, oth, otw = tile.grid(out_shape)
    out_mask = torch.empty((n, ocb, oth, otw), dtype=torch.int32, device=in_mask.device) if out_mask is None else out_mask
    reach = torch.empty((n, cb, oth, otw), dtype=torch.int32, device=in_mask.device) if reach is None else reach
    _conv_mask_kernel[(n * oth * otw,)](
        in_mask, out_mask, reach,
        in_shape[2], in_shape[3], out_shape[2], out_shape[3], cb, ith, itw, ocb, oth, otw,
        *_geometry(attrs),
        KH=kernel[0], KW=kernel[1], TILE_H=tile.height, TILE_W=tile.width, TRANSPOSED=transposed,
    )
    return out_mask, reach


def masked_conv(x: torch.Tensor, w: torch.Tensor, in_mask: torch.Tensor, out_shape, attrs, tile, transposed=False,
                out: torch.Tensor | None = None, out_mask: torch.Tensor | None = None, reach: torch.Tensor | None = None,
                precision: str = "ieee", written: torch.Tensor | None = None, strip: int = STRIP):
    """y↑ = conv(x↑, w) (no bias) on the tiles the mask reaches, zeros elsewhere; returns (y↑, out mask, reach).
    x (N, C, H, W) float32 or float16 (the storage: y↑ takes it, the sums are fp32); w (M, C, KH,
    KW), or (C, M, KH, KW) when transposed, of x's dtype; precision "ieee" (exact fp32) or "tf32" (fp32
    storage only). `written` (int8, `written_shape(...)`, zeros at first) with the same `out` every call
    makes the output persistent: only reached tiles, and those reached by the previous call, are stored,
    so an unreached tile costs no memory traffic at all. One program computes `strip` output tiles of a
    tile row (a power of two) and skips them all when none is reached."""
    if x.dtype not in STORAGE:
        raise KernelInputError(f"masked_conv: 'x' is {x.dtype}; storage dtypes: {', '.join(map(str, STORAGE))}")
    check_tensors("masked_conv", dtype=x.dtype, x=x, w=w)
    n, c, h, wd = x.shape
    m = w.shape[1] if transposed else w.shape[0]
    if (w.shape[0] if transposed else w.shape[1]) != c:
        raise KernelInputError(f"masked_conv: weights {tuple(w.shape)} do not take {c} input channels")
    out_mask, reach = conv_mask(in_mask, x.shape, out_shape, w.shape[2:], attrs, tile, transposed, out_mask, reach)
    out = torch.empty(out_shape, dtype=x.dtype, device=x.device) if out is None else out
    check_tensors("masked_conv", dtype=x.dtype, out=out)
    _, cb, ith, itw = in_mask.shape
    _, ocb, oth, otw = out_mask.shape
    block_m = _block_m(m)
    if strip & (strip - 1):
        raise KernelInputError(f"masked_conv: strip {strip} is not a power of two")
    if written is not None and (out is None or tuple(written.shape) != written_shape(out_shape, tile, strip)):
        raise KernelInputError(f"masked_conv: a persistent output needs `out` and `written` of shape "
                               f"{written_shape(out_shape, tile, strip)}")
    _masked_conv_kernel[(n * oth * triton.cdiv(otw, strip), triton.cdiv(m, block_m))](
        x, w, out, in_mask, out_mask, reach, out if written is None else written,
        c, h, wd, m, out_shape[2], out_shape[3], cb, ith, itw, ocb, oth, otw,
        *_geometry(attrs),
        KH=w.shape[2], KW=w.shape[3], TILE_H=tile.height, TILE_W=tile.width, CHANNELS=tile.channels,
        BLOCK_K=max(16, triton.next_power_of_2(min(tile.channels, c))), BLOCK_M=block_m, TRANSPOSED=transposed,
        PRECISION=precision, PERSISTENT=written is not None, STRIP=strip,
    )
    return out, out_mask, reach


def _block_m(m: int) -> int:
    return max(16, min(64, triton.next_power_of_2(m)))


def written_shape(out_shape, tile, strip: int = STRIP) -> tuple[int, ...]:
    """(programs over output strips, programs over output channels) of the masked conv's grid."""
    n, m, ho, wo = out_shape
    return (n * -(-ho // tile.height) * -(-(-(-wo // tile.width)) // strip), -(-m // _block_m(m)))
