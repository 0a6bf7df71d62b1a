"""Event streams: the event array, readers, encodings, sliding windows."""
from .encodings import ENCODINGS, encode
from .readers import EventFileError, iter_events, read_events
from .stream import Events
from .synthetic import synthetic_events
from .windows import StreamWindows, sliding_windows

__all__ = ["ENCODINGS", "EventFileError", "Events", "read_events", "iter_events", "synthetic_events", "encode", "sliding_windows", "StreamWindows"]
