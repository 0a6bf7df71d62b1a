"""Tile masks: one bool per (batch, channel block, tile row, tile column) of an NCHW tensor.

A mask element is True when any value in its tile of its channel block may
be non-zero; an inactive tile is exactly zero. Tensors of other ranks carry
a single element (active or not): they are computed densely.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view


@dataclass(frozen=True)
class TileSpec:
    height: int = 4
    width: int = 4
    channels: int = 32  # channel-block size

    def grid(self, shape) -> tuple[int, ...]:
        if len(shape) != 4:
            return (1,)
        n, c, h, w = shape
        return (n, -(-c // self.channels), -(-h // self.height), -(-w // self.width))


def _padded_blocks(x: np.ndarray, spec: TileSpec) -> np.ndarray:
    n, c, h, w = x.shape
    gn, gc, gh, gw = spec.grid(x.shape)
    pad = ((0, 0), (0, gc * spec.channels - c), (0, gh * spec.height - h), (0, gw * spec.width - w))
    return np.pad(x, pad).reshape(n, gc, spec.channels, gh, spec.height, gw, spec.width)


def tile_mask(x: np.ndarray, spec: TileSpec) -> np.ndarray:
    """The exact mask of x: which tiles hold a non-zero."""
    if x.ndim != 4:
        return np.array([bool(np.any(x))])
    return _padded_blocks(x != 0, spec).any(axis=(2, 4, 6))


def pixel_activity(x: np.ndarray) -> np.ndarray:
    """(N, H, W): pixels where any channel is non-zero."""
    return np.any(x != 0, axis=1)


def spatial_tiles(pixels: np.ndarray, spec: TileSpec) -> np.ndarray:
    """(N, H, W) pixel map -> (N, TH, TW) tile map (any)."""
    n, h, w = pixels.shape
    th, tw = -(-h // spec.height), -(-w // spec.width)
    padded = np.pad(pixels, ((0, 0), (0, th * spec.height - h), (0, tw * spec.width - w)))
    return padded.reshape(n, th, spec.height, tw, spec.width).any(axis=(2, 4))


def tiles_to_pixels(tiles: np.ndarray, spec: TileSpec, height: int, width: int) -> np.ndarray:
    """(..., TH, TW) tile map -> (..., H, W) pixel map."""
    return np.repeat(np.repeat(tiles, spec.height, axis=-2), spec.width, axis=-1)[..., :height, :width]


def reach(pixels: np.ndarray, kernel, strides, pads, dilations, out_hw) -> np.ndarray:
    """Output pixels whose window (kernel, stride, padding, dilation) holds an active input pixel.

    pixels: (..., H, W) bool. This is the pixel-precise halo: an output tile
    becomes active only if its receptive field meets a non-zero input pixel.
    """
    lead = pixels.shape[:-2]
    flat = pixels.reshape((-1,) + pixels.shape[-2:])
    padded = np.pad(flat, ((0, 0), (pads[0], pads[2]), (pads[1], pads[3])))
    extent = [d * (k - 1) + 1 for k, d in zip(kernel, dilations)]
    need = [(o - 1) * s + e for o, s, e in zip(out_hw, strides, extent)]
    padded = np.pad(padded, ((0, 0), (0, max(need[0] - padded.shape[1], 0)), (0, max(need[1] - padded.shape[2], 0))))
    win = sliding_window_view(padded, extent, axis=(1, 2))[:, :: strides[0], :: strides[1], :: dilations[0], :: dilations[1]]
    return win[:, : out_hw[0], : out_hw[1]].any(axis=(-2, -1)).reshape(lead + tuple(out_hw))


def active_fraction(mask: np.ndarray) -> float:
    return float(mask.mean()) if mask.size else 0.0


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


__all__ = ["TileSpec", "tile_mask", "pixel_activity", "spatial_tiles", "tiles_to_pixels", "reach",
           "active_fraction", "count", "tile_pixels", "block_channels"]
