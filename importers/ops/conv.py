"""Conv, ConvTranspose, DeformConv, Gemm, MatMul, Einsum.

Conv weights must be constant; Gemm and MatMul may multiply two variables
(the incremental engine treats that as a product of variables).
"""
from __future__ import annotations

from ..registry import handler
from .common import spatial_pads


def _geometry(node, ctx):
    """Attributes, kernel, strides and dilations of a Conv or ConvTranspose (constant weights required)."""
    a = ctx.attrs(node)
    w = ctx.need_const(node, 1, "weights")
    kernel = tuple(a.get("kernel_shape", w.shape[2:]))
    nd = len(kernel)
    return a, kernel, tuple(a.get("strides", [1] * nd)), tuple(a.get("dilations", [1] * nd))


@handler("Conv")
def conv(node, ctx):
    a, kernel, strides, dilations = _geometry(node, ctx)
    pads = spatial_pads(node, ctx, a, kernel, strides, dilations, ctx.shape(node.input[0])[2:])
    return ctx.ir(node, "Conv", attrs=dict(strides=strides, pads=pads, dilations=dilations, group=a.get("group", 1)))


@handler("ConvTranspose")
def conv_transpose(node, ctx):
    a, kernel, strides, dilations = _geometry(node, ctx)
    nd = len(kernel)
    out_pad = tuple(a.get("output_padding", [0] * nd))
    in_sizes = ctx.shape(node.input[0])[2:]
    auto = a.get("auto_pad", "NOTSET")
    if "output_shape" in a or auto in ("SAME_UPPER", "SAME_LOWER"):
        # the spec derives pads from the requested output size; inference already computed that size
        out_sizes = ctx.shape(node.output[0])[2:]
        begins, ends = [], []
        for i in range(nd):
            total = strides[i] * (in_sizes[i] - 1) + out_pad[i] + dilations[i] * (kernel[i] - 1) + 1 - out_sizes[i]
            small, large = total // 2, total - total // 2
            begins.append(small if auto == "SAME_UPPER" else large)
            ends.append(large if auto == "SAME_UPPER" else small)
        pads = tuple(begins + ends)
    elif auto == "VALID":
        pads = (0,) * 2 * nd
    else:
        pads = tuple(a.get("pads", [0] * 2 * nd))
    attrs = dict(strides=strides, pads=pads, dilations=dilations, group=a.get("group", 1), output_padding=out_pad)
    return ctx.ir(node, "ConvTranspose", attrs=attrs)


@handler("Gemm")
def gemm(node, ctx):
    a = ctx.attrs(node)
    attrs = dict(
        alpha=a.get("alpha", 1.0), beta=a.get("beta", 1.0), transA=a.get("transA", 0), transB=a.get("transB", 0)
    )
    return ctx.ir(node, "Gemm", attrs=attrs)


@handler("MatMul")
def matmul(node, ctx):
    return ctx.ir(node, "MatMul")


@handler("DeformConv", since=19)
def deform_conv(node, ctx):
    """2-D: each tap's offsets (and mask) per output pixel from the inputs; it runs densely."""
    a, w = ctx.attrs(node), ctx.shape(node.input[1])
    if len(w) != 4:
        ctx.fail(node, f"weights of shape {w}; supported: 2-D convolutions (M, C/group, kH, kW)")
    attrs = dict(strides=tuple(a.get("strides", [1, 1])), dilations=tuple(a.get("dilations", [1, 1])),
                 pads=tuple(a.get("pads", [0, 0, 0, 0])), group=a.get("group", 1), offset_group=a.get("offset_group", 1))
    return ctx.ir(node, "DeformConv", attrs=attrs)


@handler("Einsum", since=12)
def einsum(node, ctx):
    """numpy's and torch's equation syntax (ellipsis, implicit output); of two variables a product."""
    return ctx.ir(node, "Einsum", attrs=dict(equation=ctx.attrs(node)["equation"].replace(" ", "")))
