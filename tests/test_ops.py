"""One-node models per op family against onnxruntime: random inputs, awkward shapes, every attribute variant."""
from __future__ import annotations

import numpy as np
import onnx
import pytest
import torch
from onnx import helper, numpy_helper

import evconv as ev
from evconv.importers.registry import MAX_OPSET
from evconv.incremental import IncrementalSession
from evconv.validation import random_walk, validate

from .helpers import assert_matches_ort, one_node_model, with_output_shapes

R = np.random.default_rng(7)


def w(*shape, scale=0.3):
    return (R.standard_normal(shape) * scale).astype(np.float32)


def i64(*values):
    return np.array(values, np.int64)


X = (2, 3, 9, 11)  # odd spatial sizes, 3 channels
BLIND_ROW_MASK = (R.random((1, 1, 5, 6)) > 0.3) & (np.arange(5) != 2)[:, None]  # (query 2 attends no key)
CASES = {
    # Conv: pads, strides, dilations, groups, depthwise, auto_pad, 1x1 spatial, channels 31/33, no bias
    "conv_3x3": ("Conv", [X, w(31, 3, 3, 3), w(31)], dict(pads=[1, 1, 1, 1])),
    "conv_asym_pads_stride": ("Conv", [X, w(33, 3, 3, 2)], dict(pads=[0, 1, 2, 0], strides=[2, 3])),
    "conv_dilated": ("Conv", [X, w(5, 3, 3, 3), w(5)], dict(dilations=[2, 2], pads=[2, 2, 2, 2])),
    "conv_groups": ("Conv", [(1, 6, 8, 7), w(9, 2, 3, 3), w(9)], dict(group=3)),
    "conv_depthwise": ("Conv", [(1, 33, 7, 5), w(33, 1, 3, 3), w(33)], dict(group=33, pads=[1, 1, 1, 1])),
    "conv_same_upper": ("Conv", [X, w(4, 3, 4, 4)], dict(auto_pad="SAME_UPPER", strides=[2, 2])),
    "conv_same_lower": ("Conv", [X, w(4, 3, 4, 4)], dict(auto_pad="SAME_LOWER")),
    "conv_valid": ("Conv", [X, w(4, 3, 3, 3)], dict(auto_pad="VALID")),
    "conv_1x1_spatial": ("Conv", [(1, 31, 1, 1), w(33, 31, 1, 1), w(33)], {}),
    "conv_1d": ("Conv", [(1, 3, 17), w(4, 3, 5), w(4)], dict(pads=[2, 2])),
    "convT_stride": ("ConvTranspose", [(1, 3, 5, 7), w(3, 4, 3, 3), w(4)], dict(strides=[2, 2])),
    "convT_pads_outpad": ("ConvTranspose", [(1, 3, 5, 7), w(3, 4, 3, 3)],
                          dict(strides=[2, 2], pads=[1, 1, 1, 1], output_padding=[1, 1])),
    "convT_groups_dilated": ("ConvTranspose", [(1, 4, 5, 6), w(4, 3, 3, 3)], dict(group=2, dilations=[2, 1])),
    "convT_output_shape": ("ConvTranspose", [(1, 3, 5, 5), w(3, 2, 3, 3)], dict(strides=[2, 2], output_shape=[10, 10])),
    "gemm": ("Gemm", [(3, 31), w(33, 31), w(33)], dict(transB=1, alpha=0.5, beta=2.0)),
    "gemm_transA_no_bias": ("Gemm", [(31, 3), w(31, 5)], dict(transA=1)),
    "gemm_two_variables": ("Gemm", [(3, 4), (4, 5)], {}),
    "matmul_const_right": ("MatMul", [(2, 3, 7), w(7, 5)], {}),
    "matmul_const_left": ("MatMul", [w(5, 3), (2, 3, 7)], {}),
    "deform_conv": ("DeformConv", [(1, 4, 7, 9), w(6, 4, 3, 3), (1, 18, 7, 9)], dict(pads=[1, 1, 1, 1]), 19),
    "deform_conv_groups_mask_bias_strided": ("DeformConv", [(2, 4, 7, 9), w(6, 2, 3, 2), (2, 24, 3, 4), w(6),
                                                            (2, 12, 3, 4)],
                                             dict(group=2, offset_group=2, strides=[2, 2], dilations=[1, 2],
                                                  pads=[1, 0, 0, 1]), 19),
    "attention": ("Attention", [(2, 3, 5, 4), (2, 3, 6, 4), (2, 3, 6, 7)], {}, 23),
    "attention_3d_grouped_causal": ("Attention", [(2, 5, 12), (2, 5, 6), (2, 5, 8)],
                                    dict(q_num_heads=4, kv_num_heads=2, is_causal=1), 23),
    "attention_additive_mask_scale_softcap": ("Attention", [(2, 3, 5, 4), (2, 3, 6, 4), (2, 3, 6, 4), (5, 6)],
                                              dict(scale=0.3, softcap=2.0), 23),
    "attention_boolean_mask_a_row_blind": ("Attention", [(1, 2, 5, 4), (1, 2, 6, 4), (1, 2, 6, 4), BLIND_ROW_MASK], {},
                                           23),
    "attention_windows_opset25": ("Attention", [(1, 2, 6, 4), (1, 2, 6, 4), (1, 2, 6, 4)],
                                  dict(left_window_size=1, right_window_size=2), 25),
    # arithmetic with broadcasting and constants
    "add_broadcast": ("Add", [X, (1, 3, 1, 1)], {}),
    "sub_const": ("Sub", [w(1, 3, 1, 1), X], {}),
    "mul": ("Mul", [X, X], {}),
    "div_const": ("Div", [X, np.float32(1.5) + np.abs(w(11))], {}),
    "sum3": ("Sum", [X, X, (1, 1, 1, 11)], {}),
    "mean3": ("Mean", [X, X, (1, 1, 1, 11)], {}),
    "mean1": ("Mean", [X], {}),
    "max": ("Max", [X, X], {}),
    "min": ("Min", [X, (11,)], {}),
    "neg": ("Neg", [X], {}),
    # unary activations
    "relu": ("Relu", [X], {}),
    "leaky_relu": ("LeakyRelu", [X], dict(alpha=0.2)),
    "leaky_relu_default": ("LeakyRelu", [X], {}),
    "prelu_channel": ("PRelu", [X, w(3, 1, 1)], {}),
    "prelu_scalar": ("PRelu", [X, np.array([0.25], np.float32)], {}),
    "sigmoid": ("Sigmoid", [X], {}),
    "tanh": ("Tanh", [X], {}),
    "clip_inputs": ("Clip", [X, np.float32(-0.5), np.float32(0.7)], {}),
    "clip_min_only": ("Clip", [X, np.float32(-0.1)], {}),
    "clip_attrs_opset9": ("Clip", [X], dict(min=-0.3, max=0.4), 9),
    "clip_by_variables": ("Clip", [X, (), ()], {}),  # (scalar bounds from the stream: Max, Min)
    "clip_max_by_a_variable": ("Clip", [X, None, ()], {}),
    "elu": ("Elu", [X], dict(alpha=0.7)),
    "relu6": ("Clip", [X, np.float32(0), np.float32(6)], {}),
    "selu": ("Selu", [X], {}),
    "hard_sigmoid": ("HardSigmoid", [X], dict(alpha=0.3, beta=0.4)),
    "hard_swish": ("HardSwish", [X], {}, 14),
    "softplus": ("Softplus", [X], {}),
    "softsign": ("Softsign", [X], {}),
    "exp": ("Exp", [X], {}),
    "abs": ("Abs", [X], {}),
    "pow_const": ("Pow", [X, np.float32(2.0)], {}),
    "erf": ("Erf", [X], {}),
    "gelu": ("Gelu", [X], {}, 20),
    "gelu_tanh": ("Gelu", [X], dict(approximate="tanh"), 20),
    "mish": ("Mish", [X], {}, 18),
    "celu": ("Celu", [X], dict(alpha=0.8), 12),
    "thresholded_relu": ("ThresholdedRelu", [X], dict(alpha=0.3), 10),
    "floor": ("Floor", [X], {}),
    "ceil": ("Ceil", [X], {}),
    "round": ("Round", [X], {}),
    "sign": ("Sign", [X], {}),
    "sin": ("Sin", [X], {}),
    "cos": ("Cos", [X], {}),
    "tan": ("Tan", [X], {}),
    "atan": ("Atan", [X], {}),
    "sinh": ("Sinh", [X], {}),
    "cosh": ("Cosh", [X], {}),
    "asinh": ("Asinh", [X], {}),
    "shrink": ("Shrink", [X], dict(lambd=0.3, bias=0.1)),
    "shrink_defaults": ("Shrink", [X], {}),
    "swish": ("Swish", [X], dict(alpha=0.7), 24),
    "swish_default": ("Swish", [X], {}, 24),
    "hardmax": ("Hardmax", [X], dict(axis=1), 13),
    "hardmax_trailing_opset11": ("Hardmax", [X], dict(axis=2), 11),
    "lp_normalization": ("LpNormalization", [X], {}),
    "lp_normalization_l1_axis1": ("LpNormalization", [X], dict(axis=1, p=1)),
    "mean_variance_normalization": ("MeanVarianceNormalization", [X], dict(axes=[0, 2, 3]), 13),  # (the default:
    # onnx's function body fails shape inference without the attribute)
    "mean_variance_normalization_axes": ("MeanVarianceNormalization", [X], dict(axes=[1, -1]), 13),
    "mod_fmod": ("Mod", [X, np.float32(0.7)], dict(fmod=1), 13),
    "cumsum": ("CumSum", [X, np.array(2, np.int64)], {}, 14),
    "cumsum_exclusive_reverse": ("CumSum", [X, np.array([-1], np.int32)], dict(exclusive=1, reverse=1), 11),
    "einsum_batched_product": ("Einsum", [(2, 3, 4), (2, 4, 5)], dict(equation="bij,bjk->bik"), 12),
    "einsum_channel_mix": ("Einsum", [X, w(3, 5)], dict(equation="nchw, cd -> ndhw"), 12),
    "einsum_ellipsis_diagonal": ("Einsum", [(2, 3, 5, 5)], dict(equation="...ii->...i"), 12),
    "einsum_implicit_three": ("Einsum", [(2, 3), (3, 4), (4, 2)], dict(equation="ij,jk,kl"), 12),
    # pooling
    "maxpool": ("MaxPool", [X], dict(kernel_shape=[3, 3], strides=[2, 2], pads=[1, 1, 1, 1])),
    "maxpool_ceil": ("MaxPool", [X], dict(kernel_shape=[2, 2], strides=[2, 2], ceil_mode=1)),
    "maxpool_dilated": ("MaxPool", [X], dict(kernel_shape=[2, 2], dilations=[2, 2])),
    "maxpool_same": ("MaxPool", [X], dict(kernel_shape=[3, 3], strides=[2, 2], auto_pad="SAME_UPPER")),
    "avgpool": ("AveragePool", [X], dict(kernel_shape=[3, 3], strides=[2, 2], pads=[1, 1, 1, 1])),
    "avgpool_include_pad": ("AveragePool", [X], dict(kernel_shape=[3, 3], pads=[1, 1, 1, 1], count_include_pad=1)),
    "avgpool_ceil": ("AveragePool", [X], dict(kernel_shape=[2, 2], strides=[2, 2], ceil_mode=1)),
    "avgpool_ceil_include_pad": ("AveragePool", [X], dict(kernel_shape=[3, 3], strides=[2, 2], pads=[1, 1, 1, 1],
                                                             ceil_mode=1, count_include_pad=1)),
    "global_avgpool": ("GlobalAveragePool", [X], {}),
    "global_maxpool": ("GlobalMaxPool", [(1, 31, 1, 1)], {}),
    # normalisation and reductions
    "batchnorm": ("BatchNormalization", [X, w(3), w(3), w(3), np.float32(0.5) + np.abs(w(3))], dict(epsilon=1e-3)),
    "instancenorm": ("InstanceNormalization", [X, w(3), w(3)], {}),
    "lrn": ("LRN", [(1, 33, 5, 5)], dict(size=5, alpha=1e-3, beta=0.7, bias=2.0)),
    "lrn_defaults": ("LRN", [(1, 8, 3, 3)], dict(size=3)),
    "softmax": ("Softmax", [X], dict(axis=1)),
    "softmax_last": ("Softmax", [X], {}),
    "softmax_opset11": ("Softmax", [X], dict(axis=2), 11),
    "log_softmax": ("LogSoftmax", [X], dict(axis=-2)),
    "log_softmax_opset9": ("LogSoftmax", [X], {}, 9),
    "reduce_mean": ("ReduceMean", [X], dict(axes=[2, 3]), 13),
    "reduce_sum": ("ReduceSum", [X, i64(1)], dict(keepdims=0)),
    "reduce_max": ("ReduceMax", [X], dict(axes=[1])),
    "reduce_min_opset18": ("ReduceMin", [X, i64(-1, 1)], dict(keepdims=0), 18),
    "reduce_prod": ("ReduceProd", [X], dict(axes=[2, 3])),
    "reduce_l1": ("ReduceL1", [X], dict(axes=[1])),
    "reduce_l2_all": ("ReduceL2", [X], {}),
    "reduce_sum_square_opset18": ("ReduceSumSquare", [X, i64(2)], {}, 18),
    "reduce_log_sum_exp": ("ReduceLogSumExp", [X], dict(axes=[1], keepdims=0)),
    "reduce_log_sum_exp_opset18": ("ReduceLogSumExp", [X, i64(-1)], {}, 18),
    "reduce_prod_opset18": ("ReduceProd", [X, i64(1, 3)], dict(keepdims=0), 18),
    "reduce_mean_opset18": ("ReduceMean", [X, i64(2, 3)], {}, 18),
    "reduce_max_opset18": ("ReduceMax", [X, i64(1)], {}, 18),
    "reduce_l1_opset18": ("ReduceL1", [X, i64(0, 2)], dict(keepdims=0), 18),
    "layernorm": ("LayerNormalization", [X, w(11), w(11)], {}, 17),
    "layernorm_axis1_no_bias": ("LayerNormalization", [X, w(3, 9, 11)], dict(axis=1, epsilon=1e-3), 17),
    "rmsnorm": ("RMSNormalization", [X, w(11)], {}, 23),
    "rmsnorm_axis1": ("RMSNormalization", [X, w(3, 1, 1)], dict(axis=1, epsilon=1e-3), 23),
    "groupnorm": ("GroupNormalization", [(2, 6, 5, 7), w(6), w(6)], dict(num_groups=3), 21),
    "groupnorm_eps": ("GroupNormalization", [(1, 4, 3, 5), w(4), w(4)], dict(num_groups=2, epsilon=1e-3), 21),
    # layout
    "concat": ("Concat", [X, (2, 5, 9, 11)], dict(axis=1)),
    "concat_neg_axis": ("Concat", [X, (2, 3, 9, 2)], dict(axis=-1)),
    "split_equal": ("Split", [(2, 6, 4, 5)], dict(axis=1), 13, 3),
    "split_sizes_input": ("Split", [(2, 6, 4, 5), i64(1, 5)], dict(axis=1), 13, 2),
    "split_attr_opset11": ("Split", [(2, 6, 4, 5)], dict(axis=-1, split=[2, 3]), 11, 2),
    "split_num_outputs": ("Split", [(2, 7, 4, 5)], dict(axis=1, num_outputs=3), 18, 3),
    "slice": ("Slice", [X, i64(1, 2), i64(8, 100), i64(2, 3)], {}),
    "slice_steps_negative": ("Slice", [X, i64(-1, 0), i64(-100, 11), i64(2, 3), i64(-2, 3)], {}),
    "slice_attrs_opset9": ("Slice", [X], dict(starts=[0, 1], ends=[2, -1], axes=[1, 2]), 9),
    "pad_constant": ("Pad", [X, i64(0, 0, 1, 2, 0, 0, 3, 0), np.float32(0.5)], {}),
    "pad_reflect": ("Pad", [X, i64(0, 0, 2, 1, 0, 0, 1, 2)], dict(mode="reflect")),
    "pad_edge": ("Pad", [X, i64(0, 0, 2, 1, 0, 0, 1, 2)], dict(mode="edge")),
    "pad_axes_opset18": ("Pad", [X, i64(1, 2, 3, 0), None, i64(2, 3)], {}, 18),
    "pad_attrs_opset9": ("Pad", [X], dict(pads=[0, 0, 1, 1, 0, 0, 1, 1], mode="edge"), 9),
    "reshape": ("Reshape", [X, i64(0, -1, 11)], {}),
    "flatten": ("Flatten", [X], dict(axis=2)),
    "transpose": ("Transpose", [X], dict(perm=[0, 2, 3, 1])),
    "squeeze": ("Squeeze", [(2, 1, 9, 1), i64(1, 3)], {}),
    "squeeze_attr_opset11": ("Squeeze", [(2, 1, 9, 1)], dict(axes=[-1]), 11),
    "unsqueeze": ("Unsqueeze", [X, i64(0, -1)], {}),
    "expand": ("Expand", [(3, 1, 1), i64(2, 3, 4, 5)], {}),
    "tile": ("Tile", [X, i64(1, 2, 1, 3)], {}),
    "gather_const_indices": ("Gather", [X, i64(2, 0, 2)], dict(axis=1)),
    "gather_negative_indices": ("Gather", [X, np.array([[-1, 0]], np.int64)], dict(axis=-1)),
    "gather_nd": ("GatherND", [X, np.array([[[1, -2], [0, 2]], [[1, 0], [0, -3]]], np.int64)], {}),
    "gather_nd_batch_dims": ("GatherND", [X, R.integers(-3, 3, (2, 4, 1)).astype(np.int64)], dict(batch_dims=1), 12),
    "gather_nd_full_tuples": ("GatherND", [(2, 3, 5), np.array([[0, 2, 4], [1, -1, 0]], np.int64)], {}),
    "gather_elements": ("GatherElements", [X, R.integers(-3, 3, (2, 3, 9, 11)).astype(np.int64)], dict(axis=1)),
    "gather_elements_last_axis": ("GatherElements", [X, R.integers(0, 11, (2, 3, 9, 4)).astype(np.int64)],
                                  dict(axis=-1)),
    "scatter_nd_slices": ("ScatterND", [X, np.array([[1, 2], [0, 0]], np.int64), (2, 9, 11)], {}),
    "scatter_nd_add_repeated": ("ScatterND", [X, np.array([[[0, 1, 2, 3]], [[0, 1, 2, 3]]], np.int64), (2, 1)],
                                dict(reduction="add"), 16),
    "scatter_nd_mul_opset16": ("ScatterND", [X, np.array([[[0, 1, 2, 3]], [[0, 1, 2, 3]]], np.int64), (2, 1)],
                               dict(reduction="mul"), 16),
    "scatter_nd_max_opset18": ("ScatterND", [X, np.array([[1, 2], [0, 0], [1, 2]], np.int64), (3, 9, 11)],
                               dict(reduction="max"), 18),
    "scatter_elements": ("ScatterElements", [X, np.argsort(R.random((2, 3, 9, 11)), axis=-1)[..., :4].astype(np.int64), (2, 3, 9, 4)], dict(axis=-1)),
    "scatter_elements_add_negative": ("ScatterElements", [X, R.integers(-3, 3, (2, 5, 9, 11)).astype(np.int64)[:, :3],
                                                          (2, 3, 9, 11)], dict(axis=1, reduction="add"), 16),
    "scatter_elements_min_opset18": ("ScatterElements", [X, R.integers(0, 9, (1, 3, 4, 11)).astype(np.int64),
                                                         (1, 3, 4, 11)], dict(axis=2, reduction="min"), 18),
    "trilu_upper": ("Trilu", [X], {}, 14),
    "trilu_lower_below": ("Trilu", [X, np.array(-2, np.int64)], dict(upper=0), 14),
    "depth_to_space_dcr": ("DepthToSpace", [(1, 8, 3, 5)], dict(blocksize=2)),
    "depth_to_space_crd": ("DepthToSpace", [(1, 8, 3, 5)], dict(blocksize=2, mode="CRD")),
    "space_to_depth": ("SpaceToDepth", [(2, 3, 6, 9)], dict(blocksize=3)),
    "space_to_depth_crd": ("SpaceToDepth", [(2, 3, 6, 9)], dict(blocksize=3, mode="CRD"), 28),
    "identity": ("Identity", [X], {}),
    "dropout": ("Dropout", [X], {}),
    # resampling: every mode torch exports, scales and sizes
    "resize_nearest_asym_floor": ("Resize", [X, None, np.array([1, 1, 2, 2], np.float32)],
                                  dict(mode="nearest", coordinate_transformation_mode="asymmetric", nearest_mode="floor")),
    "resize_nearest_half_pixel": ("Resize", [X, None, np.array([1, 1, 1.5, 2.5], np.float32)], dict(mode="nearest")),
    "resize_nearest_prefer_ceil": ("Resize", [X, None, np.array([1, 1, 1.7, 0.6], np.float32)],
                                   dict(mode="nearest", nearest_mode="round_prefer_ceil")),
    "resize_nearest_ceil": ("Resize", [X, None, np.array([1, 1, 2, 3], np.float32)],
                            dict(mode="nearest", nearest_mode="ceil")),
    "resize_nearest_channels_and_width": ("Resize", [X, None, np.array([1, 2, 1, 1.5], np.float32)],
                                          dict(mode="nearest")),  # (axes apart: gathered one at a time)
    "resize_linear_half_pixel": ("Resize", [X, None, np.array([1, 1, 2, 2], np.float32)], dict(mode="linear")),
    "resize_linear_pytorch": ("Resize", [X, None, None, i64(2, 3, 5, 23)],
                              dict(mode="linear", coordinate_transformation_mode="pytorch_half_pixel")),
    "resize_linear_align_corners": ("Resize", [X, None, None, i64(2, 3, 17, 4)],
                                    dict(mode="linear", coordinate_transformation_mode="align_corners")),
    "resize_linear_asymmetric_down": ("Resize", [X, None, np.array([1, 1, 0.5, 0.6], np.float32)],
                                      dict(mode="linear", coordinate_transformation_mode="asymmetric")),
    "resize_half_pixel_symmetric": ("Resize", [X, None, np.array([1, 1, 1.3, 2], np.float32)],
                                    dict(mode="linear", coordinate_transformation_mode="half_pixel_symmetric"), 19),
    "resize_cubic_half_pixel": ("Resize", [X, None, np.array([1, 1, 2, 1.5], np.float32)], dict(mode="cubic")),
    "resize_cubic_pytorch_align_corners": ("Resize", [X, None, None, i64(2, 3, 17, 23)],
                                           dict(mode="cubic", coordinate_transformation_mode="align_corners")),
    "resize_cubic_exclude_outside": ("Resize", [X, None, np.array([1, 1, 1.7, 0.6], np.float32)],
                                     dict(mode="cubic", cubic_coeff_a=-0.5, exclude_outside=1)),
    "resize_cubic_asymmetric_down": ("Resize", [X, None, np.array([1, 1, 0.5, 3], np.float32)],
                                     dict(mode="cubic", coordinate_transformation_mode="asymmetric")),
    "resize_linear_antialias_down": ("Resize", [X, None, np.array([1, 1, 0.5, 0.4], np.float32)],
                                     dict(mode="linear", antialias=1), 18),
    "resize_linear_antialias_exclude_outside": ("Resize", [X, None, None, i64(2, 3, 4, 5)],
                                                dict(mode="linear", antialias=1, exclude_outside=1), 18),  # (torch's)
    "resize_linear_antialias_pytorch_up_and_down": ("Resize", [X, None, None, i64(2, 3, 20, 3)],
                                                    dict(mode="linear", antialias=1,
                                                         coordinate_transformation_mode="pytorch_half_pixel"), 18),
    "resize_cubic_antialias_exclude_outside": ("Resize", [X, None, np.array([1, 1, 0.45, 0.7], np.float32)],
                                               dict(mode="cubic", antialias=1, exclude_outside=1), 18),
    "resize_cubic_antialias_asymmetric": ("Resize", [X, None, np.array([1, 1, 0.3, 1], np.float32)],
                                          dict(mode="cubic", antialias=1, coordinate_transformation_mode="asymmetric",
                                               cubic_coeff_a=-0.5), 18),
    "resize_opset10": ("Resize", [X, np.array([1, 1, 2, 2], np.float32)], dict(mode="nearest"), 10),
    "grid_sample": ("GridSample", [X, (2, 4, 6, 2)], {}, 16),
    "grid_sample_nearest_border_align": ("GridSample", [X, (2, 4, 6, 2)],
                                         dict(mode="nearest", padding_mode="border", align_corners=1), 16),
    "grid_sample_bicubic_reflection": ("GridSample", [X, (2, 5, 3, 2)], dict(mode="bicubic", padding_mode="reflection"),
                                       16),
    "grid_sample_cubic_zeros_align": ("GridSample", [X, (2, 4, 6, 2)], dict(mode="cubic", align_corners=1), 20),
    "grid_sample_constant_grid": ("GridSample", [X, w(2, 4, 6, 2, scale=1.5)],
                                  dict(mode="linear", padding_mode="reflection", align_corners=1), 20),
    "upsample_nearest_opset9": ("Upsample", [X, np.array([1, 1, 2, 3], np.float32)], dict(mode="nearest"), 9),
    "upsample_linear_opset9": ("Upsample", [X, np.array([1, 1, 2, 2], np.float32)], dict(mode="linear"), 9),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_op_matches_onnxruntime(name):
    assert_matches_ort(case_model(name), tol=1e-5)


def _chain(nodes, inputs, outputs, inits=(), opset=13, output_shapes=None, output_type=onnx.TensorProto.FLOAT):
    shapes = output_shapes or [None] * len(outputs)
    graph = helper.make_graph(nodes, "chain", [helper.make_tensor_value_info(n, onnx.TensorProto.FLOAT, s)
                                                for n, s in inputs],
                              [helper.make_tensor_value_info(n, output_type, s) for n, s in zip(outputs, shapes)],
                              [numpy_helper.from_array(v, k) for k, v in inits])
    return with_output_shapes(helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)], ir_version=8))


def test_shape_chain_folds_into_reshape():
    """torch's Shape -> Gather -> Unsqueeze -> Concat -> Reshape export of x.view(x.size(0), -1)."""
    nodes = [
        helper.make_node("Shape", ["x"], ["s"]),
        helper.make_node("Gather", ["s", "zero"], ["n"], axis=0),
        helper.make_node("Unsqueeze", ["n", "axes"], ["n1"]),
        helper.make_node("Concat", ["n1", "minus_one"], ["shape"], axis=0),
        helper.make_node("Reshape", ["x", "shape"], ["y"]),
        helper.make_node("ConstantOfShape", ["shape_const"], ["ones"], value=numpy_helper.from_array(np.ones(1, np.float32))),
        helper.make_node("Add", ["y", "ones"], ["z"]),
        helper.make_node("Constant", [], ["k"], value_float=2.0),
        helper.make_node("Mul", ["z", "k"], ["out"]),
    ]
    inits = [("zero", np.array(0, np.int64)), ("axes", i64(0)), ("minus_one", i64(-1)), ("shape_const", i64(1, 99))]
    model = _chain(nodes, [("x", ["N", 3, 3, 11])], ["out"], inits, output_shapes=[["N", 99]])
    graph = ev.load_model(model).bind({"x": (2, 3, 3, 11)})
    assert [n.op for n in graph.nodes] == ["Reshape", "Add", "Mul"]
    assert_matches_ort(model, shapes={"x": (2, 3, 3, 11)})


@pytest.mark.parametrize("after", ["Concat", "Flatten"])
def test_torch_chunk_export_imports(after):
    """torch.chunk as torchvision's ShuffleNet v2 exports it: the split point computed from the shape
    (Shape -> Gather -> Add -> Div -> Mul -> Slice), so onnx's inference leaves the halves' shapes unknown,
    and the Concat (or a Flatten, whose target comes from its output shape) after them with it."""
    nodes = [
        helper.make_node("Shape", ["x"], ["s"]),
        helper.make_node("Gather", ["s", "one"], ["c"], axis=0),
        helper.make_node("Add", ["c", "one"], ["c1"]),
        helper.make_node("Div", ["c1", "two"], ["half"]),
        helper.make_node("Mul", ["half", "one"], ["end"]),
        helper.make_node("Unsqueeze", ["end", "axes"], ["end1"]),
        helper.make_node("Slice", ["x", "start", "end1", "axes1"], ["a"]),
        helper.make_node("Slice", ["x", "end1", "big", "axes1"], ["b"]),
        helper.make_node("Relu", ["b"], ["rb"]),
        helper.make_node("Concat", ["a", "rb"], ["out"], axis=1) if after == "Concat" else
        helper.make_node("Flatten", ["rb"], ["out"], axis=1),
    ]
    inits = [("one", np.array(1, np.int64)), ("two", np.array(2, np.int64)), ("axes", i64(0)), ("axes1", i64(1)),
             ("start", i64(0)), ("big", i64(2**62))]
    model = _chain(nodes, [("x", [1, 6, 5, 7])], ["out"], inits, output_shapes=[None])
    assert_matches_ort(model)


def test_batchnorm_folds_into_conv():
    nodes = [helper.make_node("Conv", ["x", "w", "b"], ["c"], pads=[1, 1, 1, 1]),
             helper.make_node("BatchNormalization", ["c", "g", "beta", "m", "v"], ["bn"]),
             helper.make_node("Relu", ["bn"], ["out"])]
    inits = [("w", w(5, 3, 3, 3)), ("b", w(5)), ("g", w(5)), ("beta", w(5)), ("m", w(5)), ("v", 1 + np.abs(w(5)))]
    model = _chain(nodes, [("x", [1, 3, 7, 9])], ["out"], inits)
    assert [n.op for n in ev.load_model(model).bind().nodes] == ["Conv", "Relu"]
    assert_matches_ort(model, tol=1e-5)


def test_batchnorm_feeding_two_consumers_stays_affine():
    nodes = [helper.make_node("Conv", ["x", "w"], ["c"]),
             helper.make_node("BatchNormalization", ["c", "g", "beta", "m", "v"], ["bn"]),
             helper.make_node("Add", ["bn", "c"], ["out"])]
    inits = [("w", w(4, 3, 1, 1)), ("g", w(4)), ("beta", w(4)), ("m", w(4)), ("v", 1 + np.abs(w(4)))]
    model = _chain(nodes, [("x", [1, 3, 5, 5])], ["out"], inits)
    assert [n.op for n in ev.load_model(model).bind().nodes] == ["Conv", "BatchNormalization", "Add"]
    assert_matches_ort(model, tol=1e-5)


def test_identity_on_graph_output_keeps_its_name():
    nodes = [helper.make_node("Relu", ["x"], ["r"]), helper.make_node("Identity", ["r"], ["out"]),
             helper.make_node("Dropout", ["out"], ["out2"])]
    model = _chain(nodes, [("x", [1, 2, 3, 3])], ["out", "out2"])
    sess = ev.InferenceSession(model)
    assert sess.get_outputs() == ["out", "out2"]
    assert_matches_ort(model)


def cast_round_trip():
    nodes = [helper.make_node("Cast", ["x"], ["i"], to=onnx.TensorProto.INT64),
             helper.make_node("Cast", ["i"], ["out"], to=onnx.TensorProto.FLOAT)]
    return _chain(nodes, [("x", [2, 3, 4, 5])], ["out"])


def sqrt_of_abs():
    return _chain([helper.make_node("Abs", ["x"], ["a"]), helper.make_node("Sqrt", ["a"], ["out"])],
                  [("x", [2, 3, 4, 5])], ["out"])


def of_positive(op, **attrs):
    """op on Softplus(x) > 0, where it is defined (Log, Reciprocal, ReduceLogSum)."""
    return on_domain("Softplus", op, **attrs)


def on_domain(first, op, offset=0.0, **attrs):
    """op on first(x) + offset, inside op's domain (Softsign: -1 < . < 1 for Asin, Acos, Atanh)."""
    nodes = [helper.make_node(first, ["x"], ["a"]), helper.make_node("Add", ["a", "offset"], ["b"]),
             helper.make_node(op, ["b"], ["out"], **attrs)]
    return lambda: _chain(nodes, [("x", [2, 3, 4, 5])], ["out"], [("offset", np.array(offset, np.float32))])


def silu(shared=False):
    """torch's SiLU export, x * Sigmoid(x) (fused into Swish), or one whose gate is also read by an Add (kept)."""
    nodes = [helper.make_node("Conv", ["x", "w"], ["c"], pads=[1, 1, 1, 1]), helper.make_node("Sigmoid", ["c"], ["s"]),
             helper.make_node("Mul", ["s", "c"], ["m"])]
    nodes += [helper.make_node("Add", ["m", "s"], ["out"])] if shared else [helper.make_node("Identity", ["m"], ["out"])]
    return lambda: _chain(nodes, [("x", [1, 3, 9, 11])], ["out"], [("w", w(4, 3, 3, 3))])


def times_size():
    """x times its element count (Size, folded), cast like x (CastLike)."""
    nodes = [helper.make_node("Size", ["x"], ["n"]), helper.make_node("CastLike", ["n", "x"], ["f"]),
             helper.make_node("Mul", ["x", "f"], ["out"])]
    return _chain(nodes, [("x", [2, 3, 4, 5])], ["out"], opset=21)


def cast_like_round_trip():
    """x to float64 like a constant, and back like x (float16 would hold the increments to its own precision)."""
    nodes = [helper.make_node("CastLike", ["x", "double"], ["h"]), helper.make_node("CastLike", ["h", "x"], ["out"])]
    return _chain(nodes, [("x", [2, 3, 4, 5])], ["out"], [("double", np.zeros(1, np.float64))], opset=19)


def qdq(zero_point, scale=np.float32(0.04), opset=13, **attrs):
    """x through QuantizeLinear and DequantizeLinear (a QDQ model's fake quantisation), zero point given or not."""
    zero = ["zero"] if zero_point is not None else []
    nodes = [helper.make_node("QuantizeLinear", ["x", "scale", *zero], ["q"], **attrs),
             helper.make_node("DequantizeLinear", ["q", "scale", *zero], ["out"], **attrs)]
    inits = [("scale", np.asarray(scale))] + ([("zero", np.asarray(zero_point))] if zero else [])
    return lambda: _chain(nodes, [("x", [2, 3, 4, 5])], ["out"], inits, opset=opset)


def qdq_conv():
    """A QDQ conv as onnxruntime's quantize_static writes it: int8 weights per output channel, an int32 bias, the
    activations through uint8 before and after the conv and its ReLU."""
    w_scale = (np.abs(w(4)) + 0.01).astype(np.float32)
    nodes = [helper.make_node("QuantizeLinear", ["x", "x_scale", "x_zero"], ["xq"]),
             helper.make_node("DequantizeLinear", ["xq", "x_scale", "x_zero"], ["xd"]),
             helper.make_node("DequantizeLinear", ["wq", "w_scale", "w_zero"], ["wd"], axis=0),
             helper.make_node("DequantizeLinear", ["bq", "b_scale"], ["bd"], axis=0),
             helper.make_node("Conv", ["xd", "wd", "bd"], ["c"], pads=[1, 1, 1, 1]),
             helper.make_node("Relu", ["c"], ["r"]),
             helper.make_node("QuantizeLinear", ["r", "y_scale", "y_zero"], ["yq"]),
             helper.make_node("DequantizeLinear", ["yq", "y_scale", "y_zero"], ["out"])]
    inits = [("x_scale", np.float32(0.08)), ("x_zero", np.uint8(128)), ("wq", R.integers(-127, 128, (4, 3, 3, 3)).astype(np.int8)),
             ("w_scale", w_scale / 100), ("w_zero", np.zeros(4, np.int8)), ("bq", R.integers(-300, 300, 4).astype(np.int32)),
             ("b_scale", w_scale / 100 * np.float32(0.08)), ("y_scale", np.float32(0.03)), ("y_zero", np.uint8(0))]
    return _chain(nodes, [("x", [1, 3, 9, 11])], ["out"], [(k, np.asarray(v)) for k, v in inits])


def expand_by_where():
    """torch's export of x.expand(2, -1, 4, -1): the target's -1s replaced by Equal and Where (folded)."""
    nodes = [helper.make_node("ConstantOfShape", ["rank"], ["ones"], value=numpy_helper.from_array(i64(1))),
             helper.make_node("Mul", ["ones", "minus_one"], ["minus_ones"]),
             helper.make_node("Equal", ["target", "minus_ones"], ["kept"]),
             helper.make_node("Where", ["kept", "ones", "target"], ["shape"]),
             helper.make_node("Expand", ["x", "shape"], ["out"])]
    inits = [("rank", i64(4)), ("minus_one", np.array(-1, np.int64)), ("target", i64(2, -1, 4, -1))]
    return _chain(nodes, [("x", [1, 3, 1, 5])], ["out"], inits)


def plus_range():
    """x + arange(5), the Range folded."""
    nodes = [helper.make_node("Range", ["start", "limit", "delta"], ["r"]), helper.make_node("Add", ["x", "r"], ["out"])]
    inits = [("start", np.array(0.5, np.float32)), ("limit", np.array(5.5, np.float32)), ("delta", np.array(1, np.float32))]
    return _chain(nodes, [("x", [2, 3, 5])], ["out"], inits)


def arg_reduce(op, **attrs):
    """op of Floor(2x): ties, where select_last_index tells first from last."""
    nodes = [helper.make_node("Mul", ["x", "two"], ["x2"]), helper.make_node("Floor", ["x2"], ["f"]),
             helper.make_node(op, ["f"], ["out"], **attrs)]
    return lambda: _chain(nodes, [("x", [2, 3, 4, 5])], ["out"], [("two", np.array(2, np.float32))],
                          output_type=onnx.TensorProto.INT64)


def gather_at_argmax():
    """Each pixel's largest channel, gathered with indices from the data (the rule recomputes it densely)."""
    nodes = [helper.make_node("ArgMax", ["x"], ["i"], axis=1), helper.make_node("GatherElements", ["x", "i"], ["g"], axis=1),
             helper.make_node("Gather", ["x", "i"], ["out"], axis=1)]
    return _chain(nodes, [("x", [2, 3, 4, 5])], ["g", "out"])


def conv_then(op, bounds=(), **attrs):
    """A conv and a unary op after it (the Triton executor's fused layer where the op has a kernel)."""
    names = [f"bound{i}" for i in range(len(bounds))]
    nodes = [helper.make_node("Conv", ["x", "w"], ["c"], pads=[1, 1, 1, 1]),
             helper.make_node(op, ["c", *names], ["out"], **attrs)]
    inits = [("w", w(4, 3, 3, 3, scale=3.0))] + [(n, np.array(b, np.float32)) for n, b in zip(names, bounds)]
    return lambda: _chain(nodes, [("x", [1, 3, 9, 11])], ["out"], inits)


def operator_quantized(op):
    """x quantized (uint8, or int8 for MatMulInteger), one operator-form op, its output back to float: QLinearConv
    (int8 weights per channel, int32 bias), QLinearMatMul (b per column), ConvInteger, MatMulInteger."""
    matmul = "MatMul" in op
    shape, w_shape = ([2, 3, 5, 7], (7, 4)) if matmul else ([1, 3, 9, 11], (4, 3, 3, 3))
    x_type = np.int8 if op == "MatMulInteger" else np.uint8
    weights = R.integers(-100, 100, w_shape).astype(np.uint8 if op == "ConvInteger" else np.int8)
    inits = [("x_scale", np.array(0.02, np.float32)), ("x_zero", np.array(5 if x_type == np.int8 else 128, x_type)),
             ("w", weights), ("w_scale", (np.abs(w(4)) * 0.05 + 0.01).astype(np.float32)),
             ("w_zero", R.integers(-3, 3, 4).astype(np.int8)), ("y_scale", np.array(0.05, np.float32)),
             ("y_zero", np.array(100, np.uint8)), ("bias", R.integers(-500, 500, 4).astype(np.int32)),
             ("w_zero_scalar", np.array(7, np.uint8))]
    conv = dict(pads=[1, 1, 1, 1]) if not matmul else {}
    last = {"QLinearConv": helper.make_node("QLinearConv", ["q", "x_scale", "x_zero", "w", "w_scale", "w_zero", "y_scale",
                                                            "y_zero", "bias"], ["y"], **conv),
            "QLinearMatMul": helper.make_node("QLinearMatMul", ["q", "x_scale", "x_zero", "w", "w_scale", "w_zero",
                                                                "y_scale", "y_zero"], ["y"]),
            "ConvInteger": helper.make_node("ConvInteger", ["q", "w", "x_zero", "w_zero_scalar"], ["y"], **conv),
            "MatMulInteger": helper.make_node("MatMulInteger", ["q", "w", "x_zero", "w_zero"], ["y"])}[op]
    back = (helper.make_node("DequantizeLinear", ["y", "y_scale", "y_zero"], ["out"]) if op.startswith("QLinear") else
            helper.make_node("Cast", ["y"], ["out"], to=onnx.TensorProto.FLOAT))
    nodes = [helper.make_node("QuantizeLinear", ["x", "x_scale", "x_zero"], ["q"]), last, back]
    return lambda: _chain(nodes, [("x", shape)], ["out"], inits)


def recurrent(op, dirs=1, full_lengths=False, only_state=False, **attrs):
    """An RNN, GRU or LSTM over 4 steps of a batch of 2, its initial states graph inputs (LSTM: and
    peepholes); Y and the last states out (only the last hidden state with only_state)."""
    gates, hidden, seq, batch = {"RNN": 1, "GRU": 3, "LSTM": 4}[op], 5, 4, 2
    inits = [("w", w(dirs, gates * hidden, 3, scale=0.6)), ("r", w(dirs, gates * hidden, hidden, scale=0.6)),
             ("b", w(dirs, 2 * gates * hidden)), ("lens", np.full(batch, seq, np.int32)), ("p", w(dirs, 3 * hidden))]
    states = ["h0", "c0"] if op == "LSTM" else ["h0"]
    inputs = ["x", "w", "r", "b", "lens" if full_lengths else ""] + states + (["p"] if op == "LSTM" else [])
    outputs = (["", "y_h"] if only_state else ["y", "y_h"]) + (["y_c"] if op == "LSTM" and not only_state else [])
    direction = dict(direction="bidirectional") if dirs == 2 else {}
    nodes = [helper.make_node(op, inputs, outputs, hidden_size=hidden, **direction, **attrs)]
    return lambda: _chain(nodes, [("x", [seq, batch, 3])] + [(s, [dirs, batch, hidden]) for s in states],
                          [o for o in outputs if o], inits)


def pool_and_unpool(output_shape=False, **pool):
    """SegNet's and ENet's decoder step: MaxPool's values (through a Relu) put back at its Indices by MaxUnpool
    (of output_shape x's odd one, else the even size the kernel implies); the Indices (as floats) an output too."""
    shape = [2, 3, 9, 11] if output_shape else [2, 3, 8, 10]
    kernel = dict(kernel_shape=[2, 2], strides=[2, 2])
    nodes = [helper.make_node("MaxPool", ["x"], ["y", "where"], **kernel, **pool), helper.make_node("Relu", ["y"], ["r"]),
             helper.make_node("MaxUnpool", ["r", "where"] + (["shape"] if output_shape else []), ["up"], **kernel),
             helper.make_node("Cast", ["where"], ["index"], to=onnx.TensorProto.FLOAT)]
    return lambda: _chain(nodes, [("x", shape)], ["up", "index"], [("shape", i64(*shape))], opset=12)


def pooled_indices(**pool):
    """MaxPool's Indices alone, as floats, under pads, dilations and ceil_mode."""
    nodes = [helper.make_node("MaxPool", ["x"], ["y", "where"], **pool),
             helper.make_node("Cast", ["where"], ["index"], to=onnx.TensorProto.FLOAT)]
    return lambda: _chain(nodes, [("x", [2, 3, 9, 11])], ["y", "index"], opset=12)


def warp_by_flow():
    """A flow network's warp: a conv's two-channel flow, as (N, H, W, 2) offsets on the identity grid, samples
    the features (GridSample on a grid from the stream: dense; small weights, as the conv's float32 rounding
    moves samples along the image's gradients)."""
    h, wd = 6, 7
    ys, xs = np.meshgrid(np.linspace(-1, 1, h), np.linspace(-1, 1, wd), indexing="ij")
    nodes = [helper.make_node("Conv", ["x", "w"], ["flow"], pads=[1, 1, 1, 1]),
             helper.make_node("Transpose", ["flow"], ["offsets"], perm=[0, 2, 3, 1]),
             helper.make_node("Add", ["offsets", "identity"], ["grid"]),
             helper.make_node("GridSample", ["x", "grid"], ["out"], align_corners=1)]
    identity = np.stack([xs, ys], axis=-1)[None].astype(np.float32)
    flow_weights = (np.random.default_rng(11).standard_normal((2, 3, 3, 3)) * 0.02).astype(np.float32)
    return _chain(nodes, [("x", [1, 3, h, wd])], ["out"], [("w", flow_weights), ("identity", identity)], opset=20)


def top_k(k_input=True, opset=11, **attrs):
    """TopK's values and (as floats) indices: K an input from opset 10, an attribute before."""
    inputs, inits = (["x", "k"], [("k", i64(4))]) if k_input else (["x"], [])
    nodes = [helper.make_node("TopK", inputs, ["values", "index"], **attrs),
             helper.make_node("Cast", ["index"], ["where"], to=onnx.TensorProto.FLOAT)]
    return lambda: _chain(nodes, [("x", [2, 3, 9, 11])], ["values", "where"], inits, opset=opset)


def mod_of_integers():
    """Python's % (Mod, fmod 0) on the stream's values cast to integers (the divisor's sign)."""
    nodes = [helper.make_node("Mul", ["x", "ten"], ["big"]), helper.make_node("Cast", ["big"], ["i"], to=onnx.TensorProto.INT32),
             helper.make_node("Mod", ["i", "three"], ["m"]), helper.make_node("Cast", ["m"], ["out"], to=onnx.TensorProto.FLOAT)]
    return _chain(nodes, [("x", [2, 3, 4, 5])], ["out"], [("ten", np.array(10, np.float32)), ("three", np.array(-3, np.int32))])


CHAINS = {"cast_round_trip": cast_round_trip, "gather_at_argmax": gather_at_argmax, "sqrt_of_abs": sqrt_of_abs, "log": of_positive("Log"),
          "reciprocal": of_positive("Reciprocal"), "reduce_log_sum": of_positive("ReduceLogSum", axes=[1, 3]),
          "expand_by_where": expand_by_where, "plus_range": plus_range, "asin": on_domain("Softsign", "Asin"),
          "acos": on_domain("Softsign", "Acos"), "atanh": on_domain("Softsign", "Atanh"),
          "acosh": on_domain("Softplus", "Acosh", offset=1.0), "times_size": times_size,
          "cast_like_round_trip": cast_like_round_trip, "qdq_int8": qdq(np.int8(3)), "qdq_uint8_default": qdq(None),
          "qdq_int16_opset21": qdq(np.int16(-7), opset=21),
          "qdq_per_channel": qdq(np.array([0, 5, -5], np.int8), np.array([0.05, 0.02, 0.1], np.float32), axis=1),
          "qdq_blocked_opset21": qdq(R.integers(-4, 4, (2, 3, 4, 3)).astype(np.int8),
                                     (np.abs(w(2, 3, 4, 3)) + 0.01).astype(np.float32), opset=21, axis=-1, block_size=2),
          "qdq_conv": qdq_conv, "pool_and_unpool": pool_and_unpool(),
          "pool_and_unpool_to_input_shape": pool_and_unpool(output_shape=True),
          "pooled_indices_padded_dilated_ceil": pooled_indices(kernel_shape=[3, 2], strides=[2, 3], pads=[1, 0, 1, 1],
                                                               dilations=[1, 2], ceil_mode=1), "rnn": recurrent("RNN"),
          "rnn_bidirectional_relu": recurrent("RNN", 2, activations=["Relu", "Tanh"]), "gru": recurrent("GRU"),
          "gru_linear_before_reset_reverse": recurrent("GRU", linear_before_reset=1, direction="reverse"),
          "gru_bidirectional": recurrent("GRU", 2), "lstm": recurrent("LSTM"),
          "lstm_bidirectional_clipped_full_lengths": recurrent("LSTM", 2, full_lengths=True, clip=0.8),
          "lstm_input_forget": recurrent("LSTM", input_forget=1),
          "lstm_only_last_hidden": recurrent("LSTM", only_state=True), "qlinear_conv": operator_quantized("QLinearConv"),
          "qlinear_matmul": operator_quantized("QLinearMatMul"), "conv_integer": operator_quantized("ConvInteger"),
          "matmul_integer": operator_quantized("MatMulInteger"), "warp_by_flow": warp_by_flow, "conv_relu6": conv_then("Clip", (0.0, 6.0)),
          "conv_clip_from_zero_open": conv_then("Clip", (0.0,)), "conv_elu": conv_then("Elu", alpha=0.5), "top_k": top_k(axis=-1),
          "top_k_smallest_axis2": top_k(axis=2, largest=0), "top_k_opset9": top_k(False, 9, axis=2, k=3),
          "mod_of_integers": mod_of_integers, "silu": silu(), "silu_gate_shared": silu(shared=True),
          "argmax": arg_reduce("ArgMax", axis=1), "argmin_last": arg_reduce("ArgMin", axis=-1, keepdims=0,
                                                                           select_last_index=1),
          }  # ops that need another op before them


def where_greater():
    nodes = [helper.make_node("Greater", ["x", "c"], ["g"]), helper.make_node("Where", ["g", "x", "y"], ["out"])]
    return _chain(nodes, [("x", [2, 3, 4, 5]), ("y", [2, 3, 4, 5])], ["out"], [("c", np.array(0.3, np.float32))])


def logic():
    """Not((-0.5 <= x <= 0.5) xor (x < y or x == y))."""
    nodes = [helper.make_node("LessOrEqual", ["x", "half"], ["a"]), helper.make_node("Neg", ["half"], ["minus_half"]),
             helper.make_node("GreaterOrEqual", ["x", "minus_half"], ["b"]), helper.make_node("And", ["a", "b"], ["ab"]),
             helper.make_node("Less", ["x", "y"], ["lt"]), helper.make_node("Equal", ["x", "y"], ["eq"]),
             helper.make_node("Or", ["lt", "eq"], ["le"]), helper.make_node("Xor", ["ab", "le"], ["xor"]),
             helper.make_node("Not", ["xor"], ["n"]), helper.make_node("Cast", ["n"], ["out"], to=onnx.TensorProto.FLOAT)]
    return _chain(nodes, [("x", [2, 3, 4, 5]), ("y", [2, 3, 4, 5])], ["out"], [("half", np.array(0.5, np.float32))])


def non_finite_to_zero():
    """Log(x) (NaN below 0) and 1 / Relu(x) (+inf at 0 and below) with their non-finite values zeroed (IsNaN, and
    IsInf of the positive infinities only, then Where), as torch's nan_to_num exports."""
    nodes = [helper.make_node("Log", ["x"], ["log"]), helper.make_node("IsNaN", ["log"], ["nan"]),
             helper.make_node("Where", ["nan", "zero", "log"], ["a"]), helper.make_node("Relu", ["x"], ["r"]),
             helper.make_node("Div", ["one", "r"], ["inv"]), helper.make_node("IsInf", ["inv"], ["inf"], detect_negative=0),
             helper.make_node("Where", ["inf", "zero", "inv"], ["b"]), helper.make_node("Add", ["a", "b"], ["out"])]
    inits = [("zero", np.array(0, np.float32)), ("one", np.array(1, np.float32))]
    return _chain(nodes, [("x", [2, 3, 4, 5])], ["out"], inits)


def softplus_threshold():
    """torch's default exporter's Softplus: Where(x > 20, x, Softplus(x)), x a conv's (large enough to pass 20):
    one Elementwise node of one variable, a unary increment."""
    nodes = [helper.make_node("Conv", ["x", "w"], ["c"], pads=[1, 1, 1, 1]), helper.make_node("Softplus", ["c"], ["s"]),
             helper.make_node("Greater", ["c", "threshold"], ["big"]), helper.make_node("Where", ["big", "c", "s"], ["out"])]
    inits = [("w", w(4, 3, 3, 3, scale=10.0)), ("threshold", np.array(20, np.float32))]
    return _chain(nodes, [("x", [1, 3, 9, 11])], ["out"], inits)


def where_broadcast():
    """Where(x > 0, x, C) with x one channel and C four: the region's output wider than its one variable input
    (a unary increment whose tile mask comes from the data), then a conv."""
    nodes = [helper.make_node("Greater", ["x", "zero"], ["g"]), helper.make_node("Where", ["g", "x", "c"], ["w"]),
             helper.make_node("Conv", ["w", "k"], ["out"], pads=[1, 1, 1, 1])]
    inits = [("zero", np.array(0, np.float32)), ("c", w(1, 4, 5, 6)), ("k", w(2, 4, 3, 3))]
    return _chain(nodes, [("x", [1, 1, 5, 6])], ["out"], inits)


def boolean_out():
    """x > 0.3 a graph output itself: a boolean the stream computes, which no increment can carry."""
    nodes = [helper.make_node("Greater", ["x", "c"], ["g"]), helper.make_node("Where", ["g", "x", "c"], ["out"])]
    graph = helper.make_graph(nodes, "out", [helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [2, 3, 4, 5])],
                              [helper.make_tensor_value_info("out", onnx.TensorProto.FLOAT, [2, 3, 4, 5]),
                               helper.make_tensor_value_info("g", onnx.TensorProto.BOOL, [2, 3, 4, 5])],
                              [numpy_helper.from_array(np.array(0.3, np.float32), "c")])
    return with_output_shapes(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)], ir_version=8))


CHAINS.update(where_greater=where_greater, logic=logic, non_finite_to_zero=non_finite_to_zero,
              softplus_threshold=softplus_threshold, where_broadcast=where_broadcast)  # (booleans inside: one Elementwise node each region)
BOOLEAN = {"boolean_out": boolean_out}  # a boolean leaving to the graph's outputs: dense only


def op_model(name):
    """A one-node case's model, or a chain's."""
    return CHAINS[name]() if name in CHAINS else case_model(name)


def case_model(name, opset=None):
    """A one-node case's model, at its own opset or at `opset`."""
    op, inputs, attrs, *rest = CASES[name]
    opset = opset or (rest[0] if rest else 13)
    n_outputs = rest[1] if len(rest) > 1 else 1
    return one_node_model(op, [np.asarray(i) if isinstance(i, np.floating) else i for i in inputs], attrs,
                          opset=opset, n_outputs=n_outputs)


def _valid_at_newest_opset(name) -> bool:
    try:
        onnx.checker.check_model(case_model(name, MAX_OPSET), full_check=True)
    except (onnx.checker.ValidationError, onnx.shape_inference.InferenceError):
        return False  # (an attribute later opsets moved to an input, a removed op, a function op's output shape)
    return True


ORT_LACKS_AT_NEWEST_OPSET = {"Swish"}  # (onnxruntime's Swish kernel is registered for opset 24 only: run there)
RENAMED_SINCE = {"grid_sample_bicubic_reflection"}  # (opset 20 renamed bicubic cubic; the checker lets it pass)
NEWEST_OPSET_CASES = [name for name in sorted(CASES) if CASES[name][0] not in ORT_LACKS_AT_NEWEST_OPSET
                      and name not in RENAMED_SINCE and _valid_at_newest_opset(name)]


@pytest.mark.parametrize("name", NEWEST_OPSET_CASES)
def test_op_matches_onnxruntime_at_the_newest_supported_opset(name):
    assert_matches_ort(case_model(name, MAX_OPSET), tol=1e-5)


def test_every_op_of_the_cases_is_run_at_the_newest_opset_unless_removed_there():
    removed = {op for op, *_ in CASES.values() if onnx.defs.get_schema(op, MAX_OPSET).deprecated}
    assert removed == {"Upsample"}
    untested = {op for op, *_ in CASES.values()} - removed - {CASES[name][0] for name in NEWEST_OPSET_CASES}
    # (GroupNormalization, a function op: onnx's full check infers no output shape)
    assert untested == {"GroupNormalization"} | ORT_LACKS_AT_NEWEST_OPSET


@pytest.mark.parametrize("name", sorted(CHAINS) + sorted(BOOLEAN))
def test_chain_matches_onnxruntime(name):
    model = {**CHAINS, **BOOLEAN}[name]()
    assert_matches_ort(model, chain_feeds(model), tol=1e-6)


def chain_feeds(model):
    """Random feeds of a chain's inputs, 5x a normal's spread, with some x == y pairs."""
    rng = np.random.default_rng(3)
    feeds = {i.name: (rng.standard_normal([d.dim_value for d in i.type.tensor_type.shape.dim]) * 5).astype(np.float32)
             for i in model.graph.input}
    if "y" in feeds:
        feeds["y"][0] = feeds["x"][0]
    return feeds


def test_shape_arithmetic_folds():
    assert [n.op for n in ev.load_model(expand_by_where()).bind().nodes] == ["Expand"]
    assert [n.op for n in ev.load_model(plus_range()).bind().nodes] == ["Add"]


def test_x_times_its_sigmoid_imports_as_one_swish_unless_the_gate_is_read_elsewhere():
    assert [n.op for n in ev.load_model(silu()()).bind().nodes] == ["Conv", "Swish"]
    assert [n.op for n in ev.load_model(silu(shared=True)()).bind().nodes] == ["Conv", "Sigmoid", "Mul", "Add"]


def test_round_takes_halves_to_even():
    halves = np.array([[-2.5, -1.5, -0.5, 0.5, 1.5, 2.5, 0.49999997, -3.5000002]], np.float32)
    assert_matches_ort(one_node_model("Round", [halves.shape]), {"in0": halves}, tol=0)


def test_symbolic_dims_bind_per_feed_shape():
    model = one_node_model("Relu", [("N", 3, "H", "W")])
    sess = ev.InferenceSession(model)
    for shape in [(1, 3, 5, 7), (2, 3, 1, 1)]:
        x = np.random.default_rng(0).standard_normal(shape).astype(np.float32)
        np.testing.assert_array_equal(sess.run(None, {"in0": x})[0], np.maximum(x, 0))


class _ModernBlock(torch.nn.Module):
    """What a current CNN exports beyond a ReLU stack: Mish, a depthwise 7x7 and a channels-last LayerNorm
    (ConvNeXt), GELU, GroupNorm, a channel max expanded back (CBAM)."""

    def __init__(self):
        super().__init__()
        nn = torch.nn
        self.stem, self.head = nn.Conv2d(2, 16, 3, padding=1), nn.Conv2d(16, 2, 3, padding=1)
        self.depthwise = nn.Conv2d(16, 16, 7, padding=3, groups=16)
        self.expand, self.project = nn.Conv2d(16, 32, 1), nn.Conv2d(32, 16, 1)
        self.norm = nn.GroupNorm(4, 16)

    def forward(self, x):
        F = torch.nn.functional
        x = F.mish(self.stem(x))
        y = F.layer_norm(self.depthwise(x).permute(0, 2, 3, 1), (16,)).permute(0, 3, 1, 2)
        x = self.norm(x + self.project(F.gelu(self.expand(y))))
        return self.head(x * torch.sigmoid(x.amax(dim=1, keepdim=True)).expand_as(x))


@pytest.mark.parametrize("opset", [13, 20])
def test_a_torch_export_of_a_modern_block_matches_densely_and_incrementally(opset, tmp_path):
    """Erf (opset 13's GELU) or Gelu, LayerNormalization (17 on) or its Pow/Sqrt form, ReduceMax, Expand."""
    torch.manual_seed(0)
    path = tmp_path / "block.onnx"
    with torch.no_grad():
        torch.onnx.export(_ModernBlock().eval(), torch.randn(1, 2, 12, 20), str(path), opset_version=opset,
                          dynamo=False, input_names=["x"], output_names=["y"], dynamic_axes={"x": {2: "H", 3: "W"}})
    shapes = {"x": (1, 2, 13, 21)}
    assert_matches_ort(str(path), shapes=shapes, tol=1e-5)
    model = ev.load_model(str(path))
    session = IncrementalSession(model, shapes, threshold=0.0, refresh_every=1000)
    rows = validate(session, random_walk(shapes, 4, 0.2, seed=1))
    assert max(r["rel_l2"] for r in rows) <= 1e-5, rows


class _MobileBlock(torch.nn.Module):
    """MobileNetV2/V3 and EfficientNet parts: an inverted residual with ReLU6, a depthwise conv with HardSwish,
    squeeze-and-excitation (global pool, ReLU, HardSigmoid, the channel gate multiplied in) and SiLU, then a
    GRU over the pooled features of a 3-step clip (a recurrent head)."""

    def __init__(self):
        super().__init__()
        nn = torch.nn
        self.expand, self.depthwise = nn.Conv2d(2, 12, 1), nn.Conv2d(12, 12, 3, padding=1, groups=12)
        self.squeeze, self.excite = nn.Conv2d(12, 4, 1), nn.Conv2d(4, 12, 1)
        self.project, self.head = nn.Conv2d(12, 2, 1), nn.GRU(2, 3)

    def forward(self, x):
        F = torch.nn.functional
        y = F.hardswish(self.depthwise(F.relu6(self.expand(x))))
        gate = F.hardsigmoid(self.excite(F.relu(self.squeeze(F.adaptive_avg_pool2d(y, 1)))))
        y = x + self.project(F.silu(y * gate))
        features = y.mean(dim=(2, 3)).reshape(3, 1, 2)  # (the batch of 3 as a clip's steps)
        return y, self.head(features)[0]


@pytest.mark.parametrize("opset", [13, 17])
@pytest.mark.parametrize("executor", ["numpy", "triton"])
def test_a_torch_export_of_a_mobile_block_matches_densely_and_incrementally(opset, executor, tmp_path):
    """Clip(0, 6) and HardSwish (opset 14 on; before, its Add/Clip/Div/Mul form), HardSigmoid, a Mul of a
    (N, C, H, W) map by a (N, C, 1, 1) gate, SiLU fused into Swish, and an ONNX GRU."""
    torch.manual_seed(0)
    path = tmp_path / "mobile.onnx"
    with torch.no_grad():
        torch.onnx.export(_MobileBlock().eval(), torch.randn(3, 2, 12, 20) * 3, str(path), opset_version=opset,
                          dynamo=False, input_names=["x"], output_names=["y", "h"])
    ops = {n.op_type for n in onnx.load(path).graph.node}
    assert {"Clip", "HardSigmoid", "GRU"} <= ops and ("HardSwish" in ops) == (opset >= 14)
    assert_matches_ort(str(path), tol=1e-5)
    shapes = {"x": (3, 2, 12, 20)}
    session = IncrementalSession(ev.load_model(str(path)), shapes, threshold=0.0, refresh_every=1000, executor=executor)
    rows = validate(session, random_walk(shapes, 3, 0.2, seed=2))
    assert max(r["rel_l2"] for r in rows) <= 1e-5, rows


class _AttentionBlock(torch.nn.Module):
    """A hybrid CNN-transformer stage (RVT's kind): conv features, LayerNorm, multi-head self-attention over the
    pixels by scaled_dot_product_attention, a transposed conv and a bilinear resize."""

    def __init__(self):
        super().__init__()
        nn = torch.nn
        self.conv, self.qkv, self.norm = nn.Conv2d(2, 8, 3, padding=1), nn.Linear(8, 24), nn.LayerNorm(8)
        self.up = nn.ConvTranspose2d(8, 4, 2, stride=2)

    def forward(self, x):
        F = torch.nn.functional
        y = F.relu(self.conv(x))
        n, c, h, w = y.shape
        q, k, v = self.qkv(self.norm(y.flatten(2).transpose(1, 2))).reshape(n, h * w, 3, 2, 4).permute(2, 0, 3, 1, 4)
        y = y + F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(n, h * w, c).transpose(1, 2).reshape(
            n, c, h, w)
        return F.interpolate(self.up(y), scale_factor=0.5, mode="bilinear", align_corners=False)


@pytest.mark.parametrize("block, opset", [(_MobileBlock, 18), (_AttentionBlock, 18), (_AttentionBlock, 23)])
def test_torchs_default_exporter_writes_what_evconv_runs(block, opset, tmp_path):
    """torch.onnx.export's torch.export-based exporter (the default since torch 2.9), dynamic spatial sizes:
    from opset 23 scaled_dot_product_attention becomes one Attention op. Densely against onnxruntime and
    incrementally on the NumPy executor, at a size other than the exported one."""
    torch.manual_seed(0)
    path, shape = tmp_path / "dynamo.onnx", (3, 2, 6, 8)
    size = {2: torch.export.Dim("H", min=2, max=64), 3: torch.export.Dim("W", min=2, max=64)}
    with torch.no_grad():
        torch.onnx.export(block().eval(), (torch.randn(*shape),), str(path), dynamo=True, opset_version=opset,
                          input_names=["x"], dynamic_shapes={"x": size} if block is _AttentionBlock else None)
    assert ("Attention" in {n.op_type for n in onnx.load(path).graph.node}) == (opset >= 23)
    shapes = {"x": (3, 2, 8, 10) if block is _AttentionBlock else shape}
    assert_matches_ort(str(path), shapes=shapes, tol=1e-5)
    session = IncrementalSession(ev.load_model(str(path)), shapes, threshold=0.0, refresh_every=1000)
    rows = validate(session, random_walk(shapes, 3, 0.2, seed=4))
    assert max(r["rel_l2"] for r in rows) <= 1e-5, rows


@pytest.mark.parametrize("executor, form", [("numpy", "QDQ"), ("triton", "QDQ"), ("numpy", "QOperator"),
                                            ("triton", "QOperator")])
def test_a_model_quantized_by_onnxruntime_matches_densely_and_incrementally(executor, form, tmp_path):
    """The modern block through onnxruntime's quantize_static (uint8 activations, int8 weights per channel): QDQ,
    or the operator form (QLinearConv; its convs only, as the other ops' are com.microsoft's), whose lowered
    values onnxruntime lacks, so the refresh runs on the NumPy executor."""
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

    class Calibration(CalibrationDataReader):
        def __init__(self):
            rng = np.random.default_rng(0)
            self.feeds = iter([{"x": rng.standard_normal((1, 2, 12, 20)).astype(np.float32)} for _ in range(4)])

        def get_next(self):
            return next(self.feeds, None)

    torch.manual_seed(0)
    with torch.no_grad():
        torch.onnx.export(_ModernBlock().eval(), torch.randn(1, 2, 12, 20), str(tmp_path / "block.onnx"),
                          opset_version=13, dynamo=False, input_names=["x"], output_names=["y"])
    quantize_static(str(tmp_path / "block.onnx"), str(tmp_path / "q.onnx"), Calibration(), per_channel=True,
                    quant_format=getattr(QuantFormat, form), activation_type=QuantType.QUInt8,
                    weight_type=QuantType.QInt8, op_types_to_quantize=["Conv", "MatMul"] if form == "QOperator" else None)
    ops = {n.op_type for n in onnx.load(tmp_path / "q.onnx").graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} | ({"QLinearConv"} if form == "QOperator" else set()) <= ops
    assert_matches_ort(str(tmp_path / "q.onnx"), tol=1e-6)
    shapes = {"x": (1, 2, 12, 20)}
    session = IncrementalSession(ev.load_model(str(tmp_path / "q.onnx")), shapes, threshold=0.0, refresh_every=1000,
                                 executor=executor)
    assert session.refresh_with == ("numpy" if form == "QOperator" else "onnxruntime")
    rows = validate(session, random_walk(shapes, 4, 0.2, seed=1))
    assert max(r["rel_l2"] for r in rows) <= 1e-5, rows
