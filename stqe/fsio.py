"""The one atomic writer: every file stqe writes goes through :func:`atomic_write` (torch-free).

A file is written to a temporary file in the same directory, flushed to disk and renamed over
the target. A kill at any moment leaves either the old file or the new one, never half of one.
A failed write removes its temporary file and raises one line naming the OS error and the path
(:func:`disk_error`). The new file gets the permissions ``open()`` would give it (``mkstemp``
alone would make it 0600).
"""

from __future__ import annotations

import errno
import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

from stqe.errors import StqeError

#: The longest file name (bytes) most file systems take (NAME_MAX of ext4, xfs, btrfs, tmpfs).
NAME_MAX = 255


def disk_error(exc: OSError, path: str | os.PathLike[str], action: str = "write") -> StqeError:
    """A one-line error naming the OS error (e.g. ENOSPC) and the path."""
    code = errno.errorcode.get(exc.errno or 0, "")
    what = f"{exc.strerror or exc}" + (f" ({code})" if code else "")
    return StqeError(f"cannot {action} '{path}': {what}")


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_MODE = 0o666 & ~_umask()


def atomic_write(path: str | os.PathLike[str], write: Callable[[IO[bytes]], Any]) -> Path:
    """Call ``write(fh)`` on a temporary binary file beside ``path``, then rename it to
    ``path`` (its parent directories are created). Returns ``path``."""
    target = Path(path)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    except OSError as exc:
        raise disk_error(exc, target) from None
    try:
        os.chmod(tmp, _MODE)
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException as exc:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(exc, OSError):
            raise disk_error(exc, target) from None
        raise
    return target


def save_bytes(data: bytes, path: str | os.PathLike[str]) -> Path:
    """Write ``data`` atomically."""
    return atomic_write(path, lambda fh: fh.write(data))


def save_text(text: str, path: str | os.PathLike[str]) -> Path:
    """Write ``text`` as UTF-8, atomically."""
    return save_bytes(text.encode("utf-8"), path)


def save_json(obj: Any, path: str | os.PathLike[str]) -> Path:
    """Write ``obj`` as indented JSON, atomically."""
    return save_bytes(json.dumps(obj, indent=2).encode(), path)


def save_figure(fig: Any, path: str | os.PathLike[str], dpi: int = 110) -> Path:
    """Write a matplotlib figure as PNG, atomically (``bbox_inches="tight"``)."""
    return atomic_write(
        path, lambda fh: fig.savefig(fh, format="png", dpi=dpi, bbox_inches="tight")
    )


def save_npz(path: str | os.PathLike[str], **arrays: Any) -> Path:
    """``numpy.savez`` of ``arrays``, atomically (numpy imported only here)."""
    import numpy as np

    return atomic_write(path, lambda fh: np.savez(fh, **arrays))


def directory_path(path: str | os.PathLike[str], name: str, hint: str) -> Path:
    """``path`` with ``~`` expanded, refused with one line (naming ``name``, then ``hint``)
    when a file stands where it or the nearest existing folder above it should be."""
    out = Path(path).expanduser()
    for p in (out, *out.parents):
        if p.exists() and not p.is_dir():
            where = "is a file" if p == out else f"lies under the file '{p}'"
            raise StqeError(f"{name} '{out}' {where}; {hint}")
        if p.exists():
            break
    return out


def check_output_dir(path: str | os.PathLike[str], flag: str) -> Path:
    """Check that ``path`` is, or can be made, a writable directory, leaving no trace: one
    line naming ``flag`` (e.g. ``--video``) if a file is in the way or it cannot be written.
    Directories made for the probe are removed again (the caller's writer makes them)."""
    out = directory_path(path, flag, "give a directory")
    made = [p for p in (out, *out.parents) if not p.exists()]
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=out, prefix=".write-test.")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        code = errno.errorcode.get(exc.errno or 0, "")
        raise StqeError(
            f"{flag} '{out}' is not writable ({exc.strerror or exc}"
            + (f", {code}" if code else "")
            + "); choose another directory"
        ) from None
    finally:
        for p in made:  # deepest first
            if p.is_dir():
                p.rmdir()
    return out
