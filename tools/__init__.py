"""The evconv CLI and the benchmark and study tools (`python -m evconv.tools.NAME`)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

from ..errors import EvconvError


def run_tool(main) -> int:
    """A tool's entry point: evconv's own errors (a bad encoding, a missing file, an unsupported op) as one
    line on stderr and exit status 2, as the `evconv` CLI gives them, not a traceback."""
    try:
        return main() or 0
    except EvconvError as exc:
        print(f"evconv: error: {exc}", file=sys.stderr)
        return 2


def write_report(out: str, stem: str, title: str, table: list[str], rows: list[dict]) -> None:
    """A study's report: DIR/stem.md (the title and the Markdown table, also printed) and DIR/stem.json (the
    title and the rows)."""
    lines = [f"# {title}", ""] + table
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{stem}.md").write_text("\n".join(lines) + "\n")
    (folder / f"{stem}.json").write_text(json.dumps(dict(title=title, rows=rows), indent=1))
    print("\n".join(lines))
