"""Torch eager references of the kernels' contracts (the same arguments and results), for the tests.

Each follows the NumPy specification in runtime/ (tiles.py for masks, numpy_incremental.py for the
rules) with torch ops, so a kernel is checked against two independent implementations.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from ._common import to_tf32

COLUMN_SHIFT = 16


def _blocks(nonzero: torch.Tensor, tile) -> torch.Tensor:
    """(N, C, H, W) bool -> (N, CB, TH, tile h, TW, tile w): any channel of the block set at the pixel."""
    n, c, h, w = nonzero.shape
    _, cb, th, tw = tile.grid(nonzero.shape)
    padded = F.pad(nonzero, (0, tw * tile.width - w, 0, th * tile.height - h, 0, cb * tile.channels - c))
    return padded.reshape(n, cb, tile.channels, th, tile.height, tw, tile.width).any(dim=2)


def _edge_bits(pixels: torch.Tensor, tile) -> torch.Tensor:
    """(..., TH, tile h, TW, tile w) bool -> (..., TH, TW) int32."""
    rows = pixels.any(dim=-1).to(torch.int64)  # (..., TH, h, TW)
    cols = pixels.any(dim=-3).to(torch.int64)  # (..., TH, TW, w)
    row_w = 1 << torch.arange(tile.height, device=pixels.device)
    col_w = 1 << (COLUMN_SHIFT + torch.arange(tile.width, device=pixels.device))
    bits = (rows * row_w[:, None]).sum(-2) | (cols * col_w).sum(-1)  # integer einsum has no CUDA kernel
    return torch.where(bits >= 2**31, bits - 2**32, bits).to(torch.int32)


def tile_mask(x: torch.Tensor, tile) -> torch.Tensor:
    return _edge_bits(_blocks(x != 0, tile), tile)


def mask_pixels(mask: torch.Tensor, tile, height: int, width: int) -> torch.Tensor:
    """(N, CB, TH, TW) int32 -> (N, CB, H, W) bool: row bit and column bit set."""
    bits = mask.to(torch.int64)[..., None] & 0xFFFFFFFF
    rows = (bits >> torch.arange(tile.height, device=mask.device)) & 1
    cols = (bits >> (COLUMN_SHIFT + torch.arange(tile.width, device=mask.device))) & 1
    pix = (rows[..., :, None] & cols[..., None, :]).bool()  # (N, CB, TH, TW, h, w)
    n, cb, th, tw = mask.shape
    return pix.permute(0, 1, 2, 4, 3, 5).reshape(n, cb, th * tile.height, tw * tile.width)[..., :height, :width]


def sparsify(x, residual, rolling, scale, threshold, rolling_weight, tile, storage=torch.float32):
    """The Triton kernel's contract: returns (y↑ in `storage`, a dtype or "tf32": float32 rounded to TF32,
    the kernel's tf32=True, and mask); residual, rolling and scale change in place."""
    k = threshold * scale.reshape(-1, 1, 1, 1)  # one scale per batch row
    carried = residual + x
    rounded = torch.where(k > 0, k * torch.floor(0.5 + carried / torch.where(k > 0, k, 1.0)), carried)
    emitted = torch.where(x != 0, rounded, 0.0)  # an unchanged value holds its residual
    emitted = to_tf32(emitted) if storage == "tf32" else emitted.to(storage)
    residual.copy_(carried - emitted.float())
    rolling.add_(rolling_weight * (x - rolling))
    scale.copy_(torch.sqrt(torch.mean(rolling.double().reshape(len(x), -1) ** 2, dim=1)).float())
    return emitted, tile_mask(emitted, tile)


def _reached_pixels(marked: torch.Tensor, out_shape, kernel, attrs, transposed: bool) -> torch.Tensor:
    """(N, CB, H, W) bool -> (N, CB, HO, WO) bool: output pixels each block's marked pixels reach."""
    n, cb, h, w = marked.shape
    flat = marked.reshape(n * cb, 1, h, w).float()
    ones = torch.ones((1, 1) + tuple(kernel), device=marked.device)
    strides, pads, dilations = attrs["strides"], attrs["pads"], attrs["dilations"]
    if transposed:
        full = F.conv_transpose2d(flat, ones, stride=strides, dilation=dilations,
                                  output_padding=attrs.get("output_padding", (0, 0)))
        full = F.pad(full, (0, max(0, out_shape[3] + pads[1] - full.shape[3]), 0,
                            max(0, out_shape[2] + pads[0] - full.shape[2])))
        reached = full[..., pads[0]:pads[0] + out_shape[2], pads[1]:pads[1] + out_shape[3]]
    else:
        padded = F.pad(flat, (pads[1], pads[3], pads[0], pads[2]))
        reached = F.conv2d(padded, ones, stride=strides, dilation=dilations)[..., :out_shape[2], :out_shape[3]]
    return (reached > 0).reshape(n, cb, out_shape[2], out_shape[3])


def reached_pixels(in_mask, in_shape, out_shape, kernel, attrs, tile, transposed=False) -> torch.Tensor:
    """(N, HO, WO) bool: the output pixels whose receptive fields meet a pixel the input mask marks."""
    marked = mask_pixels(in_mask, tile, in_shape[2], in_shape[3])
    return _reached_pixels(marked, out_shape, kernel, attrs, transposed).any(dim=1)


def pixel_units(pixels: torch.Tensor, tile, strip: int) -> torch.Tensor:
    """(N, H, W) -> 1-D, in the order of a pixel work list's units: strips of `strip` tiles along each tile
    row, each tile's pixels row by row (the image padded with zeros to whole strips)."""
    n, h, w = pixels.shape
    th, tw = -(-h // tile.height), -(-w // tile.width)
    tw = -(-tw // strip) * strip
    padded = F.pad(pixels, (0, tw * tile.width - w, 0, th * tile.height - h))
    return padded.reshape(n, th, tile.height, tw, tile.width).permute(0, 1, 3, 2, 4).reshape(-1)


def tile_bitmaps(pixels: torch.Tensor, tile, strip: int) -> torch.Tensor:
    """(N, H, W) bool -> int32 (tiles,): each tile's pixels as bits (row-major), in pixel_units' tile order."""
    units = pixel_units(pixels, tile, strip).reshape(-1, tile.height * tile.width).to(torch.int64)
    return (units << torch.arange(tile.height * tile.width, device=units.device)).sum(1).to(torch.int32)


def conv_mask(in_mask, in_shape, out_shape, kernel, attrs, tile, transposed=False):
    """(output mask, reach) as the Triton kernel writes them: each output channel takes the pixels the blocks
    of its group's input channels reach, each output block the union of its channels'."""
    reached = _reached_pixels(mask_pixels(in_mask, tile, in_shape[2], in_shape[3]), out_shape, kernel, attrs,
                              transposed)
    n, c, m, group = in_shape[0], in_shape[1], out_shape[1], attrs.get("group", 1)
    per_channel = reached.repeat_interleave(tile.channels, dim=1)[:, :c]  # each input channel's block's
    per_output = per_channel.reshape(n, group, c // group, *reached.shape[2:]).any(dim=2)
    per_output = per_output.repeat_interleave(m // group, dim=1)
    reach = _blocks(reached, _one_block(tile)).any(dim=-1).any(dim=-2).to(torch.int32)
    return _edge_bits(_blocks(per_output, tile), tile), reach


def _one_block(tile):
    return type(tile)(tile.height, tile.width, 1)


def masked_conv(x, w, in_mask, out_shape, attrs, tile, transposed=False):
    """(y↑, output mask, reach): the conv of the marked pixels only, on the reached tiles only."""
    marked = mask_pixels(in_mask, tile, x.shape[2], x.shape[3])
    x = torch.where(marked.repeat_interleave(tile.channels, dim=1)[:, : x.shape[1]], x, 0.0)
    pads, group = attrs["pads"], attrs.get("group", 1)
    xd, wd = x.double(), w.double()  # (on a GPU, cuDNN's float32 convs round to TF32 by default)
    if transposed:
        y = F.conv_transpose2d(xd, wd, stride=attrs["strides"], dilation=attrs["dilations"], groups=group,
                               output_padding=attrs.get("output_padding", (0, 0)))
        y = y[..., pads[0]:y.shape[2] - pads[2], pads[1]:y.shape[3] - pads[3]]
    else:
        y = F.conv2d(F.pad(xd, (pads[1], pads[3], pads[0], pads[2])), wd, stride=attrs["strides"],
                     dilation=attrs["dilations"], groups=group)
    y = y.to(x.dtype)
    out_mask, reach = conv_mask(in_mask, x.shape, out_shape, w.shape[2:], attrs, tile, transposed)
    area = (out_mask != 0).repeat_interleave(tile.channels, 1).repeat_interleave(tile.height, 2)
    area = area.repeat_interleave(tile.width, 3)
    return y * area[:, : out_shape[1], : out_shape[2], : out_shape[3]], out_mask, reach


def unary_increment(op, x, acc, alpha=0.0, update=False):
    """f(acc + x↑) - f(acc) (zero where x↑ is: an inactive tile's), acc += x↑ if asked."""
    f = {"Relu": torch.relu, "LeakyRelu": lambda v: F.leaky_relu(v, alpha), "Sigmoid": torch.sigmoid,
         "Tanh": torch.tanh, "Swish": lambda v: v * torch.sigmoid(alpha * v), "HardSwish": F.hardswish,
         "Clip": lambda v: torch.clamp(v, 0, alpha), "Elu": lambda v: F.elu(v, alpha)}[op]
    y = f(acc + x) - f(acc)
    if update:
        acc.add_(x)
    return y
