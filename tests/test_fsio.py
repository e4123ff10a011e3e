"""stqe/fsio.py, the one atomic writer: all or nothing, no temp files left, one-line errors."""

from __future__ import annotations

import json
import stat
from pathlib import Path

import numpy as np
import pytest

from stqe import fsio
from stqe.errors import StqeError


def test_writes_replace_the_file_whole(tmp_path: Path) -> None:
    p = tmp_path / "a" / "b.json"
    fsio.save_json({"x": 1}, p)
    assert json.loads(p.read_text()) == {"x": 1}
    fsio.save_text("é", tmp_path / "t.txt")
    assert (tmp_path / "t.txt").read_text(encoding="utf-8") == "é"
    fsio.save_npz(tmp_path / "z.npz", a=np.arange(3))
    assert np.load(tmp_path / "z.npz")["a"].tolist() == [0, 1, 2]


def test_a_failed_write_keeps_the_old_file_and_no_temp_file(tmp_path: Path) -> None:
    p = tmp_path / "keep.txt"
    fsio.save_text("old", p)

    def boom(fh: object) -> None:
        raise RuntimeError("half-way")

    with pytest.raises(RuntimeError, match="half-way"):
        fsio.atomic_write(p, boom)
    assert p.read_text() == "old"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["keep.txt"]


def test_an_os_error_is_one_line_naming_the_path(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(StqeError, match=r"cannot write '.*file/sub/x.json': .*\(ENOTDIR\)"):
        fsio.save_json({}, blocker / "sub" / "x.json")


def test_the_new_file_gets_open_permissions_not_mkstemps(tmp_path: Path) -> None:
    p = fsio.save_text("x", tmp_path / "m.txt")
    q = tmp_path / "ref.txt"
    q.write_text("x")  # what open() gives under the current umask
    assert stat.S_IMODE(p.stat().st_mode) == stat.S_IMODE(q.stat().st_mode)
