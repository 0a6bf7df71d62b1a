"""Readers from the field's event formats into one Events array (t in microseconds, sorted).

Text (Event Camera Dataset: `t x y p`, seconds), NumPy (.npz arrays or a
structured .npy), HDF5 (events/{x,y,t,p} or events/{xs,ys,ts,ps}; DSEC's
t_offset), AEDAT 4 (through the `aedat` package) and Prophesee EVT 3.0 raw
(through `expelliarmus`). Every reader ends in `validate`, which rejects
what would silently give wrong tensors. `iter_events` reads the same files
in chunks, for streams longer than memory.
"""
from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import numpy as np

from ..errors import EvconvError
from .stream import Events


class EventFileError(EvconvError):
    """An event file that cannot be read, or events that break the stream's rules."""


def validate(t, x, y, p, width=None, height=None, source="events") -> Events:
    t, x, y, p = (np.asarray(a) for a in (t, x, y, p))
    if not (len(t) == len(x) == len(y) == len(p)):
        raise EventFileError(f"{source}: t, x, y, p have different lengths {len(t)}, {len(x)}, {len(y)}, {len(p)}")
    if np.issubdtype(t.dtype, np.floating) and not np.all(np.isfinite(t)):
        raise EventFileError(f"{source}: {np.count_nonzero(~np.isfinite(t))} timestamps are NaN or infinite")
    t = t.astype(np.int64)
    if len(t) and t.min() < 0:
        raise EventFileError(f"{source}: negative timestamps (first at index {int(np.argmax(t < 0))})")
    if len(t) > 1 and np.any(np.diff(t) < 0):
        raise EventFileError(f"{source}: timestamps are not sorted (first decrease at index "
                             f"{int(np.argmax(np.diff(t) < 0)) + 1}); sort the events by time first")
    if np.any(x < 0) or np.any(y < 0):
        raise EventFileError(f"{source}: negative coordinates")
    values = set(np.unique(p).tolist()) if len(p) else set()
    if values <= {0, 1} or values <= {False, True}:
        p = p.astype(np.uint8)
    elif values <= {-1, 1}:
        p = (p > 0).astype(np.uint8)
    else:
        raise EventFileError(f"{source}: polarity values {sorted(values)[:5]} are neither 0/1 nor -1/+1")
    width = int(width) if width is not None else (int(x.max()) + 1 if len(x) else 1)
    height = int(height) if height is not None else (int(y.max()) + 1 if len(y) else 1)
    if len(x) and (x.max() >= width or y.max() >= height):
        raise EventFileError(f"{source}: coordinates up to x={int(x.max())}, y={int(y.max())} lie outside the "
                             f"{width}x{height} sensor")
    return Events(t, x.astype(np.uint16), y.astype(np.uint16), p, width, height)


# Each format is one decoder: (path, chunk events, options) -> (sensor (width, height) or None, an
# iterator of raw (t in us, x, y, p) chunks). read_events joins the chunks; iter_events validates each.

def _text(path, chunk, **_):
    """`t x y p` per line, t in seconds; no sensor size in the file."""
    rows_per_read = min(chunk, 1_000_000)  # loadtxt allocates max_rows up front

    def chunks():
        with open(path) as f:
            while True:
                rows = np.loadtxt(f, max_rows=rows_per_read, ndmin=2)
                if rows.size == 0:
                    return
                if rows.shape[1] != 4:
                    raise EventFileError(f"{path}: expected 4 columns 't x y p', found {rows.shape[1]}")
                yield (np.round(rows[:, 0] * 1e6), rows[:, 1].astype(np.int64), rows[:, 2].astype(np.int64),
                       rows[:, 3].astype(np.int64))
                if len(rows) < rows_per_read:
                    return
    return None, chunks()


def _fields(get, names, source):
    for t, x, y, p in (("t", "x", "y", "p"), ("ts", "xs", "ys", "ps"), ("timestamp", "x", "y", "polarity")):
        if {t, x, y, p} <= set(names):
            return get(t), get(x), get(y), get(p)
    raise EventFileError(f"{source}: no t/x/y/p (or ts/xs/ys/ps) arrays; found {sorted(names)[:8]}")


def _slices(arrays, chunk):
    total = len(arrays[0])
    for lo in range(0, max(total, 1), chunk):
        yield tuple(a[lo:lo + chunk] for a in arrays)


def _numpy(path, chunk, **_):
    """.npz arrays (with optional width/height) or a structured .npy (memory-mapped)."""
    if Path(path).suffix.lower() == ".npy":
        data = np.load(path, mmap_mode="r", allow_pickle=False)
        if data.dtype.names is None:
            raise EventFileError(f"{path}: a plain array; expected a structured array with fields t, x, y, p")
        return None, _slices(_fields(lambda k: data[k], data.dtype.names, path), chunk)
    with np.load(path, allow_pickle=False) as data:
        arrays = _fields(lambda k: data[k], data.files, path)
        sensor = (int(data["width"]), int(data["height"])) if {"width", "height"} <= set(data.files) else None
    return sensor, _slices(arrays, chunk)


def _hdf5(path, chunk, time_unit=None, **_):
    """events/{x,y,t,p} or events/{xs,ys,ts,ps}; DSEC's t_offset; sensor_resolution (height, width).
    time_unit "s" or "us"; by default float timestamps with fractions are seconds, integral ones microseconds."""
    import h5py

    f = h5py.File(path, "r")
    if "events" not in f:
        keys = sorted(f.keys())
        f.close()
        raise EventFileError(f"{path}: no 'events' group; found {keys}")
    resolution = f.attrs.get("sensor_resolution")
    sensor = (int(resolution[1]), int(resolution[0])) if resolution is not None else None

    def chunks():
        with f:
            group = f["events"]
            t_ds, x_ds, y_ds, p_ds = _fields(lambda k: group[k], group.keys(), path)
            offset = f["t_offset"][()] if "t_offset" in f else 0  # DSEC: t is relative to t_offset
            seconds = time_unit == "s"
            for lo in range(0, max(len(t_ds), 1), chunk):
                t = t_ds[lo:lo + chunk] + offset
                if lo == 0 and time_unit is None:  # decided once, from the first chunk
                    seconds = np.issubdtype(t.dtype, np.floating) and bool(np.any(t % 1))
                yield (np.round(t * 1e6) if seconds else t), x_ds[lo:lo + chunk], y_ds[lo:lo + chunk], p_ds[lo:lo + chunk]
    return sensor, chunks()


def _aedat4(path, chunk, **_):
    import aedat

    decoder = aedat.Decoder(str(path))
    streams = [s for s in decoder.id_to_stream().values() if s["type"] == "events"]
    if not streams:
        raise EventFileError(f"{path}: no event stream in this AEDAT 4 file")

    def chunks():
        pending, count, start = [], 0, None
        for packet in decoder:
            if "events" not in packet:
                continue
            pending.append(packet["events"])
            count += len(packet["events"])
            if count >= chunk:
                events, pending, count = np.concatenate(pending), [], 0
                start = int(events["t"][0]) if start is None and len(events) else start
                yield _aedat_fields(events, start)
        if pending or start is None:
            events = np.concatenate(pending) if pending else np.zeros(0, [("t", "<u8"), ("x", "<u2"), ("y", "<u2"),
                                                                          ("on", "?")])
            start = int(events["t"][0]) if start is None and len(events) else start
            yield _aedat_fields(events, start)
    return (streams[0]["width"], streams[0]["height"]), chunks()


def _aedat_fields(events, start):
    t = events["t"].astype(np.int64)
    return t - (start or 0), events["x"], events["y"], events[events.dtype.names[3]]  # times from the first event


def _evt3(path, chunk, **_):
    from expelliarmus import Wizard

    def chunks():
        wizard = Wizard(encoding="evt3", fpath=str(path), chunk_size=min(chunk, 1 << 22))  # it allocates a chunk
        for events in wizard.read_chunk():
            yield events["t"], events["x"], events["y"], events["p"]
    return (1280, 720), chunks()  # Prophesee Gen4 EVT 3.0: the file header carries no size the reader exposes


DECODERS = {".txt": _text, ".npz": _numpy, ".npy": _numpy, ".h5": _hdf5, ".hdf5": _hdf5, ".aedat4": _aedat4,
            ".raw": _evt3}
WHOLE = 1 << 62  # a chunk larger than any file: one chunk


def _open(path, chunk, options):
    path = Path(path)
    if not path.is_file():
        raise EventFileError(f"{path}: no such event file")
    decoder = DECODERS.get(path.suffix.lower())
    if decoder is None:
        raise EventFileError(f"{path}: unknown event format '{path.suffix}'; known: {', '.join(DECODERS)}")
    with _reading(path):
        sensor, chunks = decoder(path, chunk, **options)
    return path, sensor, chunks


@contextmanager
def _reading(path):
    """A reader library's own error names the file and format."""
    try:
        yield
    except EventFileError:
        raise
    except Exception as exc:
        raise EventFileError(f"{path}: cannot read as {path.suffix} events: {exc}") from None


def read_events(path, width=None, height=None, **options) -> Events:
    """Read any supported event file (chosen by its suffix) into one Events array. The sensor size is the
    one given, else the file's, else the largest coordinates + 1. options: time_unit for HDF5."""
    path, sensor, chunks = _open(path, WHOLE, options)
    with _reading(path):
        parts = list(chunks)
    t, x, y, p = (np.concatenate([part[i] for part in parts]) for i in range(4))
    width, height = (width, height) if width is not None or sensor is None else sensor
    return validate(t, x, y, p, width, height, str(path))


def iter_events(path, chunk_events: int = 1_000_000, width=None, height=None, **options) -> Iterator[Events]:
    """The file's events in time-sorted chunks of about chunk_events, each validated, for StreamWindows:
    memory stays bounded by a chunk (an .npz is loaded whole first). The sensor size is the one given or
    the file's; text files carry none, so it must be given."""
    path, sensor, chunks = _open(path, chunk_events, options)
    if width is None and sensor is None:
        raise EventFileError(f"{path}: the file does not say the sensor size; give width and height to read it "
                             "in chunks")
    width, height = (width, height) if width is not None else sensor
    last = None
    with _reading(path):
        for n, (t, x, y, p) in enumerate(chunks):
            events = validate(t, x, y, p, width, height, f"{path} (chunk {n})")
            if len(events) and last is not None and events.t[0] < last:
                raise EventFileError(f"{path}: chunk {n} starts at t={int(events.t[0])} us, before the previous "
                                     f"chunk's last event (t={last} us): timestamps are not sorted")
            last = int(events.t[-1]) if len(events) else last
            yield events
