"""Soak: a model on a looped recording for many steps, sampling memory (RSS) and the error against
onnxruntime dense, to show that a session's memory stays flat and its error bounded on a stream with no end.

    python -m evconv.tools.soak [MODEL] [--events FILE] [--encoding voxel:5] [--steps 10000] [--every 100]
                                [--threshold 0.1] [--refresh 100] [--out DIR]

The session keeps its default history (the newest 1000 steps), as an application would. When the
recording ends it starts again (the first frame of a pass is one large increment). Writes soak.json
(samples: step, rss_mib, worst primary error and mean skipped fraction of the block), soak.md and soak.png.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

import evconv as ev

from ..incremental import IncrementalSession
from ..validation import validation_rows
from . import run_tool
from .default_model import build_default_model
from .streams import SYNTHETIC, EventStream

WARM_UP = 0.1  # the first tenth of the run: allocators and caches settle


def rss_mib() -> float:
    """This process's resident memory now (not the peak)."""
    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def looped_frames(stream: EventStream, name: str, steps: int):
    """{name: x(n)} for `steps` steps, the recording restarted whenever it ends."""
    done = 0
    while done < steps:
        passed = 0
        for x in stream.frames():
            yield {name: x}
            done, passed = done + 1, passed + 1
            if done == steps:
                return
        if not passed:
            raise ev.errors.EvconvError(f"{stream.source}: no window of {stream.window_ms:g} ms fits the recording")


def soak(session: IncrementalSession, frames, every: int, steps: int, on_sample=None) -> dict:
    samples, worst, skipped, start = [], 0.0, [], time.perf_counter()
    for row, _ in validation_rows(session, frames):
        worst = max(worst, row["primary_rel_l2"])
        if not row["refreshed"]:
            skipped.append(row["skipped_fraction"])
        if (row["step"] + 1) % every == 0 or row["step"] + 1 == steps:
            samples.append(dict(step=row["step"] + 1, rss_mib=rss_mib(), worst_primary_rel_l2=worst,
                                mean_skipped_fraction=float(np.mean(skipped)) if skipped else 0.0))
            worst, skipped = 0.0, []
            if on_sample:
                on_sample(samples[-1])
    warm = [s for s in samples if s["step"] >= WARM_UP * steps] or samples
    return dict(steps=steps, every=every, seconds=time.perf_counter() - start, samples=samples,
                rss_after_warm_up_mib=warm[0]["rss_mib"], rss_end_mib=samples[-1]["rss_mib"],
                rss_growth_mib=samples[-1]["rss_mib"] - warm[0]["rss_mib"],
                rss_range_after_warm_up_mib=max(s["rss_mib"] for s in warm) - min(s["rss_mib"] for s in warm),
                worst_primary_rel_l2=max(s["worst_primary_rel_l2"] for s in samples))


def write(report: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    (out / "soak.json").write_text(json.dumps(report, indent=1))
    steps = [s["step"] for s in report["samples"]]
    fig, (memory, error) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    memory.plot(steps, [s["rss_mib"] for s in report["samples"]])
    memory.set_ylabel("RSS (MiB)")
    memory.axvline(WARM_UP * report["steps"], color="grey", linestyle=":", label="end of warm-up")
    memory.legend()
    error.semilogy(steps, [max(s["worst_primary_rel_l2"], 1e-12) for s in report["samples"]])
    error.set_ylabel(f"worst primary rel. L2 per {report['every']} steps")
    error.set_xlabel("step")
    fig.suptitle(f"{Path(report['model']).name} on looped {Path(report['events']).name}, t_p = {report['threshold']}")
    fig.tight_layout()
    fig.savefig(out / "soak.png", dpi=100)
    plt.close(fig)
    lines = [f"# Soak: {report['model']} on looped {report['events']} ({report['encoding']})", "",
             f"{report['steps']} steps, t_p = {report['threshold']}, refresh every {report['refresh']}, "
             f"{report['seconds']:.0f} s; evconv commit {report.get('commit', '?')}, {report['date']}", "",
             "| what | value |", "| --- | --- |"]
    for key in ("rss_after_warm_up_mib", "rss_end_mib", "rss_growth_mib", "rss_range_after_warm_up_mib",
                "worst_primary_rel_l2"):
        lines.append(f"| {key} | {report[key]:.4g} |")
    (out / "soak.md").write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m evconv.tools.soak", description=__doc__.splitlines()[0])
    parser.add_argument("model", nargs="?", default="default", help="an .onnx file (default: the bundled model)")
    parser.add_argument("--events", default=SYNTHETIC, help="the recording to loop (default: the synthetic scene)")
    parser.add_argument("--encoding", default="voxel:5")
    parser.add_argument("--steps", type=int, default=10000)
    parser.add_argument("--every", type=int, default=100, help="steps per sample")
    parser.add_argument("--threshold", type=float, default=0.1)
    parser.add_argument("--refresh", type=int, default=100)
    parser.add_argument("--out", default="evconv-soak")
    args = parser.parse_args(argv)
    stream = EventStream(args.events, args.encoding, 50.0, 1.0)
    model = ev.load_model(build_default_model(stream.height, stream.width) if args.model == "default" else args.model)
    session = IncrementalSession(model, stream.shapes_for(model), threshold=args.threshold, refresh_every=args.refresh)
    frames = looped_frames(stream, session.inputs[0], args.steps)
    show = lambda s: print(f"step {s['step']}: RSS {s['rss_mib']:.1f} MiB, worst error {s['worst_primary_rel_l2']:.2e}",  # noqa: E731
                           flush=True)
    report = dict(model=args.model, events=args.events, encoding=args.encoding, threshold=args.threshold,
                  refresh=args.refresh, date=time.strftime("%Y-%m-%d"), commit=os.environ.get("EVCONV_COMMIT", "?"),
                  **soak(session, frames, args.every, args.steps, show))
    write(report, Path(args.out))
    print((Path(args.out) / "soak.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(run_tool(main))
