"""Event streams: the event array, readers, encodings, sliding windows."""
from .encodings import ENCODINGS, encode
from .stream import Events

__all__ = ["ENCODINGS", "Events", "encode"]
