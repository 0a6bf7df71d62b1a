"""What the kernels share: launcher checks, a tile's offsets, a tile's edge bits (runtime/tiles.py format:
bit r for an active row, bit 16 + c for an active column)."""
from __future__ import annotations

import torch
import triton
import triton.language as tl

COLUMN_SHIFT = tl.constexpr(16)  # a plain global is refused by the compiler (not by the interpreter)


class KernelInputError(ValueError):
    """A launcher was given tensors it cannot run on: says which, and what it expected."""


def check_tensors(kernel: str, shape=None, dtype=torch.float32, **tensors) -> None:
    device = None
    for name, t in tensors.items():
        if t is None:
            continue
        if t.dtype != dtype:
            raise KernelInputError(f"{kernel}: '{name}' is {t.dtype}, expected {dtype}")
        if shape is not None and tuple(t.shape) != tuple(shape):
            raise KernelInputError(f"{kernel}: '{name}' has shape {tuple(t.shape)}, expected {tuple(shape)}")
        if not t.is_contiguous():
            raise KernelInputError(f"{kernel}: '{name}' must be contiguous")
        if device is not None and t.device != device:
            raise KernelInputError(f"{kernel}: '{name}' is on {t.device}, the others on {device}")
        device = t.device


def check_tile(kernel: str, tile) -> None:
    for what, size in (("height", tile.height), ("width", tile.width)):
        if size & (size - 1):
            raise KernelInputError(f"{kernel}: tile {what} {size} is not a power of two (Triton's block shapes)")


@triton.jit
def tile_index(pid, CB, TH, TW):
    """A program's (batch, channel block, tile row, tile column), one program per mask element."""
    return pid // (TW * TH * CB), (pid // (TW * TH)) % CB, (pid // TW) % TH, pid % TW


@triton.jit
def tile_offsets(n, cb, th, tw, C, H, W, TILE_H: tl.constexpr, TILE_W: tl.constexpr, BLOCK_C: tl.constexpr,
                 CHANNELS: tl.constexpr):
    """Offsets (BLOCK_C, TILE_H, TILE_W) of one (channel block, tile) of an NCHW tensor, and which are inside."""
    c = cb * CHANNELS + tl.arange(0, BLOCK_C)[:, None, None]
    h = th * TILE_H + tl.arange(0, TILE_H)[None, :, None]
    w = tw * TILE_W + tl.arange(0, TILE_W)[None, None, :]
    inside = (tl.arange(0, BLOCK_C)[:, None, None] < CHANNELS) & (c < C) & (h < H) & (w < W)
    return ((n * C + c) * H + h) * W + w, inside


@triton.jit
def edge_bits(nonzero, TILE_H: tl.constexpr, TILE_W: tl.constexpr):
    """(BLOCK_C, TILE_H, TILE_W) bool -> int32: rows with a non-zero in bits 0.., columns in bits 16.."""
    return tl.sum(tile_bits(tl.max(nonzero.to(tl.int32), axis=0)[None, :, :], TILE_H, TILE_W), axis=0)


@triton.jit
def tile_bits(pixels, TILE_H: tl.constexpr, TILE_W: tl.constexpr):
    """(T, TILE_H, TILE_W) int32 0/1 -> (T,) the edge bits of each of T tiles."""
    rows = tl.max(pixels, axis=2)
    cols = tl.max(pixels, axis=1)
    return (tl.sum(rows << tl.arange(0, TILE_H)[None, :], axis=1)
            | tl.sum(cols << (COLUMN_SHIFT + tl.arange(0, TILE_W)[None, :]), axis=1))
