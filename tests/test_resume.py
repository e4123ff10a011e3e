"""Runs survive a stop: a run killed at a random env step and resumed writes the same logs.

The contract (CPU): ``stqe train`` processes are killed with SIGKILL at a random moment and
continued with ``stqe train --resume``; train.csv, eval.csv and calibration.csv must equal an
uninterrupted run's in every column but the wall-clock and speed ones, for SAC (at one fixed
kill point), STQE, stqe-honest and ACC-TQC (STQE killed twice), and so must the final weights.
Also: SIGTERM,
``--steps`` beyond the configured total, the API's ``load(run_dir)`` + ``learn``,
TensorBoard's purge on resume, and the replay buffer's save-as-of-the-last-episode-end.
"""

from __future__ import annotations

import csv
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import stqe
from stqe import SAC
from stqe.callbacks import BaseCallback
from stqe.replay import ReplayBuffer
from stqe.status import read_status

#: Columns that measure time, not learning: the only ones allowed to differ.
CLOCK = {"wall_time", "grad_updates_per_s", "env_steps_per_s"}
STEPS = 1000
BASE = [
    *("--steps", str(STEPS), "--warmup", "100", "--batch-size", "32", "--utd", "2"),
    *("--critic-hidden", "32", "32", "--actor-hidden", "32", "32", "--buffer-size", "600"),
    *("--eval-every", "200", "--eval-episodes", "2", "--probe-episodes", "1"),
    *("--log-every", "50", "--checkpoint-every", "200", "--seed", "3", "--calib-window", "400"),
    *("--no-progress", "--device", "cpu", "--threads", "1", "--no-plots", "--precision", "fp32"),
]
EXTRA = {
    "sac": [],
    "stqe": ["--ensemble-size", "4", "--calib-interval", "100"],
    # both MC-return corrections: entropy bonuses and bootstrapped tails must resume exactly
    "stqe-honest": ["--ensemble-size", "4", "--calib-interval", "100"],
    "acc-tqc": [
        "--calib-start",
        "0",
        "--calib-interval",
        "100",
        "--outputs",
        "5",
        "--drop",
        "0.5",
        "--calib-max",
        "1",
    ],
}


def _env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}


def _train(out: Path, name: str, algo: str, *extra: str) -> subprocess.Popen[bytes]:
    cmd = [sys.executable, "-m", "stqe", "train", "--algo", algo, "--out", str(out)]
    cmd += ["--name", name, *BASE, *EXTRA[algo], *extra]
    return subprocess.Popen(cmd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _resume(run: Path, *extra: str) -> subprocess.Popen[bytes]:
    cmd = [sys.executable, "-m", "stqe", "train", "--resume", str(run), "--no-progress", *extra]
    return subprocess.Popen(cmd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _finish(proc: subprocess.Popen[bytes], rc: int = 0) -> str:
    out, err = proc.communicate(timeout=600)
    text = out.decode() + err.decode()
    assert proc.returncode == rc, text
    return text


def _rows(path: Path) -> list[str]:
    try:
        return path.read_text().splitlines()
    except FileNotFoundError:
        return []


def _wait_rows(proc: subprocess.Popen[bytes], run: Path, rows: int) -> None:
    """Wait until the running ``proc`` has written ``rows`` train.csv rows."""
    deadline = time.monotonic() + 300
    while len(_rows(run / "train.csv")) - 1 < rows:
        assert proc.poll() is None, "the run ended before it could be stopped"
        assert time.monotonic() < deadline
        time.sleep(0.005)


def _kill_at_random(proc: subprocess.Popen[bytes], run: Path, rng: random.Random) -> int:
    """SIGKILL ``proc`` once train.csv holds a random number of rows; returns that number."""
    # rows are written every 50 env steps; from row 6 (env step 300) on, the checkpoint of the
    # first episode end (step 200) exists, so every kill tests a resume, never a restart
    target = rng.randint(6, STEPS // 50 - 6)
    _wait_rows(proc, run, target)
    time.sleep(rng.uniform(0.0, 0.05))  # land anywhere inside the next stretch of steps
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    return target


def _table(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return [{k: v for k, v in row.items() if k not in CLOCK} for row in csv.DictReader(fh)]


def _assert_same_run(a: Path, b: Path) -> None:
    for name in ("train.csv", "eval.csv", "calibration.csv"):
        ta, tb = _table(a / name), _table(b / name)
        assert len(ta) == len(tb), f"{name}: {len(ta)} vs {len(tb)} rows"
        for i, (ra, rb) in enumerate(zip(ta, tb, strict=True)):
            assert ra == rb, f"{name} row {i}: {ra} != {rb}"
    ma = torch.load(a / "model.pt", weights_only=True)["agent"]
    mb = torch.load(b / "model.pt", weights_only=True)["agent"]
    for part in ("actor", "critic"):
        for key, value in ma[part].items():
            assert torch.equal(value, mb[part][key]), f"{part}.{key}"


@pytest.fixture(scope="module")
def references(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Uninterrupted runs of each algorithm (started together, in parallel)."""
    out = tmp_path_factory.mktemp("reference")
    procs = {algo: _train(out, algo, algo) for algo in EXTRA}
    for proc in procs.values():
        _finish(proc)
    return {algo: out / algo for algo in EXTRA}


# SAC's SIGKILL + resume is test_tensorboard_resumes_at_the_checkpoint_step (same comparison)
@pytest.mark.parametrize("algo", ["stqe", "stqe-honest", "acc-tqc"])
def test_sigkill_then_resume_equals_an_uninterrupted_run(algo, references, tmp_path):
    # a different kill point every time the suite runs; STQE_KILL_SEED=N replays a failure
    seed = int(os.environ.get("STQE_KILL_SEED", random.randrange(2**32)))
    rng = random.Random(seed)
    kills = 2 if algo == "stqe" else 1
    run = tmp_path / algo
    proc = _train(tmp_path, algo, algo)
    points = []
    for _ in range(kills):
        points.append(_kill_at_random(proc, run, rng))
        st = read_status(run)
        assert st is None or st["status"] == "interrupted", st  # a killed run is never finished
        proc = _resume(run)
    text = _finish(proc)
    where = f"STQE_KILL_SEED={seed}, killed at rows {points}"
    assert "resuming" in text, (where, text)
    try:
        _assert_same_run(references[algo], run)
    except AssertionError as exc:
        raise AssertionError(f"{where}: {exc}") from None
    st = read_status(run)
    assert st is not None and st["status"] == "finished" and st["env_step"] == STEPS, where


def test_sigterm_writes_a_checkpoint_and_says_how_to_resume(references, tmp_path):
    run = tmp_path / "sac"
    proc = _train(tmp_path, "sac", "sac")
    _wait_rows(proc, run, 8)
    proc.send_signal(signal.SIGTERM)
    text = _finish(proc, rc=128 + signal.SIGTERM)
    assert f"stqe train --resume {run}" in text, text
    st = read_status(run)
    assert st is not None and st["status"] == "interrupted" and "SIGTERM" in st["reason"]
    assert st["checkpoint_step"] is not None and st["checkpoint_step"] % 200 == 0
    assert (run / "checkpoint.pt").is_file() and not (run / "model.pt").exists()
    _finish(_resume(run))
    _assert_same_run(references["sac"], run)


def test_resume_to_a_larger_step_count_and_of_a_finished_run(tmp_path):
    short, long = tmp_path / "short", tmp_path / "long"
    procs = [_train(tmp_path, "short", "sac", "--steps", "800")]
    procs.append(_train(tmp_path, "long", "sac", "--steps", "1200"))
    for p in procs:
        _finish(p)
    assert "nothing to do" in _finish(_resume(short))
    _finish(_resume(short, "--steps", "1200"))
    _assert_same_run(long, short)
    assert read_status(short)["steps"] == 1200  # type: ignore[index]
    text = _finish(_resume(short, "--steps", "600"), rc=2)
    assert "steps=600 is below env step 1200, which" in text  # the run's step, not the ckpt's
    text = _finish(_resume(short, "--utd", "3"), rc=2)
    assert "--utd cannot be given with --resume" in text


def test_api_load_of_a_run_directory_continues_it(tiny_overrides, tmp_path):
    kw = {**tiny_overrides, "eval_every": 200, "log_every": 50, "checkpoint_every": 200}
    whole = SAC("Pendulum-v1", seed=1, run_dir=tmp_path / "whole", tensorboard=False, **kw)
    whole.learn(800)
    whole.close()
    first = SAC("Pendulum-v1", seed=1, run_dir=tmp_path / "parts", tensorboard=False, **kw)
    first.learn(400)
    first.close()
    second = stqe.load(tmp_path / "parts", device="cpu")  # the checkpoint: buffer and all
    assert type(second) is SAC and second.num_timesteps == 400
    assert len(second.trainer.replay) == 400
    second.learn(400)  # continues counting (SB3's reset_num_timesteps=False)
    second.close()
    assert second.num_timesteps == 800
    _assert_same_run(tmp_path / "whole", tmp_path / "parts")


def test_a_log_replaced_or_deleted_under_a_running_run_is_put_back(tiny_overrides, tmp_path):
    """A `git checkout` of a committed run directory while the run writes it puts older copies
    of its CSVs and status.json at their paths (new files); a sync tool may delete one. The run
    writes its own CSV back before its next row, with a warning, so its logs come out whole,
    and its next status heartbeat writes its true state."""
    kw = {**tiny_overrides, "eval_every": 200, "log_every": 50, "checkpoint_every": 200}
    whole = SAC("Pendulum-v1", seed=1, run_dir=tmp_path / "whole", tensorboard=False, **kw)
    whole.learn(800)
    whole.close()
    run, old = tmp_path / "hit", tmp_path / "committed"
    old.mkdir()
    healed: list[tuple[str, str, int, int]] = []

    class Checkout(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps == 250:  # the state a commit recorded
                for name in ("train.csv", "eval.csv"):
                    shutil.copy(run / name, old / name)
            elif self.num_timesteps == 520:  # checkout: the old content, as a new file
                for name in ("train.csv", "eval.csv"):
                    shutil.copy(old / name, run / f".{name}.new")
                    os.replace(run / f".{name}.new", run / name)
                committed = {"status": "interrupted", "reason": "stopped by SIGTERM", "steps": 9}
                (run / "status.json").write_text(json.dumps(committed))
            elif self.num_timesteps == 560:  # the heartbeat at 550 wrote the true state back
                st = json.loads((run / "status.json").read_text())
                healed.append((st["status"], st["reason"], st["steps"], st["env_step"]))
            elif self.num_timesteps == 700:
                (run / "eval.csv").unlink()
            return True

    hit = SAC("Pendulum-v1", seed=1, run_dir=run, tensorboard=False, **kw)
    with pytest.warns(UserWarning, match="replaced or deleted while this run wrote it") as got:
        hit.learn(800, callback=Checkout())
    hit.close()
    assert healed == [("running", "", 800, 550)]
    restored = {str(w.message).split("'")[1] for w in got}
    assert restored == {str(run / "train.csv"), str(run / "eval.csv")}
    _assert_same_run(tmp_path / "whole", run)


def test_tensorboard_resumes_at_the_checkpoint_step(references, tmp_path):
    """SIGKILL + resume of SAC: the same logs and weights as the uninterrupted run, and
    TensorBoard's events purged back to the checkpoint step."""
    ea = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
    run = tmp_path / "sac"
    proc = _train(tmp_path, "sac", "sac")
    _wait_rows(proc, run, 10)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert "resuming" in _finish(_resume(run))
    _assert_same_run(references["sac"], run)
    acc = ea.EventAccumulator(str(run / "tb"))  # reads every events file of the directory
    acc.Reload()
    steps = [e.step for e in acc.Scalars("eval/return_mean")]
    assert steps == list(range(200, STEPS + 1, 200))  # no step doubled, none lost


def test_replay_state_as_of_the_mark_survives_wrap_around() -> None:
    buf = ReplayBuffer(10, 2, 1, torch.device("cpu"))

    def add(i: int) -> None:
        buf.add([i, -i], [i / 100], float(i), [i + 1, 0], i % 7 == 0, False)

    for i in range(13):  # wrapped once already
        add(i)
    buf.mark()
    expected = buf.state_dict()
    for i in range(13, 31):  # overwrite every slot, more than once
        add(i)
    got = buf.state_dict(at_mark=True)
    assert got["total"] == 13
    for key, value in expected.items():
        if isinstance(value, torch.Tensor):
            assert torch.equal(got[key], value), key
    fresh = ReplayBuffer(10, 2, 1, torch.device("cpu"))
    fresh.load_state_dict(got)
    assert fresh.total == 13 and torch.equal(fresh.obs, expected["obs"])  # type: ignore[arg-type]


def test_eval_of_a_finished_run_repeats_its_last_evaluation(references, capsys):
    from stqe.cli import main

    run = references["sac"]
    last = _table(run / "eval.csv")[-1]
    assert main(["eval", str(run), "--episodes", "2", "--device", "cpu"]) == 0
    out = capsys.readouterr().out
    assert f"return {float(last['return_mean']):.2f} ± {float(last['return_std']):.2f}" in out
    assert "not a final result" not in out


def test_an_unmarked_buffer_keeps_no_overwritten_rows() -> None:
    buf = ReplayBuffer(4, 1, 1, torch.device("cpu"))  # a trainer without a run directory
    for i in range(50):
        buf.add([i], [0.0], 0.0, [i], False, False)
    assert buf._undo == []
    buf.mark()
    for i in range(3):
        buf.add([i], [0.0], 0.0, [i], False, False)
    assert len(buf._undo) == 3
