"""Files a run writes: atomic writes, and model / checkpoint files that hold data, never code.

Every file is written to a temporary file in the same directory and then renamed over the
target, so a kill at any moment leaves either the old or the new file, never half of one.

Two torch files, both loaded with ``weights_only=True`` (docs/checkpoints.md):
- ``model.pt`` (``MODEL_FORMAT``): config, networks, optimisers, temperature and the drop knob:
  what ``eval`` and ``predict`` need, and a warm start for a new training phase.
- ``checkpoint.pt`` (``CHECKPOINT_FORMAT``): the whole training state at an episode end
  (stqe/snapshot.py), from which ``stqe train --resume`` continues bit for bit.
Both hold only tensors, numbers, strings, bools, None, lists, tuples and dicts, and are read with
``torch.load(weights_only=True)``: a file that needs anything else (a pickled object that would
run code on load) is refused with one line.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stqe.errors import StqeError
from stqe.fsio import atomic_write, disk_error, save_bytes, save_json

__all__ = ["atomic_write", "disk_error", "save_bytes", "save_json"]  # re-exported (fsio.py)
from stqe.rundir import CHECKPOINT_FILE, MODEL_FILE

MODEL_FORMAT = "stqe-model-v2"
CHECKPOINT_FORMAT = "stqe-checkpoint-v1"
_LEGACY = {"stqe-model-v1"}


def plain(obj: Any) -> Any:
    """``obj`` with numpy arrays turned into CPU tensors and numpy scalars into Python numbers,
    and every tensor on the CPU: the only types ``weights_only`` loading accepts."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(np.array(obj, copy=True))
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {k: plain(v) for k, v in obj.items()}
    if isinstance(obj, tuple):
        return tuple(plain(v) for v in obj)
    if isinstance(obj, list):
        return [plain(v) for v in obj]
    return obj


def save_torch(obj: Any, path: Path) -> None:
    """``torch.save`` of ``plain(obj)``, atomically."""
    data = plain(obj)
    atomic_write(path, lambda fh: torch.save(data, fh))


def resolve_path(path: str | os.PathLike[str]) -> Path:
    """The file behind ``path``: a file as given (or with ``.pt`` appended if only that exists),
    or a run directory's ``checkpoint.pt`` (the full state) else its ``model.pt``."""
    p = Path(path)
    if p.is_dir():
        for name in (CHECKPOINT_FILE, MODEL_FILE):
            if (p / name).is_file():
                return p / name
        raise StqeError(f"run directory '{p}' holds neither {CHECKPOINT_FILE} nor {MODEL_FILE}")
    if not p.exists() and p.suffix != ".pt" and Path(f"{p}.pt").exists():
        return Path(f"{p}.pt")
    if not p.exists():
        raise StqeError(
            f"no model file at '{path}' (expected a file written by model.save, a "
            f"{CHECKPOINT_FILE} or a run directory)"
        )
    return p


def load_file(path: str | os.PathLike[str]) -> tuple[Path, dict[str, Any]]:
    """Read a model or checkpoint file safely; returns (resolved path, contents)."""
    p = resolve_path(path)
    try:
        data = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:
        if isinstance(exc, OSError) and exc.errno not in (None, errno.EINVAL):
            raise disk_error(exc, p, "read") from None
        text = str(exc)
        if "Weights only load failed" in text or "Unsupported" in text:
            bad = _first_unsafe(text)
            raise StqeError(
                f"refusing to load '{p}': it holds pickled objects{bad} that could run code "
                "when loaded; stqe files contain only tensors and plain values"
            ) from None
        raise damaged(p, exc) from None
    fmt = data.get("format") if isinstance(data, dict) else None
    if fmt in _LEGACY:
        raise StqeError(f"'{p}' was written by stqe 0.1 in an older format; retrain or re-save it")
    if fmt not in (MODEL_FORMAT, CHECKPOINT_FORMAT):
        raise StqeError(f"'{p}' is not an stqe model or checkpoint file")
    check_keys(p, data)
    return p, data


#: The keys of each file format and their types (docs/checkpoints.md).
_KEYS: dict[str, dict[str, type | tuple[type, ...]]] = {
    MODEL_FORMAT: {"config": dict, "obs_dim": int, "act_dim": int, "agent": dict},
    CHECKPOINT_FORMAT: {
        "config": dict,
        "obs_dim": int,
        "act_dim": int,
        "agent": dict,
        "counters": dict,
        "rng": dict,
        "replay": dict,
        "log_rows": dict,
    },
}
_COUNTERS = ("env_step", "episodes", "evals")


def check_keys(p: Path, data: dict[str, Any]) -> None:
    """Files are data: a file with a valid format tag but a missing or mistyped key is refused
    with one line naming the file and the key (before any of it is used)."""
    from stqe.config import Config

    def bad(key: str, want: str, value: Any = None, missing: bool = False) -> StqeError:
        got = "it is missing" if missing else f"got {type(value).__name__}"
        return StqeError(f"'{p}' is damaged: key '{key}' must be {want}, {got}")

    for key, typ in _KEYS[data["format"]].items():
        if key not in data:
            raise bad(key, f"a {_name(typ)}", missing=True)
        value = data[key]
        if isinstance(value, bool) or not isinstance(value, typ):
            raise bad(key, f"a {_name(typ)}", value)
    if data["format"] == CHECKPOINT_FORMAT:
        for key in _COUNTERS:
            value = data["counters"].get(key)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise bad(
                    f"counters.{key}", "a non-negative integer", value, key not in data["counters"]
                )
    source = data.get("env_source", "id")
    if source not in ("id", "instance", "factory"):
        raise bad("env_source", "'id', 'instance' or 'factory'", source)
    try:
        Config.from_dict(data["config"])
    except StqeError as exc:
        raise StqeError(f"'{p}' is damaged: key 'config': {exc}") from None


def _name(typ: type | tuple[type, ...]) -> str:
    names: dict[type | tuple[type, ...], str] = {dict: "dict", int: "integer"}
    return names.get(typ, str(typ))


def damaged(p: Path, exc: BaseException) -> StqeError:
    """A file torch cannot read (truncated by a kill or a full disk, or not a torch file): one
    line with what torch said and how to recover."""
    first = " ".join(str(exc).split()).split(". ")[0][:120]
    why = f"{type(exc).__name__}: {first}" if first else type(exc).__name__
    hint = "restore it from a copy"
    if p.name == CHECKPOINT_FILE:
        hint += (
            f", or train the run again from step 0 with `stqe train --resume {p.parent} "
            "--restart` (deletes its logs)"
        )
    return StqeError(f"'{p}' is truncated or damaged, not a readable stqe file ({why}); {hint}")


def _first_unsafe(text: str) -> str:
    """The global the unpickler refused, if torch named it ('GLOBAL os.system ...')."""
    for line in text.splitlines():
        if "GLOBAL" in line:
            return " (" + line.split("GLOBAL", 1)[1].strip().split(" ")[0] + ")"
    return ""
