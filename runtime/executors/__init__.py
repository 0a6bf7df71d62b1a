"""Executors run an IR graph: numpy_ref is the specification the others are tested against."""
