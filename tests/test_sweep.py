"""``stqe sweep``: specs, a local sweep end to end, idempotent re-runs, resume, failures, Ray.

Real components at tiny sizes (16-unit networks, 200-600 env steps): runs train in spawned
worker processes (local backend) or Ray tasks on a real local Ray runtime.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import pytest

from stqe.errors import StqeError
from stqe.experiments.progress import Progress, time_left_s
from stqe.experiments.runner import run_one
from stqe.experiments.spec import from_flags, load_toml, parse_seeds
from stqe.experiments.sweep import Sweep, main
from stqe.presets import make_config
from stqe.status import RunLock, read_status, write_status

TINY: dict[str, Any] = dict(
    critic_hidden=[16, 16],
    actor_hidden=[16, 16],
    batch_size=16,
    warmup=20,
    steps=200,
    eval_every=100,
    eval_episodes=1,
    probe_episodes=0,
    log_every=50,
    checkpoint_every=100,
    buffer_size=1000,
    plots=False,
    device="cpu",
    threads=1,
    precision="fp32",
)


def flags(**extra: Any) -> list[str]:
    """TINY (and ``extra``) as stqe config flags."""
    out: list[str] = []
    for name, value in {**TINY, **extra}.items():
        flag = "--" + name.replace("_", "-")
        if isinstance(value, bool):
            out.append(flag if value else f"--no-{name.replace('_', '-')}")
        elif isinstance(value, list):
            out += [flag, *map(str, value)]
        else:
            out += [flag, str(value)]
    return out


STQE_TABLE = "ensemble_size = 3\nutd = 1\ncalib_window = 500\ncalib_interval = 50\n"
#: Columns that measure time, not learning (as in tests/test_resume.py).
CLOCK = {"wall_time", "grad_updates_per_s", "env_steps_per_s"}


def _table(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return [{k: v for k, v in row.items() if k not in CLOCK} for row in csv.DictReader(fh)]


def _assert_same_logs(a: Path, b: Path) -> None:
    for name in ("train.csv", "eval.csv"):
        ta, tb = _table(a / name), _table(b / name)
        assert len(ta) == len(tb) and ta, f"{name}: {len(ta)} vs {len(tb)} rows"
        for i, (ra, rb) in enumerate(zip(ta, tb, strict=True)):
            assert ra == rb, f"{name} row {i}: {ra} != {rb}"


def _summary(out: Path) -> dict[str, Any]:
    return json.loads((out / "sweep.json").read_text())


def _rows(out: Path) -> dict[str, dict[str, Any]]:
    return {r["run_dir"]: r for r in _summary(out)["runs"]}


def _toml(path: Path, body: str) -> Path:
    path.write_text(textwrap.dedent(body))
    return path


# ============================================================================= 1. spec parsing
def test_seeds_parse() -> None:
    assert parse_seeds("0-4") == [0, 1, 2, 3, 4]
    assert parse_seeds("0,2,5") == [0, 2, 5]
    assert parse_seeds("3") == [3] and parse_seeds(3) == [3] and parse_seeds([1, 2]) == [1, 2]
    assert parse_seeds("0-2, 7") == [0, 1, 2, 7]
    for bad, why in (
        ("4-2", r"'4-2' is empty \(start > end\)"),
        ("a", r"bad seeds 'a'; use a range"),
        ("1,1", r"seed 1 is listed twice"),
        ("-1", r"bad seeds '-1'"),
        ("", r"bad seeds ''"),
        (True, r"got True"),
        (1.5, r"got 1\.5"),
        ("0-4294967296", r"integers in \[0, 4294967295\]"),
    ):
        with pytest.raises(StqeError, match=why):
            parse_seeds(bad)


def test_progress_in_a_log_file_prints_on_change_and_periodically(tmp_path: Path) -> None:
    """Not a terminal: a line when the counts change and at least every ``every_s`` seconds;
    no rate is quoted before the runs were watched for RATE_MIN_S (it would read 0)."""
    now = [0.0]
    stream = io.StringIO()
    progress = Progress(stream, every_s=600.0, clock=lambda: now[0])
    sweep = Sweep(from_flags(["sac"], ["Pendulum-v1"], "0-1", tmp_path / "sw"), progress=progress)
    sweep.plan()
    for s in sweep.states:
        s.status, s.seen_step, s.env_step = "running", 1000, 1000
    sweep._show()
    assert stream.getvalue().splitlines() == [
        "stqe sweep: 0/2 done (0 skipped), 2 running, 0 failed, 0 to go; measuring steps/s"
    ]
    now[0] = 20.0
    for s in sweep.states:
        s.env_step += 200  # 400 steps in 20 s
    sweep._show()
    assert len(stream.getvalue().splitlines()) == 1  # same counts, 20 s later: no line
    now[0] = 600.0
    for s in sweep.states:
        s.env_step += 5800  # the rate is over the recent window: 11 600 steps in 580 s
    sweep._show()
    # 2 runs of 20 000 steps at 7000, each at its own 10 steps/s: 13 000 s of run time each,
    # shared by the 2 running workers: 1300 s
    assert sweep.time_left(20.0) == pytest.approx(1300.0)
    assert (
        stream.getvalue()
        .splitlines()[-1]
        .endswith("running, 0 failed, 0 to go; 20 steps/s, about 22 min left")
    )
    now[0] = 601.0
    sweep.states[0].status = "finished"
    sweep._show()
    lines = stream.getvalue().splitlines()
    assert len(lines) == 3 and lines[-1].startswith("stqe sweep: 1/2 done"), lines
    assert sweep.time_left(10.0) == pytest.approx(1300.0)  # the finished run no longer counts
    # the rate is taken between the moments the total moved: polls in between change nothing
    now[0] = 650.0
    assert sweep.rate() == pytest.approx(20.0)
    now[0] = 950.0  # nothing moved for a whole window (300 s): stalled
    assert sweep.rate() == 0.0
    now[0] = 960.0
    sweep.states[1].env_step += 500  # one log_every jump after the stall
    assert sweep.rate() == pytest.approx(500 / 360)  # between the moves at 600 s and 960 s


def test_time_left_times_each_run_at_the_speed_of_its_variant() -> None:
    """A run's own speed first, then its variant's finished runs on its env, then on any env,
    then the fallback; the run-seconds shared by the jobs (numbers by hand)."""
    measured = [
        ("sac", "Hopper-v5", 40.0),
        ("sac", "Hopper-v5", 50.0),  # median 45
        ("stqe", "Hopper-v5", 5.0),
        ("stqe", "Walker2d-v5", 4.0),
        ("aqe", "Hopper-v5", math.nan),  # a run without a speed counts for nothing
    ]
    runs = [
        (9000, "sac", "Hopper-v5", None),  # 9000 / 45 = 200 s
        (1000, "stqe", "Hopper-v5", 2.0),  # its own speed: 500 s
        (4500, "stqe", "HalfCheetah-v5", None),  # stqe on any env: median(5, 4) = 4.5 -> 1000 s
        (300, "aqe", "Hopper-v5", None),  # nothing measured: the fallback 3 -> 100 s
        (0, "redq", "Hopper-v5", None),  # nothing left
    ]
    assert time_left_s(runs, measured, 3.0, 1) == pytest.approx(1800.0)
    assert time_left_s(runs, measured, 3.0, 2) == pytest.approx(900.0)
    assert time_left_s(runs, measured, 0.0, 2) == math.inf  # a run with no speed at all
    assert time_left_s(runs[:3], measured, 0.0, 0) == pytest.approx(1700.0)  # jobs >= 1


def test_time_left_of_a_sweep_reads_the_finished_runs_speed(tmp_path: Path) -> None:
    """After a cheap SAC run finished, the ensemble runs to come are timed at the ensemble's
    own finished speed, not at SAC's (the estimate once read 13 h for 127 h of runs)."""
    now = [0.0]
    progress = Progress(io.StringIO(), clock=lambda: now[0])
    sweep = Sweep(
        from_flags(["sac", "stqe"], ["Pendulum-v1"], "0-1", tmp_path / "sw"), progress=progress
    )
    sweep.plan()
    by = {(s.spec.algo, s.spec.seed): s for s in sweep.states}
    for algo, rate in (("sac", 40.0), ("stqe", 4.0)):
        done = by[algo, 0]
        done.status, done.env_step = "finished", int(done.config["run"]["steps"])
        done.path.mkdir(parents=True)
        rows = ["env_step,grad_step,env_steps_per_s,wall_time", "500,0,2000,1"]
        rows += [f"{1000 * k},{1000 * k - 500},{rate + k % 2},{k * 10}" for k in range(1, 6)]
        (done.path / "train.csv").write_text("\n".join(rows) + "\n")
    # medians of the trained windows (their row and the one before both trained): k = 2..5
    speed = {"sac": 40.5, "stqe": 4.5}
    want = sum(
        (int(s.config["run"]["steps"]) - int(s.config["run"]["warmup"])) / speed[s.spec.algo]
        for s in (by["sac", 1], by["stqe", 1])
    )
    assert sweep.time_left(40.0) == pytest.approx(want)
    sweep.jobs = 2
    assert sweep.time_left(40.0) == pytest.approx(want / 2)

    # a running run past its warm-up, polled from its status.json, goes at its own speed
    sweep.jobs = 1
    run = by["stqe", 1]
    steps, warmup = int(run.config["run"]["steps"]), int(run.config["run"]["warmup"])
    run.path.mkdir(parents=True)
    lock = RunLock(run.path)  # a live run holds its lock (else its status reads interrupted)
    try:
        index = sweep.states.index(run)
        for t, step in ((0.0, warmup + 1000), (100.0, warmup + 1200)):  # 2 steps/s
            now[0] = t
            write_status(run.path, status="running", env_step=step, steps=steps)
            sweep._poll([index])
    finally:
        lock.release()
    sac_left = (steps - warmup) / speed["sac"]
    assert sweep.time_left(40.0) == pytest.approx(sac_left + (steps - warmup - 1200) / 2.0)


def test_a_runs_own_speed_leaves_out_its_warm_up(tmp_path: Path) -> None:
    """The warm-up's steps take no updates and run far faster: moves seen during it are not
    part of a run's own speed (a window that held them once read "about 71 min left" for
    ~2.3 h of work, just after a warm-up)."""
    now = [0.0]
    progress = Progress(io.StringIO(), clock=lambda: now[0])
    sweep = Sweep(from_flags(["stqe"], ["Pendulum-v1"], "0", tmp_path / "sw"), progress=progress)
    sweep.plan()
    run = sweep.states[0]
    steps, warmup = int(run.config["run"]["steps"]), int(run.config["run"]["warmup"])
    run.path.mkdir(parents=True)
    lock = RunLock(run.path)
    try:
        # 300 steps of warm-up in 10 s (30 steps/s), then 2 steps/s once updates began
        for t, step in ((0.0, warmup - 300), (10.0, warmup), (110.0, warmup + 200)):
            now[0] = t
            write_status(run.path, status="running", env_step=step, steps=steps)
            sweep._poll([0])
    finally:
        lock.release()
    assert sweep._own[0] == pytest.approx(2.0)  # 200 steps in 100 s; with the warm-up: 500 in 110 s
    assert sweep.time_left(40.0) == pytest.approx((steps - warmup - 200) / 2.0)


def test_flags_and_toml_give_the_same_runs(tmp_path: Path) -> None:
    path = _toml(
        tmp_path / "s.toml",
        """
        out = "sw"
        envs = ["Pendulum-v1", "MountainCarContinuous-v0"]
        seeds = "0-1"
        [overrides]
        steps = 300
        warmup = 50
        [algos.sac]
        [algos.stqe]
        """,
    )
    a = load_toml(path)
    b = from_flags(
        ["sac", "stqe"], ["Pendulum-v1", "MountainCarContinuous-v0"], "0-1", "sw",
        overrides={"steps": 300, "warmup": 50},
    )  # fmt: skip
    assert a.runs == b.runs and a.out == b.out == Path("sw") and a.steps == b.steps == 300
    assert [r.run_dir for r in a.runs[:3]] == [
        "sac/Pendulum-v1/s0",
        "sac/Pendulum-v1/s1",
        "sac/MountainCarContinuous-v0/s0",
    ]
    assert len(a.runs) == 8 and {r.config().run.warmup for r in a.runs} == {50}
    assert load_toml(path, algos=["stqe"], seeds="4").runs == from_flags(
        ["stqe"], ["Pendulum-v1", "MountainCarContinuous-v0"], "4", "sw",
        overrides={"steps": 300, "warmup": 50},
    ).runs  # fmt: skip


def test_runs_are_handed_out_seed_by_seed_resumable_first() -> None:
    """A sweep starts its runs seed by seed over every env and algorithm (so a stopped sweep
    leaves whole seeds for `stqe report --pair`), runs with a checkpoint before all others."""
    from stqe.experiments.sweep import run_order

    spec = from_flags(
        ["stqe", "aqe"], ["Pendulum-v1", "MountainCarContinuous-v0"], "0-1", "sw",
        overrides={"steps": 300, "warmup": 50},
    )  # fmt: skip
    names = [r.run_dir for r in spec.runs]  # the spec's own order: algo, env, seed
    assert names[:2] == ["stqe/Pendulum-v1/s0", "stqe/Pendulum-v1/s1"]
    order = [names[i] for i in run_order(spec.runs, [False] * len(names))]
    assert order == [
        "stqe/Pendulum-v1/s0",
        "aqe/Pendulum-v1/s0",
        "stqe/MountainCarContinuous-v0/s0",
        "aqe/MountainCarContinuous-v0/s0",
        "stqe/Pendulum-v1/s1",
        "aqe/Pendulum-v1/s1",
        "stqe/MountainCarContinuous-v0/s1",
        "aqe/MountainCarContinuous-v0/s1",
    ]
    resumable = [n in ("aqe/Pendulum-v1/s1", "stqe/MountainCarContinuous-v0/s1") for n in names]
    order = [names[i] for i in run_order(spec.runs, resumable)]
    # checkpoints first (among them the same seed, env, algorithm order), then the rest
    assert order[:2] == ["aqe/Pendulum-v1/s1", "stqe/MountainCarContinuous-v0/s1"]
    assert order[2:4] == ["stqe/Pendulum-v1/s0", "aqe/Pendulum-v1/s0"]
    assert sorted(order) == sorted(names)


def test_dry_run_lists_the_runs_in_hand_out_order(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "sw"
    argv = ["--algos", "sac", "aqe", "--seeds", "0-1", "--steps", "300", "--warmup", "50"]
    assert main([*argv, "--out", str(out), "--dry-run"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [ln.split()[0] for ln in lines] == ["1.", "2.", "3.", "4."]
    assert [ln.split()[-1].split("sw/")[1] for ln in lines] == [
        "sac/Pendulum-v1/s0",
        "aqe/Pendulum-v1/s0",
        "sac/Pendulum-v1/s1",
        "aqe/Pendulum-v1/s1",
    ]
    assert not out.exists()  # a dry run creates nothing


def test_hand_out_keeps_the_grid_seed_order_when_a_later_seed_comes_first(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """With SAC seed 0 finished, the first pending run is SAC seed 1; the sweep must still hand
    out seed 0 (AQE's) before seed 1 (found by the seed study: STQE seed 4 went before AQE 2)."""
    out = tmp_path / "sw"
    assert main(["--algos", "sac", "--seeds", "0", "--out", str(out), *flags()]) == 0
    capsys.readouterr()
    argv = ["--algos", "sac", "aqe", "--seeds", "0-1", "--out", str(out), *flags()]
    assert main([*argv, "--dry-run"]) == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if not ln.startswith("skip")]
    assert [ln.split()[-1].split("sw/")[1] for ln in lines] == [
        "aqe/Pendulum-v1/s0",
        "sac/Pendulum-v1/s1",
        "aqe/Pendulum-v1/s1",
    ]


def test_per_algo_overrides_variants_and_flags(tmp_path: Path) -> None:
    path = _toml(
        tmp_path / "s.toml",
        """
        out = "sw"
        envs = ["Pendulum-v1"]
        seeds = "0"
        [overrides]
        utd = 2
        [algos.sac]
        utd = 1
        [algos.aqe]
        drop = 3
        [variants.redq-g20]
        algo = "redq"
        utd = 20
        """,
    )
    cfgs = {r.run_dir: r.config() for r in load_toml(path, flags={"warmup": 300}).runs}
    assert list(cfgs) == ["sac/Pendulum-v1/s0", "aqe/Pendulum-v1/s0", "redq-g20/Pendulum-v1/s0"]
    sac, aqe, g20 = cfgs.values()
    assert (sac.algo, sac.optim.utd, sac.target.drop) == ("sac", 1, 0.0)
    assert (aqe.algo, aqe.optim.utd, aqe.target.drop) == ("aqe", 2, 3.0)
    assert (g20.algo, g20.optim.utd, g20.critic.ensemble_size) == ("redq", 20, 10)
    assert {c.run.warmup for c in cfgs.values()} == {300}  # a flag applies to every run
    assert {r.config().optim.utd for r in load_toml(path, flags={"utd": 7}).runs} == {7}
    only = load_toml(path, algos=["redq-g20"]).runs
    assert [(r.label, r.algo) for r in only] == [("redq-g20", "redq")]


BAD_SPECS = {
    "unknown algorithm": ("[algos.sacc]\n", "unknown algorithm 'sacc'"),
    "unknown field": ("[algos.aqe]\ndropp = 3\n", "[algos.aqe]: unknown config field 'dropp'"),
    "bad type": ('[overrides]\nutd = "five"\n', "utd must be an integer"),
    "bad seeds": ('seeds = "4-1"\n[algos.sac]\n', "seed range '4-1' is empty"),
    "bad toml": ("[algos.sac\n", "not valid TOML"),
    "resolve": ("[algos.sac]\ngamma = 2.0\n", "gamma must lie in [0, 1]"),
    "run length": ("[algos.sac]\nsteps = 100\nwarmup = 200\n", "warmup (200) >= steps (100)"),
    "field at top level": ("steps = 10\n[algos.sac]\n", "config fields go under [overrides]"),
    "grid field": ("[overrides]\nseed = 3\n[algos.sac]\n", "use `seeds` instead"),
    "variant without algo": ("[variants.x]\nutd = 3\n", "needs `algo"),
    "unknown env": ('envs = ["Nope-v0"]\n[algos.sac]\n', "unknown environment id 'Nope-v0'"),
    "tqc discrete": ('envs = ["CartPole-v1"]\n[algos.tqc]\n', "not support discrete action"),
}


@pytest.mark.parametrize("case", list(BAD_SPECS))
def test_bad_specs_raise_one_line_and_create_nothing(
    case: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.chdir(tmp_path)
    body, message = BAD_SPECS[case]
    path = tmp_path / "bad.toml"
    path.write_text('out = "sweeps/x"\n' + body)
    assert main([str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith("stqe: error: "), err
    assert message in err and "bad.toml" in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml"]  # nothing created


def test_bad_flags_raise_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = str(tmp_path / "x")
    for argv, message in (
        (["--algos", "nope", "--out", out], "unknown algorithm 'nope'"),
        (["--algos", "sac"], "give --out"),
        (["--algos", "sac", "--out", out, "--seeds", "1,1"], "seed 1 is listed twice"),
        (["--algos", "sac", "--out", out, "--address", "auto"], "add --backend ray"),
    ):
        assert main(argv) == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


# ===================================================================== 2. a local sweep, twice
@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[str], Path]:
    root = tmp_path_factory.mktemp("local")
    spec = _toml(root / "tiny.toml", f'seeds = "0-1"\n[algos.sac]\n[algos.stqe]\n{STQE_TABLE}')
    out = root / "sweep"
    argv = [str(spec), "--out", str(out), "--jobs", "2", "--no-tensorboard", *flags()]
    assert main(argv) == 0
    return argv, out


def test_local_sweep_runs_every_run_and_a_rerun_starts_nothing(
    local_sweep: tuple[list[str], Path], capsys: pytest.CaptureFixture[str]
) -> None:
    argv, out = local_sweep
    rows = _rows(out)
    names = [f"{a}/Pendulum-v1/s{s}" for a in ("sac", "stqe") for s in (0, 1)]
    assert list(rows) == names
    for name in names:
        st = read_status(out / name)
        assert st is not None and st["status"] == "finished" and st["env_step"] == 200, st
        assert rows[name]["status"] == "finished" and rows[name]["action"] == "started"
        pid = int(rows[name]["worker"].rsplit(" pid ", 1)[1])
        assert pid != os.getpid()  # ran in a spawned worker, not in the sweep's process
    assert json.loads((out / "stqe/Pendulum-v1/s0/config.json").read_text())["critic"] == {
        "ensemble_size": 3,
        "outputs": 1,
        "critic_hidden": [16, 16],
    }
    summary = _summary(out)
    assert summary["state"] == "finished" and summary["totals"]["finished"] == 4
    assert summary["command"].startswith("stqe sweep ") and "--jobs 2" in summary["command"]
    before = {n: (out / n / "eval.csv").read_bytes() for n in names}

    capsys.readouterr()
    assert main(argv) == 0  # the same command again: nothing to do
    assert {r["action"] for r in _rows(out).values()} == {"skipped"}
    assert {n: (out / n / "eval.csv").read_bytes() for n in names} == before
    assert "4/4 finished (4 skipped)" in capsys.readouterr().err

    # another config for an existing run directory is refused up front, naming run and field
    assert main([*argv, "--utd", "2"]) == 2
    err = capsys.readouterr().err
    assert "sac/Pendulum-v1/s0" in err and "utd=2" in err, err
    assert {n: (out / n / "eval.csv").read_bytes() for n in names} == before


def test_steps_may_grow(local_sweep: tuple[list[str], Path]) -> None:
    """A larger --steps continues a finished run from its checkpoint (in-process here)."""
    argv, out = local_sweep
    spec = load_toml(argv[0], flags={**TINY, "steps": 300}, out=out, algos=["sac"], seeds="1")
    sweep = Sweep(spec)
    [state] = sweep.plan()
    assert state.status == "pending" and state.env_step == 200  # not skipped: it continues
    sweep._reconcile()  # stopped before it was handed out: its status.json says finished at 200
    assert state.status == "pending", "a run the sweep grew is not finished until it continues"
    run = out / "sac/Pendulum-v1/s1"
    res = run_one(str(run), state.config, 1, tensorboard=False)
    assert (res["action"], res["status"], res["env_step"]) == ("resumed", "finished", 300), res
    assert json.loads((run / "config.json").read_text())["run"]["steps"] == 300
    assert [r["env_step"] for r in _table(run / "eval.csv")] == ["100", "200", "300"]
    with pytest.raises(
        StqeError, match=r"steps=200 \(the run has steps=300; steps may only grow\)"
    ):
        Sweep(load_toml(argv[0], flags=TINY, out=out, algos=["sac"], seeds="1")).plan()


# ============================================================ 3. killed runs continue exactly
#: Steps of the interrupted run (the reference runs as many).
LONG = 600


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """SAC seed 0, LONG steps, never interrupted (run in this process)."""
    run = tmp_path_factory.mktemp("reference") / "sac/Pendulum-v1/s0"
    cfg = make_config("sac", "Pendulum-v1", seed=0, **{**TINY, "steps": LONG})
    res = run_one(str(run), cfg.to_dict(), 1, tensorboard=False)
    assert res["status"] == "finished", res
    return run


def _env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}


def _wait_for(run: Path, proc: subprocess.Popen[bytes], done: Any, what: str) -> dict[str, Any]:
    deadline = time.monotonic() + 120
    while True:
        st = read_status(run) if (run / "status.json").exists() else None
        if st is not None and done(st):
            return st
        if proc.poll() is not None:
            out, err = proc.communicate()
            raise AssertionError(f"ended before {what}: {out.decode()}{err.decode()}")
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.005)


def test_killed_run_resumes_and_a_stopped_sweep_continues_exactly(
    reference: Path, tmp_path: Path
) -> None:
    out = tmp_path / "sweep"
    run = out / "sac/Pendulum-v1/s0"
    tiny = flags(steps=LONG)
    # a run of the sweep started by hand with `stqe train`, SIGKILLed after its first checkpoint
    cmd = [sys.executable, "-m", "stqe", "train", "--algo", "sac", "--seed", "0", "--out"]
    cmd += [str(run.parent), "--name", "s0", "--no-progress", *tiny]
    proc = subprocess.Popen(cmd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    _wait_for(run, proc, lambda st: st.get("checkpoint_step"), "the first checkpoint")
    proc.send_signal(signal.SIGKILL)
    proc.communicate()
    st = read_status(run)
    assert st is not None and st["status"] == "interrupted", st

    # the sweep resumes it; a SIGINT of the sweep process alone (what Ctrl-C amounts to: the
    # workers have process groups of their own) stops it with a checkpoint
    argv = ["--algos", "sac", "--seeds", "0", "--out", str(out), "--jobs", "1"]
    argv += ["--no-tensorboard", *tiny]
    sweep_cmd = [sys.executable, "-m", "stqe.experiments.sweep", *argv]
    proc = subprocess.Popen(
        sweep_cmd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        start_new_session=True,
    )  # fmt: skip
    first, killed = st["checkpoint_step"], st["pid"]
    _wait_for(
        run,
        proc,
        lambda s: s["status"] == "running" and s["pid"] != killed and s["env_step"] > first,
        "the resumed run's progress",
    )
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=120)
    text = stdout.decode() + stderr.decode()
    assert proc.returncode == 130, text
    assert "continue with: stqe sweep --algos sac --seeds 0" in text, text
    st = read_status(run)
    assert st is not None and st["status"] == "interrupted" and "SIGINT" in st["reason"], st
    row = _rows(out)["sac/Pendulum-v1/s0"]
    assert (row["status"], row["action"]) == ("interrupted", "resumed"), row
    assert _summary(out)["state"] == "interrupted"

    # the same command again finishes it: logs as if it had never been stopped
    assert main(argv) == 0
    row = _rows(out)["sac/Pendulum-v1/s0"]
    assert (row["status"], row["action"], row["env_step"]) == ("finished", "resumed", LONG), row
    _assert_same_logs(reference, run)


def test_interrupted_run_without_its_checkpoint_is_said_to_start_again(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """status.json says interrupted at step 100, but checkpoint.pt is gone (a fresh clone: the
    checkpoints are not in git): dry-run and the sweep say it starts again from 0, and it does."""
    out = tmp_path / "sweep"
    argv = ["--algos", "sac", "--seeds", "0", "--out", str(out), "--jobs", "1"]
    argv += ["--no-tensorboard", *flags()]
    assert main(argv) == 0
    run = out / "sac/Pendulum-v1/s0"
    st = json.loads((run / "status.json").read_text())
    st.update(status="interrupted", env_step=100, checkpoint_step=100, reason="stopped")
    (run / "status.json").write_text(json.dumps(st))
    for name in ("checkpoint.pt", "model.pt"):
        (run / name).unlink(missing_ok=True)
    capsys.readouterr()
    assert main([*argv, "--dry-run"]) == 0
    said = "interrupted at env step 100, but its checkpoint.pt is missing"
    assert said in capsys.readouterr().out
    assert main(argv) == 0
    assert f"sac/Pendulum-v1/s0 {said}" in capsys.readouterr().err
    row = _rows(out)["sac/Pendulum-v1/s0"]
    assert (row["status"], row["action"], row["env_step"]) == ("finished", "restarted", 200), row


# ============================================================================ 4. a failing run
BROKEN_ENV = """
from gymnasium.envs.classic_control.pendulum import PendulumEnv
from gymnasium.envs.registration import register


class BrokenPendulum(PendulumEnv):
    steps = 0

    def step(self, action):
        BrokenPendulum.steps += 1
        if BrokenPendulum.steps > 30:
            raise RuntimeError("boom in the env")
        return super().step(action)


register("BrokenPendulum-v0", entry_point=BrokenPendulum, max_episode_steps=200)
"""


def test_a_failing_run_is_reported_and_the_others_finish(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "stqe_sweep_brokenenv.py").write_text(BROKEN_ENV)
    monkeypatch.syspath_prepend(str(tmp_path))  # spawned workers inherit sys.path
    out = tmp_path / "sweep"
    envs = ["Pendulum-v1", "stqe_sweep_brokenenv:BrokenPendulum-v0"]
    argv = ["--algos", "sac", "--envs", *envs, "--out", str(out), "--jobs", "1"]
    assert main([*argv, "--no-tensorboard", *flags()]) == 1
    rows = _rows(out)
    good, bad = rows["sac/Pendulum-v1/s0"], rows["sac/stqe_sweep_brokenenv-BrokenPendulum-v0/s0"]
    assert good["status"] == "finished" and good["env_step"] == 200
    assert bad["status"] == "failed" and "RuntimeError: boom in the env" in bad["reason"], bad
    summary = _summary(out)
    assert summary["state"] == "failed" and summary["totals"]["failed"] == 1
    broken = out / bad["run_dir"]
    assert read_status(broken)["status"] == "failed"  # type: ignore[index]
    assert (broken / "error.log").is_file()
    assert "boom in the env" in capsys.readouterr().err


# ================================================================================= 5. Ray
@pytest.fixture
def ray_module() -> Any:
    ray = pytest.importorskip("ray")
    yield ray
    ray.shutdown()


def test_ray_backend_runs_a_tiny_sweep(ray_module: Any, tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    argv = ["--algos", "sac", "--seeds", "0-1", "--out", str(out), "--backend", "ray"]
    assert main([*argv, "--no-tensorboard", *flags()]) == 0
    rows = _rows(out)
    assert [r["status"] for r in rows.values()] == ["finished", "finished"], rows
    for name in rows:
        st = read_status(out / name)
        assert st is not None and st["status"] == "finished" and st["env_step"] == 200
    assert _summary(out)["backend"] == "ray"
    # each run reports the Ray task and node that ran it, in a process other than the sweep's
    for row in rows.values():
        assert row["worker"].startswith("ray task ") and " on node " in row["worker"], row
        assert int(row["worker"].rsplit(" pid ", 1)[1]) != os.getpid()
    assert len({r["worker"].split(" on node")[0] for r in rows.values()}) == 2  # two tasks
    assert not ray_module.is_initialized()  # the runtime the sweep started is shut down


def test_ray_missing_is_one_clear_line(monkeypatch: pytest.MonkeyPatch) -> None:
    from stqe.experiments import ray_backend

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(StqeError, match=r"pip install 'stqe\[ray\]'"):
        ray_backend.RayBackend()


PHASED = """
out = "{out}"
reuse = ["{reuse}"]
envs = ["Pendulum-v1", "MountainCarContinuous-v0"]
seeds = "0-1"

[[phases]]
envs = ["MountainCarContinuous-v0"]

[overrides]
steps = 300
warmup = 50

[algos.sac]

[variants.aqe-k0]
algo = "aqe"
drop = 0
"""


def _phased_spec(tmp_path: Path) -> Any:
    old = tmp_path / "old"
    old.mkdir(exist_ok=True)
    path = tmp_path / "phased.toml"
    path.write_text(PHASED.format(out=tmp_path / "new", reuse=old))
    return load_toml(path), old


def test_phases_come_first_and_go_seed_major_within(tmp_path: Path) -> None:
    """[[phases]]: the runs of phase 1 (every algo of MountainCar) are handed out before the
    rest, and inside each part seed by seed (every env x variant of seed 0, then seed 1)."""
    from stqe.experiments.sweep import run_order

    spec, _ = _phased_spec(tmp_path)
    names = [r.run_dir for r in spec.runs]
    phases = [spec.phase_of(r) for r in spec.runs]
    order = [names[i] for i in run_order(spec.runs, [False] * len(names), phases)]
    assert order == [
        "sac/MountainCarContinuous-v0/s0",
        "aqe-k0/MountainCarContinuous-v0/s0",
        "sac/MountainCarContinuous-v0/s1",
        "aqe-k0/MountainCarContinuous-v0/s1",
        "sac/Pendulum-v1/s0",
        "aqe-k0/Pendulum-v1/s0",
        "sac/Pendulum-v1/s1",
        "aqe-k0/Pendulum-v1/s1",
    ]


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ('[[phases]]\nenvs = ["Walker2d-v5"]\n', "is not in the file's `envs`"),
        ("[[phases]]\ncolour = 1\n", "unknown key 'colour'"),
        ('[[phases]]\nseeds = "x"\n', "bad seeds"),
        ('reuse = ["/no/such/dir"]\n', "does not exist"),
    ],
)
def test_bad_phases_and_reuse_are_refused(tmp_path: Path, table: str, message: str) -> None:
    path = tmp_path / "bad.toml"
    head = table if table.startswith("reuse") else ""
    tail = "" if head else table
    path.write_text(
        f'{head}out = "{tmp_path / "o"}"\nenvs = ["Pendulum-v1"]\nalgos = ["sac"]\n{tail}'
    )
    with pytest.raises(StqeError, match=message):
        load_toml(path)
    assert not (tmp_path / "o").exists()


def test_reuse_counts_finished_runs_of_the_same_config_only(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A run finished in a `reuse` directory with this config is skipped (and listed where it
    lies); one with another config, or unfinished, is run in the sweep's own `out`."""
    spec, old = _phased_spec(tmp_path)
    by_dir = {r.run_dir: r for r in spec.runs}
    same = by_dir["sac/Pendulum-v1/s0"]
    other = by_dir["sac/Pendulum-v1/s1"]
    unfinished = by_dir["aqe-k0/Pendulum-v1/s0"]
    for run, cfg, status in (
        (same, same.config(), "finished"),
        (other, make_config("sac", "Pendulum-v1", seed=1, steps=300, warmup=60), "finished"),
        (unfinished, unfinished.config(), "interrupted"),
    ):
        d = old / run.run_dir
        d.mkdir(parents=True)
        (d / "config.json").write_text(json.dumps(cfg.to_dict()))
        (d / "status.json").write_text(
            json.dumps({"status": status, "env_step": 300, "steps": 300})
        )
    sweep = Sweep(spec)
    states = {s.spec.run_dir: s for s in sweep.plan()}
    assert states["sac/Pendulum-v1/s0"].action == "skipped"
    assert states["sac/Pendulum-v1/s0"].path == old / "sac/Pendulum-v1/s0"
    assert "reused" in states["sac/Pendulum-v1/s0"].reason
    for name in ("sac/Pendulum-v1/s1", "aqe-k0/Pendulum-v1/s0"):
        assert states[name].action == "none"
        assert states[name].path == spec.out / name
    todo = {states_list.spec.run_dir for states_list in (sweep.states[i] for i in sweep.todo())}
    assert "sac/Pendulum-v1/s0" not in todo and len(todo) == 7
