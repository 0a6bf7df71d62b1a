"""The IR's ops in torch: the dense GPU path (cuDNN convolutions), the refresh and the dense baseline.

One function per op with the signature of its NumPy specification
(runtime.executors.numpy_ref), tested equal to it op by op. Shape-only
arithmetic (pool pads, resize coordinates, slice indices) is done once on
the host with the specification's own helpers, so both agree by construction.
"""
from __future__ import annotations

import functools
import math

import numpy as np
import torch
import torch.nn.functional as F

from ..ir import Graph
from . import numpy_ref
from .base import DenseExecutor

# ops written with operators only work on tensors as they are: shared with the specification
OPS = {name: numpy_ref.OPS[name] for name in ("Add", "Sub", "Mul", "Sum", "Neg", "Identity", "Sparsify", "Reshape",
                                               *numpy_ref.COMPARE, "Not", "IsNaN", "IsInf")}
# what the incremental rules need beyond the ops
zeros_like, bitwise_or, negative = torch.zeros_like, torch.bitwise_or, torch.negative


op, run_node = numpy_ref.registrar(OPS), numpy_ref.node_runner(OPS, "torch")


def torch_dtype(dtype) -> torch.dtype:
    return torch.from_numpy(np.zeros(0, np.dtype(dtype))).dtype


def _spatial_pad(x, pads, value=0.0):
    """ONNX pads (all begins, then all ends, spatial axes) -> F.pad (last axis first)."""
    n = len(pads) // 2
    order = [p for i in reversed(range(n)) for p in (pads[i], pads[n + i])]
    return F.pad(x, order, value=value) if any(order) else x


_CONV = {1: F.conv1d, 2: F.conv2d, 3: F.conv3d}
_CONV_T = {1: F.conv_transpose1d, 2: F.conv_transpose2d, 3: F.conv_transpose3d}


# ---------------------------------------------------------------- linear
def _symmetric(pads) -> tuple | None:
    """ONNX pads as torch's per-axis padding when every axis pads its two ends alike (then no separate pad
    or crop kernel runs), else None."""
    n = len(pads) // 2
    return tuple(pads[:n]) if list(pads[:n]) == list(pads[n:]) else None


@op("Conv")
def conv(node, x, w, b=None):
    a = node.attrs
    padding = _symmetric(a["pads"])
    if padding is None:
        x, padding = _spatial_pad(x, a["pads"]), 0
    return _CONV[x.ndim - 2](x, w, b, a["strides"], padding, a["dilations"], a["group"])


@op("ConvTranspose")
def conv_transpose(node, x, w, b=None):
    a = node.attrs
    nd = x.ndim - 2
    padding = _symmetric(a["pads"])
    y = _CONV_T[nd](x, w, b, a["strides"], padding or 0, a["output_padding"], a["group"], a["dilations"])
    if padding is not None:
        return y
    pads = a["pads"]
    crop = tuple(slice(pads[i], y.shape[2 + i] - pads[nd + i]) for i in range(nd))
    return y[(slice(None),) * 2 + crop].contiguous()


@op("Gemm")
def gemm(node, a_, b, c=None):
    at = node.attrs
    y = _scaled(at["alpha"], (a_.T if at["transA"] else a_) @ (b.T if at["transB"] else b))
    return y if c is None else y + _scaled(at["beta"], c)


def _scaled(factor: float, x: torch.Tensor) -> torch.Tensor:
    return x if factor == 1.0 else factor * x  # (a GPU step launches no kernel for the usual 1)


@op("MatMul")
def matmul(node, a, b):
    return torch.matmul(a, b)

@op("Einsum")
def einsum(node, *xs):
    return torch.einsum(node.attrs["equation"], *xs)


@op("Div")
def div(node, a, b):
    return a / b if a.is_floating_point() or b.is_floating_point() else torch.div(a, b, rounding_mode="trunc")


@op("Max")
def max_(node, *xs):
    return functools.reduce(torch.maximum, xs)


@op("Min")
def min_(node, *xs):
    return functools.reduce(torch.minimum, xs)


def _window_sums(x, kernel, strides, dilations):
    """Sum over every pooling window: a depthwise conv with a kernel of ones (dilation included)."""
    n, c = x.shape[:2]
    ones = torch.ones((1, 1) + tuple(kernel), dtype=x.dtype, device=x.device)
    flat = x.reshape((n * c, 1) + x.shape[2:])
    sums = _CONV[len(kernel)](flat, ones, None, strides, 0, dilations)
    return sums.reshape((n, c) + sums.shape[2:])


@op("AveragePool")
def average_pool(node, x):
    a = node.attrs
    pads = numpy_ref._pool_pads(x, node)
    sums = _window_sums(_spatial_pad(x, pads), a["kernel_shape"], a["strides"], a["dilations"])
    ones = torch.ones((1, 1) + x.shape[2:], dtype=x.dtype, device=x.device)
    if a["count_include_pad"]:
        counted = _spatial_pad(_spatial_pad(ones, a["pads"], 1.0), [p - q for p, q in zip(pads, a["pads"])])
    else:
        counted = _spatial_pad(ones, pads)
    return sums / _window_sums(counted, a["kernel_shape"], a["strides"], a["dilations"])


@op("GlobalAveragePool")
def global_average_pool(node, x):
    return x.mean(dim=tuple(range(2, x.ndim)), keepdim=True)


@op("BatchNormalization")
def batch_normalization(node, x, scale, shift):
    shape = (1, -1) + (1,) * (x.ndim - 2)
    return x * scale.reshape(shape) + shift.reshape(shape)


@op("ReduceSum")
def reduce_sum(node, x):
    return torch.sum(x, dim=tuple(node.attrs["axes"]), keepdim=bool(node.attrs["keepdims"]))

@op("CumSum")
def cum_sum(node, x):
    a, axis = node.attrs, node.attrs["axis"]
    y = torch.flip(x, (axis,)) if a["reverse"] else x
    y = torch.cumsum(y, dim=axis)
    if a["exclusive"]:
        y = torch.cat([torch.zeros_like(y.narrow(axis, 0, 1)), y.narrow(axis, 0, x.shape[axis] - 1)], dim=axis)
    return torch.flip(y, (axis,)) if a["reverse"] else y


@op("ReduceMean")
def reduce_mean(node, x):
    return torch.mean(x, dim=tuple(node.attrs["axes"]), keepdim=bool(node.attrs["keepdims"]))


REDUCE = {
    "ReduceMax": lambda x, dim, keepdim: torch.amax(x, dim=dim, keepdim=keepdim),
    "ReduceMin": lambda x, dim, keepdim: torch.amin(x, dim=dim, keepdim=keepdim),
    "ReduceProd": lambda x, dim, keepdim: _prod(x, dim, keepdim),
    "ReduceL1": lambda x, dim, keepdim: torch.sum(torch.abs(x), dim=dim, keepdim=keepdim),
    "ReduceL2": lambda x, dim, keepdim: torch.sqrt(torch.sum(torch.square(x), dim=dim, keepdim=keepdim)),
    "ReduceSumSquare": lambda x, dim, keepdim: torch.sum(torch.square(x), dim=dim, keepdim=keepdim),
    "ReduceLogSum": lambda x, dim, keepdim: torch.log(torch.sum(x, dim=dim, keepdim=keepdim)),
    "ReduceLogSumExp": lambda x, dim, keepdim: torch.logsumexp(x, dim=dim, keepdim=keepdim),
}


def _prod(x, dims, keepdim):
    """torch.prod takes one dim at a time."""
    for dim in sorted(dims, reverse=True):
        x = torch.prod(x, dim=dim, keepdim=keepdim)
    return x


def reduce(node, x):
    return REDUCE[node.op](x, dim=tuple(node.attrs["axes"]), keepdim=bool(node.attrs["keepdims"]))


for _name in REDUCE:
    op(_name)(reduce)


@functools.lru_cache(maxsize=1024)
def _on_device(data: bytes, dtype: str, shape: tuple, device: torch.device, to: torch.dtype | None) -> torch.Tensor:
    return torch.from_numpy(np.frombuffer(data, dtype).reshape(shape).copy()).to(device, to)


def _host_array(array: np.ndarray, device, dtype: torch.dtype | None = None) -> torch.Tensor:
    """An index or weight array an op computes on the host, on the device once (in `dtype`: weights in the
    type of the values they weigh, so a half-precision run stays half): a step captured as a CUDA graph
    (after a warm-up that made these) then copies nothing from the host, which a capture forbids."""
    array = np.ascontiguousarray(array)
    return _on_device(array.tobytes(), array.dtype.str, array.shape, torch.device(device), dtype)


def cudnn_flags(tf32: bool, benchmarked: bool = True):
    """A context where cuDNN convolutions may (or may not) round fp32 to TF32 and take the fastest algorithm
    for their shapes (benchmark: a session's shapes never change, so each is timed once, on its first run;
    on an H100 `evconv profile`'s captured event_flow FireNet step on stripes took 0.566 ms with cuDNN's
    heuristics, 0.414 benchmarked), unless cudnn.deterministic asks for reproducible ones or `benchmarked`
    is False: then the deterministic algorithms cuDNN's heuristics pick."""
    b = torch.backends.cudnn
    return b.flags(enabled=b.enabled, benchmark=benchmarked and (b.benchmark or not b.deterministic),
                   deterministic=b.deterministic or not benchmarked, allow_tf32=tf32)


def _take(x, axis: int, indices: np.ndarray):
    return torch.index_select(x, axis, _host_array(indices.astype(np.int64), x.device))


def _gather(x, sources: dict[int, np.ndarray]):
    """x at the given source indices of each axis: one gather where the axes are adjacent (a Resize of H and
    W: one kernel, not one per axis)."""
    axes = sorted(sources)
    if not axes or axes != list(range(axes[0], axes[-1] + 1)):
        for axis in axes:
            x = _take(x, axis, sources[axis])
        return x
    index: list = [slice(None)] * x.ndim
    for k, axis in enumerate(axes):  # an open grid: each axis's indices along its own dim
        shape = [1] * len(axes)
        shape[k] = -1
        index[axis] = _host_array(sources[axis].astype(np.int64).reshape(shape), x.device)
    return x[tuple(index)]


@op("Pad")
def pad(node, x):
    a = node.attrs
    n = x.ndim
    widths = list(zip(a["pads"][:n], a["pads"][n:]))
    x = x[tuple(slice(-min(b, 0), x.shape[i] + min(e, 0)) for i, (b, e) in enumerate(widths))]
    widths = [(max(b, 0), max(e, 0)) for b, e in widths]
    if a["mode"] == "constant":
        return F.pad(x, [p for b, e in reversed(widths) for p in (b, e)], value=float(a["value"]))
    sources = {}  # reflect, edge, wrap: the source index of every position, gathered at once
    for axis, (b, e) in enumerate(widths):
        if b or e:
            size = x.shape[axis]
            index = np.arange(-b, size + e)
            if a["mode"] == "edge":
                index = np.clip(index, 0, size - 1)
            elif a["mode"] == "wrap":
                index = index % size
            else:
                period = 2 * (size - 1)
                index = np.abs(index) % period
                index = np.where(index >= size, period - index, index)
            sources[axis] = index
    return _gather(x, sources)


@op("Resize")
def resize(node, x):
    a = node.attrs
    if a["mode"] == "nearest":
        return _gather(x, numpy_ref.nearest_sources(a, x.shape))
    y = x
    for axis, in_len, out_len, scale in numpy_ref.resized_axes(a, x.shape):
        taps, weights = numpy_ref.interpolation_taps(a, in_len, out_len, scale)
        along = (-1,) + (1,) * (x.ndim - axis - 1)
        weight_type = x.dtype if x.is_floating_point() else None  # (a half run stays half)
        y = sum(_take(y, axis, t) * _host_array(w, x.device, weight_type).reshape(along) for t, w in zip(taps, weights))
    return y


@op("GridSample")
def grid_sample(node, x, grid):
    a = node.attrs
    return F.grid_sample(x, grid.to(x.dtype), mode={"linear": "bilinear", "cubic": "bicubic"}.get(a["mode"], a["mode"]),
                         padding_mode=a["padding_mode"], align_corners=bool(a["align_corners"]))


# ---------------------------------------------------------------- layout
@op("Transpose")
def transpose(node, x):
    return x.permute(node.attrs["perm"]).contiguous()


@op("Concat")
def concat(node, *xs):
    return torch.cat(xs, dim=node.attrs["axis"])


@op("Split")
def split(node, x):
    return tuple(t.contiguous() for t in torch.split(x, list(node.attrs["split"]), dim=node.attrs["axis"]))


@op("Slice")
def slice_(node, x):
    for axis, s in enumerate(node.attrs["slices"]):
        index = np.arange(*slice(*s).indices(x.shape[axis]))
        if len(index) != x.shape[axis] or (len(index) and index[0] != 0) or np.any(np.diff(index) != 1):
            x = _take(x, axis, index)
    return x


@op("Expand")
def expand(node, x):
    shape = np.broadcast_shapes(tuple(x.shape), tuple(node.attrs["shape"]))
    return x.expand(shape).contiguous()


@op("Tile")
def tile(node, x):
    return x.repeat(tuple(node.attrs["repeats"]))


@op("Gather")
def gather(node, data, indices):
    axis = node.attrs["axis"] % data.ndim
    indices = torch.where(indices < 0, indices + data.shape[axis], indices).to(torch.int64)
    out = torch.index_select(data, axis, indices.reshape(-1))
    return out.reshape(data.shape[:axis] + indices.shape + data.shape[axis + 1:])


@op("DepthToSpace")
def depth_to_space(node, x):
    b, (n, c, h, w) = node.attrs["blocksize"], x.shape
    if node.attrs["mode"] == "DCR":
        y = x.reshape(n, b, b, c // (b * b), h, w).permute(0, 3, 4, 1, 5, 2)
    else:
        y = x.reshape(n, c // (b * b), b, b, h, w).permute(0, 1, 4, 2, 5, 3)
    return y.reshape(n, c // (b * b), h * b, w * b)

@op("Trilu")
def trilu(node, x):
    return (torch.triu if node.attrs["upper"] else torch.tril)(x, node.attrs["k"])


@op("GatherND")
def gather_nd(node, data, indices):
    b, k = node.attrs["batch_dims"], indices.shape[-1]
    tuples = indices.reshape(math.prod(data.shape[:b]), -1, k).long()
    rows = data.reshape((-1,) + tuple(data.shape[b:]))
    picked = rows[(torch.arange(len(rows), device=data.device)[:, None],) + tuple(tuples[..., j] for j in range(k))]
    return picked.reshape(tuple(indices.shape[:-1]) + tuple(data.shape[b + k:]))


@op("GatherElements")
def gather_elements(node, data, indices):
    axis = node.attrs["axis"]
    return torch.gather(data, axis, torch.where(indices < 0, indices + data.shape[axis], indices).to(torch.int64))


SCATTER_REDUCE = {"add": "sum", "mul": "prod", "max": "amax", "min": "amin"}  # (torch's names; index_reduce lacks sum)


@op("ScatterND")
def scatter_nd(node, data, indices, updates):
    """The slices' rows of data, flattened over the k indexed axes, replaced or reduced along that one axis."""
    k, reduction = indices.shape[-1], node.attrs["reduction"]
    rows = data.reshape((-1,) + tuple(data.shape[k:]))
    flat = torch.zeros(indices.shape[:-1], dtype=torch.int64, device=data.device)
    for axis in range(k):  # (row-major positions of the indexed axes; negative indices from the end)
        index = indices[..., axis].to(torch.int64)
        flat = flat * data.shape[axis] + torch.where(index < 0, index + data.shape[axis], index)
    slices = updates.reshape((-1,) + tuple(data.shape[k:]))
    if reduction in ("none", "add"):
        return rows.index_put((flat.reshape(-1),), slices, accumulate=reduction == "add").reshape(data.shape)
    return rows.index_reduce(0, flat.reshape(-1), slices, SCATTER_REDUCE[reduction]).reshape(data.shape)


@op("ScatterElements")
def scatter_elements(node, data, indices, updates):
    axis, reduction = node.attrs["axis"], node.attrs["reduction"]
    index = indices.to(torch.int64)
    index = torch.where(index < 0, index + data.shape[axis], index)
    if reduction == "none":
        return data.scatter(axis, index, updates)
    return data.scatter_reduce(axis, index, updates, SCATTER_REDUCE[reduction])


@op("SpaceToDepth")
def space_to_depth(node, x):
    b, (n, c, h, w) = node.attrs["blocksize"], x.shape
    order = numpy_ref.SPACE_TO_DEPTH_ORDER[node.attrs["mode"]]
    return x.reshape(n, c, h // b, b, w // b, b).permute(order).reshape(n, c * b * b, h // b, w // b)


# ---------------------------------------------------------------- unary
UNARY = {
    "Relu": lambda x, a: torch.relu(x),
    "LeakyRelu": lambda x, a: torch.where(x >= 0, x, x * a["alpha"]),
    "Sigmoid": lambda x, a: torch.sigmoid(x),
    "Tanh": lambda x, a: torch.tanh(x),
    "Clip": lambda x, a: torch.clamp(x, float(a["min"]), float(a["max"])),
    "Elu": lambda x, a: torch.where(x > 0, x, a["alpha"] * torch.expm1(torch.clamp(x, max=0))),
    "Selu": lambda x, a: a["gamma"] * torch.where(x > 0, x, a["alpha"] * torch.expm1(torch.clamp(x, max=0))),
    "HardSigmoid": lambda x, a: torch.clamp(a["alpha"] * x + a["beta"], 0, 1),
    "HardSwish": lambda x, a: x * torch.clamp(x / 6 + 0.5, 0, 1),
    "Softplus": lambda x, a: torch.logaddexp(x, torch.zeros((), dtype=x.dtype, device=x.device)),
    "Softsign": lambda x, a: x / (1 + torch.abs(x)),
    "Exp": lambda x, a: torch.exp(x),
    "Abs": lambda x, a: torch.abs(x),
    "Sqrt": lambda x, a: torch.sqrt(x),
    "Cast": lambda x, a: x.to(torch_dtype(a["to"])),
    "Erf": lambda x, a: torch.erf(x),
    "Gelu": lambda x, a: F.gelu(x, approximate=a["approximate"]),
    "Mish": lambda x, a: F.mish(x),
    "Log": lambda x, a: torch.log(x),
    "Reciprocal": lambda x, a: torch.reciprocal(x),
    "Floor": lambda x, a: torch.floor(x),
    "Ceil": lambda x, a: torch.ceil(x),
    "Round": lambda x, a: torch.round(x),  # (half to even, as onnx's)
    "Sign": lambda x, a: torch.sign(x),
    "Sin": lambda x, a: torch.sin(x),
    "Cos": lambda x, a: torch.cos(x),
    "Celu": lambda x, a: F.celu(x, a["alpha"]),
    "ThresholdedRelu": lambda x, a: torch.where(x > a["alpha"], x, torch.zeros((), dtype=x.dtype, device=x.device)),
    "Tan": lambda x, a: torch.tan(x),
    "Asin": lambda x, a: torch.asin(x),
    "Acos": lambda x, a: torch.acos(x),
    "Atan": lambda x, a: torch.atan(x),
    "Sinh": lambda x, a: torch.sinh(x),
    "Cosh": lambda x, a: torch.cosh(x),
    "Asinh": lambda x, a: torch.asinh(x),
    "Acosh": lambda x, a: torch.acosh(x),
    "Atanh": lambda x, a: torch.atanh(x),
    "Shrink": lambda x, a: torch.where(x < -a["lambd"], x + a["bias"], torch.where(x > a["lambd"], x - a["bias"], 0 * x)),
    "Swish": lambda x, a: x * torch.sigmoid(a["alpha"] * x),
}


def unary(node, x):
    return UNARY[node.op](x, node.attrs)


for _name in UNARY:
    op(_name)(unary)


@op("QuantizeLinear")
def quantize_linear(node, x, scale, zero_point):
    limits = torch.iinfo(zero_point.dtype)
    return torch.clamp(torch.round(x / scale) + zero_point, limits.min, limits.max).to(zero_point.dtype)


@op("DequantizeLinear")
def dequantize_linear(node, x, scale, zero_point):
    return (x.to(torch.int64) - zero_point).to(torch.float32) * scale


@op("PRelu")
def prelu(node, x, slope):
    return torch.where(x >= 0, x, x * slope)


@op("Pow")
def pow_(node, x, exponent):
    return torch.pow(x, exponent).to(x.dtype)


@op("Elementwise")
def elementwise(node, *inputs):
    return numpy_ref.run_region(node, inputs, run_node)


# ---------------------------------------------------------------- pooling
_MAX_POOL = {1: F.max_pool1d, 2: F.max_pool2d, 3: F.max_pool3d}


@op("MaxPool")
def max_pool(node, x):
    a = node.attrs
    pads = numpy_ref._pool_pads(x, node)
    padded = _spatial_pad(x, pads, -math.inf)
    if len(node.outputs) == 1:
        return _MAX_POOL[x.ndim - 2](padded, a["kernel_shape"], a["strides"], 0, a["dilations"])
    y, plane_index = _MAX_POOL[x.ndim - 2](padded, a["kernel_shape"], a["strides"], 0, a["dilations"], return_indices=True)
    # torch indexes each padded plane: look the flat indices in x up there
    where = _spatial_pad(torch.arange(x.numel(), device=x.device).reshape(x.shape), pads, -1).flatten(2)
    return y, where.gather(2, plane_index.flatten(2)).reshape(plane_index.shape)


@op("MaxUnpool")
def max_unpool(node, x, indices):
    y = x.new_zeros(math.prod(node.attrs["shape"]))
    y[indices.reshape(-1)] = x.reshape(-1)
    return y.reshape(node.attrs["shape"])


@op("GlobalMaxPool")
def global_max_pool(node, x):
    return torch.amax(x, dim=tuple(range(2, x.ndim)), keepdim=True)


# ---------------------------------------------------------------- dense
@op("Attention")
def attention(node, q, k, v, mask=None):
    a, three_d, batch = node.attrs, q.ndim == 3, q.shape[0]
    q, k, v = numpy_ref.attention_heads(a, q, k, v, lambda x, n: x.repeat_interleave(n, 1))
    scores = (q @ k.transpose(-1, -2)) * (a["scale"] or 1 / math.sqrt(q.shape[-1]))
    if a["softcap"]:
        scores = a["softcap"] * torch.tanh(scores / a["softcap"])
    allowed = torch.as_tensor(numpy_ref.attention_allowed(a, q.shape[-2], k.shape[-2]), device=q.device)
    if mask is not None:
        allowed = allowed & mask if mask.dtype == torch.bool else allowed
        scores = scores if mask.dtype == torch.bool else scores + mask
    probs = torch.softmax(scores.masked_fill(~allowed, -math.inf), dim=-1)
    y = torch.where(allowed.any(dim=-1, keepdim=True), probs, 0.0) @ v  # (a query with no key: zeros, not NaN)
    return y.transpose(1, 2).reshape(batch, y.shape[2], -1) if three_d else y


@op("Softmax")
def softmax(node, x):
    axes = tuple(node.attrs["axes"])
    e = torch.exp(x - torch.amax(x, dim=axes, keepdim=True))
    return e / e.sum(dim=axes, keepdim=True)


@op("LogSoftmax")
def log_softmax(node, x):
    axes = tuple(node.attrs["axes"])
    shifted = x - torch.amax(x, dim=axes, keepdim=True)
    return shifted - torch.log(torch.exp(shifted).sum(dim=axes, keepdim=True))

@op("Hardmax")
def hardmax(node, x):
    axes, keep = node.attrs["axes"], x.ndim - len(node.attrs["axes"])
    moved = torch.movedim(x, axes, tuple(range(keep, x.ndim)))
    flat = moved.reshape(moved.shape[:keep] + (-1,))
    hot = F.one_hot(flat.argmax(dim=-1), flat.shape[-1]).to(x.dtype)
    return torch.movedim(hot.reshape(moved.shape), tuple(range(keep, x.ndim)), axes)


@op("LpNormalization")
def lp_normalization(node, x):
    return x / torch.linalg.vector_norm(x, ord=node.attrs["p"], dim=node.attrs["axis"], keepdim=True)


@op("MeanVarianceNormalization")
def mean_variance_normalization(node, x):
    axes = node.attrs["axes"]
    centred = x - x.mean(dim=axes, keepdim=True)
    return centred / (torch.sqrt(torch.mean(centred * centred, dim=axes, keepdim=True)) + 1e-9)


@op("LRN")
def lrn(node, x):
    a = node.attrs
    size, c = a["size"], x.shape[1]
    sq = F.pad(torch.square(x).movedim(1, -1), ((size - 1) // 2, size // 2)).movedim(-1, 1)
    window_sum = sum(sq[:, i:i + c] for i in range(size))
    return x / (a["bias"] + a["alpha"] / size * window_sum) ** a["beta"]


@op("InstanceNormalization")
def instance_normalization(node, x, scale, bias):
    axes = tuple(range(2, x.ndim))
    mean = x.mean(dim=axes, keepdim=True)
    var = x.var(dim=axes, keepdim=True, unbiased=False)
    shape = (1, -1) + (1,) * (x.ndim - 2)
    return (x - mean) / torch.sqrt(var + node.attrs["epsilon"]) * scale.reshape(shape) + bias.reshape(shape)


TORCH = numpy_ref.ArrayBackend({"Sigmoid": torch.sigmoid, "Tanh": torch.tanh, "Relu": torch.relu},
                               lambda shape, like: like.new_zeros(shape), torch.stack, torch.floor, lambda v: v.long(),
                               torch.einsum, lambda a, like: torch.as_tensor(a, dtype=like.dtype, device=like.device))


@op("RNN", "GRU", "LSTM")
def recurrent(node, *inputs):
    return numpy_ref.recurrence(node, TORCH, *inputs)


@op("DeformConv")
def deform_conv(node, *inputs):
    return numpy_ref.deform_conv(node, TORCH, *inputs)

# ---------------------------------------------------------------- logic and indices (comparisons: shared)
@op("Where")
def where(node, condition, x, y):
    return torch.where(condition, x, y)


@op("Mod")
def mod(node, a, b):
    return (torch.fmod if node.attrs["fmod"] else torch.remainder)(a, b)


@op("ArgMax", "ArgMin")
def arg_reduce(node, x):
    a, pick = node.attrs, torch.argmax if node.op == "ArgMax" else torch.argmin
    if a["last"]:
        index = x.shape[a["axis"]] - 1 - pick(torch.flip(x, dims=(a["axis"],)), dim=a["axis"], keepdim=bool(a["keepdims"]))
    else:
        index = pick(x, dim=a["axis"], keepdim=bool(a["keepdims"]))
    return index

@op("TopK")
def top_k(node, x):
    a = node.attrs
    values, index = torch.sort(x, dim=a["axis"], descending=bool(a["largest"]), stable=True)
    return values.narrow(a["axis"], 0, a["k"]), index.narrow(a["axis"], 0, a["k"])


@op("LayerNormalization")
def layer_normalization(node, x, scale, bias):
    axes = tuple(range(node.attrs["axis"], x.ndim))
    mean = x.mean(dim=axes, keepdim=True)
    var = x.var(dim=axes, keepdim=True, unbiased=False)
    return (x - mean) / torch.sqrt(var + node.attrs["epsilon"]) * scale + bias


@op("RMSNormalization")
def rms_normalization(node, x, scale):
    axes = tuple(range(node.attrs["axis"], x.ndim))
    return x * torch.rsqrt(x.square().mean(dim=axes, keepdim=True) + node.attrs["epsilon"]) * scale


@op("GroupNormalization")
def group_normalization(node, x, scale, bias):
    return F.group_norm(x, node.attrs["num_groups"], scale, bias, node.attrs["epsilon"])


# ---------------------------------------------------------------- executor
def to_device(array: np.ndarray, device) -> torch.Tensor:
    return torch.from_numpy(np.require(array, requirements=["C", "W"])).to(device)


class TorchDenseExecutor(DenseExecutor):
    """The graph on torch tensors (cuDNN on a GPU); constants move to the device once per graph (`half`: their
    floating ones in float16, for a half-precision run of half feeds: the fp16 dense baseline; `channels_last`:
    their 4-D ones channels last, so that cuDNN runs its NHWC convs and torch's ops keep that layout)."""

    name = "torch"

    def __init__(self, device: str = "cuda" if torch.cuda.is_available() else "cpu", half: bool = False,
                 channels_last: bool = False):
        self.device, self.half, self.channels_last = torch.device(device), half, channels_last
        self._constants: dict[int, dict[str, torch.Tensor]] = {}
        self._captured: dict[tuple, tuple] = {}  # (graph id, kept values) -> (CUDA graph, its feeds, its results)
        self._side = None  # the CUDA stream of background replays

    def constants(self, graph: Graph) -> dict[str, torch.Tensor]:
        if id(graph) not in self._constants:
            on_device = {k: to_device(v, self.device) for k, v in graph.constants.items()}
            self._constants[id(graph)] = {k: self._laid_out(v) for k, v in on_device.items()}
        return self._constants[id(graph)]

    def _laid_out(self, value: torch.Tensor) -> torch.Tensor:
        if self.half and value.is_floating_point():
            value = value.half()
        if self.channels_last and value.dim() == 4:
            value = value.contiguous(memory_format=torch.channels_last)
        return value

    def run_tensors(self, graph: Graph, feeds: dict[str, torch.Tensor], keep=frozenset()) -> dict[str, torch.Tensor]:
        """Device tensors in, device tensors out (temporaries dropped after their last use)."""
        env = dict(self.constants(graph))
        env.update(feeds)
        wanted = set(graph.outputs) | set(keep)
        last = graph.last_use()
        with torch.no_grad(), cudnn_flags(False):  # fp32 convolutions in fp32: a refresh is the truth
            for i, node in enumerate(graph.nodes):
                for name, value in zip(node.outputs, run_node(node, [env[n] if n else None for n in node.inputs])):
                    env[name] = value
                for name in set(node.inputs):
                    if name and last.get(name) == i and name not in wanted and name not in graph.constants:
                        env.pop(name, None)
        return {name: env[name] for name in wanted}

    def run_captured(self, graph: Graph, feeds: dict[str, torch.Tensor], keep=frozenset(),
                     background: bool = False) -> dict[str, torch.Tensor]:
        """run_tensors, on CUDA as one CUDA graph captured on the first call and replayed after (a refresh
        then costs the host one launch, not one per op). The results are the graph's own buffers: the next
        call overwrites them. `background`: the replay runs on a second CUDA stream, beside the work queued
        next on the current one (the feeds are copied first, in the current stream's order); join() makes
        the current stream wait for it before the results are read. Elsewhere, run_tensors."""
        if self.device.type != "cuda":
            return self.run_tensors(graph, feeds, keep)
        key = (id(graph), frozenset(keep))
        if key not in self._captured:
            self._captured[key] = self._capture(graph, feeds, keep)
        if self._captured[key] is None:  # the graph does what a capture cannot (a host sync): eager
            return self.run_tensors(graph, feeds, keep)
        captured, static, outputs = self._captured[key]
        self.join()  # (a background replay still running uses the same buffers)
        for name, value in feeds.items():
            static[name].copy_(value)
        if not background:
            captured.replay()
            return outputs
        if self._side is None:
            self._side = torch.cuda.Stream(self.device)
        self._side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(self._side):
            captured.replay()
        return outputs

    def join(self) -> None:
        """The current stream waits for a background replay (run_captured), if any ran."""
        if self._side is not None:
            torch.cuda.current_stream().wait_stream(self._side)

    def _capture(self, graph: Graph, feeds: dict[str, torch.Tensor], keep) -> tuple | None:
        static = {name: value.clone() for name, value in feeds.items()}
        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):
            self.run_tensors(graph, static, keep)  # warm-up: cuDNN's algorithms, the ops' host-made indices
        torch.cuda.current_stream().wait_stream(side)
        captured = torch.cuda.CUDAGraph()
        try:
            with torch.cuda.graph(captured):
                outputs = self.run_tensors(graph, static, keep)
        except RuntimeError:  # torch's CUDA errors derive from it
            return None
        return captured, static, outputs

    def run(self, graph: Graph, feeds: dict[str, np.ndarray], keep=frozenset()) -> dict[str, np.ndarray]:
        out = self.run_tensors(graph, {k: to_device(v, self.device) for k, v in feeds.items()}, keep)
        return {name: value.cpu().numpy() for name, value in out.items()}
