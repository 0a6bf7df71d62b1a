"""First contact with torch's exporters: each common layer pattern after a conv, exported by
torch.onnx.export's torch.export-based exporter (dynamo=True, the default since torch 2.9; it needs
onnxscript) or its older TorchScript one (dynamo=False: most models exported before), then run by evconv
densely against onnxruntime and incrementally (t_p = 0, the NumPy executor or the Triton one, random-walk
steps) against the dense output.

    python -m evconv.tools.export_sweep [--exporters dynamo,torchscript] [--opsets 18,23] [--only NAME,...]
        [--executor numpy|triton] --out DIR

Writes DIR/export_sweep.md and DIR/export_sweep.json and prints the table: per pattern, exporter and opset
the ops the exporter wrote, whether it ran (or who refused: torch's exporter, or evconv naming the node)
and both errors. A pattern torch cannot export is torch's gap, not evconv's; one evconv refuses is work to do.
"""
from __future__ import annotations

import argparse
import collections
import tempfile
from pathlib import Path

import numpy as np
import onnx

from ..errors import EvconvError
from ..importers import load_model
from ..incremental import IncrementalSession
from ..session import compare_with_onnxruntime
from ..validation import random_walk, validate
from . import run_tool, write_report
from .tables import markdown_table

SHAPE = (1, 2, 6, 9)  # the input; the conv makes 4 channels


def patterns(torch):
    """name: f(block, y) of the conv's 4-channel ReLU output y (block: its spare layers)."""
    nn, F = torch.nn, torch.nn.functional
    return {
        "groupnorm": lambda m, y: m.groupnorm(y),
        "gelu_tanh": lambda m, y: F.gelu(y, approximate="tanh"),
        "pixel_shuffle": lambda m, y: F.pixel_shuffle(m.widen(y), 2),
        "nearest_up": lambda m, y: F.interpolate(y, scale_factor=2, mode="nearest"),
        "nearest_exact": lambda m, y: F.interpolate(y, scale_factor=1.7, mode="nearest-exact"),
        "bicubic_align_corners": lambda m, y: F.interpolate(y, size=(7, 9), mode="bicubic", align_corners=True),
        "bilinear_antialias": lambda m, y: F.interpolate(y, scale_factor=0.5, mode="bilinear", antialias=True),
        "adaptive_avg_pool": lambda m, y: F.adaptive_avg_pool2d(y, (3, 4)),
        "avg_pool_ceil": lambda m, y: F.avg_pool2d(y, 3, 2, 1, ceil_mode=True, count_include_pad=False),
        "avg_pool_divisor": lambda m, y: F.avg_pool2d(y, 2, divisor_override=3),
        "max_unpool": lambda m, y: F.max_unpool2d(*F.max_pool2d(y, 2, return_indices=True), 2, output_size=y.shape[2:]),
        "pad_reflect": lambda m, y: F.pad(y, (1, 2, 2, 1), mode="reflect"),
        "pad_circular": lambda m, y: F.pad(y, (1, 1, 1, 1), mode="circular"),
        "pad_value": lambda m, y: F.pad(y, (1, 1, 2, 0), value=0.5),
        "prelu": lambda m, y: m.prelu(y - 0.5),
        "hardtanh": lambda m, y: F.hardtanh(y - 0.5),
        "elu_softplus_mish": lambda m, y: F.elu(y - 1) + F.softplus(y) + F.mish(y),
        "silu_hardswish_hardsigmoid": lambda m, y: F.silu(y) + F.hardswish(y) + F.hardsigmoid(y),
        "gelu_erf_glu": lambda m, y: nn.GELU()(y) + F.glu(torch.cat([y, y], 1), dim=1),
        "where": lambda m, y: torch.where(y > 0.5, y, -y).clamp(min=-0.3, max=0.8),
        "where_of_two": lambda m, y: torch.where(y > y.flip(2), y, y.flip(2)),
        "masked_fill": lambda m, y: y.masked_fill(y > 0.7, 0.0),
        "clamp_by_a_tensor": lambda m, y: torch.clamp(y, min=y.mean()),
        "normalize": lambda m, y: F.normalize(y, dim=1),
        "cosine_similarity": lambda m, y: F.cosine_similarity(y, y.flip(1), dim=1),
        "layer_norm_channels_last": lambda m, y: F.layer_norm(y.permute(0, 2, 3, 1), (4,)).permute(0, 3, 1, 2),
        "layer_norm_chw": lambda m, y: F.layer_norm(y, y.shape[1:]),
        "instance_norm_affine": lambda m, y: m.instancenorm(y),
        "std_var": lambda m, y: y.std(dim=(2, 3), keepdim=True) + y.var(dim=1, keepdim=True),
        "softmax_log_softmax": lambda m, y: F.softmax(y, dim=1) * F.log_softmax(y, dim=-1),
        "logsumexp": lambda m, y: torch.logsumexp(y, dim=1),
        "cumsum": lambda m, y: torch.cumsum(y, dim=2),
        "topk_sort": lambda m, y: torch.topk(y.flatten(1), 5).values.sum() + torch.sort(y, dim=3).values,
        "argmax_gather": lambda m, y: torch.gather(y, 1, y.argmax(dim=1, keepdim=True)),
        "max_with_indices": lambda m, y: torch.max(y, dim=1).values + torch.max(y, dim=1).indices.float(),
        "einsum": lambda m, y: torch.einsum("nchw,nchv->nhwv", y, y),
        "bmm": lambda m, y: torch.bmm(y.flatten(2), y.flatten(2).transpose(1, 2)),
        "grid_sample_flow": lambda m, y: F.grid_sample(y, torch.tanh(y[:, :2].permute(0, 2, 3, 1)), align_corners=False),
        "affine_grid": lambda m, y: F.grid_sample(y, F.affine_grid(torch.tensor([[[0.9, 0.1, 0.05], [-0.1, 0.8, 0.0]]]),
                                                                   list(y.shape), align_corners=False), align_corners=False),
        "meshgrid_coordinates": lambda m, y: y + torch.stack(torch.meshgrid(torch.arange(y.shape[2]), torch.arange(y.shape[3]),
                                                                            indexing="ij")).sum(0).float(),
        "unfold": lambda m, y: F.unfold(y, 3, padding=1).reshape(y.shape[0], -1, y.shape[2], y.shape[3]),
        "roll_flip": lambda m, y: torch.roll(y, 1, dims=3) + torch.flip(y, dims=(2,)),
        "chunk_split_cat": lambda m, y: torch.cat(torch.chunk(y, 2, dim=1)[::-1] + torch.split(y, [1, 3], dim=1), 1),
        "channel_shuffle": lambda m, y: y.reshape(1, 2, 2, 6, 9).transpose(1, 2).reshape(1, 4, 6, 9),
        "conv_same": lambda m, y: F.conv2d(y, torch.ones(2, 4, 3, 3) * 0.1, padding="same"),
        "conv_transpose_groups": lambda m, y: m.up(y),
        "squeeze_excite_gate": lambda m, y: y * torch.sigmoid(y.mean(dim=(2, 3), keepdim=True)).expand_as(y),
        "attention": lambda m, y: F.scaled_dot_product_attention(*[y.flatten(2).transpose(1, 2)[:, None]] * 3).reshape(
            y.shape),
        "gru_head": lambda m, y: m.gru(y.mean(dim=(2, 3)).reshape(1, 1, 4))[0],
    }


def _block(torch, f):
    nn = torch.nn

    class Block(nn.Module):
        def __init__(self):
            super().__init__()
            self.conv, self.widen = nn.Conv2d(2, 4, 3, padding=1), nn.Conv2d(4, 16, 1)
            self.groupnorm, self.instancenorm, self.prelu = nn.GroupNorm(2, 4), nn.InstanceNorm2d(4, affine=True), nn.PReLU(4)
            self.up = nn.ConvTranspose2d(4, 4, 3, stride=2, padding=1, output_padding=1, groups=2)
            self.gru = nn.GRU(4, 3)

        def forward(self, x):
            return f(self, torch.relu(self.conv(x)))

    return Block().eval()


def run_pattern(torch, name: str, f, exporter: str, opset: int, folder: Path, executor: str = "numpy") -> dict:
    """One pattern by one exporter at one opset: the ops written, and evconv's dense and incremental errors or
    its refusal."""
    torch.manual_seed(0)
    path = folder / f"{name}_{exporter}_{opset}.onnx"
    row = dict(pattern=name, exporter=exporter, opset=opset)
    try:
        with torch.no_grad():
            torch.onnx.export(_block(torch, f), (torch.randn(*SHAPE),), str(path), dynamo=exporter == "dynamo",
                              opset_version=opset, input_names=["x"], verbose=False)
    except Exception as exc:  # (torch's exporter raises its own types)
        return dict(row, status="torch cannot export", detail=f"{type(exc).__name__}: {str(exc).splitlines()[0][:160]}")
    row["ops"] = sorted(collections.Counter(n.op_type for n in onnx.load(path).graph.node))
    try:
        model = load_model(str(path))
        feeds = {"x": np.random.default_rng(0).standard_normal(SHAPE).astype(np.float32)}
        row["dense_rel_l2"] = compare_with_onnxruntime(model, feeds)["worst_rel_l2"]
        session = IncrementalSession(model, threshold=0.0, refresh_every=1000, executor=executor)
        row["incremental_rel_l2"] = max(r["rel_l2"] for r in validate(session, random_walk({"x": SHAPE}, 3, 0.2, seed=1)))
    except EvconvError as exc:
        return dict(row, status="evconv refuses", detail=str(exc).splitlines()[0][:200])
    exact = row["dense_rel_l2"] <= 1e-5 and row["incremental_rel_l2"] <= 1e-5
    return dict(row, status="runs" if exact else "runs, off", detail="")


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m evconv.tools.export_sweep", description=__doc__.splitlines()[0])
    parser.add_argument("--exporters", default="dynamo", help="dynamo (the default exporter), torchscript (the "
                        "older one) or both, comma-separated (default dynamo)")
    parser.add_argument("--opsets", default="18,23", help="the exporter's opsets, comma-separated (default 18,23)")
    parser.add_argument("--only", help="patterns to run, comma-separated (default all)")
    parser.add_argument("--executor", default="numpy", choices=("numpy", "triton"),
                        help="the incremental executor (triton: on a GPU, or in Triton's interpreter)")
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    try:
        import onnxscript  # noqa: F401  (torch's exporter needs it)
        import torch
    except ImportError as exc:
        parser.error(f"torch and onnxscript are needed: {exc}")
    table = patterns(torch)
    names = args.only.split(",") if args.only else list(table)
    if not set(names) <= set(table):
        parser.error(f"no pattern {', '.join(sorted(set(names) - set(table)))}; patterns: {', '.join(table)}")
    exporters, opsets = args.exporters.split(","), [int(o) for o in args.opsets.split(",")]
    if not set(exporters) <= {"dynamo", "torchscript"}:
        parser.error(f"--exporters {args.exporters}: dynamo, torchscript or both")
    with tempfile.TemporaryDirectory() as folder:
        rows = [run_pattern(torch, name, table[name], exporter, opset, Path(folder), args.executor)
                for name in names for exporter in exporters for opset in opsets]
    counts = collections.Counter(r["status"] for r in rows)
    title = (f"torch {torch.__version__}'s exporters ({args.exporters}), {len(names)} patterns at opsets {args.opsets}, "
             f"incrementally on the {args.executor} executor: "
             + ", ".join(f"{n} {status}" for status, n in counts.items()))
    cells = [[r["pattern"], r["exporter"], r["opset"], r["status"], ", ".join(r.get("ops", [])),
              f"{r['dense_rel_l2']:.1e}" if "dense_rel_l2" in r else "",
              f"{r['incremental_rel_l2']:.1e}" if "incremental_rel_l2" in r else "", r["detail"]] for r in rows]
    write_report(args.out, "export_sweep", title, markdown_table(
        ["pattern", "exporter", "opset", "status", "ops written", "dense rel. L2", "incremental rel. L2", "detail"], cells), rows)


if __name__ == "__main__":
    raise SystemExit(run_tool(main))
