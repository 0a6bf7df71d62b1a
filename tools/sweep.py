"""The skip-versus-error frontier: skipped conv FLOPs against the primary output's error, per sparsifier
gate and threshold, on real recordings (issue [sparsity] item 5), and the paper's ablations over the
threshold, the step length and the refresh period (issue [model zoo] item 3).

    python -m evconv.tools.sweep MODEL --events FILE [FILE...] --encoding count --gates element,tile,budget
        --thresholds 0,0.1,0.3,1 [--budgets 0.05,0.1,0.2] [--step-ms 1,2,5,10] [--refresh 20,100,500,never]
        --steps 200 --out DIR

Writes DIR/frontier.md (a table) and DIR/frontier.png (one curve per gate and recording), and prints the
table. The budget gate runs once per --budgets value (the largest fraction of tiles a sparsifier emits a
step); the other gates ignore it. Each point is one run of the cross product of the lists; skipped FLOPs
are over the conv-like layers (Conv, ConvTranspose, Gemm) on the incremental steps; the error is the worst
and mean relative L2 of the primary outputs (not recurrent states) against onnxruntime's own recurrence;
the latency is the median step of the executor (numpy; with --device cuda the Triton executor's eager step
with stats) against onnxruntime's dense run on this machine's CPU; with --device cuda also the captured step
(no stats) replayed on the stream's last increments against the best dense torch run on the card. Where
t_p, the step or the refresh period takes several values, DIR/ablation.png draws skipped FLOPs, error and
latency against each of them.
"""
from __future__ import annotations

import argparse
import json
from collections import deque
from itertools import product
from pathlib import Path

import numpy as np

from ..calibration import conv_skipped_fraction
from ..importers import load_model
from ..incremental import IncrementalSession
from ..tiles import TileSpec
from ..validation import primary_summary, validate
from . import run_tool
from .streams import EventStream
from .tables import markdown_table


def run_point(model, events: str, encoding: str, gate: str, threshold: float, steps: int, refresh: int,
              budget: float = 1.0, tile: TileSpec = TileSpec(), step_ms: float = 1.0, device: str = "cpu",
              precision: str | None = None, window_ms: float = 50.0) -> dict:
    """One run: `steps` steps of `step_ms` over a `window_ms` window, a dense refresh every `refresh` (0: never);
    on device "cuda" the Triton executor, refreshed by the torch dense one (the error is still onnxruntime's)."""
    stream = EventStream(events, encoding, window_ms, step_ms, steps)
    session = IncrementalSession(model, stream.shapes_for(model), threshold=threshold, refresh_every=refresh,
                                 gate=gate, budget=budget, history=None, tile=tile, device=device, precision=precision)
    name, last = session.inputs[0], deque(maxlen=GPU_TIMED + 1)  # the frames the GPU timing replays

    def feeds():
        for x in stream.frames():
            if device == "cuda":
                last.append(x.copy())
            yield {name: x}
    rows = validate(session, feeds())
    summary = primary_summary(rows)
    incremental = [r["seconds"] for r in rows if not r["refreshed"]] or [r["seconds"] for r in rows]
    point = dict(model=Path(str(model.source)).name, encoding=encoding, events=Path(events).name, device=device,
                 precision=session.executor.precision, gate=gate, threshold=threshold, budget=budget, steps=len(rows),
                 step_ms=step_ms, window_ms=window_ms, refresh=refresh, ms_per_step=1e3 * float(np.median(incremental)),
                 dense_ms=1e3 * float(np.median([r["reference_seconds"] for r in rows])),
                 conv_skipped=conv_skipped_fraction(session), worst_primary_rel_l2=summary["worst_primary_rel_l2"],
                 mean_primary_rel_l2=summary["mean_primary_rel_l2"], task=summary["task"])
    if device == "cuda":  # the GPU latency of this point: its captured step on the stream's last increments
        import torch

        from .bench_gpu import best_dense, captured_step_ms, dense_baselines

        frames = list(last)
        dense = dense_baselines(session, frames[-1])
        point.update(captured_step_ms=captured_step_ms(session, [torch.from_numpy(b - a).cuda()
                                                                 for a, b in zip(frames, frames[1:])]),
                     best_dense_gpu_ms=best_dense(dense)[1])
    return point


def write(points: list[dict], directory: Path, title: str) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    directory.mkdir(parents=True, exist_ok=True)
    gpu = all("captured_step_ms" in p for p in points)
    lines = [f"# {title}", ""] + markdown_table(
        ["recording", "gate", "t_p", "budget", "step (ms)", "refresh", "steps", "conv FLOPs skipped",
         "worst primary rel. L2", "mean primary rel. L2", "ms/step (median)", "dense ms (onnxruntime)"]
        + GPU_COLUMNS * gpu,
        [[p["events"], p["gate"], p["threshold"], p["budget"], p["step_ms"], p["refresh"] or "never", p["steps"],
          f"{p['conv_skipped']:.1%}", f"{p['worst_primary_rel_l2']:.2e}", f"{p['mean_primary_rel_l2']:.2e}",
          f"{p['ms_per_step']:.2f}", f"{p['dense_ms']:.2f}"] + (gpu_cells(p) if gpu else []) for p in points])
    text = "\n".join(lines) + "\n"
    (directory / "frontier.md").write_text(text)
    (directory / "frontier.json").write_text(json.dumps(points, indent=1))
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for key in sorted({_curve(p) for p in points}):
        curve = sorted((p for p in points if _curve(p) == key), key=lambda p: p["threshold"])
        ax.plot([100 * p["worst_primary_rel_l2"] for p in curve], [100 * p["conv_skipped"] for p in curve], "o-",
                label=_label(curve[0]))
    ax.axvline(1.0, color="0.7", lw=0.8)
    ax.set_xscale("symlog", linthresh=0.01)
    ax.set_xlabel("worst relative L2 of the primary output vs onnxruntime (%)")
    ax.set_ylabel("conv FLOPs skipped (%)")
    ax.set_ylim(-5, 100)
    ax.set_xlim(left=0)
    ax.legend(fontsize=7)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(directory / "frontier.png", dpi=100)
    plt.close(fig)
    swept = [key for key in ABLATED if len({p[key] for p in points}) > 1]
    if swept:
        _plot_ablation(plt, points, swept, directory / "ablation.png", title)
    return text


GPU_TIMED = 4  # increments the captured step is timed on
GPU_COLUMNS = ["captured step (GPU ms)", "best dense (GPU ms)", "dense / captured"]


def gpu_cells(point: dict) -> list[str]:
    """A GPU point's captured step, the best dense torch run on the same card, and their ratio."""
    return [f"{point['captured_step_ms']:.3f}", f"{point['best_dense_gpu_ms']:.3f}",
            f"{point['best_dense_gpu_ms'] / point['captured_step_ms']:.2f}x"]


ABLATED = {"threshold": "t_p", "step_ms": "step (ms)", "refresh": "refresh period (steps, 0: never)"}


def _curve(point: dict) -> tuple:
    return point["events"], point["gate"], point["budget"], point["step_ms"], point["refresh"]


def _label(point: dict) -> str:
    label = f"{point['events']} {point['gate']}" + (f" {point['budget']:g}" if point["gate"] == "budget" else "")
    return label + f" {point['step_ms']:g} ms, refresh {point['refresh'] or 'never'}"


def _plot_ablation(plt, points: list[dict], swept: list[str], path: Path, title: str) -> None:
    """Per swept parameter, skipped FLOPs, error and latency against it, one line per other setting."""
    metrics = {"conv_skipped": "conv FLOPs skipped (%)", "worst_primary_rel_l2": "worst primary rel. L2 (%)",
               "ms_per_step": "ms/step (median)"}
    fig, axes = plt.subplots(len(swept), len(metrics), figsize=(11, 3.2 * len(swept)), squeeze=False)
    for row, key in zip(axes, swept):
        others = [k for k in ("events", "gate", "budget", *ABLATED) if k != key]
        setting_of = lambda p: tuple(p[k] for k in others)  # noqa: E731
        order = (lambda p: p["refresh"] or float("inf")) if key == "refresh" else (lambda p: p[key])
        for setting in sorted({setting_of(p) for p in points}):
            line = sorted((p for p in points if setting_of(p) == setting), key=order)
            if len(line) < 2:
                continue
            xs = [str(p[key] or "never") if key == "refresh" else f"{p[key]:g}" for p in line]
            label = " ".join(f"{k}={v}" for k, v in zip(others, setting) if k != "budget" or line[0]["gate"] == "budget")
            for ax, metric in zip(row, metrics):
                scale = 1 if metric == "ms_per_step" else 100
                ax.plot(xs, [scale * p[metric] for p in line], "o-", label=label)
        for ax, label in zip(row, metrics.values()):
            ax.set_xlabel(ABLATED[key])
            ax.set_ylabel(label)
        row[0].legend(fontsize=6)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m evconv.tools.sweep", description=__doc__.splitlines()[0])
    parser.add_argument("model")
    parser.add_argument("--events", nargs="+", required=True)
    parser.add_argument("--encoding", default="voxel:5")
    parser.add_argument("--gates", default="element,tile")
    parser.add_argument("--thresholds", default="0,0.1,0.3,1")
    parser.add_argument("--budgets", default="0.1", help="tile budgets of the budget gate (default 0.1)")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--step-ms", default="1", help="step lengths in ms (default 1)")
    parser.add_argument("--window-ms", type=float, default=50.0,
                        help="the window in ms (default 50; shorter for recordings shorter than a window and the steps)")
    parser.add_argument("--refresh", default="100", help="refresh periods in steps, 'never' for none (default 100)")
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu",
                        help="cpu (the NumPy executor, default) or cuda (the Triton executor)")
    parser.add_argument("--precision", choices=("fp32", "tf32", "fp16"), help="of the convs on cuda (default fp32)")
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    model = load_model(args.model)
    try:
        thresholds = [float(t) for t in args.thresholds.split(",")]
        step_lengths = [float(s) for s in args.step_ms.split(",")]
        refreshes = [0 if r == "never" else int(r) for r in args.refresh.split(",")]
        budgets = [float(b) for b in args.budgets.split(",")]
    except ValueError as exc:
        parser.error(f"--thresholds, --step-ms, --refresh and --budgets are comma-separated numbers ({exc})")
    runs = [(events, gate, budget) for events in args.events for gate in args.gates.split(",")
            for budget in (budgets if gate == "budget" else [1.0])]
    where = f"{gpu_card()}, {args.precision or 'fp32'}" if args.device == "cuda" else "NumPy on the CPU"
    title = (f"{Path(args.model).name}, {args.encoding}, {args.window_ms:g} ms window, {args.steps} steps, "
             f"step {args.step_ms} ms, refresh {args.refresh} ({where})")
    points = []
    for (events, gate, budget), threshold, step_ms, refresh in product(runs, thresholds, step_lengths, refreshes):
        points.append(run_point(model, events, args.encoding, gate, threshold, args.steps, refresh, budget,
                                step_ms=step_ms, device=args.device, precision=args.precision,
                                window_ms=args.window_ms))
        print(f"{_label(points[-1])} t_p {threshold:g}: {points[-1]['conv_skipped']:.1%} skipped, "
              f"error {points[-1]['worst_primary_rel_l2']:.1e}", flush=True)
        text = write(points, Path(args.out), title)  # after every point: a long sweep cut short keeps its points
    print(text)


def gpu_card() -> str:
    import torch

    return torch.cuda.get_device_name()


if __name__ == "__main__":
    raise SystemExit(run_tool(main))
