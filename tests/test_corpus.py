"""The bad-input corpus: what a user gets wrong, run through the CLI as they would. Every case must end
with exit 2 and one line on stderr that starts `evconv: error:` and names the problem: no traceback, and
never a silent result. Files are made in a temporary folder (truncated fixtures are cut from copies)."""
from __future__ import annotations

import numpy as np
import pytest
from onnx import TensorProto, helper, numpy_helper

from .helpers import FIXTURES, one_node_model
from .test_cli import evconv


def _write(path, data: bytes):
    path.write_bytes(data)
    return str(path)


def _npz(path, t, x, y, p, size=4):
    np.savez(path, t=np.array(t), x=np.array(x, np.uint16), y=np.array(y, np.uint16), p=np.array(p, np.uint8),
             width=size, height=size)
    return str(path)


def _cut(tmp, relative: str, keep: int):
    source = FIXTURES / relative
    if not source.exists():
        pytest.skip(f"fixture {relative} is absent")
    return _write(tmp / f"cut{source.suffix}", source.read_bytes()[:keep])


def _conv(tmp, name="conv.onnx", weights_as_input=False):
    weight = np.ones((4, 2, 3, 3), np.float32)
    inputs = [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 2, "H", "W"])]
    inits = [numpy_helper.from_array(weight, "w")]
    if weights_as_input:
        inputs.append(helper.make_tensor_value_info("w", TensorProto.FLOAT, list(weight.shape)))
        inits = []
    graph = helper.make_graph([helper.make_node("Conv", ["x", "w"], ["y"], name="conv", pads=[1, 1, 1, 1])], "g", inputs,
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    return _write(tmp / name, model.SerializeToString())


def _custom_op(tmp):
    graph = helper.make_graph([helper.make_node("FancyOp", ["x"], ["y"], name="fancy", domain="com.example")], "g",
                              [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 2, 4, 4])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 2, 4, 4])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13), helper.make_opsetid("com.example", 1)])
    return _write(tmp / "custom.onnx", model.SerializeToString())


def _feeds(tmp, **arrays):
    np.savez(tmp / "feeds.npz", **arrays)
    return str(tmp / "feeds.npz")


def _relu(tmp):
    return _write(tmp / "relu.onnx", one_node_model("Relu", [(1, 3, 4, 4)]).SerializeToString())


def _fixed(tmp, shape, dtype=TensorProto.FLOAT):
    """A Relu model of a fixed input shape and type (the synthetic scene is 1 x C x 96 x 128)."""
    model = one_node_model("Relu", [shape])
    model.graph.input[0].type.tensor_type.elem_type = dtype
    return _write(tmp / "fixed.onnx", model.SerializeToString())


def _external_data_lost(tmp):
    import onnx

    model = onnx.load(_conv(tmp))
    onnx.save_model(model, str(tmp / "external.onnx"), save_as_external_data=True, location="external.data",
                    size_threshold=0)
    (tmp / "external.data").unlink()
    return str(tmp / "external.onnx")


def _unnamed_state(tmp):
    """A state input whose name no output repeats (torch's names of an export without names)."""
    x, h = (helper.make_tensor_value_info(n, TensorProto.FLOAT, [1, 2, 96, 128]) for n in ("x", "onnx::Add_1"))
    graph = helper.make_graph([helper.make_node("Add", ["x", "onnx::Add_1"], ["7"])], "g", [x, h],
                              [helper.make_tensor_value_info("7", TensorProto.FLOAT, [1, 2, 96, 128])])
    return _write(tmp / "unnamed.onnx", helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
                  .SerializeToString())


def _calibration(tmp):
    (tmp / "cal.json").write_text("{}")
    return str(tmp / "cal.json")


STREAM = ["--steps", "2"]
NAN = np.full((1, 3, 4, 4), np.nan, np.float32)
INF = np.where(np.eye(4, dtype=bool), np.inf, 0).astype(np.float32)[None, None].repeat(3, 1)

# id: (arguments, given the temporary folder; what the message must say)
CORPUS = {
    # models
    "missing model": (lambda t: ["inspect", str(t / "missing.onnx")], "no such file"),
    "folder as model": (lambda t: ["inspect", str(t)], "is a folder, not an .onnx file"),
    "empty model": (lambda t: ["inspect", _write(t / "empty.onnx", b"")], "not an ONNX model, or truncated"),
    "garbage model": (lambda t: ["inspect", _write(t / "junk.onnx", b"\x00\xffjunk" * 40)], "not a readable ONNX model"),
    "truncated model": (lambda t: ["inspect", _cut(t, "models/firenet/firenet_1000.onnx", 5000)], "not a readable ONNX model"),
    "external data lost": (lambda t: ["inspect", _external_data_lost(t)], "keep the data file(s) beside the .onnx"),
    "unsupported op": (lambda t: ["compare", _custom_op(t)], "node 'fancy'"),
    "weights as an input": (lambda t: ["compare", _conv(t, weights_as_input=True), "--shape", "x=1x2x8x8"],
                            "must be a constant"),
    # shapes
    "symbolic dims": (lambda t: ["compare", _conv(t)], "e.g. --shape x=1x2x128x128"),
    "shape syntax": (lambda t: ["compare", _conv(t), "--shape", "x:1x2"], "is not NAME=D1xD2x..."),
    "zero dim": (lambda t: ["compare", _conv(t), "--shape", "x=1x2x0x64"], "every dim must be a whole number >= 1"),
    "huge shape": (lambda t: ["compare", _conv(t), "--shape", "x=1x2x300000x300000"], "GiB, more than this machine's"),
    "shape of no input": (lambda t: ["compare", _conv(t), "--shape", "y=1x2x8x8"], "unknown input(s) ['y']"),
    "shape against a static dim": (lambda t: ["compare", _conv(t), "--shape", "x=1x3x8x8"], "expects shape [1, 2, H, W]"),
    # feeds
    "feeds not npz": (lambda t: ["compare", _relu(t), "--inputs", _write(t / "f.npz", b"junk")], "not a readable .npz"),
    "feed name": (lambda t: ["compare", _relu(t), "--inputs", _feeds(t, x=np.zeros((1, 3, 4, 4), np.float32))], "in0"),
    "feed shape": (lambda t: ["compare", _relu(t), "--inputs", _feeds(t, in0=np.zeros((1, 3, 5, 4), np.float32))],
                   "expects"),
    "feed dtype": (lambda t: ["compare", _relu(t), "--inputs", _feeds(t, in0=np.zeros((1, 3, 4, 4), np.int32))], "int32"),
    "NaN feed": (lambda t: ["compare", _relu(t), "--inputs", _feeds(t, in0=NAN)], "48 NaN"),
    "Inf feed": (lambda t: ["compare", _relu(t), "--inputs", _feeds(t, in0=INF)], "12 Inf"),
    # events
    "missing events": (lambda t: ["profile", "--events", str(t / "none.h5"), *STREAM], "no such event file"),
    "unknown event format": (lambda t: ["profile", "--events", _write(t / "e.csv", b"1 2 3 4\n"), *STREAM],
                             "unknown event format '.csv'"),
    "text of 3 columns": (lambda t: ["profile", "--events", _write(t / "e.txt", b"0.1 1 2\n"), *STREAM], "4 columns"),
    "unsorted events": (lambda t: ["profile", "--events", _npz(t / "e.npz", [0, 5000, 3000], [0] * 3, [0] * 3, [1] * 3),
                                   *STREAM], "timestamps are not sorted"),
    "negative timestamps": (lambda t: ["profile", "--events", _npz(t / "e.npz", [-1, 5], [0, 0], [0, 0], [1, 1]), *STREAM],
                            "negative timestamps"),
    "events outside the sensor": (lambda t: ["profile", "--events", _npz(t / "e.npz", [0, 1], [0, 9], [0, 0], [1, 1]),
                                             *STREAM], "outside the 4x4 sensor"),
    "bad polarity": (lambda t: ["profile", "--events", _npz(t / "e.npz", [0, 1], [0, 0], [0, 0], [2, 3]), *STREAM],
                     "polarity values [2, 3]"),
    "truncated AEDAT4": (lambda t: ["profile", "--events", _cut(t, "events/dvxplorer_aedat4/sample.aedat4", 3000), *STREAM],
                         "cannot read as .aedat4 events"),
    "truncated HDF5": (lambda t: ["profile", "--events", _cut(t, "events/evk4_h5/cup-drop-1k.h5", 3000), *STREAM],
                       "cannot read as .h5 events"),
    "encoding for another model": (lambda t: ["profile", "--encoding", "count", *STREAM], "try --encoding voxel:5"),
    "channels of the model": (lambda t: ["profile", _conv(t), "--encoding", "voxel:5", *STREAM], "try --encoding count"),
    "channels of a channels-last model": (lambda t: ["profile", _fixed(t, (1, 96, 128, 2)), "--encoding", "voxel:5",
                                                     *STREAM],
                                          "takes 2 channels; --encoding voxel:5 gives 5: try --encoding count"),
    "size of the model": (lambda t: ["profile", _fixed(t, (1, 5, 64, 64)), *STREAM], "pass --fit"),
    "batch of the model": (lambda t: ["profile", _fixed(t, (3, 5, 96, 128)), *STREAM], "pass --batch 3"),
    "fractions for integer counts": (lambda t: ["profile", _fixed(t, (1, 5, 96, 128), TensorProto.INT32), *STREAM],
                                     "takes int32 values; --encoding voxel:5 gives fractions"),
    "state of no name pair": (lambda t: ["profile", _unnamed_state(t), "--encoding", "count", *STREAM],
                              "declare each with --state INPUT=OUTPUT"),
    "state syntax": (lambda t: ["profile", *STREAM, "--state", "h0"], "is not INPUT=OUTPUT"),
    # options
    "negative threshold": (lambda t: ["profile", "--threshold", "-1"], "--threshold"),
    "NaN threshold": (lambda t: ["compare", "--steps", "2", "--threshold", "nan"], "--threshold"),
    "negative refresh": (lambda t: ["profile", "--refresh", "-5"], "--refresh"),
    "steps not a number": (lambda t: ["profile", "--steps", "many"], "--steps"),
    "zero steps": (lambda t: ["profile", "--steps", "0"], "--steps"),
    "encoding syntax": (lambda t: ["profile", "--encoding", "voxel:x"], "is not NAME[:BINS]"),
    "unknown encoding": (lambda t: ["profile", "--encoding", "histogram"], "histogram"),
    "voxel of no bins": (lambda t: ["profile", "--encoding", "voxel:0", *STREAM], "at least 1 time bin"),
    "unknown device": (lambda t: ["compare", "--device", "bogus"], "invalid choice: 'bogus'"),
    "unknown option": (lambda t: ["demo", "--bogus"], "--bogus"),
    "unknown layer": (lambda t: ["profile", "--layers", "no_such_layer", *STREAM, "--plots", str(t)], "no_such_layer"),
    "layer threshold syntax": (lambda t: ["profile", *STREAM, "--layer-threshold", "head"], "is not LAYER=T"),
    "layer threshold of no layer": (lambda t: ["profile", *STREAM, "--layer-threshold", "no_such_layer=0.2"],
                                    "no_such_layer"),
    "calibration file": (lambda t: ["compare", "--steps", "2", "--calibration", _calibration(t)], "not a calibration file"),
    "run without --out": (lambda t: ["run", *STREAM], "--out"),
    "run into a file": (lambda t: ["run", *STREAM, "--out", _write(t / "a_file", b"") + "/out.npz"], "cannot make its folder"),
    "images of no image output": (lambda t: ["run", _conv(t, "four.onnx"), "--encoding", "count", *STREAM, "--out",
                                             str(t / "o.npz"), "--images", str(t)], "image"),
}


@pytest.mark.parametrize("case", sorted(CORPUS))
def test_bad_input_gets_one_line_naming_the_problem(case, tmp_path):
    make_args, message = CORPUS[case]
    out = evconv(*make_args(tmp_path))
    assert out.returncode == 2, (case, out.returncode, out.stdout[-500:], out.stderr[-2000:])
    assert out.stderr.startswith("evconv: error: ") and out.stderr.count("\n") == 1, (case, out.stderr)
    assert message in out.stderr, (case, out.stderr)
    assert "Traceback" not in out.stderr + out.stdout
