"""``stqe eval --video`` / ``record_video``: real Gymnasium RecordVideo on Pendulum-v1's
rgb_array renderer, MP4 files written; a clear error without the video extra."""

from __future__ import annotations

import contextlib
import io
import math
import sys

import pytest

from stqe import SAC, StqeError
from stqe.cli import main

pytest.importorskip("moviepy", reason="the video extra: pip install 'stqe[video]'")
pytest.importorskip("pygame", reason="the video extra: pip install 'stqe[video]'")


def test_eval_video_writes_one_mp4_per_episode(tmp_path, tiny_overrides):
    run = tmp_path / "run"
    model = SAC("Pendulum-v1", run_dir=run, tensorboard=False, **tiny_overrides)
    model.learn(100)
    files, mean = model.record_video(tmp_path / "v1", episodes=2)
    model.close()
    assert [f.suffix for f in files] == [".mp4", ".mp4"]
    assert all(f.stat().st_size > 1000 for f in files) and math.isfinite(mean)
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(["eval", str(run), "--episodes", "1", "--video", str(tmp_path / "v2")])
    assert rc == 0, err.getvalue()
    printed = [line for line in out.getvalue().splitlines() if line.endswith(".mp4")]
    assert len(printed) == 1 and (tmp_path / "v2").is_dir()


def test_video_without_moviepy_says_how_to_install(tmp_path, tiny_overrides, monkeypatch):
    model = SAC("Pendulum-v1", tensorboard=False, **tiny_overrides)
    monkeypatch.setitem(sys.modules, "moviepy", None)  # what an absent package imports as
    with pytest.raises(StqeError, match=r"pip install 'stqe\[video\]'"):
        model.record_video(tmp_path / "v")
