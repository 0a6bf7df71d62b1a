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
    if len(node.output) > 1 and node.output[1]:
        ctx.fail(node, "the Indices output of MaxPool is not supported")
    _, attrs = _window_attrs(node, ctx)
    return ctx.ir(node, "MaxPool", attrs=attrs, outputs=node.output[:1])


@handler("AveragePool")
def average_pool(node, ctx):
    a, attrs = _window_attrs(node, ctx)
    attrs["count_include_pad"] = a.get("count_include_pad", 0)
    return ctx.ir(node, "AveragePool", attrs=attrs)


@handler("GlobalAveragePool", "GlobalMaxPool")
def global_pool(node, ctx):
    return ctx.ir(node, node.op_type)
