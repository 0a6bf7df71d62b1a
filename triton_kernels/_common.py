"""What the kernels share: launcher checks, how they launch, a tile's offsets, a tile's edge bits
(runtime/tiles.py format: bit r for an active row, bit 16 + c for an active column)."""
from __future__ import annotations

import contextlib
import functools
import os
import sys

import torch
import triton
import triton.language as tl

COLUMN_SHIFT = tl.constexpr(16)  # a plain global is refused by the compiler (not by the interpreter)


TF32_TAIL_BITS = 13  # float32's mantissa bits that TF32 drops
# (added to a float32's bits, then kept: rounded to the nearest TF32 value, ties away from zero)
TF32_HALF, TF32_KEEP = tl.constexpr(1 << (TF32_TAIL_BITS - 1)), tl.constexpr(~((1 << TF32_TAIL_BITS) - 1))


def to_tf32(x: torch.Tensor) -> torch.Tensor:
    """float32 values rounded to the nearest TF32 one (ties away from zero: the 13 low mantissa bits
    cleared), as float32."""
    return ((x.contiguous().view(torch.int32) + TF32_HALF.value) & TF32_KEEP.value).view(torch.float32)


@triton.jit
def tf32_rounded(x):
    """to_tf32 in a kernel."""
    return ((x.to(tl.int32, bitcast=True) + TF32_HALF) & TF32_KEEP).to(tl.float32, bitcast=True)


def check_storage(kernel: str, out: torch.Tensor, tf32: bool) -> None:
    """A gating kernel's y↑ buffer: float32 or float16, float32 where it rounds y↑ to TF32."""
    if out.dtype not in (torch.float32, torch.float16) or (tf32 and out.dtype != torch.float32):
        raise KernelInputError(f"{kernel}: 'out' is {out.dtype}; y↑ is stored as float32 or float16 (float32 "
                               f"rounded to TF32)")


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


# Programmatic dependent launch (Hopper and later): a kernel launched so is scheduled while the one before it
# in the stream still runs, so a step of short kernels (a sparse step's are a few microseconds each, about
# as long as a launch) overlaps each launch with the kernel before. Every kernel waits for the one before
# it to finish (its memory visible) first thing, then lets the next launch: the order of the stream's work
# is unchanged. EVCONV_DEPENDENT_LAUNCH=0 launches as before (bench_gpu compares the two).
DEPENDENT_LAUNCH = os.environ.get("EVCONV_DEPENDENT_LAUNCH", "1") != "0"


@contextlib.contextmanager
def set_within(module, name: str, value):
    """`module.name` is `value` inside the block and what it was after it (a benchmark's sweep of a launch
    default)."""
    before = getattr(module, name)
    setattr(module, name, value)
    try:
        yield
    finally:
        setattr(module, name, before)


def dependent_launches(on: bool):
    """Kernels launched inside the block with programmatic dependent launch on or off (a benchmark's A/B)."""
    return set_within(sys.modules[__name__], "DEPENDENT_LAUNCH", on)


@functools.lru_cache(maxsize=None)
def _has_dependent_launch(device: torch.device) -> bool:
    return device.type == "cuda" and torch.cuda.get_device_capability(device)[0] >= 9


def launch_options(device: torch.device) -> dict:
    """A kernel's launch keywords for `device`: launch_pdl and the kernel's PDL (its wait_for_previous)."""
    on = DEPENDENT_LAUNCH and _has_dependent_launch(torch.device(device))
    return dict(PDL=on, launch_pdl=on)


@triton.jit
def wait_for_previous(PDL: tl.constexpr):
    """A kernel's first step: with PDL (launched dependent), wait until the kernel before it in the stream
    has finished and its writes are visible, then let the kernel after it launch (it waits in turn)."""
    if PDL:
        tl.extra.cuda.gdc_wait()
        tl.extra.cuda.gdc_launch_dependents()


# tiles a program of the elementwise kernels covers along a tile row: at one tile a program, the 12
# sparsifiers of an event_flow FireNet step took 248 us of its 737 us of kernels on an H100 (20 us each, two
# same-address atomics a program), the 20 increment kernels 163 us; a strip reads contiguous rows, one
# atomic each (not yet measured on a card). A program holds at most ELEMENTWISE_BLOCK elements (the default
# 4x4 tiles of 32 channels, 4 a strip): a larger tile takes a shorter strip, and one past that more warps (on
# sm_90 a strip of four 16x8 x 8-channel tiles spilled 600-840 bytes a thread in the sparsifier). Eight
# warps to a block (four until 2026-12-22): on an H100 (bench (i)) the unary increment 10.0 -> 7.4 us at
# 32 x 128 x 128, the others within 3% or faster (the ConvGRU product sum 10% at 260 x 346)
ELEMENTWISE_STRIP = 4
ELEMENTWISE_BLOCK = 2048
ELEMENTWISE_WARPS = 8


def elementwise_launch(tile) -> tuple[int, int]:
    """(tiles a strip, warps a program) of the elementwise kernels for `tile`."""
    per_tile = triton.next_power_of_2(tile.channels) * tile.height * tile.width
    strip = ELEMENTWISE_STRIP
    while strip > 1 and strip * per_tile > ELEMENTWISE_BLOCK:
        strip //= 2
    return strip, min(16, ELEMENTWISE_WARPS * max(1, strip * per_tile // ELEMENTWISE_BLOCK))


def grid_args(x, tile):
    """A launch over (batch, channel block, tile row, strip of tiles): grid, sizes, meta."""
    n, c, h, w = x.shape
    _, cb, th, tw = tile.grid(x.shape)
    strip, warps = elementwise_launch(tile)
    strips = triton.cdiv(tw, strip)
    return (n * cb * th * strips,), (c, h, w, cb, th, tw, strips), dict(
        TILE_H=tile.height, TILE_W=tile.width, BLOCK_C=triton.next_power_of_2(tile.channels), CHANNELS=tile.channels,
        STRIP=strip, num_warps=warps, **launch_options(x.device))


@triton.jit
def tile_index(pid, CB, TH, TS):
    """A program's (batch, channel block, tile row, strip of tiles in the row), one program per strip."""
    return pid // (TS * TH * CB), (pid // (TS * TH)) % CB, (pid // TS) % TH, pid % TS


@triton.jit
def tile_offsets(n, cb, th, ts, C, H, W, TILE_H: tl.constexpr, TILE_W: tl.constexpr, BLOCK_C: tl.constexpr,
                 CHANNELS: tl.constexpr, STRIP: tl.constexpr):
    """Offsets (BLOCK_C, TILE_H, STRIP * TILE_W) of one channel block of the STRIP tiles ts * STRIP.. of a
    tile row of an NCHW tensor, which are inside, and the tiles' columns (STRIP,). A strip's row is one run
    along the last axis, so the compiler reads it along the row: as (BLOCK_C, TILE_H, STRIP, TILE_W), Triton
    3.6 gave a warp's 32 lanes 32 channels, 16 bytes each (on an H200 bench (j)'s probe of the sparsifier's
    traffic moved 1.7 TB/s so, 4.8 as rows, at 64 x 128 x 128); `as_tiles` gives the tiles' axes to reduce."""
    c = cb * CHANNELS + tl.arange(0, BLOCK_C)[:, None, None]
    h = th * TILE_H + tl.arange(0, TILE_H)[None, :, None]
    tw = ts * STRIP + tl.arange(0, STRIP)
    w = ts * (STRIP * TILE_W) + tl.arange(0, STRIP * TILE_W)[None, None, :]
    inside = (tl.arange(0, BLOCK_C)[:, None, None] < CHANNELS) & (c < C) & (h < H) & (w < W)
    return ((n * C + c) * H + h) * W + w, inside, tw


@triton.jit
def as_tiles(block, TILE_W: tl.constexpr):
    """A (B, TILE_H, STRIP * TILE_W) block as (B, TILE_H, STRIP, TILE_W): the tiles of its strip on axis 2."""
    return tl.reshape(block, (block.shape[0], block.shape[1], block.shape[2] // TILE_W, TILE_W))


@triton.jit
def by_column(per_tile, TILE_W: tl.constexpr):
    """(STRIP,) a value a tile of the strip -> (1, 1, STRIP * TILE_W): each column's tile's, to broadcast
    over a block."""
    strip: tl.constexpr = per_tile.shape[0]
    columns = tl.reshape(tl.broadcast_to(per_tile[:, None], (strip, TILE_W)), (strip * TILE_W,))
    return tl.max_constancy(columns, TILE_W)[None, None, :]  # (the reshape hides it; vector loads need it)


@triton.jit
def edge_bits(nonzero, TILE_H: tl.constexpr, TILE_W: tl.constexpr):
    """(BLOCK_C, TILE_H, STRIP * TILE_W) bool -> (STRIP,) int32: each tile's rows with a non-zero in bits
    0.., its columns in bits 16.."""
    # each value's row and column bit, ORed over the block's channels and rows then each tile's columns:
    # two reductions (a max over channels, then over rows and columns and sums of shifted bits took five)
    block_c: tl.constexpr = nonzero.shape[0]
    columns: tl.constexpr = nonzero.shape[2]
    on = nonzero.to(tl.int32)
    column = tl.arange(0, columns)[None, None, :] % TILE_W
    bits = (on << tl.arange(0, TILE_H)[None, :, None]) | (on << (COLUMN_SHIFT + column))
    per_column = tl.reduce_or(tl.reshape(bits, (block_c * TILE_H, columns)), 0)
    return tl.reduce_or(tl.reshape(per_column, (columns // TILE_W, TILE_W)), 1)


@triton.jit
def tile_bits(pixels, TILE_H: tl.constexpr, TILE_W: tl.constexpr):
    """(T, TILE_H, TILE_W) int32 0/1 -> (T,) the edge bits of each of T tiles."""
    rows = tl.max(pixels, axis=2)
    cols = tl.max(pixels, axis=1)
    return (tl.sum(rows << tl.arange(0, TILE_H)[None, :], axis=1)
            | tl.sum(cols << (COLUMN_SHIFT + tl.arange(0, TILE_W)[None, :]), axis=1))
