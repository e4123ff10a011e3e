"""``segments.jsonl``: one line per process that trained a run (its start and each resume).

Each line is a JSON object: ``start`` (UTC, ISO 8601), ``host``, ``cpu_model`` (from
/proc/cpuinfo; ``platform.processor()`` elsewhere), ``torch`` (version), ``threads``
(``torch.get_num_threads()`` when training began), ``device`` and ``env_step`` (where the
segment started: 0, or the checkpoint's step). Resume exactness needs the same CPU kind
(docs/checkpoints.md), so this is the record of which machines a run's numbers came from. The
file is rewritten whole through :func:`stqe.fsio.save_text` (atomic), never cut back on resume.
"""

from __future__ import annotations

import datetime
import functools
import json
import platform
import socket
from pathlib import Path
from typing import Any

from stqe.fsio import save_text

SEGMENTS_FILE = "segments.jsonl"


@functools.cache
def cpu_model() -> str:
    """The CPU's model name (the first ``model name`` of /proc/cpuinfo), else the platform's
    processor string, else "unknown"."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as fh:
            for line in fh:
                key, _, value = line.partition(":")
                if key.strip() in ("model name", "Model", "cpu model"):
                    return " ".join(value.split())
    except OSError:
        pass
    return platform.processor() or "unknown"


def segment_row(device: str, threads: int, env_step: int, torch_version: str) -> dict[str, Any]:
    """The row of the process starting now."""
    now = datetime.datetime.now(datetime.timezone.utc)
    return {
        "start": now.isoformat(timespec="seconds"),
        "host": socket.gethostname(),
        "cpu_model": cpu_model(),
        "torch": torch_version,
        "threads": int(threads),
        "device": device,
        "env_step": int(env_step),
    }


def read_segments(run_dir: Path) -> list[dict[str, Any]]:
    """The rows of ``run_dir``'s segments.jsonl ([] if there is none); unreadable lines are
    skipped, so a hand-damaged file never stops training."""
    path = Path(run_dir) / SEGMENTS_FILE
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError):
        return []
    rows = []
    for line in text.splitlines():
        try:
            row = json.loads(line)
        except ValueError:
            continue
        if isinstance(row, dict):
            rows.append(row)
    return rows


def append_segment(run_dir: Path, row: dict[str, Any]) -> Path:
    """Add ``row`` to ``run_dir``'s segments.jsonl (read + atomic rewrite: a small file)."""
    path = Path(run_dir) / SEGMENTS_FILE
    try:
        old = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        old = ""
    if old and not old.endswith("\n"):
        old += "\n"
    return save_text(old + json.dumps(row) + "\n", path)
