"""Number and interval formatting shared by report.md and the stage-table figure."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any


def fnum(x: float, spec: str) -> str:
    """``format(x, spec)`` without a negative zero: a value that rounds to zero reads "0.00"
    (or "+0.00" for a signed spec), not "-0.00" (what Python 3.11's ``z`` option does; the
    project supports 3.10). A normalised score of exactly 0 by construction often lands a
    rounding error below zero."""
    s = format(x, spec)
    if s.startswith("-") and math.isfinite(x) and float(s) == 0.0:
        s = ("+" if "+" in spec else "") + s[1:]
    return s


def _num(x: Any, digits: int = 1) -> str:
    return "—" if x is None or not math.isfinite(float(x)) else fnum(float(x), f".{digits}f")


def _ci(s: dict[str, Any], fmt: str | None = None) -> str:
    """``[low, high]`` of a summary (``fmt``: a format spec such as "+.3f"; default _num)."""
    if s["n"] < 2 or not math.isfinite(s["ci_low"]):
        return "(n<2)"
    if fmt is None:
        return f"[{_num(s['ci_low'])}, {_num(s['ci_high'])}]"
    return f"[{fnum(s['ci_low'], fmt)}, {fnum(s['ci_high'], fmt)}]"


def _mean_ci(s: dict[str, Any], fmt: str) -> str:
    """``mean [low, high]`` of a summary, both in ``fmt`` (the cell every report table uses)."""
    return f"{fnum(s['mean'], fmt)} {_ci(s, fmt)}"


def _verdict_text(verdict: str) -> str:
    return "— (one algorithm)" if verdict == "n/a" else verdict


def _md_table(header: Sequence[str], rows: Iterable[Sequence[Any]]) -> list[str]:
    """A markdown table (``|`` in cells escaped)."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c).replace("|", "\\|") for c in r) + " |" for r in rows]
    return lines
