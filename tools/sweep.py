"""The skip-versus-error frontier: skipped conv FLOPs against the primary output's error, per sparsifier
gate and threshold, on real recordings (issue [sparsity] item 5).

    python -m evconv.tools.sweep MODEL --events FILE [FILE...] --encoding count --gates element,tile,budget
        --thresholds 0,0.1,0.3,1 [--budgets 0.05,0.1,0.2] --steps 200 --out DIR

Writes DIR/frontier.md (a table) and DIR/frontier.png (one curve per gate and recording), and prints the
table. The budget gate runs once per --budgets value (the largest fraction of tiles a sparsifier emits a
step); the other gates ignore it. Each point is one run with a refresh every --refresh steps; skipped FLOPs are over the conv-like
layers (Conv, ConvTranspose, Gemm) on the incremental steps; the error is the worst and mean relative L2
of the primary outputs (not recurrent states) against onnxruntime's own recurrence.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from ..calibration import conv_skipped_fraction
from ..importers import load_model
from ..incremental import IncrementalSession
from ..tiles import TileSpec
from ..validation import primary_summary, validate
from .streams import EventStream
from .tables import markdown_table


def run_point(model, events: str, encoding: str, gate: str, threshold: float, steps: int, refresh: int,
              budget: float = 1.0, tile: TileSpec = TileSpec()) -> dict:
    stream = EventStream(events, encoding, 50.0, 1.0, steps)
    session = IncrementalSession(model, stream.shapes_for(model), threshold=threshold, refresh_every=refresh,
                                 gate=gate, budget=budget, history=None, tile=tile)
    rows = validate(session, ({session.inputs[0]: x} for x in stream.frames()))
    summary = primary_summary(rows)
    return dict(events=Path(events).name, gate=gate, threshold=threshold, budget=budget, steps=len(rows),
                conv_skipped=conv_skipped_fraction(session), worst_primary_rel_l2=summary["worst_primary_rel_l2"],
                mean_primary_rel_l2=summary["mean_primary_rel_l2"], task=summary["task"])


def write(points: list[dict], directory: Path, title: str) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    directory.mkdir(parents=True, exist_ok=True)
    lines = [f"# {title}", ""] + markdown_table(
        ["recording", "gate", "t_p", "budget", "steps", "conv FLOPs skipped", "worst primary rel. L2",
         "mean primary rel. L2"],
        [[p["events"], p["gate"], p["threshold"], p["budget"], p["steps"], f"{p['conv_skipped']:.1%}",
          f"{p['worst_primary_rel_l2']:.2e}", f"{p['mean_primary_rel_l2']:.2e}"] for p in points])
    text = "\n".join(lines) + "\n"
    (directory / "frontier.md").write_text(text)
    (directory / "frontier.json").write_text(json.dumps(points, indent=1))
    fig, ax = plt.subplots(figsize=(7, 4.5))
    curve_of = lambda p: (p["events"], p["gate"], p["budget"])  # noqa: E731
    for key in sorted({curve_of(p) for p in points}):
        curve = sorted((p for p in points if curve_of(p) == key), key=lambda p: p["threshold"])
        ax.plot([100 * p["worst_primary_rel_l2"] for p in curve], [100 * p["conv_skipped"] for p in curve], "o-",
                label=f"{key[0]} {key[1]}" + (f" {key[2]:g}" if key[1] == "budget" else ""))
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
    return text


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m evconv.tools.sweep", description=__doc__.splitlines()[0])
    parser.add_argument("model")
    parser.add_argument("--events", nargs="+", required=True)
    parser.add_argument("--encoding", default="voxel:5")
    parser.add_argument("--gates", default="element,tile")
    parser.add_argument("--thresholds", default="0,0.1,0.3,1")
    parser.add_argument("--budgets", default="0.1", help="tile budgets of the budget gate (default 0.1)")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--refresh", type=int, default=100)
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    model = load_model(args.model)
    points = [run_point(model, events, args.encoding, gate, float(t), args.steps, args.refresh, budget)
              for events in args.events for gate in args.gates.split(",") for t in args.thresholds.split(",")
              for budget in ([float(b) for b in args.budgets.split(",")] if gate == "budget" else [1.0])]
    print(write(points, Path(args.out), f"{Path(args.model).name}, {args.encoding}, 50 ms window, 1 ms step, "
                                        f"refresh {args.refresh}"))


if __name__ == "__main__":
    main()
