"""The Delayed Multires-UNet's claim (issue [model zoo] item 4): per-layer increment sparsity of EV-FlowNet's
UNet against the Delayed UNet (tools/zoo.py) on the same event stream.

    python -m evconv.tools.delayed_unet [--events FILE] [--steps N] [--threshold T] [--size HxW] [--weights DIR]
        [--out DIR]

In a UNet every decoder level takes the upsampled output of the coarser level, whose receptive field covers
the whole image, so one event makes the whole decoder active; the Delayed UNet feeds each level only its
skip connection and the upsampled coarser prediction. Both networks run the same stream at the same size
with random He weights, or the distilled ones of --weights (tools/distill.py). Writes DIR/delayed_unet.md (per
block: mean active-tile fraction and skipped conv FLOPs), delayed_unet.json (per layer) and
delayed_unet.png (per conv layer, active tiles of both networks) and prints the table.
"""
from __future__ import annotations

import argparse
import datetime
import json
import tempfile
from pathlib import Path

from . import run_tool
from . import zoo
from .streams import EventStream
from .tables import markdown_table
from .zoo_bench import run_report

NETWORKS = ("evflownet", "delayed_unet")  # on counts: these names with "_count" (tools/zoo.py)
CONV_OPS = ("Conv", "ConvTranspose")


def block_of(node: str) -> str:
    """The module a torch-exported node belongs to: "/decoders.1/conv/Conv" -> "decoders.1"."""
    parts = [p for p in node.split("/") if p]
    return parts[0] if len(parts) > 1 else "(top)"


def conv_layers(report: dict) -> list[dict]:
    return [l for l in report["layers"] if l["op"] in CONV_OPS]


def block_rows(network: str, layers: list[dict]) -> list[list]:
    rows = []
    for block in dict.fromkeys(block_of(l["node"]) for l in layers):
        members = [l for l in layers if block_of(l["node"]) == block]
        dense = sum(l["dense_mflops"] for l in members)
        executed = sum(l["executed_mflops"] for l in members)
        active = sum(l["active_tile_fraction"] for l in members) / len(members)
        rows.append([network, block, len(members), f"{active:.1%}", f"{1 - executed / dense:.1%}" if dense else "-",
                     f"{dense:.1f}"])
    return rows


def plot(layers: dict[str, list[dict]], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(layers), 1, figsize=(9, 2.6 * len(layers)), squeeze=False, sharey=True)
    for ax, (network, rows) in zip(axes[:, 0], layers.items()):
        decoder = ["decoders" in block_of(l["node"]) or block_of(l["node"]) == "final" for l in rows]
        ax.bar(range(len(rows)), [100 * l["active_tile_fraction"] for l in rows],
               color=["C3" if d else "C0" for d in decoder])
        ax.set_xticks(range(len(rows)), [l["node"].strip("/").replace("/Conv", "") for l in rows], rotation=90,
                      fontsize=5)
        ax.set_ylabel("active tiles (%)")
        ax.set_title(f"{network} (red: decoder and final convs)", fontsize=8)
    fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m evconv.tools.delayed_unet", description=__doc__.splitlines()[0])
    parser.add_argument("--events", default="synthetic", help="an event file (default: the bundled synthetic scene)")
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--threshold", type=float, default=0.1)
    parser.add_argument("--size", help="HxW: the networks' input size, the windows centred on it (default: the "
                        "stream's sensor size)")
    parser.add_argument("--weights", help="folder of distilled weights, NAME.pt (tools/distill.py); else random")
    parser.add_argument("--encoding", choices=("voxel:5", "count"), default="voxel:5",
                        help="the UNets' input: 5-bin voxel grids (default) or 2-channel event counts")
    parser.add_argument("--out", default="evconv-out/delayed_unet")
    args = parser.parse_args(argv)
    sensor = EventStream(args.events, "count", 50.0, 1.0, 1)
    height, width = map(int, args.size.split("x")) if args.size else (sensor.height, sensor.width)
    layers, totals = {}, {}
    networks = [n + ("_count" if args.encoding == "count" else "") for n in NETWORKS]
    with tempfile.TemporaryDirectory() as models:
        for network in networks:
            path = zoo.export(network, Path(models) / f"{network}.onnx", height, width,
                              zoo.weights_in(args.weights, network))
            report, described = run_report(path, args.events, args.encoding, args.steps, args.threshold, "cpu")
            layers[network], totals[network] = conv_layers(report), report["totals"]
            print(f"{network}: {report['totals']['skipped_fraction']:.1%} of the FLOPs skipped, primary error "
                  f"{report['error']['worst_primary_rel_l2']:.1e}", flush=True)
    title = (f"UNet vs Delayed UNet: {Path(args.events).name}, {args.encoding} {height}x{width}, {args.steps} steps "
             f"of 1 ms, t_p {args.threshold}, weights: "
             + ", ".join(f"{n} {'distilled' if zoo.weights_in(args.weights, n) else 'random He'}" for n in networks)
             + f"; {datetime.date.today()}")
    cells = [row for network in networks for row in block_rows(network, layers[network])]
    cells += [[network, "all layers", "", "", f"{totals[network]['skipped_fraction']:.1%}",
               f"{totals[network]['dense_mflops']:.1f}"] for network in networks]
    lines = [f"# {title}", ""] + markdown_table(["network", "block", "convs", "mean active tiles",
                                                 "conv FLOPs skipped", "dense MFLOPs"], cells)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "delayed_unet.md").write_text("\n".join(lines) + "\n")
    (out / "delayed_unet.json").write_text(json.dumps(dict(title=title, layers=layers, totals=totals), indent=1))
    plot(layers, out / "delayed_unet.png", title)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(run_tool(main))
