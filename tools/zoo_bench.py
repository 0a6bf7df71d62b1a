"""The paper's table, measured by evconv: every zoo network (and the FireNet fixtures, when given) on one
real event stream, dense against incremental (issue [model zoo] item 2).

    python -m evconv.tools.zoo_bench [--quick] [--events FILE] [--steps N] [--threshold T] [--fixtures DIR]
        [--device auto|cpu|cuda] [--networks A,B] [--weights DIR] [--batch B] [--voxel voxel|voxel_aligned]
        [--precision fp32|tf32|fp16] [--compile] [--out DIR]

Per network: dense step latency (onnxruntime on the CPU; on a GPU also torch's best dense run, of eager
fp32 and CUDA graphs fp32, fp16 and both channels last, with --compile also torch.compile, and the captured
incremental step), the incremental step (mean, median and p99 with its refreshes), dense and
executed MFLOPs, skipped work, and the primary output's worst relative L2 against onnxruntime's own
recurrence. --batch B runs B streams of the recording (each one window later than the one before) as the
batch rows of one step, dense and incremental alike (latencies are per step of the batch). --voxel
voxel_aligned feeds the voxel-input networks a grid whose bins lie on an absolute time grid (sparse
increments; the default `voxel` slides its bins with the window). The zoo networks are exported at the
stream's size with their random He weights (tools/zoo.py), or the distilled (YOLE: trained) ones of --weights
(tools/distill.py); each row says which. --quick (CI) runs 4 steps of the bundled synthetic scene on
32 x 48 crops.
Writes zoo_bench.md (the paper's layout: a dense and an incremental row per network), zoo_bench.csv and
zoo_bench.png into --out and prints the table.
"""
from __future__ import annotations

import argparse
import csv
import datetime
import json
import platform
import re
import tempfile
from pathlib import Path

import torch

from ..errors import EvconvError
from ..importers import load_model
from ..incremental import IncrementalSession
from ..executors import resolve_device
from . import run_tool
from . import zoo
from .distill import STUDENTS
from .profile import profile_stream, run_name
from .streams import EventStream
from .tables import markdown_table

FIXTURE_MODELS = {"firenet (fixture)": ("models/firenet/firenet_1000_dynamicHW.onnx", "voxel:5"),
                  "event_flow firenet (fixture)": ("models/event_flow_firenet/firenet_flow_cnt2_128x128.onnx", "count")}
QUICK_SIZE = (32, 48)


def weights_label(folder: str | None, name: str) -> str:
    """How a zoo network's weights were made: random, or from --weights, where tools/distill.py trains the
    classifier on labels (the recordings) and distils the others from a teacher."""
    if not zoo.weights_in(folder, name):
        return "random"
    return "trained" if name in STUDENTS["class"] else "distilled"


def _encoding(name: str, voxel: str) -> str:
    (input_name, channels), = zoo.NETWORKS[name].inputs.items()
    return "count" if input_name == "count" else f"{voxel}:{channels}"


def run_report(path: Path, events: str, encoding: str, steps: int, threshold: float, device: str,
               batch: int = 1, precision: str = "fp32", compiled: bool = False) -> tuple[dict, str]:
    """The profile report of `steps` incremental steps of the model at `path` (the stream's windows centred on
    its size, where it was exported at another) on a batch of `batch` streams, its convolutions in `precision`
    on a GPU (`compiled`: torch.compile among the dense runs), and the input's description ("voxel:5 5x128x128",
    "count 8x2x128x128")."""
    stream = EventStream(events, encoding, 50.0, 1.0, steps, batch, fit=True)
    model = stream.model_for(load_model(path))
    shapes = stream.shapes_for(model)
    session = IncrementalSession(model, shapes, threshold=threshold, refresh_every=100, device=device, history=None,
                                 precision=precision if device == "cuda" else None)
    name = session.inputs[0]
    report = profile_stream(session, ({name: x} for x in stream.frames()), compiled=compiled)
    return report, f"{encoding} {'x'.join(map(str, shapes[name][0 if batch > 1 else 1:]))}"


def bench_one(label: str, path: Path, events: str, encoding: str, steps: int, threshold: float, device: str,
              batch: int = 1, precision: str = "fp32", compiled: bool = False) -> dict:
    """One network's row; on a GPU with each dense torch run's time (dense_eager_fp32_ms, ...), the fastest of
    them named (best_dense_gpu_run: "graph fp16")."""
    report, described = run_report(path, events, encoding, steps, threshold, device, batch, precision, compiled)
    totals, error = report["totals"], report["error"]
    dense_gpu = {k: v for k, v in totals.get("dense_gpu", {}).items() if k.endswith("_ms")}
    return dict(network=label, executor=report["executor"], input=described, batch=batch,
                steps=report["steps"], dense_ms=totals["onnxruntime_ms_per_step"], incremental_ms=totals["ms_per_step"],
                incremental_median_ms=totals["ms_per_step_median"], incremental_p99_ms=totals["ms_per_step_p99"],
                captured_ms=totals.get("captured_ms_per_step"),
                best_dense_gpu_ms=totals.get("best_dense_gpu_ms"), dense_mflops=totals["dense_mflops"],
                executed_mflops=totals["executed_mflops"], skipped=totals["skipped_fraction"],
                worst_primary_rel_l2=error["worst_primary_rel_l2"],
                **(dict(precision=precision, best_dense_gpu_run=totals.get("best_dense_gpu_run"),
                        **dense_gpu) if device == "cuda" else {}))


DENSE_RUN = re.compile(r"dense_(eager|graph|compiled)_\w+_ms")  # a row's dense torch runs (not onnxruntime's)


def write(rows: list[dict], out: Path, header: str) -> str:
    out.mkdir(parents=True, exist_ok=True)
    cells = []
    for r in rows:
        fast = f" (captured {r['captured_ms']:.3f})" if r["captured_ms"] is not None else ""
        if r["best_dense_gpu_ms"] is not None:
            runs = " / ".join(run_name(k) for k in r if DENSE_RUN.fullmatch(k) and r[k] is not None)
            best = f": {r['best_dense_gpu_run']}" if "best_dense_gpu_run" in r else ""
            cells.append([r["network"], r["input"], f"dense (torch on the GPU, best of {runs}{best})",
                          f"{r['best_dense_gpu_ms']:.3f}", "", f"{r['dense_mflops']:.1f}", 1, 0])
        cells.append([r["network"], r["input"], "dense (onnxruntime)", f"{r['dense_ms']:.2f}", "",
                      f"{r['dense_mflops']:.1f}", 1, 0])
        precision = f", {r['precision']}" if "precision" in r else ""
        cells.append(["", "", f"incremental ({r['executor']}{precision}, {r['steps']} steps)",
                      f"{r['incremental_ms']:.2f}{fast}",
                      f"{r['incremental_median_ms']:.2f} / {r['incremental_p99_ms']:.2f}", f"{r['executed_mflops']:.1f}",
                      f"{1 - r['skipped']:.3f}", f"{r['worst_primary_rel_l2']:.2e}"])
    lines = [f"# {header}", ""] + markdown_table(["network", "input", "run", "latency (ms/step)", "median / p99 (ms)",
                                                  "MFLOPs", "FLOPs vs dense", "primary rel. L2"], cells)
    lines += [""] + _against_the_paper(rows)
    text = "\n".join(lines) + "\n"
    (out / "zoo_bench.md").write_text(text)
    with open(out / "zoo_bench.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    (out / "zoo_bench.json").write_text(json.dumps(dict(header=header, rows=rows), indent=1))
    _plot(rows, out / "zoo_bench.png", header)
    return text


def _against_the_paper(rows: list[dict]) -> list[str]:
    """The ratios beside the paper's own (its Tables I-III): FLOPs executed and dense / incremental latency
    (> 1: the incremental step is faster)."""
    cells = []
    for r in rows:
        paper = zoo.PAPER_TABLES.get(r["network"].split(" (")[0])
        if paper is None:
            continue
        name, dense_ms, incremental_ms, dense_mflops, incremental_mflops = paper
        gpu = f"{r['best_dense_gpu_ms'] / r['captured_ms']:.2f}x" if r["best_dense_gpu_ms"] and r["captured_ms"] else ""
        cells.append([r["network"], name, f"{incremental_mflops / dense_mflops:.3f}", f"{dense_ms / incremental_ms:.2f}x",
                      f"{1 - r['skipped']:.3f}", f"{r['dense_ms'] / r['incremental_ms']:.2f}x", gpu])
    if not cells:
        return []
    return ["Against the paper (its Tables I-III: RTX 3060, 346x260 or 240x180, its own datasets; speed is dense / "
            "incremental latency, > 1 faster):", ""] + markdown_table(
        ["network", "paper's network", "paper: FLOPs executed", "paper: speed", "evconv: FLOPs executed",
         "evconv CPU: onnxruntime / NumPy", "evconv GPU: best dense / captured"], cells)


def _plot(rows, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4))
    names = [r["network"] for r in rows]
    x = range(len(rows))
    ax.bar([i - 0.2 for i in x], [100 * (1 - r["skipped"]) for r in rows], 0.4, label="FLOPs executed (% of dense)")
    ax.bar([i + 0.2 for i in x], [100 * r["dense_ms"] / r["incremental_ms"] for r in rows], 0.4,
           label="speed vs dense (% , dense / incremental latency)")
    ax.set_xticks(list(x), names, rotation=20, fontsize=7)
    ax.legend(fontsize=7)
    ax.set_title(title, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m evconv.tools.zoo_bench", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="4 steps of the synthetic scene, 32 x 48 crops (CI)")
    parser.add_argument("--events", default="synthetic", help="an event file (default: the bundled synthetic scene)")
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--threshold", type=float, default=0.1)
    parser.add_argument("--fixtures", help="../shared/fixtures: adds both FireNet fixtures to the table")
    parser.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    parser.add_argument("--networks", default=",".join(zoo.PAPER),
                        help="zoo networks (default: the paper's five; empty: none, the --fixtures alone)")
    parser.add_argument("--weights", help="folder of weights, NAME.pt (tools/distill.py: distilled, YOLE trained); "
                        "others random")
    parser.add_argument("--batch", type=int, default=1, help="streams a step, as batch rows (default 1)")
    parser.add_argument("--voxel", default="voxel", choices=("voxel", "voxel_aligned"),
                        help="the voxel encoding of the voxel-input networks (default voxel)")
    parser.add_argument("--precision", default="fp32", choices=("fp32", "tf32", "fp16"),
                        help="the incremental convolutions' precision on a GPU (default fp32: exact)")
    parser.add_argument("--compile", action="store_true",
                        help="add torch.compile (fp16, channels last) to the dense GPU runs (minutes of compiling)")
    parser.add_argument("--out", default="evconv-out/zoo_bench")
    args = parser.parse_args(argv)
    names = [name for name in args.networks.split(",") if name]
    unknown = [name for name in names if name not in zoo.NETWORKS]
    known = f"the zoo's: {', '.join(zoo.NETWORKS)}"
    if unknown:
        raise EvconvError(f"--networks {args.networks!r}: no zoo network {unknown}; {known}")
    if not names and not (args.fixtures and not args.quick):
        raise EvconvError(f"--networks {args.networks!r}: none, and no --fixtures (or --quick, which takes none); "
                          f"{known}")
    device = resolve_device(args.device)
    events, steps, crop = ("synthetic", 4, QUICK_SIZE) if args.quick else (args.events, args.steps, None)
    sensor = EventStream(events, "count", 50.0, 1.0, 1)
    height, width = crop or (sensor.height, sensor.width)
    rows = []
    with tempfile.TemporaryDirectory() as models:  # exported at the stream's size (evflownet: 53 MB)
        cases = [(f"{name} ({weights_label(args.weights, name)})",
                  zoo.export(name, Path(models) / f"{name}.onnx", height, width, zoo.weights_in(args.weights, name)),
                  _encoding(name, args.voxel)) for name in names]
        if args.fixtures and not args.quick:
            cases += [(label, Path(args.fixtures) / path, enc.replace("voxel", args.voxel))
                      for label, (path, enc) in FIXTURE_MODELS.items()]
        card = "no GPU"
        if device == "cuda":
            from ..triton_kernels import _common
            card = f"{torch.cuda.get_device_name()} (dependent launch {'on' if _common.DEPENDENT_LAUNCH else 'off'})"
        streams = f", a batch of {args.batch} streams" if args.batch > 1 else ""
        header = (f"Zoo benchmark: {Path(events).name}{streams}, {steps} steps of 1 ms (50 ms window), t_p "
                  f"{args.threshold}, refresh 100; CPU {platform.processor() or platform.machine()}, {card}; "
                  f"{datetime.date.today()}")
        for label, path, encoding in cases:
            rows.append(bench_one(label, path, events, encoding, steps, args.threshold, device, args.batch,
                                  args.precision, args.compile))
            print(f"{label}: {rows[-1]['incremental_ms']:.1f} ms/step vs {rows[-1]['dense_ms']:.1f} dense, "
                  f"{rows[-1]['skipped']:.1%} skipped, error {rows[-1]['worst_primary_rel_l2']:.1e}", flush=True)
            text = write(rows, Path(args.out), header)  # after every network: a run cut short keeps its rows
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(run_tool(main))
