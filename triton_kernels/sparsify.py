"""Fused sparsify-plus-mask: one pass over an increment rounds it, carries the residual, updates the
rolling scale statistics and writes the tile mask (DESIGN.md section 3, the NumPy rule in
runtime/executors/numpy_incremental.py: `_sparsify`).

    carried = residual + x↑
    y↑      = k · floor(0.5 + carried / k)      (carried itself when k = 0)
    residual = carried - y↑
    rolling += w · (x↑ - rolling);  sumsq += Σ rolling²   (the next step's scale: sqrt(sumsq / numel))
    mask    = the edge bits of y↑ per (channel block, tile)
"""
from __future__ import annotations

import torch
import triton
import triton.language as tl

from ._common import check_tensors, edge_bits, tile_index, tile_offsets


@triton.jit
def _sparsify_kernel(
    # pointers
    x_ptr, residual_ptr, rolling_ptr, out_ptr, mask_ptr, sumsq_ptr, scale_ptr,
    # sizes
    C, H, W, CB, TH, TW,
    # rule
    threshold, rolling_weight,
    # meta
    TILE_H: tl.constexpr, TILE_W: tl.constexpr, BLOCK_C: tl.constexpr, CHANNELS: tl.constexpr,
):
    pid = tl.program_id(0)  # one program per (batch, channel block, tile row, tile column)
    n, cb, th, tw = tile_index(pid, CB, TH, TW)
    offsets, inside = tile_offsets(n, cb, th, tw, C, H, W, TILE_H, TILE_W, BLOCK_C, CHANNELS)
    x = tl.load(x_ptr + offsets, mask=inside, other=0.0)
    residual = tl.load(residual_ptr + offsets, mask=inside, other=0.0)
    rolling = tl.load(rolling_ptr + offsets, mask=inside, other=0.0)
    k = threshold * tl.load(scale_ptr)
    carried = residual + x
    safe_k = tl.where(k > 0, k, 1.0)
    emitted = tl.where(k > 0, k * tl.floor(0.5 + tl.math.div_rn(carried, safe_k)), carried)
    tl.store(out_ptr + offsets, emitted, mask=inside)
    tl.store(residual_ptr + offsets, carried - emitted, mask=inside)
    rolling = rolling + rolling_weight * (x - rolling)
    tl.store(rolling_ptr + offsets, rolling, mask=inside)
    tl.atomic_add(sumsq_ptr, tl.sum(tl.sum(tl.sum(rolling * rolling, axis=2), axis=1), axis=0))
    tl.store(mask_ptr + pid, edge_bits(emitted != 0, TILE_H, TILE_W))


def sparsify(x: torch.Tensor, residual: torch.Tensor, rolling: torch.Tensor, scale: torch.Tensor, threshold: float,
             rolling_weight: float, tile, out: torch.Tensor | None = None, mask: torch.Tensor | None = None,
             sumsq: torch.Tensor | None = None):
    """Round x↑ (N, C, H, W float32) with the carried residual; residual, rolling and scale (a 0-d tensor,
    read before it is updated) change in place. Returns (y↑, mask int32 (N, CB, TH, TW)). `out`, `mask`
    and `sumsq` (a 1-element float32 scratch) may be planned buffers."""
    check_tensors("sparsify", x=x, residual=residual, rolling=rolling, shape=x.shape)
    n, c, h, w = x.shape
    grid_shape = tile.grid(x.shape)
    out = torch.empty_like(x) if out is None else out
    mask = torch.empty(grid_shape, dtype=torch.int32, device=x.device) if mask is None else mask
    sumsq = torch.zeros(1, dtype=torch.float32, device=x.device) if sumsq is None else sumsq.zero_()
    _, cb, th, tw = grid_shape
    _sparsify_kernel[(n * cb * th * tw,)](
        x, residual, rolling, out, mask, sumsq, scale,
        c, h, w, cb, th, tw,
        float(threshold), float(rolling_weight),
        TILE_H=tile.height, TILE_W=tile.width, BLOCK_C=triton.next_power_of_2(tile.channels), CHANNELS=tile.channels,
    )
    scale.copy_(torch.sqrt(sumsq / x.numel()).reshape(scale.shape))
    return out, mask
