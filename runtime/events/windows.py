"""Sliding windows over an event stream: x(n) and its increment x↑(n) = x(n) - x(n-1).

For additive encodings (count, frame) the increment is built from the events
that enter and leave the window, never by re-encoding the window. A voxel
grid's bins are relative to the window start, so sliding it moves every
event's weights: its increment is the difference of two encodings (dense).
An aligned voxel grid is additive between its time grid's points (an event
keeps its weights there): built from the entering and leaving events too,
re-encoded only at a grid point, where every bin moves. The timestamp image
is not additive.

Events may arrive in time-sorted chunks (as from a live camera): only the
events of the current window and the latest chunk are held, so memory stays
bounded however long the stream runs.
"""
from __future__ import annotations

from typing import Iterable, Iterator

import numpy as np

from ..errors import StreamError
from .encodings import ADDITIVE, ENCODINGS, aligned_contributions, aligned_first_centre, encode
from .stream import Events


class StreamWindows:
    """Iterate (x(n), x↑(n)) for windows [t0 + n*step, t0 + n*step + window); x↑(0) is x(0).

    chunks: time-sorted Events chunks, each starting at or after the previous one's last event.
    A window is yielded once an event at or after its end has arrived (or, for the first window,
    when the stream ends). Both arrays are buffers updated in place each step (for additive encodings,
    and an aligned voxel grid between its grid points, work proportional to the events that enter and
    leave; x↑(0) is x(0)'s own buffer): copy them to keep them.
    `peak_buffered` is the most events held at once.
    """

    def __init__(self, chunks: Iterable[Events], encoding: str = "count", window_us: int = 50_000,
                 step_us: int = 1_000, bins: int | None = None, start_us: int | None = None, steps: int | None = None):
        if encoding not in ENCODINGS:
            raise StreamError(f"unknown encoding '{encoding}'; known: {', '.join(ENCODINGS)}")
        if window_us <= 0 or step_us <= 0:
            raise StreamError(f"window ({window_us} us) and step ({step_us} us) must be positive")
        self.chunks, self.encoding, self.bins = chunks, encoding, bins
        self.window_us, self.step_us, self.start_us, self.steps = window_us, step_us, start_us, steps
        self.peak_buffered = 0

    def __iter__(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        chunks = iter(self.chunks)
        held: Events | None = None
        ended = False

        def arrived(t_us: int) -> bool:
            """Pull chunks until an event at or after t_us is held; False if the stream ends first."""
            nonlocal held, ended
            while not ended and (held is None or not len(held) or held.t[-1] < t_us):
                chunk = next(chunks, None)
                if chunk is None:
                    ended = True
                    break
                held = chunk if held is None else _append(held, chunk)
                self.peak_buffered = max(self.peak_buffered, len(held))
            return held is not None and len(held) > 0 and held.t[-1] >= t_us

        arrived(np.iinfo(np.int64).min)
        if held is None:
            raise StreamError("the event stream holds no chunk: nothing to encode")
        t0 = int(held.t[0]) if self.start_us is None and len(held) else int(self.start_us or 0)
        window, step, name, bins = self.window_us, self.step_us, self.encoding, self.bins
        arrived(t0 + window)
        current = encode(name, held.window(t0, t0 + window), t0, t0 + window, bins)
        yield current, current  # x↑(0) is x(0)
        increment = np.zeros(current.shape, current.dtype)  # calloc: pages are touched where events land
        flat_current, flat_increment = current.reshape(-1), increment.reshape(-1)
        touched = np.zeros(0, np.int64)  # where the last increment is non-zero; None: anywhere
        n = 1
        while self.steps is None or n < self.steps:
            lo, hi = t0 + n * step, t0 + n * step + window
            if not arrived(hi):
                return
            contributions = self._contributions(lo, hi, current.shape[1])
            if contributions is not None:
                entering, enter_weight = contributions(held.window(hi - step, hi))
                leaving, leave_weight = contributions(held.window(lo - step, lo))
                if touched is None:
                    increment.fill(0)
                else:
                    flat_increment[touched] = 0
                touched = np.concatenate([entering, leaving])
                np.add.at(flat_increment, touched, np.concatenate([enter_weight, -leave_weight]))
                flat_current[touched] += flat_increment[touched]  # a repeated index writes the same sum again
            else:
                new = encode(name, held.window(lo, hi), lo, hi, bins)
                np.subtract(new, current, out=increment)
                current[...] = new
                touched = None
            held = held.window(lo, np.iinfo(np.int64).max)  # what no later window needs is dropped
            yield current, increment
            n += 1

    def _contributions(self, lo: int, hi: int, bins: int):
        """How the events entering and leaving window [lo, hi) change it, or None where it must be
        re-encoded: an aligned voxel grid's own weights while its grid stays (a grid point ends that).
        bins: the encoded grid's channels (a voxel grid's bins)."""
        if self.encoding in ADDITIVE:
            return ADDITIVE[self.encoding][1]
        if self.encoding != "voxel_aligned" or bins == 1 or (
                aligned_first_centre(lo, hi, bins) != aligned_first_centre(lo - self.step_us, hi - self.step_us, bins)):
            return None
        return lambda ev: aligned_contributions(ev, lo, hi, bins)


def _append(held: Events, chunk: Events) -> Events:
    if len(chunk) and (np.any(np.diff(chunk.t) < 0) or (len(held) and chunk.t[0] < held.t[-1])):
        raise StreamError(f"event chunk out of time order: it starts at t={int(chunk.t[0])} us, "
                          f"before the last event held (t={int(held.t[-1]) if len(held) else 'none'} us) or is unsorted")
    return Events(*(np.concatenate([getattr(held, f), getattr(chunk, f)]) for f in "txyp"), held.width, held.height)


def sliding_windows(events: Events, encoding: str = "count", window_us: int = 50_000, step_us: int = 1_000,
                    bins: int | None = None, start_us: int | None = None, steps: int | None = None
                    ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """StreamWindows over one in-memory recording: every window that ends by its last event (at least one)."""
    return iter(StreamWindows([events], encoding, window_us, step_us, bins, start_us, steps))
