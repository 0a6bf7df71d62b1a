"""The evconv CLI and the benchmark and study tools (`python -m evconv.tools.NAME`)."""
from __future__ import annotations

import sys

from ..errors import EvconvError


def run_tool(main) -> int:
    """A tool's entry point: evconv's own errors (a bad encoding, a missing file, an unsupported op) as one
    line on stderr and exit status 2, as the `evconv` CLI gives them, not a traceback."""
    try:
        return main() or 0
    except EvconvError as exc:
        print(f"evconv: error: {exc}", file=sys.stderr)
        return 2
