"""``status.json`` and the run-directory lock: is a run running, finished, interrupted or failed?

Every run directory holds ``status.json``::

    {"status": "running" | "finished" | "interrupted" | "failed",
     "reason": "why it stopped (empty while running or when finished)",
     "env_step": last env step reached, "checkpoint_step": step of checkpoint.pt (null: none),
     "steps": the run's configured total, "algo": ..., "env": ..., "pid": ..., "host": ...,
     "updated": ISO-8601 time of the last write}

A process that trains holds an exclusive ``flock`` on ``RUN_DIR/.lock`` for as long as it writes
there; the kernel drops it when the process dies, even by SIGKILL. So a status that still says
``running`` while nobody holds the lock belongs to a process that was killed: :func:`read_status`
reports it as ``interrupted``. This module imports no training code (reports and sweeps use it).
"""

from __future__ import annotations

import errno
import json
import os
import socket
import time
from pathlib import Path
from typing import Any

from stqe.errors import StqeError
from stqe.fsio import save_json

STATUS_FILE, LOCK_FILE = "status.json", ".lock"
STATES = ("running", "finished", "interrupted", "failed")

try:  # POSIX; elsewhere runs are not locked (and a stale "running" cannot be detected)
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]


def write_status(run_dir: Path, **fields: Any) -> dict[str, Any]:
    """Merge ``fields`` into status.json atomically (temp file + rename); returns the status."""
    path = Path(run_dir) / STATUS_FILE
    try:
        current = _read_raw(path) or {}
    except StqeError:  # the run owns its status: a damaged one is written afresh
        current = {}
    current.update(fields)
    if current.get("status") not in STATES:
        raise ValueError(f"status must be one of {STATES}, got {current.get('status')!r}")
    current.update(pid=os.getpid(), host=socket.gethostname(), updated=_now())
    save_json(current, path)
    return current


def read_status(run_dir: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The run's status (None without status.json), with a stale ``running`` (no process holds
    the run's lock) reported as ``interrupted``."""
    run = Path(run_dir)
    st = _read_raw(run / STATUS_FILE)
    if st is None:
        return None
    if st.get("status") == "running" and not is_locked(run):
        st["status"] = "interrupted"
        st["reason"] = "the training process ended without a clean stop (killed or crashed)"
    return st


def _read_raw(path: Path) -> dict[str, Any] | None:
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise StqeError(f"'{path}' is not a readable status file ({exc})") from None
    if not isinstance(data, dict):
        raise StqeError(f"'{path}' is not a status file (expected a JSON object)")
    if data.get("status") not in STATES:
        raise StqeError(
            f"'{path}': status must be one of {', '.join(STATES)}, got {data.get('status')!r}"
        )
    for key in ("env_step", "checkpoint_step", "steps"):
        value = data.get(key)
        if value is not None and (
            isinstance(value, bool) or not isinstance(value, int) or value < 0
        ):
            raise StqeError(
                f"'{path}': {key} must be a non-negative integer, got {value!r} "
                f"({type(value).__name__})"
            )
    return data


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


class RunLock:
    """Exclusive lock on a directory (a run's, or a sweep's with ``name`` and ``busy``) for the
    lifetime of its owner or until released; ``busy`` is the error when someone else holds it."""

    def __init__(self, run_dir: Path, name: str = LOCK_FILE, busy: str | None = None) -> None:
        self.path = Path(run_dir) / name
        self._fh: Any = None
        if fcntl is None:  # pragma: no cover
            return
        fh = open(self.path, "a+")  # noqa: SIM115 - held open while the lock is held
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            fh.close()
            if exc.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise StqeError(
                    busy
                    or f"run directory '{run_dir}' is in use by another training process or "
                    "model object; give this run its own run directory"
                ) from None
            raise
        fh.seek(0)
        fh.truncate()
        fh.write(f"{os.getpid()}\n")
        fh.flush()
        self._fh = fh

    def release(self) -> None:
        if self._fh is not None:
            self._fh.close()  # closing the descriptor drops the flock
            self._fh = None


def is_locked(run_dir: Path) -> bool:
    """Whether some process holds the run's lock right now."""
    path = Path(run_dir) / LOCK_FILE
    if fcntl is None or not path.exists():
        return False
    try:  # read-only: reading a status never writes (flock works on any descriptor)
        fh = open(path, "rb")  # noqa: SIM115 - closed below
    except OSError:
        return False  # unreadable: no process of this user can hold it either
    with fh:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            return True
        fcntl.flock(fh.fileno(), fcntl.LOCK_UN)
        return False
