"""One-pass kernels for what the torch op table would do in several launches: the tile mask of a tensor, an
input's increment with its mask and the previous input advanced, a channel Concat of two or more
increments with its mask (an input may be read through a nearest Resize of its rows and columns), the
increment of a unary nonlinearity with its accumulator, of a two-variable Add, Sub or Mul with its output
mask, and of a sum of two products (a ConvGRU's (1 - z)·h + z·n, a ConvLSTM's f·c + i·g:
four nodes' increments in one pass) (DESIGN.md section 2):

    y↑ = f(x_acc + x↑) - f(x_acc)             on the tiles the input mask marks, 0 elsewhere
    y↑ = a↑ ± b↑;  y↑ = (a + a↑)·b↑ + a↑·b     on the tiles either input mask marks (the product rule)
    y↑ = (a·b)↑ + (c·d)↑                       each product by its rule, on the tiles any factor's mask marks
    x_acc += x↑                                in the same pass, when this node is the accumulator's last reader
"""
from __future__ import annotations

from itertools import accumulate
from typing import NamedTuple

import torch
import triton
import triton.language as tl

from ._common import (KernelInputError, by_column, check_tensors, check_tile, edge_bits, grid_args, tile_index,
                      tile_offsets, wait_for_previous)

UNARY_CODES = {"Relu": 0, "LeakyRelu": 1, "Sigmoid": 2, "Tanh": 3, "Swish": 4, "HardSwish": 5, "Clip": 6, "Elu": 7}
# (Clip: from 0 to alpha, ReLU6's and Clip(0, max)'s; the executor gives a kernel no other Clip)
BINARY_CODES = {"Add": 0, "Sub": 1, "Mul": 2}


@triton.jit
def _tile_mask_kernel(x_ptr, mask_ptr, C, H, W, CB, TH, TW, TS,
                      TILE_H: tl.constexpr, TILE_W: tl.constexpr, BLOCK_C: tl.constexpr, CHANNELS: tl.constexpr,
                      STRIP: tl.constexpr, PDL: tl.constexpr):
    wait_for_previous(PDL)
    n, cb, th, ts = tile_index(tl.program_id(0), CB, TH, TS)
    offsets, inside, tw = tile_offsets(n, cb, th, ts, C, H, W, TILE_H, TILE_W, BLOCK_C, CHANNELS, STRIP)
    x = tl.load(x_ptr + offsets, mask=inside, other=0.0)
    tl.store(mask_ptr + ((n * CB + cb) * TH + th) * TW + tw, edge_bits(x != 0, TILE_H, TILE_W), mask=tw < TW)


@triton.jit
def _input_increment_kernel(x_ptr, previous_ptr, y_ptr, mask_ptr, C, H, W, CB, TH, TW, TS, DIFFERENCE: tl.constexpr,
                            TILE_H: tl.constexpr, TILE_W: tl.constexpr, BLOCK_C: tl.constexpr, CHANNELS: tl.constexpr,
                            STRIP: tl.constexpr, PDL: tl.constexpr):
    wait_for_previous(PDL)
    n, cb, th, ts = tile_index(tl.program_id(0), CB, TH, TS)
    offsets, inside, tw = tile_offsets(n, cb, th, ts, C, H, W, TILE_H, TILE_W, BLOCK_C, CHANNELS, STRIP)
    x = tl.load(x_ptr + offsets, mask=inside, other=0.0)
    previous = tl.load(previous_ptr + offsets, mask=inside, other=0.0)
    if DIFFERENCE:  # x is the new value
        y = x - previous
        tl.store(y_ptr + offsets, y, mask=inside)
    else:
        y = x
    tl.store(previous_ptr + offsets, previous + y, mask=inside)  # (not x: the rule adds the increment)
    tl.store(mask_ptr + ((n * CB + cb) * TH + th) * TW + tw, edge_bits(y != 0, TILE_H, TILE_W), mask=tw < TW)


@triton.jit
def _concat_kernel(parts, rows, cols, starts, heights, widths, y_ptr, mask_ptr, b_acc_ptr, b_mask_ptr, q_ptr, q_acc_ptr,
                   q_mask_ptr, b_u_acc_ptr, b_alpha, q_u_acc_ptr, q_alpha, accs, alphas, C, H, W, CB, TH, TW, TS,
                   K: tl.constexpr, RESIZED: tl.constexpr, OPS: tl.constexpr, UPDATES: tl.constexpr,
                   PRODUCT: tl.constexpr, UPDATE_B: tl.constexpr, UPDATE_Q: tl.constexpr,
                   B_OP: tl.constexpr, B_UPDATE_U: tl.constexpr, Q_OP: tl.constexpr, Q_UPDATE_U: tl.constexpr,
                   TILE_H: tl.constexpr, TILE_W: tl.constexpr,
                   BLOCK_C: tl.constexpr, CHANNELS: tl.constexpr, STRIP: tl.constexpr, PDL: tl.constexpr):
    wait_for_previous(PDL)
    n, cb, th, ts = tile_index(tl.program_id(0), CB, TH, TS)
    offsets, inside, tw = tile_offsets(n, cb, th, ts, C, H, W, TILE_H, TILE_W, BLOCK_C, CHANNELS, STRIP)
    if PRODUCT:  # the second of two inputs is the product b·q (a ConvGRU's reset h·r): by the product rule
        y = concat_product_load(parts[0], parts[1], b_acc_ptr, b_mask_ptr, q_ptr, q_acc_ptr, q_mask_ptr, offsets, inside,
                                n, cb, th, tw, starts[1], C, H, W, TH, TW, TILE_W, CHANNELS, BLOCK_C, UPDATE_B,
                                UPDATE_Q, b_u_acc_ptr, b_alpha, q_u_acc_ptr, q_alpha, B_OP, B_UPDATE_U, Q_OP,
                                Q_UPDATE_U)
    else:  # channels starts[j].. starts[j + 1] from input j; a block reads only the inputs it overlaps
        c = cb * CHANNELS + tl.arange(0, BLOCK_C)[:, None, None]
        h = th * TILE_H + tl.arange(0, TILE_H)[None, :, None]
        w = ts * (STRIP * TILE_W) + tl.arange(0, STRIP * TILE_W)[None, None, :]
        y = tl.zeros((BLOCK_C, TILE_H, STRIP * TILE_W), dtype=tl.float32)
        for j in tl.static_range(K):
            first, end = starts[j], starts[j + 1]
            if (first < cb * CHANNELS + CHANNELS) & (end > cb * CHANNELS):
                on = inside & (c >= first) & (c < end)
                part = part_load(parts[j], rows[j], cols[j], n, c - first, end - first, heights[j], widths[j], h, w,
                                 H, W, on, RESIZED[j])
                if OPS[j] >= 0:  # the part is a unary op's input u↑ (not resized): the op's increment
                    part = unary_increment_of(part, accs[j], ((n * (end - first) + c - first) * H + h) * W + w, on,
                                              alphas[j], OPS[j], UPDATES[j])
                y = tl.where(on, part, y)
    tl.store(y_ptr + offsets, y, mask=inside)
    tl.store(mask_ptr + ((n * CB + cb) * TH + th) * TW + tw, edge_bits(y != 0, TILE_H, TILE_W), mask=tw < TW)


@triton.jit
def part_load(ptr, rows_ptr, cols_ptr, n, c, CP, HP, WP, h, w, H, W, on, RESIZE: tl.constexpr):
    """A Concat input (N, CP, HP, WP) at its channels c and the output's pixels (h, w): itself or, the input
    of a nearest Resize, at source row rows[h] and column cols[w]."""
    if RESIZE:
        h = tl.load(rows_ptr + h, mask=h < H, other=0)
        w = tl.load(cols_ptr + w, mask=w < W, other=0)
    return tl.load(ptr + ((n * CP + c) * HP + h) * WP + w, mask=on, other=0.0)


@triton.jit
def concat_load(a_ptr, b_ptr, offsets, inside, n, cb, CA, C, H, W, CHANNELS: tl.constexpr, BLOCK_C: tl.constexpr):
    """The block at `offsets` (tile_offsets' of the (N, C, H, W) Concat) read from its inputs: channels
    below CA from a (N, CA, H, W), the rest from b (N, C - CA, H, W)."""
    c = cb * CHANNELS + tl.arange(0, BLOCK_C)[:, None, None]
    pixel = offsets - (n * C + c) * H * W  # h * W + w
    a = tl.load(a_ptr + (n * CA + c) * H * W + pixel, mask=inside & (c < CA), other=0.0)
    b = tl.load(b_ptr + (n * (C - CA) + c - CA) * H * W + pixel, mask=inside & (c >= CA), other=0.0)
    return tl.where(c < CA, a, b)


@triton.jit
def concat_product_load(a_ptr, b_ptr, b_acc_ptr, b_mask_ptr, q_ptr, q_acc_ptr, q_mask_ptr, offsets, inside, n, cb,
                        th, tw, CA, C, H, W, TH, TW, TILE_W: tl.constexpr, CHANNELS: tl.constexpr,
                        BLOCK_C: tl.constexpr,
                        UPDATE_B: tl.constexpr, UPDATE_Q: tl.constexpr, b_u_acc_ptr, b_alpha, q_u_acc_ptr, q_alpha,
                        B_OP: tl.constexpr, B_UPDATE_U: tl.constexpr, Q_OP: tl.constexpr, Q_UPDATE_U: tl.constexpr):
    """concat_load's block where the second input is a product b·q (N, C - CA, H, W): its increment by the
    product rule on the tiles either factor's mask marks (the binary Mul kernel's), each accumulator updated
    there if asked (every accumulator read before either is updated). A factor with an op (B_OP, Q_OP not
    -1: Factor.unary) is that unary op's output, its pointer the op's input increment u↑: its increment is
    f(u_acc + u↑) - f(u_acc), u_acc updated if asked."""
    c = cb * CHANNELS + tl.arange(0, BLOCK_C)[:, None, None]
    pixel = offsets - (n * C + c) * H * W  # h * W + w
    a = tl.load(a_ptr + (n * CA + c) * H * W + pixel, mask=inside & (c < CA), other=0.0)
    # each channel's mask word of its tile in b's and q's masks (whose blocks start at channel CA)
    words = ((n * tl.cdiv(C - CA, CHANNELS) + (c - CA) // CHANNELS) * TH + th) * TW + by_column(tw, TILE_W)
    in_b = (c >= CA) & (c < C) & by_column(tw < TW, TILE_W)
    marked = tl.load(b_mask_ptr + words, mask=in_b, other=0) | tl.load(q_mask_ptr + words, mask=in_b, other=0)
    on = inside & (marked != 0)
    at = (n * (C - CA) + c - CA) * H * W + pixel
    b, b_acc = tl.load(b_ptr + at, mask=on, other=0.0), tl.load(b_acc_ptr + at, mask=on, other=0.0)
    q, q_acc = tl.load(q_ptr + at, mask=on, other=0.0), tl.load(q_acc_ptr + at, mask=on, other=0.0)
    if B_OP >= 0:
        b = unary_increment_of(b, b_u_acc_ptr, at, on, b_alpha, B_OP, B_UPDATE_U)
    if Q_OP >= 0:
        q = unary_increment_of(q, q_u_acc_ptr, at, on, q_alpha, Q_OP, Q_UPDATE_U)
    product = product_increment(b, b_acc, q, q_acc)
    if UPDATE_B:
        tl.store(b_acc_ptr + at, b_acc + b, mask=on)
    if UPDATE_Q:
        tl.store(q_acc_ptr + at, q_acc + q, mask=on)
    return tl.where(c < CA, a, product)


@triton.jit
def concat_marked(a_mask_ptr, b_mask_ptr, n, cb, th, tw, CA, C, TH, TW, CHANNELS: tl.constexpr):
    """(STRIP,) bool: where the Concat's channel block cb may be non-zero, from its inputs' tile masks (a's
    blocks start at channel 0, b's at CA: a block of the Concat overlaps one of a's and up to two of b's)."""
    first, last = cb * CHANNELS, tl.minimum(cb * CHANNELS + CHANNELS, C) - 1
    a_blocks, b_blocks = tl.cdiv(CA, CHANNELS), tl.cdiv(C - CA, CHANNELS)
    # the tiles of the strip to read of each input's mask: all, or none where the block has none of its
    # channels (a bound, not a scalar condition ANDed to a vector: the interpreter refuses that mask)
    in_a = tw < tl.where(first < CA, TW, 0)
    in_b = tw < tl.where(last >= CA, TW, 0)
    low, high = tl.maximum(first - CA, 0) // CHANNELS, tl.maximum(last - CA, 0) // CHANNELS
    marked_a = tl.load(a_mask_ptr + ((n * a_blocks + cb) * TH + th) * TW + tw, mask=in_a, other=0)
    marked_b_low = tl.load(b_mask_ptr + ((n * b_blocks + low) * TH + th) * TW + tw, mask=in_b, other=0)
    marked_b_high = tl.load(b_mask_ptr + ((n * b_blocks + high) * TH + th) * TW + tw, mask=in_b, other=0)
    return (marked_a | marked_b_low | marked_b_high) != 0


@triton.jit
def _apply(x, OP: tl.constexpr, alpha):
    if OP == 0:
        return tl.maximum(x, 0.0)
    elif OP == 1:
        return tl.where(x >= 0, x, x * alpha)
    elif OP == 2:  # (an IEEE division: `/` is div.full, 2 ulp, and a recurrent state sums each step's error)
        return tl.math.div_rn(1.0, 1.0 + tl.exp(-x))
    elif OP == 3:
        return _tanh(x)
    elif OP == 4:  # x * Sigmoid(alpha x), SiLU at alpha 1
        return x * tl.math.div_rn(1.0, 1.0 + tl.exp(-alpha * x))
    elif OP == 5:  # HardSwish
        return x * tl.minimum(tl.maximum(tl.math.div_rn(x, 6.0) + 0.5, 0.0), 1.0)
    elif OP == 6:  # Clip from 0 to alpha
        return tl.minimum(tl.maximum(x, 0.0), alpha)
    else:  # Elu (exp(x) - 1: 6e-8 from expm1 near 0, in absolute terms, where x's increments are summed)
        return tl.where(x > 0, x, alpha * (tl.exp(tl.minimum(x, 0.0)) - 1.0))


@triton.jit
def _tanh(x):
    """tanh to about 1.5e-7 relative in float32: 2 / (1 + exp(-2x)) - 1 cancels near 0 (2.9e-4 relative at
    x = 1e-4: event_flow FireNet's flow, a Tanh of small values, was 2e-5 from the NumPy executor's np.tanh),
    so |x| < 0.625 takes tanh's Taylor series to x^19 (1.1e-7 there)."""
    x2 = x * x
    p = -2.3912911424355248e-04 * x2 + 5.90027440945586e-04
    p = p * x2 - 1.4558343870513183e-03
    p = p * x2 + 3.592128036572481e-03
    p = p * x2 - 8.863235529902197e-03
    p = p * x2 + 2.1869488536155203e-02
    p = p * x2 - 5.396825396825397e-02
    p = p * x2 + 1.3333333333333333e-01
    p = p * x2 - 3.333333333333333e-01
    p = p * x2 + 1.0
    far = 1.0 - tl.math.div_rn(2.0, 1.0 + tl.exp(2.0 * tl.abs(x)))  # tanh(|x|)
    return tl.where(tl.abs(x) < 0.625, x * p, tl.where(x < 0, -far, far))


@triton.jit
def _unary_increment_kernel(x_ptr, acc_ptr, y_ptr, mask_ptr, alpha, C, H, W, CB, TH, TW, TS,
                            OP: tl.constexpr, UPDATE: tl.constexpr, TILE_H: tl.constexpr, TILE_W: tl.constexpr,
                            BLOCK_C: tl.constexpr, CHANNELS: tl.constexpr, STRIP: tl.constexpr, PDL: tl.constexpr):
    wait_for_previous(PDL)
    n, cb, th, ts = tile_index(tl.program_id(0), CB, TH, TS)
    offsets, inside, tw = tile_offsets(n, cb, th, ts, C, H, W, TILE_H, TILE_W, BLOCK_C, CHANNELS, STRIP)
    active = tl.load(mask_ptr + ((n * CB + cb) * TH + th) * TW + tw, mask=tw < TW, other=0) != 0
    on = inside & by_column(active, TILE_W)  # an inactive tile loads nothing and stores zeros
    y = unary_increment_of(tl.load(x_ptr + offsets, mask=on, other=0.0), acc_ptr, offsets, on, alpha, OP, UPDATE)
    tl.store(y_ptr + offsets, y, mask=inside)


@triton.jit
def unary_increment_of(u, acc_ptr, offsets, on, alpha, OP: tl.constexpr, UPDATE: tl.constexpr):
    """f(acc + u↑) - f(acc) where `on`, else 0; acc += u↑ there if asked (also the fused kernels' rule)."""
    return unary_increment_with(u, tl.load(acc_ptr + offsets, mask=on, other=0.0), acc_ptr, offsets, on, alpha, OP,
                                UPDATE)


@triton.jit
def unary_increment_with(u, acc, acc_ptr, offsets, on, alpha, OP: tl.constexpr, UPDATE: tl.constexpr):
    """unary_increment_of with the accumulator read already (at least where `on`)."""
    if UPDATE:
        tl.store(acc_ptr + offsets, acc + u, mask=on)
    return tl.where(on, _apply(acc + u, OP, alpha) - _apply(acc, OP, alpha), 0.0)


@triton.jit
def _binary_increment_kernel(a_ptr, b_ptr, a_acc_ptr, b_acc_ptr, y_ptr, a_mask_ptr, b_mask_ptr, out_mask_ptr,
                             C, H, W, CB, TH, TW, TS, OP: tl.constexpr, UPDATE_A: tl.constexpr, UPDATE_B: tl.constexpr,
                             TILE_H: tl.constexpr, TILE_W: tl.constexpr, BLOCK_C: tl.constexpr,
                             CHANNELS: tl.constexpr, STRIP: tl.constexpr, PDL: tl.constexpr):
    wait_for_previous(PDL)
    n, cb, th, ts = tile_index(tl.program_id(0), CB, TH, TS)
    offsets, inside, tw = tile_offsets(n, cb, th, ts, C, H, W, TILE_H, TILE_W, BLOCK_C, CHANNELS, STRIP)
    at = ((n * CB + cb) * TH + th) * TW + tw
    bits = tl.load(a_mask_ptr + at, mask=tw < TW, other=0) | tl.load(b_mask_ptr + at, mask=tw < TW, other=0)
    tl.store(out_mask_ptr + at, bits, mask=tw < TW)
    on = inside & by_column(bits != 0, TILE_W)
    a = tl.load(a_ptr + offsets, mask=on, other=0.0)
    b = tl.load(b_ptr + offsets, mask=on, other=0.0)
    if OP == 0:
        y = a + b
    elif OP == 1:
        y = a - b
    else:  # both accumulators are read before either is updated (a may be b: x * x)
        a_acc = tl.load(a_acc_ptr + offsets, mask=on, other=0.0)
        b_acc = tl.load(b_acc_ptr + offsets, mask=on, other=0.0)
        y = product_increment(a, a_acc, b, b_acc)
        if UPDATE_A:
            tl.store(a_acc_ptr + offsets, a_acc + a, mask=on)
        if UPDATE_B:
            tl.store(b_acc_ptr + offsets, b_acc + b, mask=on)
    tl.store(y_ptr + offsets, y, mask=inside)


@triton.jit
def product_increment(a, a_acc, b, b_acc):
    """(a_acc + a↑)·(b_acc + b↑) - a_acc·b_acc, without the cancellation."""
    return (a_acc + a) * b + a * b_acc


@triton.jit
def product_sum_of(a_ptr, a_acc_ptr, a_sign, b_ptr, b_acc_ptr, b_sign, c_ptr, c_acc_ptr, c_sign, d, d_acc_ptr, offsets, on,
                   UPDATE_A: tl.constexpr, UPDATE_B: tl.constexpr, UPDATE_C: tl.constexpr, UPDATE_D: tl.constexpr):
    """y↑ of y = a·b + c·d where `on` (d↑ given, the other increments loaded with their signs), each
    accumulator updated if asked: every one is read before any is updated (a factor may appear twice)."""
    a = a_sign * tl.load(a_ptr + offsets, mask=on, other=0.0)
    b = b_sign * tl.load(b_ptr + offsets, mask=on, other=0.0)
    c = c_sign * tl.load(c_ptr + offsets, mask=on, other=0.0)
    return product_sum_values(a, a_acc_ptr, b, b_acc_ptr, c, c_acc_ptr, d, d_acc_ptr, offsets, on,
                              UPDATE_A, UPDATE_B, UPDATE_C, UPDATE_D)


@triton.jit
def product_sum_values(a, a_acc_ptr, b, b_acc_ptr, c, c_acc_ptr, d, d_acc_ptr, offsets, on, UPDATE_A: tl.constexpr,
                       UPDATE_B: tl.constexpr, UPDATE_C: tl.constexpr, UPDATE_D: tl.constexpr):
    """product_sum_of on the four (signed) increments themselves."""
    a_acc = tl.load(a_acc_ptr + offsets, mask=on, other=0.0)
    b_acc = tl.load(b_acc_ptr + offsets, mask=on, other=0.0)
    c_acc = tl.load(c_acc_ptr + offsets, mask=on, other=0.0)
    d_acc = tl.load(d_acc_ptr + offsets, mask=on, other=0.0)
    if UPDATE_A:
        tl.store(a_acc_ptr + offsets, a_acc + a, mask=on)
    if UPDATE_B:
        tl.store(b_acc_ptr + offsets, b_acc + b, mask=on)
    if UPDATE_C:
        tl.store(c_acc_ptr + offsets, c_acc + c, mask=on)
    if UPDATE_D:
        tl.store(d_acc_ptr + offsets, d_acc + d, mask=on)
    return product_increment(a, a_acc, b, b_acc) + product_increment(c, c_acc, d, d_acc)


@triton.jit
def _unary_slot(u_ptr, u_acc_ptr, alpha, offsets, on, OP: tl.constexpr, UPDATE: tl.constexpr):
    """The increment f(u_acc + u↑) - f(u_acc) of a unary op whose output a factor is (u_acc updated if asked),
    or zeros where there is none (OP -1)."""
    if OP >= 0:
        v = unary_increment_of(tl.load(u_ptr + offsets, mask=on, other=0.0), u_acc_ptr, offsets, on, alpha, OP, UPDATE)
    else:
        v = tl.zeros(offsets.shape, tl.float32)
    return v


@triton.jit
def _slot(ptr, sign, offsets, on, u1, u2, FROM: tl.constexpr):
    """A factor's signed increment: loaded (FROM 0) or the first or second unary op's (1, 2)."""
    if FROM == 1:
        v = u1
    elif FROM == 2:
        v = u2
    else:
        v = tl.load(ptr + offsets, mask=on, other=0.0)
    return sign * v


@triton.jit
def _product_sum_kernel(a_ptr, a_acc_ptr, a_mask_ptr, b_ptr, b_acc_ptr, b_mask_ptr, c_ptr, c_acc_ptr, c_mask_ptr,
                        d_ptr, d_acc_ptr, d_mask_ptr, y_ptr, out_mask_ptr, total_ptr, a_sign, b_sign, c_sign, d_sign,
                        u1_ptr, u1_acc_ptr, u1_alpha, u2_ptr, u2_acc_ptr, u2_alpha,
                        C, H, W, CB, TH, TW, TS, UPDATE_A: tl.constexpr, UPDATE_B: tl.constexpr,
                        UPDATE_C: tl.constexpr, UPDATE_D: tl.constexpr, TOTAL: tl.constexpr,
                        U1_OP: tl.constexpr, U1_UPDATE: tl.constexpr, U2_OP: tl.constexpr, U2_UPDATE: tl.constexpr,
                        FROM_A: tl.constexpr, FROM_B: tl.constexpr, FROM_C: tl.constexpr, FROM_D: tl.constexpr,
                        TILE_H: tl.constexpr, TILE_W: tl.constexpr,
                        BLOCK_C: tl.constexpr, CHANNELS: tl.constexpr, STRIP: tl.constexpr, PDL: tl.constexpr):
    wait_for_previous(PDL)
    n, cb, th, ts = tile_index(tl.program_id(0), CB, TH, TS)
    offsets, inside, tw = tile_offsets(n, cb, th, ts, C, H, W, TILE_H, TILE_W, BLOCK_C, CHANNELS, STRIP)
    at = ((n * CB + cb) * TH + th) * TW + tw
    bits = (tl.load(a_mask_ptr + at, mask=tw < TW, other=0) | tl.load(b_mask_ptr + at, mask=tw < TW, other=0)
            | tl.load(c_mask_ptr + at, mask=tw < TW, other=0) | tl.load(d_mask_ptr + at, mask=tw < TW, other=0))
    tl.store(out_mask_ptr + at, bits, mask=tw < TW)
    on = inside & by_column(bits != 0, TILE_W)
    u1 = _unary_slot(u1_ptr, u1_acc_ptr, u1_alpha, offsets, on, U1_OP, U1_UPDATE)
    u2 = _unary_slot(u2_ptr, u2_acc_ptr, u2_alpha, offsets, on, U2_OP, U2_UPDATE)
    y = product_sum_values(_slot(a_ptr, a_sign, offsets, on, u1, u2, FROM_A), a_acc_ptr,
                           _slot(b_ptr, b_sign, offsets, on, u1, u2, FROM_B), b_acc_ptr,
                           _slot(c_ptr, c_sign, offsets, on, u1, u2, FROM_C), c_acc_ptr,
                           _slot(d_ptr, d_sign, offsets, on, u1, u2, FROM_D), d_acc_ptr,
                           offsets, on, UPDATE_A, UPDATE_B, UPDATE_C, UPDATE_D)
    if TOTAL:  # y's graph output's sum (y↑ is zero off `on`)
        tl.store(total_ptr + offsets, tl.load(total_ptr + offsets, mask=on, other=0.0) + y, mask=on)
    tl.store(y_ptr + offsets, y, mask=inside)


def tile_mask(x: torch.Tensor, tile, out: torch.Tensor | None = None) -> torch.Tensor:
    """The edge-bit mask (N, CB, TH, TW) int32 of an NCHW float32 tensor (runtime.tiles.tile_mask)."""
    check_tile("tile_mask", tile)
    check_tensors("tile_mask", x=x)
    out = torch.empty(tile.grid(x.shape), dtype=torch.int32, device=x.device) if out is None else out
    grid, sizes, meta = grid_args(x, tile)
    _tile_mask_kernel[grid](x, out, *sizes, **meta)
    return out


def input_increment(x: torch.Tensor, previous: torch.Tensor, tile, difference: bool = False,
                    out: torch.Tensor | None = None, mask: torch.Tensor | None = None):
    """(an input's increment, its tile mask), with `previous` (the input's last value) advanced by the
    increment in place: x is the increment, or with `difference` the new value (its increment x - previous,
    a state input's, written to `out`)."""
    check_tile("input_increment", tile)
    if x.ndim != 4:
        raise KernelInputError(f"input_increment: 'x' has shape {tuple(x.shape)}, expected an NCHW tensor")
    check_tensors("input_increment", x=x, previous=previous, out=out, shape=x.shape)
    y = (torch.empty_like(x) if out is None else out) if difference else x
    mask = torch.empty(tile.grid(x.shape), dtype=torch.int32, device=x.device) if mask is None else mask
    check_tensors("input_increment", dtype=torch.int32, mask=mask, shape=tile.grid(x.shape))
    grid, sizes, meta = grid_args(x, tile)
    _input_increment_kernel[grid](x, previous, y, mask, *sizes, DIFFERENCE=difference, **meta)
    return y, mask


class Resized(NamedTuple):
    """A Concat input read through a nearest Resize of its rows and columns: x (N, C, h, w) at source row
    rows[i] and column cols[j] of each output pixel (int32, each in bounds: the executor's plan)."""
    x: torch.Tensor
    rows: torch.Tensor
    cols: torch.Tensor


def concat(parts, tile, out: torch.Tensor | None = None, mask: torch.Tensor | None = None,
           product: tuple[Factor, Factor] | None = None, ops=None):
    """(torch.cat(parts, 1), its tile mask) of two or more NCHW float32 tensors, in one pass; each part may be
    a Resized (read through its nearest Resize: no copy of it is made). `product` = two Factors b, q as the
    second of two parts (their increments, accumulators, masks and updates; signs 1; `parts` the first
    alone, not resized): the product b·q, its increment by the product rule (binary_increment's Mul).
    `ops`: a part's (op, acc, alpha, update) or None each: that part is the unary op's input increment u↑
    (not resized) and the Concat takes the op's, f(acc + u↑) - f(acc), acc updated if asked."""
    check_tile("concat", tile)
    ops = list(ops or [None] * len(parts))
    if len(ops) != len(parts) or product is not None and any(ops):
        raise KernelInputError(f"concat: {len(ops)} unary ops for {len(parts)} parts{' and a product' * bool(product)}; "
                               "one (or None) a part, and none with a product")
    b_factor, q_factor = product or (None, None)
    parts = list(parts)
    if product is not None:
        if len(parts) != 1 or isinstance(parts[0], Resized):
            raise KernelInputError("concat: a product's Concat has one other part, not resized")
        parts.append(check_product("concat", product, tile))
    if len(parts) < 2:
        raise KernelInputError(f"concat: {len(parts)} part; a Concat kernel joins two or more")
    named = {f"part {k}": part for k, part in enumerate(parts)}
    check_tensors("concat", **{name: getattr(part, "x", part) for name, part in named.items()})
    read = [_part("concat", name, part) for name, part in named.items()]
    shape = concat_shape("concat", **{name: seen for name, (*_, seen) in zip(named, read)})
    out = torch.empty(shape, dtype=torch.float32, device=read[0][0].device) if out is None else out
    check_tensors("concat", out=out, shape=shape)
    mask = torch.empty(tile.grid(shape), dtype=torch.int32, device=out.device) if mask is None else mask
    b = read[1][0]
    factors = (b_factor.acc, b_factor.mask, q_factor.inc, q_factor.acc, q_factor.mask) if product else (b, mask, b, b, mask)
    if product and b_factor.unary and q_factor.unary and b_factor.unary[1].data_ptr() == q_factor.unary[1].data_ptr():
        raise KernelInputError("concat: both factors of a product apply one unary op; give its output once")
    xs, rows, cols, resized, seen = zip(*read)
    part_ops = [unary_op_args("concat", op, x, f"part {k}")
                for k, (op, x) in enumerate(zip(ops + [None] * (len(xs) - len(ops)), xs))]
    if any(r and op is not None for r, op in zip(resized, ops)):
        raise KernelInputError("concat: a resized part takes no unary op")
    factor_ops = [unary_op_args("concat", f.unary, f.inc) if f else unary_op_args("concat", None, b)
                  for f in (b_factor, q_factor)]
    grid, sizes, meta = grid_args(out, tile)
    _concat_kernel[grid](xs, rows, cols, tuple(accumulate((s[1] for s in seen), initial=0)),
                         tuple(x.shape[2] for x in xs), tuple(x.shape[3] for x in xs), out, mask, *factors,
                         factor_ops[0]["acc"], factor_ops[0]["alpha"], factor_ops[1]["acc"], factor_ops[1]["alpha"],
                         tuple(o["acc"] for o in part_ops), tuple(o["alpha"] for o in part_ops), *sizes,
                         K=len(xs), RESIZED=resized, OPS=tuple(o["op"] for o in part_ops),
                         UPDATES=tuple(o["update"] for o in part_ops), PRODUCT=product is not None,
                         **product_updates(b_factor, q_factor), B_OP=factor_ops[0]["op"],
                         B_UPDATE_U=factor_ops[0]["update"], Q_OP=factor_ops[1]["op"],
                         Q_UPDATE_U=factor_ops[1]["update"], **meta)
    return out, mask


def unary_op_args(kernel: str, unary: tuple | None, inc: torch.Tensor, name: str = "a factor") -> dict:
    """A factor's (or a Concat part's) unary op (Factor.unary) on its input increment `inc`, checked, as a
    kernel takes it (op -1 and a stand-in accumulator: none)."""
    if unary is None:
        return dict(op=-1, acc=inc, alpha=0.0, update=False)
    op, u_acc, alpha, update = unary
    if op not in UNARY_CODES:
        raise KernelInputError(f"{kernel}: {name}'s {op} has no kernel; kernels: {sorted(UNARY_CODES)}")
    check_tensors(kernel, **{f"{name}'s unary acc": u_acc}, shape=inc.shape)
    return dict(op=UNARY_CODES[op], acc=u_acc, alpha=float(alpha), update=bool(update))


def _part(kernel: str, name: str, part: torch.Tensor | Resized):
    """(x, rows, cols, resized, the shape the Concat sees) of a Concat input; rows and cols stand-ins where
    it is not resized."""
    if not isinstance(part, Resized):
        return part, part, part, False, tuple(part.shape)
    check_tensors(kernel, dtype=torch.int32, **{f"{name}'s rows": part.rows, f"{name}'s cols": part.cols})
    if part.x.ndim != 4 or part.rows.ndim != 1 or part.cols.ndim != 1:
        raise KernelInputError(f"{kernel}: '{name}' is resized from {tuple(part.x.shape)} by rows "
                               f"{tuple(part.rows.shape)} and cols {tuple(part.cols.shape)}; expected NCHW and 1-D indices")
    return part.x, part.rows, part.cols, True, (*part.x.shape[:2], part.rows.numel(), part.cols.numel())


def check_product(kernel: str, product: tuple[Factor, Factor], tile) -> torch.Tensor:
    """A fused product b·q's Factors checked against b's increment (each accumulator and q's increment of its
    shape, both masks of its tile grid); returns b's increment (the fused Concat's second input's shape)."""
    b, q = product
    check_tensors(kernel, b=b.inc)
    check_tensors(kernel, b_acc=b.acc, q=q.inc, q_acc=q.acc, shape=b.inc.shape)
    check_tensors(kernel, dtype=torch.int32, b_mask=b.mask, q_mask=q.mask, shape=tile.grid(b.inc.shape))
    return b.inc


def product_updates(b: Factor | None, q: Factor | None) -> dict[str, bool]:
    """The UPDATE_B and UPDATE_Q flags of a fused product b·q (b·b: one accumulator, updated once)."""
    return dict(UPDATE_B=bool(b and b.update), UPDATE_Q=bool(q and q.update and q.acc.data_ptr() != b.acc.data_ptr()))


def concat_shape(kernel: str, **shapes) -> tuple[int, ...]:
    """The shape of the channel Concat of inputs of these shapes ({name: shape}), checked."""
    first = next(iter(shapes.values()))
    if any(len(s) != 4 or s[:1] + s[2:] != first[:1] + first[2:] for s in shapes.values()):
        listed = " and ".join(f"'{name}' {tuple(s)}" for name, s in shapes.items())
        raise KernelInputError(f"{kernel}: {listed} are not NCHW tensors that differ in channels only")
    return (first[0], sum(s[1] for s in shapes.values()), *first[2:])


def unary_increment(op: str, x: torch.Tensor, acc: torch.Tensor, mask: torch.Tensor, tile, alpha: float = 0.0,
                    update: bool = False, out: torch.Tensor | None = None) -> torch.Tensor:
    """y↑ = f(acc + x↑) - f(acc) where `mask` (x↑'s) marks a tile, else 0; `update` adds x↑ into acc too."""
    if op not in UNARY_CODES:
        raise ValueError(f"unary_increment: {op} has no kernel; kernels: {sorted(UNARY_CODES)}")
    check_tile("unary_increment", tile)
    check_tensors("unary_increment", x=x, acc=acc, shape=x.shape)
    out = torch.empty_like(x) if out is None else out
    grid, sizes, meta = grid_args(x, tile)
    _unary_increment_kernel[grid](x, acc, out, mask, float(alpha), *sizes, OP=UNARY_CODES[op], UPDATE=update, **meta)
    return out


def binary_increment(op: str, a: torch.Tensor, b: torch.Tensor, a_mask: torch.Tensor, b_mask: torch.Tensor, tile,
                     a_acc: torch.Tensor | None = None, b_acc: torch.Tensor | None = None, update_a: bool = False,
                     update_b: bool = False, out: torch.Tensor | None = None, out_mask: torch.Tensor | None = None):
    """(y↑, its mask: a_mask | b_mask) of y = a op b for two increments of one shape; Mul also reads the
    accumulators (the values before this step) and, with `update_a`/`update_b`, adds the increments into them."""
    if op not in BINARY_CODES:
        raise ValueError(f"binary_increment: {op} has no kernel; kernels: {sorted(BINARY_CODES)}")
    check_tile("binary_increment", tile)
    product = op == "Mul"
    if product and (a_acc is None or b_acc is None):
        raise KernelInputError("binary_increment: Mul's product rule needs both accumulators")
    check_tensors("binary_increment", a=a, b=b, a_acc=a_acc, b_acc=b_acc, shape=a.shape)
    check_tensors("binary_increment", dtype=torch.int32, a_mask=a_mask, b_mask=b_mask, shape=tile.grid(a.shape))
    out = torch.empty_like(a) if out is None else out
    out_mask = torch.empty_like(a_mask) if out_mask is None else out_mask
    grid, sizes, meta = grid_args(a, tile)
    _binary_increment_kernel[grid](a, b, a_acc if product else a, b_acc if product else b, out, a_mask, b_mask,
                                   out_mask, *sizes, OP=BINARY_CODES[op], UPDATE_A=product and update_a,
                                   UPDATE_B=product and update_b, **meta)
    return out, out_mask


class Factor(NamedTuple):
    """One factor of product_sum_increment: `sign` times the increment `inc` (the factor 1 - z's is z's,
    negated), the factor's accumulator (its value before this step), the
    increment's tile mask, and whether to add the (signed) increment into the accumulator. `unary` =
    (op, u_acc, alpha, update_u): the factor is the output of a unary op, `inc` that op's input increment u↑
    and `mask` its mask; the kernel takes f(u_acc + u↑) - f(u_acc) as the factor's increment (and adds u↑
    to u_acc if update_u), as unary_increment would, without a kernel of its own."""
    inc: torch.Tensor
    acc: torch.Tensor
    mask: torch.Tensor
    sign: float = 1.0
    update: bool = False
    unary: tuple | None = None


def update_flags(factors) -> list[bool]:
    """Whether the kernel updates each factor's accumulator: an accumulator two factors share (z and 1 - z's
    variable's) is updated once, or it would add its increment twice."""
    updated, flags = set(), []
    for f in factors:
        flags.append(f.update and f.acc.data_ptr() not in updated)
        updated |= {f.acc.data_ptr()} if f.update else set()
    return flags


def product_sum_increment(factors, tile, out: torch.Tensor | None = None, out_mask: torch.Tensor | None = None,
                          total: torch.Tensor | None = None):
    """(y↑, its mask: the OR of the factors') of y = a·b + c·d, `factors` the four Factors a, b, c, d: each
    product by the product rule, every accumulator read before any is updated; an accumulator two factors
    share is updated once. `total`: y's sum as a graph output, y↑ added to it in the same pass."""
    if len(factors) != 4:
        raise KernelInputError(f"product_sum_increment: {len(factors)} factors given, expected 4 (a·b + c·d)")
    check_tile("product_sum_increment", tile)
    shape = factors[0].inc.shape
    for i, f in enumerate(factors):
        check_tensors("product_sum_increment", **{f"factor {i} inc": f.inc, f"factor {i} acc": f.acc}, shape=shape)
        check_tensors("product_sum_increment", dtype=torch.int32, **{f"factor {i} mask": f.mask},
                      shape=tile.grid(shape))
    check_tensors("product_sum_increment", total=total, shape=shape)
    flags = update_flags(factors)
    slots, unaries = unary_slots(factors)
    out = torch.empty_like(factors[0].inc) if out is None else out
    out_mask = torch.empty_like(factors[0].mask) if out_mask is None else out_mask
    grid, sizes, meta = grid_args(out, tile)
    _product_sum_kernel[grid](*(t for f in factors for t in (f.inc, f.acc, f.mask)), out, out_mask,
                              out if total is None else total, *(float(f.sign) for f in factors),
                              *(t for u in unaries for t in (u["inc"], u["acc"], u["alpha"])), *sizes,
                              UPDATE_A=flags[0], UPDATE_B=flags[1], UPDATE_C=flags[2], UPDATE_D=flags[3],
                              TOTAL=total is not None, U1_OP=unaries[0]["op"], U1_UPDATE=unaries[0]["update"],
                              U2_OP=unaries[1]["op"], U2_UPDATE=unaries[1]["update"], FROM_A=slots[0],
                              FROM_B=slots[1], FROM_C=slots[2], FROM_D=slots[3], **meta)
    return out, out_mask


def unary_slots(factors) -> tuple[list[int], list[dict]]:
    """(each factor's slot: 0 its increment loaded, k the k-th unary op's; the two unary ops' launch
    arguments): factors with one unary op on one input (z and 1 - z) share its slot, so its accumulator is
    read once and updated once."""
    slots, unaries = [], []
    for i, f in enumerate(factors):
        if f.unary is None:
            slots.append(0)
            continue
        args = unary_op_args("product_sum_increment", f.unary, f.inc, f"factor {i}")
        key = (f.inc.data_ptr(), args["acc"].data_ptr())
        known = [k for k, u in enumerate(unaries) if u["key"] == key]
        if not known and len(unaries) == 2:
            raise KernelInputError("product_sum_increment: factors of more than two unary ops; the kernel takes two")
        if not known:
            unaries.append(dict(key=key, inc=f.inc, **args))
        slots.append(1 + (known[0] if known else len(unaries) - 1))
    while len(unaries) < 2:  # (a stand-in the kernel does not read)
        unaries.append(dict(inc=factors[0].inc, **unary_op_args("product_sum_increment", None, factors[0].acc)))
    return slots, unaries
