"""Where a report's numbers come from: the git commit of the code that made it (with a dirty
mark that leaves out run, sweep and report data) and the versions of the packages involved."""

from __future__ import annotations

import os
import subprocess
from importlib import metadata
from pathlib import Path


def package_version(dist: str) -> str:
    """The installed version of ``dist`` ("unknown" if it is not installed)."""
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "unknown"


DATA_MARKERS = ("status.json", "sweep.json", "report.json")  # a run, a sweep, a report


def _is_data(path: Path, top: Path) -> bool:
    """Whether ``path`` lies in a run, sweep or report directory below ``top`` (a directory
    holding one of DATA_MARKERS): logs and reports, not code."""
    return any(
        (d / m).is_file()
        for d in path.parents
        if d != top and top in d.parents
        for m in DATA_MARKERS
    )


def git_commit(cwd: str | os.PathLike[str] | None = None) -> str:
    """``git rev-parse HEAD`` of the working directory (+ a dirty mark), else "unknown".

    The mark means tracked files differ from that commit, leaving out files in run, sweep and
    report directories (``_is_data``): a running sweep rewrites its runs' logs and a report its
    own files, and those are data, not the code that made the report."""
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD", "--show-toplevel"],
            cwd=cwd,
            capture_output=True,
            text=True,
            timeout=20,
        )
        if head.returncode != 0:
            return "unknown"
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=cwd,
            capture_output=True,
            text=True,
            timeout=20,
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    commit, top_dir = head.stdout.split("\n")[:2]
    top = Path(top_dir).resolve()
    changed = [
        top / part.strip().strip('"')
        for line in dirty.stdout.splitlines()
        if line.strip()
        for part in line[3:].split(" -> ")
    ]
    is_dirty = dirty.returncode == 0 and any(not _is_data(c, top) for c in changed)
    return commit.strip() + (" (with uncommitted changes)" if is_dirty else "")
