"""One-pass kernels for what the torch op table would do in several launches: the tile mask of a tensor,
and the increment of a unary nonlinearity with its accumulator (DESIGN.md section 2):

    y↑ = f(x_acc + x↑) - f(x_acc)     on the tiles the input mask marks, 0 elsewhere
    x_acc += x↑                        in the same pass, when this node is the accumulator's last reader
"""
from __future__ import annotations

import torch
import triton
import triton.language as tl

from ._common import check_tensors, check_tile, edge_bits, tile_index, tile_offsets

UNARY_CODES = {"Relu": 0, "LeakyRelu": 1, "Sigmoid": 2, "Tanh": 3}


@triton.jit
def _tile_mask_kernel(x_ptr, mask_ptr, C, H, W, CB, TH, TW,
                      TILE_H: tl.constexpr, TILE_W: tl.constexpr, BLOCK_C: tl.constexpr, CHANNELS: tl.constexpr):
    pid = tl.program_id(0)
    n, cb, th, tw = tile_index(pid, CB, TH, TW)
    offsets, inside = tile_offsets(n, cb, th, tw, C, H, W, TILE_H, TILE_W, BLOCK_C, CHANNELS)
    x = tl.load(x_ptr + offsets, mask=inside, other=0.0)
    tl.store(mask_ptr + pid, edge_bits(x != 0, TILE_H, TILE_W))


@triton.jit
def _apply(x, OP: tl.constexpr, alpha):
    if OP == 0:
        return tl.maximum(x, 0.0)
    elif OP == 1:
        return tl.where(x >= 0, x, x * alpha)
    elif OP == 2:
        return 1.0 / (1.0 + tl.exp(-x))
    else:
        return 2.0 / (1.0 + tl.exp(-2.0 * x)) - 1.0


@triton.jit
def _unary_increment_kernel(x_ptr, acc_ptr, y_ptr, mask_ptr, alpha, C, H, W, CB, TH, TW,
                            OP: tl.constexpr, UPDATE: tl.constexpr, TILE_H: tl.constexpr, TILE_W: tl.constexpr,
                            BLOCK_C: tl.constexpr, CHANNELS: tl.constexpr):
    pid = tl.program_id(0)
    n, cb, th, tw = tile_index(pid, CB, TH, TW)
    offsets, inside = tile_offsets(n, cb, th, tw, C, H, W, TILE_H, TILE_W, BLOCK_C, CHANNELS)
    if tl.load(mask_ptr + pid) != 0:
        x = tl.load(x_ptr + offsets, mask=inside, other=0.0)
        acc = tl.load(acc_ptr + offsets, mask=inside, other=0.0)
        new = acc + x
        tl.store(y_ptr + offsets, _apply(new, OP, alpha) - _apply(acc, OP, alpha), mask=inside)
        if UPDATE:
            tl.store(acc_ptr + offsets, new, mask=inside)
    else:
        tl.store(y_ptr + offsets, tl.zeros((BLOCK_C, TILE_H, TILE_W), tl.float32), mask=inside)


def _grid_args(x, tile):
    n, c, h, w = x.shape
    _, cb, th, tw = tile.grid(x.shape)
    return (n * cb * th * tw,), (c, h, w, cb, th, tw), dict(
        TILE_H=tile.height, TILE_W=tile.width, BLOCK_C=triton.next_power_of_2(tile.channels), CHANNELS=tile.channels)


def tile_mask(x: torch.Tensor, tile, out: torch.Tensor | None = None) -> torch.Tensor:
    """The edge-bit mask (N, CB, TH, TW) int32 of an NCHW float32 tensor (runtime.tiles.tile_mask)."""
    check_tile("tile_mask", tile)
    check_tensors("tile_mask", x=x)
    out = torch.empty(tile.grid(x.shape), dtype=torch.int32, device=x.device) if out is None else out
    grid, sizes, meta = _grid_args(x, tile)
    _tile_mask_kernel[grid](x, out, *sizes, **meta)
    return out


def unary_increment(op: str, x: torch.Tensor, acc: torch.Tensor, mask: torch.Tensor, tile, alpha: float = 0.0,
                    update: bool = False, out: torch.Tensor | None = None) -> torch.Tensor:
    """y↑ = f(acc + x↑) - f(acc) where `mask` (x↑'s) marks a tile, else 0; `update` adds x↑ into acc too."""
    if op not in UNARY_CODES:
        raise ValueError(f"unary_increment: {op} has no kernel; kernels: {sorted(UNARY_CODES)}")
    check_tile("unary_increment", tile)
    check_tensors("unary_increment", x=x, acc=acc, shape=x.shape)
    out = torch.empty_like(x) if out is None else out
    grid, sizes, meta = _grid_args(x, tile)
    _unary_increment_kernel[grid](x, acc, out, mask, float(alpha), *sizes, OP=UNARY_CODES[op], UPDATE=update, **meta)
    return out
