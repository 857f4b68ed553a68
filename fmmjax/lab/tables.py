"""The one table writer of the reports and benchmarks: markdown tables from rows of dicts."""
from __future__ import annotations

import math
import numbers

__all__ = ["markdown_table", "format_value"]


def format_value(value, spec: str | None = None) -> str:
    """A cell: strings as they are, None as "-", numbers by ``spec`` (a format spec such as
    ".3e") or, without one, 4 significant digits ("nan" and "inf" spelled out); "|" escaped."""
    if value is None:
        text = "-"
    elif isinstance(value, str):
        text = value
    elif isinstance(value, bool):
        text = "yes" if value else "no"
    elif isinstance(value, numbers.Real):
        v = float(value)
        if spec is not None:
            text = format(value, spec)
        elif math.isnan(v) or math.isinf(v):
            text = str(v)
        elif isinstance(value, numbers.Integral):
            text = str(int(value))
        else:
            text = f"{v:.4g}"
    else:
        text = str(value)
    return text.replace("|", "\\|")


def markdown_table(rows, columns) -> str:
    """A markdown table of ``rows`` (dicts). ``columns``: a sequence of column specs, each a
    key, or (header, key), or (header, key, format spec); a key missing from a row gives "-"."""
    specs = []
    for c in columns:
        if isinstance(c, str):
            specs.append((c, c, None))
        elif len(c) == 2:
            specs.append((c[0], c[1], None))
        else:
            specs.append(tuple(c))
    head = "| " + " | ".join(h.replace("|", "\\|") for h, _, _ in specs) + " |"
    sep = "|" + "---|" * len(specs)
    body = ["| " + " | ".join(format_value(r.get(k), f) for _, k, f in specs) + " |"
            for r in rows]
    return "\n".join([head, sep] + body)
