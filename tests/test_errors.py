"""Every bad input gets its own exception class and a one-line message that says what was expected."""
from __future__ import annotations

import numpy as np
import onnx
import pytest
from onnx import helper

import evconv as ev
from evconv import errors

from .helpers import one_node_model


def _one_line(exc):
    assert "\n" not in str(exc)
    return str(exc)


def test_unsupported_op_names_node_op_opset_and_supported_list():
    model = one_node_model("Det", [(2, 3, 3)], opset=13)
    with pytest.raises(errors.UnsupportedOpError) as info:
        ev.load_model(model)
    msg = _one_line(info.value)
    assert "'the_det'" in msg and "Det" in msg and "opset 13" in msg and "Conv" in msg and "Relu" in msg


def test_unsupported_attribute_value_names_the_node():
    model = one_node_model("Resize", [(1, 1, 4, 4), None, np.array([1, 1, 2, 2], np.float32)],
                           dict(mode="linear", coordinate_transformation_mode="tf_half_pixel_for_nearest"))
    with pytest.raises(errors.UnsupportedOpError,
                       match="the_resize.*coordinate_transformation_mode 'tf_half_pixel_for_nearest'.*half_pixel, "):
        ev.InferenceSession(model)


def test_a_range_of_the_streams_values_names_its_input():
    model = one_node_model("Range", [np.array(0, np.float32), (), np.array(1, np.float32)])
    with pytest.raises(errors.UnsupportedOpError, match="the_range.*input 1 .*limit.* must be a constant"):
        ev.InferenceSession(model)


def test_not_onnx(tmp_path):
    path = tmp_path / "notes.onnx"
    path.write_text("this is not a model\n" * 20)
    with pytest.raises(errors.ModelLoadError, match="not a readable ONNX model|no graph nodes"):
        ev.load_model(path)


def test_missing_file(tmp_path):
    with pytest.raises(errors.ModelLoadError, match="no such file"):
        ev.load_model(tmp_path / "absent.onnx")


def test_truncated_file(tmp_path):
    data = one_node_model("Conv", [(1, 3, 8, 8), np.ones((4, 3, 3, 3), np.float32)]).SerializeToString()
    path = tmp_path / "cut.onnx"
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(errors.ModelLoadError):
        ev.load_model(path)


def test_missing_initializer_names_node_and_value():
    node = helper.make_node("Conv", ["x", "weights"], ["y"], name="conv1")
    graph = helper.make_graph([node], "g", [helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1, 3, 5, 5])],
                              [helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [1, 4, 3, 3])])
    with pytest.raises(errors.UndefinedValueError) as info:
        ev.load_model(helper.make_model(graph))
    assert "'conv1'" in _one_line(info.value) and "'weights'" in str(info.value)


def test_cycle_names_the_nodes():
    nodes = [helper.make_node("Relu", ["b"], ["a"], name="first"), helper.make_node("Relu", ["a"], ["b"], name="second")]
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1])],
                              [helper.make_tensor_value_info("b", onnx.TensorProto.FLOAT, [1])])
    with pytest.raises(errors.GraphCycleError, match="cycle.*'first'.*'second'"):
        ev.load_model(helper.make_model(graph))


def test_unsorted_nodes_are_ordered():
    nodes = [helper.make_node("Relu", ["a"], ["b"], name="second"), helper.make_node("Neg", ["x"], ["a"], name="first")]
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [2])],
                              [helper.make_tensor_value_info("b", onnx.TensorProto.FLOAT, [2])])
    sess = ev.InferenceSession(helper.make_model(graph, opset_imports=[helper.make_opsetid('', 13)]))
    np.testing.assert_array_equal(sess.run(None, {"x": np.array([1.0, -2.0], np.float32)})[0], [0.0, 2.0])


@pytest.fixture
def relu_session():
    return ev.InferenceSession(one_node_model("Relu", [(1, 3, 4, 4)]))


def test_feed_with_wrong_name(relu_session):
    with pytest.raises(errors.FeedNameError, match="unknown: \\['x'\\].*missing: \\['in0'\\]"):
        relu_session.run(None, {"x": np.zeros((1, 3, 4, 4), np.float32)})


def test_feed_with_wrong_shape(relu_session):
    with pytest.raises(errors.FeedShapeError, match="'in0' expects shape \\[1, 3, 4, 4\\], got \\[1, 3, 4, 5\\]"):
        relu_session.run(None, {"in0": np.zeros((1, 3, 4, 5), np.float32)})


def test_feed_with_wrong_dtype(relu_session):
    with pytest.raises(errors.FeedDtypeError, match="'in0' expects dtype float32, got float64"):
        relu_session.run(None, {"in0": np.zeros((1, 3, 4, 4))})


def test_unknown_output_name(relu_session):
    with pytest.raises(errors.FeedNameError, match="unknown output"):
        relu_session.run(["nope"], {"in0": np.zeros((1, 3, 4, 4), np.float32)})


def test_symbolic_dims_without_a_shape():
    model = ev.load_model(one_node_model("Relu", [(1, 3, "H", "W")]))
    with pytest.raises(errors.SymbolicDimsError, match="input 'in0' has symbolic dims \\[1, 3, H, W\\]") as caught:
        model.bind()
    assert "--" not in str(caught.value)  # the library names no CLI flag; the CLI adds the hint (test_cli)


def test_bound_shape_contradicting_a_static_dim():
    model = ev.load_model(one_node_model("Relu", [(1, 3, "H", "W")]))
    with pytest.raises(errors.ShapeError, match="expects shape \\[1, 3, H, W\\], got \\[1, 4, 5, 5\\]"):
        model.bind({"in0": (1, 4, 5, 5)})


def test_rebatching_refuses_a_fixed_batch_and_a_graph_that_fixes_it_inside():
    with pytest.raises(errors.ShapeError, match="input 'in0' fixes its batch to 3"):
        ev.load_model(one_node_model("Relu", [(3, 4, 5, 5)])).rebatched(2)
    assert ev.load_model(one_node_model("Relu", [(3, 4, 5, 5)])).rebatched(3).inputs[0].shape == (3, 4, 5, 5)
    with pytest.raises(errors.ShapeError, match="batch 0: a number of streams"):
        ev.load_model(one_node_model("Relu", [(1, 4, 5, 5)])).rebatched(0)
    flattened = one_node_model("Reshape", [(1, 4, 5, 5), np.array([1, -1], np.int64)])  # mixes the rows
    with pytest.raises(errors.ShapeError, match="output 'out0' has leading dim 1, not the batch 2.*'the_reshape'"):
        ev.load_model(flattened).rebatched(2).bind()
    kept = one_node_model("Reshape", [(1, 4, 5, 5), np.array([-1, 100], np.int64)])
    assert ev.load_model(kept).rebatched(2).bind().values["out0"].shape == (2, 100)


def test_graph_outputs_without_shapes_load_as_onnxruntime_loads_them():
    """Exporters may leave graph outputs untyped in shape; onnx's checker alone would reject them."""
    graph = helper.make_graph([helper.make_node("Relu", ["x"], ["y"])], "g",
                              [helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, ["N", 3, 4, 4])],
                              [helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, None)])
    model = ev.load_model(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)]))
    x = np.random.default_rng(0).standard_normal((2, 3, 4, 4)).astype(np.float32)
    np.testing.assert_array_equal(ev.InferenceSession(model).run(None, {"x": x})[0], np.maximum(x, 0))
    assert ev.compare_with_onnxruntime(model, {"x": x})["worst_rel_l2"] == 0


def test_shared_symbolic_dims_bind_across_inputs():
    """Giving one input's shape binds its symbols in every other input (a recurrent state follows the frame)."""
    graph = helper.make_graph([helper.make_node("Add", ["a", "b"], ["c"])], "g",
                              [helper.make_tensor_value_info(n, onnx.TensorProto.FLOAT, [1, 2, "H", "W"]) for n in "ab"],
                              [helper.make_tensor_value_info("c", onnx.TensorProto.FLOAT, [1, 2, "H", "W"])])
    model = ev.load_model(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)]))
    assert model.input_shapes({"a": (1, 2, 5, 7)}) == {"a": (1, 2, 5, 7), "b": (1, 2, 5, 7)}
    with pytest.raises(errors.ShapeError, match="expects shape"):
        model.input_shapes({"a": (1, 3, 5, 7)})


def test_opset_newer_than_supported_or_than_the_installed_onnx_knows(monkeypatch):
    model = one_node_model("Relu", [(2, 2)], opset=22)
    assert ev.load_model(model).opset == 22
    model.opset_import[0].version = 29
    with pytest.raises(errors.ModelLoadError, match="opset 29 is newer than the newest supported \\(28\\)"):
        ev.load_model(model)
    model.opset_import[0].version = 22
    monkeypatch.setattr(onnx.defs, "onnx_opset_version", lambda: 21)
    with pytest.raises(errors.ModelLoadError, match="opset 22 is newer than the installed onnx .* knows \\(21\\)"):
        ev.load_model(model)


@pytest.mark.parametrize("to", [onnx.TensorProto.BFLOAT16, onnx.TensorProto.FLOAT8E4M3FN, onnx.TensorProto.STRING])
def test_a_cast_to_a_type_numpy_and_torch_lack_is_refused_by_name(to):
    with pytest.raises(errors.UnsupportedOpError, match=f"the_cast.*casts to {onnx.TensorProto.DataType.Name(to)}"):
        ev.InferenceSession(one_node_model("Cast", [(2, 2)], dict(to=to), opset=21, output_type=to))


def test_all_errors_share_the_base_class():
    for cls in (errors.ModelLoadError, errors.UnsupportedOpError, errors.GraphError, errors.ShapeError, errors.FeedError):
        assert issubclass(cls, errors.EvconvError)


def test_non_finite_feeds_are_refused_with_where():
    model = ev.load_model(one_node_model("Relu", [(1, 3, 4, 4)]))
    x = np.zeros((1, 3, 4, 4), np.float32)
    x[0, 1, 2, 3], x[0, 2, 0, 0] = np.nan, np.inf
    with pytest.raises(errors.FeedValueError, match=r"'in0' holds 1 NaN and 1 Inf values \(the first at \(0, 1, 2, 3\)\)"):
        ev.InferenceSession(model).run(None, {"in0": x})
    session = ev.IncrementalSession(model, threshold=0.0)
    session.step({"in0": np.zeros_like(x)})
    with pytest.raises(errors.FeedValueError):
        session.step({"in0": x})
    with pytest.raises(errors.FeedValueError, match="increment"):
        session.step_increment({"in0": x})


def test_negative_thresholds_and_refresh_periods_are_refused():
    model = ev.load_model(one_node_model("Conv", [(1, 3, 4, 4), np.ones((2, 3, 3, 3), np.float32)]))
    with pytest.raises(errors.GraphError, match=">= 0"):
        ev.IncrementalSession(model, threshold=-1)
    with pytest.raises(errors.GraphError, match="refresh_every -5"):
        ev.IncrementalSession(model, refresh_every=-5)


def test_device_auto_decides_without_torch_where_no_gpu_driver_is(monkeypatch):
    """"auto" is "cpu" at once where no NVIDIA device file exists (importing torch costs seconds); where one
    exists torch decides; "cuda" without a GPU is refused by name; unknown devices list the known ones."""
    import torch

    from evconv import executors

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(executors, "_gpu_driver_present", lambda: False)
    assert executors.resolve_device("auto") == "cpu"
    monkeypatch.setattr(executors, "_gpu_driver_present", lambda: True)
    assert executors.resolve_device("auto") == "cuda"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert executors.resolve_device("auto") == "cpu"
    with pytest.raises(ev.EvconvError, match="device 'cuda': no CUDA GPU is visible"):
        executors.resolve_device("cuda")
    with pytest.raises(ev.EvconvError, match="devices are auto, cpu and cuda"):
        executors.resolve_device("tpu")


def test_the_tools_report_bad_input_in_one_line(tmp_path, capsys):
    """`python -m evconv.tools.NAME` (run_tool): evconv's errors as one line and exit status 2, as the CLI
    gives them; the tool's main still raises them to a caller."""
    from evconv.tools import run_tool
    from evconv.tools.default_model import build_default_model
    from evconv.tools.sweep import main

    path = tmp_path / "default.onnx"
    onnx.save(build_default_model(), path)
    argv = [str(path), "--events", "synthetic", "--encoding", "voxel:5,count", "--out", str(tmp_path / "out")]
    assert run_tool(lambda: main(argv)) == 2
    assert capsys.readouterr().err == ("evconv: error: --encoding 'voxel:5,count' is not NAME[:BINS]; "
                                       "e.g. voxel:5 or count\n")
    with pytest.raises(errors.StreamError):
        main(argv)


@pytest.mark.parametrize("scale, zero_point, attrs, match", [
    (np.float32(0.1), np.array(0, dtype=onnx.helper.tensor_dtype_to_np_dtype(onnx.TensorProto.FLOAT8E4M3FN)), {},
     "the_quantizelinear.*quantizes to float8_e4m3fn; supported: int8"),
    (np.array([0.1, 0.2], np.float32), np.zeros(2, np.int8), {}, r"scale has shape \(2,\); expected \(3,\), one per index of axis 1"),
    (np.float64(0.1), np.int8(0), {}, "its scale is float64; supported: float32"),
    (np.array([0.1, 0.2, 0.3], np.float32), np.zeros(3, np.int8), dict(axis=4), "axis 4 is out of range for its input of shape"),
])
def test_a_quantization_evconv_cannot_follow_is_refused_naming_the_node(scale, zero_point, attrs, match):
    model = one_node_model("QuantizeLinear", [(2, 3, 4, 5), np.asarray(scale), np.asarray(zero_point)], attrs, opset=19,
                           output_type=onnx.helper.np_dtype_to_tensor_dtype(np.asarray(zero_point).dtype))
    with pytest.raises(errors.UnsupportedOpError, match=match):
        ev.InferenceSession(model)


@pytest.mark.parametrize("shapes, attrs, opset, match", [
    ([(1, 2, 3, 4, 5), (1, 2, 3, 4, 3)], {}, 20, r"input of rank 5 and grid of shape \(1, 2, 3, 4, 3\); supported: "
                                                 r"spatial inputs \(N, C, H, W\)"),
    ([(1, 2, 3, 4), (1, 2, 3, 2)], dict(mode="bilinear"), 20, "mode 'bilinear'; supported: linear, nearest, cubic"),
    ([(1, 2, 3, 4), (1, 2, 3, 2)], dict(mode="cubic"), 16, "mode 'cubic'; supported: bilinear, nearest, bicubic"),
    ([(1, 2, 3, 4), (1, 2, 3, 2)], dict(padding_mode="wrap"), 20, "padding_mode 'wrap'; supported: zeros, border"),
])
def test_a_grid_sample_evconv_cannot_run_is_refused_naming_the_node(shapes, attrs, opset, match):
    with pytest.raises(errors.UnsupportedOpError, match=f"the_gridsample.*{match}"):
        ev.InferenceSession(one_node_model("GridSample", shapes, attrs, opset=opset))


@pytest.mark.parametrize("op, inputs, attrs, match", [
    ("Mod", [(2, 5), np.float32(2)], {}, "fmod=0 on floating-point inputs"),
    ("LpNormalization", [(2, 5)], dict(p=3), "p 3; supported: 1, 2"),
    ("ScatterElements", [(2, 5), np.zeros((2, 5), np.int64), (2, 5)], dict(reduction="mean"),
     "reduction 'mean'; supported: none, add, mul, max, min"),
])
def test_an_attribute_evconv_cannot_follow_is_refused_naming_the_node(op, inputs, attrs, match):
    model = one_node_model(op, [np.asarray(i) if isinstance(i, np.floating) else i for i in inputs], attrs, opset=18)
    with pytest.raises(errors.UnsupportedOpError, match=f"the_{op.lower()}.*{match}"):
        ev.InferenceSession(model)


@pytest.mark.parametrize("attrs, lens, match", [
    (dict(layout=1), None, "layout 1 \\(batch first\\): onnxruntime, the reference, has no kernel for it"),
    (dict(activations=["Affine", "Tanh"]), None, r"activations \['Affine'\] with their alpha and beta; supported: Sigmoid"),
    ({}, np.array([3, 2], np.int32), r"sequence_lens \[3, 2\]; supported: every sequence its full length 3"),
])
def test_a_recurrent_op_evconv_cannot_follow_is_refused_naming_the_node(attrs, lens, match):
    weights = [np.zeros((1, 6, 4), np.float32), np.zeros((1, 6, 2), np.float32), None]
    model = one_node_model("GRU", [(3, 2, 4)] + weights + ([lens] if lens is not None else []), dict(hidden_size=2, **attrs),
                           opset=14, n_outputs=2)
    with pytest.raises(errors.UnsupportedOpError, match=f"the_gru.*{match}"):
        ev.InferenceSession(model)


def test_column_major_max_pool_indices_are_refused_naming_the_node():
    node = helper.make_node("MaxPool", ["x"], ["y", "where"], name="the_maxpool", kernel_shape=[2, 2], storage_order=1)
    graph = helper.make_graph([node], "pool", [helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1, 2, 4, 4])],
                              [helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, None),
                               helper.make_tensor_value_info("where", onnx.TensorProto.INT64, None)])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 12)], ir_version=8)
    with pytest.raises(errors.UnsupportedOpError, match="the_maxpool.*storage_order 1 \\(column-major Indices\\)"):
        ev.InferenceSession(model)


def test_a_deform_conv_other_than_2d_is_refused_naming_the_node():
    model = one_node_model("DeformConv", [(1, 4, 7), np.zeros((6, 4, 3), np.float32), (1, 6, 7)], dict(pads=[1, 1]),
                           opset=19)
    with pytest.raises(errors.UnsupportedOpError, match=r"the_deformconv.*weights of shape \(6, 4, 3\); supported: 2-D"):
        ev.InferenceSession(model)


@pytest.mark.parametrize("inputs, attrs, n_outputs, match", [
    ([(1, 2, 3, 4)] * 3 + [None, (1, 2, 2, 4), (1, 2, 2, 4)], {}, 3, "past_key, past_value, nonpad_kv_seqlen, present_key"),
    ([(1, 2, 3, 4)] * 3, dict(softmax_precision=10), 1, "softmax_precision 10; supported: 1 \\(FLOAT\\)"),
    ([(1, 2, 3, 4)] * 3 + [np.zeros((3, 2), np.float32)], {}, 1, r"an attn_mask of shape \(3, 2\) shorter than the keys"),
])
def test_an_attention_evconv_cannot_run_is_refused_naming_the_node(inputs, attrs, n_outputs, match):
    with pytest.raises(errors.UnsupportedOpError, match=f"the_attention.*{match}"):
        ev.InferenceSession(one_node_model("Attention", inputs, attrs, opset=23, n_outputs=n_outputs))


def test_an_antialiased_align_corners_resize_is_refused_naming_the_node():
    model = one_node_model("Resize", [(1, 1, 8, 8), None, np.array([1, 1, 0.5, 0.5], np.float32)],
                           dict(mode="linear", antialias=1, coordinate_transformation_mode="align_corners"), opset=18)
    with pytest.raises(errors.UnsupportedOpError, match="the_resize.*antialias=1 with align_corners"):
        ev.InferenceSession(model)


def test_a_float64_model_is_refused_by_the_triton_executor_naming_a_value(monkeypatch):
    """A float64 model runs on the NumPy executor; the Triton kernels take float32, and say so before any
    kernel sees a float64 tensor."""
    from evconv.incremental import IncrementalSession
    monkeypatch.setenv("TRITON_INTERPRET", "1")
    weights = np.full((4, 2, 3, 3), 0.1, np.float64)
    graph = helper.make_graph([helper.make_node("Conv", ["x", "w"], ["y"], pads=[1, 1, 1, 1])], "double",
                              [helper.make_tensor_value_info("x", onnx.TensorProto.DOUBLE, [1, 2, 8, 8])],
                              [helper.make_tensor_value_info("y", onnx.TensorProto.DOUBLE, [1, 4, 8, 8])],
                              [onnx.numpy_helper.from_array(weights, "w")])
    model = ev.load_model(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)], ir_version=8))
    session = IncrementalSession(model, threshold=0.0, executor="numpy", refresh_with="numpy")  # (no float64 conv in ORT)
    assert session.step({"x": np.ones((1, 2, 8, 8))})
    with pytest.raises(errors.EvconvError, match="the Triton executor runs float32 inputs and convs.*'x' is float64: "
                                                 "run this model on the NumPy executor"):
        IncrementalSession(model, threshold=0.0, executor="triton", device="cpu")
