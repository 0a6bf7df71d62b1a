"""MaxPool, AveragePool and their global forms."""
from __future__ import annotations

from ..registry import handler
from .common import spatial_pads


def _window_attrs(node, ctx):
    a = ctx.attrs(node)
    kernel = tuple(a["kernel_shape"])
    nd = len(kernel)
    strides = tuple(a.get("strides", [1] * nd))
    dilations = tuple(a.get("dilations", [1] * nd))
    pads = spatial_pads(node, ctx, a, kernel, strides, dilations, ctx.shape(node.input[0])[2:])
    return a, dict(kernel_shape=kernel, strides=strides, dilations=dilations, pads=pads, ceil_mode=a.get("ceil_mode", 0))


@handler("MaxPool")
def max_pool(node, ctx):
    """With the Indices output (SegNet's and ENet's, for MaxUnpool): each maximum's flat index in x, row-major."""
    a, attrs = _window_attrs(node, ctx)
    if a.get("storage_order", 0):
        ctx.fail(node, "storage_order 1 (column-major Indices); supported: 0")
    outputs = node.output[:2] if len(node.output) > 1 and node.output[1] else node.output[:1]
    return ctx.ir(node, "MaxPool", attrs=attrs, outputs=outputs)


@handler("MaxUnpool", since=9)
def max_unpool(node, ctx):
    """x's values at their Indices in zeros of the output's shape (onnx's inference: from output_shape, else
    from the kernel, strides and pads)."""
    ctx.optional_const(node, 2, "output_shape")
    return ctx.ir(node, "MaxUnpool", node.input[:2], dict(shape=tuple(ctx.shape(node.output[0]))))


@handler("AveragePool")
def average_pool(node, ctx):
    a, attrs = _window_attrs(node, ctx)
    attrs["count_include_pad"] = a.get("count_include_pad", 0)
    return ctx.ir(node, "AveragePool", attrs=attrs)


@handler("GlobalAveragePool", "GlobalMaxPool")
def global_pool(node, ctx):
    return ctx.ir(node, node.op_type)
