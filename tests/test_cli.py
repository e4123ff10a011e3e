"""The ``stqe`` command: one short training run per preset, eval, --help and clean errors."""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from stqe.cli import main
from stqe.config import SECTIONS

PRESETS = ["sac", "redq", "aqe", "stqe", "tqc", "acc-tqc"]
SMALL = [
    *("--steps", "400", "--warmup", "200", "--batch-size", "32", "--utd", "2"),
    *("--critic-hidden", "32", "32", "--actor-hidden", "32", "32"),
    *("--eval-every", "200", "--eval-episodes", "1", "--probe-episodes", "1"),
    *("--log-every", "100", "--no-progress", "--device", "cpu", "--threads", "1"),
]
EXTRA = {
    "stqe": ["--calib-interval", "50"],
    "acc-tqc": ["--calib-start", "0", "--calib-interval", "50"],
}

EVAL_COLUMNS = [
    "env_step",
    "return_mean",
    "return_std",
    "return_min",
    "return_max",
    "episode_length",
    "bias_mean",
    "bias_std",
    "bias_mean_plain",
    "bias_std_plain",
    "probe_q_mean",
    "probe_return_mean",
    "probe_pairs",
    "drop",
    "knob",
    "wall_time",
]
TRAIN_COLUMNS = [
    "env_step",
    "grad_step",
    "train_return",
    "critic_loss",
    "actor_loss",
    "alpha",
    "entropy",
    "mean_q",
    "drop",
    "knob",
    "grad_updates_per_s",
    "env_steps_per_s",
    "wall_time",
]


def _env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}


def _stqe(*args: str) -> list[str]:
    return [sys.executable, "-m", "stqe", *args]


def _rows(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        return list(reader.fieldnames or []), list(reader)


#: Presets trained through a real ``python -m stqe`` process; the others run in-process
#: through ``stqe.cli.main`` meanwhile (same code path, without a second interpreter start-up).
SUBPROCESS_PRESETS = ("sac", "acc-tqc")


def _train_args(algo: str, out: Path) -> list[str]:
    return [
        "train",
        "--algo",
        algo,
        "--out",
        str(out),
        "--name",
        algo,
        *SMALL,
        *EXTRA.get(algo, []),
    ]


@pytest.fixture(scope="module")
def cli(tmp_path_factory) -> dict[str, tuple[int, str, str]]:
    """Every CLI invocation the module inspects, run once: (exit code, stdout, stderr) by key.

    Keys: each preset (its run directory is ``out/<preset>``), ``"help"`` and ``"discrete"``
    (an error case through the real entry point). Subprocesses run in the background while the
    in-process trainings use the other core.
    """
    out = tmp_path_factory.mktemp("cli_runs")
    commands = {algo: _train_args(algo, out) for algo in SUBPROCESS_PRESETS}
    commands["help"] = ["train", "--help"]
    commands["discrete"] = [
        *("train", "--out", str(out / "bad"), "--algo", "tqc", "--env", "CartPole-v1")
    ]
    procs = {
        key: subprocess.Popen(
            _stqe(*args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env()
        )
        for key, args in commands.items()
    }
    results: dict[str, tuple[int, str, str]] = {}
    for algo in PRESETS:
        if algo in SUBPROCESS_PRESETS:
            continue
        stdout, stderr = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
            rc = main(_train_args(algo, out))
        results[algo] = (rc, stdout.getvalue(), stderr.getvalue())
    for key, p in procs.items():
        so, se = p.communicate(timeout=300)
        results[key] = (p.returncode, so, se)
    results["out"] = (0, str(out), "")
    return results


@pytest.fixture(scope="module")
def runs(cli) -> dict[str, Path]:
    """The run directory of each preset, after checking its training exited cleanly."""
    for algo in PRESETS:
        rc, stdout, stderr = cli[algo]
        assert rc == 0, f"{algo}: exit {rc}\n{stdout}\n{stderr}"
        assert "final evaluation return" in stdout, stdout
        assert "Traceback" not in stderr, stderr
    out = Path(cli["out"][1])
    return {algo: out / algo for algo in PRESETS}


# ------------------------------------------------------------------------- training runs
@pytest.mark.parametrize("algo", PRESETS)
def test_run_directory_contents(runs, algo):
    run = runs[algo]
    for name in ("config.json", "train.csv", "eval.csv", "calibration.csv", "model.pt"):
        assert (run / name).is_file(), name
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["algo"] == algo
    assert cfg["run"]["steps"] == 400 and cfg["run"]["warmup"] == 200
    assert cfg["critic"]["critic_hidden"] == [32, 32]
    assert cfg["optim"]["actor_hidden"] == [32, 32] and cfg["optim"]["utd"] == 2
    if algo == "acc-tqc":
        assert cfg["calibrator"]["calib_start"] == 0
    if algo in ("stqe", "acc-tqc"):
        assert cfg["calibrator"]["calib_interval"] == 50
    model = torch.load(run / "model.pt", map_location="cpu", weights_only=True)
    assert model["format"] == "stqe-model-v2" and model["env_step"] == 400
    assert model["agent"]["grad_steps"] == 2 * (400 - 199)


@pytest.mark.parametrize("algo", PRESETS)
def test_csv_logs_have_the_documented_columns(runs, algo):
    header, rows = _rows(runs[algo] / "eval.csv")
    assert header == EVAL_COLUMNS
    assert [int(r["env_step"]) for r in rows] == [200, 400]
    for r in rows:
        ret = float(r["return_mean"])
        assert -16.3 * 200 <= ret <= 0.0  # a Pendulum-v1 episode return
        assert float(r["episode_length"]) == 200
        assert int(r["probe_pairs"]) == 200
        assert math.isfinite(float(r["bias_mean"]))
    header, rows = _rows(runs[algo] / "train.csv")
    assert header == TRAIN_COLUMNS
    assert [int(r["env_step"]) for r in rows] == [100, 200, 300, 400]
    assert [int(r["grad_step"]) for r in rows] == [0, 2, 202, 402]
    last = rows[-1]
    for col in ("critic_loss", "actor_loss", "alpha", "entropy", "mean_q"):
        assert math.isfinite(float(last[col])), col
    assert float(last["alpha"]) < 1.0  # the temperature was trained


@pytest.mark.parametrize("algo", ["stqe", "acc-tqc"])
def test_calibrated_presets_log_calibrations(runs, algo):
    _, rows = _rows(runs[algo] / "calibration.csv")
    assert len(rows) >= 1
    for r in rows:
        assert math.isfinite(float(r["bias"])) and int(r["pairs"]) > 0


@pytest.mark.parametrize("algo", PRESETS)
def test_tensorboard_event_file(runs, algo):
    events = list((runs[algo] / "tb").glob("events.out.tfevents.*"))
    assert len(events) == 1 and events[0].stat().st_size > 0
    ea_mod = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
    acc = ea_mod.EventAccumulator(str(events[0]))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"eval/return_mean", "train/critic_loss", "train/alpha"} <= tags
    assert [e.step for e in acc.Scalars("eval/return_mean")] == [200, 400]


@pytest.mark.parametrize("algo", PRESETS)
def test_plots_are_png_files(runs, algo):
    pngs = sorted((runs[algo] / "plots").glob("*.png"))
    names = {p.name for p in pngs}
    assert {"learning_curve.png", "bias_probe.png"} <= names
    if algo in ("stqe", "acc-tqc"):
        assert "drop_count.png" in names
    for p in pngs:
        data = p.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 1000


@pytest.mark.parametrize("algo", PRESETS)
def test_eval_prints_a_return(runs, algo, capsys):
    assert main(["eval", str(runs[algo]), "--episodes", "2", "--device", "cpu"]) == 0
    out = capsys.readouterr().out
    m = re.search(r"return (-?[\d.]+) ± ([\d.]+) over 2 deterministic episodes", out)
    assert m, out
    assert -16.3 * 200 <= float(m.group(1)) <= 0.0


# ---------------------------------------------------------------------------------- --help
def test_train_help_lists_every_config_field(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["train", "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    flat = " ".join(text.split())
    for sec, typ in SECTIONS.items():
        assert f"{sec} options" in text
        for f in dataclasses.fields(typ):
            flag = "--" + f.name.replace("_", "-")
            assert re.search(rf"{re.escape(flag)}\b", text), flag
            words = " ".join(f.metadata["help"].split()[:4])
            assert words in flat, (f.name, words)


def test_help_subprocess(cli):
    rc, stdout, _ = cli["help"]
    assert rc == 0
    assert "--calib-interval-unit" in stdout and "--ensemble-size" in stdout


# --------------------------------------------------------------------------------- errors
BAD = {
    "unknown env": (["--env", "NoSuchEnv-v0"], "unknown environment id 'NoSuchEnv-v0'"),
    "discrete": (["--algo", "tqc", "--env", "CartPole-v1"], "not support discrete action"),
    "drop": (["--algo", "aqe", "--drop", "10"], "drop=10"),
    "subset": (["--algo", "redq", "--subset-size", "11"], "subset_size m=11"),
    "steps 0": (["--steps", "0"], "steps must be a positive integer"),
    "steps -5": (["--steps", "-5"], "steps must be a positive integer"),
    "proc": (["--out", "/proc/stqe_nope"], "is not writable"),
    "algo": (["--algo", "nope"], "unknown algorithm 'nope'"),
}


def _assert_one_line_error(rc: int, stderr: str, needle: str) -> None:
    assert rc == 2
    assert "Traceback" not in stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith("stqe: error: ") and needle in lines[0], lines[0]


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_is_a_one_line_error(case, capsys, tmp_path):
    args, needle = BAD[case]
    out = [] if "--out" in args else ["--out", str(tmp_path)]
    rc = main(["train", *out, "--steps", "10", "--warmup", "0", "--device", "cpu", *args])
    _assert_one_line_error(rc, capsys.readouterr().err, needle)
    assert not any(tmp_path.iterdir())  # nothing was written for a rejected run


def test_output_path_under_a_file(capsys, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    rc = main(
        [
            "train",
            "--out",
            str(blocker / "sub"),
            "--steps",
            "10",
            "--warmup",
            "0",
            "--device",
            "cpu",
        ]
    )
    _assert_one_line_error(rc, capsys.readouterr().err, "is not writable")


def test_bad_input_subprocess(cli):
    rc, _, stderr = cli["discrete"]
    _assert_one_line_error(rc, stderr, "not support discrete action")


def test_progress_bar_to_a_log_refreshes_rarely(tmp_path):
    """stderr that is not a terminal (a log file, a pipe) gets a refresh every 30 s, not one
    per env step: this run's log holds the first draw, one per evaluation (the return shown
    beside the bar) and the last, however fast the machine."""
    from stqe.lifecycle import LOG_REFRESH_S, bar_interval

    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    assert bar_interval(io.StringIO()) == LOG_REFRESH_S == 30.0
    assert bar_interval(Tty()) == 0.1
    args = [a for a in _train_args("sac", tmp_path) if a != "--no-progress"]
    stderr = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(stderr):
        assert main(args) == 0
    draws = stderr.getvalue().count("\r")
    assert 2 <= draws <= 2 + 400 // 200 + 1, stderr.getvalue()
