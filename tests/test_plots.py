"""Figures from real run directories: ``stqe.plotting.plot_runs`` and ``stqe plot``."""

from __future__ import annotations

import shutil
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from stqe import AQE, STQE
from stqe.cli import main
from stqe.errors import StqeError
from stqe.plotting import _aligned, plot_runs, read_csv, run_label

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
SMALL = dict(
    warmup=200,
    batch_size=32,
    critic_hidden=[16, 16],
    actor_hidden=[16, 16],
    utd=1,
    calib_interval=100,
    eval_every=200,
    eval_episodes=1,
    probe_episodes=1,
    log_every=200,
    buffer_size=10_000,
    threads=1,
    device="cpu",
    tensorboard=False,
)


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Two STQE seeds and one AQE run, 600 env steps each (3 evaluations, 2 calibrations)."""
    threads = torch.get_num_threads()
    root = tmp_path_factory.mktemp("plots")
    out = {}
    for name, cls, seed, plots in (
        ("stqe_s0", STQE, 0, False),
        ("stqe_s1", STQE, 1, False),
        ("aqe_s0", AQE, 0, True),  # finish() also draws its own plots into RUN/plots
    ):
        model = cls("Pendulum-v1", seed=seed, run_dir=root / name, plots=plots, **SMALL)
        model.learn(600)
        model.trainer.finish()
        out[name] = root / name
    torch.set_num_threads(threads)
    return out


def _check_png(path: Path) -> None:
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE, path
    assert data[12:16] == b"IHDR"
    width, height = struct.unpack(">II", data[16:24])
    assert width > 200 and height > 200
    assert len(data) > 10_000, (path, len(data))  # axes, curves and text, not an empty canvas
    assert data.endswith(b"IEND\xaeB`\x82")


def test_runs_are_what_the_plots_need(runs: dict[str, Path]) -> None:
    for name, run in runs.items():
        ev = read_csv(run / "eval.csv")
        assert ev["env_step"].tolist() == [200.0, 400.0, 600.0]
        assert np.isfinite(ev["return_mean"]).all() and np.isfinite(ev["bias_mean"]).all()
        calib = read_csv(run / "calibration.csv")
        assert (run / "calibration.csv").exists()
        assert bool(calib) == name.startswith("stqe")
    assert run_label(runs["stqe_s0"]) == run_label(runs["stqe_s1"]) == "stqe (Pendulum-v1)"
    assert run_label(runs["aqe_s0"]) == "aqe (Pendulum-v1)"


def test_aligned_reads_every_seed(runs: dict[str, Path]) -> None:
    seeds = [runs["stqe_s0"], runs["stqe_s1"]]
    steps, vals = _aligned(seeds, "eval.csv", "return_mean")
    assert steps.tolist() == [200.0, 400.0, 600.0]
    assert vals.shape == (2, 3)
    for row, run in zip(vals, seeds, strict=True):
        np.testing.assert_array_equal(row, read_csv(run / "eval.csv")["return_mean"])
    assert not np.array_equal(vals[0], vals[1])  # two different seeds


def test_plot_runs_writes_three_pngs(runs: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "figs"
    written = plot_runs([runs["stqe_s0"], runs["stqe_s1"], runs["aqe_s0"]], out)
    names = ["learning_curve.png", "drop_count.png", "bias_probe.png"]
    assert [p.name for p in written] == names
    assert sorted(p.name for p in out.iterdir()) == sorted(names)  # no temporary files left
    for p in written:
        assert p.parent == out
        _check_png(p)


def test_drop_count_only_with_calibration_rows(runs: dict[str, Path], tmp_path: Path) -> None:
    written = plot_runs([str(runs["aqe_s0"])], tmp_path)
    assert [p.name for p in written] == ["learning_curve.png", "bias_probe.png"]
    assert not (tmp_path / "drop_count.png").exists()
    for p in written:
        _check_png(p)
    # the AQE run's own finish() drew the same two figures into RUN/plots
    own = runs["aqe_s0"] / "plots"
    assert sorted(p.name for p in own.iterdir()) == ["bias_probe.png", "learning_curve.png"]


def test_plots_need_only_the_csv_files(runs: dict[str, Path], tmp_path: Path) -> None:
    run = tmp_path / "copied"
    run.mkdir()
    for f in ("eval.csv", "calibration.csv", "train.csv", "config.json"):
        shutil.copy(runs["stqe_s1"] / f, run / f)
    written = plot_runs([run], tmp_path / "out")
    assert [p.name for p in written] == ["learning_curve.png", "drop_count.png", "bias_probe.png"]


def test_plot_runs_rejects_a_non_run_dir(runs: dict[str, Path], tmp_path: Path) -> None:
    with pytest.raises(StqeError, match="not a run directory"):
        plot_runs([runs["stqe_s0"], tmp_path], tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_cli_plot(runs: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "cli"
    proc = subprocess.run(
        [sys.executable, "-m", "stqe", "plot", str(runs["stqe_s0"]), str(runs["aqe_s0"]),
         "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    printed = [Path(line) for line in proc.stdout.split()]
    assert [p.name for p in printed] == ["learning_curve.png", "drop_count.png", "bias_probe.png"]
    for p in printed:
        assert p.parent == out
        _check_png(p)


def test_cli_plot_default_out_is_the_run_dir(
    runs: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    run = runs["stqe_s1"]
    assert main(["plot", str(run)]) == 0
    printed = [Path(line) for line in capsys.readouterr().out.split()]
    assert printed == [run / "plots" / n for n in ("learning_curve.png", "drop_count.png",
                                                   "bias_probe.png")]  # fmt: skip
    for p in printed:
        _check_png(p)


def test_cli_plot_error_on_non_run_dir(runs: dict[str, Path], tmp_path: Path) -> None:
    empty = tmp_path / "not_a_run"
    empty.mkdir()
    proc = subprocess.run(
        [sys.executable, "-m", "stqe", "plot", str(runs["stqe_s0"]), str(empty),
         "--out", str(tmp_path / "o")],
        capture_output=True,
        text=True,
        timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2
    assert proc.stderr.startswith("stqe: error:")
    assert str(empty) in proc.stderr
    assert "Traceback" not in proc.stderr
    assert proc.stdout == ""


def test_cli_plot_error_on_missing_dir(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["plot", str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("stqe: error:") and "missing" in err
