"""Markdown output shared by the benchmark, evaluation and study tables."""

from __future__ import annotations

from collections.abc import Sequence


def markdown_table(headers: Sequence[object], rows: Sequence[Sequence[object]]) -> str:
    """A GitHub-markdown table (cells formatted with ``str``)."""
    lines = ["| " + " | ".join(str(h) for h in headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(str(cell) for cell in row) + " |" for row in rows]
    return "\n".join(lines)
