"""The one table writer of the studies: rows of dicts as CSV, Markdown or JSON, written atomically."""
from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Any, Sequence

from ..files.results import atomic_write_bytes

FORMATS = ("csv", "md", "json")


def columns(rows: Sequence[dict], hidden_prefix: str = "_") -> list[str]:
    """The column names of ``rows`` in first-seen order, without the ones starting with ``hidden_prefix``."""
    cols: dict[str, None] = {}
    for r in rows:
        cols.update((k, None) for k in r if not (hidden_prefix and k.startswith(hidden_prefix)))
    return list(cols)


def cell(v: Any) -> str:
    """A Markdown cell: ``—`` for None, 4 significant digits for floats."""
    return "—" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))


def to_csv(rows: Sequence[dict], cols: Sequence[str] | None = None) -> str:
    """CSV text with a header row; missing values are empty, extra keys are left out."""
    cols = list(cols) if cols is not None else columns(rows)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


def to_markdown(rows: Sequence[dict], cols: Sequence[str] | None = None) -> str:
    """A Markdown (GitHub) table."""
    cols = list(cols) if cols is not None else columns(rows)
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(cell(r.get(c)) for c in cols) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def to_json(doc: Any) -> str:
    """Indented JSON with a final newline."""
    return json.dumps(doc, indent=2) + "\n"


def write_table(path: str | Path, rows: Sequence[dict], fmt: str | None = None,
                cols: Sequence[str] | None = None, doc: Any = None) -> Path:
    """Write ``rows`` to ``path`` as ``fmt`` (default: from the suffix) atomically.

    JSON writes ``doc`` when given (e.g. the rows with the study that made them), else the rows.
    """
    p = Path(path)
    fmt = fmt or p.suffix.lstrip(".")
    if fmt not in FORMATS:
        raise ValueError(f"table format {fmt!r}: must be one of {', '.join(FORMATS)}")
    if fmt == "csv":
        text = to_csv(rows, cols)
    elif fmt == "md":
        text = to_markdown(rows, cols)
    else:
        text = to_json(list(rows) if doc is None else doc)
    atomic_write_bytes(p, text.encode("utf-8"))
    return p
