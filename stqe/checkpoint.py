"""Atomic file writes and model files (write to a temporary file, then rename)."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import torch

from stqe.errors import StqeError

FORMAT = "stqe-model-v1"


def _atomic(path: Path, write: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_json(obj: Any, path: Path) -> None:
    _atomic(path, lambda fh: fh.write(json.dumps(obj, indent=2, sort_keys=False).encode()))


def save_torch(obj: Any, path: Path) -> None:
    _atomic(path, lambda fh: torch.save(obj, fh))


def load_model_file(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a file written by ``save``; clear errors for a missing or foreign file."""
    p = Path(path)
    if p.is_dir():
        p = p / "model.pt"
    if not p.exists() and p.with_suffix(".pt").exists():
        p = p.with_suffix(".pt")
    if not p.exists():
        raise StqeError(
            f"no model file at '{path}' (expected a .pt written by model.save or a "
            "run directory containing model.pt)"
        )
    try:
        data = torch.load(p, map_location="cpu", weights_only=False)
    except Exception as exc:
        raise StqeError(f"'{p}' is not a readable stqe model file: {exc}") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise StqeError(f"'{p}' is not an stqe model file (format {FORMAT})")
    return data
