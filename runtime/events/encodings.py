"""Event encodings: events in a time window -> a (1, C, H, W) float32 tensor.

Each encoding is a sum of per-event contributions, so the tensor of a
sliding window changes by the contributions of the events that enter and
leave it: the increments are built from those events alone (see windows.py).
"""
from __future__ import annotations

import numpy as np

from ..errors import StreamError
from .stream import Events


def _grid(channels: int, ev: Events, flat: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """Sum of weights at flat (channel, y, x) indices -> a (1, C, H, W) float32 tensor."""
    grid = np.bincount(flat, weights=weight, minlength=channels * ev.height * ev.width)
    return grid.astype(np.float32).reshape(1, channels, ev.height, ev.width)


def count_contributions(ev: Events) -> tuple[np.ndarray, np.ndarray]:
    """Flat index and weight of each event in the count encoding: ON counts, then OFF counts."""
    return ((1 - ev.p.astype(np.int64)) * ev.height + ev.y) * ev.width + ev.x, np.ones(len(ev), np.float32)


def frame_contributions(ev: Events) -> tuple[np.ndarray, np.ndarray]:
    """Flat index and weight of each event in the signed frame: +1 ON, -1 OFF."""
    return ev.y.astype(np.int64) * ev.width + ev.x, ev.p.astype(np.float32) * 2 - 1


# additive encodings: name -> (channels, contributions of events)
ADDITIVE = {"count": (2, count_contributions), "frame": (1, frame_contributions)}


def _additive(name: str, ev: Events) -> np.ndarray:
    channels, contributions = ADDITIVE[name]
    return _grid(channels, ev, *contributions(ev))


def event_count(ev: Events, t_start: int, t_end: int, bins: int = 2) -> np.ndarray:
    """Two channels: ON counts, then OFF counts."""
    return _additive("count", ev)


def signed_frame(ev: Events, t_start: int, t_end: int, bins: int = 1) -> np.ndarray:
    """One channel: ON minus OFF counts."""
    return _additive("frame", ev)


def voxel_grid(ev: Events, t_start: int, t_end: int, bins: int = 5) -> np.ndarray:
    """B bins over [t_start, t_end), each event split bilinearly between its two nearest bins, polarity-signed."""
    return _bilinear(ev, (bins - 1) * (ev.t - t_start) / max(t_end - t_start, 1), bins)


def _bilinear(ev: Events, tn: np.ndarray, bins: int) -> np.ndarray:
    """Each event split between bins floor(tn) and floor(tn) + 1 by its position tn in [0, B - 1]."""
    return _grid(bins, ev, *_bilinear_contributions(ev, tn, bins))


def _bilinear_contributions(ev: Events, tn: np.ndarray, bins: int) -> tuple[np.ndarray, np.ndarray]:
    """Flat index and weight of each event's share of its two nearest bins."""
    lower = np.floor(tn).astype(np.int64)
    upper_weight = tn - lower
    polarity = ev.p.astype(np.float64) * 2 - 1
    pixel = ev.y.astype(np.int64) * ev.width + ev.x
    bin_index = np.concatenate([lower, lower + 1])
    keep = bin_index < bins  # an event on the last bin's centre has no upper neighbour
    flat = (bin_index * (ev.height * ev.width) + np.concatenate([pixel, pixel]))[keep]
    weight = np.concatenate([polarity * (1 - upper_weight), polarity * upper_weight])[keep]
    return flat, weight


def aligned_voxel_grid(ev: Events, t_start: int, t_end: int, bins: int = 5) -> np.ndarray:
    """voxel_grid with its bin centres on an absolute time grid of spacing (t_end - t_start) / (B - 1):
    the last centre is the grid point at or before t_end, and an event newer than it counts wholly in the
    last bin. As the window slides, an event keeps its weights (the increment holds only the events that
    enter and leave, as a count's does) until t_end crosses a grid point, where every bin moves down by
    one; at the grid points it equals voxel_grid."""
    if bins == 1:
        return voxel_grid(ev, t_start, t_end, bins)
    return _grid(bins, ev, *aligned_contributions(ev, t_start, t_end, bins))


def aligned_first_centre(t_start: int, t_end: int, bins: int) -> float:
    """The first bin centre of the aligned grid of window [t_start, t_end): the same for every window until
    t_end crosses a grid point."""
    return t_start - t_end % ((t_end - t_start) / (bins - 1))  # (% of floats is exact)


def aligned_contributions(ev: Events, t_start: int, t_end: int, bins: int) -> tuple[np.ndarray, np.ndarray]:
    """Flat index and weight of each event in the aligned voxel grid of [t_start, t_end) (bins > 1): an
    event's weights depend only on the grid, so between grid points a window's grid changes by the
    contributions of the events entering and leaving it (windows.py)."""
    first_centre = aligned_first_centre(t_start, t_end, bins)
    tn = np.minimum((bins - 1) * (ev.t - first_centre) / max(t_end - t_start, 1), bins - 1)
    return _bilinear_contributions(ev, tn, bins)


def timestamp_image(ev: Events, t_start: int, t_end: int, bins: int = 2) -> np.ndarray:
    """Two channels (ON, OFF): the most recent event time in the window, in (0, 1]; 0 where none."""
    out = np.zeros((2, ev.height, ev.width), np.float32)
    channel = 1 - ev.p.astype(np.int64)
    # t is sorted, so the last write per pixel is the most recent
    out[channel, ev.y, ev.x] = (ev.t - t_start + 1) / max(t_end - t_start, 1)
    return out[None]


ENCODINGS = {"voxel": voxel_grid, "voxel_aligned": aligned_voxel_grid, "count": event_count,
             "timestamp": timestamp_image, "frame": signed_frame}


def encode(name: str, ev: Events, t_start: int, t_end: int, bins: int | None = None) -> np.ndarray:
    if name not in ENCODINGS:
        raise StreamError(f"unknown encoding '{name}'; known: {', '.join(ENCODINGS)}")
    return ENCODINGS[name](ev, t_start, t_end, **({} if bins is None else {"bins": bins}))
