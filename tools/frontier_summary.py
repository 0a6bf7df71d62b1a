"""One table and one picture per model from the frontier runs of `evconv.tools.sweep` (issue [sparsity]
item 5: "a PNG per model and a Markdown table"), beside the issue's target (>= 80% of the conv FLOPs
skipped at <= 1% primary-output error).

    python -m evconv.tools.frontier_summary results/frontier_* --out results/frontier_summary

Reads DIR/frontier.json of each sweep output folder (the model and encoding of points written before
they carried them come from the first line of DIR/frontier.md), and writes DIR/frontier_summary.md and
DIR/<model>.png into --out: every point of every run, grouped by model, each row naming its source.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from ..errors import EvconvError
from . import run_tool
from .tables import markdown_table

TARGET_SKIPPED, TARGET_ERROR = 0.80, 0.01


def read_points(folder: Path) -> list[dict]:
    """The points of one sweep output folder, each with its model, encoding and source folder."""
    title = (folder / "frontier.md").read_text().splitlines()[0].lstrip("# ").split(", ")
    return [dict({"model": title[0], "encoding": title[1]}, **point, source=folder.name)
            for point in json.loads((folder / "frontier.json").read_text())]


def _refresh(period: int | None) -> str:
    return "n/a" if period is None else str(period or "never")  # (points of early runs did not record it)


def _plot(points: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for recording in sorted({p["events"] for p in points}):
        mine = [p for p in points if p["events"] == recording]
        ax.scatter([100 * p["worst_primary_rel_l2"] for p in mine], [100 * p["conv_skipped"] for p in mine],
                   label=recording, s=18)
    ax.fill_between([0, 100 * TARGET_ERROR], 100 * TARGET_SKIPPED, 100, color="0.85", label="the issue's target")
    ax.set_xscale("symlog", linthresh=0.01)
    ax.set_xlim(left=0)
    ax.set_ylim(-5, 100)
    ax.set_xlabel("worst relative L2 of the primary output vs onnxruntime (%)")
    ax.set_ylabel("conv FLOPs skipped (%)")
    ax.legend(fontsize=7)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m evconv.tools.frontier_summary", description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", help="sweep output folders (each with frontier.json and frontier.md)")
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    out = Path(args.out)
    folders = [Path(f) for f in args.folders]
    for folder in folders:  # (results/frontier_* names this tool's own output folder too)
        if not (folder / "frontier.json").is_file() and folder.resolve() != out.resolve():
            print(f"skipped {folder}: no frontier.json (not a sweep output folder)")
    points = [p for folder in folders if (folder / "frontier.json").is_file() for p in read_points(folder)]
    if not points:
        raise EvconvError(f"no sweep points in {', '.join(args.folders)}: each folder needs the frontier.json "
                          "that `python -m evconv.tools.sweep --out DIR` writes")
    out.mkdir(parents=True, exist_ok=True)
    lines = [f"# The skip-versus-error frontier, every sweep run (target: >= {TARGET_SKIPPED:.0%} skipped at "
             f"<= {TARGET_ERROR:.0%} error)", ""]
    for model in sorted({p["model"] for p in points}):
        mine = sorted((p for p in points if p["model"] == model),
                      key=lambda p: (p["events"], p["encoding"], p["gate"], p["threshold"], -p["steps"]))
        meets = [p for p in mine if p["conv_skipped"] >= TARGET_SKIPPED and p["worst_primary_rel_l2"] <= TARGET_ERROR]
        best = max((p for p in mine if p["worst_primary_rel_l2"] <= TARGET_ERROR), key=lambda p: p["conv_skipped"],
                   default=None)
        lines += [f"## {model}", "", f"{len(mine)} points; {len(meets)} meet the target"
                  + (f"; the most skipped within {TARGET_ERROR:.0%} error: {best['conv_skipped']:.1%} "
                     f"({best['events']}, {best['gate']} t_p {best['threshold']:g})" if best else "") + ".", ""]
        lines += markdown_table(
            ["recording", "encoding", "gate", "t_p", "budget", "steps", "refresh", "conv FLOPs skipped",
             "worst primary rel. L2", "source"],
            [[p["events"], p["encoding"], p["gate"], f"{p['threshold']:g}", f"{p['budget']:g}", p["steps"],
              _refresh(p.get("refresh")), f"{p['conv_skipped']:.1%}", f"{p['worst_primary_rel_l2']:.2e}", p["source"]]
             for p in mine])
        lines.append("")
        _plot(mine, out / f"{Path(model).stem}.png", model)
    text = "\n".join(lines)
    (out / "frontier_summary.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(run_tool(main))
