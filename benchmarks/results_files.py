"""Shared by the benchmark scripts: the header of a results file and its atomic write."""

from __future__ import annotations

import json
import os
import platform
import sys
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parent / "results"


def header(script: str) -> dict[str, Any]:
    """The command that made a results file, the machine and the torch version."""
    import torch

    return {
        "command": f"python benchmarks/{script} " + " ".join(sys.argv[1:]),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs",
        "torch": torch.__version__,
    }


def write_results(stem: str, doc: dict[str, Any], lines: list[str]) -> None:
    """``results/STEM.json`` and ``results/STEM.md``, each written to a temp file and renamed."""
    for path, text in (
        (RESULTS / f"{stem}.json", json.dumps(doc, indent=2) + "\n"),
        (RESULTS / f"{stem}.md", "\n".join(lines) + "\n"),
    ):
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(text)
        tmp.replace(path)
