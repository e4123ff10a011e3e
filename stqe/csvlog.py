"""The one reader of a run's CSV logs (train.csv, eval.csv, calibration.csv) as float columns,
for ``stqe plot`` (plotting.py) and ``stqe report`` (experiments/runs.py). Torch-free; it only
reads.

A missing file has no columns; an empty file only the ``required`` ones, with no rows. A final
line cut short without a newline (a row being written right now) is left out. Anything else
that is not a table of numbers under its header is refused with one line naming the file and
the line.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from stqe.errors import StqeError, one_line


def read_csv_columns(
    path: Path, required: Sequence[str] = (), hint: str = ""
) -> dict[str, np.ndarray]:
    """Columns of an stqe CSV log as float arrays (empty cells: NaN); {} for a missing file.

    ``required``: columns the header must have. ``hint``: what to do about a refused file,
    appended to the message. An ``env_step`` column must hold a finite number in every row.
    """
    path = Path(path)
    if not path.exists():
        return {}
    fix = f"; {hint}" if hint else ""
    try:
        text = path.read_bytes().decode("utf-8")
        rows = list(csv.reader(io.StringIO(text)))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise StqeError(f"'{path}' is not a readable CSV log ({one_line(exc)}){fix}") from None
    if not text.strip():
        return {k: np.zeros(0) for k in required}
    bad = f"'{path}' is not an stqe CSV log:"
    header = [h.strip() for h in rows[0]]
    missing = [k for k in required if k not in header]
    if missing:
        what = "column" if len(missing) == 1 else "columns"
        raise StqeError(f"{bad} its header has no {', '.join(missing)} {what}{fix}")
    body = rows[1:]
    if body and len(body[-1]) != len(header) and not text.endswith("\n"):
        body = body[:-1]  # a row being written right now
    cols: list[list[float]] = [[] for _ in header]
    for line, row in enumerate(body, start=2):
        if not row:
            continue
        if len(row) != len(header):
            raise StqeError(
                f"{bad} line {line} has {len(row)} fields, the header {len(header)}{fix}"
            )
        for j, cell in enumerate(row):
            cell = cell.strip()
            try:
                value = float(cell) if cell else math.nan
            except ValueError:
                raise StqeError(
                    f"{bad} line {line} has {header[j]} {cell!r}, not a number{fix}"
                ) from None
            if header[j] == "env_step" and not math.isfinite(value):
                what = f"env_step {cell!r}, not a finite number" if cell else "no env_step"
                raise StqeError(f"{bad} line {line} has {what}{fix}")
            cols[j].append(value)
    return {h: np.asarray(c, dtype=float) for h, c in zip(header, cols, strict=True)}
