"""The evconv CLI as a user runs it: a subprocess, exit codes, the JSON contract."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from .helpers import FIXTURES, need_fixtures, one_node_model


def evconv(*args):
    return subprocess.run([sys.executable, "-m", "tools.cli", *args], capture_output=True, text=True, timeout=300)


def test_inspect_default_model_json():
    out = evconv("inspect", "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["unsupported"] == []
    assert {"Conv", "Sigmoid", "Tanh", "Mul", "Concat"} <= {n["op"] for n in report["nodes"]}
    conv = next(n for n in report["nodes"] if n["name"] == "head")
    assert conv["flops"] == 2 * 16 * 96 * 128 * 5 * 9 and conv["params"] == 16 * 5 * 9 + 16
    assert report["totals"]["params"] == sum(n["params"] for n in report["nodes"])


def test_compare_default_model_json():
    out = evconv("compare", "--json", "--tol", "1e-4")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert set(report["outputs"]) == {"image", "state_out"}
    assert 0 < report["worst_rel_l2"] <= 1e-4
    assert set(report["outputs"]["image"]) >= {"max_abs", "rel_l2"}


def test_compare_dynamic_fixture_with_shapes_and_npz(tmp_path):
    need_fixtures()
    model = FIXTURES / "models/firenet/firenet_1000_dynamicHW.onnx"
    rng = np.random.default_rng(0)
    feeds = {"voxel": rng.standard_normal((1, 5, 20, 30)), "h0": np.zeros((1, 16, 20, 30)), "h1": np.zeros((1, 16, 20, 30))}
    np.savez(tmp_path / "in.npz", **{k: v.astype(np.float32) for k, v in feeds.items()})
    out = evconv("compare", str(model), "--inputs", str(tmp_path / "in.npz"), "--json")
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["worst_rel_l2"] < 1e-4
    tables = evconv("inspect", str(model), "--shape", "voxel=1x5x20x30", "--shape", "h0=1x16x20x30",
                    "--shape", "h1=1x16x20x30")
    assert tables.returncode == 0 and "Conv" in tables.stdout and "total" in tables.stdout


def test_inspect_lists_unsupported_ops(tmp_path):
    path = tmp_path / "einsum.onnx"
    path.write_bytes(one_node_model("Einsum", [(2, 3), (3, 4)], dict(equation="ij,jk->ik")).SerializeToString())
    out = evconv("inspect", str(path), "--json")
    assert out.returncode == 1
    assert json.loads(out.stdout)["unsupported"] == [dict(node="the_einsum", op="Einsum", domain="ai.onnx", opset=13)]
    out = evconv("compare", str(path))
    assert out.returncode == 2 and "Einsum" in out.stderr and "supported ops" in out.stderr


def test_bad_inputs_are_one_line_errors(tmp_path):
    for args in (["inspect", str(tmp_path / "missing.onnx")], ["inspect", "--shape", "oops"],
                 ["compare", "--inputs", str(tmp_path / "none.npz")]):
        out = evconv(*args)
        assert out.returncode == 2, (args, out.stderr)
        assert out.stderr.startswith("evconv: error: ") and out.stderr.count("\n") == 1, out.stderr
        assert "Traceback" not in out.stderr


def test_compare_incremental_on_synthetic_events_json():
    out = evconv("compare", "--events", "synthetic", "--steps", "4", "--threshold", "0", "--refresh", "100", "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["steps"] == 4 and len(report["rel_l2"]) == 4 and len(report["skipped_fraction"]) == 4
    assert report["refreshed"] == [True, False, False, False]
    assert report["worst_rel_l2"] <= 1e-5 and set(report["outputs"]) == {"image", "state_out"}


def test_compare_incremental_on_a_fixture_recording():
    need_fixtures()
    model = FIXTURES / "models/event_flow_firenet/firenet_flow_cnt2_128x128.onnx"
    out = evconv("compare", str(model), "--events", str(FIXTURES / "events/dvs128_lifetime/flip.npz"),
                 "--encoding", "count", "--steps", "3", "--threshold", "0", "--json")
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["worst_rel_l2"] <= 1e-5
