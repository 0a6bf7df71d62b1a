"""Encode + increment throughput on event files, against real time (events/s and x real time).

    python -m tools.bench_events FILE [FILE ...] [--encoding count] [--window 50] [--step 1] [--repeat 5]

Each file is run --repeat times: the first run (cold: fresh memory is page-faulted in) and the best.
"""
from __future__ import annotations

import argparse
import time

from ..events import read_events, sliding_windows
from . import run_tool
from .streams import parse_encoding


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("files", nargs="+")
    parser.add_argument("--encoding", default="count")
    parser.add_argument("--window", type=float, default=50.0)
    parser.add_argument("--step", type=float, default=1.0)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args(argv)
    encoding, bins = parse_encoding(args.encoding)
    print("| file | sensor | events | span (ms) | steps | first run (ms) | best (ms) | events/s (best) "
          "| x real time (first) | x real time (best) |")
    print("| --- " * 10 + "|")
    for path in args.files:
        ev = read_events(path)
        times = []
        for _ in range(args.repeat):
            start = time.perf_counter()
            steps = sum(1 for _ in sliding_windows(ev, encoding, int(args.window * 1000), int(args.step * 1000), bins))
            times.append(time.perf_counter() - start)
        span = (ev.t[-1] - ev.t[0]) / 1e6
        # real time of the stream processed: the first window plus the slid steps
        covered = (args.window + (steps - 1) * args.step) / 1000
        first, best = times[0], min(times)
        print(f"| {path.split('/')[-1]} | {ev.width}x{ev.height} | {len(ev)} | {span * 1e3:.0f} | {steps} "
              f"| {first * 1e3:.1f} | {best * 1e3:.1f} | {len(ev) / best:,.0f} | {covered / first:.1f} "
              f"| {covered / best:.1f} |")


if __name__ == "__main__":
    raise SystemExit(run_tool(main))
