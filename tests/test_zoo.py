"""The zoo's networks (tools/zoo.py) export to ONNX, import with no per-model code, match onnxruntime
densely, and run incrementally at t_p = 0 equal to dense (small inputs; the paper's sizes are the default)."""
from __future__ import annotations

import io
from contextlib import redirect_stderr

import numpy as np
import pytest

import evconv as ev
from evconv.validation import random_walk, validate

torch = pytest.importorskip("torch")
from evconv.tools.zoo import NETWORKS, export  # noqa: E402


@pytest.mark.parametrize("name", sorted(NETWORKS))
def test_zoo_network_imports_and_runs_incrementally(name, tmp_path):
    model = ev.load_model(export(name, tmp_path / f"{name}.onnx", 32, 48))
    assert not model.unsupported()
    feeds = ev.random_feeds(model)
    assert ev.compare_with_onnxruntime(model, feeds)["worst_rel_l2"] <= 1e-4
    session = ev.IncrementalSession(model, threshold=0.0, refresh_every=1000)
    assert len(session.state_map) == (6 if name == "e2depth" else 0)  # h and c of three ConvLSTMs
    walk = random_walk({i: feeds[i].shape for i in session.inputs}, 4, density=0.05)
    assert max(r["rel_l2"] for r in validate(session, walk)) <= 1e-5


def test_zoo_benchmark_quick_writes_the_paper_table(tmp_path):
    """`python -m evconv.tools.zoo_bench --quick` (what CI runs): every zoo network, a dense and an
    incremental row each, CSV and plot beside the table; the numbers are measured, not placeholders."""
    import csv

    from evconv.tools import zoo
    from evconv.tools.zoo_bench import main

    assert main(["--quick", "--device", "cpu", "--out", str(tmp_path)]) == 0
    rows = list(csv.DictReader(open(tmp_path / "zoo_bench.csv")))
    assert [r["network"] for r in rows] == [f"{name} (random)" for name in zoo.PAPER]
    for r in rows:
        assert float(r["dense_ms"]) > 0 and float(r["incremental_ms"]) > 0
        # (executed work counts the sparsifiers' elementwise passes, which a dense run does not make: on the
        # scene's busy centre a UNet may skip nothing and run 0.1% over its dense FLOPs)
        assert 0 < float(r["executed_mflops"]) <= 1.01 * float(r["dense_mflops"])
        assert 0 <= float(r["worst_primary_rel_l2"]) < 0.05
    table = (tmp_path / "zoo_bench.md").read_text()
    assert table.count("dense (onnxruntime)") == len(rows) and table.count("incremental (numpy") == len(rows)
    assert "| fireflownet (random) | FireFlowNet | 0.130 | 1.16x |" in table  # beside the paper's own ratios
    assert (tmp_path / "zoo_bench.png").stat().st_size > 10_000


def test_zoo_benchmark_says_how_each_networks_weights_were_made(tmp_path):
    """A row's label: random without a NAME.pt in --weights, trained for the classifier (tools/distill.py
    teaches YOLE the recordings' labels), distilled for the others."""
    from evconv.tools.zoo_bench import weights_label

    for name in ("yole", "fireflownet"):
        (tmp_path / f"{name}.pt").write_bytes(b"")
    assert [weights_label(str(tmp_path), n) for n in ("yole", "fireflownet", "e2depth")] == ["trained", "distilled",
                                                                                             "random"]
    assert weights_label(None, "yole") == "random"


def test_zoo_benchmark_names_what_it_cannot_run(tmp_path):
    """--networks names zoo networks, or none with --fixtures (the FireNets alone): an unknown name, or nothing
    at all to run, is a one-line error that lists the zoo's networks, not a traceback."""
    from evconv.tools import run_tool
    from evconv.tools.zoo_bench import main

    for networks, extra, said in [("firefly", [], "no zoo network ['firefly']"), ("", [], "none, and no --fixtures"),
                                  ("", ["--quick", "--fixtures", str(tmp_path)], "none, and no --fixtures")]:
        err = io.StringIO()
        with redirect_stderr(err):
            assert run_tool(lambda: main(["--networks", networks, *extra, "--out", str(tmp_path)])) == 2
        assert said in err.getvalue() and "fireflownet, evflownet" in err.getvalue(), err.getvalue()
        assert err.getvalue().count("\n") == 1


def test_a_gpu_row_names_its_precision_and_the_fastest_dense_run(tmp_path):
    """A row measured on a GPU (here made up): the table names the incremental step's precision and which
    dense torch run was the best, and its ratio to the captured step is beside the paper's."""
    from evconv.tools.profile import run_name
    from evconv.tools.zoo_bench import write

    assert run_name("dense_graph_fp16_ms") == "graph fp16"  # (how a report names its fastest dense run)
    from evconv.tools.bench_gpu import best_dense
    assert best_dense(dict(dense_kernels=40, dense_eager_fp32_ms=0.2, dense_graph_fp16_ms=0.14,
                           dense_graph_fp16_channels_last_ms=0.09, dense_graph_fp32_channels_last_ms=None)) == \
        ("dense_graph_fp16_channels_last_ms", 0.09)  # (a run that could not be captured is None)

    row = dict(network="fireflownet (distilled)", executor="triton", input="count 2x128x128", batch=1, steps=20,
               dense_ms=15.9, incremental_ms=23.9, incremental_median_ms=25.8, incremental_p99_ms=112.9,
               captured_ms=0.132, best_dense_gpu_ms=0.066, dense_mflops=1837.7, executed_mflops=109.4, skipped=0.94,
               worst_primary_rel_l2=2.6e-4, precision="fp16", best_dense_gpu_run="graph fp16 channels last",
               dense_eager_fp32_ms=0.197, dense_graph_fp32_ms=0.2, dense_graph_fp16_ms=0.144,
               dense_graph_fp16_channels_last_ms=0.066, dense_compiled_fp16_ms=None)  # (inductor failed)
    table = write([row], tmp_path, "a card")
    assert ("best of eager fp32 / graph fp32 / graph fp16 / graph fp16 channels last: graph fp16 channels last) "
            "| 0.066 |") in table
    assert "incremental (triton, fp16, 20 steps) | 23.90 (captured 0.132)" in table
    assert "| 0.50x |" in table


def test_zoo_benchmark_runs_a_batch_of_streams_in_one_step(tmp_path):
    """--batch B: B offsets of the stream as batch rows, dense and incremental; B times the dense FLOPs of one
    stream, and the rows say their batch."""
    import csv

    from evconv.tools.zoo_bench import main

    for batch in (1, 3):
        assert main(["--quick", "--device", "cpu", "--networks", "fireflownet", "--batch", str(batch),
                     "--out", str(tmp_path / str(batch))]) == 0
    one, three = (next(csv.DictReader(open(tmp_path / b / "zoo_bench.csv"))) for b in ("1", "3"))
    assert (one["batch"], three["batch"]) == ("1", "3") and three["input"].startswith("count 3x2x")
    assert abs(float(three["dense_mflops"]) - 3 * float(one["dense_mflops"])) < 1e-6 * float(three["dense_mflops"])
    assert 0 < float(three["executed_mflops"]) < float(three["dense_mflops"])
    assert float(three["worst_primary_rel_l2"]) < 0.05
    assert "a batch of 3 streams" in (tmp_path / "3" / "zoo_bench.md").read_text()


def test_delayed_unet_tool_compares_both_networks_layer_by_layer(tmp_path):
    """`python -m evconv.tools.delayed_unet` (item 4): both networks' conv layers, grouped by block, from
    the same measured run; the Delayed UNet's decoders cost less than the UNet's."""
    import json

    from evconv.tools.delayed_unet import main

    assert main(["--steps", "2", "--size", "32x48", "--out", str(tmp_path)]) == 0
    assert main(["--steps", "2", "--size", "32x48", "--encoding", "count", "--out", str(tmp_path / "count")]) == 0
    on_counts = json.loads((tmp_path / "count" / "delayed_unet.json").read_text())
    assert sorted(on_counts["layers"]) == ["delayed_unet_count", "evflownet_count"]
    result = json.loads((tmp_path / "delayed_unet.json").read_text())
    for network in ("evflownet", "delayed_unet"):
        layers = result["layers"][network]
        assert layers and all(l["op"] in ("Conv", "ConvTranspose") for l in layers)
        assert all(0 < l["active_tile_fraction"] <= 1 for l in layers)
    decoder_mflops = {n: sum(l["dense_mflops"] for l in result["layers"][n] if "decoders" in l["node"])
                      for n in result["layers"]}
    assert decoder_mflops["delayed_unet"] < decoder_mflops["evflownet"]
    assert "final" in (tmp_path / "delayed_unet.md").read_text()
    assert (tmp_path / "delayed_unet.png").stat().st_size > 10_000


def test_distill_writes_weights_the_zoo_exports_and_says_how_they_were_made(tmp_path):
    """tools/distill (item 1's weights): a student trained on the teacher's flow, its state dict loadable by
    zoo.export, and distill.json with the samples, the flow scale, the losses and the check's endpoint error."""
    import json

    from evconv.tools.distill import main
    from .helpers import FIXTURES, need_fixtures

    need_fixtures()
    teacher = FIXTURES / "models/event_flow_firenet/firenet_flow_cnt2_128x128.onnx"
    assert main([str(teacher), "--events", "synthetic", "--check", "synthetic", "--steps", "12", "--every", "6",
                 "--epochs", "2", "--networks", "fireflownet", "--device", "cpu", "--out", str(tmp_path)]) == 0
    record = json.loads((tmp_path / "distill.json").read_text())
    assert record["samples"] == 2 and record["size"] == [96, 128] and record["flow_scale"] > 0
    trained = record["networks"]["fireflownet"]
    assert trained["encoding"] == "count" and len(trained["losses"]) == 2 and trained["check"]["epe_px"] > 0
    from evconv.tools.zoo import main as zoo_main

    assert zoo_main(["fireflownet", "--height", "32", "--width", "48", "--weights", str(tmp_path),
                     "--out", str(tmp_path / "d")]) == 0  # the export command takes them from the folder
    distilled = ev.load_model(tmp_path / "d" / "fireflownet.onnx")
    random = ev.load_model(export("fireflownet", tmp_path / "r.onnx", 32, 48))
    assert not np.array_equal(distilled.proto.graph.initializer[0].raw_data, random.proto.graph.initializer[0].raw_data)


def test_distill_teaches_e2depth_an_image_through_time(tmp_path):
    """An image teacher (the FireNet fixture) teaches E2Depth over runs of consecutive samples; its check
    runs the student along the whole recording and gives a PSNR; a flow student is refused by name."""
    import json

    from evconv.tools import distill
    from .helpers import FIXTURES, need_fixtures

    need_fixtures()
    teacher = FIXTURES / "models/firenet/firenet_1000_dynamicHW.onnx"
    assert distill.main([str(teacher), "--events", "synthetic", "--check", "synthetic", "--steps", "12", "--every",
                         "2", "--sequence", "3", "--epochs", "2", "--device", "cpu", "--out", str(tmp_path)]) == 0
    record = json.loads((tmp_path / "distill.json").read_text())
    low, high = record["image_range"]
    assert record["teacher_output"] == "image" and "flow_scale" not in record and low < high
    trained = record["networks"]["e2depth"]
    assert trained["sequence"] == 3 and len(trained["losses"]) == 2 and np.isfinite(trained["check"]["psnr_db"])
    assert trained["losses"][-1] < trained["losses"][0]
    student = NETWORKS["e2depth"]()
    student.load_state_dict(torch.load(tmp_path / "e2depth.pt", weights_only=True))
    with redirect_stderr(io.StringIO()) as err, pytest.raises(SystemExit):
        distill.main([str(teacher), "--events", "synthetic", "--check", "synthetic", "--networks", "fireflownet",
                      "--out", str(tmp_path)])
    assert "a teacher of image teaches e2depth" in err.getvalue()


def test_distill_runs_a_recurrent_student_from_zero_states_over_each_run_of_one_recording():
    from evconv.tools import distill

    recording = np.array([0, 0, 0, 0, 0, 1, 1, 1])
    values = np.arange(8)[:, None] * np.ones((1, 3))
    runs = distill.sequences(values, recording, 2)
    assert runs.shape == (3, 2, 3) and runs[:, :, 0].tolist() == [[0, 1], [2, 3], [5, 6]]  # none crosses recordings
    net = NETWORKS["e2depth"]().eval()
    x = torch.randn(2, 3, 5, 16, 16)
    with torch.no_grad():
        together = distill.through_time(net, x)
        first, *state = net(x[:1, 0], *[torch.zeros(1, *s[1:]) for s in net.state_shapes(16, 16) for _ in "hc"])
        second = net(x[:1, 1], *state)[0]
    assert together.shape == (2, 3, 1, 16, 16)
    assert torch.allclose(together[0, 0], first[0]) and torch.allclose(together[0, 1], second[0])
    assert not torch.allclose(together[0, 1], net(x[:1, 1], *[torch.zeros_like(s) for s in state])[0])  # state carried


def test_distill_teaches_yole_which_recording_a_window_comes_from(tmp_path):
    """Teacher `recordings`: each window is labelled with its recording's index; the first three quarters of
    each recording train (cross-entropy), the last quarter is the check (accuracy); --check is refused."""
    import json

    from evconv.tools import distill

    inputs, labels, _, check_inputs, check_labels = distill.labelled(["synthetic", "synthetic"], 2, 12)
    assert labels.tolist() == [0, 0, 0, 0, 1, 1, 1, 1] and check_labels.tolist() == [0, 0, 1, 1]
    assert np.array_equal(inputs["count"][4], inputs["count"][0]) and np.array_equal(check_inputs["voxel:5"][2],
                                                                                     check_inputs["voxel:5"][0])
    assert np.array_equal(check_inputs["count"][0], next(  # the check is the recording's later windows
        w["count"] for n, w in enumerate(distill.student_windows("synthetic", 12)) if n == 8))
    assert distill.main(["recordings", "--events", "synthetic", "synthetic", "--steps", "12", "--every", "2",
                         "--epochs", "2", "--device", "cpu", "--out", str(tmp_path)]) == 0
    record = json.loads((tmp_path / "distill.json").read_text())
    assert record["teacher_output"] == "class" and record["samples"] == 8 and record["size"] == [96, 128]
    trained = record["networks"]["yole"]
    assert trained["encoding"] == "count" and len(trained["losses"]) == 2
    assert 0 <= trained["check"]["accuracy"] <= 1 and trained["check"]["majority"] == 0.5
    with redirect_stderr(io.StringIO()) as err, pytest.raises(SystemExit):
        distill.main(["recordings", "--events", "synthetic", "--check", "synthetic", "--out", str(tmp_path)])
    assert "checks on the last quarter of each --events recording" in err.getvalue()
    from evconv.errors import StreamError
    from .helpers import FIXTURES, need_fixtures

    need_fixtures()
    with pytest.raises(StreamError, match=r"different sizes \[\(96, 128\), \(128, 128\)\]"):
        distill.labelled(["synthetic", str(FIXTURES / "events/dvs128_lifetime/flip.npz")], 1, 4)
