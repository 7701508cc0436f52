"""Markdown tables for the experiments' printouts (floats to two decimals, missing values blank)."""
from __future__ import annotations

from pathlib import Path


def markdown_table(rows: list[dict], cols: list[str]) -> str:
    def cell(v) -> str:
        return f"{v:.2f}" if isinstance(v, float) else ("" if v is None else str(v))
    md = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    md += ["| " + " | ".join(cell(r.get(c)) for c in cols) + " |" for r in rows]
    return "\n".join(md) + "\n"


def emit(text: str, md: str | None) -> None:
    """Print a table, and write it to `md` too when given."""
    print(text)
    if md:
        Path(md).write_text(text)
