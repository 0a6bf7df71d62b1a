"""The NumPy dense interpreter: the living specification of every IR op.

One function per op, registered by name; each takes the node (for its
attributes) and its input arrays, and returns one array or a tuple of them.
Faster executors are tested against these functions.
"""
from __future__ import annotations

import itertools
import math
import operator
from typing import Callable, NamedTuple

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from ..errors import EvconvError
from ..ir import Graph, Node
from .base import DenseExecutor

OPS = {}
# what the incremental rules need beyond the ops
zeros_like, bitwise_or, negative = np.zeros_like, np.bitwise_or, np.negative


def registrar(table: dict):
    """The `@op(name, ...)` decorator of an op table (registering a name twice is an error)."""
    def op(*names):
        def register(fn):
            for name in names:
                if name in table:
                    raise RuntimeError(f"op {name} registered twice")
                table[name] = fn
            return fn

        return register

    return op


def node_runner(table: dict, backend: str):
    """run_node(node, inputs) -> a tuple of outputs, for an op table; failures name the node."""
    def run_node(node: Node, inputs: list) -> tuple:
        try:
            out = table[node.op](node, *inputs)
        except EvconvError:
            raise
        except Exception as exc:  # a bug or an input the importer let through: say which node
            raise RuntimeError(f"node '{node.name}' ({node.op}) failed in {backend}: {exc}") from exc
        return out if isinstance(out, tuple) else (out,)

    return run_node


op, run_node = registrar(OPS), node_runner(OPS, "numpy")


def run(graph: Graph, feeds: dict[str, np.ndarray], keep: set[str] = frozenset()) -> dict[str, np.ndarray]:
    """Run the graph densely; return the graph outputs plus the values named in `keep`.

    Temporaries are dropped after their last use.
    """
    env = dict(graph.constants)
    env.update(feeds)
    wanted = set(graph.outputs) | set(keep)
    last = graph.last_use()
    for i, node in enumerate(graph.nodes):
        args = [env[name] if name else None for name in node.inputs]
        for name, value in zip(node.outputs, run_node(node, args)):
            env[name] = value
        for name in set(node.inputs):
            if name and last.get(name) == i and name not in wanted and name not in graph.constants:
                env.pop(name, None)
    return {name: env[name] for name in wanted}


# ---------------------------------------------------------------- helpers
def _pad_spatial(x, pads, value=0.0):
    """pads in ONNX order: all begins, then all ends, for the spatial axes."""
    n = len(pads) // 2
    widths = [(0, 0), (0, 0)] + list(zip(pads[:n], pads[n:]))
    return np.pad(x, widths, constant_values=value)


def _windows(x, kernel, strides, dilations):
    """View (N, C, *out, *kernel) of every window of the (already padded) x."""
    reach = [d * (k - 1) + 1 for k, d in zip(kernel, dilations)]
    view = sliding_window_view(x, reach, axis=tuple(range(2, x.ndim)))
    every = (slice(None),) * 2
    return view[every + tuple(slice(None, None, s) for s in strides) + tuple(slice(None, None, d) for d in dilations)]


def pool_output_size(size, kernel, stride, dilation, pad_begin, pad_end, ceil_mode):
    span = size + pad_begin + pad_end - dilation * (kernel - 1) - 1
    if not ceil_mode:
        return span // stride + 1
    out = -(-span // stride) + 1
    if (out - 1) * stride >= size + pad_begin:  # the last window must start inside the input or its begin pad
        out -= 1
    return out


def _pool_pads(x, node):
    """Begin/end pads, with the extra end pad ceil_mode needs for its last window."""
    a = node.attrs
    k, s, d, pads = a["kernel_shape"], a["strides"], a["dilations"], a["pads"]
    n = len(k)
    ends = []
    for i in range(n):
        out = pool_output_size(x.shape[2 + i], k[i], s[i], d[i], pads[i], pads[n + i], a.get("ceil_mode", 0))
        ends.append(max((out - 1) * s[i] + d[i] * (k[i] - 1) + 1 - x.shape[2 + i] - pads[i], 0))
    return list(pads[:n]) + ends


# ---------------------------------------------------------------- linear
@op("Conv")
def conv(node, x, w, b=None):
    """A sum over the kernel positions of (outputs x channels) @ (channels x output pixels), per group (an
    im2col matrix is 9x the input for a 3x3 kernel, and gathering it cost most of a step). At stride 1 a
    position's pixels are one flat run of the padded input, shifted (a view: no copy), and the outputs are
    computed on the padded input's rows, then cropped (28% faster at 260x346, 23-33% at 128x128 on
    this project's CPU); at other strides each position copies a strided slice. Sums in the inputs' precision
    (float64 inputs: one rounding to float32, the result's type, at the end)."""
    a = node.attrs
    g, strides, dilations = a["group"], a["strides"], a["dilations"]
    n = x.shape[0]
    m, cg = w.shape[:2]
    kernel = w.shape[2:]
    padded = _pad_spatial(x, a["pads"])
    out_sp = tuple((size - d * (k - 1) - 1) // s + 1
                   for size, k, s, d in zip(padded.shape[2:], kernel, strides, dilations))
    positions = list(itertools.product(*map(range, kernel)))
    if all(s == 1 for s in strides):
        grid = (out_sp[0], *padded.shape[3:])  # the output rows on the padded input's grid
        steps = [math.prod(padded.shape[3 + i:]) for i in range(len(kernel))]  # each spatial axis's flat stride
        length = sum((o - 1) * step for o, step in zip(out_sp, steps)) + 1
        flat = padded.reshape(n, g, cg, -1)
        windows = (flat[..., offset:offset + length] for offset in
                   (sum(p * d * step for p, d, step in zip(position, dilations, steps)) for position in positions))
    else:
        grid, length = out_sp, math.prod(out_sp)
        windows = (padded[(slice(None),) * 2 + tuple(slice(p * d, p * d + s * (o - 1) + 1, s) for p, d, s, o in
                                                     zip(position, dilations, strides, out_sp))].reshape(n, g, cg, length)
                   for position in positions)
    # (positions, groups, outputs, channels), contiguous per position: BLAS takes no strided operand
    per_position = np.ascontiguousarray(np.moveaxis(w.reshape(g, m // g, cg, -1), -1, 0))
    y = np.zeros((n, g, m // g, math.prod(grid)), np.result_type(x, w))
    for weights, window in zip(per_position, windows):
        y[..., :length] += np.matmul(weights, window)
    y = y.reshape(n, m, *grid)[(slice(None),) * 2 + tuple(slice(o) for o in out_sp)]
    if b is not None:
        y = y + b.reshape((1, m) + (1,) * len(kernel))
    return np.ascontiguousarray(y, dtype=np.float32)


def conv_transpose_output_size(size, kernel, stride, dilation, pad_begin, pad_end, output_padding):
    return stride * (size - 1) + output_padding + dilation * (kernel - 1) + 1 - pad_begin - pad_end


@op("ConvTranspose")
def conv_transpose(node, x, w, b=None):
    a = node.attrs
    g, strides, dil, pads, opad = a["group"], a["strides"], a["dilations"], a["pads"], a["output_padding"]
    n, c = x.shape[:2]
    cg, mg = c // g, w.shape[1]
    kernel, in_sp = w.shape[2:], x.shape[2:]
    nd = len(kernel)
    cols = np.matmul(
        x.reshape(n, g, cg, -1).transpose(0, 1, 3, 2), w.reshape(g, cg, mg * math.prod(kernel))
    ).reshape(n, g, *in_sp, mg, *kernel)
    full = [s * (i - 1) + d * (k - 1) + 1 + op_ for i, k, s, d, op_ in zip(in_sp, kernel, strides, dil, opad)]
    y = np.zeros((n, g, mg, *full), cols.dtype)  # (sums in the inputs' precision, as conv's)
    cols = np.moveaxis(cols, 2 + nd, 2)  # (n, g, mg, *in_sp, *kernel)
    for pos in itertools.product(*(range(k) for k in kernel)):
        where = tuple(slice(p * d, p * d + s * (i - 1) + 1, s) for p, d, s, i in zip(pos, dil, strides, in_sp))
        y[(slice(None),) * 3 + where] += cols[(Ellipsis,) + pos]
    crop = tuple(slice(pads[i], full[i] - pads[nd + i]) for i in range(nd))
    y = y[(slice(None),) * 3 + crop].reshape(n, g * mg, *[cr.stop - cr.start for cr in crop])
    if b is not None:
        y = y + b.reshape((1, -1) + (1,) * nd)
    return np.ascontiguousarray(y, dtype=np.float32)


@op("Gemm")
def gemm(node, a_, b, c=None):
    at = node.attrs
    a_ = a_.T if at["transA"] else a_
    b = b.T if at["transB"] else b
    y = at["alpha"] * (a_ @ b)
    if c is not None:
        y = y + at["beta"] * c
    return y.astype(np.float32, copy=False)


@op("MatMul")
def matmul(node, a, b):
    return np.matmul(a, b)

@op("Einsum")
def einsum(node, *xs):
    return np.einsum(node.attrs["equation"], *xs)


@op("Add")
def add(node, a, b):
    return a + b


@op("Sub")
def sub(node, a, b):
    return a - b


@op("Mul")
def mul(node, a, b):
    return a * b


@op("Div")
def div(node, a, b):
    return a / b if np.issubdtype(np.result_type(a, b), np.floating) else np.trunc(a / b).astype(a.dtype)


@op("Sum")
def sum_(node, *xs):
    return sum(xs[1:], xs[0])


@op("Max")
def max_(node, *xs):
    return np.maximum.reduce(np.broadcast_arrays(*xs))


@op("Min")
def min_(node, *xs):
    return np.minimum.reduce(np.broadcast_arrays(*xs))


@op("Neg")
def neg(node, x):
    return -x


@op("AveragePool")
def average_pool(node, x):
    a = node.attrs
    pads = _pool_pads(x, node)
    n = len(a["kernel_shape"])
    total = _windows(_pad_spatial(x, pads), a["kernel_shape"], a["strides"], a["dilations"])
    axes = tuple(range(-n, 0))
    sums = total.sum(axis=axes)
    # the divisor counts the input, plus the explicit pads when count_include_pad; never ceil_mode's extra
    ones = np.ones((1, 1) + x.shape[2:], np.float32)
    if a["count_include_pad"]:
        ones = _pad_spatial(ones, a["pads"], 1.0)
        extra = [p - q for p, q in zip(pads, a["pads"])]
        counted = _pad_spatial(ones, extra)
    else:
        counted = _pad_spatial(ones, pads)
    counts = _windows(counted, a["kernel_shape"], a["strides"], a["dilations"]).sum(axis=axes)
    return (sums / counts).astype(np.float32)


@op("GlobalAveragePool")
def global_average_pool(node, x):
    return x.mean(axis=tuple(range(2, x.ndim)), keepdims=True)


@op("BatchNormalization")
def batch_normalization(node, x, scale, shift):
    """The inference-time affine form: the importer folds mean, var and eps into scale and shift."""
    shape = (1, -1) + (1,) * (x.ndim - 2)
    return (x * scale.reshape(shape) + shift.reshape(shape)).astype(np.float32, copy=False)


@op("ReduceSum")
def reduce_sum(node, x):
    return np.sum(x, axis=node.attrs["axes"], keepdims=bool(node.attrs["keepdims"])).astype(x.dtype)

@op("CumSum")
def cum_sum(node, x):
    """Running sums along axis, from its end with reverse; exclusive leaves each element out of its own."""
    a, axis = node.attrs, node.attrs["axis"]
    y = np.flip(x, axis) if a["reverse"] else x
    y = np.cumsum(y, axis=axis, dtype=x.dtype)
    if a["exclusive"]:
        y = np.concatenate([np.zeros_like(np.take(y, [0], axis=axis)), np.take(y, range(x.shape[axis] - 1), axis=axis)],
                           axis=axis)
    return np.flip(y, axis) if a["reverse"] else y


@op("ReduceMean")
def reduce_mean(node, x):
    return np.mean(x, axis=node.attrs["axes"], keepdims=bool(node.attrs["keepdims"])).astype(x.dtype)


REDUCE = {
    "ReduceMax": np.max, "ReduceMin": np.min, "ReduceProd": np.prod,
    "ReduceL1": lambda x, axis, keepdims: np.sum(np.abs(x), axis=axis, keepdims=keepdims),
    "ReduceL2": lambda x, axis, keepdims: np.sqrt(np.sum(np.square(x), axis=axis, keepdims=keepdims)),
    "ReduceSumSquare": lambda x, axis, keepdims: np.sum(np.square(x), axis=axis, keepdims=keepdims),
    "ReduceLogSum": lambda x, axis, keepdims: np.log(np.sum(x, axis=axis, keepdims=keepdims)),
    "ReduceLogSumExp": lambda x, axis, keepdims: np.logaddexp.reduce(x, axis=axis, keepdims=keepdims),
}


def reduce(node, x):
    return REDUCE[node.op](x, axis=node.attrs["axes"], keepdims=bool(node.attrs["keepdims"])).astype(x.dtype)


for _name in REDUCE:
    op(_name)(reduce)


@op("Pad")
def pad(node, x):
    a = node.attrs
    n = x.ndim
    widths = list(zip(a["pads"][:n], a["pads"][n:]))
    # negative pads crop
    crop = tuple(slice(-min(b, 0), x.shape[i] + min(e, 0)) for i, (b, e) in enumerate(widths))
    x = x[crop]
    widths = [(max(b, 0), max(e, 0)) for b, e in widths]
    if a["mode"] == "constant":
        return np.pad(x, widths, constant_values=np.array(a["value"], x.dtype))
    return np.pad(x, widths, mode={"reflect": "reflect", "edge": "edge", "wrap": "wrap"}[a["mode"]])


def resize_source_coords(mode, out_len, in_len, scale):
    """Input coordinate of each output index along one axis (ONNX Resize), in float32 as onnxruntime computes it."""
    x, scale = np.arange(out_len, dtype=np.float32), np.float32(scale)
    if mode == "half_pixel":
        return (x + 0.5) / scale - 0.5
    if mode == "pytorch_half_pixel":
        return (x + 0.5) / scale - 0.5 if out_len > 1 else np.zeros_like(x)
    if mode == "align_corners":
        return x * np.float32(in_len - 1) / np.float32(out_len - 1) if out_len > 1 else np.zeros_like(x)
    if mode == "asymmetric":
        return x / scale
    if mode == "half_pixel_symmetric":
        adjustment = np.float32(out_len) / (scale * np.float32(in_len))
        offset = np.float32(in_len) / 2 * (1 - adjustment)
        return offset + (x + 0.5) / scale - 0.5
    raise ValueError(f"coordinate_transformation_mode {mode}")


def _nearest_index(coords, rounding):
    return {
        "round_prefer_floor": np.ceil(coords - 0.5),
        "round_prefer_ceil": np.floor(coords + 0.5),
        "floor": np.floor(coords),
        "ceil": np.ceil(coords),
    }[rounding]


def nearest_sources(attrs: dict, shape) -> dict[int, np.ndarray]:
    """{axis: the source index of each output index} of a nearest Resize of a tensor of this shape, for the
    axes it resizes."""
    return {axis: np.clip(_nearest_index(resize_source_coords(attrs["coordinate_transformation_mode"], out_len, in_len,
                                                              scale), attrs["nearest_mode"]), 0, in_len - 1).astype(np.int64)
            for axis, in_len, out_len, scale in resized_axes(attrs, shape)}


def _keys(distance, a):
    """Keys' cubic kernel (coefficient a) at these distances: zero from 2 on."""
    d = np.abs(distance)
    near = ((a + 2) * d - (a + 3)) * d * d + 1
    far = ((a * d - 5 * a) * d + 8 * a) * d - 4 * a
    return np.where(d <= 1, near, np.where(d < 2, far, 0.0))


def _cubic_weights(ratio, a):
    """The four taps' weights at distances 1 + ratio, ratio, 1 - ratio, 2 - ratio (taps -1..2 from ratio's)."""
    return _keys(np.arange(-1, 3).reshape((4,) + (1,) * np.ndim(ratio)) - ratio, a)


def interpolation_taps(attrs: dict, in_len: int, out_len: int, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """(source indices, weights), each (taps, out_len), of a linear or cubic Resize along one axis: each output
    is the weighted sum of its taps, the ones within the kernel's reach of the coordinate (the left one where
    it lies on a pixel), clamped to the edge; with exclude_outside those outside get no weight and the rest
    are renormalised; with antialias a downscale's kernel is widened by 1 / scale and its weights
    renormalised (onnx's reference; onnxruntime agrees, but for align_corners)."""
    coords = resize_source_coords(attrs["coordinate_transformation_mode"], out_len, in_len, scale).astype(np.float64)
    base = np.ceil(coords).astype(np.int64) - 1
    stretch = min(scale, 1.0) if attrs["antialias"] else 1.0
    first = int(np.floor(-(1 if attrs["mode"] == "linear" else 2) / stretch)) + 1
    offsets = np.arange(first, 2 - first)[:, None]
    distance = stretch * (offsets - (coords - base))
    if attrs["mode"] == "linear":
        weights = np.clip(1 - np.abs(distance), 0, None)
    else:
        weights = _keys(distance, attrs["cubic_coeff_a"])
    taps = base + offsets
    if attrs["exclude_outside"]:
        weights = np.where((taps >= 0) & (taps < in_len), weights, 0)
    if attrs["antialias"] or attrs["exclude_outside"]:
        weights = weights / weights.sum(axis=0)
    return np.clip(taps, 0, in_len - 1), weights.astype(np.float32)


def resized_axes(attrs: dict, shape):
    """(axis, in_len, out_len, scale) of each axis a Resize changes."""
    return [(axis, n, m, s) for axis, (n, m, s) in enumerate(zip(shape, attrs["sizes"], attrs["scales"]))
            if n != m or s != 1.0]


@op("Resize")
def resize(node, x):
    a = node.attrs
    y = x
    if a["mode"] == "nearest":
        for axis, index in nearest_sources(a, x.shape).items():
            y = np.take(y, index, axis=axis)
        return y
    for axis, in_len, out_len, scale in resized_axes(a, x.shape):
        taps, weights = interpolation_taps(a, in_len, out_len, scale)
        along = (-1,) + (1,) * (x.ndim - axis - 1)
        y = sum(np.take(y, t, axis=axis) * w.reshape(along) for t, w in zip(taps, weights))
    return y.astype(x.dtype, copy=False)


def grid_source(coord, size: int, align_corners: bool):
    """GridSample's source pixel coordinate of a normalised one (-1 and 1: the edge pixels' centres with
    align_corners, else the image's edges)."""
    if align_corners:
        return (coord + 1) / 2 * (size - 1)
    return ((coord + 1) * size - 1) / 2


def _reflected(index, size: int, align_corners: bool):
    """Integer taps reflected into the image: about the edge pixels' centres with align_corners, else about
    the image's edges."""
    if size == 1:
        return np.zeros_like(index)
    period = 2 * (size - 1) if align_corners else 2 * size
    index = np.mod(index, period)
    return np.where(index < size, index, period - index - (0 if align_corners else 1))


def _grid_taps(x, iy, ix, padding: str, align_corners: bool):
    """x[n, :, iy, ix] for integer taps (N, H_out, W_out) of each image n, padded as GridSample's padding_mode
    says: zeros outside, the nearest border pixel, or reflected."""
    n, c, h, w = x.shape
    inside = (iy >= 0) & (iy < h) & (ix >= 0) & (ix < w)
    if padding == "reflection":
        iy, ix = _reflected(iy, h, align_corners), _reflected(ix, w, align_corners)
    iy, ix = np.clip(iy, 0, h - 1), np.clip(ix, 0, w - 1)
    picked = x[np.arange(n)[:, None, None], :, iy, ix]  # (N, H_out, W_out, C)
    if padding == "zeros":
        picked = np.where(inside[..., None], picked, 0)
    return picked.transpose(0, 3, 1, 2)


@op("GridSample")
def grid_sample(node, x, grid):
    """Each output pixel sampled from x at its grid position (x then y, normalised to [-1, 1]): the nearest
    pixel (halves to even), bilinear or bicubic (Keys' kernel, a = -0.75) over taps padded one by one."""
    a = node.attrs
    align, padding = bool(a["align_corners"]), a["padding_mode"]
    gx = grid_source(grid[..., 0], x.shape[3], align)  # (in the grid's precision, as onnxruntime and torch)
    gy = grid_source(grid[..., 1], x.shape[2], align)
    if a["mode"] == "nearest":
        return _grid_taps(x, np.rint(gy).astype(np.int64), np.rint(gx).astype(np.int64), padding, align)
    y0, x0 = np.floor(gy), np.floor(gx)
    if a["mode"] == "linear":
        offsets, wy, wx = (0, 1), [1 - (gy - y0), gy - y0], [1 - (gx - x0), gx - x0]
    else:
        offsets, wy, wx = (-1, 0, 1, 2), _cubic_weights(gy - y0, -0.75), _cubic_weights(gx - x0, -0.75)
    y0, x0 = y0.astype(np.int64), x0.astype(np.int64)
    out = sum(_grid_taps(x, y0 + dy, x0 + dx, padding, align) * (wy[i] * wx[j])[:, None]
              for i, dy in enumerate(offsets) for j, dx in enumerate(offsets))
    return out.astype(x.dtype)


# ---------------------------------------------------------------- layout
@op("Identity", "Sparsify")
def identity(node, x):
    """Sparsify only rounds increments: on dense values it is the identity."""
    return x


@op("Reshape")
def reshape(node, x):
    return x.reshape(node.attrs["shape"])


@op("Transpose")
def transpose(node, x):
    return np.ascontiguousarray(x.transpose(node.attrs["perm"]))


@op("Concat")
def concat(node, *xs):
    return np.concatenate(xs, axis=node.attrs["axis"])


@op("Split")
def split(node, x):
    bounds = np.cumsum(node.attrs["split"])[:-1]
    return tuple(np.split(x, bounds, axis=node.attrs["axis"]))


@op("Slice")
def slice_(node, x):
    return x[tuple(slice(*s) for s in node.attrs["slices"])]


@op("Expand")
def expand(node, x):
    return np.broadcast_to(x, node.attrs["shape"]).copy()


@op("Tile")
def tile(node, x):
    return np.tile(x, node.attrs["repeats"])


@op("Gather")
def gather(node, data, indices):
    axis = node.attrs["axis"]
    indices = np.where(indices < 0, indices + data.shape[axis], indices)
    return np.take(data, indices, axis=axis)


@op("GatherND")
def gather_nd(node, data, indices):
    """data[index tuple] for each tuple on indices' last axis (negative: from the end, as numpy indexes),
    within each of the batch_dims leading axes data and indices share."""
    b, k = node.attrs["batch_dims"], indices.shape[-1]
    tuples = indices.reshape(int(np.prod(data.shape[:b])), -1, k)
    rows = data.reshape((-1,) + data.shape[b:])
    picked = rows[(np.arange(len(rows))[:, None],) + tuple(tuples[..., j] for j in range(k))]
    return picked.reshape(indices.shape[:-1] + data.shape[b + k:])


@op("GatherElements")
def gather_elements(node, data, indices):
    axis = node.attrs["axis"]
    return np.take_along_axis(data, np.where(indices < 0, indices + data.shape[axis], indices), axis=axis)


def _put(y, where, values):
    y[where] = values


SCATTER_UFUNCS = {"none": _put, "add": np.add.at, "mul": np.multiply.at, "max": np.maximum.at, "min": np.minimum.at}


@op("ScatterND")
def scatter_nd(node, data, indices, updates):
    """data with the slices at indices (..., k) replaced by, or reduced with, updates."""
    k, y = indices.shape[-1], data.copy()
    where = tuple(np.moveaxis(indices.reshape(-1, k), -1, 0))
    SCATTER_UFUNCS[node.attrs["reduction"]](y, where, updates.reshape((-1,) + data.shape[k:]))
    return y

@op("ScatterElements")
def scatter_elements(node, data, indices, updates):
    """data with the elements at indices along axis (negative: from the end) replaced by, or reduced with,
    updates (repeated indices: reduced in turn)."""
    axis, y = node.attrs["axis"], data.copy()
    where = list(np.indices(indices.shape, sparse=True))
    where[axis] = indices  # (negative ones from the end, as numpy indexes)
    SCATTER_UFUNCS[node.attrs["reduction"]](y, tuple(where), updates)
    return y


@op("DepthToSpace")
def depth_to_space(node, x):
    b, (n, c, h, w) = node.attrs["blocksize"], x.shape
    if node.attrs["mode"] == "DCR":
        y = x.reshape(n, b, b, c // (b * b), h, w).transpose(0, 3, 4, 1, 5, 2)
    else:
        y = x.reshape(n, c // (b * b), b, b, h, w).transpose(0, 1, 4, 2, 5, 3)
    return np.ascontiguousarray(y.reshape(n, c // (b * b), h * b, w * b))

@op("Trilu")
def trilu(node, x):
    """The upper (or lower) triangle of the last two axes from diagonal k; the rest zero."""
    return (np.triu if node.attrs["upper"] else np.tril)(x, node.attrs["k"])


# the depth axis as (row, column, channel) or (channel, row, column)
SPACE_TO_DEPTH_ORDER = {"DCR": (0, 3, 5, 1, 2, 4), "CRD": (0, 1, 3, 5, 2, 4)}


@op("SpaceToDepth")
def space_to_depth(node, x):
    b, (n, c, h, w) = node.attrs["blocksize"], x.shape
    y = x.reshape(n, c, h // b, b, w // b, b).transpose(SPACE_TO_DEPTH_ORDER[node.attrs["mode"]])
    return np.ascontiguousarray(y.reshape(n, c * b * b, h // b, w // b))


# ---------------------------------------------------------------- unary
def _sigmoid(x):
    return (0.5 * (1.0 + np.tanh(0.5 * x))).astype(x.dtype, copy=False)


_erf = np.frompyfunc(math.erf, 1, 1)  # (numpy has no erf; the reference takes the exact one)


def _gelu(x, approximate):
    if approximate == "tanh":
        return 0.5 * x * (1 + np.tanh(np.sqrt(2 / np.pi) * (x + 0.044715 * x.astype(np.float64) ** 3)))
    return 0.5 * x * (1 + _erf(x.astype(np.float64) / np.sqrt(2)).astype(np.float64))


UNARY = {
    "Relu": lambda x, a: np.maximum(x, 0),
    "LeakyRelu": lambda x, a: np.where(x >= 0, x, x * np.float32(a["alpha"])),
    "Sigmoid": lambda x, a: _sigmoid(x),
    "Tanh": lambda x, a: np.tanh(x),
    "Clip": lambda x, a: np.clip(x, a["min"], a["max"]).astype(x.dtype, copy=False),
    "Elu": lambda x, a: np.where(x > 0, x, np.float32(a["alpha"]) * np.expm1(np.minimum(x, 0))),
    "Selu": lambda x, a: np.float32(a["gamma"])
    * np.where(x > 0, x, np.float32(a["alpha"]) * np.expm1(np.minimum(x, 0))),
    "HardSigmoid": lambda x, a: np.clip(np.float32(a["alpha"]) * x + np.float32(a["beta"]), 0, 1),
    "HardSwish": lambda x, a: x * np.clip(x / np.float32(6) + np.float32(0.5), 0, 1),
    "Softplus": lambda x, a: np.logaddexp(x, np.float32(0)),
    "Softsign": lambda x, a: x / (1 + np.abs(x)),
    "Exp": lambda x, a: np.exp(x),
    "Abs": lambda x, a: np.abs(x),
    "Sqrt": lambda x, a: np.sqrt(x),
    "Cast": lambda x, a: x.astype(a["to"]),
    "Erf": lambda x, a: _erf(x.astype(np.float64)).astype(np.float64),
    "Gelu": lambda x, a: _gelu(x, a["approximate"]),
    "Mish": lambda x, a: x * np.tanh(np.logaddexp(x, np.float32(0))),
    "Log": lambda x, a: np.log(x),
    "Reciprocal": lambda x, a: np.reciprocal(x),
    "Floor": lambda x, a: np.floor(x),
    "Ceil": lambda x, a: np.ceil(x),
    "Round": lambda x, a: np.round(x),  # (half to even, as onnx's)
    "Sign": lambda x, a: np.sign(x),
    "Sin": lambda x, a: np.sin(x),
    "Cos": lambda x, a: np.cos(x),
    "Celu": lambda x, a: np.maximum(x, 0) + np.minimum(0, np.float32(a["alpha"]) * np.expm1(x / np.float32(a["alpha"]))),
    "ThresholdedRelu": lambda x, a: np.where(x > np.float32(a["alpha"]), x, 0),
    "Tan": lambda x, a: np.tan(x),
    "Asin": lambda x, a: np.arcsin(x),
    "Acos": lambda x, a: np.arccos(x),
    "Atan": lambda x, a: np.arctan(x),
    "Sinh": lambda x, a: np.sinh(x),
    "Cosh": lambda x, a: np.cosh(x),
    "Asinh": lambda x, a: np.arcsinh(x),
    "Acosh": lambda x, a: np.arccosh(x),
    "Atanh": lambda x, a: np.arctanh(x),
    "Shrink": lambda x, a: np.where(x < -a["lambd"], x + np.float32(a["bias"]),
                                    np.where(x > a["lambd"], x - np.float32(a["bias"]), 0)),
    "Swish": lambda x, a: x * _sigmoid(np.float32(a["alpha"]) * x),
}


def unary(node, x):
    return UNARY[node.op](x, node.attrs).astype(x.dtype if node.op != "Cast" else node.attrs["to"], copy=False)


for _name in UNARY:
    op(_name)(unary)


@op("QuantizeLinear")
def quantize_linear(node, x, scale, zero_point):
    """Rounded half to even, saturated to the zero point's type (scale and zero point broadcast by the importer)."""
    limits = np.iinfo(zero_point.dtype)
    return np.clip(np.rint(x / scale) + zero_point, limits.min, limits.max).astype(zero_point.dtype)


@op("DequantizeLinear")
def dequantize_linear(node, x, scale, zero_point):
    return ((x.astype(np.int64) - zero_point).astype(np.float32) * scale).astype(np.float32)


@op("PRelu")
def prelu(node, x, slope):
    return np.where(x >= 0, x, x * slope).astype(x.dtype, copy=False)


@op("Pow")
def pow_(node, x, exponent):
    return np.power(x, exponent).astype(x.dtype, copy=False)


@op("Elementwise")
def elementwise(node, *inputs):
    """A fused region of elementwise ops (passes.fuse_boolean_regions), run node by node."""
    return run_region(node, inputs, run_node)


def run_region(node, inputs, runner) -> tuple:
    """The outputs of an Elementwise node's sub-nodes run in turn by `runner` (an executor's run_node)."""
    env = dict(zip(node.inputs, inputs))
    for sub in node.attrs["nodes"]:
        env.update(zip(sub.outputs, runner(sub, [env[n] if n else None for n in sub.inputs])))
    return tuple(env[name] for name in node.outputs)


# ---------------------------------------------------------------- pooling
@op("MaxPool")
def max_pool(node, x):
    """Each window's maximum; with two outputs also its flat index in x (the first of equal maxima)."""
    a = node.attrs
    pads, nd = _pool_pads(x, node), len(a["kernel_shape"])
    win = _windows(_pad_spatial(x, pads, -np.inf), a["kernel_shape"], a["strides"], a["dilations"])
    y = win.max(axis=tuple(range(-nd, 0))).astype(x.dtype, copy=False)
    if len(node.outputs) == 1:
        return y
    flat = win.reshape(win.shape[:-nd] + (-1,))
    where = _windows(_pad_spatial(np.arange(x.size).reshape(x.shape), pads, -1), a["kernel_shape"], a["strides"],
                     a["dilations"])
    picked = np.take_along_axis(where.reshape(flat.shape), flat.argmax(axis=-1)[..., None], axis=-1)[..., 0]
    return y, picked.astype(np.int64)


@op("MaxUnpool")
def max_unpool(node, x, indices):
    y = np.zeros(int(np.prod(node.attrs["shape"])), x.dtype)
    y[indices.reshape(-1)] = x.reshape(-1)
    return y.reshape(node.attrs["shape"])


@op("GlobalMaxPool")
def global_max_pool(node, x):
    return x.max(axis=tuple(range(2, x.ndim)), keepdims=True)


# ---------------------------------------------------------------- dense
def attention_allowed(attrs: dict, queries: int, keys: int) -> np.ndarray:
    """(queries, keys): which keys each query attends for is_causal and the windows (no cache: offset 0)."""
    i, j = np.arange(queries)[:, None], np.arange(keys)[None, :]
    allowed = np.ones((queries, keys), bool)
    if attrs["is_causal"]:
        allowed &= j <= i
    if attrs["left"] >= 0:
        allowed &= j >= i - attrs["left"]
    if attrs["right"] >= 0:
        allowed &= j <= i + attrs["right"]
    return allowed


def attention_heads(attrs: dict, q, k, v, repeat=lambda x, n: np.repeat(x, n, 1)):
    """3-D Q, K, V split into heads (batch, heads, sequence, head size); K's and V's heads repeated for the
    query heads they serve (grouped-query attention; `repeat(x, n)` along axis 1, the array library's)."""
    if q.ndim == 3:
        q, k, v = (x.reshape(x.shape[0], x.shape[1], heads, -1).swapaxes(1, 2)
                   for x, heads in ((q, attrs["q_heads"]), (k, attrs["kv_heads"]), (v, attrs["kv_heads"])))
    group = q.shape[1] // k.shape[1]
    return q, repeat(k, group), repeat(v, group)


@op("Attention")
def attention(node, q, k, v, mask=None):
    """softmax(Q K^T scale, soft-capped, plus an additive mask, over the allowed keys) V; a query that may
    attend no key gets zeros."""
    a, three_d, batch = node.attrs, q.ndim == 3, q.shape[0]
    q, k, v = attention_heads(a, q, k, v)
    scores = (q @ k.swapaxes(-1, -2)) * np.float32(a["scale"] or 1 / math.sqrt(q.shape[-1]))
    if a["softcap"]:
        scores = np.float32(a["softcap"]) * np.tanh(scores / np.float32(a["softcap"]))
    allowed = attention_allowed(a, q.shape[-2], k.shape[-2])
    if mask is not None:
        allowed = allowed & mask if mask.dtype == np.bool_ else allowed
        scores = scores if mask.dtype == np.bool_ else scores + mask
    scores = np.where(allowed, scores, -np.inf)
    peak = scores.max(axis=-1, keepdims=True)
    e = np.where(allowed, np.exp(scores - np.where(np.isfinite(peak), peak, 0)), 0)
    total = e.sum(axis=-1, keepdims=True)
    y = (np.divide(e, total, out=np.zeros_like(e), where=total > 0) @ v).astype(q.dtype)
    return y.swapaxes(1, 2).reshape(batch, y.shape[2], -1) if three_d else y


@op("Softmax")
def softmax(node, x):
    axes = node.attrs["axes"]
    e = np.exp(x - x.max(axis=axes, keepdims=True))
    return (e / e.sum(axis=axes, keepdims=True)).astype(x.dtype, copy=False)


@op("LogSoftmax")
def log_softmax(node, x):
    axes = node.attrs["axes"]
    shifted = x - x.max(axis=axes, keepdims=True)
    return (shifted - np.log(np.exp(shifted).sum(axis=axes, keepdims=True))).astype(x.dtype, copy=False)

@op("Hardmax")
def hardmax(node, x):
    """1 at the first maximum over the axes (trailing ones before opset 13), 0 elsewhere."""
    axes, keep = node.attrs["axes"], x.ndim - len(node.attrs["axes"])
    moved = np.moveaxis(x, axes, range(keep, x.ndim))
    flat = moved.reshape(moved.shape[:keep] + (-1,))
    hot = (np.arange(flat.shape[-1]) == flat.argmax(axis=-1)[..., None]).astype(x.dtype)
    return np.moveaxis(hot.reshape(moved.shape), range(keep, x.ndim), axes)


@op("LpNormalization")
def lp_normalization(node, x):
    order, axis = node.attrs["p"], node.attrs["axis"]
    return (x / np.linalg.norm(x.astype(np.float64), ord=order, axis=axis, keepdims=True)).astype(x.dtype)


@op("MeanVarianceNormalization")
def mean_variance_normalization(node, x):
    """(x - mean) / (std + 1e-9) over the axes, as the spec's function body computes it."""
    x64, axes = x.astype(np.float64), node.attrs["axes"]
    centred = x64 - x64.mean(axis=axes, keepdims=True)
    return (centred / (np.sqrt(np.mean(np.square(centred), axis=axes, keepdims=True)) + 1e-9)).astype(x.dtype)


@op("LRN")
def lrn(node, x):
    a = node.attrs
    size = a["size"]
    sq = np.pad(np.square(x), [(0, 0), ((size - 1) // 2, size // 2)] + [(0, 0)] * (x.ndim - 2))
    window_sum = sliding_window_view(sq, size, axis=1).sum(axis=-1)
    return (x / (a["bias"] + a["alpha"] / size * window_sum) ** a["beta"]).astype(x.dtype, copy=False)


@op("InstanceNormalization")
def instance_normalization(node, x, scale, bias):
    axes = tuple(range(2, x.ndim))
    mean = x.mean(axis=axes, keepdims=True)
    var = x.var(axis=axes, keepdims=True)
    shape = (1, -1) + (1,) * (x.ndim - 2)
    y = (x - mean) / np.sqrt(var + np.float32(node.attrs["epsilon"])) * scale.reshape(shape) + bias.reshape(shape)
    return y.astype(x.dtype, copy=False)


# ---------------------------------------------------------------- logic and indices
# (operators: they work on torch tensors as they are, so the torch executor shares them)
COMPARE = {"Equal": operator.eq, "Less": operator.lt, "Greater": operator.gt, "LessOrEqual": operator.le,
           "GreaterOrEqual": operator.ge, "And": operator.and_, "Or": operator.or_, "Xor": operator.xor}


@op(*COMPARE)
def compare(node, a, b):
    return COMPARE[node.op](a, b)


@op("Not")
def not_(node, x):
    return ~x  # (ONNX's Not takes booleans)


@op("IsNaN")
def is_nan(node, x):
    return x != x  # (NaN alone is unequal to itself)


@op("IsInf")
def is_inf(node, x):
    return ((x == math.inf) & bool(node.attrs["positive"])) | ((x == -math.inf) & bool(node.attrs["negative"]))


@op("Mod")
def mod(node, a, b):
    """fmod 1: C's fmod (the dividend's sign); 0: the divisor's sign, as Python's %."""
    return (np.fmod if node.attrs["fmod"] else np.mod)(a, b)


@op("Where")
def where(node, condition, x, y):
    return np.where(condition, x, y)


@op("Range")
def range_(node, start, limit, delta):
    """Only ever folded (the importer takes constant inputs: others would give a data-dependent shape)."""
    return np.arange(start, limit, delta, dtype=np.result_type(start, limit, delta))


@op("ArgMax", "ArgMin")
def arg_reduce(node, x):
    a, pick = node.attrs, np.argmax if node.op == "ArgMax" else np.argmin
    if a["last"]:  # the last of equal values: the first of the reversed axis
        index = x.shape[a["axis"]] - 1 - pick(np.flip(x, axis=a["axis"]), axis=a["axis"])
    else:
        index = pick(x, axis=a["axis"])
    return np.expand_dims(index, a["axis"]).astype(np.int64) if a["keepdims"] else index.astype(np.int64)

@op("TopK")
def top_k(node, x):
    """The k largest (or smallest) along axis, sorted, and their indices; equal values: the lower index first."""
    a = node.attrs
    order = np.argsort(-x.astype(np.float64) if a["largest"] else x, axis=a["axis"], kind="stable")
    index = np.take(order, range(a["k"]), axis=a["axis"])
    return np.take_along_axis(x, index, axis=a["axis"]), index.astype(np.int64)


def _normalized(x, axes, epsilon):
    x64 = x.astype(np.float64)
    mean = x64.mean(axis=axes, keepdims=True)
    return (x64 - mean) / np.sqrt(x64.var(axis=axes, keepdims=True) + epsilon)


@op("LayerNormalization")
def layer_normalization(node, x, scale, bias):
    """Over the axes from `axis` on; scale and bias broadcast against those axes."""
    axes = tuple(range(node.attrs["axis"], x.ndim))
    return (_normalized(x, axes, node.attrs["epsilon"]) * scale + bias).astype(x.dtype)


@op("RMSNormalization")
def rms_normalization(node, x, scale):
    """Over the axes from `axis` on, by the root mean square (no mean taken out); scale broadcast there."""
    axes = tuple(range(node.attrs["axis"], x.ndim))
    mean_square = np.mean(np.square(x, dtype=np.float64), axis=axes, keepdims=True)
    return (x / np.sqrt(mean_square + node.attrs["epsilon"]) * scale).astype(x.dtype)


@op("GroupNormalization")
def group_normalization(node, x, scale, bias):
    """Each group's channels and pixels normalised together; scale and bias per channel (the importer's)."""
    n, c = x.shape[:2]
    grouped = x.reshape(n, node.attrs["num_groups"], -1)
    y = _normalized(grouped, (2,), node.attrs["epsilon"]).reshape(x.shape)
    shape = (1, c) + (1,) * (x.ndim - 2)
    return (y * scale.reshape(shape) + bias.reshape(shape)).astype(x.dtype)


# ---------------------------------------------------------------- recurrent (array operators: torch shares them)
def _rnn_cell(pre, h, c, r, rb, peephole, act, clip):
    return act[0](clip(pre + h @ r.T + rb)), c


def _gru_cell(pre, h, c, r, rb, peephole, act, clip, linear_before_reset=False):
    hidden = h.shape[-1]
    zr = pre[:, :2 * hidden] + h @ r[:2 * hidden].T + rb[:2 * hidden]
    z, reset = act[0](clip(zr[:, :hidden])), act[0](clip(zr[:, hidden:]))
    if linear_before_reset:
        candidate = pre[:, 2 * hidden:] + reset * (h @ r[2 * hidden:].T + rb[2 * hidden:])
    else:
        candidate = pre[:, 2 * hidden:] + (reset * h) @ r[2 * hidden:].T + rb[2 * hidden:]
    candidate = act[1](clip(candidate))
    return (1 - z) * candidate + z * h, c


def _lstm_cell(pre, h, c, r, rb, peephole, act, clip, input_forget=False):
    hidden = h.shape[-1]
    gates = pre + h @ r.T + rb  # input, output, forget, cell
    i, o, f, g = (gates[:, k * hidden:(k + 1) * hidden] for k in range(4))
    if peephole is not None:  # (input, output, forget)
        i, f = i + peephole[:hidden] * c, f + peephole[2 * hidden:] * c
    i = act[0](clip(i))
    f = 1 - i if input_forget else act[0](clip(f))
    c = f * c + i * act[1](clip(g))
    if peephole is not None:
        o = o + peephole[hidden:2 * hidden] * c
    return act[0](clip(o)) * act[2](c), c


RECURRENT_CELLS = {"RNN": (1, _rnn_cell), "GRU": (3, _gru_cell), "LSTM": (4, _lstm_cell)}  # (gates, cell)


class ArrayBackend(NamedTuple):
    """What the recurrence and DeformConv take from an array library beyond its operators."""

    activations: dict
    zeros: Callable  # (shape, like) -> zeros of like's type
    stack: Callable  # (arrays, axis)
    floor: Callable
    as_index: Callable  # -> int64
    einsum: Callable
    asarray: Callable  # (numpy array, like) -> of like's kind, type and device


NUMPY = ArrayBackend({"Sigmoid": _sigmoid, "Tanh": np.tanh, "Relu": lambda v: np.maximum(v, 0)},
                     lambda shape, like: np.zeros(shape, like.dtype), np.stack, np.floor,
                     lambda v: v.astype(np.int64), np.einsum, lambda a, like: a.astype(like.dtype))


def recurrence(node, backend: ArrayBackend, x, w, r, b=None, lens=None, h0=None, c0=None, peephole=None):
    """Y, Y_h (and LSTM's Y_c) of an RNN, GRU or LSTM over the sequence axis, in each direction (the reverse
    one from the end), with array operators and the backend's few functions, so torch's tensors run it too
    (`lens`: the importer's check left only full-length sequences)."""
    a = node.attrs
    gates, cell = RECURRENT_CELLS[node.op]
    dirs, hidden, (seq, batch) = w.shape[0], r.shape[-1], x.shape[:2]
    h0 = backend.zeros((dirs, batch, hidden), x) if h0 is None else h0
    c0 = backend.zeros((dirs, batch, hidden), x) if c0 is None else c0
    b = backend.zeros((dirs, 2 * gates * hidden), x) if b is None else b
    clip = (lambda v: v.clip(-a["clip"], a["clip"])) if a["clip"] else (lambda v: v)
    per_direction = len(a["activations"]) // dirs
    extra = {"GRU": dict(linear_before_reset=a["linear_before_reset"]), "LSTM": dict(input_forget=a["input_forget"])}
    ys, last_h, last_c = [], [], []
    for d in range(dirs):
        act = [backend.activations[name] for name in a["activations"][d * per_direction:(d + 1) * per_direction]]
        h, c, steps = h0[d], c0[d], [None] * seq
        for t in (range(seq - 1, -1, -1) if a["direction"] == "reverse" or d == 1 else range(seq)):
            pre = x[t] @ w[d].T + b[d, :gates * hidden]
            h, c = cell(pre, h, c, r[d], b[d, gates * hidden:], None if peephole is None else peephole[d], act, clip,
                        **extra.get(node.op, {}))
            steps[t] = h
        ys.append(steps)
        last_h.append(h)
        last_c.append(c)
    y = backend.stack([backend.stack(steps, 0) for steps in ys], 1)  # (seq, dirs, batch, hidden)
    y_h, y_c = backend.stack(last_h, 0), backend.stack(last_c, 0)
    return (y, y_h, y_c) if node.op == "LSTM" else (y, y_h)


@op("RNN", "GRU", "LSTM")
def recurrent(node, *inputs):
    return recurrence(node, NUMPY, *inputs)


def deform_conv(node, backend: ArrayBackend, x, w, offset, bias=None, mask=None):
    """A conv whose every tap samples x bilinearly (zero outside) at its place moved by the offsets (dy, dx per
    tap and offset group, each output pixel its own), scaled by the mask, as torchvision's deform_conv2d."""
    a = node.attrs
    (n, c, h, wd), (m, per_group, kh, kw), (oh, ow) = x.shape, w.shape, offset.shape[2:]
    groups, offset_groups, taps = a["group"], a["offset_group"], kh * kw
    (sy, sx), (dy, dx), (py, px) = a["strides"], a["dilations"], a["pads"][:2]
    moved = offset.reshape(n, offset_groups, taps, 2, oh, ow)
    rows = (np.arange(oh) * sy - py)[None, :, None] + np.repeat(np.arange(kh) * dy, kw)[:, None, None]
    cols = (np.arange(ow) * sx - px)[None, None, :] + np.tile(np.arange(kw) * dx, kh)[:, None, None]
    y_at, x_at = backend.asarray(rows, x) + moved[:, :, :, 0], backend.asarray(cols, x) + moved[:, :, :, 1]
    y0, x0 = backend.floor(y_at), backend.floor(x_at)
    channels_last = backend.einsum("ngchw->nghwc", x.reshape(n, offset_groups, c // offset_groups, h, wd))
    which = (backend.as_index(backend.asarray(np.arange(n).reshape(-1, 1, 1, 1, 1), x)),
             backend.as_index(backend.asarray(np.arange(offset_groups).reshape(1, -1, 1, 1, 1), x)))
    sampled = 0
    for corner_y, corner_x in ((0, 0), (0, 1), (1, 0), (1, 1)):
        yi, xi = y0 + corner_y, x0 + corner_x
        weight = (1 - abs(y_at - yi)) * (1 - abs(x_at - xi)) * ((yi >= 0) & (yi < h) & (xi >= 0) & (xi < wd))
        values = channels_last[which + (backend.as_index(yi.clip(0, h - 1)), backend.as_index(xi.clip(0, wd - 1)))]
        sampled = sampled + values * weight[..., None]  # (n, offset groups, taps, oh, ow, channels)
    if mask is not None:
        sampled = sampled * mask.reshape(n, offset_groups, taps, oh, ow)[..., None]
    columns = backend.einsum("nakhwc->nackhw", sampled).reshape(n, groups, c // groups, taps, oh, ow)
    y = backend.einsum("ngckhw,gmck->ngmhw", columns, w.reshape(groups, m // groups, per_group, taps))
    y = y.reshape(n, m, oh, ow)
    return y if bias is None else y + bias.reshape(1, -1, 1, 1)


@op("DeformConv")
def deform_conv_op(node, *inputs):
    return deform_conv(node, NUMPY, *inputs).astype(inputs[0].dtype)


class NumpyDenseExecutor(DenseExecutor):
    """The interpreter above as a dense executor."""

    name = "numpy"

    def __init__(self, device: str = "cpu"):
        if device != "cpu":
            raise EvconvError(f"the NumPy executor runs on the CPU, not on '{device}'")

    def run(self, graph: Graph, feeds: dict[str, np.ndarray], keep=frozenset()) -> dict[str, np.ndarray]:
        return run(graph, feeds, keep)
