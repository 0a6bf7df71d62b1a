"""Skip granularity (issue [model zoo] item 5, the paper's comparison with DeltaCNN): the conv FLOPs skipped
exactly (t_p = 0) with evconv's masks (4x4 pixel tiles x 32-channel blocks) against coarser tiles (8x8,
16x16) and a DeltaCNN-style mask (one bit per pixel across all channels), on the same real streams.

    python -m evconv.tools.granularity MODEL --events FILE [FILE...] --encoding count --steps 100
        [--device cpu|cuda] [--masks 4x4,4x4-all,8x8,16x16,pixel] --out DIR

Writes DIR/granularity.md and DIR/granularity.json and prints the table. The work is counted as the
executors count it: per (computed output tile, input channel block) pair, the halo pixel-precise. With
--device cuda each granularity also gets its GPU latency: the Triton executor's captured step at that tile
against the best dense torch run on the card. --masks runs only the masks named (default all: on a GPU
each tile size compiles its own kernels, 16x16 the slowest).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from ..importers import load_model
from ..tiles import TileSpec
from . import run_tool
from .streams import EventStream
from .sweep import GPU_COLUMNS, gpu_card, gpu_cells, run_point
from .tables import markdown_table

# --masks name: (the table's label, tile height, width, channels; None: one block of every layer's channels)
MASKS = {"4x4": ("evconv 4x4 x 32 ch", 4, 4, 32), "4x4-all": ("4x4 x all ch", 4, 4, None),
         "8x8": ("8x8 x 32 ch", 8, 8, 32), "16x16": ("16x16 x 32 ch", 16, 16, 32),
         "pixel": ("DeltaCNN-style 1x1 x all ch", 1, 1, None)}


def granularities(all_channels: int, names=tuple(MASKS)) -> dict[str, TileSpec]:
    """label: tile of each mask named; `all_channels`, the model's widest layer, makes one channel block of
    every layer."""
    return {label: TileSpec(h, w, c or all_channels) for label, h, w, c in (MASKS[name] for name in names)}


def widest(model, events: str, encoding: str) -> int:
    graph = model.bind(model.input_shapes(EventStream(events, encoding, 50.0, 1.0, 1).shapes_for(model)))
    return max(v.shape[1] for v in graph.values.values() if len(v.shape) == 4)


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m evconv.tools.granularity", description=__doc__.splitlines()[0])
    parser.add_argument("model")
    parser.add_argument("--events", nargs="+", required=True)
    parser.add_argument("--encoding", default="count")
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    parser.add_argument("--masks", default=",".join(MASKS), help=f"masks to run, of {', '.join(MASKS)} (default all)")
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    names = args.masks.split(",")
    if not set(names) <= set(MASKS):
        parser.error(f"no mask {', '.join(sorted(set(names) - set(MASKS)))}; masks: {', '.join(MASKS)}")
    model = load_model(args.model)
    points = []
    for events in args.events:
        for name, tile in granularities(widest(model, events, args.encoding), names).items():
            point = run_point(model, events, args.encoding, "element", 0.0, args.steps, args.steps, tile=tile,
                              device=args.device)
            points.append(dict(point, granularity=name))
            print(f"{point['events']}: {name}: {point['conv_skipped']:.1%} skipped "
                  f"(error {point['worst_primary_rel_l2']:.1e})", flush=True)
            text = write(points, Path(args.out), args)  # after every point: a run cut short keeps its points
    print(text)


def write(points: list[dict], out: Path, args) -> str:
    gpu = args.device == "cuda"
    where = f", {gpu_card()}" if gpu else ""
    lines = [f"# Skip granularity at t_p = 0: {Path(args.model).name}, {args.encoding}, {args.steps} steps{where}", ""]
    lines += markdown_table(["recording", "mask", "conv FLOPs skipped", "worst primary rel. L2"] + GPU_COLUMNS * gpu,
                            [[p["events"], p["granularity"], f"{p['conv_skipped']:.1%}",
                              f"{p['worst_primary_rel_l2']:.1e}"] + (gpu_cells(p) if gpu else []) for p in points])
    out.mkdir(parents=True, exist_ok=True)
    text = "\n".join(lines) + "\n"
    (out / "granularity.md").write_text(text)
    (out / "granularity.json").write_text(json.dumps(points, indent=1))
    return text


if __name__ == "__main__":
    raise SystemExit(run_tool(main))
