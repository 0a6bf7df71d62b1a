"""Fused sparsify-plus-mask: one pass over an increment rounds it, carries the residual, updates the
rolling scale statistics and writes the tile mask (DESIGN.md section 3, the NumPy rule in
runtime/executors/numpy_incremental.py: `_sparsify`).

    carried = residual + x↑
    y↑      = k · floor(0.5 + carried / k) where x↑ != 0, else 0    (carried itself when k = 0; the element gate)
            = carried on the (channel block, tile) units whose RMS of carried passes k, else 0 (the tile gate)
    residual = carried - y↑
    rolling += w · (x↑ - rolling);  scale[n] = RMS of row n's rolling, from its change: the scale is
              sqrt((1 - w)² scale² + Σ (rolling² - ((1 - w) rolling_before)²) / numel of a row), since a
              value x↑ leaves at 0 only decays (the next step's k of row n: batched streams are rounded as
              each would be alone); the programs only add up the sums: finish_scales, launched after the
              kernel (or once a step for all of an executor's gates, packed in a ScalePack), writes the
              scales (a last program found by a counter every program added to cost each gating kernel a
              returning atomic and a serial tail: 9.1 -> 7.6 us at 32x128x128 without them, on an H200)
    mask    = the edge bits of y↑ per (channel block, tile)
    (y↑ stored as float16 for a half-precision conv, or rounded to TF32 for a TF32 one (`tf32`): the
    rounding stays in the residual, so the conv's own rounding of its input does not add up step by step)
Work that follows the activity (`skip=`, the executor's fast step): a strip of tiles that x↑'s mask marks
nowhere is not read. x↑ = 0 there, so nothing of it changes but y↑ (zeroed, and only where its old mask
says it was set: `out` and `mask` are the last call's) and its rolling averages, whose decay waits in a
step stamp per (channel block, tile) and is applied, (1 - w)^age, when the tile next moves; for the tile
gate, which may emit a held residual without new input once k shrinks, a strip is also read where the
RMS of a unit's held residual (kept per unit) passes k. Without `skip` every strip runs the rule.
Fused with the unary nonlinearity before it (`before=`, when the sparsifier is that increment's only reader):
x↑ = f(acc + u↑) - f(acc) on the tiles u↑'s mask marks (elementwise.py's rule), acc += u↑ if asked, in the
same pass: one launch and one write and read of x↑ fewer. Fused with a channel Concat before it (`concat=`):
x↑ read from the Concat's two inputs, its mask from theirs (elementwise.concat's copy is not made); the
second input may be a product of two increments (`concat_product=`, a ConvGRU's reset h·r), its increment
and accumulator updates made in the same pass by the binary Mul kernel's rule. A graph input's increment
(`advance=`): its mask is not made first (elementwise.input_increment's launch); every strip is read to
find where it moved, and the input's previous value is advanced by it in the same pass.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import triton
import triton.language as tl

from ._common import (KernelInputError, as_tiles, by_column, check_storage, check_tensors, edge_bits, grid_args,
                      launch_options, tf32_rounded, tile_index, tile_offsets, wait_for_previous)
from .elementwise import (UNARY_CODES, Factor, check_product, concat_load, concat_marked, concat_product_load,
                          concat_shape, product_updates, unary_increment_of)

GATES = ("element", "tile")  # the budget gate ranks every unit of the tensor: torch (the executor)


@triton.jit
def _sparsify_kernel(
    # pointers
    x_ptr, residual_ptr, rolling_ptr, stamp_ptr, step_ptr, held_ptr, out_ptr, mask_ptr, sumsq_ptr, scale_ptr,
    acc_ptr, in_mask_ptr, b_ptr, b_mask_ptr, b_acc_ptr, q_ptr, q_acc_ptr, q_mask_ptr, previous_ptr,
    # sizes
    N, C, H, W, CB, TH, TW, TS, CA,
    # rule
    threshold, rolling_weight, alpha,
    # meta
    TILE_H: tl.constexpr, TILE_W: tl.constexpr, BLOCK_C: tl.constexpr, CHANNELS: tl.constexpr, STRIP: tl.constexpr,
    TILE_GATE: tl.constexpr, UNARY: tl.constexpr, UPDATE_ACC: tl.constexpr, EVERY_STRIP: tl.constexpr,
    CONCAT: tl.constexpr, PRODUCT: tl.constexpr, UPDATE_B: tl.constexpr, UPDATE_Q: tl.constexpr,
    ADVANCE: tl.constexpr, TF32: tl.constexpr,
    PDL: tl.constexpr,
):
    wait_for_previous(PDL)
    # one program per (batch, channel block, tile row, strip of STRIP tiles)
    n, cb, th, ts = tile_index(tl.program_id(0), CB, TH, TS)
    offsets, inside, tw = tile_offsets(n, cb, th, ts, C, H, W, TILE_H, TILE_W, BLOCK_C, CHANNELS, STRIP)
    units = ((n * CB + cb) * TH + th) * TW + tw
    last_mask = tl.load(mask_ptr + units, mask=tw < TW, other=0)  # (with the input's mask: one round trip)
    if ADVANCE:  # x↑ is a graph input's, with no mask: read to find where it moved; its previous value advanced
        x = tl.load(x_ptr + offsets, mask=inside, other=0.0)
        moved = inside & (x != 0)
        tl.store(previous_ptr + offsets, tl.load(previous_ptr + offsets, mask=moved, other=0.0) + x, mask=moved)
        marked = edge_bits(moved, TILE_H, TILE_W) != 0
    elif CONCAT:  # x↑ is the channel Concat of x_ptr's (CA channels) and b_ptr's increments
        marked = concat_marked(in_mask_ptr, b_mask_ptr, n, cb, th, tw, CA, C, TH, TW, CHANNELS)
        if PRODUCT:  # (the second input is b·q: where either factor moves)
            marked = marked | concat_marked(in_mask_ptr, q_mask_ptr, n, cb, th, tw, CA, C, TH, TW, CHANNELS)
    else:  # where x↑ (u↑, fused) may be non-zero
        marked = tl.load(in_mask_ptr + units, mask=tw < TW, other=0) != 0
    step = tl.load(step_ptr)
    busy = tl.max(marked.to(tl.int32), axis=0) + EVERY_STRIP
    if TILE_GATE:
        busy += held_passes(held_ptr, units, tw < TW, threshold * tl.load(scale_ptr + n))
    if busy > 0:
        if UNARY >= 0:  # x_ptr holds u↑, the fused unary's input increment, applied where u↑'s tile is active
            on = inside & by_column(marked, TILE_W)
            x = unary_increment_of(tl.load(x_ptr + offsets, mask=on, other=0.0), acc_ptr, offsets, on, alpha, UNARY,
                                   UPDATE_ACC)
        elif PRODUCT:
            x = concat_product_load(x_ptr, b_ptr, b_acc_ptr, b_mask_ptr, q_ptr, q_acc_ptr, q_mask_ptr, offsets,
                                    inside, n, cb, th, tw, CA, C, H, W, TH, TW, TILE_W, CHANNELS, BLOCK_C, UPDATE_B,
                                    UPDATE_Q, b_acc_ptr, 0.0, q_acc_ptr, 0.0, -1, False, -1, False)  # (no unary op)
        elif CONCAT:
            x = concat_load(x_ptr, b_ptr, offsets, inside, n, cb, CA, C, H, W, CHANNELS, BLOCK_C)
        elif not ADVANCE:  # (read above)
            x = tl.load(x_ptr + offsets, mask=inside, other=0.0)
        tl.atomic_add(sumsq_ptr + n, gate_and_store(x, n, offsets, inside, units, tw < TW, residual_ptr, rolling_ptr,
                                                    stamp_ptr, step, held_ptr, out_ptr, mask_ptr, scale_ptr,
                                                    threshold, rolling_weight, TILE_H, TILE_W, TILE_GATE, TF32))
    else:
        clear_strip(out_ptr, offsets, inside, mask_ptr, units, tw < TW, last_mask)


@triton.jit
def gate_and_store(x, n, offsets, inside, units, units_ok, residual_ptr, rolling_ptr, stamp_ptr, step, held_ptr,
                   out_ptr, mask_ptr, scale_ptr, threshold, rolling_weight, TILE_H: tl.constexpr, TILE_W: tl.constexpr,
                   TILE_GATE: tl.constexpr, TF32: tl.constexpr):
    """The rule on x↑, a (BLOCK_C, TILE_H, STRIP * TILE_W) block of batch row n at `offsets`: y↑, residual,
    rolling (brought up to date from its units' stamps, then stamped), the strip's mask words (`units`) and,
    for the tile gate, the RMS of each unit's new residual stored; returns the block's change of row n's sum
    of rolling squares beyond its decay."""
    residual, rolling, stamps, k = gate_state(n, offsets, inside, units, units_ok, residual_ptr, rolling_ptr,
                                              stamp_ptr, scale_ptr, threshold)
    return gate_with(x, residual, rolling, stamps, k, offsets, inside, units, units_ok, residual_ptr, rolling_ptr,
                     stamp_ptr, step, held_ptr, out_ptr, mask_ptr, rolling_weight, TILE_H, TILE_W, TILE_GATE, TF32)


@triton.jit
def gate_state(n, offsets, inside, units, units_ok, residual_ptr, rolling_ptr, stamp_ptr, scale_ptr, threshold):
    """What the rule reads of a strip before it computes: its residual, rolling averages as stored, units'
    stamps, and k (a fused layer may read them before its product, so that their latency hides under it)."""
    residual = tl.load(residual_ptr + offsets, mask=inside, other=0.0)
    stamps = tl.load(stamp_ptr + units, mask=units_ok, other=0)
    rolling = tl.load(rolling_ptr + offsets, mask=inside, other=0.0)
    return residual, rolling, stamps, threshold * tl.load(scale_ptr + n)


@triton.jit
def gate_with(x, residual, rolling, stamps, k, offsets, inside, units, units_ok, residual_ptr, rolling_ptr, stamp_ptr,
              step, held_ptr, out_ptr, mask_ptr, rolling_weight, TILE_H: tl.constexpr, TILE_W: tl.constexpr,
              TILE_GATE: tl.constexpr, TF32: tl.constexpr):
    """gate_and_store with the strip's gate_state read already."""
    age = step - stamps  # steps since the unit's rolling was current
    decay = 1.0 - rolling_weight
    kept = tl.where(age == 0, 1.0, tl.exp2(tl.log2(decay) * age.to(tl.float32)))  # (1 - w)^age; w = 1 too
    before = rolling * by_column(kept, TILE_W)
    carried = residual + x
    if TILE_GATE:  # each unit's whole carried residual when its RMS (in fp64, as the spec) passes k, else held
        emitted = tl.where(by_column(unit_rms(carried, inside, TILE_W) > k.to(tl.float64), TILE_W), carried, 0.0)
    else:  # each changed value rounded to a multiple of k; an unchanged one holds its residual
        safe_k = tl.where(k > 0, k, 1.0)
        emitted = tl.where(k > 0, k * tl.floor(0.5 + tl.math.div_rn(carried, safe_k)), carried)
        emitted = tl.where(x != 0, emitted, 0.0)
    if TF32:
        emitted = tf32_rounded(emitted)
    stored = emitted.to(out_ptr.dtype.element_ty)  # fp16 storage or TF32: its rounding goes into the residual
    emitted = stored.to(tl.float32)
    tl.store(out_ptr + offsets, stored, mask=inside)
    residual = carried - emitted
    tl.store(residual_ptr + offsets, residual, mask=inside)
    if TILE_GATE:  # what an idle step's gate would see: the same fp64 sums of the same values
        tl.store(held_ptr + units, unit_rms(residual, inside, TILE_W), mask=units_ok)
    tl.store(rolling_ptr + offsets, before + rolling_weight * (x - before), mask=inside)
    tl.store(stamp_ptr + units, step + 1, mask=units_ok)
    tl.store(mask_ptr + units, edge_bits(emitted != 0, TILE_H, TILE_W), mask=units_ok)
    # rolling² - (decay · before)² = w x↑ (2 decay · before + w x↑): no cancellation where x↑ is small
    change = rolling_weight * x * (2.0 * decay * before + rolling_weight * x)
    return tl.sum(change)


@triton.jit
def unit_rms(values, inside, TILE_W: tl.constexpr):
    """(BLOCK_C, TILE_H, STRIP * TILE_W) -> (STRIP,) float64: each (channel block, tile) unit's RMS over its
    in-bounds values."""
    squares = as_tiles(values.to(tl.float64) * values.to(tl.float64), TILE_W)
    count = tl.sum(tl.sum(tl.sum(as_tiles(inside.to(tl.float64), TILE_W), axis=3), axis=1), axis=0)
    return tl.sqrt(tl.sum(tl.sum(tl.sum(squares, axis=3), axis=1), axis=0) / tl.maximum(count, 1.0))


@triton.jit
def held_passes(held_ptr, units, units_ok, k):
    """1 where a unit of the strip holds a residual whose RMS passes k (the tile gate emits it), else 0."""
    held = tl.load(held_ptr + units, mask=units_ok, other=0.0)
    return tl.max((held > k.to(tl.float64)).to(tl.int32), axis=0)


@triton.jit
def clear_strip(ptr, offsets, inside, mask_ptr, units, units_ok, last_mask):
    """A strip the rule skips: its values zeroed if its old mask words (`last_mask`, read from `units`) mark
    any (else they are zeros), and its mask words zeroed."""
    if tl.max((last_mask != 0).to(tl.int32), axis=0) != 0:
        tl.store(ptr + offsets, 0.0, mask=inside)
        tl.store(mask_ptr + units, 0, mask=units_ok)


@triton.jit
def _finish_scales_kernel(sumsq_ptr, scale_ptr, step_ptr, numel_ptr, N, ROW_NUMEL, rolling_weight,
                          PER_GATE: tl.constexpr, PDL: tl.constexpr):
    """Gate g's (program g's) row scales from its rows' sums, which it zeroes, and its step advanced. The
    programs' float32 partial sums add up in float64 (in whatever order the atomics come, the same float32
    scale: float32 sums came out a last bit apart run to run on an H100, which moved rounding decisions), and
    the mean is taken in float64, as the NumPy rule takes it."""
    wait_for_previous(PDL)
    g = tl.program_id(0)
    decay = 1.0 - rolling_weight
    if PER_GATE:  # (values in a row: each packed gate's own)
        row_numel = tl.load(numel_ptr + g)
    else:
        row_numel = ROW_NUMEL
    for row in range(N):
        scale = tl.load(scale_ptr + g * N + row).to(tl.float64)
        mean = decay * decay * scale * scale + tl.load(sumsq_ptr + g * N + row) / row_numel
        tl.store(scale_ptr + g * N + row, tl.sqrt(tl.maximum(mean, 0.0)).to(tl.float32))
        tl.store(sumsq_ptr + g * N + row, 0.0)
    tl.store(step_ptr + g, tl.load(step_ptr + g) + 1)


def finish_scales(sumsq: torch.Tensor, scale: torch.Tensor, step: torch.Tensor, row_numel, rolling_weight: float):
    """After gating kernels launched with finish=False (sparsify, conv_gate), one launch for G of them: gate
    g's row scales (scale (G, N) float32) from its rows' sums (sumsq (G, N) float64, zeroed), and its step
    count (step (G,) int32) advanced. row_numel: values in a row, one for all or (G,) float64 per gate."""
    per_gate = isinstance(row_numel, torch.Tensor)
    check_tensors("finish_scales", scale=scale)
    gates, rows = scale.shape
    check_tensors("finish_scales", dtype=torch.float64, sumsq=sumsq, shape=(gates, rows))
    check_tensors("finish_scales", dtype=torch.int32, step=step, shape=(gates,))
    if per_gate:
        check_tensors("finish_scales", dtype=torch.float64, row_numel=row_numel, shape=(gates,))
    _finish_scales_kernel[(gates,)](sumsq, scale, step, row_numel if per_gate else sumsq, rows,
                                    0.0 if per_gate else float(row_numel), float(rolling_weight), PER_GATE=per_gate,
                                    **launch_options(sumsq.device))


def sparsify(x: torch.Tensor, residual: torch.Tensor, rolling: torch.Tensor, scale: torch.Tensor, threshold: float,
             rolling_weight: float, tile, out: torch.Tensor | None = None, mask: torch.Tensor | None = None,
             scratch: torch.Tensor | None = None, gate: str = "element", before=None,
             in_mask: torch.Tensor | None = None, skip: SkipState | None = None,
             concat: tuple[torch.Tensor, torch.Tensor] | None = None,
             concat_product: tuple[Factor, Factor] | None = None, advance: torch.Tensor | None = None,
             finish: bool = True, tf32: bool = False):
    """Gate x↑ (N, C, H, W float32) with the carried residual; residual, rolling and scale ((N,), one per
    batch row, read before it is updated) change in place. Returns (y↑, mask int32 (N, CB, TH, TW)). gate:
    "element" (round each changed value to a multiple of k; an unchanged one holds its residual) or "tile"
    (emit a whole (channel block, tile) unit whose carried RMS passes k, else hold it). `out`, `mask` and
    `scratch` (`sparsify_scratch`: zeros, which finish_scales leaves as zeros) may be planned buffers; `out`
    may be float16 (y↑ as stored, its rounding kept in the residual). `in_mask`: x↑'s tile mask (None: every
    tile may be non-zero). `skip` (`SkipState.zeros` at first): rolling is then stored lazily
    (`current_rolling` reads it) and strips in_mask leaves idle are skipped, with `out` and `mask` the
    previous call's (zeros at first). `before` = (op, acc, alpha, update) fuses the unary op whose increment
    x↑ would be: x is then u↑, its input increment, and in_mask u↑'s (elementwise.unary_increment's
    arguments). `concat` = (b↑, its tile mask) fuses the channel Concat of x and b↑ (N, C - CA, H, W): x↑ is
    that Concat (the shape of residual, rolling and out), x (N, CA, H, W) with in_mask its own mask.
    `concat_product` = two Factors b, q (their increments, accumulators, masks and updates; signs 1) instead
    of `concat`: the Concat's second input is the product b·q, its increment by the product rule. `advance`:
    x↑ is a graph input's increment, with no in_mask, and `advance` that input's previous value, which x↑ is
    added to (where it is non-zero) in the same pass. `finish` False: the scale and skip's step are left to a
    later finish_scales (with the sums in `scratch`), which an executor launches once for all its gates.
    `tf32`: y↑ rounded to TF32 (float32 `out`), its rounding kept in the residual (a TF32 conv's input)."""
    if gate not in GATES:
        raise KernelInputError(f"sparsify: gate '{gate}'; the kernel's gates: {', '.join(GATES)}")
    if sum(part is not None for part in (before, concat, concat_product, advance)) > 1:
        raise KernelInputError("sparsify: more than one of a fused unary, Concat, Concat of a product and input "
                               "advance; one at a time")
    if advance is not None and in_mask is not None:
        raise KernelInputError("sparsify: an input's increment to advance has no in_mask (the kernel finds it)")
    check_tensors("sparsify", advance=advance, shape=x.shape)
    b_factor, q_factor = concat_product or (None, None)
    if concat_product is not None:
        if any(f.unary is not None for f in concat_product):
            raise KernelInputError("sparsify: a fused product's factors take no unary op here (concat's kernel does)")
        concat = (check_product("sparsify", concat_product, tile), b_factor.mask)
    b, b_mask = concat or (x, None)
    if concat is not None:
        check_tensors("sparsify", a=x, b=b)
    shape = x.shape if concat is None else concat_shape("sparsify", a=tuple(x.shape), b=tuple(b.shape))
    check_tensors("sparsify", x=x)
    check_tensors("sparsify", residual=residual, rolling=rolling, shape=shape)
    check_tensors("sparsify", scale=scale, shape=shape[:1])
    grid_shape = tile.grid(shape)
    out = torch.zeros(shape, device=x.device) if out is None else out
    check_storage("sparsify", out, tf32)
    check_tensors("sparsify", dtype=out.dtype, out=out, shape=shape)
    mask = torch.zeros(grid_shape, dtype=torch.int32, device=x.device) if mask is None else mask
    sumsq = sparsify_scratch(x.device, shape[0]) if scratch is None else scratch
    check_tensors("sparsify", dtype=torch.float64, sumsq=sumsq, shape=shape[:1])
    if in_mask is None and advance is None:
        in_mask = torch.ones(tile.grid(x.shape), dtype=torch.int32, device=x.device)
    check_tensors("sparsify", dtype=torch.int32, in_mask=in_mask, shape=tile.grid(x.shape))
    check_tensors("sparsify", dtype=torch.int32, b_mask=b_mask, shape=tile.grid(b.shape))
    lazy = SkipState.checked("sparsify", skip, grid_shape, x.device)
    op, acc, alpha, update = before or ("", x, 0.0, False)
    if before is not None:
        if op not in UNARY_CODES:
            raise KernelInputError(f"sparsify: a fused {op} has no kernel; kernels: {sorted(UNARY_CODES)}")
        check_tensors("sparsify", acc=acc, shape=x.shape)
    in_mask = mask if in_mask is None else in_mask  # (advance: a stand-in the kernel does not read)
    product = (b_factor.acc, q_factor.inc, q_factor.acc, q_factor.mask) if concat_product else (b, b, b, in_mask)
    grid, sizes, meta = grid_args(residual, tile)
    _sparsify_kernel[grid](x, residual, rolling, lazy.stamps, lazy.step, lazy.held, out, mask, sumsq, scale,
                           acc, in_mask, b, in_mask if b_mask is None else b_mask, *product,
                           x if advance is None else advance, shape[0], *sizes, x.shape[1], float(threshold),
                           float(rolling_weight), float(alpha), **meta, TILE_GATE=gate == "tile",
                           UNARY=UNARY_CODES.get(op, -1), UPDATE_ACC=bool(update), EVERY_STRIP=int(skip is None),
                           CONCAT=concat is not None, PRODUCT=concat_product is not None,
                           **product_updates(b_factor, q_factor), ADVANCE=advance is not None, TF32=bool(tf32))
    if finish:
        finish_scales(sumsq[None], scale[None], lazy.step, residual[0].numel(), rolling_weight)
    return out, mask


@dataclass(frozen=True)
class SkipState:
    """What a sparsifier keeps to skip the strips its input leaves idle: each (channel block, tile) unit's
    rolling-average step stamp (int32), the step count (int32 (1,)) and the RMS of each unit's held residual
    (float64; the tile gate's). Zeros: every average current, nothing held."""
    stamps: torch.Tensor
    step: torch.Tensor
    held: torch.Tensor

    @staticmethod
    def zeros(grid_shape, device) -> SkipState:
        return SkipState(torch.zeros(grid_shape, dtype=torch.int32, device=device),
                         torch.zeros(1, dtype=torch.int32, device=device),
                         torch.zeros(grid_shape, dtype=torch.float64, device=device))

    @staticmethod
    def checked(kernel: str, skip: SkipState | None, grid_shape, device) -> SkipState:
        """`skip` checked, or a stand-in (every unit current; its updates unread) when none is kept."""
        if skip is None:
            return SkipState.zeros(grid_shape, device)
        check_tensors(kernel, dtype=torch.int32, stamps=skip.stamps, shape=grid_shape)
        check_tensors(kernel, dtype=torch.int32, step=skip.step, shape=(1,))
        check_tensors(kernel, dtype=torch.float64, held=skip.held, shape=grid_shape)
        return skip


@dataclass(frozen=True)
class ScalePack:
    """G gates' scales (G, N) float32, their sums of squares (G, N) float64 (the gates' scratch) and step
    counts (G,) int32 as rows of shared buffers, and each gate's values a row (G,) float64: the gates run
    with finish=False, and `finish` ends a step of all of them in one launch."""
    scales: torch.Tensor
    sums: torch.Tensor
    steps: torch.Tensor
    per_row: torch.Tensor

    @staticmethod
    def of(scales: list[torch.Tensor], per_row: list[int]) -> ScalePack:
        """Packed copies of these gates' scales ((N,) each), their steps at 0 and sums zeroed: gate g then takes
        the views scales[g], steps[g:g + 1] (its skip state's step) and sums[g] (its scratch)."""
        device, gates = scales[0].device, len(scales)
        return ScalePack(torch.stack(scales),
                         torch.zeros((gates, scales[0].numel()), dtype=torch.float64, device=device),
                         torch.zeros(gates, dtype=torch.int32, device=device),
                         torch.tensor(per_row, dtype=torch.float64, device=device))

    def finish(self, rolling_weight: float) -> None:
        finish_scales(self.sums, self.scales, self.steps, self.per_row, rolling_weight)


def current_rolling(rolling: torch.Tensor, skip: SkipState, rolling_weight: float, tile):
    """The rolling average as the rule keeps it (each unit's stored value decayed by (1 - w)^age)."""
    age = (skip.step - skip.stamps).double()
    kept = (1.0 - rolling_weight) ** age
    n, c, h, w = rolling.shape
    expanded = kept.repeat_interleave(tile.channels, 1).repeat_interleave(tile.height, 2).repeat_interleave(tile.width, 3)
    return (rolling.double() * expanded[:, :c, :h, :w]).float()


def sparsify_scratch(device, rows: int = 1) -> torch.Tensor:
    """A gating kernel's sums of squares (float64, one per batch row), zeros; finish_scales zeroes them again."""
    return torch.zeros(rows, dtype=torch.float64, device=device)
