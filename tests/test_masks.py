"""Masks are tight, not only sound: exact active-tile counts for hand-made sparse inputs, and propagated
masks equal the data's mask wherever the rule is exact (a halo one tile wider, or masks forced to all
active, fail here)."""
from __future__ import annotations

import numpy as np
import pytest

import evconv as ev
from evconv import tiles
from evconv.executors import numpy_ref
from evconv.executors.numpy_incremental import masked_conv, masked_conv_transpose
from evconv.incremental import IncrementalSession
from evconv.ir import Node

from .helpers import one_node_model

SPEC = tiles.TileSpec(4, 4, 4)
RNG = np.random.default_rng(7)


def _conv(kernel=3, stride=1, pad=1, dilation=1, transpose=False, output_padding=0):
    attrs = dict(strides=(stride, stride), pads=(pad,) * 4, dilations=(dilation, dilation), group=1)
    if transpose:
        attrs["output_padding"] = (output_padding, output_padding)
    return Node("ConvTranspose" if transpose else "Conv", "c", ["x", "w"], ["y"], attrs)


def _run(node, x, out_channels=3):
    c = x.shape[1]
    if node.op == "Conv":
        w = RNG.standard_normal((out_channels, c, 3, 3)).astype(np.float32)
        dense = numpy_ref.conv(node, x, w)
        y, mask, _ = masked_conv(node, x, w, dense.shape, SPEC, tiles.tile_mask(x, SPEC))
    else:
        w = RNG.standard_normal((c, out_channels, 3, 3)).astype(np.float32)
        dense = numpy_ref.conv_transpose(node, x, w)
        y, mask, _ = masked_conv_transpose(node, x, w, dense.shape, SPEC, tiles.tile_mask(x, SPEC))
    np.testing.assert_allclose(y, dense, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(mask != 0, tiles.tile_mask(dense, SPEC) != 0)  # random weights: exact
    return tiles.count(mask[:, 0])  # output tiles computed (one channel block)


def _pixels(points, size=16, channels=2):
    x = np.zeros((1, channels, size, size), np.float32)
    for r, c in points:
        x[0, 1, r, c] = RNG.standard_normal() + 3
    return x


@pytest.mark.parametrize("points,node,expected", [
    ([(5, 5)], _conv(), 1),  # inside a tile: a 3x3 window stays in it
    ([(4, 4)], _conv(), 4),  # a tile corner reaches the three neighbours
    ([(5, 4)], _conv(), 2),  # a left edge reaches the tile to the left
    ([(5, c) for c in range(16)], _conv(), 4),  # a line in a tile's middle row: one row of tiles
    ([(9, 9)], _conv(stride=2), 1),  # outputs 4 and 5 of each axis: one output tile
    ([(7, 7)], _conv(stride=2), 4),  # outputs 3 and 4: across the tile border
    ([(5, 5)], _conv(pad=2, dilation=2), 4),  # outputs 3, 5, 7: two tiles per axis, not three
    ([(0, 0)], _conv(pad=0), 1),  # valid conv at the corner
    ([(2, 2)], _conv(transpose=True, stride=2, output_padding=1), 4),  # scattered to 3, 4, 5
    ([(3, 3)], _conv(transpose=True, stride=2, output_padding=1), 1),  # scattered to 5, 6, 7
])
def test_conv_computes_exactly_the_tiles_its_halo_reaches(points, node, expected):
    assert _run(node, _pixels(points)) == expected


def test_no_active_tile_computes_nothing_and_all_active_computes_everything():
    assert _run(_conv(), np.zeros((1, 2, 16, 16), np.float32)) == 0
    dense = RNG.standard_normal((1, 2, 13, 17)).astype(np.float32)
    assert _run(_conv(), dense) == 4 * 5


def test_masked_conv_reads_only_what_the_mask_marks():
    """A mask that hides a non-zero pixel hides it from the conv too: the mask drives the kernel."""
    x = _pixels([(5, 5), (12, 12)])
    w = RNG.standard_normal((3, 2, 3, 3)).astype(np.float32)
    node = _conv()
    kept = x.copy()
    kept[0, 1, 12, 12] = 0
    y, mask, _ = masked_conv(node, x, w, (1, 3, 16, 16), SPEC, tiles.tile_mask(kept, SPEC))
    np.testing.assert_allclose(y, numpy_ref.conv(node, kept, w), rtol=1e-5, atol=1e-6)
    assert tiles.count(mask[:, 0]) == 1


@pytest.mark.parametrize("op,extra,exact", [
    ("Sigmoid", [], True), ("Tanh", [], True), ("Neg", [], True),  # strictly monotone or linear: y↑ != 0 iff x↑ != 0
    ("Add", [np.float32(0.5) * np.ones((1, 8, 1, 1), np.float32)], True),
    ("Mul", [np.float32(2.0) * np.ones((1, 8, 1, 1), np.float32)], True),
    ("Relu", [], False),  # negative before and after: no change, the mask is conservative
])
def test_propagated_masks_equal_the_datas_mask_where_the_rule_is_exact(op, extra, exact, executor):
    shape = (1, 8, 12, 12)
    model = ev.load_model(one_node_model(op, [shape] + extra))
    session = IncrementalSession(model, threshold=0.0, sparsify="none", tile=SPEC, executor=executor)
    node = session.graph.nodes[0].name
    session.executor.probes = {node}
    x = RNG.standard_normal(shape).astype(np.float32)
    x[0, 2, 1:3, 5], x[0, 6, 9, 9:12] = -5.0, 5.0
    before = session.step({"in0": x})["out0"]
    x = x.copy()
    x[0, 2, 1:3, 5] += 1.0  # stays negative: Relu does not change there
    x[0, 6, 9, 9:12] -= 2.0
    after = session.step({"in0": x})["out0"]
    propagated = session.executor.probed[node]
    data = tiles.active(tiles.tile_mask(after - before, SPEC))
    assert propagated.sum() == 2  # tile (0, 1) of channel block 0 and tile (2, 2) of block 1
    if exact:
        np.testing.assert_array_equal(propagated, data)
    else:
        assert (propagated >= data).all() and data.sum() < propagated.sum()


@pytest.mark.parametrize("seed", range(6))
def test_reach_is_every_output_whose_window_holds_an_active_pixel(seed):
    """tiles.reach against its definition, output pixel by output pixel, over kernels, strides, dilations
    and uneven pads (a pixel one position off, or a window one wider, fails)."""
    rng = np.random.default_rng(seed)
    for _ in range(20):
        (h, w), kernel = rng.integers(1, 14, 2), tuple(int(k) for k in rng.integers(1, 6, 2))
        strides, dilations = tuple(int(s) for s in rng.integers(1, 3, 2)), tuple(int(d) for d in rng.integers(1, 3, 2))
        pads = tuple(int(p) for p in rng.integers(0, 3, 4))  # (top, left, bottom, right)
        out_hw = tuple((size + pads[i] + pads[i + 2] - dilations[i] * (kernel[i] - 1) - 1) // strides[i] + 1
                       for i, size in enumerate((h, w)))
        if min(out_hw) < 1:
            continue
        pixels = rng.random((2, 3, h, w)) < rng.choice([0.02, 0.2])
        want = np.zeros((2, 3) + out_hw, bool)
        for oy in range(out_hw[0]):
            for ox in range(out_hw[1]):
                for ky in range(kernel[0]):
                    for kx in range(kernel[1]):
                        iy = oy * strides[0] - pads[0] + ky * dilations[0]
                        ix = ox * strides[1] - pads[1] + kx * dilations[1]
                        if 0 <= iy < h and 0 <= ix < w:
                            want[:, :, oy, ox] |= pixels[:, :, iy, ix]
        np.testing.assert_array_equal(tiles.reach(pixels, kernel, strides, pads, dilations, out_hw), want)
