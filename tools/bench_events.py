"""Encode + increment throughput on event files, against real time (events/s and x real time).

    python -m tools.bench_events FILE [FILE ...] [--encoding count] [--window 50] [--step 1]
"""
from __future__ import annotations

import argparse
import time

from runtime.events import read_events, sliding_windows
from tools.streams import parse_encoding


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("files", nargs="+")
    parser.add_argument("--encoding", default="count")
    parser.add_argument("--window", type=float, default=50.0)
    parser.add_argument("--step", type=float, default=1.0)
    args = parser.parse_args(argv)
    encoding, bins = parse_encoding(args.encoding)
    print("| file | sensor | events | span (ms) | steps | encode+increment (s) | events/s | x real time |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for path in args.files:
        ev = read_events(path)
        start = time.perf_counter()
        steps = sum(1 for _ in sliding_windows(ev, encoding, int(args.window * 1000), int(args.step * 1000), bins))
        seconds = time.perf_counter() - start
        span = (ev.t[-1] - ev.t[0]) / 1e6
        # real time of the stream processed: the slid span (steps x step), at least the first window
        covered = max(steps * args.step / 1000, args.window / 1000)
        print(f"| {path.split('/')[-1]} | {ev.width}x{ev.height} | {len(ev)} | {span * 1e3:.0f} | {steps} "
              f"| {seconds:.3f} | {len(ev) / seconds:,.0f} | {covered / seconds:.1f} |")


if __name__ == "__main__":
    main()
