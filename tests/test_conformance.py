"""Shipped models against onnxruntime: onnx's backend test data and the event-camera fixtures."""
from __future__ import annotations

import glob
import os

import numpy as np
import onnx
import pytest
from onnx import numpy_helper

import evconv as ev
from evconv.errors import ModelLoadError
from evconv.events import encode

from evconv.session import logits_model
from evconv.tools.conformance_stream import randomize_constant_of_shape_weights

from .helpers import FIXTURES, ONNX_DATA, assert_matches_ort, load_events, need_fixtures

CASES = sorted(os.path.basename(os.path.dirname(p)) + "@" + os.path.basename(os.path.dirname(os.path.dirname(p)))
               for p in glob.glob(str(ONNX_DATA / "pytorch-*" / "*" / "model.onnx")))
# Each excluded case with its reason. Every other case whose ops evconv supports runs.
EXCLUDE: dict[str, str] = {}
LIGHT = sorted(os.path.basename(p) for p in glob.glob(str(ONNX_DATA / "light" / "*.onnx")))


def test_the_pytorch_backend_cases_are_there():
    """The suite below is onnx's bundled PyTorch-exported models: without them it would pass having run none."""
    assert len(CASES) > 50, (f"{len(CASES)} pytorch-* backend cases in onnx {onnx.__version__}'s test data "
                             f"({ONNX_DATA}); onnx 1.24 dropped them: install onnx<1.24 (the [test] extra pins it)")


def _read_tensor(path):
    tensor = onnx.TensorProto()
    with open(path, "rb") as f:
        tensor.ParseFromString(f.read())
    return numpy_helper.to_array(tensor)


@pytest.mark.parametrize("case", [c for c in CASES if c.split("@")[0] not in EXCLUDE])
def test_pytorch_backend_case(case):
    name, family = case.split("@")
    folder = ONNX_DATA / family / name
    model = ev.load_model(folder / "model.onnx")
    data = folder / "test_data_set_0"
    feeds = {spec.name: _read_tensor(p) for spec, p in zip(model.inputs, sorted(data.glob("input_*.pb")))}
    expected = [_read_tensor(p) for p in sorted(data.glob("output_*.pb"))]
    ours = ev.InferenceSession(model).run(None, feeds)
    for got, want in zip(ours, expected):  # the case's own reference, at onnx's backend tolerance
        np.testing.assert_allclose(got, want, rtol=1e-3, atol=1e-7)
    try:
        report = ev.compare_with_onnxruntime(model, feeds)
    except ModelLoadError as exc:  # onnxruntime dropped kernels of these old opsets (6)
        assert "onnxruntime cannot load" in str(exc)
        return
    assert report["worst_rel_l2"] <= 1e-4, report


@pytest.mark.parametrize("weights", ["as_shipped", "random"])
@pytest.mark.parametrize("name", LIGHT)
def test_light_model(name, weights):
    proto = onnx.load(str(ONNX_DATA / "light" / name))
    if weights == "random":
        proto = randomize_constant_of_shape_weights(proto, seed=1)
    assert_matches_ort(logits_model(proto), tol=1e-4)


def _recurrent_steps(path, shapes, frames, steps=3):
    """Feed each step's state outputs back as the next step's state inputs; compare every step."""
    model = ev.load_model(path)
    sess = ev.InferenceSession(model, shapes)
    ref = ev.session.onnxruntime_session(model)
    names = [spec.name for spec in model.inputs]
    state = {n: np.zeros(shapes[n], np.float32) for n in names[1:]}
    for frame in frames[:steps]:
        feeds = {names[0]: frame, **state}
        ours, theirs = sess.run(None, feeds), ref.run(None, feeds)
        for o, t in zip(ours, theirs):
            assert ev.error_stats(o, t)["rel_l2"] <= 1e-4
        state = dict(zip(names[1:], ours[1:]))
        assert np.abs(ours[0]).max() > 0


def _frames(events, encoding, bins, count=3, window_us=50_000, step_us=1_000):
    start = int(events.t[0])
    return [encode(encoding, events.window(start + i * step_us, start + i * step_us + window_us),
                   start + i * step_us, start + i * step_us + window_us, bins) for i in range(count)]


def test_firenet_fixed_on_real_events():
    need_fixtures()
    events = load_events("dvxplorer_aedat4/sample_aedat4_events.npz")
    assert (events.width, events.height) == (320, 240)
    shapes = {"input": (1, 5, 240, 320), "prev_state_1": (1, 16, 240, 320), "prev_state_2": (1, 16, 240, 320)}
    _recurrent_steps(FIXTURES / "models/firenet/firenet_1000.onnx", shapes, _frames(events, "voxel", 5))


def test_firenet_dynamic_hw_on_real_events():
    need_fixtures()
    events = load_events("ecd_slider_depth/events_chunk.npz")
    shapes = {"voxel": (1, 5, 180, 240), "h0": (1, 16, 180, 240), "h1": (1, 16, 180, 240)}
    _recurrent_steps(FIXTURES / "models/firenet/firenet_1000_dynamicHW.onnx", shapes, _frames(events, "voxel", 5))


def test_event_flow_firenet_on_real_events():
    need_fixtures()
    events = load_events("dvs128_lifetime/stripes.npz")
    shapes = {"event_cnt": (1, 2, 128, 128), "h_G1": (1, 32, 128, 128), "h_G2": (1, 32, 128, 128)}
    _recurrent_steps(FIXTURES / "models/event_flow_firenet/firenet_flow_cnt2_128x128.onnx", shapes,
                     _frames(events, "count", 2))
