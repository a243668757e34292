"""Numbers for files: JSON-ready values and Markdown tables, shared by every writer.

``jsonable`` turns numpy scalars and arrays into plain Python (non-finite floats become
None, so the JSON is valid); ``fmt_number`` is the one number formatter (every writer:
CLI, audit, report, comparison, sweep, bench); ``markdown_table`` lays out rows under a
header.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def jsonable(x: Any) -> Any:
    """Plain Python types for json.dumps; non-finite floats become None."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return [jsonable(v) for v in x.tolist()]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        x = float(x)
        return x if math.isfinite(x) else None
    return x


def fmt_number(x: Any, digits: int = 4, *, none: str = "-", unit: str = "", nan: str | None = None,
               inf: tuple[str, str] = ("inf", "-inf"), whole_above: bool = False) -> str:
    """The one number formatter of safeform: a value as short text for a table or a line.

    Args:
        x: None, a bool, an integer, a float (numpy scalars too) or anything else (str()).
        digits: significant digits of a float (``g`` format).
        none: the text for None (and for NaN unless ``nan`` is given).
        unit: appended after a space to a number.
        nan: the text for NaN (default: ``none``).
        inf: the texts for +inf and -inf.
        whole_above: a float of magnitude >= 10**digits is printed whole (``12346``),
            not in exponent form.

    Booleans print as yes/no, integers in full. Each writer binds its own conventions
    (a one-line call or :func:`functools.partial`: the CLI's "never", the sweep's "n/a", ...).
    """
    if x is None:
        return none
    if isinstance(x, (bool, np.bool_)):
        return "yes" if x else "no"
    if isinstance(x, (int, np.integer)):
        return f"{int(x)} {unit}".strip() if unit else str(int(x))
    if isinstance(x, (float, np.floating)):
        x = float(x)
        if math.isnan(x):
            return none if nan is None else nan
        if math.isinf(x):
            return inf[0] if x > 0 else inf[1]
        text = f"{x:.0f}" if whole_above and abs(x) >= 10 ** digits else f"{x:.{digits}g}"
        return f"{text} {unit}".strip() if unit else text
    return str(x)


def markdown_table(header: list[str], rows: list[list[Any]]) -> list[str]:
    """Lines of a Markdown table; strings are kept, other cells go through fmt_number."""
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    for r in rows:
        out.append("| " + " | ".join(c if isinstance(c, str) else fmt_number(c) for c in r) + " |")
    return out
