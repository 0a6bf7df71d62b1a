"""Markdown tables for the tools' reports."""
from __future__ import annotations


def markdown_table(columns: list[str], rows: list[list]) -> list[str]:
    """The lines of a Markdown table: a header of `columns`, then one line per row of cells (str() each)."""
    return (["| " + " | ".join(columns) + " |", "|" + " --- |" * len(columns)]
            + ["| " + " | ".join(map(str, row)) + " |" for row in rows])
