"""Event streams: the event array, readers, encodings, sliding windows."""
from .encodings import ENCODINGS, encode
from .stream import Events
from .windows import sliding_windows

__all__ = ["ENCODINGS", "Events", "encode", "sliding_windows"]
