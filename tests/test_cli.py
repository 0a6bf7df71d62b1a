"""The evconv CLI as a user runs it: exit codes, one-line errors, the JSON contract. In process
(`main(argv)`), with two subprocess smoke tests of the installed command."""
from __future__ import annotations

import io
import json
import shutil
import subprocess
import sys
from contextlib import redirect_stderr, redirect_stdout
from dataclasses import dataclass

import numpy as np
import pytest

from evconv.tools.cli import main

from .helpers import FIXTURES, need_fixtures, one_node_model


@dataclass
class Result:
    returncode: int
    stdout: str
    stderr: str


def evconv(*args) -> Result:
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        try:
            code = main([str(a) for a in args])
        except SystemExit as exc:  # argparse: --help, bad options
            code = exc.code
    return Result(code, out.getvalue(), err.getvalue())


def test_installed_command_runs_and_errors_in_one_line(tmp_path):
    command = shutil.which("evconv") or pytest.skip("the evconv command is not on PATH")
    out = subprocess.run([command, "inspect", "--json"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and json.loads(out.stdout)["unsupported"] == []
    out = subprocess.run([command, "compare", str(tmp_path / "missing.onnx")], capture_output=True, text=True, timeout=300)
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "no such file" in out.stderr


def test_module_entry_point():
    out = subprocess.run([sys.executable, "-m", "evconv.tools.cli", "--help"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and "evconv demo" in out.stdout


def test_inspect_default_model_json():
    out = evconv("inspect", "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["unsupported"] == []
    assert {"Conv", "Sigmoid", "Tanh", "Mul", "Concat"} <= {n["op"] for n in report["nodes"]}
    conv = next(n for n in report["nodes"] if n["name"] == "head")
    assert conv["flops"] == 2 * 16 * 96 * 128 * 5 * 9 and conv["params"] == 16 * 5 * 9 + 16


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
    path.write_bytes(one_node_model("Det", [(2, 3, 3)]).SerializeToString())
    out = evconv("inspect", str(path), "--json")
    assert out.returncode == 1
    assert json.loads(out.stdout)["unsupported"] == [dict(node="the_det", op="Det", domain="ai.onnx", opset=13)]
    out = evconv("compare", str(path))
    assert out.returncode == 2 and "Det" in out.stderr and "supported ops" in out.stderr


def test_bad_inputs_are_one_line_errors(tmp_path):
    for args in (["inspect", str(tmp_path / "missing.onnx")], ["inspect", "--shape", "oops"],
                 ["compare", "--inputs", str(tmp_path / "none.npz")],
                 ["profile", "--steps", "2", "--device", "cpu", "--precision", "fp16"]):
        out = evconv(*args)
        assert out.returncode == 2, (args, out.stderr)
        assert out.stderr.startswith("evconv: error: ") and out.stderr.count("\n") == 1, out.stderr
        assert "Traceback" not in out.stderr


def test_symbolic_dims_error_gets_a_copy_pasteable_shape_hint(tmp_path):
    path = tmp_path / "relu.onnx"
    path.write_bytes(one_node_model("Relu", [(1, 3, "H", "W")]).SerializeToString())
    out = evconv("compare", str(path))
    assert out.returncode == 2 and "input 'in0' has symbolic dims [1, 3, H, W]" in out.stderr
    assert "e.g. --shape in0=1x3x128x128 (or --events FILE" in out.stderr
    assert evconv("compare", str(path), "--shape", "in0=1x3x128x128").returncode == 0  # the hint, pasted, works


def test_symbolic_batch_dim_is_hinted_as_one(tmp_path):
    path = tmp_path / "relu.onnx"
    path.write_bytes(one_node_model("Relu", [("N", 3, "H", "W")]).SerializeToString())
    out = evconv("compare", str(path))
    assert "e.g. --shape in0=1x3x128x128" in out.stderr, out.stderr


def _state_dims_model(path, state_dims=("sh", "sw")):
    """The default recurrent model with its event input's height and width named H, W and its state's (input
    and output) `state_dims`."""
    import onnx

    from evconv.tools.default_model import build_default_model

    model = build_default_model()
    del model.graph.value_info[:]
    for value, names in zip(list(model.graph.input) + list(model.graph.output),
                            [("H", "W"), state_dims, ("H", "W"), state_dims]):
        dims = value.type.tensor_type.shape.dim
        dims[2].dim_param, dims[3].dim_param = names
    onnx.save(model, path)
    return path


def test_a_state_of_its_own_symbolic_dims_is_sized_from_the_output_fed_back_to_it(tmp_path):
    """A recurrent model whose state input names its dims apart from the event input's: the recording sizes
    the event input, onnx's shape inference the output fed back to the state, and that sizes the state (a
    note says so); the run equals one with the state's shape given."""
    path = _state_dims_model(tmp_path / "state_dims.onnx")
    common = ("--events", "synthetic", "--steps", "2", "--json")
    out = evconv("compare", path, *common)
    assert out.returncode == 0, out.stderr
    assert "state input 'state' has symbolic dims: sized 1x16x96x128 as the output 'state_out'" in out.stderr
    given = evconv("compare", path, *common, "--shape", "state=1x16x96x128")  # (the scene's size)
    assert given.returncode == 0 and "state input" not in given.stderr
    run, given_run = (json.loads(o.stdout) for o in (out, given))
    assert [run[k] for k in ("outputs", "rel_l2", "skipped_fraction")] == \
        [given_run[k] for k in ("outputs", "rel_l2", "skipped_fraction")]


@pytest.mark.parametrize("state_output", ["h_out", "relu_1"])
def test_a_state_its_output_cannot_size_is_given_by_shape_not_by_events(tmp_path, state_output):
    """A state whose output is made from the state alone stays symbolic after inference: the hint offers
    --shape (the recording sizes only the event input's dims), and --state where no output's name pairs
    with the input; the shape given runs."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    weight = numpy_helper.from_array(np.ones((3, 5, 3, 3), np.float32), "w")
    graph = helper.make_graph(
        [helper.make_node("Conv", ["x", "w"], ["y"], pads=[1, 1, 1, 1]), helper.make_node("Relu", ["h"], [state_output])],
        "own_state", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 5, "H", "W"]),
                      helper.make_tensor_value_info("h", TensorProto.FLOAT, [1, 4, "sh", "sw"])],
        [helper.make_tensor_value_info(name, TensorProto.FLOAT, None) for name in ("y", state_output)], [weight])
    path = tmp_path / "own_state.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), path)
    common = ("--events", "synthetic", "--steps", "2")
    out = evconv("compare", path, *common)
    assert "input 'h' has symbolic dims [1, 4, sh, sw]" in out.stderr and "--events FILE" not in out.stderr
    assert "e.g. --shape h=1x4x128x128" in out.stderr
    assert ("--state h=OUTPUT" in out.stderr) == (state_output != "h_out"), out.stderr
    pair = ("--state", f"h={state_output}") if state_output != "h_out" else ()
    assert evconv("compare", path, *common, "--shape", "h=1x4x5x7", *pair).returncode == 0


def test_compare_incremental_on_synthetic_events_json():
    out = evconv("compare", "--events", "synthetic", "--steps", "4", "--threshold", "0", "--refresh", "100", "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["steps"] == 4 and len(report["rel_l2"]) == 4 and len(report["skipped_fraction"]) == 4
    assert report["refreshed"] == [True, False, False, False]
    assert report["worst_rel_l2"] <= 1e-5 and set(report["outputs"]) == {"image", "state_out"}
    assert not report["refresh_overlap"] and not any(report["refresh_started"])  # (auto: a CPU refreshes in turn)
    out = evconv("compare", "--events", "synthetic", "--steps", "4", "--threshold", "0", "--refresh", "2",
                 "--refresh-overlap", "on", "--json")
    overlapped = json.loads(out.stdout)
    assert overlapped["refreshed"] == [True, False, False, False] and overlapped["refresh_overlap"]
    assert overlapped["refresh_started"] == [False, False, True, False] and overlapped["worst_rel_l2"] <= 1e-5


def test_compare_incremental_on_a_fixture_recording():
    need_fixtures()
    model = FIXTURES / "models/event_flow_firenet/firenet_flow_cnt2_128x128.onnx"
    out = evconv("compare", str(model), "--events", str(FIXTURES / "events/dvs128_lifetime/flip.npz"),
                 "--encoding", "count", "--steps", "3", "--threshold", "0", "--json")
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["worst_rel_l2"] <= 1e-5


# ---------------------------------------------------------------- profile, run, demo
FLOW_MODEL = "models/event_flow_firenet/firenet_flow_cnt2_128x128.onnx"
STRIPES = "events/dvs128_lifetime/stripes.npz"


def assert_picture(path, size=None):
    """A real picture: the size asked for, and not one flat colour."""
    from matplotlib.image import imread

    image = imread(path)
    assert image.ndim == 3 and image.shape[2] in (3, 4), image.shape
    if size:
        assert image.shape[:2] == size, (path, image.shape)
    assert image[..., :3].std() > 0.01, f"{path} is a constant picture"


def test_profile_json_and_plots_on_a_recording(tmp_path):
    need_fixtures()
    out = evconv("profile", str(FIXTURES / FLOW_MODEL), "--events", str(FIXTURES / STRIPES), "--encoding", "count",
                 "--steps", "7", "--refresh", "5", "--json", "--plots", str(tmp_path))
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert {"model", "events", "encoding", "window_ms", "step_ms", "threshold", "refresh", "device", "steps", "tile",
            "layers", "totals", "error", "rel_l2", "skipped_fraction", "refreshed", "plots"} <= set(report)
    assert report["steps"] == 7 and report["refreshed"] == [True, False, False, False, False, True, False]
    layer = next(l for l in report["layers"] if l["op"] == "Conv")
    assert {"node", "op", "output_shape", "active_tiles_mean", "active_tiles_p95", "total_tiles", "skipped_fraction",
            "dense_mflops", "executed_mflops", "ms_per_step", "dense_fallback", "state_bytes", "sparsity_lost"} <= set(layer)
    totals = report["totals"]
    assert 0 < totals["executed_mflops"] <= totals["dense_mflops"] * 1.01
    assert totals["most_sparsity_lost"] in {l["node"] for l in report["layers"]}
    assert totals["onnxruntime_ms_per_step"] > 0 and totals["state_bytes"] > 0 and totals["temporary_bytes"] > 0
    assert totals["executor_bytes"] == 0  # (the NumPy executor's state is the plan's)
    assert 0 <= report["error"]["worst_rel_l2"] < 0.5
    names = sorted(p.rsplit("/", 1)[1] for p in report["plots"])
    assert names == ["error.png", "heatmaps.png", "skipped_per_layer.png"]
    for path in report["plots"]:
        assert_picture(path)
    # 4 incremental steps (of 1-4 and 6; 0 and 5 refresh) x 4 convs, 300 x 260 pixels a panel
    assert_picture(tmp_path / "heatmaps.png", (4 * 260, 4 * 300))
    assert json.loads((tmp_path / "profile.json").read_text())["layers"] == report["layers"]
    assert "most sparsity lost" in (tmp_path / "profile.md").read_text()


def test_profile_runs_a_batch_of_streams_of_one_recording():
    """--batch 2: the model's batch of 1 becomes 2, two offsets of the synthetic scene run as one step; the
    report says so and the error is measured against onnxruntime's batched run."""
    out = evconv("profile", "--steps", "3", "--threshold", "0", "--batch", "2", "--batch-offset", "10", "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["batch"] == 2 and report["batch_offset_ms"] == 10 and report["model"].endswith("(batch 2)")
    assert report["error"]["worst_rel_l2"] <= 1e-5 and report["layers"][0]["output_shape"][0] == 2
    assert "--batch: '0' is not a positive" in evconv("profile", "--steps", "2", "--batch", "0").stderr


def test_profile_table_marks_the_layer_that_loses_most_sparsity():
    need_fixtures()
    out = evconv("profile", str(FIXTURES / FLOW_MODEL), "--events", str(FIXTURES / STRIPES), "--encoding", "count",
                 "--steps", "3", "--layers", "/head/conv2d/Conv,/G1/update_gate/Conv")
    assert out.returncode == 0, out.stderr
    assert "◀ most sparsity lost" in out.stdout and "total" in out.stdout and "onnxruntime" in out.stdout


def test_compile_dense_asks_for_a_gpu():
    """--compile-dense (torch.compile among profile's dense GPU runs) on the CPU: a one-line error saying what
    it needs, before any step runs; demo takes it too."""
    for command in ("profile", "demo"):
        out = evconv(command, "--compile-dense", "--steps", 2, "--device", "cpu")
        assert out.returncode == 2 and "--compile-dense" in out.stderr and "--device cuda" in out.stderr, out.stderr
        assert out.stderr.count("\n") == 1 and not out.stdout


def test_profile_tables_say_how_the_gpu_ran_each_layer():
    """With a GPU's columns (a report of `--device cuda`), each layer's kernel time and way: cuDNN (alone,
    or in another conv's), a fused kernel (on strips or pixel lists), one masked conv kernel, or its own
    kernels."""
    from rich.console import Console

    from evconv.tools.profile import markdown_table, render_table

    def layer(node, **gpu):
        return dict(node=node, op="Conv", output_shape=[1, 32, 8, 8], active_tiles_mean=4.0, active_tiles_p95=4.0,
                    total_tiles=4, skipped_fraction=0.0, dense_mflops=1.0, executed_mflops=1.0, ms_per_step=0.1,
                    dense_fallback=False, state_bytes=0, device_ms_per_step=0.0123, **gpu)
    layers = [layer("update", dense_when_captured=True), layer("reset", dense_when_captured=True, dense_with="update"),
              layer("res", fused_when_captured=True), layer("res2", fused_when_captured=True, pixel_lists_when_captured=True),
              layer("head", one_kernel_when_captured=True), layer("pred")]
    report = dict(layers=layers, totals=dict(most_sparsity_lost="update", skipped_fraction=0.0, dense_mflops=4.0,
                                             executed_mflops=4.0, ms_per_step=0.4, state_bytes=0, device_ms_per_step=0.05))
    console = Console(width=300, record=True, file=io.StringIO())
    console.print(render_table(report, "t"))
    text = console.export_text()
    rows = {line.split("│")[1].strip().split(" ")[0]: line for line in text.splitlines() if line.startswith("│")}
    assert "GPU way" in text and "12.3" in rows["update"] and "cuDNN" in rows["update"]
    assert "cuDNN, in update's" in rows["reset"] and "fused kernel" in rows["res"] and "cuDNN" not in rows["pred"]
    assert "fused kernel, pixel lists" in rows["res2"] and "lists" not in rows["res"]
    assert "one masked kernel" in rows["head"] and "kernel" not in rows["pred"]
    md = markdown_table(report).splitlines()
    assert len({line.count("|") for line in md}) == 1  # every row as many cells as the header
    assert "| 12.3 | cuDNN, in update's |" in md[3] and "| GPU us/step | GPU way |" in md[0]


def test_run_writes_outputs_per_step_and_flow_frames(tmp_path):
    need_fixtures()
    out = evconv("run", str(FIXTURES / FLOW_MODEL), "--events", str(FIXTURES / STRIPES), "--encoding", "count",
                 "--steps", "4", "--out", str(tmp_path / "out.npz"), "--images", str(tmp_path / "frames"), "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["steps"] == 4 and report["arrays"]["flow"] == [4, 1, 2, 128, 128] and len(report["images"]) == 4
    with np.load(tmp_path / "out.npz") as data:
        flows = [n for n in data.files if data[n].shape[2:3] == (2,)]
        assert flows and data[flows[0]].shape == (4, 1, 2, 128, 128)
        assert np.all(np.diff(data["window_end_us"]) == 1000) and len(data["skipped_fraction"]) == 4
        assert np.abs(data[flows[0]][1:]).max() > 0
    frames = sorted((tmp_path / "frames").glob("*.png"))
    assert len(frames) == 4
    assert_picture(frames[-1], (128, 128))


def test_run_voxel_reconstruction_frames(tmp_path):
    """The README's example: --out and --images in a folder that does not exist yet."""
    need_fixtures()
    model = FIXTURES / "models/firenet/firenet_1000_dynamicHW.onnx"
    out = evconv("run", str(model), "--events", str(FIXTURES / "events/ecd_slider_depth/events_chunk.txt"),
                 "--steps", "3", "--out", str(tmp_path / "new/out.npz"), "--images", str(tmp_path / "new/frames"))
    assert out.returncode == 0, out.stderr
    frames = sorted((tmp_path / "new/frames").glob("*.png"))
    assert len(frames) == 3  # the image only: the state outputs are not pictures
    with np.load(tmp_path / "new/out.npz") as data:
        assert set(data.files) == {"image", "window_end_us", "skipped_fraction"}  # states only with --states
    assert_picture(frames[-1], (180, 240))


def test_layer_threshold_overrides_one_sparsifier():
    """A larger t_p before one layer rounds more there: that layer skips more, the rest is unchanged."""
    base = json.loads(evconv("profile", "--steps", "4", "--json").stdout)
    out = evconv("profile", "--steps", "4", "--json", "--layer-threshold", "res1=50")
    assert out.returncode == 0, out.stderr
    tuned = json.loads(out.stdout)
    layer = lambda report, name: next(l for l in report["layers"] if l["node"] == name)  # noqa: E731
    assert layer(tuned, "res1")["executed_mflops"] < layer(base, "res1")["executed_mflops"]
    assert layer(tuned, "head")["executed_mflops"] == layer(base, "head")["executed_mflops"]


def test_demo_prints_the_table_and_writes_pictures(tmp_path):
    out = evconv("demo", "--steps", "4", "--plots", str(tmp_path))
    assert out.returncode == 0, out.stderr
    assert "most sparsity lost" in out.stdout and "pictures:" in out.stdout
    assert "what each bundled model skipped" in out.stdout and "default-feedforward" in out.stdout
    for folder in (tmp_path, tmp_path / "feedforward"):
        assert_picture(folder / "heatmaps.png")
        assert_picture(folder / "error.png")


def test_demo_json_adds_the_feedforward_model_on_the_aligned_encoding():
    """The recurrent model's report as before (the contract), and the feed-forward one beside it: on the same
    scene it skips far more (its increments are the aligned input's), exactly at t_p 0."""
    out = evconv("demo", "--steps", "4", "--threshold", "0", "--plots", "", "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    feedforward = report["feedforward"]
    assert report["model"].startswith("default (") and report["encoding"] == "voxel:5" and "layers" in report
    assert feedforward["model"].startswith("default-feedforward") and feedforward["encoding"] == "voxel_aligned:5"
    assert feedforward["totals"]["skipped_fraction"] > report["totals"]["skipped_fraction"] + 0.3
    assert feedforward["error"]["worst_primary_rel_l2"] < 1e-5
    assert not any(layer["op"] in ("Concat", "Mul") for layer in feedforward["layers"])  # no state path
    tuned = evconv("demo", "--steps", "2", "--plots", "", "--layer-threshold", "res1=0.5", "--json")
    assert tuned.returncode == 0, tuned.stderr  # a layer of the recurrent model: the second run ignores it


def test_a_gpu_report_weighs_the_captured_step_against_the_best_dense_gpu_run():
    """On a GPU (totals made up here) the summary and the demo's table put the best dense torch run on the GPU
    beside the captured step: onnxruntime's dense time is the CPU's, not what a GPU user would run."""
    from rich.console import Console

    from evconv.tools.cli import _demo_table
    from evconv.tools.profile import _captured

    totals = dict(captured_ms_per_step=0.120, best_dense_gpu_ms=0.090, best_dense_gpu_run="graph fp16 channels last",
                  skipped_fraction=0.94, ms_per_step=14.1, onnxruntime_ms_per_step=5.6)
    assert _captured(totals) == (" with per-layer stats; 0.120 ms as one captured CUDA graph, against 0.090 ms for "
                                 "the best dense torch run on the GPU (graph fp16 channels last: 0.75x)")
    assert _captured({"captured_ms_per_step": 0.12}) == " with per-layer stats; 0.120 ms as one captured CUDA graph"
    assert _captured({"captured_ms_per_step": 0.12, "cudnn_benchmarked": False}) == (
        " with per-layer stats; 0.120 ms as one captured CUDA graph, its dense convs on cuDNN's heuristics' algorithms")
    report = dict(model="m", encoding="count", executor="triton", totals=totals, error=dict(worst_primary_rel_l2=2e-4))
    console = Console(width=250, record=True)
    console.print(_demo_table(report))
    text = console.export_text()
    assert "best dense GPU ms/step" in text and "0.090 (graph fp16 channels last)" in text
    assert "0.120 (captured graph)" in text
    console = Console(width=250, record=True)
    console.print(_demo_table({**report, "totals": {k: v for k, v in totals.items() if "dense_gpu" not in k}}))
    assert "best dense GPU" not in console.export_text()  # (a CPU run: no such column)


def test_demo_runs_on_a_given_recording():
    """--events FILE: the bundled model is built at the recording's sensor size (DVS128: 128 x 128)."""
    need_fixtures()
    out = evconv("demo", "--steps", "3", "--events", FIXTURES / "events/dvs128_lifetime/stripes.npz", "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["events"].endswith("stripes.npz") and report["layers"][0]["output_shape"][2:] == [128, 128]


def test_help_describes_every_option():
    from evconv.tools.cli import build_parser

    top = evconv("--help")
    assert top.returncode == 0 and all(c in top.stdout for c in ("inspect", "compare", "profile", "run", "demo"))
    subcommands = next(a for a in build_parser()._actions if a.dest == "command").choices
    assert {"inspect", "compare", "profile", "run", "demo"} <= set(subcommands)
    for name, parser in subcommands.items():
        assert parser.description, name
        for action in parser._actions:
            assert action.help, f"evconv {name}: {action.option_strings or action.dest} has no help text"
    assert "--plots" in evconv("profile", "--help").stdout


def test_calibration_file_sets_gate_and_thresholds(tmp_path):
    cal = tmp_path / "cal.json"
    cal.write_text(json.dumps(dict(gate="tile", threshold=0.5, thresholds={"head": 3.0})))
    out = evconv("compare", "--events", "synthetic", "--steps", "3", "--calibration", str(cal), "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["gate"] == "tile" and report["threshold"] == 0.5 and "worst_primary_rel_l2" in report
    (tmp_path / "bad.json").write_text("{}")
    out = evconv("compare", "--events", "synthetic", "--steps", "3", "--calibration", str(tmp_path / "bad.json"))
    assert out.returncode == 2 and "not a calibration file" in out.stderr


def test_symbolic_batch_dim_binds_to_one_and_says_so(tmp_path):
    batched = tmp_path / "relu.onnx"
    batched.write_bytes(one_node_model("Relu", [("N", 1, 8, 8)]).SerializeToString())
    out = evconv("compare", str(batched), "--json")
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["worst_rel_l2"] == 0
    assert "input 'in0' has a symbolic batch dim N, bound to 1" in out.stderr
    assert evconv("compare", str(batched), "--shape", "in0=3x1x8x8").stderr == ""


def test_inspect_lists_a_symbolic_model_without_shapes():
    need_fixtures()
    model = FIXTURES / "models/firenet/firenet_1000_dynamicHW.onnx"
    out = evconv("inspect", model, "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["symbolic"] == "voxel" and report["totals"]["flops"] is None and report["totals"]["params"] > 30000
    conv = next(n for n in report["nodes"] if n["op"] == "Conv")
    assert all(isinstance(d, str) for d in conv["output_shapes"][0][2:]) and conv["params"] > 0 and conv["flops"] is None
    table = evconv("inspect", model)
    assert table.returncode == 0 and "e.g. --shape voxel=1x5x128x128" in table.stdout
    bound = json.loads(evconv("inspect", model, "--shape", "voxel=1x5x32x32", "--json").stdout)
    assert "symbolic" not in bound and bound["totals"]["flops"] > 0


def test_the_cpu_path_runs_without_torch_and_triton():
    """They are the `gpu` extra: the main job on a CPU must run where they cannot be imported."""
    code = ("import sys; sys.modules.update(torch=None, triton=None, tqdm=None); from evconv.tools.cli import main; "
            "sys.exit(main(['demo', '--steps', '2', '--json']))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]


def test_compare_on_a_classifier_also_compares_its_logits(tmp_path):
    from onnx import TensorProto, helper, numpy_helper

    weights = numpy_helper.from_array(np.random.default_rng(0).standard_normal((8, 4)).astype(np.float32), "w")
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["x", "w"], ["logits"], name="fc"),
         helper.make_node("Softmax", ["logits"], ["prob"], name="softmax", axis=-1)], "classifier",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [2, 8])],
        [helper.make_tensor_value_info("prob", TensorProto.FLOAT, [2, 4])], [weights])
    path = tmp_path / "classifier.onnx"
    path.write_bytes(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)]).SerializeToString())
    report = json.loads(evconv("compare", path, "--json").stdout)
    assert set(report["outputs"]) == {"prob"} and set(report["logits"]) == {"logits"}
    assert report["worst_rel_l2"] == max(report["outputs"]["prob"]["rel_l2"], report["logits"]["logits"]["rel_l2"])
    assert "logits: the final Softmax's input" in evconv("compare", path).stdout


def test_progress_in_a_log_is_a_line_every_few_seconds(capsys):
    from evconv.tools.cli import _LogProgress, _progress

    progress, advance = _progress(3)  # pytest's stderr is not a terminal
    assert isinstance(progress, _LogProgress) and progress.every == 5.0
    log = _LogProgress(4, every=0.0)
    with log:
        for _ in range(4):
            log.advance()
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 4 and lines[1].startswith("evconv: 2/4 steps, ") and "s left" in lines[1]
    progress, advance = _progress(None, "candidate runs")  # calibrate counts its runs, of no known number
    progress.every = 0.0
    advance({"skipped": 0.1})
    assert capsys.readouterr().err.startswith("evconv: 1 candidate runs, ")


def test_a_short_or_unsized_recording_gets_a_note():
    need_fixtures()
    text = FIXTURES / "events/ecd_slider_depth/events_chunk.txt"
    out = evconv("compare", "--events", text, "--encoding", "count", "--steps", "100000", "--window", "20",
                 "--step", "50", FIXTURES / "models/event_flow_firenet/firenet_flow_cnt2_128x128.onnx", "--shape",
                 "event_cnt=1x2x180x240", "--json")
    assert out.returncode == 0, out.stderr
    steps = json.loads(out.stdout)["steps"]
    assert "does not say its sensor size: sized 240x180 from its largest coordinates" in out.stderr
    assert f"ends after {steps} step(s) of 20 ms windows moving 50 ms; --steps asked for 100000" in out.stderr


def test_export_sweep_runs_torch_exports_and_names_who_refused(tmp_path):
    """The first-contact sweep on two patterns: a torch.where region and a GRU head run exactly; an unknown
    pattern is a one-line usage error."""
    from evconv.tools.export_sweep import main as sweep
    sweep(["--only", "where,gru_head", "--opsets", "18", "--out", str(tmp_path)])
    report = json.loads((tmp_path / "export_sweep.json").read_text())
    assert [(r["pattern"], r["status"]) for r in report["rows"]] == [("where", "runs"), ("gru_head", "runs")]
    assert "Where" in report["rows"][0]["ops"] and report["rows"][1]["incremental_rel_l2"] <= 1e-5
    with pytest.raises(SystemExit), redirect_stderr(io.StringIO()) as err:
        sweep(["--only", "nonesuch", "--out", str(tmp_path)])
    assert "no pattern nonesuch; patterns: groupnorm" in err.getvalue()


def test_inspect_names_the_ops_a_fused_region_holds(tmp_path):
    """torch's Softplus form, Where(x > 20, x, Softplus(x)), is one Elementwise node: `fused` lists its ops
    in --json (an added field), and the table shows them."""
    import onnx
    from .test_ops import CHAINS
    path = tmp_path / "softplus.onnx"
    onnx.save(CHAINS["softplus_threshold"](), path)
    report = json.loads(evconv("inspect", path, "--json").stdout)
    region = next(n for n in report["nodes"] if n["op"] == "Elementwise")
    assert region["fused"] == ["Softplus", "Greater", "Where"] and region["group"] == "unary"
    assert all("fused" not in n for n in report["nodes"] if n["op"] != "Elementwise")
    assert "Elementwise (Softplus, Greater, Where)" in evconv("inspect", path).stdout


def test_a_model_of_another_fixed_size_takes_the_stream_with_fit(tmp_path):
    """A fixed 1x2x80x150 conv on the 96x128 synthetic scene: refused in one line naming both sizes and
    --fit; with --fit, exact at t_p 0 against onnxruntime, and --json records the fit (profile's too)."""
    import onnx

    from .helpers import one_node_model

    path = tmp_path / "fixed.onnx"
    weight = np.random.default_rng(3).standard_normal((4, 2, 3, 3)).astype(np.float32)
    onnx.save(one_node_model("Conv", [(1, 2, 80, 150), weight], {"pads": [1, 1, 1, 1]}), path)
    common = ("--events", "synthetic", "--encoding", "count", "--steps", "3", "--threshold", "0")
    out = evconv("compare", path, *common)
    assert out.returncode != 0 and len(out.stderr.strip().splitlines()) == 1
    assert "takes 80x150 (height x width); synthetic is 96x128: pass --fit" in out.stderr
    out = evconv("compare", path, *common, "--fit", "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["fitted_from"] == [96, 128] and report["fitted_to"] == [80, 150]
    assert ("note: synthetic's 96x128 windows are centred on the model's 80x150 (--fit): height cropped 96 -> 80 "
            "and width zero-padded 128 -> 150") in out.stderr
    assert report["worst_rel_l2"] <= 1e-5
    profile = json.loads(evconv("profile", path, *common, "--fit", "--json").stdout)
    assert profile["fitted_to"] == [80, 150] and profile["events"] == "synthetic"


def test_a_model_listing_its_state_first_is_fed_the_stream_at_its_event_input(tmp_path):
    """The bundled recurrent model with its state input listed before the voxel grid: compare and profile
    feed the stream to the voxel input (not the state, whose 8 channels the hint named before), exactly at t_p 0."""
    import onnx

    from evconv.tools.default_model import build_default_model

    model = build_default_model()  # (the synthetic scene's 96x128)
    inputs = list(model.graph.input)
    del model.graph.input[:]
    model.graph.input.extend(inputs[1:] + inputs[:1])
    assert [i.name for i in model.graph.input][-1] == "voxel"
    path = tmp_path / "state_first.onnx"
    onnx.save(model, path)
    common = ("--events", "synthetic", "--steps", "3", "--threshold", "0", "--json")
    report = json.loads(evconv("compare", path, *common).stdout)
    assert report["worst_rel_l2"] <= 1e-5
    out = evconv("profile", path, *common)
    assert out.returncode == 0, out.stderr


def _conv_after(tmp_path, first, elem_type, shape, seed):
    """A model of one node on the input 'x' (`first`, writing 'x2'), then a 2 -> 4 3x3 conv writing 'y'."""
    import onnx
    from onnx import helper, numpy_helper

    weight = numpy_helper.from_array(np.random.default_rng(seed).standard_normal((4, 2, 3, 3)).astype(np.float32), "w")
    graph = helper.make_graph([first, helper.make_node("Conv", ["x2", "w"], ["y"], pads=[1, 1, 1, 1])], "conv_after",
                              [helper.make_tensor_value_info("x", elem_type, list(shape))],
                              [helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [1, 4, 96, 128])], [weight])
    path = tmp_path / f"{first.op_type.lower()}_conv.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)]), path)
    return path


def test_a_channels_last_model_takes_the_stream_transposed(tmp_path):
    """A tf2onnx-style model: an (N, H, W, C) count input transposed to NCHW before its conv. compare feeds it
    channels last (exact at t_p 0, still skipping), and its JSON says so; the channel hint no longer reads
    the height as channels."""
    from onnx import TensorProto, helper

    path = _conv_after(tmp_path, helper.make_node("Transpose", ["x"], ["x2"], perm=[0, 3, 1, 2]), TensorProto.FLOAT,
                       (1, 96, 128, 2), 4)
    out = evconv("compare", path, "--events", "synthetic", "--encoding", "count", "--steps", "4", "--threshold", "0",
                 "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["channels_last"] is True and report["worst_rel_l2"] <= 1e-5
    assert np.mean(report["skipped_fraction"][1:]) > 0.3  # (the first step is dense)
    out = evconv("compare", path, "--events", "synthetic", "--encoding", "voxel:5", "--steps", "2")
    assert "input 'x' takes 2 channels; --encoding voxel:5 gives 5: try --encoding count" in out.stderr


def test_a_state_its_names_do_not_pair_is_declared_with_state(tmp_path):
    """The bundled recurrent model as torch names an export without names (state input 'onnx::Concat_1',
    output '42'): the stream run names the unpaired input and the output of its shape; --state pairs them and
    the run is exact at t_p 0; a pair of the wrong shape or an unknown output is refused by name."""
    import onnx

    from evconv.tools.default_model import build_default_model

    model, renamed = build_default_model(), {"state": "onnx::Concat_1", "state_out": "42"}
    for node in model.graph.node:
        node.input[:] = [renamed.get(i, i) for i in node.input]
        node.output[:] = [renamed.get(o, o) for o in node.output]
    for value in list(model.graph.input) + list(model.graph.output) + list(model.graph.value_info):
        value.name = renamed.get(value.name, value.name)
    path = tmp_path / "unnamed.onnx"
    onnx.save(model, path)
    common = ("--events", "synthetic", "--steps", "3", "--threshold", "0")
    out = evconv("profile", path, *common)
    assert out.returncode != 0 and len(out.stderr.strip().splitlines()) == 1
    assert ("the stream feeds input 'voxel'; the model's other input(s) ['onnx::Concat_1'] are not recurrent "
            "states" in out.stderr and "--state INPUT=OUTPUT" in out.stderr
            and "outputs shaped as 'onnx::Concat_1': ['42']" in out.stderr)
    out = evconv("compare", path, *common, "--state", "onnx::Concat_1=42", "--json")
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["worst_rel_l2"] <= 1e-5
    out = evconv("compare", path, *common, "--state", "onnx::Concat_1=image")
    assert "the output fed back must have the input's shape [1, 16, 96, 128], not [1, 1, 96, 128]" in out.stderr
    out = evconv("compare", path, *common, "--state", "onnx::Concat_1=43")
    assert "a graph output (one of ['image', '42'])" in out.stderr
    assert "is not INPUT=OUTPUT" in evconv("compare", path, *common, "--state", "onnx::Concat_1").stderr


def test_a_model_of_a_fixed_batch_asks_for_that_many_streams(tmp_path):
    """A conv exported with a batch of 4: one stream is refused naming --batch 4, and --batch 4 runs (the
    model already takes 4), exactly at t_p 0."""
    weight = np.random.default_rng(5).standard_normal((4, 2, 3, 3)).astype(np.float32)
    path = tmp_path / "batch4.onnx"
    path.write_bytes(one_node_model("Conv", [(4, 2, 96, 128), weight], {"pads": [1, 1, 1, 1]}).SerializeToString())
    common = ("--events", "synthetic", "--encoding", "count", "--steps", "3", "--threshold", "0")
    out = evconv("compare", path, *common)
    assert "input 'in0' takes a batch of 4; the stream gives 1: pass --batch 4" in out.stderr
    out = evconv("compare", path, *common, "--batch", "4", "--json")
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["worst_rel_l2"] <= 1e-5


def test_a_model_of_integer_counts_takes_the_count_stream(tmp_path):
    """An int32 count input cast to float before its conv (an export that keeps the sensor's counts whole):
    compare feeds the count windows as int32, exactly at t_p 0 and skipping."""
    from onnx import TensorProto, helper

    path = _conv_after(tmp_path, helper.make_node("Cast", ["x"], ["x2"], to=TensorProto.FLOAT), TensorProto.INT32,
                       (1, 2, 96, 128), 6)
    out = evconv("compare", path, "--events", "synthetic", "--encoding", "count", "--steps", "4", "--threshold", "0",
                 "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["worst_rel_l2"] <= 1e-5 and np.mean(report["skipped_fraction"][1:]) > 0.3


def test_run_feeds_a_uint8_count_input_its_wrapped_increments_exactly(tmp_path):
    """evconv run (which feeds the stream's own increments) on a uint8 count input cast to float before a
    conv: every step equals onnxruntime on that step's window at t_p 0, though the counts fall as well as
    rise (uint8 increments wrap, and the engine's uint8 accumulators undo it)."""
    from onnx import TensorProto, helper

    from evconv.importers import load_model
    from evconv.session import onnxruntime_session
    from evconv.tools.streams import EventStream

    path = _conv_after(tmp_path, helper.make_node("Cast", ["x"], ["x2"], to=TensorProto.FLOAT), TensorProto.UINT8,
                       (1, 2, 96, 128), 7)
    out = evconv("run", path, "--events", "synthetic", "--encoding", "count", "--steps", "5", "--threshold", "0",
                 "--out", tmp_path / "out.npz")
    assert out.returncode == 0, out.stderr
    ys = np.load(tmp_path / "out.npz")["y"]
    reference = onnxruntime_session(load_model(str(path)))
    stream = EventStream("synthetic", "count", 50.0, 1.0, 5)
    for y, x in zip(ys, stream.frames()):
        want = reference.run(None, {"x": x.astype(np.uint8)})[0]
        assert np.linalg.norm(y - want) <= 1e-5 * np.linalg.norm(want)


def test_run_writes_a_channels_last_image_output_as_pictures(tmp_path):
    """An image output laid out channels last (1 x H x W x 1, a Transpose after the last conv): evconv run
    --images writes one H x W picture of it per step."""
    import matplotlib.pyplot as plt
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    weight = numpy_helper.from_array(np.random.default_rng(8).standard_normal((1, 2, 3, 3)).astype(np.float32), "w")
    graph = helper.make_graph(
        [helper.make_node("Conv", ["x", "w"], ["y"], pads=[1, 1, 1, 1]),
         helper.make_node("Transpose", ["y"], ["image"], perm=[0, 2, 3, 1])], "nhwc_out",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 2, 96, 128])],
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 96, 128, 1])], [weight])
    path = tmp_path / "nhwc_out.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)]), path)
    out = evconv("run", path, "--events", "synthetic", "--encoding", "count", "--steps", "3", "--out",
                 tmp_path / "out.npz", "--images", tmp_path / "frames", "--json")
    assert out.returncode == 0, out.stderr
    pictures = json.loads(out.stdout)["images"]
    assert len(pictures) == 3 and plt.imread(pictures[0]).shape[:2] == (96, 128)


def test_a_downsampling_network_on_an_odd_sensor_is_fitted_to_a_shape_it_takes(tmp_path):
    """A UNet step of dynamic size (a stride-2 conv, a stride-2 ConvTranspose, a Concat with its input) on a
    75x95 recording: shape inference's refusal names the node and says what to give; --shape of a size it
    takes alone names --fit; with --fit the windows are centred on it and the run is exact at t_p 0."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(9)
    weights = [numpy_helper.from_array(rng.standard_normal(s).astype(np.float32), n)
               for n, s in (("down", (4, 2, 3, 3)), ("up", (4, 4, 2, 2)), ("out", (2, 6, 1, 1)))]
    graph = helper.make_graph(
        [helper.make_node("Conv", ["x", "down"], ["d"], strides=[2, 2], pads=[1, 1, 1, 1]),
         helper.make_node("Relu", ["d"], ["dr"]),
         helper.make_node("ConvTranspose", ["dr", "up"], ["u"], strides=[2, 2]),
         helper.make_node("Concat", ["x", "u"], ["c"], name="skip", axis=1),
         helper.make_node("Conv", ["c", "out"], ["y"])], "unet",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 2, "h", "w"])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)], weights)
    path = tmp_path / "unet.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)]), path)
    n = 20_000
    events = tmp_path / "odd.npz"
    np.savez(events, t=np.arange(0, 10 * n, 10, dtype=np.int64), x=(np.arange(n) * 7 % 95).astype(np.uint16),
             y=(np.arange(n) * 3 % 75).astype(np.uint16), p=(np.arange(n) % 2).astype(np.uint8), width=95, height=75)
    common = ("--events", events, "--encoding", "count", "--steps", "3", "--threshold", "0")
    out = evconv("compare", path, *common)
    assert "node name: skip" in out.stderr and "--shape INPUT=NxCxHxW of such a size with --fit" in out.stderr
    out = evconv("compare", path, *common, "--shape", "x=1x2x80x96")
    assert "takes 80x96 (height x width, as --shape gives it); " in out.stderr and "pass --fit" in out.stderr
    out = evconv("compare", path, *common, "--shape", "x=1x2x80x96", "--fit", "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["fitted_from"] == [75, 95] and report["fitted_to"] == [80, 96] and report["worst_rel_l2"] <= 1e-5
