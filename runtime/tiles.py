"""Tile masks: one int32 per (batch, channel block, tile row, tile column) of an NCHW tensor.

A mask element is 0 when its tile of its channel block is exactly zero. Else
it carries the tile's edge information, what a pixel-precise halo needs: bit
r (0-15) is set when tile row r holds a non-zero in some column, bit 16 + c
when tile column c holds one in some row. A convolution decides from these
bits alone which output tiles its receptive fields can reach (a pixel counts
as possibly active when both its row bit and its column bit are set), so the
mask format is what a kernel sees, and the union of two masks is their OR.
Tensors of other ranks carry a single element (active or not): they are
computed densely.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

EDGE_BITS = 16  # rows in bits 0-15, columns in bits 16-31: tiles up to 16 x 16
COLUMN_SHIFT = EDGE_BITS
DENSE_ACTIVE = np.int32(1)  # the one mask element of a tensor that is not 4-D, when active


@dataclass(frozen=True)
class TileSpec:
    height: int = 4
    width: int = 4
    channels: int = 32  # channel-block size

    def __post_init__(self):
        if not (1 <= self.height <= EDGE_BITS and 1 <= self.width <= EDGE_BITS and self.channels >= 1):
            raise ValueError(f"tile {self.height}x{self.width}x{self.channels}: height and width must be 1-{EDGE_BITS}, "
                             "channels at least 1")

    def grid(self, shape) -> tuple[int, ...]:
        if len(shape) != 4:
            return (1,)
        n, c, h, w = shape
        return (n, -(-c // self.channels), -(-h // self.height), -(-w // self.width))


def _blocks(x: np.ndarray, spec: TileSpec) -> np.ndarray:
    """(N, CB, TH, tile h, TW, tile w): any channel of the block non-zero at the pixel."""
    n, c, h, w = x.shape
    gn, gc, gh, gw = spec.grid(x.shape)
    pad = ((0, 0), (0, gc * spec.channels - c), (0, gh * spec.height - h), (0, gw * spec.width - w))
    return np.pad(x != 0, pad).reshape(n, gc, spec.channels, gh, spec.height, gw, spec.width).any(axis=2)


def _edge_bits(pixels: np.ndarray, spec: TileSpec) -> np.ndarray:
    """(..., TH, tile h, TW, tile w) bool -> (..., TH, TW) int32 row and column bits."""
    rows = pixels.any(axis=-1)  # (..., TH, tile h, TW)
    cols = pixels.any(axis=-3)  # (..., TH, TW, tile w)
    row_bits = np.einsum("...ahb,h->...ab", rows.astype(np.int64), np.int64(1) << np.arange(spec.height))
    col_bits = cols.astype(np.int64) @ (np.int64(1) << (COLUMN_SHIFT + np.arange(spec.width)))
    return (row_bits | col_bits).astype(np.uint32).view(np.int32)


def tile_mask(x: np.ndarray, spec: TileSpec) -> np.ndarray:
    """The exact mask of x: which tiles hold a non-zero, with their row and column bits."""
    if x.ndim != 4:
        return np.array([DENSE_ACTIVE if np.any(x) else 0], np.int32)
    return _edge_bits(_blocks(x, spec), spec)


def pixels_mask(pixels: np.ndarray, spec: TileSpec) -> np.ndarray:
    """(N, H, W) bool pixel map -> (N, TH, TW) mask of one channel block."""
    n, h, w = pixels.shape
    th, tw = -(-h // spec.height), -(-w // spec.width)
    padded = np.pad(pixels, ((0, 0), (0, th * spec.height - h), (0, tw * spec.width - w)))
    return _edge_bits(padded.reshape(n, th, spec.height, tw, spec.width), spec)


def mask_pixels(mask: np.ndarray, spec: TileSpec, height: int, width: int) -> np.ndarray:
    """(..., TH, TW) mask -> (..., H, W) pixels that may be non-zero: row bit and column bit both set."""
    bits = mask.view(np.uint32)[..., None]
    rows = (bits >> np.arange(spec.height, dtype=np.uint32)) & 1  # (..., TH, TW, tile h)
    cols = (bits >> (COLUMN_SHIFT + np.arange(spec.width, dtype=np.uint32))) & 1
    pix = (rows[..., :, None] & cols[..., None, :]).astype(bool)  # (..., TH, TW, tile h, tile w)
    lead = mask.shape[:-2]
    th, tw = mask.shape[-2:]
    pix = np.moveaxis(pix, -2, -3).reshape(lead + (th * spec.height, tw * spec.width))
    return pix[..., :height, :width]


def tile_rms(x: np.ndarray, spec: TileSpec) -> np.ndarray:
    """(N, CB, TH, TW): the RMS of each (channel block, tile) of x over its in-bounds elements."""
    n, c, h, w = x.shape
    gn, gc, gh, gw = spec.grid(x.shape)
    pad = ((0, 0), (0, gc * spec.channels - c), (0, gh * spec.height - h), (0, gw * spec.width - w))
    squares = np.pad(np.square(x, dtype=np.float64), pad).reshape(n, gc, spec.channels, gh, spec.height, gw, spec.width)
    counts = np.einsum("b,ij->bij", block_channels(spec, c), tile_pixels(spec, h, w))
    return np.sqrt(squares.sum(axis=(2, 4, 6)) / counts)


def expand(selected: np.ndarray, spec: TileSpec, shape) -> np.ndarray:
    """(N, CB, TH, TW) bool -> a bool of `shape` (N, C, H, W): every element of the selected tiles."""
    n, c, h, w = shape
    out = np.repeat(np.repeat(selected[:, np.arange(c) // spec.channels], spec.height, 2), spec.width, 3)
    return out[:, :, :h, :w]


def feeding_blocks(in_channels: int, out_channels: int, group: int, spec: TileSpec) -> np.ndarray:
    """(CB, OCB) bool: input channel block b feeds output channel block o, some channel of b being an input of
    some channel of o's group (in group 1 every block feeds every block; depthwise, block b feeds block b)."""
    cb, ocb = -(-in_channels // spec.channels), -(-out_channels // spec.channels)
    shares_group = np.zeros((cb * spec.channels, ocb * spec.channels), bool)  # (padding channels: no group)
    shares_group[:in_channels, :out_channels] = (np.arange(in_channels)[:, None] // (in_channels // group)
                                                 == np.arange(out_channels)[None, :] // (out_channels // group))
    return shares_group.reshape(cb, spec.channels, ocb, spec.channels).any(axis=(1, 3))


def active(mask: np.ndarray) -> np.ndarray:
    return mask != 0


def reach(pixels: np.ndarray, kernel, strides, pads, dilations, out_hw) -> np.ndarray:
    """Output pixels whose window (kernel, stride, padding, dilation) holds an active input pixel.

    pixels: (..., H, W) bool. This is the pixel-precise halo: an output tile
    becomes active only if its receptive field meets a possibly non-zero input pixel.
    """
    lead = pixels.shape[:-2]
    flat = pixels.reshape((-1,) + pixels.shape[-2:])
    padded = np.pad(flat, ((0, 0), (pads[0], pads[2]), (pads[1], pads[3])))
    extent = [d * (k - 1) + 1 for k, d in zip(kernel, dilations)]
    need = [(o - 1) * s + e for o, s, e in zip(out_hw, strides, extent)]
    padded = np.pad(padded, ((0, 0), (0, max(need[0] - padded.shape[1], 0)), (0, max(need[1] - padded.shape[2], 0))))
    out = np.zeros((flat.shape[0],) + tuple(out_hw), bool)
    for ky in range(kernel[0]):  # one shifted, strided slice a kernel position (an OR over a window view: 11x slower)
        for kx in range(kernel[1]):
            y, x = ky * dilations[0], kx * dilations[1]
            out |= padded[:, y:y + (out_hw[0] - 1) * strides[0] + 1:strides[0], x:x + (out_hw[1] - 1) * strides[1] + 1:strides[1]]
    return out.reshape(lead + tuple(out_hw))


def transposed_reach(pixels: np.ndarray, kernel, strides, pads, dilations, out_hw) -> np.ndarray:
    """Output pixels of a transposed convolution that an active input pixel scatters into:
    o = i * stride - pad_begin + k * dilation for every kernel position k."""
    lead, (h, w) = pixels.shape[:-2], pixels.shape[-2:]
    flat = pixels.reshape((-1, h, w))
    out = np.zeros((flat.shape[0],) + tuple(out_hw), bool)
    for ky in range(kernel[0]):
        for kx in range(kernel[1]):
            oy = np.arange(h) * strides[0] - pads[0] + ky * dilations[0]
            ox = np.arange(w) * strides[1] - pads[1] + kx * dilations[1]
            iy, ix = (oy >= 0) & (oy < out_hw[0]), (ox >= 0) & (ox < out_hw[1])
            out[:, oy[iy][:, None], ox[ix][None, :]] |= flat[:, iy][:, :, ix]
    return out.reshape(lead + tuple(out_hw))


def active_fraction(mask: np.ndarray) -> float:
    return float(np.mean(mask != 0)) if mask.size else 0.0


def count(mask: np.ndarray) -> int:
    return int(np.count_nonzero(mask))


def tile_pixels(spec: TileSpec, height: int, width: int) -> np.ndarray:
    """(TH, TW): how many in-bounds pixels each tile has (edge tiles are smaller)."""
    rows = np.minimum(spec.height, height - np.arange(0, height, spec.height))
    cols = np.minimum(spec.width, width - np.arange(0, width, spec.width))
    return np.outer(rows, cols)


def block_channels(spec: TileSpec, channels: int) -> np.ndarray:
    """How many real channels each channel block has."""
    return np.minimum(spec.channels, channels - np.arange(0, channels, spec.channels))


__all__ = ["TileSpec", "tile_mask", "pixels_mask", "mask_pixels", "tile_rms", "expand", "active", "reach",
           "transposed_reach", "feeding_blocks",
           "active_fraction", "count", "tile_pixels", "block_channels"]
