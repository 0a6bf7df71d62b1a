"""Readers from the field's event formats into one Events array (t in microseconds, sorted).

Text (Event Camera Dataset: `t x y p`, seconds), NumPy (.npz arrays or a
structured .npy), HDF5 (events/{x,y,t,p} or events/{xs,ys,ts,ps}; DSEC's
t_offset), AEDAT 4 (through the `aedat` package) and Prophesee EVT 3.0 raw
(through `expelliarmus`). Every reader ends in `validate`, which rejects
what would silently give wrong tensors.
"""
from __future__ import annotations

from pathlib import Path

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


def read_text(path, width=None, height=None, chunk_rows=1_000_000) -> Events:
    """`t x y p` per line, t in seconds; read in chunks of rows."""
    parts = []
    with open(path) as f:
        while True:
            block = np.loadtxt(f, max_rows=chunk_rows, ndmin=2)
            if block.size == 0:
                break
            parts.append(block)
            if len(block) < chunk_rows:
                break
    rows = np.concatenate(parts) if parts else np.zeros((0, 4))
    if rows.shape[1] != 4:
        raise EventFileError(f"{path}: expected 4 columns 't x y p', found {rows.shape[1]}")
    return validate(np.round(rows[:, 0] * 1e6), rows[:, 1].astype(np.int64), rows[:, 2].astype(np.int64),
                    rows[:, 3].astype(np.int64), width, height, str(path))


def _fields(get, names, source):
    for t, x, y, p in (("t", "x", "y", "p"), ("ts", "xs", "ys", "ps"), ("timestamp", "x", "y", "polarity")):
        if {t, x, y, p} <= set(names):
            return get(t), get(x), get(y), get(p)
    raise EventFileError(f"{source}: no t/x/y/p (or ts/xs/ys/ps) arrays; found {sorted(names)[:8]}")


def read_numpy(path, width=None, height=None) -> Events:
    data = np.load(path, allow_pickle=False)
    if isinstance(data, np.ndarray):  # structured .npy
        if data.dtype.names is None:
            raise EventFileError(f"{path}: a plain array; expected a structured array with fields t, x, y, p")
        t, x, y, p = _fields(lambda k: data[k], data.dtype.names, path)
        return validate(t, x, y, p, width, height, str(path))
    with data:
        t, x, y, p = _fields(lambda k: data[k], data.files, path)
        width = width if width is not None else (int(data["width"]) if "width" in data.files else None)
        height = height if height is not None else (int(data["height"]) if "height" in data.files else None)
        return validate(t, x, y, p, width, height, str(path))


def read_hdf5(path, width=None, height=None, time_unit=None) -> Events:
    """time_unit: "s" or "us"; by default float timestamps with fractions are seconds, integral ones microseconds."""
    import h5py

    with h5py.File(path, "r") as f:
        if "events" not in f:
            raise EventFileError(f"{path}: no 'events' group; found {sorted(f.keys())}")
        group = f["events"]
        t, x, y, p = (a[()] for a in _fields(lambda k: group[k], group.keys(), path))
        if "t_offset" in f:  # DSEC: t is relative to t_offset
            t = t + f["t_offset"][()]
        if time_unit == "s" or (time_unit is None and np.issubdtype(t.dtype, np.floating) and np.any(t % 1)):
            t = np.round(t * 1e6)
        resolution = f.attrs.get("sensor_resolution")
        if resolution is not None and height is None and width is None:
            height, width = (int(v) for v in resolution)
        return validate(t, x, y, p, width, height, str(path))


def read_aedat4(path, width=None, height=None) -> Events:
    import aedat

    decoder = aedat.Decoder(str(path))
    streams = [s for s in decoder.id_to_stream().values() if s["type"] == "events"]
    if not streams:
        raise EventFileError(f"{path}: no event stream in this AEDAT 4 file")
    packets = [packet["events"] for packet in decoder if "events" in packet]
    events = np.concatenate(packets) if packets else np.zeros(0, [("t", "<u8"), ("x", "<u2"), ("y", "<u2"), ("on", "?")])
    t = events["t"].astype(np.int64)
    return validate(t - t[0] if len(t) else t, events["x"], events["y"], events[events.dtype.names[3]],
                    width or streams[0]["width"], height or streams[0]["height"], str(path))


def read_evt3(path, width=1280, height=720) -> Events:
    from expelliarmus import Wizard

    events = Wizard(encoding="evt3").read(str(path))
    return validate(events["t"], events["x"], events["y"], events["p"], width, height, str(path))


READERS = {".txt": read_text, ".npz": read_numpy, ".npy": read_numpy, ".h5": read_hdf5, ".hdf5": read_hdf5,
           ".aedat4": read_aedat4, ".raw": read_evt3}


def read_events(path, **options) -> Events:
    """Read any supported event file, chosen by its suffix."""
    path = Path(path)
    if not path.is_file():
        raise EventFileError(f"{path}: no such event file")
    reader = READERS.get(path.suffix.lower())
    if reader is None:
        raise EventFileError(f"{path}: unknown event format '{path.suffix}'; known: {', '.join(READERS)}")
    try:
        return reader(path, **options)
    except EventFileError:
        raise
    except Exception as exc:  # a reader library's own error: say which file and format
        raise EventFileError(f"{path}: cannot read as {path.suffix} events: {exc}") from None
